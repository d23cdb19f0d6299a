"""Reading recorded sessions, including files cut short by a crash.

:func:`read_session` reads an MCAP session record by record (:class:`bench.sessionfile.scan.
Scanner`), so it needs neither the summary nor the indexes: a file cut anywhere (``kill -9``
while recording, a full disk) is read up to the damage, and the :class:`Session` says
``truncated=True`` and what was recovered. A chunk is used only whole and with a matching CRC,
so no half-written data is ever returned. Files that are not MCAP at all, empty, or cut inside
the header raise :class:`bench.errors.SessionFileError`. :func:`session_info` is the summary
``bench info`` prints.

Each chunk is decompressed once. The fixed-size telemetry records become one structured array
(``TELEMETRY_MESSAGE_DTYPE`` rows) without a Python object per message; the batch messages are
decoded into arrays, and the raw link bytes rebuilt as whole arrays
(:mod:`bench.sessionfile.rawstream`). Only what is asked for is decoded: ``bench info`` never
converts the telemetry to engineering units or rebuilds the raw bytes.

Times are on the OBC clock: ``log_time_ns`` in ns since the OBC booted, ``t_s`` in s. Host times
(``host_time_ns``) are ns since the Unix epoch.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any, Final

import numpy as np
from mcap.records import Channel, Metadata, Schema

import protocol as p
from bench.errors import SessionFileError
from bench.sessionfile.format import (
    BATCH_FIELDS,
    FORMAT_NAME,
    FORMAT_VERSION,
    NO_STREAM_OFFSET,
    TELEMETRY_DTYPE,
    TELEMETRY_MESSAGE_DTYPE,
    TELEMETRY_MESSAGE_SIZE,
    TOPICS,
    decode_batches,
    decode_raw_batch,
    decode_raw_rx_batch,
    decode_setpoint_batch,
    telemetry_raw_fields,
)
from bench.sessionfile.metadata import scaling_from_metadata
from bench.sessionfile.rawstream import RawStream, encode_frames, merge_tx, rebuild_rx
from bench.sessionfile.scan import MessageRun, Scanner, run_dtype
from bench.telemetry import RAW_COLUMNS, Scaling, TelemetryArrays, unwrap_ticks
from protocol.messages import SAMPLES_PER_FULL_FRAME

__all__ = [
    "TELEMETRY_TABLE_DTYPE",
    "Event",
    "FaultEvent",
    "Gap",
    "RawSegment",
    "RawStream",
    "RecordedMessage",
    "Session",
    "SessionFileError",
    "SetpointArrays",
    "TopicInfo",
    "read_session",
    "session_info",
]

_TOPIC_KEYS: Final = {t.topic: key for key, t in TOPICS.items()}
# the recorded fields that telemetry_raw_fields() scales back
_RAW_FROM: Final = ("ref_deg", "pot_deg", "load_nm", "u_mv", "current_ma")

# Session.telemetry_table(): the recorded fields, the raw protocol fields they give back, and
# what the MCAP record carries (tick from the log time, seq, host receive time)
TELEMETRY_TABLE_DTYPE: Final = np.dtype(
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


# --------------------------------------------------------------------------------------------
# Session


_TELEMETRY_RECORD: Final = run_dtype(TELEMETRY_MESSAGE_SIZE, TELEMETRY_MESSAGE_DTYPE)


class _Items(dict[str, Any]):
    """The items of a topic's batches (``decode_batches``) and, made when first asked for, the
    absolute ``log_time_ns`` and ``host_time_ns`` of each and (raw rx) its ``stream_offset``,
    as the decode_*_batch functions give them."""

    def __init__(
        self,
        items: dict[str, Any],
        log_times: np.ndarray,
        publish_times: np.ndarray,
        batches: np.ndarray,
        counts: np.ndarray,
    ) -> None:
        super().__init__(items)
        self._times = {"log": log_times[batches], "host": publish_times[batches]}
        self._counts = counts

    def __missing__(self, name: str) -> np.ndarray:
        counts = self._counts
        if name in ("log_time_ns", "host_time_ns"):
            kind = name.split("_")[0]
            deltas = self[f"{kind}_time_delta_us"]
            value = np.repeat(self._times[kind], counts) + 1000 * _sums_by_batch(deltas, counts)
        elif name == "stream_offset" and "offset_skip" in self:
            length = self["length"].astype(np.int64)
            steps = self["offset_skip"].astype(np.int64) + length
            value = _sums_by_batch(steps, counts) - length
        else:
            raise KeyError(name)
        self[name] = value
        return value


@dataclass
class _ChannelData:
    """What a channel holds: the MCAP columns of its messages and their payloads (telemetry as
    arrays of rows over the chunks, other topics as bytes)."""

    channel: Channel
    schema_name: str
    key: str | None  # TOPICS key, when it is one of ours
    _parts: list[np.ndarray] = field(default_factory=list)  # the records, by run
    payloads: list[Any] = field(default_factory=list)  # other topics: bytes-like views
    malformed: int = 0
    log_times: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    publish_times: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    sequences: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    # batch topics: the items of all the batches that decode (``decode_batches``), with their
    # times, and which messages those batches are
    items: _Items | None = None
    batch_messages: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    def add(self, run: MessageRun, index: np.ndarray | None = None) -> None:
        """The messages ``index`` of ``run`` (all of them if None)."""
        records = run.records if index is None else run.records[index]
        if self.key == "telemetry":
            if records.dtype.itemsize != _TELEMETRY_RECORD.itemsize:
                self.malformed += len(records)
                return
            records = records.view(_TELEMETRY_RECORD)
        else:
            which = range(len(records)) if index is None else index.tolist()
            self.payloads.extend(run.payload(i) for i in which)
        self._parts.append(records)

    def field(self, name: str, inner: str | None = None) -> np.ndarray:
        """A column of the records (``inner``: of the payload rows), over all the runs (a view
        once ``finish`` has put the telemetry runs together)."""
        columns = [part[name] if inner is None else part[name][inner] for part in self._parts]
        return columns[0] if len(columns) == 1 else _concat(columns)

    @cached_property
    def rows(self) -> np.ndarray | None:
        """Telemetry: the payloads, one TELEMETRY_MESSAGE_DTYPE row per message."""
        if self.key != "telemetry":
            return None
        if not self._parts:
            return np.zeros(0, TELEMETRY_MESSAGE_DTYPE)
        return self.field("payload")

    def finish(self) -> None:
        if self.key == "telemetry" and len(self._parts) > 1:  # one array: its fields are views
            whole = np.concatenate([part.view(np.uint8) for part in self._parts])  # as bytes:
            self._parts = [whole.view(_TELEMETRY_RECORD)]  # no dtype promotion per part
        self.log_times = self.field("log_time").astype(np.int64)
        self.publish_times = self.field("publish_time").astype(np.int64)
        self.sequences = self.field("sequence").astype(np.int64)
        if self.key != "telemetry":
            self._parts = []
        if self.key not in BATCH_FIELDS:
            return
        items, counts, refused = decode_batches(self.key, self.payloads)
        keep = np.array([i for i in range(len(self.payloads)) if i not in refused], np.int64)
        self.batch_messages = keep
        if self.key != "setpoints" and refused:
            # a malformed raw batch is not counted (a setpoint batch is, but has no items)
            self.malformed += len(refused)
            self.payloads = [self.payloads[i] for i in keep.tolist()]
            self.log_times = self.log_times[keep]
            self.publish_times = self.publish_times[keep]
            self.sequences = self.sequences[keep]
            self.batch_messages = np.arange(len(keep), dtype=np.int64)
        self.items = _Items(
            items, self.log_times, self.publish_times, self.batch_messages, counts[keep]
        )

    @property
    def count(self) -> int:
        return len(self.log_times)


class Session:
    """A recorded session, read by :func:`read_session` (complete or truncated)."""

    def __init__(self, path: Path) -> None:
        scanner = Scanner(path)
        self.path = Path(path)
        self.metadata: dict[str, dict[str, str]] = {}
        self._channels: dict[int, _ChannelData] = {}
        schemas: dict[int, Schema] = {}
        orphans = 0
        channels = self._channels
        for record in scanner:
            if type(record) is MessageRun:
                ids = record.records["channel"]
                first = int(ids[0])
                groups: list[tuple[int, np.ndarray | None]] = [(first, None)]
                if len(ids) > 1 and not bool((ids == first).all()):
                    groups = [(c, np.flatnonzero(ids == c)) for c in np.unique(ids).tolist()]
                for channel_id, index in groups:
                    target = channels.get(channel_id)
                    if target is None:
                        orphans += len(ids) if index is None else len(index)
                    else:
                        target.add(record, index)
            elif isinstance(record, Schema):
                schemas.setdefault(record.id, record)
            elif isinstance(record, Channel):
                if record.id not in channels:
                    channels[record.id] = self._channel_data(record, schemas)
            elif isinstance(record, Metadata):
                self.metadata[record.name] = dict(record.metadata)
        for data in channels.values():
            data.finish()
        self.file_size = scanner.size
        self.complete = scanner.complete
        self.truncated = not scanner.complete
        self.damage = scanner.damage
        self.damage_offset = scanner.damage_offset
        self.library = scanner.header.library if scanner.header else ""
        self.orphan_messages = orphans
        self.raw_incomplete = 0  # reads left out of raw("rx"), once it has been asked for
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
        return _ChannelData(channel=channel, schema_name=schema_name, key=key)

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
            items, byte_count, item_times = data.count, 0, np.zeros(0, np.int64)
            if data.items is not None:
                batch_items = data.items
                items = len(batch_items["log_time_ns"])
                if data.key == "raw_rx":
                    byte_count = int(batch_items.get("length", np.zeros(0)).sum(dtype=np.int64))
                elif data.key == "raw_tx":
                    byte_count = len(batch_items.get("data", b""))
                item_times = batch_items["log_time_ns"]
            spans = len(item_times) > 0
            out[data.channel.topic] = TopicInfo(
                topic=data.channel.topic,
                schema_name=data.schema_name,
                message_encoding=data.channel.message_encoding,
                message_count=data.count,
                first_log_time_ns=int(data.log_times.min()) if data.count else None,
                last_log_time_ns=int(data.log_times.max()) if data.count else None,
                item_count=items,
                byte_count=byte_count,
                first_item_log_time_ns=int(item_times.min()) if spans else None,
                last_item_log_time_ns=int(item_times.max()) if spans else None,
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

    def _telemetry_data(self) -> tuple[_ChannelData, Scaling]:
        data = self._by_key("telemetry")
        if data is None:
            raise SessionFileError(self.path, "no /obc/telemetry topic in this session")
        if self.scaling is None:
            raise SessionFileError(
                self.path, "no 'scaling' or 'obc_ident' metadata: cannot convert telemetry"
            )
        return data, self.scaling

    @cached_property
    def _telemetry_columns(self) -> _TelemetryColumns:
        data, scaling = self._telemetry_data()
        return _TelemetryColumns(data, scaling)

    @cached_property
    def _telemetry_table(self) -> np.ndarray:
        columns = self._telemetry_columns
        table = np.empty(len(columns), dtype=TELEMETRY_TABLE_DTYPE)
        for name in TELEMETRY_TABLE_DTYPE.names or ():
            table[name] = columns[name]
        return table

    @property
    def _ticks_and_profile(self) -> tuple[np.ndarray, np.ndarray]:
        """The tick and the profile of each telemetry row (what ``bench info`` needs of the
        telemetry, without the rest of it)."""
        columns = self._telemetry_columns
        return columns["tick"], columns["profile"]

    def telemetry(self) -> TelemetryArrays:
        """Telemetry in engineering units, one row per control-loop sample (full-rate frames
        give four rows), converted from the raw fields with the session's Scaling."""
        return self._telemetry_arrays

    @cached_property
    def _telemetry_arrays(self) -> TelemetryArrays:
        columns = self._telemetry_columns
        raw = {name: columns[name].astype(np.int64) for name in RAW_COLUMNS}
        return TelemetryArrays.from_raw(raw, columns.scaling, columns["host_time_ns"])

    def telemetry_frames(self) -> list[tuple[p.Telemetry | p.TelemetryFull, int, int]]:
        """The telemetry frames as received: ``(message, host_time_ns, seq)``; the four rows of
        a full-rate frame are put back together (a frame cut by a truncation is left out)."""
        table = self.telemetry_table()
        standard, full = _frame_rows(table)
        columns = [table[name].tolist() for name in RAW_COLUMNS]
        columns[0] = (table["tick"] & 0xFFFFFFFF).tolist()  # the u32 wire tick
        hosts = table["host_time_ns"].tolist()
        seqs = table["seq"].tolist()
        frames: list[tuple[int, tuple[p.Telemetry | p.TelemetryFull, int, int]]] = []
        for i in standard.tolist():
            frames.append((i, (p.Telemetry(*(c[i] for c in columns)), hosts[i], seqs[i])))
        for i in full.tolist():  # the frame's last row
            first = i - SAMPLES_PER_FULL_FRAME + 1
            samples = tuple(
                p.TelemetrySample(*(c[j] for c in columns[1:7]), columns[8][j])
                for j in range(first, i + 1)
            )
            msg = p.TelemetryFull(columns[0][i], columns[7][i], samples)
            frames.append((i, (msg, hosts[first], seqs[first])))
        frames.sort(key=lambda item: item[0])
        return [frame for _, frame in frames]

    # ----------------------------------------------------------------------------------------
    # other topics

    def setpoints(self) -> SetpointArrays:
        """The setpoints the bench sent (empty arrays if none)."""
        data = self._by_key("setpoints")
        items = data.items if data is not None and data.items is not None else {}

        def cat(name: str) -> np.ndarray:
            return items[name].astype(np.int64) if items else np.zeros(0, np.int64)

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
        log_times = data.log_times.tolist()
        publish_times = data.publish_times.tolist()
        sequences = data.sequences.tolist()
        if data.rows is not None:
            names = [n for n in data.rows.dtype.names or () if n != "cdr_header"]
            values = [data.rows[name].tolist() for name in names]
            for i in range(data.count):
                row = {name: column[i] for name, column in zip(names, values, strict=True)}
                yield RecordedMessage(topic, log_times[i], publish_times[i], sequences[i], row)
            return
        decode = _decoder_for(data)
        for i, payload in enumerate(data.payloads):
            log_time, publish_time = log_times[i], publish_times[i]
            decoded = decode(payload, log_time, publish_time)
            yield RecordedMessage(topic, log_time, publish_time, sequences[i], decoded)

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
        tick, profile = self._ticks_and_profile
        if len(tick) < 2:
            return []
        ticks = unwrap_ticks(tick.astype(np.int64))
        step = np.where(profile[1:] == 1, 1, 4)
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
        stream = self.raw_stream(direction)
        data = stream.data
        return [
            RawSegment(log_ns, host_ns, data[start : start + length])
            for log_ns, host_ns, start, length in zip(
                stream.log_time_ns.tolist(),
                stream.host_time_ns.tolist(),
                stream.start.tolist(),
                stream.length.tolist(),
                strict=True,
            )
        ]

    def raw_stream(self, direction: str) -> RawStream:
        """:meth:`raw` as arrays over the whole byte stream of the direction."""
        if direction not in ("rx", "tx"):
            raise ValueError(f"direction must be 'rx' or 'tx', not {direction!r}")
        return self._raw_rx if direction == "rx" else self._raw_tx

    def raw_bytes(self, direction: str) -> bytes:
        """The whole byte stream of one direction, as it crossed the wire."""
        return self.raw_stream(direction).data

    def _raw_stored(self, key: str) -> tuple[RawStream, np.ndarray, np.ndarray]:
        """The stored items of a raw topic, with each one's stream offset and stored bytes (rx;
        for tx, -1 and its length)."""
        data = self._by_key(key)
        if data is None or data.items is None or not len(data.batch_messages):
            empty = np.zeros(0, dtype=np.int64)
            return RawStream.empty(), empty, empty
        items = data.items
        rx = key == "raw_rx"
        length = items["length"].astype(np.int64)
        stored = items["stored"].astype(np.int64) if rx else length
        offset = items["stream_offset"] if rx else np.full_like(length, -1)
        start = np.concatenate(([0], np.cumsum(stored)[:-1])).astype(np.int64)
        stream = RawStream(
            items["log_time_ns"], items["host_time_ns"], start, length, items["data"]
        )
        return stream, offset, stored

    @cached_property
    def _raw_rx(self) -> RawStream:
        reads, offset, stored = self._raw_stored("raw_rx")
        if not (stored < reads.length).any():
            return reads
        table = self._telemetry_columns if self._by_key("telemetry") is not None else None
        offsets, rows, hosts = _rebuilt_frames(table)
        rebuilt, incomplete = rebuild_rx(reads, offset, stored, offsets, rows, hosts)
        self.raw_incomplete += incomplete
        return rebuilt

    @cached_property
    def _raw_tx(self) -> RawStream:
        stored, _, _ = self._raw_stored("raw_tx")
        sp = self.setpoints()
        if not len(sp):
            return stored
        payloads = np.empty(len(sp), dtype=_SETPOINT_PAYLOAD)
        payloads["apply_tick"] = sp.apply_tick & 0xFFFFFFFF
        payloads["ref_mdeg"] = sp.ref_mdeg
        frames = encode_frames(p.MsgType.SETPOINT, sp.seq, _byte_rows(payloads))
        size = frames.shape[1]
        setpoints = RawStream(
            sp.log_time_ns,
            sp.host_time_ns,
            np.arange(len(sp), dtype=np.int64) * size,
            np.full(len(sp), size, dtype=np.int64),
            frames.tobytes(),
        )
        return merge_tx(stored, setpoints, sp.seq)

    def __repr__(self) -> str:
        state = "truncated" if self.truncated else "complete"
        return (
            f"Session({str(self.path)!r}, {state}, {self.message_count} messages, "
            f"{self.duration_s:.1f} s)"
        )


