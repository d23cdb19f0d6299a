"""Reading recorded sessions, including files cut short by a crash.

:func:`read_session` stream-reads an MCAP session record by record, so it needs neither the
summary nor the indexes: a file cut anywhere (``kill -9`` while recording, a full disk) is read
up to the damage, and the :class:`Session` says ``truncated=True`` and what was recovered. A
chunk is used only whole and with a matching CRC, so no half-written data is ever returned.
Files that are not MCAP at all, empty, or cut inside the header raise :class:`SessionFileError`.

:func:`recover_session` rewrites such a file into a complete, indexed one (never over the
original); :func:`session_info` is the summary ``bench info`` prints.

Times are on the OBC clock: ``log_time_ns`` in ns since the OBC booted, ``t_s`` in s. Host times
(``host_time_ns``) are ns since the Unix epoch.
"""

from __future__ import annotations

import bisect
import contextlib
import io
import json
import os
import struct
import time
import zlib
from array import array
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, IndexType, Writer

import protocol as p
from bench.errors import UsageError
from bench.recorder import (
    FORMAT_NAME,
    FORMAT_VERSION,
    NO_STREAM_OFFSET,
    TELEMETRY_DTYPE,
    TELEMETRY_MESSAGE_DTYPE,
    TELEMETRY_MESSAGE_SIZE,
    TOPICS,
    decode_raw_batch,
    decode_raw_rx_batch,
    decode_setpoint_batch,
    metadata_strings,
    scaling_from_metadata,
    telemetry_raw_fields,
)
from bench.telemetry import RAW_COLUMNS, Scaling, TelemetryArrays, unwrap_ticks
from protocol.messages import SAMPLES_PER_FULL_FRAME

__all__ = [
    "TELEMETRY_TABLE_DTYPE",
    "Event",
    "FaultEvent",
    "Gap",
    "RawSegment",
    "RecordedMessage",
    "RecoverReport",
    "Session",
    "SessionFileError",
    "SetpointArrays",
    "TopicInfo",
    "read_session",
    "recover_session",
    "session_info",
]

MCAP_MAGIC = b"\x89MCAP0\r\n"
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_RECORD_HEAD = struct.Struct("<BQ")  # opcode, length
_TOPIC_KEYS = {t.topic: key for key, t in TOPICS.items()}

# Session.telemetry_table(): the recorded fields, the raw protocol fields they give back, and
# what the MCAP record carries (tick from the log time, seq, host receive time)
TELEMETRY_TABLE_DTYPE = np.dtype(
    [
        ("tick", "<i8"),  # OBC tick, unwrapped past 2**32 (the wire carries it modulo 2**32)
        ("seq", "<u2"),
        ("ref_mdeg", "<i2"),
        ("encoder_count", "<i4"),
        ("pot_raw", "<i2"),
        ("load_raw", "<i2"),
        ("u_mv", "<i2"),
        ("current_ma", "<i2"),
        *[
            (name, dtype)
            for name, dtype in TELEMETRY_DTYPE.descr
            if name not in ("encoder_count", "u_mv", "current_ma")
        ],
        ("host_time_ns", "<i8"),
        ("log_time_ns", "<i8"),
    ]
)


class SessionFileError(UsageError):
    """A file that is not a readable session: not MCAP, empty, unreadable, cut inside the header,
    or lacking what was asked for (no telemetry, no scaling). ``path`` and ``problem`` say which
    file and what is wrong. A :class:`bench.errors.UsageError` (so a ValueError): the CLI exits
    with code 2."""

    def __init__(self, path: str | os.PathLike[str], problem: str) -> None:
        super().__init__(f"{os.fspath(path)}: {problem}")
        self.path = Path(path)
        self.problem = problem


# --------------------------------------------------------------------------------------------
# Results


@dataclass(frozen=True)
class TopicInfo:
    """One recorded topic: MCAP messages, and items (setpoints, raw reads/writes, bytes)."""

    topic: str
    schema_name: str
    message_encoding: str
    message_count: int
    first_log_time_ns: int | None
    last_log_time_ns: int | None
    item_count: int  # elements of the batches (setpoints, reads/writes); message_count otherwise
    byte_count: int = 0  # raw topics: bytes read (rx) / stored, without SETPOINT frames (tx)
    first_item_log_time_ns: int | None = None  # of the first and last item (batches)
    last_item_log_time_ns: int | None = None

    @property
    def rate_hz(self) -> float:
        """Items per second over the items' time span (nan with fewer than 2 items)."""
        first = self.first_item_log_time_ns
        last = self.last_item_log_time_ns
        if first is None or last is None:
            first, last = self.first_log_time_ns, self.last_log_time_ns
        if first is None or last is None or last <= first or self.item_count < 2:
            return float("nan")
        return (self.item_count - 1) / ((last - first) / 1e9)


@dataclass(frozen=True)
class RecordedMessage:
    """A decoded message: ``data`` is a dict (JSON, or CDR fields), or bytes if unknown."""

    topic: str
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    data: Any


@dataclass(frozen=True)
class SetpointArrays:
    """The setpoints sent, in order; ``apply_tick`` unwrapped past 2**32."""

    apply_tick: np.ndarray  # int64, OBC ticks
    ref_mdeg: np.ndarray  # int64, as sent
    ref_deg: np.ndarray  # float64
    seq: np.ndarray  # int64, frame sequence numbers
    log_time_ns: np.ndarray  # int64, estimated OBC time at sending (ns, to 1 us)
    host_time_ns: np.ndarray  # int64, host send time (ns, to 1 us)

    def __len__(self) -> int:
        return len(self.apply_tick)


