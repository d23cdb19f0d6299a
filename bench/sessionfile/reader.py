"""Reading recorded sessions, including files cut short by a crash.

:func:`read_session` reads an MCAP session record by record (:class:`bench.sessionfile.scan.
Scanner`), so it needs neither the summary nor the indexes: a file cut anywhere (``kill -9``
while recording, a full disk) is read up to the cut, and the :class:`Session` says
``truncated=True`` and what was recovered. A damaged chunk or region inside the file is skipped
and the chunks after it are read: ``damaged`` names each gap (bytes, and the messages and times
lost where the file says), ``damage`` says it all in words, and ``complete`` is True only for a
file read to its end with nothing lost. A chunk is used only whole and with a matching CRC, so
no half-written or damaged data is ever returned. Files that are not MCAP at all, empty, or cut
inside the header raise :class:`bench.errors.SessionFileError`. :func:`session_info` is the
summary ``bench info`` prints.

Each chunk is decompressed once. The fixed-size telemetry records become one structured array
(``TELEMETRY_MESSAGE_DTYPE`` rows) without a Python object per message; the batch messages are
decoded into arrays, and the raw link bytes rebuilt as whole arrays
(:mod:`bench.sessionfile.rawstream`). Only what is asked for is decoded: ``bench info`` never
converts the telemetry to engineering units or rebuilds the raw bytes.

Times are on the OBC clock: ``log_time_ns`` in ns since the OBC booted, ``t_s`` in s. Host times
(``host_time_ns``) are ns since the Unix epoch.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Collection, Iterator
from functools import cached_property
from pathlib import Path
from typing import Any, Final

import numpy as np
from mcap.records import Channel, Metadata, Schema

import protocol as p
from bench.errors import SessionFileError
from bench.sessionfile import model
from bench.sessionfile.channels import ChannelData, decoder_for
from bench.sessionfile.format import (
    BATCH_FIELDS,
    FORMAT_NAME,
    FORMAT_VERSION,
    TOPICS,
)
from bench.sessionfile.frames import (
    TelemetryColumns,
    frame_rows,
    rebuilt_frames,
    setpoint_frames,
)
from bench.sessionfile.metadata import scaling_from_metadata
from bench.sessionfile.model import (
    TELEMETRY_TABLE_DTYPE,
    CanFrames,
    Event,
    FaultEvent,
    Gap,
    RawSegment,
    RecordedMessage,
    SetpointArrays,
    TopicInfo,
)
from bench.sessionfile.rawstream import RawStream, merge_tx, rebuild_rx
from bench.sessionfile.scan import DamagedRegion, MessageRun, Scanner, with_orphans
from bench.sessionfile.summary import (
    TALLY_RECORD,
    Hole,
    RecordedTally,
    TopicTally,
    recorded_tally,
    telemetry_holes,
)
from bench.telemetry import RAW_COLUMNS, Scaling, TelemetryArrays, unwrap_ticks
from protocol.messages import SAMPLES_PER_FULL_FRAME

__all__ = [  # the result types too, where they were before
    *model.__all__,
    "DamagedRegion",
    "RawStream",
    "Session",
    "SessionFileError",
    "read_session",
    "session_info",
]

_TOPIC_KEYS: Final = {t.topic: key for key, t in TOPICS.items()}
# the telemetry profiles a session's samples were recorded in -> its summary's word
_PROFILE_NAMES: Final[dict[tuple[int, ...], str]] = {(0,): "standard", (1,): "full-rate"}

# --------------------------------------------------------------------------------------------
# Session


class Session:
    """A recorded session, read by :func:`read_session` (complete, damaged or truncated).

    ``complete``: read to its end with nothing lost. ``truncated``: the file ends (or nothing
    readable follows) before its end: read up to ``truncated_at``. ``damaged``: the regions
    inside the file that were skipped, each a :class:`DamagedRegion`. ``damage``: all of it in
    words (None for a complete file); ``damage_offset``: the first damaged byte."""

    def __init__(
        self,
        path: Path,
        *,
        only_topics: Collection[str] | None = None,
        only_if: Callable[[dict[str, dict[str, str]]], bool] | None = None,
    ) -> None:
        # only_topics, only_if: read only the messages of these topics where the file's summary
        # allows (``filtered`` then says so; Scanner): for session_info, nothing else
        scanner = Scanner(path, only_topics=only_topics, only_if=only_if)
        self.path = Path(path)
        self.metadata: dict[str, dict[str, str]] = {}
        self._channels: dict[int, ChannelData] = {}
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
        self.filtered = scanner.filtered
        self.statistics = scanner.statistics
        self.file_size = scanner.size
        self.complete = scanner.complete
        self.truncated = scanner.truncated
        self.truncated_at = scanner.truncated_at
        self.damaged: tuple[DamagedRegion, ...] = tuple(scanner.damaged)
        self.damage = with_orphans(scanner.damage, orphans)
        self.damage_offset = scanner.damage_offset
        self.library = scanner.header.library if scanner.header else ""
        self.orphan_messages = orphans
        self.raw_incomplete = 0  # reads left out of raw("rx"), once it has been asked for
        self.scaling: Scaling | None = None
        self.scaling_problem: str | None = None  # why the scaling metadata cannot be used
        try:
            self.scaling = scaling_from_metadata(self.metadata)
        except ValueError as error:
            self.scaling_problem = str(error)
        recording = self.metadata.get("recording", {})
        version = recording.get("format_version")
        if recording.get("format") == FORMAT_NAME and version != FORMAT_VERSION:
            raise SessionFileError(
                path,
                f"recorded in session format version {version}; this afc-bench reads version "
                f"{FORMAT_VERSION} only",
            )

    @staticmethod
    def _channel_data(channel: Channel, schemas: dict[int, Schema]) -> ChannelData:
        schema = schemas.get(channel.schema_id)
        schema_name = schema.name if schema is not None else ""
        key = _TOPIC_KEYS.get(channel.topic)
        if key is not None and TOPICS[key].schema_name != schema_name:
            key = None  # same topic name, different layout: treat as foreign
        return ChannelData(channel=channel, schema_name=schema_name, key=key)

    # ----------------------------------------------------------------------------------------
    # overview

    def _by_key(self, key: str) -> ChannelData | None:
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
                elif data.key in ("raw_tx", "can"):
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
        return _time_range(list(self.topics.values()))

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

    def _telemetry_data(self) -> tuple[ChannelData, Scaling]:
        data = self._by_key("telemetry")
        if data is None:
            raise SessionFileError(self.path, "no /obc/telemetry topic in this session")
        if self.scaling is None:
            raise SessionFileError(
                self.path,
                f"{self.scaling_problem}: cannot convert telemetry"
                if self.scaling_problem
                else "no 'scaling' or 'obc_ident' metadata: cannot convert telemetry",
            )
        return data, self.scaling

    @cached_property
    def _telemetry_columns(self) -> TelemetryColumns:
        data, scaling = self._telemetry_data()
        return TelemetryColumns(data, scaling)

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
        standard, full = frame_rows(table)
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
                p.TelemetrySample._make([*(c[j] for c in columns[1:7]), columns[8][j]])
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
        decode = decoder_for(data)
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
        return _gaps(self.events(), self._telemetry_holes())

    def _telemetry_holes(self) -> list[Hole]:
        """(start, end, reason) of every jump of the telemetry tick other than one sample."""
        if self._by_key("telemetry") is None or self.scaling is None:
            return []
        tick, profile = self._ticks_and_profile
        ticks = unwrap_ticks(tick.astype(np.int64))
        return telemetry_holes(ticks, profile, 1_000_000_000 // self.scaling.tick_rate_hz)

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

    @cached_property
    def can_frames(self) -> CanFrames:
        """The CAN frames sent and received (``/link/can``; empty for a serial link)."""
        data = self._by_key("can")
        if data is None or data.items is None or not len(data.batch_messages):
            return CanFrames.empty()
        items = data.items
        length = items["length"].astype(np.int64)
        start = np.concatenate(([0], np.cumsum(length)[:-1])).astype(np.int64)
        return CanFrames(
            items["log_time_ns"],
            items["host_time_ns"],
            items["arbitration_id"].astype(np.int64),
            items["flags"].astype(np.int64),
            start,
            length,
            items["data"],
        )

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
        offsets, rows, hosts = rebuilt_frames(table)
        rebuilt, incomplete = rebuild_rx(reads, offset, stored, offsets, rows, hosts)
        self.raw_incomplete += incomplete
        return rebuilt

    @cached_property
    def _raw_tx(self) -> RawStream:
        stored, _, _ = self._raw_stored("raw_tx")
        sp = self.setpoints()
        if not len(sp):
            return stored
        setpoints = setpoint_frames(sp)
        return merge_tx(stored, setpoints, sp.seq)

    def __repr__(self) -> str:
        state = "truncated" if self.truncated else "damaged" if self.damaged else "complete"
        return (
            f"Session({str(self.path)!r}, {state}, {self.message_count} messages, "
            f"{self.duration_s:.1f} s)"
        )


def _gaps(events: list[Event], holes: list[Hole]) -> list[Gap]:
    """``Session.gaps`` from the events and the telemetry holes."""
    recorded = []
    for event in events:
        if event.kind == "gap":
            start = int(event.fields.get("start_log_time_ns", event.log_time_ns))
            end = int(event.fields.get("end_log_time_ns", start))
            recorded.append(Gap(start, end, event.text, "recorded"))
    found = []
    for start, end, reason in holes:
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


def read_session(path: str | os.PathLike[str]) -> Session:
    """Read a session file, complete or cut short (see :class:`Session`). Raises
    :class:`SessionFileError` for a file that is not MCAP, empty, unreadable or cut inside its
    header."""
    return Session(Path(path))


# --------------------------------------------------------------------------------------------
# bench info


def session_info(path: str | os.PathLike[str], *, from_summary: bool = True) -> dict[str, Any]:
    """What ``bench info`` prints, JSON-serialisable: file state (``complete``, ``truncated``,
    ``damage`` in words and each region skipped in ``damaged``), metadata, topics with counts
    and rates, duration, gaps and faults (times in s on the OBC clock).

    A complete file whose ``recording_tally`` record carries the writer's tally (``summary``), with
    counts that agree with MCAP's statistics, is read without decoding its telemetry, setpoints
    or raw bytes: every chunk is still decompressed and its CRC checked, but only those with
    events or faults are parsed. Any other file, or any with ``from_summary=False`` (what the
    tests compare the summary with), is read whole."""
    path = Path(path)
    wanted = (TOPICS["events"].topic, TOPICS["faults"].topic)
    session = Session(
        path,
        only_topics=wanted if from_summary else None,
        only_if=lambda metadata: recorded_tally(metadata) is not None,
    )
    tally = _whole_tally(session) if session.filtered else None
    if session.filtered and tally is None:
        session = Session(path)
    if session._by_key("telemetry") is not None:
        session._telemetry_data()  # raises if the telemetry cannot be converted
    telemetry: dict[str, Any] | None = None
    if tally is not None:
        topics = _tallied_topics(session, tally)
        holes = tally.telemetry.holes
        if session._by_key("telemetry") is not None:
            seen = tally.telemetry
            telemetry = _telemetry_info(
                seen.samples, seen.profiles, seen.first_tick, seen.last_tick
            )
    else:
        topics = session.topics
        holes = session._telemetry_holes()
        if session._by_key("telemetry") is not None:
            ticks, profile = session._ticks_and_profile  # not the whole table: no conversion
            first, last = (int(ticks[0]), int(ticks[-1])) if len(ticks) else (None, None)
            telemetry = _telemetry_info(len(ticks), np.unique(profile).tolist(), first, last)
    span = _time_range(topics.values())
    events = session.events()
    return {
        "path": str(session.path),
        "size_bytes": session.file_size,
        "complete": session.complete,
        "truncated": session.truncated,
        "damage": session.damage,
        "damaged": [region.as_dict() for region in session.damaged],
        "library": session.library,
        # the tally is what topics, telemetry and gaps say: not again, whole, as metadata
        "metadata": {k: v for k, v in session.metadata.items() if k != TALLY_RECORD},
        "start_s": None if span is None else span[0] / 1e9,
        "end_s": None if span is None else span[1] / 1e9,
        "duration_s": 0.0 if span is None else (span[1] - span[0]) / 1e9,
        "messages": sum(info.message_count for info in topics.values()),
        "topics": {name: _topic_entry(info) for name, info in sorted(topics.items())},
        "telemetry": telemetry,
        "gaps": [
            {
                "start_s": g.start_log_time_ns / 1e9,
                "end_s": g.end_log_time_ns / 1e9,
                "duration_s": g.duration_s,
                "reason": g.reason,
                "source": g.source,
            }
            for g in _gaps(events, holes)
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
        "events": len(events),
    }


def _whole_tally(session: Session) -> RecordedTally | None:
    """The writer's tally of a complete session, if it agrees with MCAP's statistics message
    for message (a file rewritten by another tool keeps the metadata but not the counts)."""
    tally = recorded_tally(session.metadata)
    statistics = session.statistics
    if tally is None or statistics is None or not session.complete:
        return None
    counts = statistics.channel_message_counts
    topics = {data.channel.topic: data for data in session._channels.values()}
    if set(tally.topics) - set(topics) or len(topics) != len(session._channels):
        return None  # a topic the file has no channel of, or two channels of one topic
    for topic, data in topics.items():
        tallied = tally.topics.get(topic)
        if counts.get(data.channel.id, 0) != (0 if tallied is None else tallied.messages):
            return None
        if data.key is None and counts.get(data.channel.id, 0):
            return None  # messages of a channel not ours: only a full read describes them
    return tally


def _tallied_topics(session: Session, tally: RecordedTally) -> dict[str, TopicInfo]:
    """``Session.topics`` from the writer's tally (a topic it has no entry for: no messages)."""
    out = {}
    for data in session._channels.values():
        topic = data.channel.topic
        seen = tally.topics.get(topic) or TopicTally()
        batch = data.key in BATCH_FIELDS
        out[topic] = TopicInfo(
            topic=topic,
            schema_name=data.schema_name,
            message_encoding=data.channel.message_encoding,
            message_count=seen.messages,
            first_log_time_ns=seen.first_log_time_ns,
            last_log_time_ns=seen.last_log_time_ns,
            item_count=seen.items if batch else seen.messages,
            byte_count=seen.bytes if batch else 0,
            first_item_log_time_ns=seen.first_item_log_time_ns if batch else None,
            last_item_log_time_ns=seen.last_item_log_time_ns if batch else None,
        )
    return out


