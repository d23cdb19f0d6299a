"""Broadband frequency response (``bench sweep --method chirp|multisine``) against the paper's
stepped sine, end to end on the embedded emulator in lockstep: 5 deg (below the fin's rate limit
to 4.5 Hz), 0.2-3 Hz on the paper's 0.1 Hz grid, PID and modified PID."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.e2e

FREQS = "0.2:3.0:0.1"
TARGET_DB, TARGET_DEG, TARGET_TIME_RATIO = 0.2, 2.0, 0.2


def sweep(out: Path, method: str) -> Path:
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "bench.cli",
            "sweep",
            "--freqs",
            FREQS,
            "--amplitude-deg",
            "5",
            "--compare",
            "--method",
            method,
            "--lockstep",
            "--seed",
            "1",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    return out


@pytest.fixture(scope="module")
def sweeps(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("frf")
    return {m: sweep(root / m, m) for m in ("stepped", "chirp", "multisine")}


def rows(out: Path) -> list[dict[str, str]]:
    with (out / "frequency_response.csv").open() as handle:
        return list(csv.DictReader(handle))


def obc_time_s(out: Path, controller: str) -> float:
    (test,) = json.loads((out / "results.json").read_text())["tests"]
    return test["controllers"][controller]["obc_time_s"]


def deltas(stepped: Path, other: Path, controller: str) -> tuple[float, float]:
    reference = {r["freq_hz"]: r for r in rows(stepped) if r["controller"] == controller}
    mine = [r for r in rows(other) if r["controller"] == controller]
    assert sorted(r["freq_hz"] for r in mine) == sorted(reference)  # the same 29 lines
    db = max(abs(float(r["mag_db"]) - float(reference[r["freq_hz"]]["mag_db"])) for r in mine)
    deg = max(
        abs((float(r["phase_deg"]) - float(reference[r["freq_hz"]]["phase_deg"]) + 180) % 360 - 180)
        for r in mine
    )
    return db, deg


def check_agreement(sweeps: dict[str, Path], method: str, controller: str) -> None:
    out = sweeps[method]
    mine = [r for r in rows(out) if r["controller"] == controller]
    assert {r["method"] for r in mine} == {method}
    assert all(float(r["coherence"]) >= 0.9 and r["low_coherence"] == "False" for r in mine)
    ratio = obc_time_s(out, controller) / obc_time_s(sweeps["stepped"], controller)
    assert ratio <= TARGET_TIME_RATIO, ratio
    db, deg = deltas(sweeps["stepped"], out, controller)
    assert db <= TARGET_DB and deg <= TARGET_DEG, (method, controller, db, deg)


@pytest.mark.parametrize("controller", ["pid", "mpid"])
def test_chirp_agrees_with_the_stepped_sine_in_a_fifth_of_the_time(sweeps, controller):
    check_agreement(sweeps, "chirp", controller)


def test_multisine_agrees_with_the_stepped_sine_for_the_modified_pid(sweeps):
    check_agreement(sweeps, "multisine", "mpid")


@pytest.mark.xfail(
    strict=True,
    reason="measured 0.37 dB / 3.2 deg at 0.2-0.4 Hz: each of the 29 lines is 0.73 deg, and "
    "the Coulomb friction droop of the PID loop depends on the amplitude (a describing "
    "function), so the multisine's best linear approximation is not the 5 deg sine's",
)
def test_multisine_agrees_with_the_stepped_sine_for_the_pid(sweeps):
    check_agreement(sweeps, "multisine", "pid")


def test_stepped_sweep_keeps_its_columns_with_method_and_no_coherence(sweeps):
    stepped = rows(sweeps["stepped"])
    assert len(stepped) == 58 and {r["method"] for r in stepped} == {"stepped"}
    assert all(r["coherence"] == "nan" and r["low_coherence"] == "False" for r in stepped)
    (test,) = json.loads((sweeps["stepped"] / "results.json").read_text())["tests"]
    assert test["sweep"]["method"] == "stepped"


def test_broadband_results_and_report(sweeps, tmp_path):
    (test,) = json.loads((sweeps["chirp"] / "results.json").read_text())["tests"]
    assert test["sweep"]["method"] == "chirp"
    pid = test["controllers"]["pid"]
    assert pid["method"] == "chirp" and len(pid["runs"]) == 1
    assert pid["runs"][0]["waveform"]["kind"] == "periodic_chirp"
    assert all(point["coherence"] > 0.9 for point in pid["fin"]["points"])
    done = subprocess.run(
        [sys.executable, "-m", "bench.cli", "report", str(sweeps["chirp"]), "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    html = (tmp_path / "report.html").read_text()
    assert "chirp" in html
    assert len(list(tmp_path.glob("*.png"))) >= 3  # magnitude, phase, Bode
