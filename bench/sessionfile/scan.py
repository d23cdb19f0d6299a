"""Scanning an MCAP file record by record, tolerant of a damaged tail (the reader and recovery).

:class:`Scanner` walks the file in file order and stops quietly at the first damage: a file cut
anywhere (``kill -9`` while recording, a full disk) is read up to the cut. A chunk is used only
whole and with a matching CRC, so no half-written data is ever returned. Files that are not MCAP
at all, empty, or cut inside the header raise :class:`bench.errors.SessionFileError`.

The messages of a chunk come as :class:`MessageRun`\\ s: runs of records of one size, each a
structured array over the decompressed chunk, so that the fixed-size telemetry records are read
in bulk rather than one object per message.
"""

from __future__ import annotations

import contextlib
import functools
import io
import os
import struct
import zlib
from collections.abc import Callable, Collection, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Header, Metadata, Schema, Statistics

from bench.errors import SessionFileError

__all__ = ["MCAP_MAGIC", "MessageRun", "Scanner", "run_dtype"]

MCAP_MAGIC: Final = b"\x89MCAP0\r\n"
_RECORD_HEAD: Final = struct.Struct("<BQ")  # opcode, length
# the opcodes MCAP defines; 0x80 and above are private records, which a reader skips; anything
# else (0x00 above all: a zero-filled region, as a crash or a disk leaves) is no record
_MCAP_OPCODES: Final = frozenset(int(opcode) for opcode in Opcode)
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
# the records parsed with mcap's own classes (each has a classmethod ``read``)
_PARSED: Final[dict[int, type[Schema] | type[Channel]]] = {
    int(Opcode.SCHEMA): Schema,
    int(Opcode.CHANNEL): Channel,
}


class _Damage(Exception):
    pass


# what a damaged file raises while it is read (a cut record, a bad chunk, a bad string)
_DAMAGE: Final = (_Damage, McapError, struct.error, ValueError, UnicodeDecodeError, EOFError)


@functools.cache
def run_dtype(payload_size: int, payload: Any = None) -> np.dtype:
    """The dtype of a message record (header included) whose payload is ``payload_size`` bytes:
    its fields ``channel``, ``sequence``, ``log_time``, ``publish_time`` and ``payload`` (raw
    bytes, or of the dtype ``payload``)."""
    fields: dict[str, Any] = dict(_MESSAGE_RECORD.fields or {})
    names = [*fields, "payload"]
    formats = [fields[name][0] for name in fields]
    offsets = [fields[name][1] for name in fields]
    return np.dtype(
        {
            "names": names,
            "formats": [
                *formats,
                np.dtype((np.void, payload_size)) if payload is None else payload,
            ],
            "offsets": [*offsets, _MESSAGE_RECORD.itemsize],
            "itemsize": _MESSAGE_RECORD.itemsize + payload_size,
        }
    )


@dataclass(frozen=True)
class MessageRun:
    """Consecutive message records of one size, in file order: ``records`` is a structured
    array over the decompressed chunk (no copy), of :func:`run_dtype`."""

    records: np.ndarray
    data: memoryview  # the chunk (or file) the records are in
    offset: int  # of the first record in ``data``

    @property
    def payload_size(self) -> int:
        return self.records.dtype.itemsize - _MESSAGE_RECORD.itemsize

    def __len__(self) -> int:
        return len(self.records)

    def payload(self, i: int) -> memoryview:
        """The payload of message ``i`` (a view of the chunk, not a copy)."""
        start = self.offset + i * self.records.dtype.itemsize + _MESSAGE_RECORD.itemsize
        return self.data[start : start + self.payload_size]


@functools.cache
def _heads(size: int) -> np.dtype:
    """The opcode and length of records ``size`` bytes apart."""
    return np.dtype(
        {
            "names": ["opcode", "length"],
            "formats": ["u1", "<u8"],
            "offsets": [0, 1],
            "itemsize": size,
        }
    )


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
    records = np.ndarray(shape=(limit,), dtype=_heads(size), buffer=data, offset=pos)
    same = (records["opcode"] == Opcode.MESSAGE) & (records["length"] == size - 9)
    return limit if bool(same.all()) else int(np.argmin(same))


def _run(data: Any, pos: int, payload_size: int, count: int) -> MessageRun:
    records = np.ndarray(shape=(count,), dtype=run_dtype(payload_size), buffer=data, offset=pos)
    return MessageRun(records, memoryview(data), pos)


def _chunk_records(data: bytes, where: int) -> list[Any]:
    """The records of a decompressed chunk: Schema and Channel records, and the messages as
    MessageRuns. Raises _Damage if the chunk is not a sequence of records."""
    out: list[Any] = []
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
            out.append(_run(data, pos, length - _MESSAGE_HEAD, count))
            pos += (9 + length) * count
            continue
        kind = _PARSED.get(opcode)
        if kind is not None:
            out.append(kind.read(ReadDataStream(io.BytesIO(data[pos + 9 : stop]))))
        pos = stop
    return out