@dataclass(frozen=True)
class Event:
    """A ``/bench/events`` record (``kind`` like ``"note"`` or ``"gap"``)."""

    log_time_ns: int
    host_time_ns: int
    kind: str
    text: str
    fields: dict[str, Any]


@dataclass(frozen=True)
class FaultEvent:
    """A FAULT the OBC reported."""

    log_time_ns: int
    host_time_ns: int
    tick: int
    code: int
    code_name: str
    state: int
    detail: int


@dataclass(frozen=True)
class Gap:
    """An interval without telemetry, on the OBC clock. ``source`` is ``"recorded"`` (a gap the
    link marked) or ``"telemetry"`` (missing ticks found in the telemetry)."""

    start_log_time_ns: int
    end_log_time_ns: int
    reason: str
    source: str

    @property
    def duration_s(self) -> float:
        return (self.end_log_time_ns - self.start_log_time_ns) / 1e9


@dataclass(frozen=True)
class RawSegment:
    """One read (rx) or write (tx) of the serial port (times in ns, to 1 us)."""

    log_time_ns: int
    host_time_ns: int
    data: bytes


@dataclass(frozen=True)
class RecoverReport:
    """What :func:`recover_session` recovered."""

    source: Path
    output: Path
    source_complete: bool  # the source already had its summary (nothing was lost)
    damage: str | None  # what stopped the reading of the source
    messages: int
    topic_counts: dict[str, int]
    start_log_time_ns: int | None
    end_log_time_ns: int | None
    bytes_in: int
    bytes_out: int

    @property
    def span_s(self) -> float:
        """Recovered time span on the OBC clock, s (0 when nothing was recovered)."""
        if self.start_log_time_ns is None or self.end_log_time_ns is None:
            return 0.0
        return (self.end_log_time_ns - self.start_log_time_ns) / 1e9


# --------------------------------------------------------------------------------------------
# Record scanning (tolerant of a damaged tail)


class _Damage(Exception):
    pass


class _Scanner:
    """Iterates the records of an MCAP file in file order, messages unpacked from their chunks:
    ``Schema``, ``Channel``, ``Metadata`` records and ``(channel_id, sequence, log_time,
    publish_time, data)`` tuples. Stops quietly at the first damage; afterwards ``complete``,
    ``damage`` and ``damage_offset`` say how the file ended."""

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
            stream = open(self.path, "rb")
        except OSError as error:
            raise SessionFileError(self.path, f"cannot read the file: {error.strerror}") from error
        with stream:
            self._check_magic(stream)
            reader = StreamReader(
                stream, skip_magic=False, emit_chunks=True, record_size_limit=self.size
            )
            good = len(MCAP_MAGIC)
            try:
                for record in reader.records:
                    if self.header is None:
                        if not isinstance(record, Header):
                            raise SessionFileError(
                                self.path,
                                f"not a valid MCAP file: the first record is a "
                                f"{type(record).__name__}, not a Header",
                            )
                        self.header = record
                    elif isinstance(record, Chunk):
                        yield from self._chunk(record, good)
                    elif isinstance(record, Message):
                        yield (
                            record.channel_id,
                            record.sequence,
                            record.log_time,
                            record.publish_time,
                            record.data,
                        )
                    elif isinstance(record, Schema | Channel | Metadata):
                        yield record
                    elif isinstance(record, Footer):
                        pass
                    good = stream.tell()
                self.complete = True
            except SessionFileError:
                raise
            except (_Damage, McapError, struct.error, ValueError, UnicodeDecodeError) as error:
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
            except OSError as error:
                raise SessionFileError(
                    self.path, f"read error after byte {good}: {error.strerror}"
                ) from error

    def _check_magic(self, stream: io.BufferedReader) -> None:
        head = stream.read(len(MCAP_MAGIC))
        if not head:
            raise SessionFileError(self.path, "empty file (0 bytes): not an MCAP session")
        if head != MCAP_MAGIC:
            if len(head) < len(MCAP_MAGIC) and MCAP_MAGIC.startswith(head):
                raise SessionFileError(
                    self.path, f"file ends inside the MCAP magic ({len(head)} bytes)"
                )
            kind = "a text file" if _looks_like_text(head + stream.read(504)) else "binary data"
            raise SessionFileError(
                self.path,
                f"not an MCAP file: it starts with {head[:8]!r} ({kind}), not the MCAP magic",
            )
        stream.seek(0)

    def _chunk(self, chunk: Chunk, offset: int) -> list[Any]:
        """The records of a chunk, all or none (the CRC must match)."""
        try:
            if chunk.compression == "zstd":
                import zstandard

                data = zstandard.ZstdDecompressor().decompress(
                    chunk.data, max_output_size=chunk.uncompressed_size
                )
            elif chunk.compression == "lz4":
                import lz4.frame

                data = lz4.frame.decompress(chunk.data)
            elif chunk.compression == "":
                data = chunk.data
            else:
                raise _Damage(f"chunk at byte {offset}: unknown compression {chunk.compression!r}")
        except _Damage:
            raise
        except Exception as error:  # zstd/lz4 errors have no common base
            raise _Damage(f"chunk at byte {offset} does not decompress: {error}") from error
        if len(data) != chunk.uncompressed_size:
            raise _Damage(
                f"chunk at byte {offset}: {len(data)} bytes, expected {chunk.uncompressed_size}"
            )
        if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
            raise _Damage(f"chunk at byte {offset}: CRC mismatch")
        out: list[Any] = []
        pos, end = 0, len(data)
        head = _RECORD_HEAD.unpack_from
        message_head = _MESSAGE_HEAD.unpack_from
        while pos < end:
            if pos + 9 > end:
                raise _Damage(f"chunk at byte {offset}: record header cut at {pos}")
            opcode, length = head(data, pos)
            start = pos + 9
            pos = start + length
            if pos > end:
                raise _Damage(f"chunk at byte {offset}: record overruns the chunk")
            if opcode == Opcode.MESSAGE:
                channel_id, sequence, log_time, publish_time = message_head(data, start)
                out.append((channel_id, sequence, log_time, publish_time, data[start + 22 : pos]))
            elif opcode == Opcode.SCHEMA:
                out.append(Schema.read(ReadDataStream(io.BytesIO(data[start:pos]))))
            elif opcode == Opcode.CHANNEL:
                out.append(Channel.read(ReadDataStream(io.BytesIO(data[start:pos]))))
        return out


