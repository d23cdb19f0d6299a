"""Scanning an MCAP file record by record, tolerant of damage (the reader and recovery).

:class:`Scanner` walks the file in file order. A file cut anywhere (``kill -9`` while
recording, a full disk) is read up to the cut, and called truncated. Damage inside a file (a
chunk that does not decompress or fails its CRC, bytes that are no records) is skipped to the
next record the summary indexes or, without a summary, to the next whole chunk record, and
each gap is named (:class:`DamagedRegion`: bytes, and the messages and times lost where the
file says). A chunk is used only whole and with a matching CRC, so no half-written or damaged
data is ever returned. Files that are not MCAP at all, empty, or cut inside the header raise
:class:`bench.errors.SessionFileError`.

The messages of a chunk come as :class:`MessageRun`\\ s: runs of records of one size, each a
structured array over the decompressed chunk, so that the fixed-size telemetry records are read
in bulk rather than one object per message.
"""

from __future__ import annotations

import bisect
import contextlib
import functools
import io
import os
import struct
import zlib
from collections.abc import Callable, Collection, Iterable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    ChunkIndex,
    Footer,
    Header,
    MessageIndex,
    Metadata,
    Schema,
    Statistics,
)

from bench.errors import SessionFileError

if TYPE_CHECKING:
    from mcap.summary import Summary

__all__ = ["MCAP_MAGIC", "DamagedRegion", "MessageRun", "Scanner", "run_dtype", "with_orphans"]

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


@dataclass(frozen=True)
class DamagedRegion:
    """Bytes of a file that could not be read, between records that could: a chunk that does
    not decompress or whose CRC does not match, or bytes that are no MCAP records, skipped to
    the next record the summary indexes or, without a summary, the next whole chunk. What was
    lost is given where the file says it: the messages the chunks' message indexes list and
    their log times (or the chunk index's times), and the metadata records the summary
    indexes there. Where nothing says, the log times are bounds: those of the messages read
    just before and just after the region (``times_exact`` False)."""

    start: int  # first byte not read
    end: int  # first byte read again
    reason: str
    messages: int | None = None  # messages lost; None: unknown
    first_log_time_ns: int | None = None  # of the messages lost (ns on the OBC clock)
    last_log_time_ns: int | None = None
    times_exact: bool = True  # False: the times are bounds (the messages either side)
    metadata: tuple[str, ...] = ()  # the names of the metadata records lost

    @property
    def size(self) -> int:
        return self.end - self.start

    def describe(self) -> str:
        """One line: where, why, and what was lost."""
        lost = []
        if self.messages is None:
            lost.append("an unknown number of messages lost")
        elif self.messages:
            lost.append(f"{self.messages} messages lost")
        first, last = self.first_log_time_ns, self.last_log_time_ns
        if self.times_exact and first is not None and last is not None:
            lost.append(f"OBC time {first / 1e9:.3f} s to {last / 1e9:.3f} s")
        elif not self.times_exact and first is not None and last is not None:
            lost.append(f"somewhere between OBC time {first / 1e9:.3f} s and {last / 1e9:.3f} s")
        elif not self.times_exact and first is not None:
            lost.append(f"somewhere after OBC time {first / 1e9:.3f} s")
        elif not self.times_exact and last is not None:
            lost.append(f"somewhere before OBC time {last / 1e9:.3f} s")
        if self.metadata:
            lost.append("metadata " + ", ".join(repr(name) for name in self.metadata) + " lost")
        return f"{self.size} bytes at byte {self.start} skipped ({self.reason}): " + (
            ", ".join(lost) if lost else "no messages lost"
        )

    def as_dict(self) -> dict[str, Any]:
        """JSON-serialisable (``bench info``, the recovery metadata); times in s."""
        first, last = self.first_log_time_ns, self.last_log_time_ns
        return {
            "start_byte": self.start,
            "end_byte": self.end,
            "bytes": self.size,
            "reason": self.reason,
            "messages_lost": self.messages,
            "start_s": None if first is None else first / 1e9,
            "end_s": None if last is None else last / 1e9,
            "times": "exact" if self.times_exact else "bounds",
            "metadata_lost": list(self.metadata),
        }


