"""A damaged chunk inside a session file is skipped, not taken for the end of the file: the
chunks after it are read by ``read_session``, ``bench info``, ``bench export`` and ``bench
recover``, and the damage names the gap (its bytes, and the messages and OBC times lost where
the file says). Once, the first damaged chunk ended the reading there and the file was called
truncated: a full-length file lost every intact chunk after it. A file that is cut short is
still called truncated, a damaged chunk before the cut or not."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest
from conftest import Written
from mcap.reader import make_reader
from mcap.records import Chunk, ChunkIndex, Message
from mcap.stream_reader import StreamReader, breakup_chunk

from bench.export import export_session
from bench.sessionfile.reader import read_session, session_info
from bench.sessionfile.recover import recover_session

TELEMETRY = "/obc/telemetry"


def chunk_indexes(path: Path) -> list[ChunkIndex]:
    with open(path, "rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None
    return summary.chunk_indexes


def chunk_messages(path: Path, index: ChunkIndex) -> list[Message]:
    """The messages of one chunk of an intact file, as mcap reads them."""
    with open(path, "rb") as stream:
        stream.seek(index.chunk_start_offset)
        chunk = next(StreamReader(stream, skip_magic=True, emit_chunks=True).records)
    assert isinstance(chunk, Chunk)
    return [r for r in breakup_chunk(chunk, validate_crc=True) if isinstance(r, Message)]


def telemetry_channel(path: Path) -> int:
    with open(path, "rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None
    (channel,) = [c.id for c in summary.channels.values() if c.topic == TELEMETRY]
    return channel


def rows_without(path: Path, lost: list[ChunkIndex], upto: int | None = None) -> np.ndarray:
    """The telemetry rows of the intact ``path`` but those of the chunks ``lost`` (and, with
    ``upto``, of the chunks that start at or after it)."""
    table = read_session(path).telemetry_table()
    channel = telemetry_channel(path)
    gone: set[int] = set()
    for index in chunk_indexes(path):
        if index in lost or (upto is not None and index.chunk_start_offset >= upto):
            gone.update(m.log_time for m in chunk_messages(path, index) if m.channel_id == channel)
    return table[~np.isin(table["log_time_ns"], list(gone))]


def damaged_copy(source: Path, target: Path, start: int, stop: int, cut: int | None = None) -> Path:
    """``source`` with bytes ``start:stop`` inverted (and cut at ``cut``), written to ``target``."""
    data = bytearray(source.read_bytes())
    data[start:stop] = bytes(b ^ 0xFF for b in data[start:stop])
    target.write_bytes(bytes(data[:cut]))
    return target


# where in the chunk the damage is: inside its compressed data (it does not decompress or its
# CRC does not match), or its record length (outside every CRC: the record's end is lost)
DAMAGE = {
    "data": lambda index: (index.chunk_start_offset + 200, index.chunk_start_offset + 400),
    "crc": lambda index: (
        index.chunk_start_offset + index.chunk_length // 2,
        index.chunk_start_offset + index.chunk_length // 2 + 1,
    ),
    "length": lambda index: (index.chunk_start_offset + 1, index.chunk_start_offset + 9),
}


@pytest.mark.parametrize("kind", sorted(DAMAGE))
def test_a_damaged_middle_chunk_of_a_complete_file_is_skipped_and_named(
    tmp_path: Path, standard_session: Written, kind: str
) -> None:
    intact = standard_session.path
    chunks = chunk_indexes(intact)
    assert len(chunks) > 3
    lost = chunks[1]
    lost_messages = chunk_messages(intact, lost)
    path = damaged_copy(intact, tmp_path / "damaged.mcap", *DAMAGE[kind](lost))

    session = read_session(path)
    whole = read_session(intact)
    assert not session.truncated and not session.complete and session.truncated_at is None
    (region,) = session.damaged
    assert (region.start, region.end) == (
        lost.chunk_start_offset,
        lost.chunk_start_offset + lost.chunk_length,
    )
    assert region.messages == len(lost_messages)
    assert region.times_exact
    assert (region.first_log_time_ns, region.last_log_time_ns) == (
        lost.message_start_time,
        lost.message_end_time,
    )
    assert session.damage_offset == lost.chunk_start_offset
    assert session.damage is not None and "truncated" not in session.damage
    assert f"{lost.chunk_length} bytes at byte {lost.chunk_start_offset} skipped" in session.damage
    assert f"{len(lost_messages)} messages lost" in session.damage
    # every intact chunk after the damaged one is read: all but its messages
    assert session.message_count == whole.message_count - len(lost_messages)
    table = session.telemetry_table()
    expected = rows_without(intact, [lost])
    assert np.array_equal(table, expected)
    assert table["log_time_ns"][-1] == whole.telemetry_table()["log_time_ns"][-1]
    assert session.metadata["config_end"] == whole.metadata["config_end"]  # written at the end
    assert session.orphan_messages == 0

    info = session_info(path)
    assert info == session_info(path, from_summary=False)
    json.dumps(info, allow_nan=False)
    assert (info["complete"], info["truncated"], info["damage"]) == (False, False, session.damage)
    assert info["messages"] == whole.message_count - len(lost_messages)
    assert info["telemetry"]["samples"] == len(expected)
    (entry,) = info["damaged"]
    assert entry["start_byte"] == lost.chunk_start_offset
    assert entry["end_byte"] == lost.chunk_start_offset + lost.chunk_length
    assert entry["messages_lost"] == len(lost_messages)
    assert entry["start_s"] == lost.message_start_time / 1e9
    assert entry["end_s"] == lost.message_end_time / 1e9

    report = recover_session(path, tmp_path / "recovered.mcap")
    assert not report.source_complete and not report.source_truncated
    assert report.damage == session.damage and report.damaged == session.damaged
    assert report.messages == whole.message_count - len(lost_messages)
    recovered = read_session(report.output)
    assert recovered.complete and np.array_equal(recovered.telemetry_table(), expected)
    said = recovered.metadata["recovery"]
    assert said["source_complete"] == "false" and said["source_truncated"] == "false"
    assert said["damage"] == session.damage
    assert json.loads(said["damaged"])[0]["messages_lost"] == len(lost_messages)

    reported: list[str] = []
    export_session(path, "csv", tmp_path / "csv", on_damage=reported.append)
    assert reported == [session.damage]
    with open(tmp_path / "csv" / "telemetry.csv") as stream:
        rows = sum(1 for _ in stream) - 1
    assert rows == len(session.telemetry())
    metadata = json.loads((tmp_path / "csv" / "metadata.json").read_text())
    assert metadata["damage"] == session.damage and metadata["truncated"] is False


def test_a_damaged_first_chunk_keeps_the_channels_from_the_summary(
    tmp_path: Path, standard_session: Written
) -> None:
    """The first chunk holds the channel records: the later messages get theirs from the
    summary, instead of being left out as messages of no channel."""
    intact = standard_session.path
    first = chunk_indexes(intact)[0]
    path = damaged_copy(intact, tmp_path / "first.mcap", *DAMAGE["data"](first))
    session = read_session(path)
    assert not session.truncated and session.orphan_messages == 0
    assert [r.start for r in session.damaged] == [first.chunk_start_offset]
    assert np.array_equal(session.telemetry_table(), rows_without(intact, [first]))
    report = recover_session(path, tmp_path / "recovered.mcap")
    assert report.topic_counts[TELEMETRY] == len(session.telemetry_table())


def test_a_chunk_whose_opcode_is_damaged_is_not_skipped_silently(
    tmp_path: Path, standard_session: Written
) -> None:
    """A chunk opcode damaged into a private record's (0x80 and above, which a reader passes
    over) leaves every record whole: the summary's chunk count and index name the chunk."""
    intact = standard_session.path
    lost = chunk_indexes(intact)[2]
    at = lost.chunk_start_offset
    path = damaged_copy(intact, tmp_path / "opcode.mcap", at, at + 1)
    session = read_session(path)
    assert not session.complete and not session.truncated
    (region,) = session.damaged
    assert (region.start, region.end) == (at, at + lost.chunk_length)
    assert region.messages == len(chunk_messages(intact, lost))
    assert "where the summary indexes one" in region.reason
    assert np.array_equal(session.telemetry_table(), rows_without(intact, [lost]))