# --------------------------------------------------------------------------------------------
# Telemetry columns and frames (the rows of TELEMETRY_MESSAGE_DTYPE put back together)


class _TelemetryColumns:
    """The columns of ``telemetry_table()`` (each of its dtype there), each made from the
    recorded rows when first asked for: what needs only a few of them (``bench info``, the
    engineering units, the frames) never builds the whole table."""

    def __init__(self, data: _ChannelData, scaling: Scaling) -> None:
        self.data = data
        self.scaling = scaling
        self._made: dict[str, np.ndarray] = {}

    def __len__(self) -> int:
        return self.data.count

    def __getitem__(self, name: str) -> np.ndarray:
        column = self._made.get(name)
        if column is None:
            column = self._make(name).astype(TELEMETRY_TABLE_DTYPE[name], copy=False)
            self._made[name] = column
        return column

    def _make(self, name: str) -> np.ndarray:
        data = self.data
        if name in ("ref_mdeg", "pot_raw", "load_raw"):
            recorded = {n: data.field("payload", n) for n in _RAW_FROM}
            for raw, values in telemetry_raw_fields(recorded, self.scaling).items():
                if raw in ("ref_mdeg", "pot_raw", "load_raw"):
                    self._made[raw] = values.astype(TELEMETRY_TABLE_DTYPE[raw])
            return self._made[name]
        if name == "tick":
            return _ticks(
                data.log_times,
                self["profile"],
                self["sample_index"],
                self["seq"],
                self.scaling.tick_rate_hz,
            )
        if name == "seq":
            return data.sequences & 0xFFFF
        if name == "host_time_ns":
            return data.publish_times
        if name == "log_time_ns":
            return data.log_times
        return data.field("payload", name)