def with_orphans(damage: str | None, count: int) -> str | None:
    """The damage report with, if any were, the ``count`` messages left out for want of their
    channel added: the records that defined it were in what was lost (the reader's and
    recovery's)."""
    if not (count and damage):
        return damage
    return f"{damage}; {count} messages left out: the records defining their channels were lost"


class Scanner:
    """Iterates the records of an MCAP file in file order: ``Schema``, ``Channel`` and
    ``Metadata`` records, and the messages as :class:`MessageRun`\\ s.

    Damage in the middle of a file is skipped: a chunk that does not decompress or fails its
    CRC, or bytes that are no records, are left out up to the next record the file's summary
    indexes (when its footer and summary are intact) or, without a summary, the next chunk
    record that is whole (its opcode, a length that fits, a consistent header, and data that
    decompresses to its size and CRC); each such gap is a :class:`DamagedRegion` in
    ``damaged``. Reading stops quietly where nothing readable follows: the file is then
    ``truncated`` (``truncated_at`` the first byte not read). Afterwards ``complete`` (read to
    its footer with nothing lost), ``damage`` (every gap and the truncation, in words) and
    ``damage_offset`` (the first damaged byte) say how the file ended."""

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
        self.truncated = False
        self.truncated_at: int | None = None
        self.damaged: list[DamagedRegion] = []
        self.damage: str | None = None
        self.damage_offset: int | None = None
        self.header: Header | None = None
        self._end: _End | None = None  # the file's end, once looked at (_file_end)
        self._end_read = False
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
        self.truncated, self.truncated_at, self.damaged = False, None, []
        self._end, self._end_read = None, False
        good = len(MCAP_MAGIC)
        ending: str | None = None  # why the reading stopped before the footer
        try:
            # the records up to the footer or the damage that ends the reading, unparsed, and
            # the regions skipped (DamagedRegion) among them
            items: list[tuple[Any, int]] = []
            failure: BaseException | None = None
            try:
                items.extend(self._records(data, good))
            except SessionFileError:
                raise
            except _DAMAGE as error:  # after what came before it
                failure = error
            chunks = [item for item, _ in items if isinstance(item, _ChunkRecord)]
            statistics = self.statistics
            if failure is None and statistics is not None and statistics.chunk_count != len(chunks):
                items = self._with_unread_chunks(data, items, chunks)
            skipped = any(isinstance(item, DamagedRegion) for item, _ in items)
            whole = failure is None and not skipped
            parse = self._chunks_to_parse(chunks, items) if whole else None
            if parse is not None:  # the chunks that define them may not be parsed
                yield from (item for item, _ in items if isinstance(item, (Schema, Channel)))
            contents = _contents(chunks)
            previous: list[Any] = []  # the records last read (for the time before a gap)
            waiting = False  # the last gap waits for the time of the messages after it
            for item, end in items:
                records: list[Any] | None = None
                if isinstance(item, _ChunkRecord):
                    content = next(contents)
                    if not isinstance(content, _Damage):
                        if parse is None or item.offset in parse:
                            try:
                                records = _chunk_records(content, item.offset)
                            except _Damage as damage:
                                content = damage
                        else:
                            records = []
                    if isinstance(content, _Damage):
                        item = self._lost_chunk(data, item, end, content)
                elif type(item) is MessageRun:
                    records = [item]
                elif isinstance(item, list):
                    records = item
                elif item is not None and not isinstance(item, (_ChunkIndexed, DamagedRegion)):
                    yield item
                if isinstance(item, DamagedRegion):
                    waiting = self._add_damage(item, _span(previous)) or waiting
                    yield from self._definitions()
                elif records:
                    if waiting and (span := _span(records)) is not None:
                        last = self.damaged[-1]
                        self.damaged[-1] = replace(last, last_log_time_ns=span[0])
                        waiting = False
                    previous = records
                    yield from records
                good = end
            if failure is not None:
                raise failure
        except SessionFileError:
            raise
        except _DAMAGE as error:
            if self.header is None:
                raise SessionFileError(
                    self.path,
                    f"file ends or is damaged inside the MCAP header ({self.size} bytes): "
                    f"{_describe(error)}",
                ) from error
            self.truncated = True
            self.truncated_at = good
            ending = (
                f"unreadable after byte {good} of {self.size}: {_describe(error)}"
                if good < self.size
                else f"file ends after byte {good} without its summary"
            )
        self.complete = not self.truncated and not self.damaged
        self.damage_offset = self.damaged[0].start if self.damaged else self.truncated_at
        said = [region.describe() for region in self.damaged] + ([ending] if ending else [])
        self.damage = "; ".join(said) if said else None

    def _records(self, data: bytes, pos: int) -> Iterator[tuple[Any, int]]:
        """``(record or list of records or None, end offset)`` of each record from ``pos``, up
        to the footer and the closing magic, with a :class:`DamagedRegion` for the bytes
        skipped at each damage that the reading resumes after (:meth:`_resume_after`: up to
        the first record read again); raises at the damage it cannot resume after."""
        start: int | None = None  # of the damage being skipped
        first: BaseException | None = None  # what was wrong there
        while True:
            try:
                item = self._record_at(data, pos)
            except SessionFileError:
                raise
            except _DAMAGE as error:
                if start is None:
                    start, first = pos, error
                resume = self._resume_after(data, pos) if self.header is not None else None
                if resume is None:
                    raise (first or error) from None
                pos = resume
                continue
            if start is not None and first is not None:
                yield self._skipped(data, start, pos, _describe(first)), pos
                start = first = None
            if item is None:  # the footer and the closing magic
                return
            yield item
            pos = item[1]

    def _record_at(self, data: bytes, pos: int) -> tuple[Any, int] | None:
        """The record at ``pos`` as :meth:`_records` gives it; None for the footer (followed by
        the closing magic); raises at damage."""
        size = len(data)
        if pos + 9 > size:
            raise EOFError("the file ends inside a record" if pos < size else "")
        opcode, length = _RECORD_HEAD.unpack_from(data, pos)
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
            return None, stop
        if opcode == Opcode.CHUNK:
            return _ChunkRecord.at(data, body, stop, pos), stop
        if opcode == Opcode.MESSAGE:
            if length < _MESSAGE_HEAD:
                raise _Damage(f"message record of {length} bytes")
            return _run(data, pos, length - _MESSAGE_HEAD, 1), stop
        if opcode in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.METADATA):
            stream = _stream(data, body, stop)
            if opcode == Opcode.METADATA:
                return Metadata.read(stream), stop
            return _PARSED[opcode].read(stream), stop
        if opcode == Opcode.CHUNK_INDEX and self.only_topics is not None:
            # a malformed index is no damage to the data: the filter is then not used
            return _ChunkIndexed.at(data, body, stop), stop
        if opcode == Opcode.STATISTICS:
            with contextlib.suppress(*_DAMAGE):  # likewise: no statistics then
                self.statistics = Statistics.read(_stream(data, body, stop))
            return None, stop
        if opcode == Opcode.FOOTER:
            if data[stop : stop + len(MCAP_MAGIC)] != MCAP_MAGIC:
                raise EOFError("the file ends inside its closing magic")
            return None
        return None, stop  # indexes, attachments, ...: not needed to read the session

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

    # ----------------------------------------------------------------------------------------
    # reading past damage

    def _file_end(self, data: bytes) -> _End | None:
        """The file's footer and summary (:class:`_End`), looked at once; None without an
        intact footer and closing magic."""
        if not self._end_read:
            self._end, self._end_read = _file_end(data), True
        return self._end

    def _resume_after(self, data: bytes, pos: int) -> int | None:
        """Where to read again after damage at ``pos``: the first record after it that the
        summary indexes, or the summary or the footer, or the first whole chunk after it
        (before those); None if nothing readable follows (the file is truncated there)."""
        end = self._file_end(data)
        known = end.offsets if end is not None else ()
        k = bisect.bisect_right(known, pos)
        indexed = known[k] if k < len(known) else len(data)
        return _next_chunk(data, pos + 1, indexed) or (indexed if k < len(known) else None)

    def _skipped(self, data: bytes, start: int, end: int, reason: str) -> DamagedRegion:
        """The region from ``start`` to ``end`` that the reading skipped, with what the summary
        says was in it."""
        region = DamagedRegion(start, end, reason)
        file_end = self._file_end(data)
        if file_end is None:
            return region
        if start >= file_end.summary_start:  # the summary section: no data in it
            return replace(region, messages=0)
        summary = file_end.summary
        if summary is None:
            return region
        inside = [i for i in summary.chunk_indexes if start <= i.chunk_start_offset < end]
        names = tuple(i.name for i in summary.metadata_indexes if start <= i.offset < end)
        region = replace(region, messages=0, metadata=names)
        return _with_chunks(data, region, inside)

    def _lost_chunk(
        self, data: bytes, chunk: _ChunkRecord, end: int, damage: _Damage
    ) -> DamagedRegion:
        """The region of a chunk whose content is damaged, with the messages its message
        indexes (the summary's, or the records that follow it) list."""
        region = DamagedRegion(chunk.offset, end, _describe(damage))
        file_end = self._file_end(data)
        summary = file_end.summary if file_end is not None else None
        if summary is not None:
            inside = [i for i in summary.chunk_indexes if i.chunk_start_offset == chunk.offset]
            if inside:
                return _with_chunks(data, region, inside)
        found = _indexed_messages(data, _following_indexes(data, end))
        if found is None:
            return region
        count, first, last = found
        return replace(region, messages=count, first_log_time_ns=first, last_log_time_ns=last)

    def _add_damage(self, region: DamagedRegion, before: tuple[int, int] | None) -> bool:
        """Add ``region`` to ``damaged`` (joined to the last one if they touch); its times, if
        nothing in the file gives them, bounded by the messages read before it (``before``, their
        first and last log times). True if it waits for the time of the messages after it."""
        waits = False
        if region.messages != 0 and region.first_log_time_ns is region.last_log_time_ns is None:
            first = None if before is None else before[1]
            region = replace(region, first_log_time_ns=first, times_exact=False)
            waits = True
        if self.damaged and self.damaged[-1].end == region.start:
            region = _joined(self.damaged.pop(), region)
        self.damaged.append(region)
        return waits or not region.times_exact

    def _with_unread_chunks(
        self, data: bytes, items: list[tuple[Any, int]], chunks: list[_ChunkRecord]
    ) -> list[tuple[Any, int]]:
        """``items`` with a DamagedRegion for each chunk the summary indexes where no chunk
        record was read (its opcode damaged into another's), outside the regions already
        skipped, in place of the record read there instead. The summary's statistics count
        more chunks than were read."""
        end = self._file_end(data)
        if end is None or end.summary is None:
            return items
        read = {chunk.offset for chunk in chunks}
        skipped = [item for item, _ in items if isinstance(item, DamagedRegion)]
        out = list(items)
        for index in end.summary.chunk_indexes:
            at = index.chunk_start_offset
            if at in read or any(r.start <= at < r.end for r in skipped):
                continue
            region = DamagedRegion(
                at,
                at + index.chunk_length,
                f"no chunk record at byte {at}, where the summary indexes one",
                messages=0,
            )
            region = _with_chunks(data, region, [index])
            k = bisect.bisect_right([stop for _, stop in out], at)  # the item from ``at`` on
            if k < len(out) and out[k][1] == region.end:  # what was read in its place
                out[k] = (region, region.end)
            else:
                out.insert(k, (region, region.end))
        return out

    def _definitions(self) -> Iterator[Schema | Channel]:
        """The summary's Schema and Channel records, once, after damage: the chunk that held
        a channel's record may be the one lost, and the later messages need it."""
        end = self._end
        if end is None or end.summary is None or end.defined:
            return
        end.defined = True
        yield from end.summary.schemas.values()
        yield from end.summary.channels.values()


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
    """The content of each chunk in order, or its damage (it does not decompress, or not to its
    size and CRC). The zstd chunks are decompressed all at once, on every core (zstandard's
    multi_decompress_to_buffer); if one of them does not decompress, one at a time."""
    zstd = [chunk for chunk in chunks if chunk.compression == "zstd"]
    together: Any = None
    # all at once only when each chunk's size agrees with the one its zstd frame carries: the
    # sizes are allocated before anything is decompressed, and a chunk header has no CRC (one
    # damaged to claim 2**62 bytes was a MemoryError); else one at a time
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