@pytest.mark.parametrize("kind", sorted(DAMAGE))
def test_a_truncated_file_with_a_damaged_middle_chunk(
    tmp_path: Path, standard_session: Written, kind: str
) -> None:
    """No summary then: a chunk whose record is whole is skipped to its end, its messages
    counted from its message indexes; one whose record length is lost, to the next chunk record
    that is whole, its messages and times unknown but bounded. The cut is still the end."""
    intact = standard_session.path
    chunks = chunk_indexes(intact)
    lost = chunks[1]
    cut = chunks[4].chunk_start_offset + chunks[4].chunk_length // 2
    path = damaged_copy(intact, tmp_path / "cut.mcap", *DAMAGE[kind](lost), cut=cut)

    session = read_session(path)
    # chunks 0, 2 and 3 are read: what the cut file alone gives, but the damaged chunk's rows
    expected = rows_without(intact, [lost], upto=chunks[4].chunk_start_offset)
    assert np.array_equal(session.telemetry_table(), expected)
    cut_only = tmp_path / "cut_only.mcap"
    cut_only.write_bytes(intact.read_bytes()[:cut])
    assert len(read_session(cut_only).telemetry_table()) > len(expected) > 0
    assert session.truncated and not session.complete
    assert session.truncated_at == chunks[4].chunk_start_offset
    (region,) = session.damaged
    assert region.start == lost.chunk_start_offset == session.damage_offset
    if kind == "length":  # skipped to the next chunk; the message indexes between are lost
        assert region.end == chunks[2].chunk_start_offset
        assert region.messages is None and not region.times_exact
        assert region.first_log_time_ns is not None and region.last_log_time_ns is not None
        assert region.first_log_time_ns <= lost.message_start_time
        assert region.last_log_time_ns >= lost.message_end_time
        assert "somewhere between OBC time" in region.describe()
    else:  # the record is whole: its message indexes follow it
        assert region.end == lost.chunk_start_offset + lost.chunk_length
        assert region.messages == len(chunk_messages(intact, lost))
        assert (region.first_log_time_ns, region.last_log_time_ns) == (
            lost.message_start_time,
            lost.message_end_time,
        )
    assert session.damage is not None
    assert session.damage.startswith(region.describe())
    assert session.damage.endswith(
        f"unreadable after byte {session.truncated_at} of {cut}: the file ends inside a record"
    )

    info = session_info(path)
    assert info["truncated"] and not info["complete"] and info["damage"] == session.damage
    assert [entry["start_byte"] for entry in info["damaged"]] == [lost.chunk_start_offset]
    report = recover_session(path, tmp_path / "recovered.mcap")
    assert report.source_truncated and report.damaged == session.damaged
    assert np.array_equal(read_session(report.output).telemetry_table(), expected)


