"""Frequency response three ways against the emulated OBC in lockstep: the paper's stepped
sine, a periodic logarithmic chirp and a Schroeder multisine (``bench sweep --method``), both
controllers, at 5 deg over 0.2-3 Hz (the paper's 0.1 Hz grid), as a user runs them:

    bench sweep --freqs 0.2:3.0:0.1 --amplitude-deg 5 --compare --method M --lockstep --out DIR

Prints, per method, the OBC seconds the sweeps took (both controllers, returns to rest
included), the wall seconds, and the largest disagreement with the stepped sine over both
controllers and every line (|delta magnitude| dB, |delta phase| deg, and how many lines were
flagged for a coherence below 0.9). Target (issue 13): within 0.2 dB and 2 deg using at most a
fifth of the stepped sine's OBC time. Last line:
``stepped_obc_s=<x> chirp_obc_s=<x> multisine_obc_s=<x> max_delta_db=<x> max_delta_deg=<x>``
(the largest over the two broadband methods; each method's own figures are on its line).
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def run_sweep(out: Path, method: str, freqs: str, amplitude_deg: float) -> float:
    start = time.perf_counter()
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "bench.cli",
            "sweep",
            "--freqs",
            freqs,
            "--amplitude-deg",
            f"{amplitude_deg:g}",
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
    )
    wall_s = time.perf_counter() - start
    if done.returncode not in (0, 1):
        sys.exit(
            f"bench sweep --method {method} failed ({done.returncode}):\n{done.stderr[-2000:]}"
        )
    return wall_s


def rows(out: Path) -> dict[tuple[str, float], dict[str, str]]:
    with (out / "frequency_response.csv").open() as handle:
        return {(r["controller"], round(float(r["freq_hz"]), 6)): r for r in csv.DictReader(handle)}


def obc_time_s(out: Path) -> float:
    results = json.loads((out / "results.json").read_text())
    (test,) = results["tests"]
    return sum(result["obc_time_s"] for result in test["controllers"].values())


def disagreement(
    stepped: dict[tuple[str, float], dict[str, str]], other: dict[tuple[str, float], dict[str, str]]
) -> tuple[float, float, int]:
    """Largest |delta mag| dB and |delta phase| deg (wrapped) at the common lines, and how many
    of the other's lines were flagged for a low coherence."""
    db = deg = 0.0
    for key, row in other.items():
        ref = stepped[key]
        db = max(db, abs(float(row["mag_db"]) - float(ref["mag_db"])))
        delta = (float(row["phase_deg"]) - float(ref["phase_deg"]) + 180.0) % 360.0 - 180.0
        deg = max(deg, abs(delta))
    flagged = sum(row["low_coherence"] == "True" for row in other.values())
    return db, deg, flagged


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--freqs", default="0.2:3.0:0.1")
    parser.add_argument("--amplitude-deg", type=float, default=5.0)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="afc-frf-") as tmp:
        results = {}
        for method in ("stepped", "chirp", "multisine"):
            out = Path(tmp) / method
            wall_s = run_sweep(out, method, args.freqs, args.amplitude_deg)
            results[method] = (rows(out), obc_time_s(out), wall_s)
    stepped_rows, stepped_obc, stepped_wall = results["stepped"]
    print(f"method=stepped obc_s={stepped_obc:.2f} wall_s={stepped_wall:.1f}")
    worst_db = worst_deg = 0.0
    for method in ("chirp", "multisine"):
        method_rows, obc_s, wall_s = results[method]
        db, deg, flagged = disagreement(stepped_rows, method_rows)
        worst_db, worst_deg = max(worst_db, db), max(worst_deg, deg)
        print(
            f"method={method} obc_s={obc_s:.2f} wall_s={wall_s:.1f} "
            f"obc_time_ratio={obc_s / stepped_obc:.3f} max_delta_db={db:.3f} "
            f"max_delta_deg={deg:.3f} low_coherence_lines={flagged}"
        )
    print(
        f"stepped_obc_s={stepped_obc:.2f} chirp_obc_s={results['chirp'][1]:.2f} "
        f"multisine_obc_s={results['multisine'][1]:.2f} max_delta_db={worst_db:.3f} "
        f"max_delta_deg={worst_deg:.3f}"
    )


if __name__ == "__main__":
    main()