def _frame_size(chunk: _ChunkRecord) -> int:
    """The content size a zstd chunk's frame header gives (-1: none, or no frame header)."""
    import zstandard

    try:
        return int(zstandard.frame_content_size(chunk.data))
    except zstandard.ZstdError:
        return -1


@dataclass
class _End:
    """What the end of a file gives for reading past damage in it: where its summary starts
    and its footer is, its summary when that is intact, and the offsets to resume at."""

    summary_start: int  # the footer's offset when the file has no summary
    footer: int
    summary: Summary | None  # its CRC matches (or it has none) and it parses
    offsets: list[int]  # sorted: the records the summary indexes, the summary, the footer
    defined: bool = False  # its schemas and channels were given (Scanner._definitions)


_FOOTER_RECORD: Final = 9 + 8 + 8 + 4  # opcode, length, summary start and offset start, CRC
_SUMMARY_CRC_END: Final = 9 + 8 + 8  # the footer's bytes that its summary CRC covers


def _file_end(data: bytes) -> _End | None:
    """The footer before the closing magic, and the summary it points to (read with mcap's
    reader, only when its CRC matches); None without an intact footer and closing magic."""
    from mcap.reader import make_reader

    footer_at = len(data) - len(MCAP_MAGIC) - _FOOTER_RECORD
    if footer_at <= len(MCAP_MAGIC) or data[-len(MCAP_MAGIC) :] != MCAP_MAGIC:
        return None
    if _RECORD_HEAD.unpack_from(data, footer_at) != (Opcode.FOOTER, _FOOTER_RECORD - 9):
        return None
    footer = Footer.read(_stream(data, footer_at + 9, footer_at + _FOOTER_RECORD))
    start = footer.summary_start or footer_at
    if not len(MCAP_MAGIC) < start <= footer_at:
        return None
    summary: Summary | None = None
    crc = footer.summary_crc
    if footer.summary_start and (
        not crc or zlib.crc32(data[start : footer_at + _SUMMARY_CRC_END]) == crc
    ):
        with contextlib.suppress(*_DAMAGE, MemoryError):
            summary = make_reader(io.BytesIO(data)).get_summary()
    offsets = {start, footer_at}
    if summary is not None:
        for index in summary.chunk_indexes:
            offsets.add(index.chunk_start_offset)
            offsets.update(index.message_index_offsets.values())
        offsets.update(index.offset for index in summary.metadata_indexes)
        offsets.update(index.offset for index in summary.attachment_indexes)
    usable = sorted(offset for offset in offsets if len(MCAP_MAGIC) < offset <= footer_at)
    return _End(start, footer_at, summary, usable)