def _describe(error: BaseException) -> str:
    text = str(error) or type(error).__name__
    if type(error).__name__ == "EndOfFile":
        text = "the file ends inside a record"
    return text


def _looks_like_text(data: bytes) -> bool:
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        return False
    return all(ch.isprintable() or ch in "\r\n\t" for ch in text)


# --------------------------------------------------------------------------------------------
# Session


@dataclass
class _ChannelData:
    channel: Channel
    schema_name: str
    key: str | None  # TOPICS key, when it is one of ours
    log_times: array = field(default_factory=lambda: array("q"))
    publish_times: array = field(default_factory=lambda: array("q"))
    sequences: array = field(default_factory=lambda: array("q"))
    payloads: list[bytes] | None = field(default_factory=list)  # None: not kept (raw topics)
    blob: bytearray | None = None  # telemetry: payloads concatenated
    items: int = 0
    byte_count: int = 0
    malformed: int = 0
    item_first_ns: int | None = None
    item_last_ns: int | None = None

    def add(self, sequence: int, log_time: int, publish_time: int, data: bytes) -> None:
        if self.blob is not None:
            if len(data) != TELEMETRY_MESSAGE_SIZE:
                self.malformed += 1
                return
            self.blob += data
        elif self.payloads is not None:
            self.payloads.append(data)
        else:  # a raw topic: count, keep nothing
            try:
                if self.key == "raw_rx":
                    batch = decode_raw_rx_batch(data, log_time)
                    size = int(batch["length"].sum(dtype=np.int64))
                else:
                    batch = decode_raw_batch(data, log_time)
                    size = len(batch["data"])
            except ValueError:
                self.malformed += 1
                return
            self.items += len(batch["length"])
            self.byte_count += size
            self._item_times(batch["log_time_ns"])
        self.log_times.append(log_time)
        self.publish_times.append(publish_time)
        self.sequences.append(sequence)

    def _item_times(self, log_time_ns: np.ndarray) -> None:
        if len(log_time_ns):
            low, high = int(log_time_ns.min()), int(log_time_ns.max())
            self.item_first_ns = low if self.item_first_ns is None else min(low, self.item_first_ns)
            self.item_last_ns = high if self.item_last_ns is None else max(high, self.item_last_ns)

    @property
    def count(self) -> int:
        return len(self.log_times)