class Scanner:
    """Iterates the records of an MCAP file in file order: ``Schema``, ``Channel`` and
    ``Metadata`` records, and the messages as :class:`MessageRun`\\ s. Stops quietly at the
    first damage; afterwards ``complete``, ``damage`` and ``damage_offset`` say how the file
    ended."""

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        only_topics: Collection[str] | None = None,
        only_if: Callable[[dict[str, dict[str, str]]], bool] | None = None,
    ) -> None:
        self.path = Path(path)
        # only the messages of these topics, when the file's summary indexes its chunks (and
        # ``only_if`` of its metadata records, by name, is true): the other chunks are still
        # decompressed and their CRCs checked, but not parsed
        self.only_topics = None if only_topics is None else frozenset(only_topics)
        self.only_if = only_if
        self.filtered = False  # True once chunks were left unparsed (only_topics applied)
        self.statistics: Statistics | None = None  # the summary's, when the file has one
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
            items: list[tuple[Any, int]] = []  # the records up to the first damage, unparsed
            failure: BaseException | None = None
            try:
                items.extend(self._records(data, good))
            except SessionFileError:
                raise
            except _DAMAGE as error:  # after what came before it
                failure = error
            chunks = [item for item, _ in items if isinstance(item, _ChunkRecord)]
            parse = self._chunks_to_parse(chunks, items) if failure is None else None
            if parse is not None:  # the chunks that define them may not be parsed
                yield from (item for item, _ in items if isinstance(item, (Schema, Channel)))
            contents = _contents(chunks)
            for item, end in items:
                if isinstance(item, _ChunkRecord):
                    content = next(contents)
                    if isinstance(content, _Damage):
                        raise content
                    if parse is None or item.offset in parse:
                        yield from _chunk_records(content, item.offset)
                elif isinstance(item, list):
                    yield from item
                elif item is not None and not isinstance(item, _ChunkIndexed):
                    yield item
                good = end
            if failure is not None:
                raise failure
            self.complete = True
        except SessionFileError:
            raise
        except _DAMAGE as error:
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
            if opcode not in _MCAP_OPCODES and opcode < 0x80:
                zeros = opcode == 0 and length == 0
                raise _Damage(
                    f"no MCAP record at byte {pos}"
                    + (" (zero-filled)" if zeros else f" (opcode 0x{opcode:02x})")
                )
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
                yield _ChunkRecord.at(data, body, stop, pos), stop
            elif opcode == Opcode.MESSAGE:
                if length < _MESSAGE_HEAD:
                    raise _Damage(f"message record of {length} bytes")
                yield _run(data, pos, length - _MESSAGE_HEAD, 1), stop
            elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.METADATA):
                stream = _stream(data, body, stop)
                if opcode == Opcode.METADATA:
                    yield Metadata.read(stream), stop
                else:
                    yield _PARSED[opcode].read(stream), stop
            elif opcode == Opcode.CHUNK_INDEX and self.only_topics is not None:
                # a malformed index is no damage to the data: the filter is then not used
                yield _ChunkIndexed.at(data, body, stop), stop
            elif opcode == Opcode.STATISTICS:
                with contextlib.suppress(*_DAMAGE):  # likewise: no statistics then
                    self.statistics = Statistics.read(_stream(data, body, stop))
                yield None, stop
            elif opcode == Opcode.FOOTER:
                if data[stop : stop + len(MCAP_MAGIC)] != MCAP_MAGIC:
                    raise EOFError("the file ends inside its closing magic")
                return
            else:  # indexes, statistics, attachments, ...: not needed to read the session
                yield None, stop
            pos = stop

    def _chunks_to_parse(
        self, chunks: list[_ChunkRecord], items: list[tuple[Any, int]]
    ) -> frozenset[int] | None:
        """The offsets of the chunks that hold messages of ``only_topics``, by the summary's
        chunk indexes; None (parse them all) without ``only_topics`` or an index of every
        chunk."""
        if self.only_topics is None:
            return None
        indexes = [item for item, _ in items if isinstance(item, _ChunkIndexed)]
        if {i.chunk_start_offset for i in indexes} != {chunk.offset for chunk in chunks}:
            return None
        if any(not i.channels for i in indexes):  # indexed without message indexes
            return None
        metadata = {
            item.name: dict(item.metadata) for item, _ in items if isinstance(item, Metadata)
        }
        if self.only_if is not None and not self.only_if(metadata):
            return None
        wanted = {
            item.id
            for item, _ in items
            if isinstance(item, Channel) and item.topic in self.only_topics
        }
        self.filtered = True
        return frozenset(i.chunk_start_offset for i in indexes if wanted.intersection(i.channels))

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


