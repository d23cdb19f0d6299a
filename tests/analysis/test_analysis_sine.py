"""sine_response, sweeps and the motor-side angle against exact frequency responses.

Closed loops are stood in for by linear systems simulated with scipy.signal.lsim at the
bench's 500 Hz, driven by the sampled sine with linear interpolation between samples (the
fundamental of that input is the sine's, scaled by sinc^2(f dt): 1e-4 dB at 3 Hz), and
measured with the potentiometer model (0.02 deg noise, 12-bit quantisation). The truth is
scipy.signal.freqresp of the continuous system.
"""

from __future__ import annotations

import json
import math
from dataclasses import fields, replace

import numpy as np
import pytest
import scipy.integrate
import scipy.signal

from bench.analysis import (
    SineResponse,
    SweepSummary,
    compare_sweeps,
    sine_response,
    summarise_sweep,
    unwrap_phase_deg,
    wrap_phase_deg,
)

FS_HZ = 500.0
DT_S = 1.0 / FS_HZ
AMPLITUDE_DEG = 10.0
SWEEP_HZ = tuple(round(0.1 * k, 1) for k in range(1, 31))  # the paper's 0.1..3 Hz by 0.1 Hz

FIRST_ORDER = scipy.signal.lti([1.0], [0.1, 1.0])  # tau = 0.1 s, -3 dB near 1.59 Hz
WN = 2 * math.pi * 2.0
SECOND_ORDER = scipy.signal.lti([WN**2], [1.0, 2 * 0.5 * WN, WN**2])  # zeta 0.5, fn 2 Hz
TAU3 = 0.15
THIRD_ORDER = scipy.signal.lti([1.0], np.poly1d([TAU3, 1.0]) ** 3)  # lag past -180 deg


def exact(system: scipy.signal.lti, freq_hz: float) -> tuple[float, float]:
    """Magnitude (dB) and phase (deg, wrapped) of the continuous system at freq_hz."""
    _, h = scipy.signal.freqresp(system, [2 * math.pi * freq_hz])
    return 20 * math.log10(abs(h[0])), math.degrees(np.angle(h[0]))


def record(system: scipy.signal.lti, freq_hz: float, settle_s: float, min_s: float = 3.0):
    """Sine from rest at t = 0: the transient (at least a cycle and settle_s), then at least
    3 cycles and min_s."""
    span_s = max(settle_s, 1.0 / freq_hz) + max(3.0 / freq_hz, min_s)
    t = np.arange(math.ceil(span_s * FS_HZ)) * DT_S
    ref = AMPLITUDE_DEG * np.sin(2 * math.pi * freq_hz * t)
    _, y, _ = scipy.signal.lsim(system, ref, t, interp=True)
    return t, ref, y


# Accuracy against the exact response, recorded for the report by test_accuracy_summary.
_ERRORS: list[tuple[str, float, float, float]] = []


@pytest.mark.parametrize(
    ("name", "system", "settle_s"),
    [("first order", FIRST_ORDER, 1.5), ("second order", SECOND_ORDER, 1.5)],
)
@pytest.mark.parametrize("freq_hz", [0.1, 0.3, 0.7, 1.0, 1.5, 2.0, 2.5, 3.0])
def test_magnitude_and_phase_match_exact_response(name, system, settle_s, freq_hz, sensor):
    t, ref, y = record(system, freq_hz, settle_s)
    r = sine_response(t, ref, sensor(y), freq_hz, settle_s=settle_s)
    mag_db, phase_deg = exact(system, freq_hz)
    err_db, err_deg = r.mag_db - mag_db, float(wrap_phase_deg(r.phase_deg - phase_deg))
    _ERRORS.append((name, freq_hz, err_db, err_deg))
    assert abs(err_db) < 0.05
    assert abs(err_deg) < 0.5
    assert r.mag_ratio == pytest.approx(10 ** (r.mag_db / 20))
    assert r.cycles_used >= 3
    assert r.t_start_s == pytest.approx(max(settle_s, 1.0 / freq_hz))  # default 1 settle cycle
    # The stated uncertainty (per-cycle standard error) accounts for the error.
    assert abs(err_db) < 5 * r.mag_db_uncertainty + 0.002
    assert abs(err_deg) < 5 * r.phase_deg_uncertainty + 0.02
    assert r.ref_amplitude_deg == pytest.approx(AMPLITUDE_DEG, rel=1e-9)
    assert r.residual_rms_deg == pytest.approx(sensor.sigma_total_deg, rel=0.25)