class Session:
    """A recorded session, read by :func:`read_session` (complete or truncated)."""

    def __init__(self, path: Path) -> None:
        scanner = _Scanner(path)
        self.path = Path(path)
        self.file_size = scanner.size
        self.metadata: dict[str, dict[str, str]] = {}
        self._channels: dict[int, _ChannelData] = {}
        schemas: dict[int, Schema] = {}
        orphans = 0
        channels = self._channels
        for record in scanner:
            if type(record) is tuple:
                channel_id, sequence, log_time, publish_time, data = record
                target = channels.get(channel_id)
                if target is None:
                    orphans += 1
                else:
                    target.add(sequence, log_time, publish_time, data)
            elif isinstance(record, Schema):
                schemas.setdefault(record.id, record)
            elif isinstance(record, Channel):
                if record.id not in channels:
                    channels[record.id] = self._channel_data(record, schemas)
            elif isinstance(record, Metadata):
                self.metadata[record.name] = dict(record.metadata)
        self.complete = scanner.complete
        self.truncated = not scanner.complete
        self.damage = scanner.damage
        self.damage_offset = scanner.damage_offset
        self.library = scanner.header.library if scanner.header else ""
        self.orphan_messages = orphans
        self.scaling: Scaling | None = None
        with contextlib.suppress(ValueError):
            self.scaling = scaling_from_metadata(self.metadata)
        recording = self.metadata.get("recording", {})
        version = recording.get("format_version")
        if recording.get("format") == FORMAT_NAME and version != FORMAT_VERSION:
            raise SessionFileError(
                path,
                f"recorded in session format version {version}; this afc-bench reads version "
                f"{FORMAT_VERSION} only",
            )

    @staticmethod
    def _channel_data(channel: Channel, schemas: dict[int, Schema]) -> _ChannelData:
        schema = schemas.get(channel.schema_id)
        schema_name = schema.name if schema is not None else ""
        key = _TOPIC_KEYS.get(channel.topic)
        if key is not None and TOPICS[key].schema_name != schema_name:
            key = None  # same topic name, different layout: treat as foreign
        data = _ChannelData(channel=channel, schema_name=schema_name, key=key)
        if key == "telemetry":
            data.blob = bytearray()
            data.payloads = None
        elif key in ("raw_rx", "raw_tx"):
            data.payloads = None
        return data

    # ----------------------------------------------------------------------------------------
    # overview

    def _by_key(self, key: str) -> _ChannelData | None:
        for data in self._channels.values():
            if data.key == key:
                return data
        return None

    @cached_property
    def topics(self) -> dict[str, TopicInfo]:
        """Every recorded topic, by topic name."""
        out: dict[str, TopicInfo] = {}
        for data in self._channels.values():
            items = data.count
            if data.key == "setpoints":
                batches = self._setpoint_batches()
                items = sum(len(b["apply_tick"]) for b in batches)
                for batch in batches:
                    data._item_times(batch["log_time_ns"])
            elif data.key in ("raw_rx", "raw_tx"):
                items = data.items
            out[data.channel.topic] = TopicInfo(
                topic=data.channel.topic,
                schema_name=data.schema_name,
                message_encoding=data.channel.message_encoding,
                message_count=data.count,
                first_log_time_ns=min(data.log_times) if data.count else None,
                last_log_time_ns=max(data.log_times) if data.count else None,
                item_count=items,
                byte_count=data.byte_count,
                first_item_log_time_ns=data.item_first_ns,
                last_item_log_time_ns=data.item_last_ns,
            )
        return out

    @property
    def message_counts(self) -> dict[str, int]:
        """MCAP messages per topic (a batch counts once)."""
        return {topic: info.message_count for topic, info in self.topics.items()}

    @property
    def message_count(self) -> int:
        return sum(self.message_counts.values())

    @property
    def time_range(self) -> tuple[int, int] | None:
        """(first, last) log time over all messages, ns on the OBC clock; None if empty."""
        starts = [i.first_log_time_ns for i in self.topics.values() if i.first_log_time_ns]
        ends = [i.last_log_time_ns for i in self.topics.values() if i.last_log_time_ns]
        if not starts or not ends:
            return None
        return min(starts), max(ends)

    @property
    def start_log_time_ns(self) -> int | None:
        span = self.time_range
        return None if span is None else span[0]

    @property
    def end_log_time_ns(self) -> int | None:
        span = self.time_range
        return None if span is None else span[1]

    @property
    def duration_s(self) -> float:
        span = self.time_range
        return 0.0 if span is None else (span[1] - span[0]) / 1e9

    # ----------------------------------------------------------------------------------------
    # telemetry

    def telemetry_table(self) -> np.ndarray:
        """The recorded telemetry rows (structured array, ``TELEMETRY_TABLE_DTYPE``): the fields
        of ``TELEMETRY_SCHEMA``; the raw protocol fields they give back exactly (``ref_mdeg``,
        ``pot_raw``, ``load_raw``, ``u_mv``, ``current_ma``, with the session's scaling); and
        from the MCAP record the ``tick`` (the log time, unwrapped), ``seq`` (the MCAP sequence),
        ``host_time_ns`` (the publish time) and ``log_time_ns``. In the order the rows were
        received (log-time order unless the OBC restarted and its tick went back)."""
        return self._telemetry_table

    @cached_property
    def _telemetry_table(self) -> np.ndarray:
        data = self._by_key("telemetry")
        if data is None or data.blob is None:
            raise SessionFileError(self.path, "no /obc/telemetry topic in this session")
        if self.scaling is None:
            raise SessionFileError(
                self.path, "no 'scaling' or 'obc_ident' metadata: cannot convert telemetry"
            )
        rows = np.frombuffer(bytes(data.blob), dtype=TELEMETRY_MESSAGE_DTYPE)
        table = np.empty(len(rows), dtype=TELEMETRY_TABLE_DTYPE)
        for name in TELEMETRY_DTYPE.names or ():
            table[name] = rows[name]
        for name, values in telemetry_raw_fields(rows, self.scaling).items():
            table[name] = values
        log_times = np.frombuffer(data.log_times, dtype=np.int64)
        table["log_time_ns"] = log_times
        table["host_time_ns"] = np.frombuffer(data.publish_times, dtype=np.int64)
        table["seq"] = np.frombuffer(data.sequences, dtype=np.int64) & 0xFFFF
        table["tick"] = _ticks(log_times, table, self.scaling.tick_rate_hz)
        return table

    def telemetry(self) -> TelemetryArrays:
        """Telemetry in engineering units, one row per control-loop sample (full-rate frames
        give four rows), converted from the raw fields with the session's Scaling."""
        return self._telemetry_arrays

    @cached_property
    def _telemetry_arrays(self) -> TelemetryArrays:
        table = self.telemetry_table()
        assert self.scaling is not None  # telemetry_table() checked it
        raw = {name: table[name].astype(np.int64) for name in RAW_COLUMNS}
        return TelemetryArrays.from_raw(raw, self.scaling, table["host_time_ns"])

    def telemetry_frames(self) -> list[tuple[p.Telemetry | p.TelemetryFull, int, int]]:
        """The telemetry frames as received: ``(message, host_time_ns, seq)``; the four rows of
        a full-rate frame are put back together (a frame cut by a truncation is left out)."""
        return [frame[:3] for frame in self._telemetry_frames()]  # type: ignore[misc]

    def _telemetry_frames(self) -> list[tuple[p.Telemetry | p.TelemetryFull, int, int, int]]:
        """``telemetry_frames`` with each frame's ``stream_offset`` (``NO_STREAM_OFFSET``
        when its bytes are in /link/raw_rx)."""
        table = self.telemetry_table()
        out: list[tuple[p.Telemetry | p.TelemetryFull, int, int, int]] = []
        offsets = _stream_offsets(table).tolist()
        columns = [table[name].tolist() for name in RAW_COLUMNS]
        columns[0] = (table["tick"] & 0xFFFFFFFF).tolist()  # the u32 wire tick
        hosts = table["host_time_ns"].tolist()
        seqs = table["seq"].tolist()
        profile = table["profile"].tolist()
        index = table["sample_index"].tolist()
        i, n = 0, len(table)
        while i < n:
            if profile[i] == 0:
                out.append((p.Telemetry(*(c[i] for c in columns)), hosts[i], seqs[i], offsets[i]))
                i += 1
                continue
            k = SAMPLES_PER_FULL_FRAME
            if i + k <= n and index[i : i + k] == list(range(k)) and len(set(seqs[i : i + k])) == 1:
                samples = tuple(
                    p.TelemetrySample(*(c[j] for c in columns[1:7]), columns[8][j])
                    for j in range(i, i + k)
                )
                frame = p.TelemetryFull(columns[0][i + k - 1], columns[7][i + k - 1], samples)
                out.append((frame, hosts[i], seqs[i], offsets[i + k - 1]))
                i += k
            else:
                i += 1
        return out

    # ----------------------------------------------------------------------------------------
    # other topics

    @cached_property
    def _setpoint_list(self) -> list[dict[str, np.ndarray]]:
        data = self._by_key("setpoints")
        if data is None or data.payloads is None:
            return []
        batches = []
        for i, payload in enumerate(data.payloads):
            with contextlib.suppress(ValueError):
                batches.append(
                    decode_setpoint_batch(payload, data.log_times[i], data.publish_times[i])
                )
        return batches

    def _setpoint_batches(self) -> list[dict[str, np.ndarray]]:
        return self._setpoint_list

    def setpoints(self) -> SetpointArrays:
        """The setpoints the bench sent (empty arrays if none)."""
        batches = self._setpoint_batches()

        def cat(name: str) -> np.ndarray:
            if not batches:
                return np.zeros(0, dtype=np.int64)
            return np.concatenate([b[name] for b in batches]).astype(np.int64)

        ref_mdeg = cat("ref_mdeg")
        return SetpointArrays(
            apply_tick=unwrap_ticks(cat("apply_tick")),
            ref_mdeg=ref_mdeg,
            ref_deg=ref_mdeg / 1000.0,
            seq=cat("seq"),
            log_time_ns=cat("log_time_ns"),
            host_time_ns=cat("host_time_ns"),
        )

    def messages(self, topic: str) -> Iterator[RecordedMessage]:
        """The decoded messages of ``topic`` (a topic name like ``"/obc/status"``, or its key
        like ``"status"``) in recorded order; raises KeyError for a topic not in the file."""
        if topic in TOPICS:
            topic = TOPICS[topic].topic
        wanted = [d for d in self._channels.values() if d.channel.topic == topic]
        if not wanted:
            raise KeyError(f"no topic {topic!r} in {self.path} (topics: {sorted(self.topics)})")
        data = wanted[0]
        decode = _decoder_for(data)
        if data.payloads is not None:
            for i, payload in enumerate(data.payloads):
                log_time, publish_time = data.log_times[i], data.publish_times[i]
                yield RecordedMessage(
                    topic,
                    log_time,
                    publish_time,
                    data.sequences[i],
                    decode(payload, log_time, publish_time),
                )
        elif data.blob is not None:
            rows = np.frombuffer(bytes(data.blob), dtype=TELEMETRY_MESSAGE_DTYPE)
            names = [n for n in rows.dtype.names or () if n != "cdr_header"]
            for i in range(len(rows)):
                row = rows[i]
                yield RecordedMessage(
                    topic,
                    data.log_times[i],
                    data.publish_times[i],
                    data.sequences[i],
                    {name: row[name].item() for name in names},
                )
        else:  # not kept in memory: read the file again
            channel_id = data.channel.id
            for record in _Scanner(self.path):
                if type(record) is tuple and record[0] == channel_id:
                    _, sequence, log_time, publish_time, payload = record
                    yield RecordedMessage(
                        topic,
                        log_time,
                        publish_time,
                        sequence,
                        decode(payload, log_time, publish_time),
                    )

    def _json(self, key: str) -> list[RecordedMessage]:
        if self._by_key(key) is None:
            return []
        return [m for m in self.messages(TOPICS[key].topic) if isinstance(m.data, dict)]

    def events(self) -> list[Event]:
        """Operator and bench events (including recorded link gaps), in recorded order."""
        out = []
        for m in self._json("events"):
            fields = {k: v for k, v in m.data.items() if k not in ("kind", "text", "host_time_ns")}
            out.append(
                Event(
                    m.log_time_ns,
                    int(m.data.get("host_time_ns", m.publish_time_ns)),
                    str(m.data.get("kind", "")),
                    str(m.data.get("text", "")),
                    fields,
                )
            )
        return out

    def faults(self) -> list[FaultEvent]:
        """The FAULTs the OBC reported."""
        out = []
        for m in self._json("faults"):
            d = m.data
            out.append(
                FaultEvent(
                    m.log_time_ns,
                    int(d.get("host_time_ns", m.publish_time_ns)),
                    int(d.get("tick", 0)),
                    int(d.get("code", 0)),
                    str(d.get("code_name", "")),
                    int(d.get("state", 0)),
                    int(d.get("detail", 0)),
                )
            )
        return out

    def gaps(self) -> list[Gap]:
        """Link gaps, sorted by start: the recorded ones (``mark_gap``), widened to the run of
        missing telemetry ticks they overlap, and the runs of missing ticks no recorded gap
        covers. A tick that goes back (the OBC restarted) is a zero-length gap at the new tick."""
        recorded = []
        for event in self.events():
            if event.kind == "gap":
                start = int(event.fields.get("start_log_time_ns", event.log_time_ns))
                end = int(event.fields.get("end_log_time_ns", start))
                recorded.append(Gap(start, end, event.text, "recorded"))
        found = []
        for start, end, reason in self._telemetry_holes():
            hit = [
                i
                for i, g in enumerate(recorded)
                if g.start_log_time_ns <= end and start <= g.end_log_time_ns
            ]
            if not hit:
                found.append(Gap(start, end, reason, "telemetry"))
            for i in hit:
                g = recorded[i]
                recorded[i] = Gap(
                    min(g.start_log_time_ns, start), max(g.end_log_time_ns, end), g.reason, g.source
                )
        return sorted(recorded + found, key=lambda g: g.start_log_time_ns)

    def _telemetry_holes(self) -> list[tuple[int, int, str]]:
        """(start, end, reason) of every jump of the telemetry tick other than one sample."""
        if self._by_key("telemetry") is None or self.scaling is None:
            return []
        table = self.telemetry_table()
        if len(table) < 2:
            return []
        ticks = unwrap_ticks(table["tick"].astype(np.int64))
        step = np.where(table["profile"][1:] == 1, 1, 4)
        diff = np.diff(ticks)
        ns_per_tick = 1_000_000_000 // self.scaling.tick_rate_hz
        holes = []
        for i in np.flatnonzero((diff > step) | (diff <= 0)):
            before, after = int(ticks[i]), int(ticks[i + 1])
            if after <= before:
                reason = f"OBC tick went back from {before} to {after} (restart?)"
                holes.append((after * ns_per_tick, after * ns_per_tick, reason))
            else:
                missing = (after - before) // int(step[i]) - 1
                reason = f"{missing} telemetry sample(s) missing"
                holes.append((before * ns_per_tick, after * ns_per_tick, reason))
        return holes

    def raw(self, direction: str) -> list[RawSegment]:
        """The reads (``"rx"``) or writes (``"tx"``) of the port, in order, each with its exact
        bytes; times to 1 us. The file stores only what other records do not give back
        (``RAW_RX_BATCH_SCHEMA``, ``RAW_BATCH_SCHEMA``): a read is rebuilt from its residue and
        the telemetry frames that ended in it (re-encoded), the writes are the stored ones and
        the SETPOINT frames (re-encoded) merged by host time, ties by sequence number. A
        malformed batch message is left out, and so is a read whose telemetry is missing (the
        end of a truncated file): ``raw_incomplete`` counts them."""
        if direction not in ("rx", "tx"):
            raise ValueError(f"direction must be 'rx' or 'tx', not {direction!r}")
        return list(self._raw_rx if direction == "rx" else self._raw_tx)

    raw_incomplete: int = 0

    def _raw_stored(self, key: str) -> list[tuple[RawSegment, int, int]]:
        """The stored items of a raw topic: (segment, stream offset, length); for tx the
        offset is -1 and the length that of the data."""
        if self._by_key(key) is None:
            return []
        out = []
        for m in self.messages(TOPICS[key].topic):
            batch = m.data
            if not isinstance(batch, dict):
                continue
            pos = 0
            rx = key == "raw_rx"
            stored = batch["stored" if rx else "length"].tolist()
            lengths = batch["length"].tolist()
            offsets = batch["stream_offset"].tolist() if rx else [-1] * len(lengths)
            for size, length, offset, log_ns, host_ns in zip(
                stored,
                lengths,
                offsets,
                batch["log_time_ns"].tolist(),
                batch["host_time_ns"].tolist(),
                strict=True,
            ):
                segment = RawSegment(log_ns, host_ns, batch["data"][pos : pos + size])
                out.append((segment, offset, length))
                pos += size
        return out

    @cached_property
    def _raw_rx(self) -> list[RawSegment]:
        stored = self._raw_stored("raw_rx")
        frames: list[tuple[int, bytes, int]] = []
        if any(len(s.data) != length for s, _, length in stored):
            for msg, host, seq, offset in self._telemetry_frames():
                if offset != NO_STREAM_OFFSET:
                    frames.append((offset, p.encode_frame(msg.TYPE, seq, msg.payload()), host))
            frames.sort()
        starts = [offset for offset, _, _ in frames]
        ends = [offset + len(frame) for offset, frame, _ in frames]
        out = []
        incomplete = 0
        for segment, start, length in stored:
            residue = segment.data
            if len(residue) == length:
                out.append(segment)
                continue
            stop = start + length
            pieces = []
            pos = start  # stream offset rebuilt so far
            used = 0  # residue bytes used
            ok = True
            host_ns = segment.host_time_ns
            for k in range(bisect.bisect_right(ends, start), bisect.bisect_right(ends, stop)):
                host_ns = frames[k][2]  # a read's frames have its time (RAW_RX_BATCH_SCHEMA)
                cut = max(starts[k], start)
                if cut < pos:  # overlapping frames: not what the recorder wrote
                    ok = False
                    break
                pieces.append(residue[used : used + cut - pos])
                used += cut - pos
                pieces.append(frames[k][1][cut - starts[k] :])
                pos = ends[k]
            pieces.append(residue[used:])
            data = b"".join(pieces)
            if not ok or len(data) != length or used > len(residue):
                incomplete += 1
                continue
            out.append(RawSegment(segment.log_time_ns, host_ns, data))
        self.raw_incomplete += incomplete
        return out

    @cached_property
    def _raw_tx(self) -> list[RawSegment]:
        stored = [segment for segment, _, _ in self._raw_stored("raw_tx")]
        setpoints = []
        for batch in self._setpoint_batches():
            for apply_tick, ref_mdeg, seq, log_ns, host_ns in zip(
                batch["apply_tick"].tolist(),
                batch["ref_mdeg"].tolist(),
                batch["seq"].tolist(),
                batch["log_time_ns"].tolist(),
                batch["host_time_ns"].tolist(),
                strict=True,
            ):
                payload = p.Setpoint(apply_tick, ref_mdeg).payload()
                frame = p.encode_frame(p.MsgType.SETPOINT, seq, payload)
                setpoints.append((RawSegment(log_ns, host_ns, frame), seq))
        if not setpoints:
            return stored
        out: list[RawSegment] = []
        i = j = 0
        while i < len(stored) and j < len(setpoints):
            a = stored[i]
            b, b_seq = setpoints[j]
            a_us, b_us = a.host_time_ns // 1000, b.host_time_ns // 1000
            if a_us == b_us:
                a_seq = _frame_seq(a.data)
                first = a_seq is None or (b_seq - a_seq) & 0xFFFF < 0x8000
            else:
                first = a_us < b_us
            if first:
                out.append(a)
                i += 1
            else:
                out.append(b)
                j += 1
        out.extend(stored[i:])
        out.extend(s for s, _ in setpoints[j:])
        return out

    def raw_bytes(self, direction: str) -> bytes:
        """The whole byte stream of one direction, as it crossed the wire."""
        return b"".join(s.data for s in self.raw(direction))

    def __repr__(self) -> str:
        state = "truncated" if self.truncated else "complete"
        return (
            f"Session({str(self.path)!r}, {state}, {self.message_count} messages, "
            f"{self.duration_s:.1f} s)"
        )