_FRAME_SIZES: Final = (
    p.FRAME_OVERHEAD + p.Telemetry.LAYOUT.size,
    p.FRAME_OVERHEAD + p.TelemetryFull.LAYOUT.size,
)
_SAMPLE_FIELDS: Final = [
    ("ref_mdeg", "<i2"),
    ("encoder_count", "<i4"),
    ("pot_raw", "<i2"),
    ("load_raw", "<i2"),
    ("u_mv", "<i2"),
    ("current_ma", "<i2"),
]
# the payloads, as protocol.messages packs them (packed: no alignment)
_TELEMETRY_PAYLOAD: Final = np.dtype(
    [("tick", "<u4"), *_SAMPLE_FIELDS, ("state", "u1"), ("flags", "u1")]
)
_FULL_PAYLOAD: Final = np.dtype(
    [
        ("tick", "<u4"),
        ("state", "u1"),
        ("samples", [*_SAMPLE_FIELDS, ("flags", "u1")], (SAMPLES_PER_FULL_FRAME,)),
    ]
)
_SETPOINT_PAYLOAD: Final = np.dtype([("apply_tick", "<u4"), ("ref_mdeg", "<i2")])
assert _TELEMETRY_PAYLOAD.itemsize == p.Telemetry.LAYOUT.size
assert _FULL_PAYLOAD.itemsize == p.TelemetryFull.LAYOUT.size
assert _SETPOINT_PAYLOAD.itemsize == p.Setpoint.LAYOUT.size


