"""Scanning an MCAP file record by record, tolerant of a damaged tail (the reader and recovery).

:class:`Scanner` walks the file in file order and stops quietly at the first damage: a file cut
anywhere (``kill -9`` while recording, a full disk) is read up to the cut. A chunk is used only
whole and with a matching CRC, so no half-written data is ever returned. Files that are not MCAP
at all, empty, or cut inside the header raise :class:`bench.errors.SessionFileError`.

The messages of a chunk come as one :class:`MessageBlock`: columns (numpy arrays) over the
decompressed chunk, found by runs of records of one size, so that the fixed-size telemetry
records are read in bulk rather than one object per message.
"""

from __future__ import annotations

import io
import os
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Header, Metadata, Schema

from bench.errors import SessionFileError

__all__ = ["MCAP_MAGIC", "MessageBlock", "Scanner"]

MCAP_MAGIC: Final = b"\x89MCAP0\r\n"
_RECORD_HEAD: Final = struct.Struct("<BQ")  # opcode, length
_CHUNK_HEAD: Final = struct.Struct("<QQQII")  # start, end, uncompressed size, crc, name length
_MESSAGE_HEAD: Final = 22  # channel id u16, sequence u32, log time u64, publish time u64
# a message record from its opcode to its payload (31 bytes)
_MESSAGE_RECORD: Final = np.dtype(
    [
        ("opcode", "u1"),
        ("length", "<u8"),
        ("channel", "<u2"),
        ("sequence", "<u4"),
        ("log_time", "<u8"),
        ("publish_time", "<u8"),
    ]
)
_PARSED: Final = {int(Opcode.SCHEMA): Schema, int(Opcode.CHANNEL): Channel}


class _Damage(Exception):
    pass


@dataclass(frozen=True)
class MessageBlock:
    """Consecutive messages of one chunk (or a message outside any chunk), in file order, as
    columns over ``data``: message ``i`` has its payload at ``data[offset[i]:offset[i] +
    length[i]]``."""

    data: bytes
    channel: np.ndarray  # uint16
    sequence: np.ndarray  # uint32
    log_time: np.ndarray  # uint64
    publish_time: np.ndarray  # uint64
    offset: np.ndarray  # int64
    length: np.ndarray  # int64

    def __len__(self) -> int:
        return len(self.channel)

    def payload(self, i: int) -> bytes:
        start = int(self.offset[i])
        return self.data[start : start + int(self.length[i])]

    def payloads(self, rows: np.ndarray, dtype: np.dtype) -> np.ndarray:
        """The payloads of ``rows`` (all ``dtype.itemsize`` long) as one array of ``dtype``."""
        return _gather(self.data, self.offset[rows], dtype)


def _gather(data: bytes, starts: np.ndarray, dtype: np.dtype) -> np.ndarray:
    """``dtype`` records at byte offsets ``starts`` of ``data``: one strided copy when they are
    evenly spaced (a run of equal records), else a gather."""
    width = dtype.itemsize
    n = len(starts)
    if n == 0:
        return np.zeros(0, dtype=dtype)
    buf = np.frombuffer(data, dtype=np.uint8)
    first = int(starts[0])
    stride = int(starts[1] - starts[0]) if n > 1 else width
    if stride > 0 and (n < 3 or bool((np.diff(starts) == stride).all())):
        rows = np.lib.stride_tricks.as_strided(
            buf[first:], shape=(n, width), strides=(stride, 1), writeable=False
        )
    else:
        rows = buf[starts[:, None] + np.arange(width)]
    return np.ascontiguousarray(rows).view(dtype).reshape(n)


def _run_length(data: bytes, pos: int, size: int, end: int) -> int:
    """How many message records of ``size`` bytes (header included) follow one another from
    ``pos`` (at least the one there)."""
    after = pos + size
    if (
        after + 9 > end
        or data[after] != Opcode.MESSAGE
        or data[after + 1 : after + 9] != data[pos + 1 : pos + 9]
    ):
        return 1
    limit = (end - pos) // size
    kind = np.dtype(
        {
            "names": ["opcode", "length"],
            "formats": ["u1", "<u8"],
            "offsets": [0, 1],
            "itemsize": size,
        }
    )
    records = np.ndarray(shape=(limit,), dtype=kind, buffer=data, offset=pos)
    length = size - 9
    count, window = 1, 64
    while count < limit:
        part = records[count : count + window]
        same = (part["opcode"] == Opcode.MESSAGE) & (part["length"] == length)
        if not same.all():
            return count + int(np.argmin(same))
        count += len(part)
        window *= 2
    return count


