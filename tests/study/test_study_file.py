"""Study files: what they accept, and errors that name file:line: key."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from study.spec import StudyError, load_study

GOOD = """\
name = "tol"
samples = 12
seed = 4

[params]
"mechanics.j_fin_kg_m2" = { dist = "normal", mean = 1.5e-2, std = 1.5e-3, low = 1e-2 }
"mechanics.backlash_deg" = { dist = "uniform", low = 0.1, high = 0.4 }
"mechanics.friction_tf_nm" = { dist = "corners", values = [8.0, 12.0] }
"mechanics.gear_model" = { dist = "corners", values = ["cos", "constant"] }
"motor.torque_constant_nm_per_a" = { dist = "list", values = [0.024, 0.026, 0.028] }
"sensors.encoder_pulses_per_rev" = 500

[params.controller]
ki_v_per_deg_s = { dist = "uniform", low = 0.05, high = 0.2 }

[defaults]
kp = 1.5
settling_band_deg = 1.0

[[test]]
name = "square"
kind = "square"
controllers = ["pid", "mpid"]
amplitude_deg = 10.0
freq_hz = 0.5
cycles = 2
limits = ["rising.settling_time_s < 0.6"]

[[test]]
name = "sweep"
kind = "sweep"
freqs = "1.0,2.0"
cycles = 1
limits = ["bandwidth_hz > 2.0"]
"""


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "study.toml"
    path.write_text(text)
    return path


def _error(tmp_path: Path, text: str) -> str:
    with pytest.raises(StudyError) as info:
        load_study(_write(tmp_path, text))
    return str(info.value)


def _line(text: str, needle: str, occurrence: int = 1) -> int:
    seen = 0
    for number, line in enumerate(text.splitlines(), start=1):
        if needle in line:
            seen += 1
            if seen == occurrence:
                return number
    raise AssertionError(needle)


def test_a_good_study_and_its_draws(tmp_path):
    study = load_study(_write(tmp_path, GOOD))
    assert study.samples == 12 and study.corner_count == 4
    keys = [d.key for d in study.distributions]
    assert keys[0] == "mechanics.j_fin_kg_m2" and "controller.ki_v_per_deg_s" in keys
    values = [study.sample_values(i) for i in range(12)]
    # corners: a full factorial, sample i takes combination i mod 4
    corners = {(v["mechanics.friction_tf_nm"], v["mechanics.gear_model"]) for v in values[:4]}
    assert corners == {(8.0, "cos"), (12.0, "cos"), (8.0, "constant"), (12.0, "constant")}
    assert values[4]["mechanics.friction_tf_nm"] == values[0]["mechanics.friction_tf_nm"]
    assert [v["motor.torque_constant_nm_per_a"] for v in values[:4]] == [0.024, 0.026, 0.028, 0.024]
    assert all(v["sensors.encoder_pulses_per_rev"] == 500 for v in values)
    assert all(0.1 <= v["mechanics.backlash_deg"] <= 0.4 for v in values)
    assert all(v["mechanics.j_fin_kg_m2"] >= 1e-2 for v in values)
    # a sample's draws depend on (seed, index) only
    assert study.sample_values(7) == values[7]
    assert len({v["seed"] for v in values}) == 12
    params = study.sample_params(3, {"controller.kind": "mpid"})
    assert params.controller.kind == "mpid" and params.mechanics.gear_model == "constant"


@pytest.mark.parametrize(
    ("old", "new", "needle", "key", "message"),
    [
        ("seed = 4\n", "seed = 4\nsample = 3\n", "sample = 3", "sample", "unknown key"),
        ("samples = 12", "samples = 0", "samples = 0", "samples", "within 1.."),
        (
            '"mechanics.backlash_deg" = { dist = "uniform", low = 0.1, high = 0.4 }',
            '"mechanics.backlash_deg" = { dist = "uniform", low = 0.5, high = 0.4 }',
            "backlash_deg",
            "mechanics.backlash_deg",
            "low 0.5 is above high 0.4",
        ),
        (
            '"mechanics.backlash_deg" = { dist = "uniform", low = 0.1, high = 0.4 }',
            '"mechanics.backlash_deg" = { dist = "uniform", low = 0.1, high = 9.0 }',
            "backlash_deg",
            "mechanics.backlash_deg",
            "out of range",
        ),
        (
            '"sensors.encoder_pulses_per_rev" = 500',
            '"sensors.encoder_pulses_per_rev" = { dist = "normal", mean = 500, std = 5 }',
            "encoder_pulses_per_rev",
            "sensors.encoder_pulses_per_rev",
            "normal needs a float parameter",
        ),
        (
            '"sensors.encoder_pulses_per_rev" = 500',
            '"sensors.nope_count" = 500',
            "nope_count",
            "sensors.nope_count",
            "no such sim_obc parameter",
        ),
        (
            '"mechanics.friction_tf_nm" = { dist = "corners", values = [8.0, 12.0] }',
            '"mechanics.friction_tf_nm" = { dist = "corners", values = [8.0] }',
            "friction_tf_nm",
            "mechanics.friction_tf_nm",
            "at least two",
        ),
        (
            '"mechanics.friction_tf_nm" = { dist = "corners", values = [8.0, 12.0] }',
            '"mechanics.friction_tf_nm" = { dist = "gauss", mean = 8.0 }',
            "friction_tf_nm",
            "mechanics.friction_tf_nm",
            "dist must be normal, uniform, corners or list",
        ),
        (
            '"sensors.encoder_pulses_per_rev" = 500',
            '"controller.kp_v_per_deg" = { dist = "uniform", low = 1.0, high = 2.0 }',
            "controller.kp_v_per_deg",
            "controller.kp_v_per_deg",
            "test 'square' sets kp",
        ),
        (
            '"sensors.encoder_pulses_per_rev" = 500',
            '"controller.kind" = { dist = "list", values = ["pid", "mpid"] }',
            "controller.kind",
            "controller.kind",
            "the tests choose the controller",
        ),
        (
            '"sensors.encoder_pulses_per_rev" = 500',
            '"firmware.control_rate_hz" = { dist = "list", values = [2000.0, 4000.0] }',
            "control_rate_hz",
            "firmware.control_rate_hz",
            "all samples share this rate",
        ),
        (
            'limits = ["rising.settling_time_s < 0.6"]',
            'limits = ["rising.settling_time_s << 0.6"]',
            "limits = [",
            "limits",
            "expected 'METRIC OP VALUE'",
        ),
        ('kind = "sweep"', 'kind = "chirp"', 'kind = "chirp"', "kind", "a study runs square"),
        ("kp = 1.5", "kp = -1.5", "kp = -1.5", "kp", "must be within"),
        ("cycles = 1\n", "cycles = 1\nrepetitions = 2\n", "repetitions", "repetitions", "samples"),
    ],
)
def test_errors_name_file_line_and_key(tmp_path, old, new, needle, key, message):
    assert old in GOOD
    text = GOOD.replace(old, new, 1)
    error = _error(tmp_path, text)
    line = _line(text, needle)
    assert re.match(
        rf"^{re.escape(str(tmp_path / 'study.toml'))}:{line}: {re.escape(key)}: ", error
    ), error
    assert message in error, error


def test_the_second_test_table_is_the_one_named(tmp_path):
    text = GOOD.replace('freqs = "1.0,2.0"', 'freqs = "1.0,2.0"\nbogus = 1')
    error = _error(tmp_path, text)
    assert f"study.toml:{_line(text, 'bogus = 1')}: bogus: unknown key for a sweep" in error


def test_unreadable_and_malformed_files(tmp_path):
    with pytest.raises(StudyError, match="cannot read study file"):
        load_study(tmp_path / "missing.toml")
    assert "not valid TOML" in _error(tmp_path, "name = \n")


def test_a_base_parameter_file_relative_to_the_study(tmp_path):
    (tmp_path / "base.toml").write_text("[mechanics]\nbacklash_deg = 0.3\n")
    text = GOOD.replace("seed = 4\n", 'seed = 4\nparams_file = "base.toml"\n')
    text = text.replace(
        '"mechanics.backlash_deg" = { dist = "uniform", low = 0.1, high = 0.4 }\n', ""
    )
    study = load_study(_write(tmp_path, text))
    assert study.sample_params(0).mechanics.backlash_deg == 0.3
    (tmp_path / "base.toml").write_text("[mechanics]\nbacklash_deg = 30.0\n")
    assert "params_file: mechanics.backlash_deg" in _error(tmp_path, text)
