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


@pytest.mark.parametrize("controller", ["pid", "mpid"])
def test_multisine_agrees_with_the_stepped_sine_in_a_fifth_of_the_time(sweeps, controller):
    """The sweep's multisine: the chirp's band and spectrum, falling, at the level of a 5 deg
    sine (PID 0.13 dB / 1.94 deg at 0.2 Hz, the closest to a limit here)."""
    check_agreement(sweeps, "multisine", controller)