def _block(data: bytes, starts: list[np.ndarray]) -> MessageBlock:
    positions = np.concatenate(starts) if len(starts) > 1 else starts[0]
    head = _gather(data, positions, _MESSAGE_RECORD)
    return MessageBlock(
        data=data,
        channel=head["channel"],
        sequence=head["sequence"],
        log_time=head["log_time"],
        publish_time=head["publish_time"],
        offset=positions + (9 + _MESSAGE_HEAD),
        length=head["length"].astype(np.int64) - _MESSAGE_HEAD,
    )


def _chunk_records(data: bytes, where: int) -> list[Any]:
    """The records of a decompressed chunk: Schema and Channel records, and the messages
    between them as MessageBlocks. Raises _Damage if the chunk is not a sequence of records."""
    out: list[Any] = []
    starts: list[np.ndarray] = []
    pos, end = 0, len(data)
    head = _RECORD_HEAD.unpack_from
    while pos < end:
        if pos + 9 > end:
            raise _Damage(f"chunk at byte {where}: record header cut at {pos}")
        opcode, length = head(data, pos)
        stop = pos + 9 + length
        if stop > end:
            raise _Damage(f"chunk at byte {where}: record overruns the chunk")
        if opcode == Opcode.MESSAGE:
            if length < _MESSAGE_HEAD:
                raise _Damage(f"chunk at byte {where}: message record of {length} bytes")
            count = _run_length(data, pos, 9 + length, end)
            starts.append(pos + (9 + length) * np.arange(count, dtype=np.int64))
            pos += (9 + length) * count
            continue
        kind = _PARSED.get(opcode)
        if kind is not None:
            if starts:
                out.append(_block(data, starts))
                starts = []
            out.append(kind.read(ReadDataStream(io.BytesIO(data[pos + 9 : stop]))))
        pos = stop
    if starts:
        out.append(_block(data, starts))
    return out


