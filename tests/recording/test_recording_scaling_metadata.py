"""A session whose scaling metadata holds values the conversions cannot use (a tick rate or an
encoder resolution of 0, a gear ratio of 0, a NaN) reads, and asking for its telemetry is a
SessionFileError that names the value. Regressions found by fuzz/fuzz_session.py: before, a
ZeroDivisionError from ``telemetry()``, ``telemetry_frames()``, ``gaps()`` and
``bench info``."""

from __future__ import annotations

import io
import struct
from pathlib import Path

import pytest
from conftest import Written
from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.records import Metadata

from bench.errors import SessionFileError
from bench.sessionfile.metadata import scaling_from_metadata
from bench.sessionfile.reader import read_session, session_info

MAGIC = b"\x89MCAP0\r\n"
METADATA = 0x0C


def with_scaling_value(data: bytes, key: str, value: str) -> bytes:
    """The session file ``data`` with one value of its ``scaling`` metadata record replaced."""
    out, pos = bytearray(data[: len(MAGIC)]), len(MAGIC)
    while pos < len(data) - len(MAGIC):
        opcode, length = struct.unpack_from("<BQ", data, pos)
        record = data[pos : pos + 9 + length]
        if opcode == METADATA:
            metadata = Metadata.read(ReadDataStream(io.BytesIO(record[9:])))
            if metadata.name == "scaling":
                metadata.metadata = {**metadata.metadata, key: value}
                builder = RecordBuilder()
                metadata.write(builder)
                record = builder.end()
        out += record
        pos += 9 + length
    return bytes(out + data[pos:])


@pytest.mark.parametrize(
    ("key", "value", "problem"),
    [
        ("tick_rate_hz", "0", "tick_rate_hz = 0"),
        ("tick_rate_hz", "-2000", "tick_rate_hz = -2000"),
        ("tick_rate_hz", "2000000000", "tick_rate_hz = 2000000000"),
        ("encoder_counts_per_rev", "0", "encoder_counts_per_rev = 0"),
        ("gear_ratio", "0", "gear_ratio = 0.0"),
        ("gear_ratio", "nan", "gear_ratio = nan"),
        ("pot_deg_per_lsb", "inf", "pot_deg_per_lsb = inf"),
        ("max_current_a", "-inf", "max_current_a = -inf"),
    ],
)
def test_unusable_scaling_is_a_session_file_error_naming_it(
    tmp_path: Path, standard_session: Written, key: str, value: str, problem: str
) -> None:
    path = tmp_path / "s.mcap"
    path.write_bytes(with_scaling_value(standard_session.path.read_bytes(), key, value))
    session = read_session(path)
    assert session.complete and session.scaling is None
    assert problem in (session.scaling_problem or "")
    for call in (session.telemetry_table, session.telemetry, session.telemetry_frames):
        with pytest.raises(SessionFileError, match=rf"scaling metadata unusable: .*{problem}"):
            call()
    session.gaps()  # the recorded gaps; the telemetry's holes need the scaling
    with pytest.raises(SessionFileError, match=problem):
        session_info(path)
    assert len(session.setpoints()) > 0  # what needs no scaling still reads
    assert session.events()


def test_usable_scaling_reads_as_written(standard_session: Written) -> None:
    session = read_session(standard_session.path)
    assert session.scaling_problem is None
    assert session.scaling == scaling_from_metadata(session.metadata)
