"""End to end against a real sim-obc on a pty: record, export, reconnect, exclusive port,
kill -9 and recover, Ctrl-C."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import scipy.io

import protocol as p
from bench.sessionfile.reader import read_session, session_info
from bench.sessionfile.summary import recorded_tally

pytestmark = pytest.mark.e2e

BENCH = [sys.executable, "-m", "bench.cli"]


def bench(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([*BENCH, *args], capture_output=True, text=True, timeout=timeout)


def start_bench(*args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [*BENCH, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def wait_for_session_bytes(path: Path, minimum: int, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists() and path.stat().st_size >= minimum:
            return
        time.sleep(0.05)
    raise AssertionError(f"{path} did not grow to {minimum} bytes")


def setpoint_in_force(apply_tick: np.ndarray, ref_mdeg: np.ndarray, tick: np.ndarray):
    index = np.searchsorted(apply_tick, tick, side="right") - 1
    return index, np.where(index >= 0, ref_mdeg[np.maximum(index, 0)], 0)


def test_square_recorded_exported_reference_matches_what_was_streamed(tmp_path):
    out = tmp_path / "square"
    done = bench(
        "square",
        "--amplitude-deg",
        "10",
        "--freq-hz",
        "1",
        "--cycles",
        "2",
        "--controller",
        "mpid",
        "--lockstep",
        "--seed",
        "3",
        "--out",
        str(out),
    )
    assert done.returncode == 0, done.stdout + done.stderr
    results = json.loads((out / "results.json").read_text())
    (test,) = results["tests"]
    assert test["run"]["telemetry_frames_missing"] == 0
    assert test["run"]["reference_echo_mismatches"] == 0
    assert test["fin"]["rising"]["n_edges"] >= 1 and test["fin"]["falling"]["n_edges"] >= 1
    assert results["obc"]["emulated"] is True

    csv_dir = tmp_path / "csv"
    assert (
        bench(
            "export", str(out / "session.mcap"), "--format", "csv", "--out", str(csv_dir)
        ).returncode
        == 0
    )
    with (csv_dir / "telemetry.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    with (csv_dir / "bench_setpoints.csv").open() as handle:
        setpoints = list(csv.DictReader(handle))
    tick = np.array([int(r["tick"]) for r in rows])
    t_s = np.array([float(r["t_s"]) for r in rows])
    ref_deg = np.array([float(r["ref_deg"]) for r in rows])
    assert np.allclose(t_s, tick / 2000.0)  # seconds on the OBC clock
    apply_tick = np.array([int(s["apply_tick"]) for s in setpoints])
    ref_mdeg = np.array([int(s["ref_mdeg"]) for s in setpoints])
    run = test["run"]
    # the waveform: 2 s at 500 Hz, covering [0, 2 s) and ending on its last level (-10 deg),
    # never on the +10 deg of a third cycle; then the fin is brought back to rest (0 deg) at a
    # limited rate and held there before DISARM
    waveform = apply_tick < run["end_tick"]
    assert waveform.sum() == run["setpoints_sent"] == 1000
    assert ref_mdeg[waveform][-1] == -10_000
    back = ref_mdeg[~waveform]
    assert back[-1] == 0 and back.size > 0
    assert np.abs(np.diff(ref_mdeg[np.flatnonzero(~waveform)[0] - 1 :])).max() <= 40  # 20 deg/s
    assert run["return_to_rest"]["settled"] is True
    recorded = read_session(out / "session.mcap")
    disarm_ns = max(
        m.log_time_ns for m in recorded.messages("/bench/commands") if m.data["name"] == "Disarm"
    )
    before_disarm = recorded.telemetry().between_ticks(0, disarm_ns // 500_000)
    assert np.abs(before_disarm.pot_deg[-50:]).max() < 0.3  # at rest when disarmed
    assert (before_disarm.state[-50:] == p.ObcState.ARMED).all()
    # the closing counters are taken at the end, not the last 1 Hz snapshot (12% short)
    accepted = int(recorded.metadata["link_end"]["rx_frames_accepted"])
    frames = len(list(recorded.telemetry_frames()))
    assert frames <= accepted <= frames + 100
    # sample for sample on the OBC clock: every telemetry sample from the first setpoint on
    # carries exactly the setpoint in force at its tick
    index, expected = setpoint_in_force(apply_tick, ref_mdeg, tick)
    during = index >= 0
    assert during.sum() >= 1000
    assert np.array_equal(np.rint(ref_deg[during] * 1000).astype(int), expected[during])

    # the raw link bytes come back from the deduplicated file: every telemetry frame and
    # setpoint, in order, with valid CRCs and no sequence gap
    session = read_session(out / "session.mcap")
    assert session.raw_incomplete == 0
    rx = p.StreamDecoder()
    received = [m for m in rx.feed(session.raw_bytes("rx")) if isinstance(m, p.Telemetry)]
    assert received == [frame for frame, _host, _seq in session.telemetry_frames()]
    assert rx.counters.crc_failures == 0 and rx.counters.header_failures == 0
    tx = p.StreamDecoder()
    sent = tx.feed_frames(session.raw_bytes("tx"))
    assert tx.counters.frames_accepted == len(sent) and tx.counters.bytes_discarded == 0
    assert tx.counters.seq_gaps == 0
    assert [m.apply_tick for _s, _t, m in sent if isinstance(m, p.Setpoint)] == apply_tick.tolist()

    mat_path = tmp_path / "session.mat"
    assert (
        bench(
            "export", str(out / "session.mcap"), "--format", "mat", "--out", str(mat_path)
        ).returncode
        == 0
    )
    mat = scipy.io.loadmat(mat_path, simplify_cells=True)
    assert np.array_equal(mat["telemetry"]["tick"], tick)
    assert np.allclose(mat["telemetry"]["ref_deg"], ref_deg)
    assert "deg" in str(mat["units"]["telemetry"]["ref_deg"])


def test_second_bench_on_the_same_port_gets_a_clear_error(sim_obc, tmp_path):
    obc = sim_obc()
    first = start_bench(
        "record", "--duration-s", "20", "--port", obc.port, "--out", str(tmp_path / "first")
    )
    try:
        wait_for_session_bytes(tmp_path / "first" / "session.mcap", 1)
        done = bench("config", "--port", obc.port)
        assert done.returncode == 3
        assert "in use" in done.stderr and obc.port in done.stderr
    finally:
        first.send_signal(signal.SIGINT)
        first.wait(20)


def test_reconnect_after_the_emulator_restarts_mid_recording(sim_obc, tmp_path):
    link = tmp_path / "obc"
    first = sim_obc(link=link)
    out = tmp_path / "rec"
    recording = start_bench("record", "--duration-s", "4", "--port", str(link), "--out", str(out))
    wait_for_session_bytes(out / "session.mcap", 20_000)
    time.sleep(1.0)
    first.stop()
    time.sleep(0.5)
    second = sim_obc(link=link)
    _stdout, stderr = recording.communicate(timeout=60)
    assert recording.returncode == 0, stderr
    assert "link to" in stderr and "lost" in stderr and "back" in stderr
    assert "the OBC restarted" in stderr  # detected and named
    session = read_session(out / "session.mcap")
    assert not session.truncated  # a complete, indexed file
    kinds = [event.kind for event in session.events()]
    assert "link_lost" in kinds and "link_back" in kinds and "obc_restart" in kinds
    gaps = session.gaps()
    assert gaps, "the gap must be marked"
    telemetry = session.telemetry()
    assert len(telemetry) > 1500  # 4 s of OBC time, from both emulators
    host_s = np.sort(telemetry.host_time_ns) / 1e9
    assert np.diff(host_s).max() >= 0.4  # the outage is in the data, not papered over
    assert host_s[-1] - host_s[0] >= 4.0
    assert second.process.poll() is None
    # bench info from the writer's tally says what a full read says, the restart included
    assert recorded_tally(session.metadata) is not None
    info = session_info(out / "session.mcap")
    assert info == session_info(out / "session.mcap", from_summary=False)
    assert any("went back" in gap["reason"] for gap in info["gaps"]), info["gaps"]


def test_a_recording_whose_obc_is_gone_for_good_gives_up_and_keeps_the_file(sim_obc, tmp_path):
    """Issue 10, cause 6: the emulator killed for good during a `--port` recording; `bench
    record` once waited forever. It gives up after --give-up-after-s, naming why, exit 3, and
    the file holds what came before."""
    link = tmp_path / "obc"
    obc = sim_obc(link=link)
    out = tmp_path / "gone"
    recording = start_bench(
        "record", "--duration-s", "600", "--give-up-after-s", "2", "--port", str(link),
        "--out", str(out),
    )  # fmt: skip
    wait_for_session_bytes(out / "session.mcap", 20_000)
    obc.stop()
    _stdout, stderr = recording.communicate(timeout=60)
    assert recording.returncode == 3, stderr
    assert "the link is down for 2 s: the OBC is gone" in stderr
    assert str(out / "session.mcap") in stderr
    session = read_session(out / "session.mcap")
    assert not session.truncated and len(session.telemetry()) > 500


def children_of(pid: int) -> list[int]:
    found = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True)
    return [int(child) for child in found.stdout.split()]


def wait_gone(pids: list[int], timeout_s: float = 15.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and any(pid_alive(pid) for pid in pids):
        time.sleep(0.1)
    assert not any(pid_alive(pid) for pid in pids), f"still running: {pids}"


def test_kill_9_of_the_bench_loses_nothing_the_engine_completes_the_file(tmp_path):
    """The recording runs in the link engine: a bench (client) killed with SIGKILL loses no
    data; the engine sees its client gone, disarms and completes the file, then exits, and
    the emulator with it."""
    out = tmp_path / "client-killed"
    recording = start_bench("record", "--duration-s", "60", "--out", str(out))
    wait_for_session_bytes(out / "session.mcap", 50_000)
    time.sleep(1.0)
    (engine,) = children_of(recording.pid)
    emulators = children_of(engine)
    assert emulators, "the engine had started its emulator"
    killed_at_ns = time.time_ns()
    recording.send_signal(signal.SIGKILL)
    recording.wait(10)
    wait_gone([engine, *emulators])
    session = read_session(out / "session.mcap")
    assert not session.truncated and session.complete
    telemetry = session.telemetry()
    assert telemetry.host_time_ns is not None
    assert int(telemetry.host_time_ns[-1]) >= killed_at_ns  # recorded up to the end
    assert (np.diff(telemetry.tick) == 4).all()  # nothing lost
    assert telemetry.state[-1] == p.ObcState.DISARMED


def test_kill_9_of_the_engine_then_recover_loses_at_most_one_second(tmp_path):
    out = tmp_path / "crash"
    recording = start_bench("record", "--duration-s", "60", "--out", str(out))
    wait_for_session_bytes(out / "session.mcap", 50_000)
    time.sleep(2.0)
    (engine,) = children_of(recording.pid)
    emulator_pids = children_of(engine)
    killed_at_ns = time.time_ns()
    os.kill(engine, signal.SIGKILL)
    _stdout, stderr = recording.communicate(timeout=30)
    assert recording.returncode == 3, stderr  # a link error, named
    assert "link engine ended" in stderr
    path = out / "session.mcap"

    info = bench("info", str(path), "--json")
    assert info.returncode == 0, info.stderr
    assert json.loads(info.stdout)["truncated"] is True

    done = bench("recover", str(path))
    assert done.returncode == 0, done.stdout + done.stderr
    assert f"{path}: damaged: " in done.stdout and "recovered " in done.stdout  # said plainly
    recovered = out / "session.recovered.mcap"
    assert recovered.exists() and path.exists()  # the original is never overwritten
    session = read_session(recovered)
    assert not session.truncated
    telemetry = session.telemetry()
    assert telemetry.host_time_ns is not None and len(telemetry) > 500
    lost_s = (killed_at_ns - int(telemetry.host_time_ns[-1])) / 1e9
    assert lost_s <= 1.0, f"lost {lost_s:.2f} s of data"
    from mcap.reader import make_reader

    with recovered.open("rb") as handle:
        summary = make_reader(handle).get_summary()
    assert summary is not None and summary.statistics.message_count > 0
    # the embedded emulator does not outlive the engine that started it, and leaves nothing
    assert emulator_pids, "the engine had started its emulator"
    wait_gone(emulator_pids, 10.0)
    import tempfile

    left = list(Path(tempfile.gettempdir()).glob(f"afc-bench-obc-{engine}-*"))
    assert left == [], f"the emulator's port link was left behind: {left}"


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_ctrl_c_disarms_the_fin_and_closes_the_file(tmp_path):
    out = tmp_path / "interrupted"
    running = start_bench(
        "sine", "--amplitude-deg", "5", "--freq-hz", "0.5", "--cycles", "20", "--out", str(out)
    )
    wait_for_session_bytes(out / "session.mcap", 30_000)
    time.sleep(1.0)
    running.send_signal(signal.SIGINT)
    _stdout, stderr = running.communicate(timeout=30)
    assert running.returncode == 130, stderr
    assert "disarmed" in stderr
    session = read_session(out / "session.mcap")
    assert not session.truncated
    commands = [m.data["name"] for m in session.messages("/bench/commands")]
    assert "Arm" in commands and "Disarm" in commands
    assert max(i for i, c in enumerate(commands) if c == "Disarm") > commands.index("Arm")
    replies = [m.data for m in session.messages("/obc/replies")]
    assert any(r["type"] == "ACK" and r["cmd_name"] == "DISARM" for r in replies)
    telemetry = session.telemetry()
    assert telemetry.state[-1] == 0  # DISARMED at the end of the recording
    assert (telemetry.state == 1).any()


def test_an_obc_reset_mid_test_stops_the_test_with_that_reason(sim_obc, tmp_path):
    """A brown-out behind a USB adapter that stays: the port stays open, the OBC's clock
    starts again at 0, disarmed. The running test stops naming the restart, the results and
    the recording keep everything, and the recording goes on after the restart."""
    obc = sim_obc("--reset-after", "3", "--faults-after-arm")  # 3 s into the test
    out = tmp_path / "reset"
    done = bench(
        "sine",
        "--amplitude-deg",
        "5",
        "--freq-hz",
        "0.5",
        "--cycles",
        "10",
        "--port",
        obc.port,
        "--out",
        str(out),
        timeout=60,
    )
    assert done.returncode == 1, done.stderr  # the test failed, the bench did not
    assert "restarted" in done.stderr
    results = json.loads((out / "results.json").read_text())
    (test,) = results["tests"]
    assert "OBC restarted" in test["error"] and test["passed"] is False
    session = read_session(out / "session.mcap")
    assert not session.truncated
    events = {event.kind: event for event in session.events()}
    assert events["test_end"].fields["status"] == "obc_restarted"
    assert "obc_restart" in events
    telemetry = session.telemetry()
    back = np.flatnonzero(np.diff(telemetry.tick) < 0)
    assert len(back) == 1  # both of the OBC's lives are recorded, one restart between
    assert telemetry.tick[back[0] + 1] < 4000  # the new clock began near 0


def test_a_lockstep_recording_runs_fast_and_carries_on_across_an_obc_reset(sim_obc, tmp_path):
    obc = sim_obc("--lockstep", "--reset-after", "2")
    out = tmp_path / "rec"
    started = time.monotonic()
    done = bench("record", "--duration-s", "20", "--port", obc.port, "--out", str(out))
    wall_s = time.monotonic() - started
    assert done.returncode == 0, done.stdout + done.stderr
    assert "the OBC restarted" in done.stderr
    session = read_session(out / "session.mcap")
    telemetry = session.telemetry()
    ticks = np.diff(telemetry.tick)
    assert (ticks[ticks > 0] == 4).all() and (ticks < 0).sum() == 1
    recorded_s = (ticks[ticks > 0].sum() + telemetry.tick[np.flatnonzero(ticks < 0)[0] + 1]) / 2000
    assert recorded_s >= 20.0 - 0.01
    assert "obc_restart" in [event.kind for event in session.events()]
    print(f"lockstep free-run: {recorded_s:.1f} s of OBC time in {wall_s:.1f} s of wall time")


def test_a_full_rate_test_is_analysed_at_the_rate_recorded(tmp_path):
    out = tmp_path / "full"
    done = bench(
        "square", "--amplitude-deg", "5", "--freq-hz", "1", "--cycles", "2", "--profile",
        "full-rate", "--lockstep", "--out", str(out),
    )  # fmt: skip
    assert done.returncode == 0, done.stdout + done.stderr
    (test,) = json.loads((out / "results.json").read_text())["tests"]
    run = test["run"]
    assert run["telemetry_profile"] == "full-rate"
    assert run["samples"] == 4 * run["telemetry_frames_expected"] == 4000  # every 2 kHz tick
    assert run["telemetry_frames_missing"] == 0 and test["passed"] is True
    telemetry = read_session(out / "session.mcap").telemetry()
    during = telemetry.between_ticks(run["start_tick"], run["end_tick"])
    assert (np.diff(during.tick) == 1).all()


def test_a_full_disk_stops_bench_record_and_keeps_what_reached_the_disk(tmp_path):
    """Issue 10, cause 9: a full disk was reported but the run went on and printed "recorded
    30 s". Once recording, the link engine (which writes the session) may write its file only
    300 kB further (RLIMIT_FSIZE set on it with prlimit; its writes then fail with EFBIG, as on
    a full disk): `bench record` stops, says how far it got and why, and the session holds
    what was written."""
    import resource

    out = tmp_path / "full"
    recording = subprocess.Popen(
        [*BENCH, "record", "--duration-s", "3600", "--lockstep", "--out", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        preexec_fn=lambda: signal.signal(signal.SIGXFSZ, signal.SIG_IGN),  # inherited
    )  # fmt: skip
    path = out / "session.mcap"
    try:
        wait_for_session_bytes(path, 20_000)
        (engine,) = children_of(recording.pid)
        limit = path.stat().st_size + 300_000
        resource.prlimit(engine, resource.RLIMIT_FSIZE, (limit, limit))
        stdout, stderr = recording.communicate(timeout=120)
    finally:
        if recording.poll() is None:
            recording.kill()
            recording.communicate(timeout=10)
    assert recording.returncode == 2, stdout + stderr  # a RecordingError, as for --out
    assert "writing the session failed" in stderr and "of OBC time into" in stderr, stderr
    assert "the file keeps what was written before the failure" in stderr, stderr
    assert "File too large" in stderr and str(path) in stderr, stderr
    assert "recorded 3600 s" not in stdout + stderr
    assert path.stat().st_size <= limit
    session = read_session(path)  # what reached the disk is still readable
    assert len(session.telemetry()) > 500