class Scanner:
    """Iterates the records of an MCAP file in file order: ``Schema``, ``Channel`` and
    ``Metadata`` records, and the messages as :class:`MessageBlock`\\ s. Stops quietly at the
    first damage; afterwards ``complete``, ``damage`` and ``damage_offset`` say how the file
    ended."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.complete = False
        self.damage: str | None = None
        self.damage_offset: int | None = None
        self.header: Header | None = None
        try:
            self.size = self.path.stat().st_size
        except OSError as error:
            raise SessionFileError(path, f"cannot read the file: {error.strerror}") from error

    def __iter__(self) -> Iterator[Any]:
        try:
            with open(self.path, "rb") as stream:
                data = stream.read()
        except OSError as error:
            raise SessionFileError(self.path, f"cannot read the file: {error.strerror}") from error
        self._check_magic(data)
        self.size = len(data)
        good = len(MCAP_MAGIC)
        try:
            for record, end in self._records(data, good):
                if record is not None:
                    if isinstance(record, list):
                        yield from record
                    else:
                        yield record
                good = end
            self.complete = True
        except SessionFileError:
            raise
        except (
            _Damage,
            McapError,
            struct.error,
            ValueError,
            UnicodeDecodeError,
            EOFError,
        ) as error:
            if self.header is None:
                raise SessionFileError(
                    self.path,
                    f"file ends or is damaged inside the MCAP header ({self.size} bytes): "
                    f"{_describe(error)}",
                ) from error
            self.damage_offset = good
            self.damage = (
                f"unreadable after byte {good} of {self.size}: {_describe(error)}"
                if good < self.size
                else f"file ends after byte {good} without its summary"
            )

    def _records(self, data: bytes, pos: int) -> Iterator[tuple[Any, int]]:
        """``(record or list of records or None, end offset)`` of each record from ``pos``, up
        to the footer and the closing magic; raises at the first damage."""
        size = len(data)
        head = _RECORD_HEAD.unpack_from
        while True:
            if pos + 9 > size:
                raise EOFError("the file ends inside a record" if pos < size else "")
            opcode, length = head(data, pos)
            if length > size:
                raise _Damage(f"record of {length} bytes in a file of {size}")
            body, stop = pos + 9, pos + 9 + length
            if stop > size:
                raise EOFError("the file ends inside a record")
            if self.header is None:
                if opcode != Opcode.HEADER:
                    raise SessionFileError(
                        self.path,
                        f"not a valid MCAP file: the first record is {_record_name(opcode)}, "
                        "not a Header",
                    )
                self.header = Header.read(_stream(data, body, stop))
                yield None, stop
            elif opcode == Opcode.CHUNK:
                yield _chunk(data, body, stop, pos), stop
            elif opcode == Opcode.MESSAGE:
                if length < _MESSAGE_HEAD:
                    raise _Damage(f"message record of {length} bytes")
                yield _block(data, [np.array([pos], dtype=np.int64)]), stop
            elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.METADATA):
                kind = Metadata if opcode == Opcode.METADATA else _PARSED[opcode]
                yield kind.read(_stream(data, body, stop)), stop
            elif opcode == Opcode.FOOTER:
                if data[stop : stop + len(MCAP_MAGIC)] != MCAP_MAGIC:
                    raise EOFError("the file ends inside its closing magic")
                return
            else:  # indexes, statistics, attachments, ...: not needed to read the session
                yield None, stop
            pos = stop

    def _check_magic(self, data: bytes) -> None:
        head = data[: len(MCAP_MAGIC)]
        if not head:
            raise SessionFileError(self.path, "empty file (0 bytes): not an MCAP session")
        if head != MCAP_MAGIC:
            if len(head) < len(MCAP_MAGIC) and MCAP_MAGIC.startswith(head):
                raise SessionFileError(
                    self.path, f"file ends inside the MCAP magic ({len(head)} bytes)"
                )
            kind = "a text file" if _looks_like_text(data[:512]) else "binary data"
            raise SessionFileError(
                self.path,
                f"not an MCAP file: it starts with {head[:8]!r} ({kind}), not the MCAP magic",
            )


def _stream(data: bytes, start: int, stop: int) -> ReadDataStream:
    return ReadDataStream(io.BytesIO(data[start:stop]))


def _chunk(data: bytes, body: int, stop: int, offset: int) -> list[Any]:
    """The records of the chunk record at ``offset``, all or none (the CRC must match)."""
    _start, _end, uncompressed_size, crc, name_length = _CHUNK_HEAD.unpack_from(data, body)
    pos = body + _CHUNK_HEAD.size
    compression = data[pos : pos + name_length].decode()
    pos += name_length
    (compressed_size,) = struct.unpack_from("<Q", data, pos)
    pos += 8
    if pos + compressed_size > stop:
        raise _Damage(f"chunk at byte {offset}: its data overruns the record")
    compressed = data[pos : pos + compressed_size]
    try:
        if compression == "zstd":
            import zstandard

            content = zstandard.ZstdDecompressor().decompress(
                compressed, max_output_size=uncompressed_size
            )
        elif compression == "lz4":
            import lz4.frame

            content = lz4.frame.decompress(compressed)
        elif compression == "":
            content = compressed
        else:
            raise _Damage(f"chunk at byte {offset}: unknown compression {compression!r}")
    except _Damage:
        raise
    except Exception as error:  # zstd/lz4 errors have no common base
        raise _Damage(f"chunk at byte {offset} does not decompress: {error}") from error
    if len(content) != uncompressed_size:
        raise _Damage(f"chunk at byte {offset}: {len(content)} bytes, expected {uncompressed_size}")
    if crc and zlib.crc32(content) != crc:
        raise _Damage(f"chunk at byte {offset}: CRC mismatch")
    return _chunk_records(content, offset)


def _record_name(opcode: int) -> str:
    try:
        return "a " + Opcode(opcode).name.title().replace("_", "")  # as mcap names its class
    except ValueError:
        return f"an unknown record (opcode {opcode})"


def _describe(error: BaseException) -> str:
    return str(error) or type(error).__name__


def _looks_like_text(data: bytes) -> bool:
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        return False
    return all(ch.isprintable() or ch in "\r\n\t" for ch in text)