_CHUNK_OPCODE: Final = bytes([Opcode.CHUNK])
_COMPRESSIONS: Final = frozenset(("", "zstd", "lz4"))
_LARGEST_CHUNK: Final = 1 << 30  # a chunk found by resynchronising: no larger, decompressed


def _next_chunk(data: bytes, start: int, stop: int) -> int | None:
    """The offset of the first whole chunk record (:func:`_whole_chunk`) from ``start`` up to
    ``stop``; None if there is none."""
    pos = data.find(_CHUNK_OPCODE, start, stop)
    while pos >= 0:
        if _whole_chunk(data, pos):
            return pos
        pos = data.find(_CHUNK_OPCODE, pos + 1, stop)
    return None


def _whole_chunk(data: bytes, pos: int) -> bool:
    """Whether a chunk record starts at ``pos``: the chunk opcode, a length that fits in the
    file and that its header and data fill exactly, a known compression, and data that
    decompresses to its size, with its CRC, into records."""
    body = pos + 9
    if body + _CHUNK_HEAD.size + 4 + 8 > len(data):
        return False
    _opcode, length = _RECORD_HEAD.unpack_from(data, pos)
    stop = body + length
    if stop > len(data):
        return False
    start_time, end_time, uncompressed, _crc, name_length = _CHUNK_HEAD.unpack_from(data, body)
    if name_length > 4 or start_time > end_time or uncompressed > _LARGEST_CHUNK:
        return False
    at = body + _CHUNK_HEAD.size + name_length
    (compressed,) = struct.unpack_from("<Q", data, at)
    if at + 8 + compressed != stop:
        return False
    try:
        chunk = _ChunkRecord.at(data, body, stop, pos)
        if chunk.compression not in _COMPRESSIONS:
            return False
        if chunk.compression == "zstd" and _frame_size(chunk) not in (-1, uncompressed):
            return False
        _chunk_records(chunk.check(chunk.decompress()), pos)
    except _DAMAGE:
        return False
    return True