def test_accuracy_summary() -> None:
    """Worst errors of the accuracy test above (run with -s to see them)."""
    if not _ERRORS:
        pytest.skip("run together with test_magnitude_and_phase_match_exact_response")
    worst_db = max(_ERRORS, key=lambda e: abs(e[2]))
    worst_deg = max(_ERRORS, key=lambda e: abs(e[3]))
    print(
        f"\nsine_response worst errors over {len(_ERRORS)} points: "
        f"{worst_db[2]:+.4f} dB ({worst_db[0]}, {worst_db[1]} Hz), "
        f"{worst_deg[3]:+.4f} deg ({worst_deg[0]}, {worst_deg[1]} Hz)"
    )
    assert abs(worst_db[2]) < 0.05 and abs(worst_deg[3]) < 0.5


@pytest.mark.parametrize("freq_hz", [0.3, 0.7, 2.3])
def test_exact_for_whole_cycles_with_harmonics(freq_hz: float) -> None:
    """A fundamental + offset + harmonics is recovered to rounding, though fs/f is not whole."""
    cycles = 4
    t = np.arange(math.ceil((1 + cycles) / freq_hz * FS_HZ)) * DT_S
    w = 2 * math.pi * freq_hz
    ref = 0.5 + 10.0 * np.sin(w * t)
    gain, lag_rad = 0.8, math.radians(-37.0)
    out = (
        -0.3
        + 8.0 * np.sin(w * t + lag_rad)
        + 0.8 * np.sin(3 * w * t + 1.0)  # 10 % third harmonic
        + 0.4 * np.cos(2 * w * t)  # 5 % second harmonic
    )
    r = sine_response(t, ref, out, freq_hz, settle_cycles=1, cycles=cycles)
    assert r.mag_ratio == pytest.approx(gain, rel=1e-9)
    assert r.mag_db == pytest.approx(20 * math.log10(gain), abs=1e-9)
    assert r.phase_deg == pytest.approx(-37.0, abs=1e-7)
    assert r.thd_pct == pytest.approx(100 * math.hypot(0.1, 0.05), rel=1e-7)
    assert r.out_offset_deg == pytest.approx(-0.3, abs=1e-9)
    assert r.ref_offset_deg == pytest.approx(0.5, abs=1e-9)
    assert r.residual_rms_deg == pytest.approx(math.sqrt((0.8**2 + 0.4**2) / 2), rel=1e-3)
    assert r.cycles_used == cycles
    assert r.mag_db_uncertainty == pytest.approx(0.0, abs=1e-9)
    assert r.phase_deg_uncertainty == pytest.approx(0.0, abs=1e-7)
    # Half-open window of whole periods: cycles * fs / f samples, give or take one.
    assert abs(r.n_samples - cycles * FS_HZ / freq_hz) <= 1


def test_phase_is_wrapped_to_half_open_interval() -> None:
    freq_hz = 1.0
    t = np.arange(2500) * DT_S
    ref = np.sin(2 * math.pi * t)
    for lag_deg, expected in [(-180.0, 180.0), (-200.0, 160.0), (190.0, -170.0)]:
        out = np.sin(2 * math.pi * t + math.radians(lag_deg))
        r = sine_response(t, ref, out, freq_hz, settle_cycles=0)
        assert r.phase_deg == pytest.approx(expected, abs=1e-7)
        assert -180.0 < r.phase_deg <= 180.0