def _byte_rows(records: np.ndarray) -> np.ndarray:
    return records.view(np.uint8).reshape(len(records), records.dtype.itemsize)


def _frame_rows(table: Any) -> tuple[np.ndarray, np.ndarray]:
    """The rows that are a standard frame, and the last rows of the full-rate frames whose four
    rows are all there (sample indexes 0..3, one sequence number)."""
    profile = table["profile"]
    standard = np.flatnonzero(profile == 0)
    last = SAMPLES_PER_FULL_FRAME - 1
    ends = np.flatnonzero((profile != 0) & (table["sample_index"] == last))
    ends = ends[ends >= last]
    whole = np.ones(len(ends), dtype=bool)
    for back in range(1, SAMPLES_PER_FULL_FRAME):
        row = ends - back
        whole &= (profile[row] != 0) & (table["sample_index"][row] == last - back)
        whole &= table["seq"][row] == table["seq"][ends]
    return standard, ends[whole]


def _rebuilt_frames(table: Any) -> tuple[np.ndarray, list[np.ndarray], np.ndarray]:
    """The telemetry frames left out of /link/raw_rx, re-encoded: their stream offsets, frame
    rows (a byte matrix per layout) and host receive times."""
    if table is None or not len(table):
        return np.zeros(0, np.int64), [], np.zeros(0, np.int64)
    offsets = _stream_offsets(table)
    standard, full = _frame_rows(table)
    standard = standard[offsets[standard] != NO_STREAM_OFFSET]
    full = full[offsets[full] != NO_STREAM_OFFSET]
    tick = table["tick"] & 0xFFFFFFFF
    payload = np.empty(len(standard), dtype=_TELEMETRY_PAYLOAD)
    for name in _TELEMETRY_PAYLOAD.names or ():
        payload[name] = tick[standard] if name == "tick" else table[name][standard]
    rows = [encode_frames(p.MsgType.TELEMETRY, table["seq"][standard], _byte_rows(payload))]
    payload = np.empty(len(full), dtype=_FULL_PAYLOAD)
    payload["tick"] = tick[full]
    payload["state"] = table["state"][full]
    for k in range(SAMPLES_PER_FULL_FRAME):
        row = full - (SAMPLES_PER_FULL_FRAME - 1 - k)
        for name, _ in [*_SAMPLE_FIELDS, ("flags", "u1")]:
            payload["samples"][name][:, k] = table[name][row]
    rows.append(encode_frames(p.MsgType.TELEMETRY_FULL, table["seq"][full], _byte_rows(payload)))
    first = full - (SAMPLES_PER_FULL_FRAME - 1)
    offsets_out = np.concatenate((offsets[standard], offsets[full])).astype(np.int64)
    hosts = np.concatenate((table["host_time_ns"][standard], table["host_time_ns"][first]))
    return offsets_out, rows, hosts