def _with_chunks(data: bytes, region: DamagedRegion, lost: list[ChunkIndex]) -> DamagedRegion:
    """``region`` with what the summary's indexes of the chunks ``lost`` in it say: their
    log times (the chunk indexes'), and their messages (their message indexes': None if one is
    missing or damaged)."""
    if not lost:
        return region
    messages: int | None = region.messages or 0
    for index in lost:
        found = _indexed_messages(data, index.message_index_offsets.values())
        messages = None if found is None or messages is None else messages + found[0]
    return replace(
        region,
        messages=messages,
        first_log_time_ns=min(index.message_start_time for index in lost),
        last_log_time_ns=max(index.message_end_time for index in lost),
        times_exact=True,
    )


def _joined(a: DamagedRegion, b: DamagedRegion) -> DamagedRegion:
    """One region of two that touch (``a`` before ``b``)."""
    firsts = [t for t in (a.first_log_time_ns, b.first_log_time_ns) if t is not None]
    lasts = [t for t in (a.last_log_time_ns, b.last_log_time_ns) if t is not None]
    return DamagedRegion(
        a.start,
        b.end,
        f"{a.reason}; {b.reason}",
        None if a.messages is None or b.messages is None else a.messages + b.messages,
        min(firsts, default=None),
        max(lasts, default=None),
        a.times_exact and b.times_exact,
        a.metadata + b.metadata,
    )