@dataclass(frozen=True)
class _ChunkRecord:
    """A chunk record: its header fields and its (compressed) data."""

    offset: int  # of the record in the file
    uncompressed_size: int
    crc: int
    compression: str
    data: memoryview

    @classmethod
    def at(cls, data: bytes, body: int, stop: int, offset: int) -> _ChunkRecord:
        _start, _end, uncompressed_size, crc, name_length = _CHUNK_HEAD.unpack_from(data, body)
        pos = body + _CHUNK_HEAD.size
        compression = data[pos : pos + name_length].decode()
        pos += name_length
        (compressed_size,) = struct.unpack_from("<Q", data, pos)
        pos += 8
        if pos + compressed_size > stop:
            raise _Damage(f"chunk at byte {offset}: its data overruns the record")
        view = memoryview(data)[pos : pos + compressed_size]
        return cls(offset, uncompressed_size, crc, compression, view)

    def decompress(self) -> Any:
        """The content (a bytes-like object); _Damage if it does not decompress."""
        try:
            if self.compression == "zstd":
                import zstandard

                return zstandard.ZstdDecompressor().decompress(
                    self.data, max_output_size=self.uncompressed_size
                )
            if self.compression == "lz4":
                import lz4.frame

                return lz4.frame.decompress(self.data)
            if self.compression == "":
                return self.data
        except Exception as error:  # zstd/lz4 errors have no common base
            raise _Damage(f"chunk at byte {self.offset} does not decompress: {error}") from error
        raise _Damage(f"chunk at byte {self.offset}: unknown compression {self.compression!r}")

    def check(self, content: Any) -> memoryview:
        """``content`` if it is whole and its CRC matches, else _Damage."""
        if len(content) != self.uncompressed_size:
            raise _Damage(
                f"chunk at byte {self.offset}: {len(content)} bytes, expected "
                f"{self.uncompressed_size}"
            )
        if self.crc and zlib.crc32(content) != self.crc:
            raise _Damage(f"chunk at byte {self.offset}: CRC mismatch")
        return memoryview(content)


@dataclass(frozen=True)
class _ChunkIndexed:
    """What a ChunkIndex record says that the filtered scan needs: where the chunk is, and the
    channels it has messages of (the keys of its message index offsets). mcap's
    ``ChunkIndex.read`` builds a dict per record, a sixth of ``bench info``'s time."""

    chunk_start_offset: int
    channels: frozenset[int]

    @classmethod
    def at(cls, data: bytes, body: int, stop: int) -> _ChunkIndexed | None:
        """The index at ``body``; None if it is malformed (cut, or its offsets overrun it)."""
        # message start and end time, chunk start offset, chunk length (u64 each), then the
        # message index offsets: a u32 byte length and entries of (channel u16, offset u64)
        first = body + _CHUNK_INDEX_HEAD.size
        if first > stop:
            return None
        start, map_bytes = _CHUNK_INDEX_HEAD.unpack_from(data, body)
        if map_bytes % 10 or first + map_bytes > stop:
            return None
        keys = np.ndarray((map_bytes // 10,), dtype=_INDEX_ENTRY, buffer=data, offset=first)
        return cls(start, frozenset(keys["channel"].tolist()))


_CHUNK_INDEX_HEAD: Final = struct.Struct("<16xQ8xI")
_INDEX_ENTRY: Final = np.dtype({"names": ["channel"], "formats": ["<u2"], "itemsize": 10})


def _contents(chunks: list[_ChunkRecord]) -> Iterator[memoryview | _Damage]:
    """The content of each chunk in order, or the damage that ends the reading. The zstd chunks
    are decompressed all at once, on every core (zstandard's multi_decompress_to_buffer); if
    one of them does not decompress, one at a time up to it."""
    zstd = [chunk for chunk in chunks if chunk.compression == "zstd"]
    together: Any = None
    # all at once only when each chunk's size agrees with the one its zstd frame carries: the
    # sizes are allocated before anything is decompressed, and a chunk header has no CRC (one
    # damaged to claim 2**62 bytes was a MemoryError); else one at a time, up to the damage
    if len(zstd) > 1 and all(_frame_size(chunk) == chunk.uncompressed_size for chunk in zstd):
        import zstandard

        sizes = np.array([chunk.uncompressed_size for chunk in zstd], dtype="<u8")
        with contextlib.suppress(zstandard.ZstdError, MemoryError):
            together = zstandard.ZstdDecompressor().multi_decompress_to_buffer(
                [chunk.data for chunk in zstd], decompressed_sizes=sizes.tobytes(), threads=-1
            )
    k = 0
    for chunk in chunks:
        try:
            if together is not None and chunk.compression == "zstd":
                content = together[k]
                k += 1
            else:
                content = chunk.decompress()
            yield chunk.check(content)
        except _Damage as damage:
            yield damage
            return


def _frame_size(chunk: _ChunkRecord) -> int:
    """The content size a zstd chunk's frame header gives (-1: none, or no frame header)."""
    import zstandard

    try:
        return int(zstandard.frame_content_size(chunk.data))
    except zstandard.ZstdError:
        return -1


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
