"""Real-time runs on a busy laptop: no late setpoint, no watchdog fault, no lost frame, whatever
the client (UI or CLI) process does.

Ten 1x real-time runs (a 10 s, 10 deg, 1 Hz sine) against the embedded emulator, in four
conditions, each in a fresh client process:

* ``quiet``: nothing else running;
* ``cpu``: beside two CPU-bound processes (``while True: pass``);
* ``gil``: the client's main thread blocked by a pure-Python busy loop for 500 ms every 2 s (the
  runs go from a worker thread, as the UI runs them);
* ``sigstop``: the client process frozen outright (SIGSTOP, SIGCONT 500 ms later, every 2 s).

Each condition ends with E-STOP trials: a sine streams, E-STOP is sent at a random moment, and the
time from the client's request to the OBC's ACK is measured (the engine stamps the ACK on the same
monotonic clock), then Reset. Late setpoints are the OBC's own count; watchdog faults are the
OBC's FAULT frames; frames lost are telemetry frames missing from a run plus sequence gaps in
either direction; the worst host stall is the engine's stall monitor over the runs (recorded
per second in the session's link health). Emulator overruns (the emulated OBC itself starved
of CPU and catching up, which no host lead can cover) are reported beside each condition.

Last line: ``late_setpoints=<n> watchdog_faults=<n> frames_lost=<n> worst_host_stall_ms=<x>
estop_ack_p99_ms=<x>``. Targets: 0, 0, 0 in every condition; E-STOP p99 < 20 ms.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

CONDITIONS = ("quiet", "cpu", "gil", "sigstop")
FREEZE_EVERY_S, FREEZE_FOR_S = 2.0, 0.5


# ---------------------------------------------------------------------------- the client


def client(condition: str, runs: int, duration_s: float, estops: int, out_dir: Path) -> dict:
    import protocol as p
    from bench.errors import EStopError, ObcFaultError
    from bench.runner import BenchSession, SessionOptions, run_waveform
    from bench.sessionfile.reader import read_session
    from bench.setpoints import Sine

    results: dict = {"condition": condition, "late_setpoints": 0, "watchdog_faults": 0}
    results.update(frames_missing=0, runs=0, estop_ack_ms=[], errors=[])
    done = threading.Event()

    def work(session: BenchSession) -> None:
        link = session.link
        config = link.config_report.config()
        sine = Sine(amplitude_deg=10.0, freq_hz=1.0, cycles=round(duration_s))
        for k in range(runs):
            try:
                run = run_waveform(session, f"sine-{k + 1}", sine, config)
            except ObcFaultError as error:  # counted from the OBC's FAULT frames below
                results["errors"].append(str(error))
                link.reset(operator="benchmark reset after a fault")
                continue
            summary = run.summary()  # a bench.results.RunRecord
            results["late_setpoints"] += summary.late_setpoints
            results["frames_missing"] += summary.telemetry_frames_missing
            results["runs"] += 1
        results["runs_end_ns"] = time.time_ns()
        long_sine = Sine(amplitude_deg=5.0, freq_hz=0.5, cycles=20)
        for _trial in range(estops):

            def stream() -> None:
                try:
                    run_waveform(session, "estop-trial", long_sine, config)
                except EStopError:  # the e-stop ends it, as it should
                    pass

            runner = threading.Thread(target=stream)
            runner.start()
            deadline = time.monotonic() + 10
            while link.state != p.ObcState.ARMED and time.monotonic() < deadline:
                time.sleep(0.01)
            time.sleep(random.uniform(0.3, 1.5))
            ack = link.estop(operator="benchmark E-STOP").result(5.0, "E-STOP")
            results["estop_ack_ms"].append(ack.latency_ms)
            runner.join(30)
            link.reset(operator="benchmark reset")
        done.set()

    options = SessionOptions(out_dir=out_dir, seed=1)
    with BenchSession(options) as session:
        results["runs_start_ns"] = time.time_ns()
        worker = threading.Thread(target=work, args=(session,), daemon=True)
        worker.start()
        next_block = time.monotonic() + FREEZE_EVERY_S
        while not done.wait(0.01):
            if condition == "gil" and time.monotonic() >= next_block:
                end = time.monotonic() + FREEZE_FOR_S
                while time.monotonic() < end:  # pure Python: the GIL is held, but for switches
                    pass
                next_block += FREEZE_EVERY_S
            if not worker.is_alive():
                break
        worker.join()
        health = session.link.health.last
        faults = session.link.faults
    session_file = read_session(out_dir / "session.mcap")
    results["watchdog_faults"] = sum(1 for f in faults if f.code == p.FaultCode.WATCHDOG)
    results["faults"] = [p.FaultCode(f.code).name for f in faults]
    stalls = [
        m.data.get("host_stall_max_ms") or 0.0
        for m in session_file.messages("/link/health")
        if results["runs_start_ns"] <= m.data["host_time_ns"] <= results["runs_end_ns"] + 1e9
    ]
    results["worst_host_stall_ms"] = max(stalls, default=0.0)
    results["obc_overruns"] = int(health.get("obc_overruns") or 0)  # the emulator fell behind
    results["frames_lost"] = results["frames_missing"] + int(
        (health.get("rx_frames_lost") or 0) + (health.get("obc_frames_lost") or 0)
    )
    return results


# ---------------------------------------------------------------------------- the driver


def run_condition(condition: str, args: argparse.Namespace, root: Path) -> dict:
    hogs = []
    if condition == "cpu":
        hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
    out = root / condition
    command = [
        sys.executable,
        __file__,
        "--client",
        condition,
        "--runs",
        str(args.runs),
        "--duration-s",
        str(args.duration_s),
        "--estops",
        str(args.estops),
        "--out",
        str(out),
    ]
    child = subprocess.Popen(command, stdout=subprocess.PIPE, text=True)
    try:
        if condition == "sigstop":
            while child.poll() is None:
                time.sleep(FREEZE_EVERY_S - FREEZE_FOR_S)
                if child.poll() is not None:
                    break
                os.kill(child.pid, signal.SIGSTOP)
                time.sleep(FREEZE_FOR_S)
                os.kill(child.pid, signal.SIGCONT)
        stdout, _ = child.communicate(timeout=3600)
    finally:
        for hog in hogs:
            hog.kill()
        if child.poll() is None:
            os.kill(child.pid, signal.SIGCONT)
            child.kill()
    if child.returncode != 0:
        raise SystemExit(f"{condition}: the client failed (exit {child.returncode})")
    return json.loads(stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=10, help="runs per condition")
    parser.add_argument("--duration-s", type=float, default=10.0, help="length of each run")
    parser.add_argument("--estops", type=int, default=10, help="E-STOP trials per condition")
    parser.add_argument("--conditions", default=",".join(CONDITIONS))
    parser.add_argument("--keep", type=Path, help="keep the sessions in this directory")
    parser.add_argument("--client", choices=CONDITIONS, help=argparse.SUPPRESS)
    parser.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.client:
        print(json.dumps(client(args.client, args.runs, args.duration_s, args.estops, args.out)))
        return
    conditions = [c for c in args.conditions.split(",") if c]
    rows = []
    with tempfile.TemporaryDirectory(prefix="afc-realtime-") as scratch:
        root = args.keep or Path(scratch)
        for condition in conditions:
            row = run_condition(condition, args, Path(root))
            rows.append(row)
            acks = row["estop_ack_ms"]
            print(
                f"{condition:8s} runs={row['runs']} late_setpoints={row['late_setpoints']} "
                f"watchdog_faults={row['watchdog_faults']} frames_lost={row['frames_lost']} "
                f"worst_host_stall_ms={row['worst_host_stall_ms']:.1f} "
                f"estop_ack_ms=p50 {np.percentile(acks or [0], 50):.1f} max {max(acks or [0]):.1f} "
                f"emulator_overruns={row['obc_overruns']}",
                flush=True,
            )
    acks = [ms for row in rows for ms in row["estop_ack_ms"]]
    print(
        f"late_setpoints={sum(r['late_setpoints'] for r in rows)} "
        f"watchdog_faults={sum(r['watchdog_faults'] for r in rows)} "
        f"frames_lost={sum(r['frames_lost'] for r in rows)} "
        f"worst_host_stall_ms={max(r['worst_host_stall_ms'] for r in rows):.1f} "
        f"estop_ack_p99_ms={np.percentile(acks or [np.nan], 99):.1f}"
    )


if __name__ == "__main__":
    main()