def _following_indexes(data: bytes, pos: int) -> list[int]:
    """The offsets of the message index records from ``pos`` on (those of the chunk before
    ``pos``, as writers put them)."""
    out = []
    while pos + 9 <= len(data):
        opcode, length = _RECORD_HEAD.unpack_from(data, pos)
        if opcode != Opcode.MESSAGE_INDEX:
            break
        out.append(pos)
        pos += 9 + length
    return out


def _indexed_messages(
    data: bytes, offsets: Iterable[int]
) -> tuple[int, int | None, int | None] | None:
    """(how many, first and last log time) of the messages that the message index records at
    ``offsets`` list; None if there are none or one of them is not a whole message index."""
    count, first, last = 0, None, None
    offsets = list(offsets)
    if not offsets:
        return None
    try:
        for offset in offsets:
            opcode, length = _RECORD_HEAD.unpack_from(data, offset)
            stop = offset + 9 + length
            if opcode != Opcode.MESSAGE_INDEX or stop > len(data):
                return None
            times = [time for time, _ in MessageIndex.read(_stream(data, offset + 9, stop)).records]
            if times:
                count += len(times)
                first = min(times) if first is None else min(first, *times)
                last = max(times) if last is None else max(last, *times)
    except _DAMAGE:
        return None
    return count, first, last


def _span(records: list[Any]) -> tuple[int, int] | None:
    """(first, last) log time of the messages among ``records``; None if there are none."""
    lows, highs = [], []
    for record in records:
        if type(record) is MessageRun:
            times = record.records["log_time"]
            lows.append(int(times.min()))
            highs.append(int(times.max()))
    return (min(lows), max(highs)) if lows else None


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
