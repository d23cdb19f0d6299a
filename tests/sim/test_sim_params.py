"""Parameters: the paper's defaults, derived values, TOML loading and validation."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from sim_obc.params import (
    MechanicsParams,
    Params,
    ParamsError,
    load_params,
    params_to_dict,
)


def test_defaults_are_the_papers_values() -> None:
    p = Params()
    m = p.mechanics
    assert (m.j_fin_kg_m2, m.j_lever_kg_m2) == (1.5e-2, 5e-3)
    assert (m.j_gearhead_kg_m2, m.j_screw_kg_m2, p.motor.j_motor_kg_m2) == (0.15e-6, 5e-6, 3.33e-6)
    assert (m.lever_arm_m, m.screw_pitch_m, m.gear_ratio_n0) == (0.050, 0.003, 395.0)
    assert (m.delta_max_deg, m.ta_max_nm, m.friction_tf_nm) == (10.0, 19.0, 10.0)
    assert (m.viscous_b_nm_s_per_rad, m.backlash_deg, m.screw_efficiency) == (0.0, 0.2, 1.0)
    assert (p.motor.torque_constant_nm_per_a, p.motor.armature_resistance_ohm) == (0.026, 0.611)
    assert (p.motor.armature_inductance_h, p.motor.omega_max_rpm) == (1.2e-4, 9500.0)
    assert p.driver.i_max_a == 6.5
    assert (p.firmware.control_rate_hz, p.firmware.telemetry_rate_hz) == (2000.0, 500.0)
    c = p.controller
    assert (c.kind, c.kp_v_per_deg, c.ki_v_per_deg_s, c.kd_v_s_per_deg) == ("pid", 1.5, 0.1, 0.1)
    assert c.output_limit_v == 2.5
    assert m.gear_model == "cos" and p.driver.model == "averaged"
    assert not p.motor.electrical_dynamics


def test_derived_values_match_the_architecture_sanity_check() -> None:
    p = Params()
    assert p.j_total_kg_m2 == pytest.approx(8.61e-6, rel=1e-3)
    assert p.coulomb_c_nm == pytest.approx(0.0253, rel=1e-3)
    assert p.mechanics.ta_max_nm / p.mechanics.gear_ratio_n0 == pytest.approx(0.0481, rel=1e-3)
    assert p.peak_motor_torque_nm == pytest.approx(0.169)
    assert p.fin_rate_max_deg_s == pytest.approx(144.3, rel=1e-3)
    assert p.mechanics.screw_lever_ratio == pytest.approx(104.72, rel=1e-4)
    assert p.mechanics.gear_ratio_geometric == pytest.approx(387.46, rel=1e-4)
    assert p.motor.electrical_time_constant_s == pytest.approx(1.964e-4, rel=1e-3)
    assert p.firmware.substep_s == pytest.approx(1e-4)
    s = p.sensors
    assert s.encoder_counts_per_rev == 1024
    assert s.pot_deg_per_lsb == 60.0 / 4096 and (s.pot_raw_min, s.pot_raw_max) == (-2048, 2047)
    assert s.load_nm_per_lsb == 80.0 / 65536
    assert (s.load_raw_min, s.load_raw_max) == (-32768, 32767)


def test_toml_overrides_a_subset(tmp_path: Path) -> None:
    f = tmp_path / "p.toml"
    f.write_text(
        'seed = 7\n[mechanics]\nbacklash_deg = 0.3\ngear_model = "constant"\n'
        "[firmware]\nsubsteps = 10\n"
    )
    p = load_params(f)
    assert p.seed == 7 and p.mechanics.backlash_deg == 0.3
    assert p.mechanics.gear_model == "constant" and p.firmware.substeps == 10
    assert p.mechanics.ta_max_nm == 19.0  # untouched
    # Overrides apply after the file; dotted and nested forms both work.
    q = load_params(f, {"mechanics.backlash_deg": 0.1, "controller": {"kind": "mpid"}})
    assert q.mechanics.backlash_deg == 0.1 and q.controller.kind == "mpid" and q.seed == 7


def test_int_is_accepted_for_a_float_field() -> None:
    p = load_params(overrides={"mechanics.ta_max_nm": 20})
    assert isinstance(p.mechanics.ta_max_nm, float) and p.mechanics.ta_max_nm == 20.0


@pytest.mark.parametrize(
    ("overrides", "key", "fragment"),
    [
        ({"mechanics.backlash_deg": -0.1}, "mechanics.backlash_deg", "deg"),
        ({"mechanics.backlash_deg": "wide"}, "mechanics.backlash_deg", "deg"),
        ({"mechanics.backlash_deg": math.nan}, "mechanics.backlash_deg", "finite"),
        ({"motor.omega_max_rpm": math.inf}, "motor.omega_max_rpm", "rpm"),
        ({"motor.j_motor_kg_m2": 0.0}, "motor.j_motor_kg_m2", "kg m2"),
        ({"mechanics.ta_max_nm": True}, "mechanics.ta_max_nm", "N m"),
        ({"mechanics.gear_model": "tan"}, "mechanics.gear_model", "cos, constant"),
        ({"mechanics.no_such_key": 1}, "mechanics.no_such_key", "unknown"),
        ({"nonsense.key": 1}, "nonsense.key", "unknown"),
        ({"firmware.substeps": 2.5}, "firmware.substeps", "integer"),
        ({"firmware.substeps": 2}, "firmware.substeps", "10000 Hz"),
        ({"firmware.telemetry_rate_hz": 300.0}, "firmware.telemetry_rate_hz", "divide"),
        ({"mechanics.end_stop_deg": 9.0}, "mechanics.end_stop_deg", "delta_max"),
        ({"motor.electrical_dynamics": 1}, "motor.electrical_dynamics", "true or false"),
        ({"seed": -1}, "seed", "non-negative"),
        ({"sensors.pot_adc_bits": 40}, "sensors.pot_adc_bits", "bits"),
    ],
)
def test_bad_values_name_the_key_and_unit(overrides: dict, key: str, fragment: str) -> None:
    with pytest.raises(ParamsError) as info:
        load_params(overrides=overrides)
    assert info.value.key == key
    assert str(info.value).startswith(key + ":")
    assert fragment in str(info.value)
    assert isinstance(info.value, ValueError)


def test_bad_toml_file(tmp_path: Path) -> None:
    f = tmp_path / "bad.toml"
    f.write_text("[mechanics\nbacklash_deg = 1\n")
    with pytest.raises(ParamsError, match="malformed TOML"):
        load_params(f)
    with pytest.raises(ParamsError, match="cannot read"):
        load_params(tmp_path / "missing.toml")
    g = tmp_path / "nan.toml"
    g.write_text("[mechanics]\nbacklash_deg = nan\n")
    with pytest.raises(ParamsError, match=r"mechanics\.backlash_deg: expected a finite"):
        load_params(g)


def test_sections_validate_on_direct_construction() -> None:
    with pytest.raises(ParamsError, match=r"mechanics\.fin_friction_share"):
        MechanicsParams(fin_friction_share=1.5)
    with pytest.raises(ParamsError, match="seed"):
        Params(seed=1.5)  # type: ignore[arg-type]


def test_params_are_frozen_and_round_trip() -> None:
    p = load_params(
        overrides={"mechanics.backlash_deg": 0.25, "seed": 3, "driver.model": "switching"}
    )
    with pytest.raises(AttributeError):
        p.mechanics.backlash_deg = 1.0  # type: ignore[misc]
    d = params_to_dict(p)
    assert d["mechanics"]["backlash_deg"] == 0.25 and d["seed"] == 3
    assert load_params(overrides=d) == p
    assert MechanicsParams.unit_of("backlash_deg") == "deg"