def test_a_damaged_region_of_several_records_is_one_gap(
    tmp_path: Path, standard_session: Written
) -> None:
    """Damage over a chunk, its message indexes and the start of the next chunk: one region, to
    the first record the summary indexes that reads again."""
    intact = standard_session.path
    chunks = chunk_indexes(intact)
    start = chunks[1].chunk_start_offset
    path = damaged_copy(intact, tmp_path / "wide.mcap", start, chunks[2].chunk_start_offset + 40)
    session = read_session(path)
    assert not session.truncated
    (region,) = session.damaged
    assert region.start == start
    assert region.end == chunks[2].chunk_start_offset + chunks[2].chunk_length
    assert (region.first_log_time_ns, region.last_log_time_ns) == (
        chunks[1].message_start_time,
        chunks[2].message_end_time,
    )
    assert np.array_equal(session.telemetry_table(), rows_without(intact, chunks[1:3]))


def test_damage_only_in_a_message_index_loses_no_messages(
    tmp_path: Path, standard_session: Written
) -> None:
    intact = standard_session.path
    chunk = chunk_indexes(intact)[1]
    at = chunk.chunk_start_offset + chunk.chunk_length  # its first message index record
    path = damaged_copy(intact, tmp_path / "index.mcap", at + 1, at + 9)
    session = read_session(path)
    assert not session.truncated and not session.complete
    (region,) = session.damaged
    assert region.start == at and region.messages == 0
    assert "no messages lost" in (session.damage or "")
    assert session.message_count == read_session(intact).message_count


def test_a_chunk_claiming_a_size_it_does_not_have_is_skipped(
    tmp_path: Path, standard_session: Written
) -> None:
    """A header field outside the CRC (the uncompressed size) damaged: that chunk only."""
    intact = standard_session.path
    chunks = chunk_indexes(intact)
    at = chunks[2].chunk_start_offset + 9 + 16
    data = bytearray(intact.read_bytes())
    data[at : at + 8] = struct.pack("<Q", 2**40)
    path = tmp_path / "sized.mcap"
    path.write_bytes(bytes(data))
    session = read_session(path)
    assert [r.start for r in session.damaged] == [chunks[2].chunk_start_offset]
    assert np.array_equal(session.telemetry_table(), rows_without(intact, [chunks[2]]))