_FRAME_SIZES = (
    p.FRAME_OVERHEAD + p.Telemetry.LAYOUT.size,
    p.FRAME_OVERHEAD + p.TelemetryFull.LAYOUT.size,
)


def _stream_offsets(table: np.ndarray) -> np.ndarray:
    """The stream offset of each telemetry row's frame from the ``stream_skip`` chain
    (``TELEMETRY_SCHEMA``); ``NO_STREAM_OFFSET`` for a frame kept in /link/raw_rx. Rows of a
    full-rate frame all get the frame's offset."""
    skip = table["stream_skip"]
    out = np.full(len(table), NO_STREAM_OFFSET, dtype=np.uint64)
    last = SAMPLES_PER_FULL_FRAME - 1
    profile = table["profile"]
    # a frame's last row carries it in the chain
    ends = (profile == 0) | (table["sample_index"] == last)
    rows = np.flatnonzero(ends & (skip != NO_STREAM_OFFSET))
    if len(rows):
        sizes = np.where(profile[rows] == 0, _FRAME_SIZES[0], _FRAME_SIZES[1]).astype(np.int64)
        steps = skip[rows].astype(np.int64)
        starts = np.cumsum(steps) + np.concatenate(([0], np.cumsum(sizes)[:-1]))
        out[rows] = starts.astype(np.uint64)
        full = np.flatnonzero(profile[rows] == 1)
        for back in range(1, SAMPLES_PER_FULL_FRAME):
            earlier = rows[full] - back
            ok = earlier >= 0
            out[earlier[ok]] = out[rows[full][ok]]
    return out


