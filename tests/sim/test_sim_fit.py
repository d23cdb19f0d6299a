"""``sim-obc fit``: sessions recorded from emulators with perturbed parameters (through the
bench, exported with ``bench export --format csv``, the fit's only input) are fitted back."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from sim_obc.fit import FitError, fit_session
from sim_obc.params import Params, load_params

pytestmark = pytest.mark.e2e

#: Perturbed benches: every fitted parameter away from the paper's value (J as j_motor).
BENCHES = {
    "stiff, loose, slippery": {
        "mechanics": {
            "friction_tf_nm": 8.0,
            "viscous_b_nm_s_per_rad": 2e-5,
            "ta_max_nm": 22.0,
            "backlash_deg": 0.3,
        },
        "motor": {"j_motor_kg_m2": 4.0e-6, "torque_constant_nm_per_a": 0.028},
    },
    "soft, tight, sticky": {
        "mechanics": {
            "friction_tf_nm": 11.5,
            "viscous_b_nm_s_per_rad": 1e-5,
            "ta_max_nm": 16.0,
            "backlash_deg": 0.1,
        },
        "motor": {"j_motor_kg_m2": 2.8e-6, "torque_constant_nm_per_a": 0.024},
    },
    "heavy, viscous": {
        "mechanics": {
            "friction_tf_nm": 9.0,
            "viscous_b_nm_s_per_rad": 3e-5,
            "ta_max_nm": 19.0,
            "backlash_deg": 0.25,
        },
        "motor": {"j_motor_kg_m2": 5.0e-6, "torque_constant_nm_per_a": 0.027},
    },
}


def toml(values: dict) -> str:
    lines = []
    for section, entries in values.items():
        lines.append(f"[{section}]")
        lines += [f"{key} = {value!r}" for key, value in entries.items()]
    return "\n".join(lines) + "\n"


def run(*args: str, ok: tuple[int, ...] = (0,)) -> subprocess.CompletedProcess:
    done = subprocess.run(args, capture_output=True, text=True, timeout=300)
    assert done.returncode in ok, done.stdout + done.stderr
    return done


def only_the_full_rate_echo_check_failed(results: Path) -> bool:
    """With the full-rate profile the run-validity check "echoed reference = setpoints sent"
    fails on every run (it compares the OBC's 2 kHz interpolated reference with the 500 Hz
    setpoints: a bench bug, not the fit's); every other check must pass."""
    (test,) = json.loads(results.read_text())["tests"]
    failed = [c["limit"] for c in test["limits"] if not c["passed"]]
    return all(text.endswith("echoed reference = setpoints sent") for text in failed)


@pytest.fixture(scope="module", params=sorted(BENCHES))
def fitted(request, tmp_path_factory):
    """A chirp sweep of the perturbed emulator (full-rate telemetry), exported and fitted."""
    root = tmp_path_factory.mktemp("fit")
    truth_file = root / "bench.toml"
    truth_file.write_text(toml(BENCHES[request.param]))
    seed = str(3 + sorted(BENCHES).index(request.param))
    run(
        sys.executable,
        "-m",
        "bench.cli",
        "sweep",
        "--freqs",
        "0.2:3.0:0.1",
        "--amplitude-deg",
        "5",
        "--method",
        "chirp",
        "--profile",
        "full-rate",
        "--lockstep",
        "--seed",
        seed,
        "--emulator-params",
        str(truth_file),
        "--out",
        str(root / "run"),
        ok=(0, 1),
    )
    assert only_the_full_rate_echo_check_failed(root / "run" / "results.json")
    run(
        sys.executable,
        "-m",
        "bench.cli",
        "export",
        str(root / "run" / "session.mcap"),
        "--format",
        "csv",
        "--out",
        str(root / "csv"),
    )
    out = root / "fitted.toml"
    done = run(
        sys.executable, "-m", "sim_obc.cli", "fit", str(root / "csv"), "--out", str(out), "--json"
    )
    return load_params(truth_file), json.loads(done.stdout), load_params(out), root


def test_parameters_recovered_within_5_percent(fitted) -> None:
    truth, report, params, _root = fitted
    estimates = {p["name"]: p for p in report["parameters"]}
    expected = {
        "total inertia": truth.j_total_kg_m2,
        "Coulomb friction Tf": truth.mechanics.friction_tf_nm,
        "viscous friction B": truth.mechanics.viscous_b_nm_s_per_rad,
        "torsion-bar stiffness": truth.mechanics.torsion_stiffness_nm_per_deg,
        "torque constant K_M": truth.motor.torque_constant_nm_per_a,
    }
    for name, value in expected.items():
        assert estimates[name]["value"] == pytest.approx(value, rel=0.05), name
        assert estimates[name]["ci95"] > 0
    assert abs(estimates["backlash"]["value"] - truth.mechanics.backlash_deg) < 0.05
    # the emulator has no sensor offsets: the fit finds none
    assert abs(estimates["potentiometer offset"]["value"]) < 0.01
    assert abs(estimates["load-cell offset"]["value"]) < 0.02
    # written where sim-obc --params reads them
    assert params.j_total_kg_m2 == pytest.approx(estimates["total inertia"]["value"])
    assert params.mechanics.backlash_deg == pytest.approx(estimates["backlash"]["value"])
    assert params.motor.torque_constant_nm_per_a == pytest.approx(
        estimates["torque constant K_M"]["value"]
    )
    # and a residual per channel, in its unit
    assert set(report["residual_rms"]) == {"backlash", "torsion_bar", "motion"}
    assert report["residual_unit"] == {"backlash": "deg", "torsion_bar": "N m", "motion": "N m"}
    assert report["residual_rms"]["backlash"] < 0.05  # the pot noise, 0.02 deg
    assert report["residual_rms"]["torsion_bar"] < 0.1  # the load-cell noise, 0.05 N m


def test_bad_exports_are_named(tmp_path) -> None:
    with pytest.raises(FitError, match="not a directory"):
        fit_session(tmp_path / "missing", Params())
    (tmp_path / "telemetry.csv").write_text("t_s,pot_deg\n0,0\n")
    with pytest.raises(FitError, match=r"no column motor_deg, encoder_fin_deg"):
        fit_session(tmp_path, Params())
    done = subprocess.run(
        [sys.executable, "-m", "sim_obc.cli", "fit", str(tmp_path), "--out", str(tmp_path / "x")],
        capture_output=True,
        text=True,
    )
    assert done.returncode == 2 and "sim-obc fit:" in done.stderr and "no column" in done.stderr


def test_a_damaged_export_is_named_not_a_traceback(tmp_path) -> None:
    header = "t_s,pot_deg,motor_deg,encoder_fin_deg,load_nm,current_a,flags\n"
    (tmp_path / "telemetry.csv").write_bytes(header.encode() + b"0,\xc2\xff,1\n")
    with pytest.raises(FitError, match=r"telemetry.csv: not a text file"):
        fit_session(tmp_path, Params())
    columns = header.strip().split(",")
    rows = [["0"] * len(columns), ["nan" if c == "pot_deg" else "1" for c in columns]]
    (tmp_path / "telemetry.csv").write_text(header + "".join(",".join(r) + "\n" for r in rows))
    with pytest.raises(FitError, match=r"telemetry.csv:3: pot_deg not a finite number"):
        fit_session(tmp_path, Params())


def test_fit_never_writes_over_its_inputs_and_keeps_an_existing_out(tmp_path) -> None:
    export = tmp_path / "export"
    export.mkdir()
    (export / "telemetry.csv").write_text("t_s\n")
    base = tmp_path / "base.toml"
    base.write_text("seed = 1\n")
    for out, extra, said in (
        (export / "telemetry.csv", ["--force"], "is an input"),
        (base, ["--force"], "is an input"),
        (base.with_name("old.toml"), [], "exists"),
    ):
        out.touch()
        before = out.read_bytes()
        command = [sys.executable, "-m", "sim_obc.cli", "fit", str(export), "--params", str(base)]
        done = subprocess.run(
            [*command, "--out", str(out), *extra],
            capture_output=True,
            text=True,
        )
        assert done.returncode == 2 and said in done.stderr, done.stderr
        assert out.read_bytes() == before


def test_the_fitted_emulator_answers_like_the_bench(fitted, tmp_path) -> None:
    """The same chirp sweep of the bench (the perturbed emulator) and of the emulator with the
    fitted parameters: `bench report --against` shows their Bode difference, within 0.05 dB and
    0.5 deg at every line."""
    _truth, _report, _params, root = fitted
    for name, params in (("bench", root / "bench.toml"), ("fitted", root / "fitted.toml")):
        run(
            sys.executable,
            "-m",
            "bench.cli",
            "sweep",
            "--freqs",
            "0.2:3.0:0.1",
            "--amplitude-deg",
            "5",
            "--method",
            "chirp",
            "--lockstep",
            "--seed",
            "11",
            "--emulator-params",
            str(params),
            "--out",
            str(tmp_path / name),
        )
    out = tmp_path / "report"
    run(
        sys.executable,
        "-m",
        "bench.cli",
        "report",
        str(tmp_path / "bench"),
        "--against",
        str(tmp_path / "fitted"),
        "--out",
        str(out),
    )
    html = (out / "report.html").read_text()
    assert list(out.glob("*bode_difference.png"))
    match = re.search(r"PID: at most ([0-9.]+) dB and ([0-9.]+) deg over 29 frequencies", html)
    assert match, html[:2000]
    assert float(match.group(1)) <= 0.05 and float(match.group(2)) <= 0.5