def _time_range(topics: Collection[TopicInfo]) -> tuple[int, int] | None:
    """(first, last) log time over all messages, ns on the OBC clock; None if empty."""
    # a log time of 0 is a time (the OBC's first tick), not "no time"
    starts = [i.first_log_time_ns for i in topics if i.first_log_time_ns is not None]
    ends = [i.last_log_time_ns for i in topics if i.last_log_time_ns is not None]
    if not starts or not ends:
        return None
    return min(starts), max(ends)


def _topic_entry(info: TopicInfo) -> dict[str, Any]:
    entry: dict[str, Any] = {
        "schema": info.schema_name,
        "encoding": info.message_encoding,
        "messages": info.message_count,
        "items": info.item_count,
        "rate_hz": None if np.isnan(info.rate_hz) else round(info.rate_hz, 3),
    }
    if info.byte_count:
        entry["bytes"] = info.byte_count
    return entry


def _telemetry_info(
    samples: int, profiles: list[int], first_tick: int | None, last_tick: int | None
) -> dict[str, Any]:
    telemetry: dict[str, Any] = {
        "samples": samples,
        "profile": _PROFILE_NAMES.get(tuple(sorted(int(x) for x in profiles)), "mixed"),
    }
    if samples and first_tick is not None and last_tick is not None:
        telemetry["first_tick"] = first_tick
        telemetry["last_tick"] = last_tick
    return telemetry