def _frame_seq(data: bytes) -> int | None:
    """The sequence number of a frame written whole, else None."""
    if len(data) >= p.FRAME_OVERHEAD and data[:2] == p.SYNC:
        return data[4] | data[5] << 8
    return None


def _ticks(log_times: np.ndarray, table: np.ndarray, tick_rate_hz: int) -> np.ndarray:
    """The tick of each telemetry row: its log time in ticks, except for the samples of a
    full-rate frame at boot that came before tick 0 (their log time is clamped to 0), which are
    counted back from the frame's last sample."""
    ticks = log_times // (1_000_000_000 // tick_rate_hz)
    last = SAMPLES_PER_FULL_FRAME - 1
    index = table["sample_index"].astype(np.int64)
    seq = table["seq"]
    early = (table["profile"] == 1) & (log_times == 0) & (index < last)
    for i in np.flatnonzero(early).tolist():
        j = i + last - int(index[i])
        if j < len(ticks) and index[j] == last and seq[j] == seq[i]:
            ticks[i] = ticks[j] - (last - int(index[i]))
    return ticks


def _decoder_for(data: _ChannelData) -> Callable[[bytes, int, int], Any]:
    """``decode(payload, log_time, publish_time)`` for a channel's messages: a dict (JSON, or a
    batch's arrays with the absolute time of each item), or the payload itself when it does not
    decode."""
    encoding = data.channel.message_encoding
    if data.key == "setpoints":
        return _tolerant(decode_setpoint_batch)
    if data.key == "raw_rx":
        return _tolerant(decode_raw_rx_batch)
    if data.key == "raw_tx":
        return _tolerant(decode_raw_batch)
    if encoding == "json":
        return _tolerant(lambda payload, _log, _publish: json.loads(payload))
    return lambda payload, _log, _publish: payload


