"""The fault matrix's scenarios, each run end to end (the ``bench`` and ``sim-obc`` commands as
an engineer runs them) and returning what it measured. ``test_fault_matrix.py`` asserts the
issue's limits on these figures; ``benchmarks/reliability.py`` runs them again and prints them.

Every scenario works in a directory of its own and leaves no process behind."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import protocol as p
from bench.sessionfile.reader import read_session, session_info

BENCH = [sys.executable, "-m", "bench.cli"]
SIM_OBC = [sys.executable, "-m", "sim_obc.cli", "--pty"]
SWEEP_FREQS = "0.5,1,2,5"


def bench(*args: str, timeout_s: float = 180) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*BENCH, *args], capture_output=True, text=True, timeout=timeout_s)


class Emulator:
    """``sim-obc --pty --link PATH`` in the background; the host time of every line it
    announces (its pty's path, ``reconnected PATH``) is kept."""

    def __init__(self, link: Path, *args: str) -> None:
        self.link = link
        self.process = subprocess.Popen(
            [*SIM_OBC, "--link", str(link), *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.announced: list[tuple[int, str]] = []  # (host time ns, line)
        assert self.process.stdout is not None
        first = self.process.stdout.readline().strip()
        if not first.startswith("/dev/"):
            self.process.kill()
            raise RuntimeError(f"sim-obc did not start: {first!r}")
        self._reader = threading.Thread(target=self._read_announcements, daemon=True)
        self._reader.start()

    def _read_announcements(self) -> None:
        assert self.process.stdout is not None
        for line in self.process.stdout:
            self.announced.append((time.time_ns(), line.strip()))

    def stop(self) -> str:
        """Stop it (SIGTERM); returns what it wrote to stderr."""
        if self.process.poll() is None:
            self.process.terminate()
        try:
            _out, err = self.process.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            self.process.kill()
            _out, err = self.process.communicate(timeout=5)
        return err or ""


def children_of(pid: int) -> list[int]:
    found = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True)
    return [int(child) for child in found.stdout.split()]


def wait_for_file(path: Path, minimum_bytes: int = 1, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists() and path.stat().st_size >= minimum_bytes:
            return
        time.sleep(0.02)
    raise AssertionError(f"{path} did not reach {minimum_bytes} bytes in {timeout_s} s")


def link_end(session_path: Path) -> dict[str, str]:
    """The link counters of both ends when the session closed (its ``link_end`` metadata)."""
    return read_session(session_path).metadata["link_end"]


def _sweep_points(results_path: Path) -> tuple[dict[float, tuple[float, float]], list[dict]]:
    document = json.loads(results_path.read_text())
    (test,) = document["tests"]
    controller = test["controllers"]["pid"]
    points = {pt["freq_hz"]: (pt["mag_db"], pt["phase_deg"]) for pt in controller["fin"]["points"]}
    return points, controller["runs"]


# ---------------------------------------------------------------------------- line faults


@dataclass(frozen=True)
class SweepUnderLineFaults:
    corrupted_to_pc: int  # frames the emulator corrupted, OBC -> PC
    corrupted_to_obc: int  # PC -> OBC
    bench_frames_lost: int  # the bench's count of frames missing from the OBC's numbering
    obc_frames_lost: int  # the OBC's count of frames missing from the bench's numbering
    corrupted_accepted: int  # corrupted frames the bench nevertheless accepted (must be 0)
    max_delta_db: float  # largest magnitude difference to the fault-free sweep
    max_delta_deg: float  # largest phase difference
    points: int
    points_saying_lost: int  # points whose run reports telemetry missing
    frames_missing_in_runs: int
    command_repeats: int


def sweep_under_line_faults(
    workdir: Path, *, bit_error_rate: float = 1e-4, seed: int = 3, freqs: str = SWEEP_FREQS
) -> SweepUnderLineFaults:
    """The same lockstep sweep twice, fault-free and with bit errors both ways."""
    outcome = {}
    for name, faults in (
        ("clean", ()),
        (
            "faulty",
            ("--bit-error-rate", str(bit_error_rate), "--rx-bit-error-rate", str(bit_error_rate)),
        ),
    ):
        fault_log = workdir / f"{name}-faults.json"
        obc = Emulator(
            workdir / f"{name}-obc",
            "--lockstep",
            "--seed",
            str(seed),
            "--fault-log",
            str(fault_log),
            *faults,
        )
        try:
            done = bench("sweep", "--port", str(obc.link), "--freqs", freqs,
                         "--out", str(workdir / name))  # fmt: skip
        finally:
            obc.stop()
        if done.returncode not in (0, 1):  # 1: limits failed (lost data says so), measured
            raise AssertionError(f"bench sweep ({name}) exited {done.returncode}: {done.stderr}")
        outcome[name] = json.loads(fault_log.read_text())
    clean, _ = _sweep_points(workdir / "clean" / "results.json")
    faulty, runs = _sweep_points(workdir / "faulty" / "results.json")
    log = outcome["faulty"]
    session_path = workdir / "faulty" / "session.mcap"
    counters = link_end(session_path)
    # the frames the bench accepted, as the recorded receive stream decodes
    decoder = p.StreamDecoder()
    accepted = {
        seq for seq, _type, _msg in decoder.feed_frames(read_session(session_path).raw_bytes("rx"))
    }
    return SweepUnderLineFaults(
        corrupted_to_pc=len(log["tx_corrupted"]),
        corrupted_to_obc=len(log["rx_corrupted"]),
        bench_frames_lost=int(counters["rx_frames_lost"]),
        obc_frames_lost=int(counters["obc_frames_lost"]),
        corrupted_accepted=len(accepted & set(log["tx_corrupted"])),
        max_delta_db=max(abs(faulty[f][0] - clean[f][0]) for f in clean),
        max_delta_deg=max(abs(faulty[f][1] - clean[f][1]) for f in clean),
        points=len(faulty),
        points_saying_lost=sum(1 for run in runs if run["telemetry_frames_missing"] > 0),
        frames_missing_in_runs=sum(run["telemetry_frames_missing"] for run in runs),
        command_repeats=int(counters["command_repeats"]),
    )


# ---------------------------------------------------------------------------- link loss


@dataclass(frozen=True)
class WatchdogTrip:
    """The OBC's watchdog, tripped while a test streams."""

    exit_code: int
    stderr: str
    watchdog_ms: float  # the FAULT's own figure: ms from the last valid frame to the fault
    zero_current_ms: float  # from the last valid frame to the first telemetry at zero current
    test_passed: bool
    fault_in_results: str  # what results.json says stopped the test ("" if nothing)
    state_after: int  # the OBC state in the last telemetry frame


def _watchdog_figures(session_path: Path) -> tuple[float, float, int]:
    session = read_session(session_path)
    (fault,) = [f for f in session.faults() if f.code == p.FaultCode.WATCHDOG]
    last_frame_tick = fault.tick - fault.detail * 2  # detail: ms since the last valid frame
    telemetry = session.telemetry()
    zeroed = telemetry.tick[(telemetry.tick >= fault.tick) & (telemetry.current_a == 0.0)]
    zero_ms = (int(zeroed[0]) - last_frame_tick) / 2.0 if len(zeroed) else float("inf")
    return float(fault.detail), zero_ms, int(telemetry.state[-1])


def _test_outcome(results_path: Path) -> tuple[bool, str]:
    """(passed, what results.json says stopped it: the run's faults, or the test's error)."""
    (test,) = json.loads(results_path.read_text())["tests"]
    if test.get("run") and test["run"]["faults"]:
        return bool(test["passed"]), ",".join(f["code"] for f in test["run"]["faults"])
    return bool(test["passed"]), test.get("error", "")


def frozen_bench(workdir: Path, *, freeze_s: float = 0.4) -> WatchdogTrip:
    """The link engine (the process that streams) frozen with SIGSTOP mid-run, then let go:
    from the OBC's side, a PC that stopped sending."""
    out = workdir / "frozen"
    running = subprocess.Popen(
        [*BENCH, "sine", "--amplitude-deg", "5", "--freq-hz", "1", "--cycles", "8",
         "--out", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        wait_for_file(out / "session.mcap", 40_000)
        (engine,) = children_of(running.pid)
        time.sleep(0.5)
        os.kill(engine, signal.SIGSTOP)
        time.sleep(freeze_s)
        os.kill(engine, signal.SIGCONT)
        _stdout, stderr = running.communicate(timeout=60)
    finally:
        if running.poll() is None:
            running.kill()
    watchdog_ms, zero_ms, state = _watchdog_figures(out / "session.mcap")
    passed, fault = _test_outcome(out / "results.json")
    return WatchdogTrip(running.returncode, stderr, watchdog_ms, zero_ms, passed, fault, state)


@dataclass(frozen=True)
class CablePull:
    exit_code: int
    stderr: str
    test_passed: bool
    stopped_by: str  # what results.json says stopped the test
    watchdog_ms: float  # the OBC's own figure (its fault log): last valid frame to the fault
    state_on_return: int  # the OBC state in the first telemetry after the reconnection
    current_on_return_a: float
    outage_s: float  # how long the port was gone (the emulator's reopen pause)
    reconnect_s: float  # from the port's return to the bench's link_back
    gap_marked_s: float  # the longest gap the session shows (OBC clock)
    info_agrees: bool  # bench info from the writer's tally equals a full read


def sine_through_a_cable_pull(
    link: Path,
    out: Path,
    *,
    pull_at_s: float,
    outage_s: float,
    obc_args: tuple[str, ...] = (),
    sine: tuple[str, str, str],
) -> tuple[Emulator, subprocess.CompletedProcess[str]]:
    """``bench sine`` (``sine``: amplitude deg, frequency Hz, cycles) recorded in ``out``
    against an emulator at ``link`` whose cable is pulled ``pull_at_s`` into the test for
    ``outage_s``; the emulator is stopped after."""
    obc = Emulator(
        link,
        *("--disconnect-after", str(pull_at_s), "--faults-after-arm"),  # into the test
        *("--outage-s", str(outage_s), *obc_args),
    )
    amplitude, freq, cycles = sine
    try:
        done = bench("sine", "--port", str(link), "--amplitude-deg", amplitude, "--freq-hz", freq,
                     "--cycles", cycles, "--out", str(out))  # fmt: skip
    finally:
        obc.stop()
    return obc, done


def cable_pull_mid_run(
    workdir: Path, *, pull_at_s: float = 5.0, outage_s: float = 0.5
) -> CablePull:
    """The emulator's pty closed and reopened ``outage_s`` later (a USB cable pulled and
    plugged in) while a real-time sine test runs: its clock runs on, its watchdog trips, and
    what it sent while the port was gone is lost (the FAULT frame too: the emulator's fault
    log says when)."""
    fault_log = workdir / "pulled-faults.json"
    out = workdir / "pulled"
    obc, done = sine_through_a_cable_pull(
        workdir / "pulled-obc", out, pull_at_s=pull_at_s, outage_s=outage_s,
        obc_args=("--fault-log", str(fault_log)), sine=("5", "1", "8"),
    )  # fmt: skip
    session = read_session(out / "session.mcap")
    events = {e.kind: e for e in session.events()}
    lost, back = events.get("link_lost"), events.get("link_back")
    returned = [t for t, line in obc.announced if line.startswith("reconnected")]
    if lost is None or back is None or not returned:
        raise AssertionError(
            f"no outage seen: events {sorted(events)}, announced {obc.announced}, "
            f"bench exit {done.returncode}: {done.stderr}"
        )
    watchdog = [f for f in json.loads(fault_log.read_text())["obc_faults"] if f[1] == 1]
    telemetry = session.telemetry()
    assert telemetry.host_time_ns is not None
    after = np.flatnonzero(telemetry.host_time_ns > back.host_time_ns)
    passed, stopped_by = _test_outcome(out / "results.json")
    path = out / "session.mcap"
    return CablePull(
        info_agrees=session_info(path) == session_info(path, from_summary=False),
        exit_code=done.returncode,
        stderr=done.stderr,
        test_passed=passed,
        stopped_by=stopped_by,
        watchdog_ms=float(watchdog[0][2]) if watchdog else float("inf"),
        state_on_return=int(telemetry.state[after[0]]) if len(after) else -1,
        current_on_return_a=float(telemetry.current_a[after[0]]) if len(after) else float("nan"),
        outage_s=(returned[0] - lost.host_time_ns) / 1e9,
        # the bench may open the new port before the emulator has announced it
        reconnect_s=max(0.0, (back.host_time_ns - returned[0]) / 1e9),
        gap_marked_s=max((g.end_log_time_ns - g.start_log_time_ns) / 1e9 for g in session.gaps()),
    )


# ---------------------------------------------------------------------------- kill -9


@dataclass(frozen=True)
class Kill9:
    killed_after_s: float  # from the session file's creation
    recovered: bool  # bench recover exited 0 and its file reads
    lost_s: float  # from the kill to the last telemetry in the recovered file (host time)
    telemetry_frames: int


def kill9_engine_at_random(workdir: Path, rng: random.Random, *, window_s: float = 4.0) -> Kill9:
    """``bench sine`` (real time) whose link engine, the process holding the port and the
    recording, is killed with SIGKILL at a random moment; then ``bench recover``."""
    out = workdir / f"kill9-{rng.randrange(1 << 30):08x}"
    running = subprocess.Popen(
        [*BENCH, "sine", "--amplitude-deg", "5", "--freq-hz", "1", "--cycles", "30",
         "--out", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    path = out / "session.mcap"
    try:
        wait_for_file(path)
        created = time.monotonic()
        (engine,) = children_of(running.pid)
        time.sleep(rng.uniform(0.0, window_s))
        killed_at_ns = time.time_ns()
        os.kill(engine, signal.SIGKILL)
        killed_after_s = time.monotonic() - created
        running.communicate(timeout=60)
    finally:
        if running.poll() is None:
            running.kill()
            running.communicate(timeout=10)
    done = bench("recover", str(path))
    recovered_path = out / "session.recovered.mcap"
    if done.returncode != 0 or not recovered_path.exists():
        return Kill9(killed_after_s, False, float("inf"), 0)
    session = read_session(recovered_path)
    started_ns = int(session.metadata.get("recording", {}).get("start_host_time_ns", 0))
    last_ns, samples = started_ns, 0
    if "/obc/telemetry" in session.topics:  # none if killed before the first was written
        telemetry = session.telemetry()
        samples = len(telemetry)
        if samples and telemetry.host_time_ns is not None:
            last_ns = max(last_ns, int(telemetry.host_time_ns.max()))
    return Kill9(killed_after_s, True, (killed_at_ns - last_ns) / 1e9, samples)


# ---------------------------------------------------------------------------- other OBCs


@dataclass(frozen=True)
class OtherVersion:
    exit_code: int
    stderr: str
    protocol: str  # as results.json records the OBC's
    unknown_types: int  # frames of types the bench does not know, counted
    unknown_frames_sent: int  # how many the OBC sent while the bench listened
    malformed: int
    frames_lost: int
    telemetry_flags_seen: int  # OR of every telemetry frame's flags


def square_against_protocol_minor(
    workdir: Path, minor: int, profile: str = "standard"
) -> OtherVersion:
    """A square-wave test against an emulated OBC speaking protocol 1.``minor`` (lockstep),
    with the telemetry ``profile`` (standard or full-rate)."""
    obc = Emulator(workdir / f"v{minor}-obc", "--lockstep", "--protocol-minor", str(minor))
    out = workdir / f"v{minor}"
    try:
        done = bench("square", "--port", str(obc.link), "--amplitude-deg", "5", "--freq-hz",
                     "1", "--cycles", "3", "--profile", profile, "--out", str(out))  # fmt: skip
    finally:
        obc.stop()
    document = json.loads((out / "results.json").read_text())
    session = read_session(out / "session.mcap")
    counters = session.metadata["link_end"]
    # a newer emulated OBC follows every LINK_COUNTERS with a frame of an unknown type
    counters_received = sum(1 for _ in session.messages("/obc/link_counters"))
    flags = session.telemetry().flags
    return OtherVersion(
        exit_code=done.returncode,
        stderr=done.stderr,
        protocol=document["obc"]["protocol"],
        unknown_types=int(counters["rx_unknown_types"]),
        unknown_frames_sent=counters_received if minor > p.PROTOCOL_MINOR else 0,
        malformed=int(counters["rx_malformed"]),
        frames_lost=int(counters["rx_frames_lost"]),
        telemetry_flags_seen=int(np.bitwise_or.reduce(flags)) if len(flags) else 0,
    )


# ---------------------------------------------------------------------------- soak


@dataclass(frozen=True)
class Soak:
    simulated_s: float  # OBC time of telemetry recorded
    wall_s: float
    tests: int
    exit_code: int
    stderr: str
    frames_lost: int  # both ends' sequence gaps, the whole session
    run_frames_missing: int  # telemetry missing from the tests' runs
    late_setpoints: int
    client_rss_growth_mb: float  # the bench command (client) process
    engine_rss_growth_mb: float  # the link engine (port, recorder)
    rss_samples: int
    engine_rss_mb: tuple[tuple[float, float], ...] = ()  # (wall s, MB), RSS_SAMPLE_PERIOD_S apart

    @property
    def rss_growth_mb(self) -> float:
        return max(self.client_rss_growth_mb, self.engine_rss_growth_mb)


def rss_bytes(pid: int) -> int | None:
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    for line in status.splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    return None


# 10 a second: a fast machine runs CI's 120 s lockstep soak in 5 s of wall time, and the growth
# figure needs samples in its first and last fifths
RSS_SAMPLE_PERIOD_S = 0.1


def _growth_mb(samples: list[tuple[float, int]], warm_s: float, wall_s: float) -> float:
    """Resident memory at the end (the most over the last fifth of the run) less that after
    the warm-up (the most up to ``warm_s``, when the first fifth of the tests had ended:
    every code path run once, the allocator's arenas grown), MB."""
    early = [rss for t, rss in samples if t <= warm_s]
    late = [rss for t, rss in samples if t >= max(wall_s * 0.8, warm_s)]
    if not early or not late:
        return float("nan")
    return (max(late) - max(early)) / 1e6


def _tests_written(results: Path) -> int:
    """How many tests the results file holds so far (it is written as each test ends)."""
    try:
        return len(json.loads(results.read_text()).get("tests", []))
    except (OSError, ValueError, AttributeError):  # not yet there, or being replaced
        return 0


def soak(workdir: Path, *, duration_s: float = 3600.0, test_s: int = 60) -> Soak:
    """``duration_s`` of OBC time in lockstep: sine tests of ``test_s`` back to back in one
    session (a campaign's repetitions), setpoints streamed and everything recorded; the
    resident memory of the bench and of its link engine sampled every RSS_SAMPLE_PERIOD_S."""
    tests = max(1, round(duration_s / test_s))
    campaign = workdir / "soak.toml"
    campaign.write_text(
        f'name = "soak"\n[[test]]\nname = "soak sine"\nkind = "sine"\namplitude_deg = 5\n'
        f"freq_hz = 1\ncycles = {test_s}\nrepetitions = {tests}\n"
    )
    out = workdir / "soak"
    started = time.monotonic()
    running = subprocess.Popen(
        [*BENCH, "run", str(campaign), "--lockstep", "--out", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    samples: dict[str, list[tuple[float, int]]] = {"client": [], "engine": []}
    warm_tests = max(1, tests // 5)
    warm_s = float("inf")  # when the first fifth of the tests had ended (wall s)

    def watch() -> None:
        nonlocal warm_s
        engine: int | None = None
        while running.poll() is None:
            if engine is None:
                children = children_of(running.pid)
                engine = children[0] if children else None
            for name, pid in (("client", running.pid), ("engine", engine)):
                rss = rss_bytes(pid) if pid is not None else None
                if rss is not None:
                    samples[name].append((time.monotonic() - started, rss))
            if warm_s == float("inf") and _tests_written(out / "results.json") >= warm_tests:
                warm_s = time.monotonic() - started
            time.sleep(RSS_SAMPLE_PERIOD_S)

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    _stdout, stderr = running.communicate()
    wall_s = time.monotonic() - started
    watcher.join(5)
    document = json.loads((out / "results.json").read_text())
    runs = [test["run"] for test in document["tests"] if test.get("run")]
    counters = link_end(out / "session.mcap")
    return Soak(
        simulated_s=sum(run["duration_s"] for run in runs),
        wall_s=wall_s,
        tests=len(runs),
        exit_code=running.returncode,
        stderr=stderr,
        frames_lost=int(counters["rx_frames_lost"]) + int(counters.get("obc_frames_lost", 0)),
        run_frames_missing=sum(run["telemetry_frames_missing"] for run in runs),
        late_setpoints=sum(run["late_setpoints"] for run in runs),
        client_rss_growth_mb=_growth_mb(samples["client"], warm_s, wall_s),
        engine_rss_growth_mb=_growth_mb(samples["engine"], warm_s, wall_s),
        rss_samples=len(samples["engine"]),
        engine_rss_mb=tuple((t, rss / 1e6) for t, rss in samples["engine"]),
    )