def test_saturation_and_rate_limit_flags(sensor) -> None:
    freq_hz, rate_limit = 3.0, 144.0
    t = np.arange(round(4.0 * FS_HZ)) * DT_S
    ref = AMPLITUDE_DEG * np.sin(2 * math.pi * freq_hz * t)  # asks for 188 deg/s
    out = np.empty_like(ref)
    out[0] = 0.0
    for i in range(1, ref.size):  # a fin at its speed limit
        out[i] = out[i - 1] + np.clip(
            ref[i - 1] - out[i - 1], -rate_limit * DT_S, rate_limit * DT_S
        )
    current = np.where(np.abs(ref - out) > 1.0, 6.5, 3.0)
    r = sine_response(
        t,
        ref,
        sensor(out),
        freq_hz,
        current_a=current,
        current_limit_a=6.5,
        rate_limit_deg_s=rate_limit,
    )
    assert r.rate_limited
    assert r.peak_rate_deg_s == pytest.approx(rate_limit, rel=0.05)
    window = (t >= r.t_start_s - 1e-9) & (t < r.t_stop_s - 1e-9)
    assert r.saturated_pct == pytest.approx(100 * np.mean(current[window] == 6.5))
    assert 0 < r.saturated_pct < 100
    assert r.thd_pct > 1.0  # a rate-limited sine is a distorted one

    slow = sine_response(t, ref, sensor(0.7 * ref), freq_hz, rate_limit_deg_s=300.0)
    assert not slow.rate_limited
    assert math.isnan(slow.saturated_pct)
    unassessed = sine_response(t, ref, sensor(out), freq_hz)
    assert not unassessed.rate_limited


def test_sine_response_refuses_bad_input() -> None:
    t = np.arange(2000) * DT_S
    ref = np.sin(2 * math.pi * t)
    with pytest.raises(ValueError, match=r"ref_deg.*not a sine"):
        sine_response(t, ref, ref, 1.37)
    with pytest.raises(ValueError, match="t_s"):
        sine_response(t, ref, ref, 0.2)  # 4 s of data, 5 s period
    with pytest.raises(ValueError, match="cycles"):
        sine_response(t, ref, ref, 1.0, cycles=10)
    with pytest.raises(ValueError, match="freq_hz"):
        sine_response(t, ref, ref, 250.0)
    with pytest.raises(ValueError, match="freq_hz"):
        sine_response(t, ref, ref, -1.0)
    with pytest.raises(ValueError, match="current"):
        sine_response(t, ref, ref, 1.0, current_a=np.zeros(2000))
    with pytest.raises(ValueError, match="current_a"):
        sine_response(t, ref, ref, 1.0, current_a=np.zeros(5), current_limit_a=6.5)
    with pytest.raises(ValueError, match="ref_deg"):
        sine_response(t, np.zeros(2000), ref, 1.0)
    with pytest.raises(ValueError, match="t_s"):
        sine_response(t[::-1], ref, ref, 1.0)


# --------------------------------------------------------------------------------------------
# Sweeps
# --------------------------------------------------------------------------------------------


def simulated_sweep(system: scipy.signal.lti, sensor) -> tuple[SineResponse, ...]:
    out = []
    for f in SWEEP_HZ:
        t, ref, y = record(system, f, settle_s=1.5)
        out.append(sine_response(t, ref, sensor(y), f, settle_s=1.5))
    return tuple(out)


@pytest.fixture(scope="module")
def first_order_sweep(make_sensor) -> tuple[SineResponse, ...]:
    return simulated_sweep(FIRST_ORDER, make_sensor(seed=7))


@pytest.fixture(scope="module")
def third_order_sweep(make_sensor) -> tuple[SineResponse, ...]:
    return simulated_sweep(THIRD_ORDER, make_sensor(seed=8))


