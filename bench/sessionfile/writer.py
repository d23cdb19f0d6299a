"""The crash-safe session recorder: :class:`Recorder` writes one session into an MCAP file.

Everything that crosses the link is recorded (``bench.sessionfile.format.TOPICS``): telemetry
(engineering units, from which the raw protocol fields come back exactly), the setpoints and
commands the bench sends, the OBC's replies, status and faults, link statistics, operator
events, the raw bytes of both directions (without what other records re-create:
:mod:`bench.sessionfile.encode`), and metadata records (session, OBC identity, scaling,
configuration). The recorder is the link's sink (``bench.link.Sink``).

Thread model: the ``write_*`` methods only put a tuple on a ``queue.SimpleQueue`` and return
(about a microsecond), so the link's reader thread never waits for the disk. One writer thread
groups what arrives into chunks by time: a chunk is closed, compressed (zstd level 19) and
handed to the OS (``file.flush``) once it is ``chunk_interval_s`` old (0.75 s by default), and
``os.fsync`` runs every ``fsync_interval_s``. A ``kill -9`` therefore loses at most the open
chunk, under a second; the file it leaves behind has no summary, and
:func:`bench.sessionfile.reader.read_session` reads it up to the damage while
:func:`bench.sessionfile.recover.recover_session` rewrites it into a complete, indexed file. A
normal exit, or an exception, closes the recorder, which writes the end metadata and the
summary (indexes): ``with Recorder(...) as rec: ...``.

Times: every message's ``log_time`` is on the OBC clock, in ns since the OBC booted
(``tick * 1e9 / tick_rate_hz``, i.e. ``tick * 500_000`` at 2 kHz; the u32 tick is unwrapped); for
what happens on the host the caller passes its estimate of the OBC time. ``publish_time`` is the
host's ``time.time_ns()`` at receive or send (the JSON payloads repeat it as ``host_time_ns``).
The batches keep the time of each of their items to 1 us (see ``RAW_BATCH_SCHEMA``).

Errors: a recorder that cannot write (disk full, file too large, permission, ...) raises
:class:`bench.errors.RecordingError` from the next ``write_*`` call and from ``close()``; nothing
is dropped silently.
"""

from __future__ import annotations

import atexit
import contextlib
import json
import os
import queue
import threading
import time
import weakref
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import IO, Any, Final, Literal

import numpy as np
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, IndexType

import protocol as p
from bench.errors import RecordingError
from bench.sessionfile.encode import (
    Batch,
    DecodedFrame,
    ReadSplit,
    can_batches,
    json_bytes,
    raw_batches,
    reply_payload,
    setpoint_batches,
    split_read,
    status_payload,
    telemetry_messages,
)
from bench.sessionfile.format import (
    BATCH_FIELDS,
    CAN_FLAG_ERROR,
    CAN_FLAG_EXTENDED,
    CAN_FLAG_FD,
    CAN_FLAG_REMOTE,
    CAN_FLAG_RX,
    FORMAT_NAME,
    FORMAT_VERSION,
    MAX_RAW_ITEM,
    NO_STREAM_OFFSET,
    TELEMETRY_UNITS,
    TOPICS,
    check_scaling,
)
from bench.sessionfile.mcapwriter import SessionWriter, close_chunk
from bench.sessionfile.metadata import (
    ident_metadata,
    metadata_strings,
    scaling_from_metadata,
    scaling_metadata,
)
from bench.sessionfile.summary import TALLY_RECORD, SessionTally, TopicTally
from bench.telemetry import Scaling

__all__ = ["CHUNK_INTERVAL_S", "Recorder", "close_chunk"]


# recorders not yet closed, finished at interpreter exit (the writer thread is a daemon)
_OPEN: weakref.WeakSet[Recorder] = weakref.WeakSet()


@atexit.register
def _close_open_recorders() -> None:
    for recorder in list(_OPEN):
        with contextlib.suppress(Exception):
            recorder.close()


_BATCH_KEYS: Final = tuple(BATCH_FIELDS)  # the topics of batch messages

# queue item kinds
_TEL, _SP, _RAW, _JSON, _END_META, _STOP, _CAN = range(7)
# chunk age at which it is written: what a kill -9 loses, plus the writer's poll (50 ms) and the
# time to compress and write it
CHUNK_INTERVAL_S: Final = 0.75
_DIRECTIONS: Final = {"rx": 0, "tx": 1}
_U32: Final = 1 << 32


