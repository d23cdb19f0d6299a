"""Soak: an hour of simulated 500 Hz telemetry, setpoints streamed and everything recorded, in
one session (sine tests back to back against the embedded emulator in lockstep). Targets: zero
frames lost, resident memory growth of the bench (client and link engine) under 10 MB, from the
end of the warm-up (the first fifth of the tests) to the end.

    python benchmarks/soak.py                  # one hour of OBC time (about 12 min here)
    python benchmarks/soak.py --duration-s 120 # CI's short run (tests/faults/test_soak.py)

Last line: ``soak_simulated_s=<x> tests=<n> frames_lost=<n> run_frames_missing=<n>
late_setpoints=<n> client_rss_growth_mb=<x> engine_rss_growth_mb=<x> soak_rss_growth_mb=<x>``.
The scenario itself is ``tests/faults/scenarios.py:soak`` (the suite runs it too).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from faults.scenarios import soak  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration-s", type=float, default=3600.0, help="OBC time, s")
    parser.add_argument("--test-s", type=int, default=60, help="length of each sine test, s")
    args = parser.parse_args()
    if not args.duration_s > 0 or args.test_s < 1:
        parser.error("--duration-s must be > 0 and --test-s >= 1")
    with tempfile.TemporaryDirectory(prefix="afc-soak-") as workdir:
        figures = soak(Path(workdir), duration_s=args.duration_s, test_s=args.test_s)
    if figures.exit_code != 0:
        print(figures.stderr, file=sys.stderr)
    print(
        f"{figures.tests} tests, {figures.simulated_s:.0f} s of OBC time in {figures.wall_s:.0f} s"
        f" ({figures.rss_samples} memory samples of each process); bench exit {figures.exit_code}"
    )
    print(
        f"soak_simulated_s={figures.simulated_s:.0f} tests={figures.tests} "
        f"frames_lost={figures.frames_lost} run_frames_missing={figures.run_frames_missing} "
        f"late_setpoints={figures.late_setpoints} "
        f"client_rss_growth_mb={figures.client_rss_growth_mb:.1f} "
        f"engine_rss_growth_mb={figures.engine_rss_growth_mb:.1f} "
        f"soak_rss_growth_mb={figures.rss_growth_mb:.1f}"
    )
    return 0 if figures.exit_code == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
