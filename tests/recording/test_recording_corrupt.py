"""Files that are not sessions are refused with a clear SessionFileError; damage is reported."""

from __future__ import annotations

import errno
import os
import random
from pathlib import Path

import pytest
from conftest import Written
from mcap.reader import make_reader

import bench.sessionfile.scan
from bench.errors import BenchError, RecordingError, SessionFileError, UsageError
from bench.export import ExportError
from bench.sessionfile.reader import read_session, session_info
from bench.sessionfile.recover import recover_session

MAGIC = b"\x89MCAP0\r\n"


@pytest.mark.parametrize(
    ("content", "problem"),
    [
        (b"", "empty file"),
        (bytes(random.Random(1).randrange(256) for _ in range(4096)), "not an MCAP file"),
        (b"time,angle\n0.0,1.5\n0.002,1.6\n", "text file"),
        (MAGIC[:5], "inside the MCAP magic"),
        (MAGIC, "inside the MCAP header"),
        (MAGIC + b"\x01\x30\x00\x00\x00\x00\x00\x00\x00\x00\x00", "inside the MCAP header"),
    ],
    ids=["empty", "random", "text", "cut-magic", "magic-only", "cut-header"],
)
def test_not_a_session_is_refused(tmp_path: Path, content: bytes, problem: str) -> None:
    path = tmp_path / "bad.mcap"
    path.write_bytes(content)
    with pytest.raises(SessionFileError, match=problem) as info:
        read_session(path)
    assert str(path) in str(info.value) and info.value.path == path
    assert isinstance(info.value, ValueError)
    with pytest.raises(SessionFileError):
        session_info(path)
    with pytest.raises(SessionFileError):
        recover_session(path)
    assert not path.with_suffix(".recovered.mcap").exists()


def test_missing_file_and_directory_are_session_file_errors(tmp_path: Path) -> None:
    with pytest.raises(SessionFileError, match="cannot read"):
        read_session(tmp_path / "missing.mcap")
    with pytest.raises(SessionFileError, match="cannot read"):
        read_session(tmp_path)


def test_a_damaged_chunk_is_skipped_and_named(tmp_path: Path, standard_session: Written) -> None:
    """The chunks after a damaged one are read (tests/recording/test_recording_damaged_chunks.py
    has the details); the file is damaged, not truncated."""
    data = bytearray(standard_session.path.read_bytes())
    with open(standard_session.path, "rb") as stream:
        chunks = make_reader(stream).get_summary().chunk_indexes
    third = chunks[2]
    middle = third.chunk_start_offset + third.chunk_length // 2
    data[middle] ^= 0xFF
    path = tmp_path / "flipped.mcap"
    path.write_bytes(bytes(data))
    session = read_session(path)
    assert not session.truncated and not session.complete
    assert session.damage_offset == third.chunk_start_offset
    assert "chunk" in session.damage and f"at byte {third.chunk_start_offset}" in session.damage
    complete = read_session(standard_session.path).telemetry_frames()
    got = session.telemetry_frames()
    assert 0 < len(got) < len(complete) and got[-1] == complete[-1]
    remaining = iter(complete)  # in order, none twice: the intact file's minus the lost
    assert all(frame in remaining for frame in got)
    assert session.metadata["session"]["campaign"] == "test"
    info = session_info(path)
    assert not info["truncated"] and info["damage"] == session.damage


def test_a_zero_filled_region_is_damage_at_its_first_byte(
    tmp_path: Path, standard_session: Written
) -> None:
    """Zeros where records should be (a crash, a disk that lost its tail) are no MCAP records:
    reading stops at them, instead of stepping through them 9 bytes at a time as empty records
    of opcode 0 (once 3.5 MB/s)."""
    data = standard_session.path.read_bytes()
    with open(standard_session.path, "rb") as stream:
        chunks = make_reader(stream).get_summary().chunk_indexes
    third = chunks[2]
    path = tmp_path / "zeros.mcap"
    path.write_bytes(data[: third.chunk_start_offset] + bytes(64 * 1024 * 1024))
    session = read_session(path)
    assert session.truncated and session.damage_offset == third.chunk_start_offset
    assert f"no MCAP record at byte {third.chunk_start_offset} (zero-filled)" in session.damage
    complete = read_session(standard_session.path).telemetry_frames()
    got = session.telemetry_frames()
    assert 0 < len(got) < len(complete) and got == complete[: len(got)]
    report = recover_session(path, tmp_path / "recovered.mcap")
    assert report.messages > 0 and not read_session(tmp_path / "recovered.mcap").truncated


def test_session_info_of_a_complete_session(standard_session: Written) -> None:
    info = session_info(standard_session.path)
    assert info["complete"] and not info["truncated"] and info["damage"] is None
    assert info["duration_s"] == pytest.approx(4.0, abs=0.01)
    telemetry = info["topics"]["/obc/telemetry"]
    assert telemetry["messages"] == 2000 and telemetry["rate_hz"] == pytest.approx(500, rel=1e-3)
    setpoints = info["topics"]["/bench/setpoints"]
    assert setpoints["items"] == 2000 and setpoints["rate_hz"] == pytest.approx(500, rel=0.02)
    assert info["topics"]["/link/raw_rx"]["bytes"] > 2000 * 29
    assert info["telemetry"]["profile"] == "standard"
    assert [g["source"] for g in info["gaps"]] == ["recorded"]
    assert [f["code_name"] for f in info["faults"]] == ["WATCHDOG"]
    assert info["metadata"]["session"]["operator_note"] == "round trip"
    import json

    json.dumps(info, allow_nan=False)  # what bench info --json prints


def test_unreadable_file_is_a_session_file_error(
    tmp_path: Path, standard_session: Written, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A file the OS refuses to open (EACCES) is a SessionFileError. ``chmod 0`` does not stop
    root, so the refusal is made by the ``open`` that bench.sessionfile.scan calls: the same for any
    user."""
    path = tmp_path / "locked.mcap"
    path.write_bytes(standard_session.path.read_bytes())
    real_open = open

    def refusing_open(file, *args, **kwargs):
        if Path(file) == path:
            raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(file))
        return real_open(file, *args, **kwargs)

    monkeypatch.setattr(bench.sessionfile.scan, "open", refusing_open, raising=False)
    for action in (read_session, session_info, recover_session):
        with pytest.raises(
            SessionFileError, match="cannot read the file: Permission denied"
        ) as info:
            action(path)
        assert info.value.path == path and "Permission denied" in info.value.problem
    assert not path.with_suffix(".recovered.mcap").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["locked.mcap"]  # no temporary left either
    monkeypatch.undo()
    assert read_session(path).complete  # the file itself is fine


def test_session_and_export_errors_are_usage_errors() -> None:
    """SessionFileError and ExportError join bench.errors (CLI exit code 2); RecordingError is a
    BenchError and an OSError with the errno of its cause."""
    error = SessionFileError("x.mcap", "empty file")
    assert isinstance(error, UsageError) and isinstance(error, ValueError)
    assert (error.path, error.problem, str(error)) == (
        Path("x.mcap"),
        "empty file",
        "x.mcap: empty file",
    )
    export = ExportError("cannot write out: Permission denied", "out")
    assert isinstance(export, UsageError) and isinstance(export, ValueError)
    assert export.path == Path("out") and export.problem.startswith("cannot write")
    recording = RecordingError.wrap("disk full", OSError(errno.ENOSPC, "No space left on device"))
    assert isinstance(recording, BenchError) and isinstance(recording, OSError)
    assert not isinstance(recording, UsageError) and recording.errno == errno.ENOSPC
    assert RecordingError("closed").errno is None