class Recorder:
    """Records one bench session into an MCAP file; a context manager.

    ``metadata`` maps record names to string maps (values that are not strings are converted by
    :func:`metadata_strings`), typically ``session`` (software version, command line or campaign,
    operator note, emulated or hardware, start time), ``obc_ident`` and ``config_start``. The
    recorder adds ``recording`` (format, start time, chunk interval) and ``scaling``; ``ident``
    adds ``obc_ident`` (see :func:`ident_metadata`). These are written before the first chunk, so
    a crash-truncated file keeps them. :meth:`set_end_metadata` adds records written on close
    (``config_end``, counters, ...).

    Telemetry is converted to engineering units with ``scaling``, else
    ``Scaling.from_ident(ident)``, else the ``scaling`` or ``obc_ident`` record of ``metadata``;
    a scaling under which float32 could not carry the raw values exactly is refused
    (:func:`check_scaling`, ValueError).

    ``chunk_interval_s``: a chunk is closed and handed to the OS when it is this old (s); bounds
    the data a crash can lose (longer chunks compress better; ``CHUNK_INTERVAL_S`` keeps a
    ``kill -9`` under 1 s of loss). ``fsync_interval_s``: ``os.fsync`` period (s; None: never), for
    power loss. ``max_backlog``: messages waiting for the writer beyond which the disk is
    considered stalled (:class:`RecordingError`). An existing file is refused unless
    ``overwrite``.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        metadata: Mapping[str, Mapping[str, Any]] | None = None,
        *,
        scaling: Scaling | None = None,
        ident: p.Ident | None = None,
        chunk_interval_s: float = CHUNK_INTERVAL_S,
        fsync_interval_s: float | None = 5.0,
        max_backlog: int = 500_000,
        overwrite: bool = False,
    ) -> None:
        if not chunk_interval_s > 0:
            raise ValueError(f"chunk_interval_s must be > 0, not {chunk_interval_s}")
        self.path = Path(path)
        metadata = dict(metadata or {})
        records = {name: metadata_strings(values) for name, values in metadata.items()}
        if scaling is None and ident is not None:
            scaling = Scaling.from_ident(ident)
        if scaling is None:
            scaling = scaling_from_metadata(records)
        if scaling is None:
            raise ValueError(
                "the recorder needs the telemetry scaling: pass scaling=, ident=, or a 'scaling' "
                "or 'obc_ident' metadata record"
            )
        check_scaling(scaling)
        self.scaling = scaling
        if ident is not None:
            records.setdefault("obc_ident", ident_metadata(ident))
        records["scaling"] = scaling_metadata(scaling)
        self.start_host_time_ns = time.time_ns()
        records["recording"] = metadata_strings(
            {
                "format": FORMAT_NAME,
                "format_version": FORMAT_VERSION,
                "software_version": _software_version(),
                "start_host_time_ns": self.start_host_time_ns,
                "chunk_interval_s": chunk_interval_s,
            }
        )
        self._chunk_interval_s = float(chunk_interval_s)
        self._fsync_interval_s = fsync_interval_s
        self._max_backlog = max_backlog
        self._ns_per_tick = 1_000_000_000 // scaling.tick_rate_hz
        if self._ns_per_tick * scaling.tick_rate_hz != 1_000_000_000:
            raise ValueError(f"tick rate {scaling.tick_rate_hz} Hz is not a whole number of ns")

        self._queue: queue.SimpleQueue[tuple[Any, ...]] = queue.SimpleQueue()
        self._failure: BaseException | None = None
        self._closed = False
        self._close_lock = threading.Lock()
        # what has been written, by topic key (read by other threads: messages_written)
        self._tally = SessionTally({key: TopicTally() for key in TOPICS})
        self._end_metadata: dict[str, dict[str, str]] = {}

        # writer-thread state
        self._last_tick: int | None = None  # unwrapped
        self._pending_tel: list[tuple[Any, int, int, int]] = []
        self._pending_sp: list[tuple[int, int, int, int, int]] = []
        # tx: (bytes, log, host); rx: (residue, log, host, stream offset, length)
        self._pending_raw: tuple[list[tuple[Any, ...]], ...] = ([], [])
        self._pending_can: list[tuple[int, int, int, int, bytes]] = []
        self._rx_end = 0  # stream offset after the latest read (caller's thread)
        self._tel_end = 0  # stream offset after the latest re-created telemetry frame (same)
        self._pending_json: list[tuple[int, str, int, int, bytes, int]] = []
        self._chunk_started: float | None = None  # host monotonic time of its first message
        self._chunk_first_tick: int | None = None  # u32 tick of its first telemetry frame
        self._chunk_due = False
        self._chunk_ticks = max(1, round(chunk_interval_s * scaling.tick_rate_hz))

        try:
            self._file: IO[bytes] = open(self.path, "wb" if overwrite else "xb")
        except OSError as error:
            raise RecordingError.wrap(
                f"cannot create session file {self.path}: {error.strerror or error}", error
            ) from error
        try:
            self._writer = SessionWriter(
                self._file,
                chunk_size=64 * 1024 * 1024,  # chunks are closed by time, not size
                compression=CompressionType.ZSTD,
                index_types=IndexType.ALL,
            )
            self._writer.start(profile="", library=f"afc-bench recorder; {LIBRARY_IDENTIFIER}")
            for name, values in records.items():
                self._writer.add_metadata(name, values)
            self._channels = self._register_channels()
            self._file.flush()
            os.fsync(self._file.fileno())
        except OSError as error:
            self._file.close()
            raise RecordingError.wrap(
                f"cannot write session file {self.path}: {error}", error
            ) from error
        self._last_fsync = time.monotonic()
        self._thread = threading.Thread(
            target=self._run, name=f"recorder {self.path.name}", daemon=True
        )
        self._thread.start()
        _OPEN.add(self)

    def _register_channels(self) -> dict[str, int]:
        schema_ids: dict[str, int] = {}
        channels: dict[str, int] = {}
        for key, topic in TOPICS.items():
            if topic.schema_name not in schema_ids:
                schema_ids[topic.schema_name] = self._writer.register_schema(
                    topic.schema_name, topic.schema_encoding, topic.schema
                )
            meta = {"units": json.dumps(TELEMETRY_UNITS)} if key == "telemetry" else {}
            channels[key] = self._writer.register_channel(
                topic.topic, topic.message_encoding, schema_ids[topic.schema_name], meta
            )
        return channels

    # ----------------------------------------------------------------------------------------
    # context manager

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        try:
            self.close()
        except RecordingError:
            if not isinstance(exc, RecordingError):
                raise

    # ----------------------------------------------------------------------------------------
    # public write API (never blocks on the disk)

    def _put(self, item: tuple[Any, ...]) -> None:
        if self._failure is not None or self._closed:
            self._raise_state()
        if self._queue.qsize() > self._max_backlog:
            self._fail(
                RecordingError(
                    f"writer stalled: more than {self._max_backlog} messages waiting for the disk"
                )
            )
            self._raise_state()
        self._queue.put(item)

    def write_telemetry(
        self, msg: p.Telemetry | p.TelemetryFull, host_time_ns: int, *, seq: int = 0
    ) -> None:
        """A TELEMETRY or TELEMETRY_FULL frame; ``host_time_ns`` is its receive time
        (``time.time_ns()``), ``seq`` its frame sequence number. The log time is its tick. Its
        bytes are not placed in the received stream: a frame read from the port goes to
        :meth:`write_rx` with its read instead."""
        if not isinstance(msg, p.Telemetry | p.TelemetryFull):
            raise TypeError(f"write_telemetry takes Telemetry or TelemetryFull, not {msg!r}")
        self._put((_TEL, ((msg, host_time_ns, seq, NO_STREAM_OFFSET),)))

    def write_rx(
        self,
        data: bytes | bytearray | memoryview,
        log_time_ns: int,
        host_time_ns: int,
        *,
        stream_offset: int,
        frames: Sequence[DecodedFrame] = (),
    ) -> None:
        """One read of the port (its bytes at ``stream_offset`` in the received stream, at
        estimated OBC time ``log_time_ns`` and host time ``host_time_ns``) with the frames
        decoded from it, as ``protocol.StreamDecoder.feed_frames_at`` gives them (those that
        end in it). Records the read and, received at ``host_time_ns``, every TELEMETRY and
        TELEMETRY_FULL frame among ``frames``; the bytes of those the file re-creates are left
        out of the stored read (:func:`bench.sessionfile.encode.split_read`; the file keeps
        the read's host time in their records only)."""
        _check_times(log_time_ns, host_time_ns)
        if stream_offset < self._rx_end:
            raise ValueError(
                f"read at stream offset {stream_offset} before the end of the previous one "
                f"({self._rx_end})"
            )
        data = bytes(data)
        if len(data) > MAX_RAW_ITEM:  # stored as several items: whole, nothing re-created
            split = ReadSplit(stream_offset, len(data), data, [])
        else:
            split = split_read(data, stream_offset, frames)
        telemetry = []
        tel_end = self._tel_end
        rebuilt = iter(split.rebuilt)
        next_rebuilt = next(rebuilt, None)
        for seq, _msg_type, msg, offset, _length in frames:
            if not isinstance(msg, p.Telemetry | p.TelemetryFull):
                continue
            skip = NO_STREAM_OFFSET
            if next_rebuilt is not None and next_rebuilt[2] == offset:
                if offset < tel_end:
                    raise ValueError(
                        f"telemetry frame at stream offset {offset}, before the end of the "
                        f"previous one ({tel_end})"
                    )
                skip = offset - tel_end
                tel_end = offset + p.FRAME_OVERHEAD + msg.LAYOUT.size
                next_rebuilt = next(rebuilt, None)
            telemetry.append((msg, host_time_ns, seq, skip))
        self._tel_end = tel_end
        self._rx_end = stream_offset + split.length
        self._put_read(split.residue, log_time_ns, host_time_ns, stream_offset, split.length)
        if telemetry:
            self._put((_TEL, tuple(telemetry)))

    def write_setpoint(
        self, setpoint: p.Setpoint, seq: int, log_time_ns: int, host_time_ns: int
    ) -> None:
        """A SETPOINT sent with frame sequence ``seq``, at estimated OBC time ``log_time_ns``
        and host time ``host_time_ns`` (both ns; the file keeps them to 1 us)."""
        _check_times(log_time_ns, host_time_ns)
        self._put((_SP, setpoint.apply_tick, setpoint.ref_mdeg, seq, log_time_ns, host_time_ns))

    def write_raw(
        self,
        direction: Literal["rx", "tx"],
        data: bytes | bytearray | memoryview,
        log_time_ns: int,
        host_time_ns: int,
    ) -> None:
        """Bytes exactly as read from (``"rx"``) or written to (``"tx"``) the port, one call per
        read or write, at estimated OBC time ``log_time_ns`` and host time ``host_time_ns``
        (ns; the file keeps them to 1 us), stored whole: a read comes right after the previous
        one in the stream (:meth:`write_rx` records a read with its frames). More than 65535
        bytes become several items with the same times. Do not pass SETPOINT frames:
        :meth:`write_setpoint` records them."""
        index = _DIRECTIONS.get(direction)
        if index is None:
            raise ValueError(f"direction must be 'rx' or 'tx', not {direction!r}")
        _check_times(log_time_ns, host_time_ns)
        data = bytes(data)
        if index == 1:
            for start in range(0, max(len(data), 1), MAX_RAW_ITEM):  # lengths are uint16
                item = (_RAW, index, data[start : start + MAX_RAW_ITEM], log_time_ns, host_time_ns)
                self._put(item)
            return
        offset = self._rx_end
        self._rx_end = offset + len(data)
        self._put_read(data, log_time_ns, host_time_ns, offset, len(data))

    def write_can(self, frames: Sequence[tuple[bool, Any]], log_time_ns: int) -> None:
        """CAN frames sent and received, ``(received, message)`` with ``message`` a
        ``can.Message`` (or anything with its attributes: timestamp in host seconds,
        arbitration_id, data, is_extended_id, is_remote_frame, is_error_frame, is_fd).
        ``log_time_ns``: the estimated OBC time when the last of them was taken; each frame's
        log time is that less how much earlier its timestamp is."""
        if not frames:
            return
        host_now_ns = max(int(message.timestamp * 1e9) for _rx, message in frames)
        _check_times(log_time_ns, host_now_ns)
        rows = []
        for received, message in frames:
            flags = (
                (CAN_FLAG_RX if received else 0)
                | (CAN_FLAG_EXTENDED if message.is_extended_id else 0)
                | (CAN_FLAG_REMOTE if message.is_remote_frame else 0)
                | (CAN_FLAG_ERROR if message.is_error_frame else 0)
                | (CAN_FLAG_FD if message.is_fd else 0)
            )
            host_ns = int(message.timestamp * 1e9)
            log_ns = max(0, log_time_ns - (host_now_ns - host_ns))
            rows.append((log_ns, host_ns, int(message.arbitration_id), flags, bytes(message.data)))
        self._put((_CAN, rows))

    def _put_read(
        self, residue: bytes, log_time_ns: int, host_time_ns: int, offset: int, length: int
    ) -> None:
        if length > MAX_RAW_ITEM:  # only a whole read: stored as items of at most 65535 bytes
            for start in range(0, length, MAX_RAW_ITEM):
                piece = residue[start : start + MAX_RAW_ITEM]
                self._put((_RAW, 0, piece, log_time_ns, host_time_ns, offset + start, len(piece)))
        else:
            self._put((_RAW, 0, residue, log_time_ns, host_time_ns, offset, length))

    def write_command(
        self,
        name: str,
        fields: Mapping[str, Any],
        seq: int,
        log_time_ns: int,
        host_time_ns: int,
    ) -> None:
        """A command sent to the OBC (``name`` like ``"ARM"``, ``fields`` its JSON-able fields)
        with frame sequence ``seq``."""
        payload = {"name": name, "seq": seq, "host_time_ns": host_time_ns, "fields": dict(fields)}
        self._put_json("commands", payload, log_time_ns, None, host_time_ns, seq)

    def write_reply(
        self,
        msg: p.Ack | p.Nak | p.ConfigReport | p.Ident,
        log_time_ns: int,
        host_time_ns: int,
        *,
        seq: int = 0,
    ) -> None:
        """An ACK, NAK, CONFIG_REPORT or IDENT received at host time ``host_time_ns``; these
        carry no tick, so the caller passes the estimated OBC time ``log_time_ns``. Any other
        protocol message goes to ``/obc/replies`` with its type name."""
        key, payload = reply_payload(msg)
        payload["seq"] = seq
        payload["host_time_ns"] = host_time_ns
        self._put_json(key, payload, log_time_ns, None, host_time_ns, seq)

    def write_status(
        self, msg: p.Status | p.Fault | p.LinkCounters, host_time_ns: int, *, seq: int = 0
    ) -> None:
        """A STATUS, FAULT or LINK_COUNTERS received at ``host_time_ns``; the log time is its
        tick."""
        key, payload = status_payload(msg)
        payload["seq"] = seq
        payload["host_time_ns"] = host_time_ns
        self._put_json(key, payload, None, msg.tick, host_time_ns, seq)

    def write_health(self, stats: Mapping[str, Any], log_time_ns: int, host_time_ns: int) -> None:
        """Host-side link statistics (decoder counters, latency, ...), typically at 1 Hz."""
        payload = {**stats, "host_time_ns": host_time_ns}
        self._put_json("health", payload, log_time_ns, None, host_time_ns, 0)

    def write_event(
        self, kind: str, text: str, log_time_ns: int, host_time_ns: int, **fields: Any
    ) -> None:
        """An operator or bench event (``kind`` like ``"note"``, ``"campaign_step"``)."""
        reserved = {"kind", "text", "host_time_ns"} & fields.keys()
        if reserved:
            raise ValueError(f"event fields may not be named {sorted(reserved)}")
        payload = {"kind": kind, "text": text, "host_time_ns": host_time_ns, **fields}
        self._put_json("events", payload, log_time_ns, None, host_time_ns, 0)

    def mark_gap(
        self,
        start_log_time_ns: int,
        end_log_time_ns: int,
        reason: str,
        host_time_ns: int | None = None,
    ) -> None:
        """A link gap from ``start_log_time_ns`` to ``end_log_time_ns`` (OBC clock, ns): an
        event of kind ``"gap"`` logged at the gap's start."""
        if end_log_time_ns < start_log_time_ns:
            raise ValueError(f"gap ends ({end_log_time_ns}) before it starts ({start_log_time_ns})")
        self.write_event(
            "gap",
            reason,
            start_log_time_ns,
            time.time_ns() if host_time_ns is None else host_time_ns,
            start_log_time_ns=start_log_time_ns,
            end_log_time_ns=end_log_time_ns,
            duration_s=(end_log_time_ns - start_log_time_ns) / 1e9,
        )

    def set_end_metadata(self, name: str, data: Mapping[str, Any]) -> None:
        """A metadata record written when the recorder closes (``config_end``, counters, ...);
        a later call with the same name replaces it."""
        self._put((_END_META, name, metadata_strings(data)))

    def _put_json(
        self,
        key: str,
        payload: Mapping[str, Any],
        log_time_ns: int | None,
        tick: int | None,
        host_time_ns: int,
        seq: int,
    ) -> None:
        if log_time_ns is not None:
            _check_times(log_time_ns, host_time_ns)
        data = json_bytes(payload)
        self._put((_JSON, self._channels[key], key, log_time_ns, tick, host_time_ns, data, seq))

    # ----------------------------------------------------------------------------------------
    # state

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def backlog(self) -> int:
        """Messages waiting for the writer thread (approximate)."""
        return self._queue.qsize()

    @property
    def messages_written(self) -> dict[str, int]:
        """MCAP messages written so far per topic key (batches count once)."""
        return {key: topic.messages for key, topic in self._tally.topics.items()}

    @property
    def items_written(self) -> dict[str, int]:
        """Setpoints and raw reads/writes written so far (the elements of the batches)."""
        topics = self._tally.topics
        return {key: topics[key].items for key in _BATCH_KEYS}

    def _fail(self, error: BaseException) -> None:
        if self._failure is None:
            self._failure = error

    def _raise_state(self) -> None:
        failure = self._failure
        if failure is not None:
            raise RecordingError.wrap(
                f"recording to {self.path} failed: {_reason(failure)}", failure
            ) from failure
        raise RecordingError(f"recording to {self.path} is closed")

    def close(self) -> None:
        """Write what is pending, the end metadata and the summary; idempotent. Raises
        :class:`RecordingError` if the file could not be completed."""
        with self._close_lock:
            if self._closed:
                return
            self._closed = True
            _OPEN.discard(self)
            self._queue.put((_STOP,))
            self._thread.join()
            failure = self._failure
            if failure is not None:
                with contextlib.suppress(OSError):
                    self._file.close()
                raise RecordingError.wrap(
                    f"recording to {self.path} is incomplete (read it with read_session or "
                    f"recover_session, bench.sessionfile): {_reason(failure)}",
                    failure,
                ) from failure

    finish = close

    # ----------------------------------------------------------------------------------------
    # writer thread

    def _run(self) -> None:
        poll_s = min(0.05, self._chunk_interval_s / 5)
        get = self._queue.get
        handle = self._handle
        try:
            while True:
                try:
                    item = get(timeout=poll_s)
                except queue.Empty:
                    item = None
                if item is not None:
                    if item[0] == _STOP:
                        break
                    handle(item)
                started = self._chunk_started
                if started is not None and (
                    self._chunk_due or time.monotonic() - started >= self._chunk_interval_s
                ):
                    self._write_chunk()
            self._finish()
        except BaseException as error:  # reported by the next write call and by close()
            self._fail(error)

    def _handle(self, item: tuple[Any, ...]) -> None:
        kind = item[0]
        if self._chunk_started is None and kind != _END_META:
            self._chunk_started = time.monotonic()
        if kind == _TEL:
            self._pending_tel.extend(item[1])
            tick = item[1][-1][0].tick
            first = self._chunk_first_tick
            if first is None:
                self._chunk_first_tick = tick
            elif (tick - first) & 0xFFFFFFFF >= self._chunk_ticks:
                self._chunk_due = True
        elif kind == _SP:
            self._pending_sp.append(item[1:])
        elif kind == _RAW:
            self._pending_raw[item[1]].append(item[2:])
        elif kind == _CAN:
            self._pending_can.extend(item[1])
        elif kind == _JSON:
            _, channel, key, log_time_ns, tick, host, data, seq = item
            if log_time_ns is None:
                log_time_ns = self._unwrap(tick) * self._ns_per_tick
            self._pending_json.append((channel, key, log_time_ns, host, data, seq))
        elif kind == _END_META:
            self._end_metadata[item[1]] = item[2]

    def _unwrap(self, tick: int) -> int:
        """The session-long tick of a u32 tick: the one nearest the last seen."""
        last = self._last_tick
        if last is None:
            value = tick
        else:
            value = (last & ~(_U32 - 1)) | tick
            if value < last - (_U32 >> 1):
                value += _U32
            elif value > last + (_U32 >> 1) and value >= _U32:
                value -= _U32
        if last is None or value > last:
            self._last_tick = value
        return value

    def _write_chunk(self) -> None:
        writer = self._writer
        tally = self._tally
        if self._pending_tel:
            channel = self._channels["telemetry"]
            pending = [
                (msg._replace(tick=self._unwrap(msg.tick)), *rest)
                for msg, *rest in self._pending_tel
            ]
            rows = telemetry_messages(pending, self.scaling, self._ns_per_tick)
            add = writer.add_message
            for log_time, data, host, seq in zip(
                rows.log_times, rows.payloads, rows.hosts, rows.seqs, strict=True
            ):
                add(channel, log_time, data, host, seq)
            tally.topics["telemetry"].add_messages(rows.log_times)
            tally.telemetry.add(rows.ticks, rows.profile, self._ns_per_tick)
            self._pending_tel = []
        batches: list[tuple[str, Iterator[Batch], int]] = []
        if self._pending_sp:
            batches.append(("setpoints", setpoint_batches(self._pending_sp), 0))
            self._pending_sp = []
        rx, tx = self._pending_raw
        if rx:
            batches.append(("raw_rx", raw_batches(rx, rx=True), sum(s[4] for s in rx)))
        if tx:
            batches.append(("raw_tx", raw_batches(tx, rx=False), sum(len(s[0]) for s in tx)))
        if self._pending_can:
            frames = self._pending_can
            batches.append(("can", can_batches(frames), sum(len(f[4]) for f in frames)))
            self._pending_can = []
        for key, messages, byte_count in batches:
            channel, topic = self._channels[key], tally.topics[key]
            log_times, item_times = [], []
            for log_time, host, data, items in messages:
                writer.add_message(channel, log_time, data, host)
                log_times.append(log_time)
                item_times.append(items)
            topic.add_messages(log_times)
            topic.add_items(np.concatenate(item_times), byte_count)
        rx.clear()
        tx.clear()
        json_times: dict[str, list[int]] = {}
        for channel, key, log_time, host, data, seq in self._pending_json:
            writer.add_message(channel, log_time, data, host, seq & 0xFFFFFFFF)
            json_times.setdefault(key, []).append(log_time)
        for key, times in json_times.items():
            tally.topics[key].add_messages(times)
        self._pending_json = []
        close_chunk(writer)
        self._chunk_started = None
        self._chunk_first_tick = None
        self._chunk_due = False
        now = time.monotonic()
        if self._fsync_interval_s is not None and now - self._last_fsync >= self._fsync_interval_s:
            os.fsync(self._file.fileno())
            self._last_fsync = now

    def _finish(self) -> None:
        self._write_chunk()
        end_ns = time.time_ns()
        for name, values in self._end_metadata.items():
            self._writer.add_metadata(name, values)
        self._writer.add_metadata(
            "recording_end",
            metadata_strings(
                {
                    "end_host_time_ns": end_ns,
                    "duration_host_s": (end_ns - self.start_host_time_ns) / 1e9,
                    "messages": self.messages_written,
                    "items": self.items_written,
                    "complete": True,
                }
            ),
        )
        tally = self._tally.metadata({key: t.topic for key, t in TOPICS.items()})
        self._writer.add_metadata(TALLY_RECORD, metadata_strings(tally))
        self._writer.finish()
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()


def _reason(error: BaseException) -> str:
    """The text of an error without a repeated ``[Errno n]`` prefix."""
    strerror = getattr(error, "strerror", None)
    return str(strerror) if strerror else str(error) or type(error).__name__


def _check_times(log_time_ns: int, host_time_ns: int) -> None:
    if log_time_ns < 0 or host_time_ns < 0:
        raise ValueError(f"times must be >= 0 ns (log {log_time_ns}, host {host_time_ns})")


def _software_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("afc-bench")
    except PackageNotFoundError:
        return "0+unknown"