def exact_point(system: scipy.signal.lti, freq_hz: float, template: SineResponse) -> SineResponse:
    mag_db, phase_deg = exact(system, freq_hz)
    return replace(
        template, freq_hz=freq_hz, mag_db=mag_db, mag_ratio=10 ** (mag_db / 20), phase_deg=phase_deg
    )


@pytest.fixture(scope="module")
def template() -> SineResponse:
    t = np.arange(1000) * DT_S
    ref = np.sin(2 * math.pi * t)
    return sine_response(t, ref, ref, 1.0, settle_cycles=0)


def test_unwrap_across_third_order_sweep_past_minus_180(third_order_sweep) -> None:
    points = third_order_sweep
    wrapped = np.array([p.phase_deg for p in points])
    assert np.all((wrapped > -180) & (wrapped <= 180))
    truth = np.array([-3 * math.degrees(math.atan(2 * math.pi * f * TAU3)) for f in SWEEP_HZ])
    assert truth[-1] < -200  # the system lags well past -180 deg within the sweep
    summary = summarise_sweep(points)
    unwrapped = summary.phase_deg
    assert np.max(np.abs(np.diff(unwrapped))) < 30  # continuous, no 360 deg jump
    assert np.allclose(unwrapped, truth, atol=0.5)
    # Also on the exact wrapped phases, independent of the estimator.
    assert np.allclose(unwrap_phase_deg(wrap_phase_deg(truth)), truth, atol=1e-9)
    # Unwrapping keeps the first point and the -90 deg crossing is found.
    assert unwrapped[0] == pytest.approx(wrapped[0])
    f90 = math.tan(math.radians(30)) / (2 * math.pi * TAU3)
    assert summary.phase_90_hz == pytest.approx(f90, rel=0.01)


def test_bandwidth_of_simulated_first_order_sweep(first_order_sweep) -> None:
    summary = summarise_sweep(first_order_sweep)
    tau_s = 0.1
    f_3db = math.sqrt(10 ** (3 / 10) - 1) / (2 * math.pi * tau_s)  # where |H| = -3.000 dB
    assert summary.bandwidth_hz == pytest.approx(f_3db, rel=0.005)
    assert summary.bandwidth_hz == pytest.approx(1 / (2 * math.pi * tau_s), rel=0.02)
    assert not summary.bandwidth_is_lower_bound
    assert math.isnan(summary.phase_90_hz)  # a first order never reaches -90 deg
    assert summary.peak_freq_hz == 0.1  # monotonic: the peak is at the lowest frequency
    assert summary.freq_min_hz == 0.1 and summary.freq_max_hz == 3.0
    json.dumps(summary.to_dict(), allow_nan=False)


def test_bandwidth_interpolation_on_exact_points(template: SineResponse) -> None:
    tau_s = 0.1
    points = [exact_point(FIRST_ORDER, f, template) for f in SWEEP_HZ]
    summary = summarise_sweep(points[::-1])  # order of the input does not matter
    assert [p.freq_hz for p in summary.points] == list(SWEEP_HZ)
    f_3db = math.sqrt(10 ** (3 / 10) - 1) / (2 * math.pi * tau_s)
    # On the paper's 0.1 Hz grid the interpolation error is the curvature of |H| in dB.
    assert summary.bandwidth_hz == pytest.approx(f_3db, rel=1e-3)
    assert summary.bandwidth_hz == pytest.approx(1 / (2 * math.pi * tau_s), rel=0.01)
    # Interpolation is linear in dB against log10(f): -2 dB at 1 Hz, -4 dB at 2 Hz -> sqrt(2).
    line = [
        replace(template, freq_hz=1.0, mag_db=-2.0, mag_ratio=10 ** (-2.0 / 20)),
        replace(template, freq_hz=2.0, mag_db=-4.0, mag_ratio=10 ** (-4.0 / 20)),
    ]
    assert summarise_sweep(line).bandwidth_hz == pytest.approx(math.sqrt(2.0), rel=1e-12)

    below = summarise_sweep([exact_point(FIRST_ORDER, f, template) for f in (0.1, 0.5, 1.0)])
    assert math.isnan(below.bandwidth_hz) and below.bandwidth_is_lower_bound
    above = summarise_sweep([exact_point(FIRST_ORDER, f, template) for f in (2.0, 3.0)])
    assert math.isnan(above.bandwidth_hz) and not above.bandwidth_is_lower_bound
    d = below.to_dict()
    assert d["bandwidth_hz"] is None and d["bandwidth_is_lower_bound"] is True


