"""The paper's full campaign (square waves, then the 30-frequency sweep for both controllers)
against the emulated OBC over a pty, in lockstep, recorded and analysed as a user runs it:

    bench run campaigns/paper.toml --lockstep --out DIR

Prints the wall time and the effective real-time factor (simulated seconds of tests per wall
second). Target: the whole campaign in under 60 s. Last line:
``sweep_wall_s=<x> realtime_factor=<x>``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.campaign import campaign_duration_s, load_campaign

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--campaign", type=Path, default=ROOT / "campaigns" / "paper.toml")
    args = parser.parse_args()
    campaign = load_campaign(args.campaign)
    simulated_s = campaign_duration_s(campaign)
    with tempfile.TemporaryDirectory(prefix="afc-sweep-") as tmp:
        out = Path(tmp) / "paper"
        start = time.perf_counter()
        done = subprocess.run(
            [
                sys.executable,
                "-m",
                "bench.cli",
                "run",
                str(args.campaign),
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
            sys.exit(f"bench run failed ({done.returncode}):\n{done.stderr[-2000:]}")
        results = json.loads((out / "results.json").read_text())
        rows = (out / "frequency_response.csv").read_text().splitlines()
        session_mb = (out / "session.mcap").stat().st_size / 1e6
    print(
        f"campaign {campaign.name}: {len(results['tests'])} test entries, "
        f"{len(rows) - 1} frequency-response rows, session {session_mb:.1f} MB, "
        f"verdict {'pass' if results['passed'] else 'FAIL'}"
    )
    print(f"simulated {simulated_s:.1f} s of tests in {wall_s:.1f} s of wall time")
    print(f"sweep_wall_s={wall_s:.2f} realtime_factor={simulated_s / wall_s:.2f}")


if __name__ == "__main__":
    main()
