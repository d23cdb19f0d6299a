"""A chunk header is not covered by the chunk's CRC: one damaged to claim an absurd
uncompressed size is skipped like any damaged chunk. Regression found by
fuzz/fuzz_session.py (inputs in fuzz/regressions/session): the sizes went to zstandard's
multi_decompress_to_buffer, which allocated them first, and ``read_session`` was a MemoryError."""

from __future__ import annotations

import struct
from pathlib import Path

import pytest
from conftest import Written
from mcap.reader import make_reader

from bench.sessionfile.reader import read_session, session_info

CHUNK_SIZE_FIELD = 9 + 16  # record opcode and length, message start and end times


@pytest.mark.parametrize("claimed", [2**62, 2**64 - 1, 2**40])
@pytest.mark.parametrize("which", [0, 2])
def test_a_chunk_claiming_an_absurd_size_is_skipped(
    tmp_path: Path, standard_session: Written, claimed: int, which: int
) -> None:
    data = bytearray(standard_session.path.read_bytes())
    with open(standard_session.path, "rb") as stream:
        chunks = make_reader(stream).get_summary().chunk_indexes
    assert len(chunks) > 3  # several chunks: decompressed together when intact
    at = chunks[which].chunk_start_offset + CHUNK_SIZE_FIELD
    data[at : at + 8] = struct.pack("<Q", claimed)
    path = tmp_path / "sized.mcap"
    path.write_bytes(bytes(data))
    session = read_session(path)
    assert not session.truncated and session.damage_offset == chunks[which].chunk_start_offset
    assert [region.start for region in session.damaged] == [chunks[which].chunk_start_offset]
    assert "chunk" in (session.damage or "")
    complete = read_session(standard_session.path).telemetry_frames()
    got = session.telemetry_frames()
    assert 0 < len(got) < len(complete) and got[-1] == complete[-1]
    remaining = iter(complete)  # in order, none twice: the intact file's minus the lost
    assert all(frame in remaining for frame in got)
    info = session_info(path)
    assert not info["truncated"] and not info["complete"]