def _tolerant(decode: Callable[[bytes, int, int], Any]) -> Callable[[bytes, int, int], Any]:
    def run(payload: bytes, log_time: int, publish_time: int) -> Any:
        try:
            return decode(payload, log_time, publish_time)
        except ValueError:
            return payload

    return run


def read_session(path: str | os.PathLike[str]) -> Session:
    """Read a session file, complete or cut short (see :class:`Session`). Raises
    :class:`SessionFileError` for a file that is not MCAP, empty, unreadable or cut inside its
    header."""
    return Session(Path(path))


# --------------------------------------------------------------------------------------------
# Recovery


def recover_session(
    path: str | os.PathLike[str],
    out_path: str | os.PathLike[str] | None = None,
    *,
    overwrite: bool = False,
) -> RecoverReport:
    """Rewrite ``path`` (typically cut short by a crash) into a complete, indexed MCAP file at
    ``out_path`` (default: ``<name>.recovered.mcap`` beside it), keeping every record up to the
    damage and adding a ``recovery`` metadata record. Never writes over ``path``; refuses an
    existing ``out_path`` unless ``overwrite``."""
    source = Path(path)
    output = Path(out_path) if out_path is not None else source.with_suffix(".recovered.mcap")
    if output.resolve() == source.resolve() or (
        output.exists() and source.exists() and os.path.samefile(output, source)
    ):
        raise ValueError(f"recover_session will not write over its source {source}")
    if output.exists() and not overwrite:
        raise FileExistsError(f"{output} exists (pass overwrite=True to replace it)")
    scanner = _Scanner(source)
    temp = output.with_name(f".{output.name}.{os.getpid()}.tmp")
    counts: dict[str, int] = {}
    first: int | None = None
    last: int | None = None
    try:
        with open(temp, "wb") as stream:
            writer = Writer(
                stream,
                chunk_size=4 * 1024 * 1024,
                compression=CompressionType.ZSTD,
                index_types=IndexType.ALL,
            )
            started = False
            schema_ids: dict[int, int] = {}
            channel_ids: dict[int, int] = {}
            topics: dict[int, str] = {}
            for record in scanner:
                if not started:
                    _start_like(writer, scanner.header)
                    started = True
                if type(record) is tuple:
                    channel_id, sequence, log_time, publish_time, data = record
                    new_id = channel_ids.get(channel_id)
                    if new_id is None:
                        continue
                    writer.add_message(new_id, log_time, data, publish_time, sequence)
                    topic = topics[channel_id]
                    counts[topic] = counts.get(topic, 0) + 1
                    first = log_time if first is None else min(first, log_time)
                    last = log_time if last is None else max(last, log_time)
                elif isinstance(record, Schema):
                    if record.id not in schema_ids:
                        schema_ids[record.id] = writer.register_schema(
                            record.name, record.encoding, record.data
                        )
                elif isinstance(record, Channel):
                    if record.id not in channel_ids:
                        channel_ids[record.id] = writer.register_channel(
                            record.topic,
                            record.message_encoding,
                            schema_ids.get(record.schema_id, 0),
                            dict(record.metadata),
                        )
                        topics[record.id] = record.topic
                elif isinstance(record, Metadata):
                    writer.add_metadata(record.name, dict(record.metadata))
            if not started:
                _start_like(writer, scanner.header)
            total = sum(counts.values())
            writer.add_metadata(
                "recovery",
                metadata_strings(
                    {
                        "source": str(source),
                        "source_complete": scanner.complete,
                        "damage": scanner.damage or "",
                        "messages": total,
                        "start_log_time_ns": first if first is not None else "",
                        "end_log_time_ns": last if last is not None else "",
                        "recovered_host_time_ns": time.time_ns(),
                    }
                ),
            )
            writer.finish()
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(temp, output)
    except BaseException:
        with contextlib.suppress(OSError):
            temp.unlink()
        raise
    return RecoverReport(
        source=source,
        output=output,
        source_complete=scanner.complete,
        damage=scanner.damage,
        messages=sum(counts.values()),
        topic_counts=counts,
        start_log_time_ns=first,
        end_log_time_ns=last,
        bytes_in=scanner.size,
        bytes_out=output.stat().st_size,
    )