def _sums_by_batch(values: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """The running sums (int64) of ``values`` within each of the consecutive batches of
    ``counts`` items."""
    sums = np.cumsum(values, dtype=np.int64)
    ends = np.cumsum(counts)
    before = np.zeros(len(counts), dtype=np.int64)
    before[1:] = sums[ends[:-1] - 1] if len(sums) else 0
    return sums - np.repeat(before, counts)


def _concat(arrays: list[np.ndarray]) -> np.ndarray:
    return np.concatenate(arrays) if arrays else np.zeros(0, dtype=np.int64)


def _stream_offsets(table: Any) -> np.ndarray:
    """The stream offset of each telemetry row's frame from the ``stream_skip`` chain
    (``TELEMETRY_SCHEMA``); ``NO_STREAM_OFFSET`` for a frame kept in /link/raw_rx. Rows of a
    full-rate frame all get the frame's offset."""
    skip = table["stream_skip"]
    out = np.full(len(skip), NO_STREAM_OFFSET, dtype=np.uint64)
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


def _ticks(
    log_times: np.ndarray,
    profile: np.ndarray,
    sample_index: np.ndarray,
    seq: np.ndarray,
    tick_rate_hz: int,
) -> np.ndarray:
    """The tick of each telemetry row: its log time in ticks, except for the samples of a
    full-rate frame at boot that came before tick 0 (their log time is clamped to 0), which are
    counted back from the frame's last sample."""
    ticks = log_times // (1_000_000_000 // tick_rate_hz)
    last = SAMPLES_PER_FULL_FRAME - 1
    index = sample_index.astype(np.int64)
    early = (profile == 1) & (log_times == 0) & (index < last)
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
        return _tolerant(lambda payload, _log, _publish: json.loads(bytes(payload)))
    return lambda payload, _log, _publish: bytes(payload)


def _tolerant(decode: Callable[[bytes, int, int], Any]) -> Callable[[bytes, int, int], Any]:
    def run(payload: Any, log_time: int, publish_time: int) -> Any:
        try:
            return decode(payload, log_time, publish_time)
        except ValueError:
            return bytes(payload)

    return run


def read_session(path: str | os.PathLike[str]) -> Session:
    """Read a session file, complete or cut short (see :class:`Session`). Raises
    :class:`SessionFileError` for a file that is not MCAP, empty, unreadable or cut inside its
    header."""
    return Session(Path(path))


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
        ticks, profile = session._ticks_and_profile  # not the whole table: no conversion
        profiles = sorted({int(x) for x in np.unique(profile)})
        telemetry = {
            "samples": len(ticks),
            "profile": {(0,): "standard", (1,): "full-rate"}.get(tuple(profiles), "mixed"),
        }
        if len(ticks):
            telemetry["first_tick"] = int(ticks[0])
            telemetry["last_tick"] = int(ticks[-1])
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
