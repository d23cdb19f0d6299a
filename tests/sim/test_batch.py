"""The batched simulator against the single-plant emulator: telemetry equal bit for bit."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from sim_obc.batch import BATCH_FIELDS, CHUNK_TICKS, BatchLoop
from sim_obc.kernel import GD_SERIES_MAX_X, LANES
from sim_obc.loop import ActuatorLoop
from sim_obc.params import load_params
from sim_obc.simulate import reference_deg

# Every branch of the scalar code: both gear models, feedbacks, controllers, driver models,
# electrical dynamics, the derivative filter, stiction, viscous friction, no backlash, no
# anti-windup, a low speed limit (rate limiting) and an output limit that saturates.
CASES = [
    {},
    {"seed": 3, "controller.kind": "mpid", "controller.feedback": "pot"},
    {
        "seed": 5,
        "driver.model": "switching",
        "motor.electrical_dynamics": True,
        "controller.derivative_filter_hz": 50.0,
        "mechanics.static_friction_ratio": 1.3,
        "mechanics.viscous_b_nm_s_per_rad": 1e-5,
    },
    {
        "seed": 9,
        "mechanics.gear_model": "constant",
        "controller.anti_windup": "none",
        "mechanics.backlash_deg": 0.0,
        "controller.kp_v_per_deg": 4.0,
    },
    {"seed": 11, "motor.omega_max_rpm": 3000.0, "mechanics.friction_tf_nm": 2.0},
    {"seed": 12, "mechanics.end_stop_deg": 10.0, "controller.kp_v_per_deg": 6.0},  # hits a stop
]


def _scalar(params, refs, enabled=None):
    loop = ActuatorLoop(params)
    loop.reset()
    flags = [True] * len(refs) if enabled is None else enabled
    return [loop.tick(float(r), bool(e)) for r, e in zip(refs, flags, strict=True)]


def _bits(values: np.ndarray) -> np.ndarray:
    """Floats as their bit patterns (-0.0 is not 0.0), other arrays as they are."""
    return values.view(np.int64) if values.dtype == np.float64 else values


def _assert_equal(samples, out, plant, every=1, first=0):
    picked = samples[first::every]
    for name in BATCH_FIELDS:
        expected = np.array([getattr(s, name) for s in picked])
        got = out[name][plant]
        assert got.shape == expected.shape, name
        assert got.dtype == expected.dtype, name
        # exact equality, bit for bit (no tolerance; the sign of a zero included)
        bad = np.flatnonzero(_bits(expected) != _bits(got))
        assert bad.size == 0, f"plant {plant} {name}: first difference at {bad[0]}"
    assert np.array_equal(out["t_s"], np.array([s.t_s for s in picked]))
    assert np.array_equal(out["tick"], np.array([s.tick for s in picked]))


def _square(n, amplitude=9.0, freq=1.0):
    return np.array([reference_deg("square", amplitude, freq, 0.0, k * 5e-4) for k in range(n)])


def test_batch_equals_single_plant_bit_for_bit():
    params = [load_params(overrides=case) for case in CASES]
    refs = _square(CHUNK_TICKS + 1500, 10.0)  # crosses a chunk (and noise block) boundary
    out = BatchLoop(params).run(refs)
    for index, p in enumerate(params):
        samples = _scalar(p, refs)
        _assert_equal(samples, out, index)
        # the firmware's fault checks, on every tick
        stops = [s.tick for s in samples if s.at_end_stop]
        assert out["first_end_stop_tick"][index] == (stops[0] if stops else -1)
        loop = ActuatorLoop(p)
        worst = max(abs(loop.sensor_disagreement_deg(s)) for s in samples if not s.at_end_stop)
        assert out["max_sensor_disagreement_deg"][index] == worst
    assert out["first_end_stop_tick"][-1] >= 0  # the last case does reach its end stop


def test_per_plant_reference_decimation_and_continuation():
    params = [load_params(overrides=case) for case in CASES[:3]]
    n = 3000
    t = np.arange(n) * 5e-4
    refs = np.stack(
        [
            _square(n, 5.0, 2.0),
            8.0 * np.sin(2.0 * math.pi * 1.5 * t),
            np.full(n, -3.0),
        ]
    )
    batch = BatchLoop(params)
    first = batch.run(refs[:, :1401], record_every=4)
    second = batch.run(refs[:, 1401:], record_every=4)
    assert batch.tick_count == n
    for index, p in enumerate(params):
        samples = _scalar(p, refs[index])
        _assert_equal(samples[:1401], first, index, every=4)
        _assert_equal(samples, second, index, every=4, first=1404)


def test_disarmed_ticks_and_reset():
    params = [load_params(overrides={"seed": 2})]
    refs = _square(2000, 4.0, 2.0)
    enabled = [k >= 300 for k in range(2000)]
    out = BatchLoop(params).run(refs, enabled)
    _assert_equal(_scalar(params[0], refs, enabled), out, 0)
    assert not out["enabled"][0] and out["enabled"][-1]
    assert np.all(out["u_v"][0][:300] == 0.0)


def test_reference_beyond_the_command_limit_names_plant_and_tick():
    batch = BatchLoop([load_params(), load_params(overrides={"mechanics.delta_max_deg": 5.0})])
    refs = np.zeros((2, 10))
    refs[1, 7] = 6.0
    with pytest.raises(ValueError, match=r"at tick 7 .*5 deg command limit of plant 1"):
        batch.run(refs)
    with pytest.raises(ValueError, match="ref_deg: expected shape"):
        batch.run(np.zeros((3, 10)))


def test_plants_must_share_the_control_rate():
    with pytest.raises(ValueError, match=r"firmware\.control_rate_hz"):
        BatchLoop([load_params(), load_params(overrides={"firmware.control_rate_hz": 4000.0})])


def test_two_blocks_and_gear_angles_beyond_the_series_range():
    """18 plants (a full block of LANES and a padded one), one driven past 30.5 deg of gear
    angle, where the gear function leaves its series for the C library (the kernel's "wide"
    variant): each plant bit-equal to the single-plant emulator."""
    assert LANES == 16
    params = [
        load_params(
            overrides={
                "seed": 20 + i,
                "controller.kp_v_per_deg": 1.0 + 0.1 * i,
                "mechanics.friction_tf_nm": 8.0 + 0.2 * i,
            }
        )
        for i in range(17)
    ]
    params.append(
        load_params(
            overrides={"seed": 40, "mechanics.delta_max_deg": 38.0, "mechanics.end_stop_deg": 40.0}
        )
    )
    n = 3000
    refs = np.stack([_square(n, 9.0, 1.0)] * 17 + [_square(n, 36.0, 0.5)])
    batch = BatchLoop(params)
    assert batch._wide  # the last plant's end stop is beyond the series' range
    assert not BatchLoop(params[:17])._wide
    out = batch.run(refs, record_every=2)
    for index, p in enumerate(params):
        _assert_equal(_scalar(p, refs[index]), out, index, every=2)
    beyond = math.degrees(math.atan(math.sinh(GD_SERIES_MAX_X)))
    assert np.max(np.abs(out["gear_deg"][-1])) > beyond + 1.0  # the C library's branch ran


def _random_params(rng: np.random.Generator) -> dict:
    """A plant off the beaten track: the overrides the CASES do not reach, drawn at random."""
    end_stop = float(rng.choice([10.0, 10.5, 12.0]))
    return {
        "seed": int(rng.integers(0, 10**6)),
        "firmware.substeps": int(rng.choice([5, 7])),
        "mechanics.gear_model": str(rng.choice(["cos", "cos", "constant"])),
        "mechanics.end_stop_deg": end_stop,
        "mechanics.backlash_deg": float(rng.choice([0.0, 0.2, 1.0])),
        "mechanics.friction_tf_nm": float(rng.choice([0.0, 2.0, 10.0, 30.0])),
        "mechanics.fin_friction_share": float(rng.choice([0.0, 0.5, 1.0])),
        "mechanics.static_friction_ratio": float(rng.choice([1.0, 1.3, 3.0])),
        "mechanics.ta_max_nm": float(rng.choice([0.0, 19.0])),
        "motor.omega_max_rpm": float(rng.choice([1500.0, 9500.0])),
        "motor.electrical_dynamics": bool(rng.random() < 0.3),
        "driver.model": str(rng.choice(["averaged", "switching"])),
        "sensors.encoder_pulses_per_rev": int(rng.choice([16, 1024])),
        "sensors.pot_noise_sigma_deg": float(rng.choice([0.0, 0.02])),
        "controller.kind": str(rng.choice(["pid", "mpid"])),
        "controller.feedback": str(rng.choice(["encoder", "pot"])),
        "controller.kp_v_per_deg": float(rng.choice([0.0, 1.5, 6.0])),
        "controller.ki_v_per_deg_s": float(rng.choice([0.0, 0.1, 5.0])),
        "controller.derivative_filter_hz": float(rng.choice([0.0, 50.0])),
        "controller.anti_windup": str(rng.choice(["conditional", "none"])),
    }


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_random_plants_references_and_runs_bit_for_bit(seed):
    """Random plants (mixed substep counts in one batch, no fin friction, no torsion load, no
    friction at all ...), random references (steps to the command limit, sines, a random walk,
    -0.0), disarmed stretches, several run() calls each with its own decimation, and a reset
    between two: every recorded field equal to the single-plant emulator's, bit for bit."""
    rng = np.random.default_rng(seed)
    params = [load_params(overrides=_random_params(rng)) for _ in range(int(rng.choice([5, 18])))]
    n = 2500
    t = np.arange(n) * 5e-4
    shapes = [
        np.repeat(rng.choice([-10.0, 10.0, 0.0, -0.0, 9.9], size=n // 200 + 1), 200)[:n],
        9.0 * np.sin(2.0 * math.pi * float(rng.uniform(0.5, 8.0)) * t),
        np.clip(np.cumsum(rng.normal(0.0, 0.2, n)), -10.0, 10.0),
    ]
    refs = np.stack([shapes[i % 3] for i in range(len(params))])
    enabled = np.repeat(rng.random(n // 300 + 1) < 0.8, 300)[:n]
    cuts, every = (0, 900, 1700, n), (1, 3, 4)
    batch = BatchLoop(params)
    outs = []
    for (a, b), step in zip(itertools.pairwise(cuts), every, strict=True):
        if a == 1700:
            batch.reset()
        outs.append((a, batch.run(refs[:, a:b], enabled[a:b], record_every=step)))
    for index, p in enumerate(params):
        loop = ActuatorLoop(p)
        loop.reset()
        samples = []
        for k in range(n):
            if k == 1700:
                loop.reset()
            samples.append(loop.tick(float(refs[index, k]), bool(enabled[k])))
        for (a, out), step, b in zip(outs, every, cuts[1:], strict=True):
            first = -(-a // step) * step
            _assert_equal(samples[:b], out, index, every=step, first=first)


def test_the_kernels_output_rows_are_the_batch_fields():
    from sim_obc.kernel import OUT_BOOL_FIELDS, OUT_FLOAT_FIELDS, OUT_INT_FIELDS

    rows = (*OUT_FLOAT_FIELDS, *OUT_INT_FIELDS, *OUT_BOOL_FIELDS)
    assert sorted(rows) == sorted(BATCH_FIELDS) and len(set(rows)) == len(rows)