def _start_like(writer: Writer, header: Header | None) -> None:
    profile = header.profile if header is not None else ""
    library = header.library if header is not None else ""
    writer.start(profile, f"{library}; recovered by {LIBRARY_IDENTIFIER}")


# --------------------------------------------------------------------------------------------
# bench info


def session_info(path: str | os.PathLike[str]) -> dict[str, Any]:
    """What ``bench info`` prints, JSON-serialisable: file state, metadata, topics with counts and
    rates, duration, gaps and faults (times in s on the OBC clock)."""
    session = read_session(path)
    topics = {}
    for name, info in sorted(session.topics.items()):
        entry: dict[str, Any] = {
            "schema": info.schema_name,
            "encoding": info.message_encoding,
            "messages": info.message_count,
            "items": info.item_count,
            "rate_hz": None if np.isnan(info.rate_hz) else round(info.rate_hz, 3),
        }
        if info.byte_count:
            entry["bytes"] = info.byte_count
        topics[name] = entry
    telemetry: dict[str, Any] | None = None
    if session._by_key("telemetry") is not None:
        table = session.telemetry_table()
        profiles = sorted({int(x) for x in np.unique(table["profile"])})
        telemetry = {
            "samples": len(table),
            "profile": {(0,): "standard", (1,): "full-rate"}.get(tuple(profiles), "mixed"),
        }
        if len(table):
            telemetry["first_tick"] = int(table["tick"][0])
            telemetry["last_tick"] = int(table["tick"][-1])
    return {
        "path": str(session.path),
        "size_bytes": session.file_size,
        "complete": session.complete,
        "truncated": session.truncated,
        "damage": session.damage,
        "library": session.library,
        "metadata": session.metadata,
        "start_s": None if session.start_log_time_ns is None else session.start_log_time_ns / 1e9,
        "end_s": None if session.end_log_time_ns is None else session.end_log_time_ns / 1e9,
        "duration_s": session.duration_s,
        "messages": session.message_count,
        "topics": topics,
        "telemetry": telemetry,
        "gaps": [
            {
                "start_s": g.start_log_time_ns / 1e9,
                "end_s": g.end_log_time_ns / 1e9,
                "duration_s": g.duration_s,
                "reason": g.reason,
                "source": g.source,
            }
            for g in session.gaps()
        ],
        "faults": [
            {
                "t_s": f.log_time_ns / 1e9,
                "tick": f.tick,
                "code": f.code,
                "code_name": f.code_name,
                "detail": f.detail,
            }
            for f in session.faults()
        ],
        "events": len(session.events()),
    }