def test_phase_90_and_resonance_of_second_order(template: SineResponse) -> None:
    zeta, fn = 0.3, 1.5
    wn = 2 * math.pi * fn
    system = scipy.signal.lti([wn**2], [1.0, 2 * zeta * wn, wn**2])
    summary = summarise_sweep([exact_point(system, f, template) for f in SWEEP_HZ])
    assert summary.phase_90_hz == pytest.approx(fn, rel=0.01)  # -90 deg at wn exactly
    f_res = fn * math.sqrt(1 - 2 * zeta**2)
    assert abs(summary.peak_freq_hz - f_res) <= 0.05 + 1e-9  # nearest point of a 0.1 Hz grid
    grid_peak_db = max(exact(system, f)[0] for f in SWEEP_HZ)
    assert summary.peak_mag_db == pytest.approx(grid_peak_db)
    assert summary.peak_mag_db < 20 * math.log10(1 / (2 * zeta * math.sqrt(1 - zeta**2)))


def test_compare_sweeps(template: SineResponse) -> None:
    slow = scipy.signal.lti([1.0], [0.1, 1.0])
    fast = scipy.signal.lti([1.0], [0.07, 1.0])
    a = summarise_sweep([exact_point(slow, f, template) for f in SWEEP_HZ])
    b = [exact_point(fast, f, template) for f in SWEEP_HZ[::2]]
    cmp = compare_sweeps(a, b)
    assert cmp.freq_hz == SWEEP_HZ[::2]
    assert cmp.freq_only_in_a_hz == SWEEP_HZ[1::2] and cmp.freq_only_in_b_hz == ()
    for f, d_db, d_deg in zip(cmp.freq_hz, cmp.delta_mag_db, cmp.delta_phase_deg, strict=True):
        assert d_db == pytest.approx(exact(fast, f)[0] - exact(slow, f)[0], abs=1e-9)
        assert d_deg == pytest.approx(exact(fast, f)[1] - exact(slow, f)[1], abs=1e-9)
        assert d_db > 0 and d_deg > 0  # the faster loop has more gain and less lag
    f3 = math.sqrt(10 ** (3 / 10) - 1) / (2 * math.pi)
    assert cmp.delta_bandwidth_hz == pytest.approx(f3 / 0.07 - f3 / 0.1, rel=0.05)
    assert cmp.delta_bandwidth_hz == pytest.approx(cmp.b.bandwidth_hz - cmp.a.bandwidth_hz)
    json.dumps(cmp.to_dict(), allow_nan=False)
    with pytest.raises(ValueError, match="no frequency in common"):
        compare_sweeps(a, [exact_point(fast, 7.0, template)])


def test_summarise_sweep_refuses_duplicates_and_empty(template: SineResponse) -> None:
    with pytest.raises(ValueError, match="empty"):
        summarise_sweep([])
    with pytest.raises(ValueError, match=r"1\.0 Hz"):
        summarise_sweep([template, template])


def test_sine_response_to_dict_has_field_names(template: SineResponse) -> None:
    d = template.to_dict()
    assert list(d) == [f.name for f in fields(SineResponse)]
    assert d["saturated_pct"] is None  # nan -> None
    assert isinstance(d["rate_limited"], bool)
    json.dumps(d, allow_nan=False)
    s = summarise_sweep([template])
    assert isinstance(s, SweepSummary)
    assert list(s.to_dict()["points"][0]) == [f.name for f in fields(type(s.points[0]))]
