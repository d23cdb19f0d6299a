"""Crash safety: kill -9 while recording loses at most 1 s; the file is read and recovered."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import Written
from mcap.reader import make_reader

import protocol as p
from bench.errors import SessionFileError, UsageError
from bench.sessionfile.reader import read_session
from bench.sessionfile.recover import recover_session

CHILD = Path(__file__).resolve().parent / "crash_child.py"
ROOT = Path(__file__).resolve().parents[2]
TICK_RATE_HZ = 2000


def _child_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    return env


def _indexed_message_count(path: Path) -> int:
    with open(path, "rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes, "no chunk index"
        count = sum(1 for _ in reader.iter_messages())
        assert count == summary.statistics.message_count
        return count


@pytest.fixture(scope="module")
def killed_recording(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, int]:
    """A recording killed with SIGKILL after about 3 s, and the last tick the child had handed
    to the recorder."""
    path = tmp_path_factory.mktemp("crash") / "killed.mcap"
    child = subprocess.Popen(
        [sys.executable, str(CHILD), "record", str(path), "30"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=_child_env(),
        text=True,
    )
    try:
        first = child.stdout.readline()  # recording has started
        assert first.strip(), child.stderr.read()
        time.sleep(3.0)
        child.send_signal(signal.SIGKILL)
        out, err = child.communicate(timeout=10)
    finally:
        if child.poll() is None:
            child.kill()
    assert child.returncode == -signal.SIGKILL, err
    last_tick = int((first + out).split()[-1])
    return path, last_tick


def test_kill_9_loses_at_most_one_second(killed_recording: tuple[Path, int]) -> None:
    path, last_written_tick = killed_recording
    session = read_session(path)
    assert session.truncated and not session.complete
    assert session.metadata["session"] == {"test": "crash"}  # written before the first chunk
    tel = session.telemetry()
    assert len(tel) > 2.0 * 500, f"only {len(tel)} frames recovered"
    lost_s = (last_written_tick - int(tel.tick[-1])) / TICK_RATE_HZ
    print(f"crash loss {lost_s:.3f} s ({len(tel)} frames recovered)")
    assert 0 <= lost_s <= 1.0
    # what was recovered is whole: consecutive frames, setpoints and raw bytes up to the damage
    assert (tel.tick[1:] - tel.tick[:-1] == 4).all()
    assert len(session.setpoints()) > 0 and len(session.raw_bytes("rx")) > 0
    # the deduplicated raw bytes come back up to the damage: at most the last read loses the
    # telemetry it needs (then it is left out, and counted)
    frames = [frame for frame, _host, _seq in session.telemetry_frames()]
    decoder = p.StreamDecoder()
    rebuilt = [m for m in decoder.feed(session.raw_bytes("rx")) if isinstance(m, p.Telemetry)]
    assert decoder.counters.crc_failures == 0 and session.raw_incomplete <= 1
    assert rebuilt == frames[: len(rebuilt)] and len(rebuilt) >= len(frames) - 1
    sent = [m for m in p.StreamDecoder().feed(session.raw_bytes("tx")) if isinstance(m, p.Setpoint)]
    assert [s.apply_tick for s in sent] == session.setpoints().apply_tick.tolist()


def test_recover_writes_a_complete_indexed_file(killed_recording: tuple[Path, int]) -> None:
    path, _ = killed_recording
    before = path.read_bytes()
    session = read_session(path)
    report = recover_session(path)
    assert report.output == path.with_suffix(".recovered.mcap")
    assert path.read_bytes() == before  # the original is never touched
    assert not report.source_complete and report.damage
    assert report.messages == session.message_count == _indexed_message_count(report.output)
    assert report.topic_counts["/obc/telemetry"] == len(session.telemetry())
    assert report.span_s == pytest.approx(session.duration_s)
    recovered = read_session(report.output)
    assert recovered.complete and not recovered.truncated
    assert recovered.telemetry_frames() == session.telemetry_frames()
    # the deduplicated raw topics are carried over as they are, and rebuild the same bytes
    for key in ("raw_rx", "raw_tx"):
        want = [(m.log_time_ns, m.data["data"]) for m in session.messages(key)]
        assert [(m.log_time_ns, m.data["data"]) for m in recovered.messages(key)] == want
    assert recovered.raw("rx") == session.raw("rx") and recovered.raw("tx") == session.raw("tx")
    assert recovered.metadata["recovery"]["source_complete"] == "false"
    assert recovered.metadata["session"] == session.metadata["session"]
    with pytest.raises(UsageError, match=r"recovered\.mcap exists: choose another --output"):
        recover_session(path)
    with pytest.raises(UsageError, match="is the session being recovered"):
        recover_session(path, path)


def test_a_file_cut_anywhere_reads_up_to_the_cut(tmp_path: Path, standard_session: Written) -> None:
    data = standard_session.path.read_bytes()
    complete = read_session(standard_session.path)
    frames = complete.telemetry_frames()
    step = max(1, len(data) // 150)
    cuts = sorted({*range(0, len(data), step), *range(len(data) - 40, len(data)), 7, 8, 9, 30})
    target = tmp_path / "cut.mcap"
    header_errors = recovered_some = 0
    for cut in cuts:
        target.write_bytes(data[:cut])
        try:
            session = read_session(target)
        except SessionFileError:
            header_errors += 1
            assert cut < 200, f"cut at {cut} of {len(data)} refused"
            continue
        assert session.truncated and session.damage
        got = session.telemetry_frames() if session.message_counts.get("/obc/telemetry") else []
        assert got == frames[: len(got)], f"cut at {cut}: not a prefix"
        recovered_some += bool(got)
        if cut > len(data) // 2:
            assert len(got) > len(frames) // 3
    assert header_errors >= 3 and recovered_some > 100


def test_disk_full_raises_recording_error(tmp_path: Path) -> None:
    path = tmp_path / "full.mcap"
    limit = 300_000
    result = subprocess.run(
        [sys.executable, str(CHILD), "fill", str(path), str(limit)],
        capture_output=True,
        text=True,
        env=_child_env(),
        timeout=60,
    )
    assert result.returncode == 0, result.stderr
    outcome = json.loads(result.stdout.splitlines()[-1])
    assert outcome["where"] in ("write", "close", "write+close"), outcome
    assert "File too large" in outcome["error"] or "errno 27" in outcome["error"], outcome
    assert path.stat().st_size <= limit
    session = read_session(path)  # what reached the disk is still readable
    assert session.truncated and len(session.telemetry()) > 0
