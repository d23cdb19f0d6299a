"""What the terminal UI costs: the real program, drawing to a real pseudo-terminal at 160x48,
idle and while a 1 Hz, 10 deg sine runs for 60 s at 1x with 500 Hz telemetry recorded.

The UI runs in a child process whose stdin/stdout are the slave side of a pty sized 160x48
(Textual's own driver writes every frame to it as to a terminal); this process reads and
discards what it draws. The child measures its own CPU (``time.process_time``) over an idle
window and over the run, and reads the link engine's (and the emulator's) from /proc beside it.

* ``tui_cpu_pct``: the UI process, % of one core, while the sine runs;
* ``idle_cpu_pct``: the same with no test (the OBC streaming, the trace moving);
* ``refresh_hz``: redraws of the trace per second while the sine runs: the plot's rows rebuilt
  from new telemetry and found to differ from those on screen, so repainted in the next frame
  (rows that did not change are not sent again; a rebuild that changed nothing is not counted);
* ``frames_lost``: telemetry frames missing from the run (its own count) plus frames the link
  lost during the run plus rows the UI's ring reader missed.

Also printed: the host's speed just before and after (``host_gauge_s``), since the CPU figures
of a shared machine move with it (by 2x within a day here).

Last line: ``tui_cpu_pct=<x> idle_cpu_pct=<x> refresh_hz=<x> frames_lost=<n>``. Targets: at
most 20 % running and 10 % idle, at least 15 refreshes a second, 0 frames lost.

    .venv/bin/python benchmarks/tui_load.py [--idle-s 20] [--run-s 60] [--profile out.txt]
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import fcntl
import json
import math
import os
import pty
import select
import struct
import subprocess
import sys
import tempfile
import termios
import time
from pathlib import Path

COLUMNS, ROWS = 160, 48
CLOCK_TICKS = os.sysconf("SC_CLK_TCK")


def proc_cpu_s(pid: int) -> float:
    """User + system CPU of a process so far, s (0 if it is gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / CLOCK_TICKS


def children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").glob("*/children"):
        try:
            out += [int(c) for c in task.read_text().split()]
        except OSError:
            pass
    return out


# ---------------------------------------------------------------------------- the child (UI)


def child(args: argparse.Namespace) -> None:
    from textual.widgets import Input

    import protocol as p
    from bench.runner import SessionOptions
    from bench.tui.app import BenchApp

    out_dir = Path(args.out_dir)
    result: dict = {}
    profiler = None
    if args.profile:  # the measured windows only (idle and the run), not the start-up
        from pyinstrument import Profiler  # pip install pyinstrument (not a project dependency)

        profiler = Profiler(interval=0.005, async_mode="disabled")

    class LoadApp(BenchApp):
        def on_mount(self) -> None:  # Textual calls BenchApp.on_mount too (every class's)
            self.run_worker(self.script(), group="benchmark")

        def sample(self) -> dict:
            session = self.session
            engine = session.client.process.pid if session and session.client.process else 0
            emulators = children(engine) if engine else []
            health = self.link.health.last if self.link else {}
            return {
                "wall": time.monotonic(),
                "cpu": time.process_time(),
                "engine": proc_cpu_s(engine) if engine else 0.0,
                "emulator": sum(proc_cpu_s(pid) for pid in emulators),
                "builds": self.view.trace_plot.builds,
                "repaints": self.view.trace_plot.repaints,
                "polls": self.polls,
                "rx_lost": int(health.get("rx_frames_lost", 0) or 0),
                "rows_lost": self.rows_lost,
            }

        async def script(self) -> None:
            while self.trace is None:
                if self.open_error:
                    result["error"] = self.open_error
                    self.exit(3)
                    return
                await asyncio.sleep(0.1)
            await asyncio.sleep(args.warmup_s)
            if profiler is not None:
                profiler.start()
            idle0 = self.sample()
            await asyncio.sleep(args.idle_s)
            idle1 = self.sample()
            if profiler is not None:
                profiler.stop()
            form = self.view.form
            self.view.query_one("#wave-sine").value = True  # type: ignore[attr-defined]
            for name, value in (("amplitude", "10"), ("freq", "1"), ("cycles", str(args.run_s))):
                form.query_one(f"#{name}", Input).value = value
            await asyncio.sleep(0.5)
            self.action_start()
            while self.link.state != p.ObcState.ARMED:
                await asyncio.sleep(0.05)
            if profiler is not None:
                profiler.start()
            run0 = self.sample()
            # the sine's own 60 s (the return to rest and the analysis after it excluded)
            while self.running is not None and time.monotonic() - run0["wall"] < args.run_s:
                await asyncio.sleep(0.05)
            run1 = self.sample()
            if profiler is not None:
                profiler.stop()
            while self.running is not None:
                await asyncio.sleep(0.1)
            await asyncio.sleep(0.5)
            entry = self.book.entries[-1] if self.book.entries else None
            result.update(
                idle=[idle0, idle1],
                run=[run0, run1],
                missing=entry.run.telemetry_frames_missing if entry and entry.run else -1,
                late=entry.run.late_setpoints if entry and entry.run else -1,
                error=entry.error if entry else "no test",
                passed=bool(entry and entry.passed),
            )
            await self.action_quit()

    if os.environ.get("TUI_LOAD_STACKS"):  # debugging a hang: every thread's stack, later
        import faulthandler

        stacks = open(os.environ["TUI_LOAD_STACKS"], "w")  # open until the process ends
        faulthandler.dump_traceback_later(args.idle_s + args.run_s + 40, file=stacks)
    app = LoadApp(SessionOptions(speed=1.0, out_dir=out_dir))
    try:
        app.run()
    finally:
        app.close_session()
        if profiler is not None:
            if profiler.is_running:
                profiler.stop()
            Path(args.profile).write_text(profiler.output_text(unicode=True, show_all=True))
    Path(args.result).write_text(json.dumps(result))


# ---------------------------------------------------------------------------- the parent


def host_gauge_s() -> float:
    """Wall time of a fixed pure-Python loop (10 million additions), best of 3: how fast this
    machine runs Python just now. Shared and virtual machines vary by 2x or more from hour to
    hour, and every CPU figure here scales with it; printed beside them to read them by."""
    best = math.inf
    for _ in range(3):
        start = time.perf_counter()
        total = 0
        for i in range(10_000_000):
            total += i
        best = min(best, time.perf_counter() - start)
    return best


def parent(args: argparse.Namespace) -> int:
    gauge_before_s = host_gauge_s()
    with tempfile.TemporaryDirectory(prefix="tui-load-") as folder:
        result_path = Path(folder) / "result.json"
        master, slave = pty.openpty()
        fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", ROWS, COLUMNS, 0, 0))
        command = [
            sys.executable,
            __file__,
            "--child",
            "--result",
            str(result_path),
            "--out-dir",
            str(Path(folder) / "out"),
            "--idle-s",
            str(args.idle_s),
            "--run-s",
            str(args.run_s),
            "--warmup-s",
            str(args.warmup_s),
        ]
        if args.profile:
            command += ["--profile", str(Path(args.profile).resolve())]
        env = {**os.environ, "TERM": "xterm-256color", "COLORTERM": "truecolor"}
        env.update(COLUMNS=str(COLUMNS), LINES=str(ROWS))
        process = subprocess.Popen(
            command, stdin=slave, stdout=slave, stderr=slave, env=env, start_new_session=True
        )
        os.close(slave)
        drawn = 0
        deadline = time.monotonic() + args.idle_s + args.run_s + 180
        with contextlib.ExitStack() as stack:
            keep = stack.enter_context(open(args.keep_output, "wb")) if args.keep_output else None
            while process.poll() is None and time.monotonic() < deadline:
                ready, _, _ = select.select([master], [], [], 0.2)
                if ready:
                    try:
                        data = os.read(master, 1 << 16)  # what a terminal would show
                    except OSError:
                        break
                    drawn += len(data)
                    if keep is not None:
                        keep.write(data)
        try:
            process.wait(max(deadline - time.monotonic(), 1.0))  # closing the session
        except subprocess.TimeoutExpired:
            process.kill()
            print("the UI did not finish in time", file=sys.stderr)
            return 1
        os.close(master)
        if not result_path.exists():
            print(f"the UI ended ({process.returncode}) without a result", file=sys.stderr)
            return 1
        result = json.loads(result_path.read_text())
    if "idle" not in result:
        print(f"no measurement: {result.get('error')}", file=sys.stderr)
        return 1

    def pct(window: list[dict], key: str) -> float:
        start, end = window
        return 100.0 * (end[key] - start[key]) / (end["wall"] - start["wall"])

    idle, run = result["idle"], result["run"]
    run_s = run[1]["wall"] - run[0]["wall"]
    refresh_hz = (run[1]["repaints"] - run[0]["repaints"]) / run_s
    frames_lost = (
        max(result["missing"], 0)
        + (run[1]["rx_lost"] - run[0]["rx_lost"])
        + (run[1]["rows_lost"] - run[0]["rows_lost"])
    )
    print(f"terminal: {COLUMNS}x{ROWS} pty, {drawn / 1e6:.1f} MB drawn in all")
    print(
        f"host: a 10-million-addition Python loop took {gauge_before_s:.2f} s before and "
        f"{host_gauge_s():.2f} s after (the CPU figures scale with it)"
    )
    idle_s = idle[1]["wall"] - idle[0]["wall"]
    idle_redraws = (idle[1]["repaints"] - idle[0]["repaints"]) / idle_s
    idle_builds = (idle[1]["builds"] - idle[0]["builds"]) / idle_s
    polls_hz = (run[1]["polls"] - run[0]["polls"]) / run_s
    print(
        f"idle {idle_s:.0f} s: UI {pct(idle, 'cpu'):.1f} %, "
        f"engine {pct(idle, 'engine'):.1f} %, emulator {pct(idle, 'emulator'):.1f} %, "
        f"trace rebuilt {idle_builds:.1f}/s, repainted {idle_redraws:.1f}/s"
    )
    print(
        f"1 Hz sine {run_s:.0f} s: UI {pct(run, 'cpu'):.1f} %, engine {pct(run, 'engine'):.1f} %, "
        f"emulator {pct(run, 'emulator'):.1f} %, polls {polls_hz:.1f}/s"
    )
    print(
        f"run: {result['missing']} telemetry frames missing, {result['late']} late setpoints, "
        f"passed {result['passed']}, error {result['error']}"
    )
    print(
        f"tui_cpu_pct={pct(run, 'cpu'):.1f} idle_cpu_pct={pct(idle, 'cpu'):.1f} "
        f"refresh_hz={refresh_hz:.1f} frames_lost={frames_lost}"
    )
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--idle-s", type=float, default=20.0)
    parser.add_argument("--run-s", type=int, default=60)
    parser.add_argument("--warmup-s", type=float, default=3.0)
    parser.add_argument("--profile", help="write a pyinstrument profile of the UI here")
    parser.add_argument("--keep-output", help="keep what the UI drew (raw terminal bytes) here")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--result", help=argparse.SUPPRESS)
    parser.add_argument("--out-dir", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args)
        return 0
    return parent(args)


if __name__ == "__main__":
    sys.exit(main())
