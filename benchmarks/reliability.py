"""The fault matrix's figures (issue 10), each scenario run end to end with the ``bench`` and
``sim-obc`` commands as the suite runs them (``tests/faults/scenarios.py``), more often:

* line faults: a lockstep sweep with bit errors both ways (BER 1e-4) against the fault-free
  sweep, for several seeds: corrupted frames accepted, the largest magnitude and phase change;
* link loss: the link engine frozen (SIGSTOP) mid-run and a cable pull mid-run: the time from
  the OBC's last valid frame to the watchdog's disarm (its own record) and to zero current, and
  from the port's return to the bench's reconnection;
* kill -9 of the link engine at ten random moments, then ``bench recover``: the data lost;
* fuzzing: ``fuzz/fuzz_decoder.py`` (1,000,000 inputs), ``fuzz_campaign.py``,
  ``fuzz_session.py``: inputs run and exceptions escaped;
* soak: an hour of OBC time recorded (``benchmarks/soak.py``): resident memory growth.

    python benchmarks/reliability.py               # everything (about 45 min here: the decoder
                                                   # fuzz alone is 16 min of CPU; needs .[fuzz])
    python benchmarks/reliability.py --quick       # fewer trials, a short soak and fuzz

Last line: ``corrupted_accepted=<n> sweep_max_delta_db=<x> sweep_max_delta_deg=<x>
watchdog_ms=<x> reconnect_s=<x> kill9_max_loss_s=<x> fuzz_inputs=<n> fuzz_escapes=<n>
soak_rss_growth_mb=<x>``. Targets: 0, <= 0.2, <= 2, <= 100, <= 2, <= 1, >= 1e6, 0, < 10.
"""

from __future__ import annotations

import argparse
import random
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from faults.scenarios import (  # noqa: E402
    cable_pull_mid_run,
    frozen_bench,
    kill9_engine_at_random,
    soak,
    sweep_under_line_faults,
)

FUZZ_TARGETS = (
    ("fuzz_decoder.py", 1_000_000),
    ("fuzz_campaign.py", 20_000),
    ("fuzz_session.py", 2_000),
)


def run_fuzz(script: str, runs: int) -> tuple[int, int]:
    """(inputs run, escapes) from a fuzz target's last line."""
    done = subprocess.run(
        [sys.executable, str(ROOT / "fuzz" / script), f"-runs={runs}"],
        capture_output=True, text=True, cwd=ROOT,
    )  # fmt: skip
    lines = (done.stdout + done.stderr).strip().splitlines()
    found = [re.search(r"fuzz_inputs=(\d+) fuzz_escapes=(\d+)", line) for line in lines]
    figures = [m for m in found if m]
    if not figures:
        raise RuntimeError(f"{script}: no figures (exit {done.returncode}): {lines[-5:]}")
    return int(figures[-1].group(1)), int(figures[-1].group(2))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer trials, short soak and fuzz")
    parser.add_argument("--soak-s", type=float, default=None, help="soak length, s of OBC time")
    args = parser.parse_args()
    seeds = (3,) if args.quick else (3, 4, 5)
    trips = 1 if args.quick else 3
    kills = 3 if args.quick else 10
    soak_s = args.soak_s or (120.0 if args.quick else 3600.0)
    fuzz_scale = 0.02 if args.quick else 1.0
    started = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="afc-reliability-") as tmp:
        workdir = Path(tmp)

        def fresh(name: str) -> Path:
            path = workdir / name
            path.mkdir()
            return path

        sweeps = [sweep_under_line_faults(fresh(f"sweep-{seed}"), seed=seed) for seed in seeds]
        for s in sweeps:
            print(
                f"sweep under BER 1e-4 both ways: {s.corrupted_to_pc} frames corrupted to the PC "
                f"({s.bench_frames_lost} counted lost, {s.corrupted_accepted} accepted), "
                f"{s.corrupted_to_obc} to the OBC ({s.obc_frames_lost} counted); "
                f"{s.points_saying_lost}/{s.points} points say they lost data; "
                f"delta {s.max_delta_db:.4f} dB {s.max_delta_deg:.3f} deg; "
                f"{s.command_repeats} commands sent again"
            )
        frozen = [frozen_bench(fresh(f"frozen-{k}")) for k in range(trips)]
        pulls = [cable_pull_mid_run(fresh(f"pull-{k}")) for k in range(trips)]
        for trip in frozen:
            print(
                f"engine frozen 0.4 s mid-run: watchdog {trip.watchdog_ms:.0f} ms, zero current "
                f"{trip.zero_current_ms:.1f} ms after the last frame; test stopped: "
                f"{not trip.test_passed} ({trip.fault_in_results}), exit {trip.exit_code}"
            )
        for pull in pulls:
            print(
                f"cable pulled mid-run for {pull.outage_s:.2f} s: the OBC's watchdog tripped "
                f"{pull.watchdog_ms:.1f} ms after its last valid frame (its fault log); "
                f"reconnected {pull.reconnect_s:.2f} s after the port returned; gap marked "
                f"{pull.gap_marked_s:.2f} s; test stopped: {not pull.test_passed}"
            )
        rng = random.Random(20261215)
        killed = [kill9_engine_at_random(fresh(f"kill-{k}"), rng) for k in range(kills)]
        for trial in killed:
            print(
                f"kill -9 of the engine {trial.killed_after_s:.2f} s in: recovered "
                f"{trial.recovered}, {trial.telemetry_frames} samples, lost {trial.lost_s:.2f} s"
            )
        fuzz_inputs = fuzz_escapes = 0
        for script, runs in FUZZ_TARGETS:
            inputs, escapes = run_fuzz(script, max(100, int(runs * fuzz_scale)))
            print(f"fuzz {script}: {inputs} inputs, {escapes} escaped")
            fuzz_inputs += inputs if script == "fuzz_decoder.py" else 0
            fuzz_escapes += escapes
        soaked = soak(fresh("soak"), duration_s=soak_s)
        print(
            f"soak: {soaked.tests} tests, {soaked.simulated_s:.0f} s of OBC time in "
            f"{soaked.wall_s:.0f} s; frames lost {soaked.frames_lost}, missing in runs "
            f"{soaked.run_frames_missing}; RSS growth client {soaked.client_rss_growth_mb:.1f} MB,"
            f" engine {soaked.engine_rss_growth_mb:.1f} MB"
        )
    # the watchdog's figure: its last valid frame to the disarm (the OBC's own record); the
    # current's decay to zero after it is in the lines above
    watchdog_ms = max(max(t.watchdog_ms for t in frozen), max(pull.watchdog_ms for pull in pulls))
    print(f"({time.monotonic() - started:.0f} s)")
    print(
        f"corrupted_accepted={sum(s.corrupted_accepted for s in sweeps)} "
        f"sweep_max_delta_db={max(s.max_delta_db for s in sweeps):.4f} "
        f"sweep_max_delta_deg={max(s.max_delta_deg for s in sweeps):.3f} "
        f"watchdog_ms={watchdog_ms:.1f} "
        f"reconnect_s={max(p.reconnect_s for p in pulls):.2f} "
        f"kill9_max_loss_s={max(k.lost_s for k in killed):.2f} "
        f"fuzz_inputs={fuzz_inputs} fuzz_escapes={fuzz_escapes} "
        f"soak_rss_growth_mb={soaked.rss_growth_mb:.1f}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
