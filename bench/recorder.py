"""Crash-safe MCAP session recorder.

Everything that crosses the link is recorded into one MCAP file that Foxglove opens and plots:
telemetry (engineering units, from which the raw protocol fields come back exactly), the
setpoints and commands the bench sends, the OBC's replies, status and faults, link statistics,
operator events, the raw bytes of both directions, and metadata records (session, OBC identity,
scaling, configuration).

Thread model: the ``write_*`` methods only put a tuple on a ``queue.SimpleQueue`` and return
(about a microsecond), so the link's reader thread never waits for the disk. One writer thread
groups what arrives into chunks by time: a chunk is closed, compressed (zstd) and handed to the OS
(``file.flush``) once it is ``chunk_interval_s`` old (0.75 s by default), and ``os.fsync`` runs
every ``fsync_interval_s``. A ``kill -9`` therefore loses at most the open chunk, under a second;
the file it leaves behind has no summary, and :func:`bench.session.read_session` reads it up to the
damage while :func:`bench.session.recover_session` rewrites it into a complete, indexed file.
A normal exit, or an exception, closes the recorder, which writes the end metadata and the
summary (indexes): ``with Recorder(...) as rec: ...``.

Times: every message's ``log_time`` is on the OBC clock, in ns since the OBC booted
(``tick * 1e9 / tick_rate_hz``, i.e. ``tick * 500_000`` at 2 kHz; the u32 tick is unwrapped); for
what happens on the host the caller passes its estimate of the OBC time. ``publish_time`` is the
host's ``time.time_ns()`` at receive or send (the JSON payloads repeat it as ``host_time_ns``).
The batches keep the time of each of their items to 1 us (see ``RAW_BATCH_SCHEMA``).

Topics and encodings (``TOPICS``): the high-rate topics are CDR with ``ros2msg`` schemas (compact,
and Foxglove decodes them natively); the low-rate ones are JSON with JSON schemas.

- ``/obc/telemetry`` (``afc_bench/msg/Telemetry``, CDR): one message per control-loop sample, i.e.
  per TELEMETRY frame (500 Hz) or four per TELEMETRY_FULL frame (2 kHz), carrying the engineering
  values (deg, N m, V, A, from :class:`bench.telemetry.Scaling`) that Foxglove plots. Nothing is
  stored twice: the tick is the log time, the frame's sequence number the MCAP sequence, the host
  receive time the publish time, and the raw fields are the floats scaled back (exact: see
  :func:`telemetry_raw_fields`); only ``encoder_count`` is kept as it is.
- ``/bench/setpoints`` (``afc_bench/msg/SetpointBatch``, CDR), ``/link/raw_rx``
  (``afc_bench/msg/RawRxBytes``) and ``/link/raw_tx`` (``afc_bench/msg/RawBytes``, CDR):
  batched, one message per chunk and topic, with one array element per setpoint or per
  read/write (each with its own OBC and host time). MCAP stores a 16-byte uncompressed index
  entry per message, which Foxglove requires, so a message per setpoint or per serial read would
  cost more than the data itself.
- The raw bytes (format 3) are not stored twice either: ``/link/raw_tx`` has every frame written
  but the SETPOINT frames, which are re-encoded from ``/bench/setpoints``; each read in
  ``/link/raw_rx`` keeps only its residue, without the TELEMETRY/TELEMETRY_FULL frames that are
  re-encoded from ``/obc/telemetry`` (``stream_skip`` places them in the stream; the link's
  :func:`bench.link.split_read` does the split). :meth:`bench.session.Session.raw` gives both
  streams back byte-exactly, read by read and write by write.
- JSON: ``/bench/commands``, ``/obc/replies`` (ACK, NAK), ``/obc/config`` (CONFIG_REPORT),
  ``/obc/ident``, ``/obc/status``, ``/obc/faults``, ``/obc/link_counters``, ``/link/health``,
  ``/bench/events`` (operator notes, link gaps, ...).

Errors: a recorder that cannot write (disk full, file too large, permission, ...) raises
:class:`RecordingError` from the next ``write_*`` call and from ``close()``; nothing is dropped
silently.
"""

from __future__ import annotations

import atexit
import contextlib
import itertools
import json
import os
import queue
import struct
import threading
import time
import weakref
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Final, Literal

import numpy as np
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, IndexType, Writer

import protocol as p
from bench.errors import BenchError
from bench.telemetry import Scaling, TelemetryArrays, raw_rows

__all__ = [
    "CHUNK_INTERVAL_S",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "NO_STREAM_OFFSET",
    "RAW_BATCH_SCHEMA",
    "RAW_RX_BATCH_SCHEMA",
    "SETPOINT_BATCH_SCHEMA",
    "TELEMETRY_DTYPE",
    "TELEMETRY_MESSAGE_DTYPE",
    "TELEMETRY_MESSAGE_SIZE",
    "TELEMETRY_SCHEMA",
    "TELEMETRY_UNITS",
    "TOPICS",
    "Recorder",
    "RecordingError",
    "Topic",
    "check_scaling",
    "config_metadata",
    "decode_raw_batch",
    "decode_raw_rx_batch",
    "decode_setpoint_batch",
    "ident_metadata",
    "metadata_strings",
    "scaling_from_metadata",
    "scaling_metadata",
    "telemetry_raw_fields",
]

FORMAT_NAME: Final = "afc-bench-session"
# 2: telemetry without duplicated fields (raw fields scaled back from the floats), batch times as
# 1 us deltas. 3: the raw link bytes without what other records re-create exactly (telemetry
# frames in /link/raw_rx, SETPOINT frames in /link/raw_tx; see ``Session.raw``). Nothing has
# shipped with 1 or 2, so readers know only 3.
FORMAT_VERSION: Final = "4"

# --------------------------------------------------------------------------------------------
# Topics


@dataclass(frozen=True)
class Topic:
    """One recorded channel: its topic name, message encoding and schema."""

    key: str  # short name used by the API and the exporters (``"telemetry"``)
    topic: str
    message_encoding: str  # "cdr" or "json"
    schema_name: str
    schema_encoding: str  # "ros2msg" or "jsonschema"
    schema: bytes


CDR_HEADER: Final = b"\x00\x01\x00\x00"  # encapsulation: plain CDR, little-endian

TELEMETRY_SCHEMA: Final = """\
# One OBC control-loop sample: a TELEMETRY frame (500 Hz), or one of the four samples of a
# TELEMETRY_FULL frame (2 kHz), in engineering units. The MCAP log time is the sample's OBC tick
# (tick * 1e9 / tick_rate_hz ns), the publish time the host receive time of the frame (ns since
# the Unix epoch), the MCAP sequence the frame's sequence number. The raw protocol fields are
# these values scaled back and rounded: ref_mdeg = ref_deg * 1000, pot_raw = pot_deg /
# pot_deg_per_lsb, load_raw = load_nm / load_nm_per_lsb (the session's scaling metadata);
# float32 carries every int16 exactly. The controller output and the current are kept in
# the protocol's integer units (a float of mV / 1000 has an incompressible mantissa).
uint8 state           # ObcState: 0 disarmed, 1 armed, 2 e-stop, 3 fault
uint8 flags           # TelemetryFlag bits
uint8 profile         # 0 standard (TELEMETRY), 1 full-rate (TELEMETRY_FULL)
uint8 sample_index    # 0..3 within a full-rate frame (3 is the frame's tick); 0 when standard
int32 encoder_count   # motor encoder, counts (motor deg = encoder_count * 360 / counts_per_rev)
uint64 stream_skip    # where the frame is in the received byte stream: its offset minus the
                      # end of the previous frame with a stream_skip (of the first: its offset;
                      # usually 0). The frame, re-encoded from this message, is left out of
                      # /link/raw_rx; 18446744073709551615 when it is not (no stream_skip)
float32 encoder_fin_deg  # fin angle from the encoder through the gear model, deg, for
                      # display: rounded to 1/4096 deg (the encoder resolves 1/1124 deg);
                      # encoder_count is exact
float32 pot_deg       # fin angle from the potentiometer, deg
float32 load_nm       # torsion-bar torque, N m
float32 ref_deg       # reference actually applied, deg
int16 u_mv            # controller output, mV
int16 current_ma      # commanded driver current, mA
"""

# The CDR body of a telemetry message (after the 4-byte encapsulation header): every field is
# naturally aligned, so the layout is the packed struct below, 36 bytes. The bytes that change
# from one sample to the next are kept together, after the ones that rarely do.
TELEMETRY_DTYPE: Final = np.dtype(
    [
        ("state", "u1"),
        ("flags", "u1"),
        ("profile", "u1"),
        ("sample_index", "u1"),
        ("encoder_count", "<i4"),
        ("stream_skip", "<u8"),  # at body offset 8: CDR aligns a u64 to 8
        ("encoder_fin_deg", "<f4"),
        ("pot_deg", "<f4"),
        ("load_nm", "<f4"),
        ("ref_deg", "<f4"),
        ("u_mv", "<i2"),
        ("current_ma", "<i2"),
    ]
)
ENCODER_FIN_DEG_GRID: Final = 4096.0  # encoder_fin_deg is stored as a multiple of 1/4096 deg
# TELEMETRY_DTYPE's stream_skip of a frame whose bytes are kept in /link/raw_rx
NO_STREAM_OFFSET: Final = (1 << 64) - 1
# A whole telemetry message: the encapsulation header, then the body.
TELEMETRY_MESSAGE_DTYPE: Final = np.dtype([("cdr_header", "<u4"), *TELEMETRY_DTYPE.descr])
TELEMETRY_MESSAGE_SIZE: Final = TELEMETRY_MESSAGE_DTYPE.itemsize  # 40 bytes
_CDR_HEADER_U32: Final = int.from_bytes(CDR_HEADER, "little")

TELEMETRY_UNITS: Final[dict[str, str]] = {
    "state": "",
    "flags": "",
    "profile": "",
    "sample_index": "",
    "encoder_count": "count",
    "encoder_fin_deg": "deg",
    "pot_deg": "deg",
    "load_nm": "N m",
    "ref_deg": "deg",
    "u_mv": "mV",
    "current_ma": "mA",
    "stream_skip": "byte",
}

_TIME_FIELDS_DOC = """\
int32[] log_time_delta_us   # OBC time of each item minus that of the one before, us
int32[] host_time_delta_us  # host time of each item minus that of the one before, us"""
_TIMES_DOC = """\
# Times: the message's log time and publish time are those of the first item, in ns; item i is
# at log_time + 1000 * (log_time_delta_us[1] + ... + log_time_delta_us[i]) ns (the first delta
# is 0), within 1 us of when it happened (each time is truncated to 1 us before the
# differences are taken); host times likewise from the publish time. A jump of either time too
# big for an int32 of us (35 min) starts a new message."""

SETPOINT_BATCH_SCHEMA: Final = f"""\
# Setpoints sent to the OBC, oldest first: one message per recorder chunk (under a second), one
# array element per SETPOINT frame. Plot with x = apply_tick[:] and y = ref_mdeg[:] as a
# message-path (XY) plot.
{_TIMES_DOC}
uint32[] apply_tick      # OBC tick at which the reference applies
int16[] ref_mdeg         # reference as sent, mdeg
uint16[] seq             # frame sequence number
{_TIME_FIELDS_DOC}
"""
_SETPOINT_FIELDS: Final = (
    ("apply_tick", np.dtype("<u4")),
    ("ref_mdeg", np.dtype("<i2")),
    ("seq", np.dtype("<u2")),
    ("log_time_delta_us", np.dtype("<i4")),
    ("host_time_delta_us", np.dtype("<i4")),
)

RAW_BATCH_SCHEMA: Final = f"""\
# Frames written to the port (/link/raw_tx), exactly as written, in order: one message per
# recorder chunk, one array element per write (a write of more than 65535 bytes is recorded as
# several items with the same times). SETPOINT frames are not here: each is re-created from its
# /bench/setpoints element (apply_tick, ref_mdeg, seq), and the whole stream is the two merged
# by host time (ties by sequence number).
{_TIMES_DOC}
uint16[] length          # bytes of each read/write
{_TIME_FIELDS_DOC}
uint8[] data             # the bytes, concatenated
"""
_RAW_FIELDS: Final = (
    ("length", np.dtype("<u2")),
    ("log_time_delta_us", np.dtype("<i4")),
    ("host_time_delta_us", np.dtype("<i4")),
    ("data", np.dtype("u1")),
)
RAW_RX_BATCH_SCHEMA: Final = f"""\
# Bytes read from the port (/link/raw_rx), in order: one message per recorder chunk, one array
# element per read (a read of more than 65535 bytes is recorded as several items with the same
# times). Only the residue of each read is stored: its bytes minus those of every TELEMETRY or
# TELEMETRY_FULL frame of the layout's size that ends in it (that frame is re-created exactly
# from its /obc/telemetry message, which gives its stream_offset); a frame that began in an
# earlier read leaves its first part in that read's residue.
{_TIMES_DOC}
# Except: a read from which frames were left out (stored < length) is at the publish time of
# those frames' telemetry messages (the host time of the read, in ns), and its host time
# delta is 0 unless it is the first item: the next delta is then from the read before it.
uint64[] offset_skip     # stream offset of the read minus the end of the one before (of the
                         # first read of the message: its stream offset), bytes; usually 0
uint16[] length          # bytes of each read
uint16[] stored          # bytes of each read that are in data (the residue)
{_TIME_FIELDS_DOC}
uint8[] data             # the residues, concatenated
"""
_RAW_RX_FIELDS: Final = (
    ("offset_skip", np.dtype("<u8")),
    ("length", np.dtype("<u2")),
    ("stored", np.dtype("<u2")),
    ("log_time_delta_us", np.dtype("<i4")),
    ("host_time_delta_us", np.dtype("<i4")),
    ("data", np.dtype("u1")),
)
_MAX_RAW_ITEM: Final = 0xFFFF


def _cdr_topic(key: str, topic: str, schema_name: str, definition: str) -> Topic:
    return Topic(key, topic, "cdr", schema_name, "ros2msg", definition.encode())


def _json_topic(key: str, topic: str, name: str, title: str, properties: str) -> Topic:
    """A JSON topic; ``properties`` is ``"name:type name:type ..."`` (JSON-schema types)."""
    props = dict(item.split(":") for item in properties.split())
    schema = {
        "title": title,
        "type": "object",
        "properties": {prop: {"type": kind} for prop, kind in props.items()},
        "additionalProperties": True,
    }
    return Topic(key, topic, "json", name, "jsonschema", json.dumps(schema).encode())


_CONFIG_PROPS = " ".join(
    f"{name}:{'number' if code == 'f' else 'integer'}"
    for name, code in zip(p.ConfigReport._fields, p.ConfigReport.LAYOUT.format[1:], strict=True)
)
_COUNTER_PROPS = " ".join(f"{name}:integer" for name in p.LinkCounters._fields)
_TIME_PROPS = "seq:integer host_time_ns:integer"

TOPICS: Final[dict[str, Topic]] = {
    t.key: t
    for t in (
        _cdr_topic("telemetry", "/obc/telemetry", "afc_bench/msg/Telemetry", TELEMETRY_SCHEMA),
        _cdr_topic(
            "setpoints", "/bench/setpoints", "afc_bench/msg/SetpointBatch", SETPOINT_BATCH_SCHEMA
        ),
        _cdr_topic("raw_rx", "/link/raw_rx", "afc_bench/msg/RawRxBytes", RAW_RX_BATCH_SCHEMA),
        _cdr_topic("raw_tx", "/link/raw_tx", "afc_bench/msg/RawBytes", RAW_BATCH_SCHEMA),
        _json_topic(
            "commands",
            "/bench/commands",
            "afc_bench.Command",
            "Command sent to the OBC",
            f"name:string fields:object {_TIME_PROPS}",
        ),
        _json_topic(
            "replies",
            "/obc/replies",
            "afc_bench.Reply",
            "ACK or NAK from the OBC",
            "type:string cmd_type:integer cmd_name:string cmd_seq:integer code:integer "
            f"code_name:string detail:integer {_TIME_PROPS}",
        ),
        _json_topic(
            "config",
            "/obc/config",
            "afc_bench.ConfigReport",
            "Active OBC configuration (CONFIG_REPORT)",
            f"{_CONFIG_PROPS} config_hash_hex:string {_TIME_PROPS}",
        ),
        _json_topic(
            "ident",
            "/obc/ident",
            "afc_bench.Ident",
            "OBC identity (IDENT)",
            f"firmware:string firmware_id:string {_TIME_PROPS}",
        ),
        _json_topic(
            "status",
            "/obc/status",
            "afc_bench.Status",
            "OBC state change (STATUS)",
            "tick:integer state:integer state_name:string prev_state:integer "
            f"prev_state_name:string reason:integer reason_name:string {_TIME_PROPS}",
        ),
        _json_topic(
            "faults",
            "/obc/faults",
            "afc_bench.Fault",
            "OBC fault (FAULT)",
            "tick:integer code:integer code_name:string state:integer state_name:string "
            f"detail:integer {_TIME_PROPS}",
        ),
        _json_topic(
            "link_counters",
            "/obc/link_counters",
            "afc_bench.LinkCounters",
            "OBC link statistics (LINK_COUNTERS)",
            f"{_COUNTER_PROPS} {_TIME_PROPS}",
        ),
        _json_topic(
            "health",
            "/link/health",
            "afc_bench.LinkHealth",
            "Host-side link statistics",
            "host_time_ns:integer",
        ),
        _json_topic(
            "events",
            "/bench/events",
            "afc_bench.Event",
            "Operator and bench events (notes, link gaps, ...)",
            "kind:string text:string host_time_ns:integer start_log_time_ns:integer "
            "end_log_time_ns:integer duration_s:number",
        ),
    )
}

# --------------------------------------------------------------------------------------------
# CDR sequences (the batch messages)


def _encode_sequences(arrays: list[np.ndarray]) -> bytes:
    """CDR body of a message made of primitive sequences: u32 length, then the elements, each
    aligned to its own size relative to the end of the encapsulation header."""
    out = bytearray(CDR_HEADER)
    for arr in arrays:
        out += b"\0" * (-(len(out) - 4) % 4)
        out += struct.pack("<I", len(arr))
        if len(arr):
            out += b"\0" * (-(len(out) - 4) % arr.dtype.itemsize)
            out += arr.tobytes()
    return bytes(out)


def _decode_sequences(data: bytes, fields: tuple[tuple[str, np.dtype], ...]) -> dict[str, Any]:
    """Inverse of :func:`_encode_sequences`; raises ValueError on a malformed body."""
    if data[:4] != CDR_HEADER:
        raise ValueError(f"not a little-endian CDR message (header {data[:4].hex()})")
    out: dict[str, Any] = {}
    pos = 4
    for name, dtype in fields:
        pos += -(pos - 4) % 4
        if pos + 4 > len(data):
            raise ValueError(f"CDR message ends before the length of {name!r}")
        (count,) = struct.unpack_from("<I", data, pos)
        pos += 4
        if count:
            pos += -(pos - 4) % dtype.itemsize
        end = pos + count * dtype.itemsize
        if end > len(data):
            raise ValueError(f"CDR message ends inside {name!r} ({count} elements)")
        out[name] = np.frombuffer(data, dtype=dtype, count=count, offset=pos)
        pos = end
    return out


_I32_MAX: Final = (1 << 31) - 1


def _time_runs(log_ns: np.ndarray, host_ns: np.ndarray) -> Iterator[tuple[int, int]]:
    """``(start, stop)`` of the runs of items whose 1 us time deltas all fit in an int32 (a
    jump of more than 35 min, like an OBC restart, starts a new batch message)."""
    jumps = np.zeros(len(log_ns), dtype=bool)
    for times in (log_ns, host_ns):
        delta = np.diff(times // 1000)
        jumps[1:] |= np.abs(delta) > _I32_MAX
    starts = [0, *np.flatnonzero(jumps).tolist(), len(log_ns)]
    for start, stop in itertools.pairwise(starts):
        if stop > start:
            yield start, stop


def _time_deltas(times_ns: np.ndarray) -> np.ndarray:
    """The ``*_time_delta_us`` array of a run (first element 0); see ``_TIMES_DOC``."""
    us = times_ns // 1000
    return np.diff(us, prepend=us[:1]).astype("<i4")


def _rx_host_deltas(times_ns: np.ndarray, rebuilt: np.ndarray) -> np.ndarray:
    """``host_time_delta_us`` of a run of reads (``RAW_RX_BATCH_SCHEMA``): 0 for a read after
    the first whose time comes from its telemetry (``rebuilt``), the others from the read before
    them that is not such a read (or the first). Plain deltas if that would overflow."""
    keep = ~rebuilt
    keep[0] = True
    chain = np.flatnonzero(keep)
    us = times_ns // 1000
    deltas = np.zeros(len(us), dtype=np.int64)
    deltas[chain[1:]] = np.diff(us[chain])
    if len(deltas) and np.abs(deltas).max() > _I32_MAX:
        return _time_deltas(times_ns)
    return deltas.astype("<i4")


def _item_times(deltas_us: np.ndarray, first_ns: int) -> np.ndarray:
    """Absolute times (ns) of a batch's items from their deltas and the first item's time."""
    return first_ns + np.cumsum(deltas_us, dtype=np.int64) * 1000


def _check_lengths(out: dict[str, Any], names: tuple[str, ...], what: str) -> None:
    lengths = {name: len(out[name]) for name in names}
    if len(set(lengths.values())) > 1:
        raise ValueError(f"{what} message with arrays of different lengths: {lengths}")


def decode_setpoint_batch(
    data: bytes, log_time_ns: int | None = None, host_time_ns: int | None = None
) -> dict[str, np.ndarray]:
    """Arrays of a ``/bench/setpoints`` message (``SETPOINT_BATCH_SCHEMA``). Given the message's
    log and publish times, adds the absolute ``log_time_ns`` and ``host_time_ns`` of each
    setpoint (int64 ns). Raises ValueError on a malformed message."""
    out = _decode_sequences(data, _SETPOINT_FIELDS)
    _check_lengths(out, tuple(name for name, _ in _SETPOINT_FIELDS), "setpoint batch")
    if log_time_ns is not None:
        out["log_time_ns"] = _item_times(out["log_time_delta_us"], log_time_ns)
    if host_time_ns is not None:
        out["host_time_ns"] = _item_times(out["host_time_delta_us"], host_time_ns)
    return out


def decode_raw_batch(
    data: bytes, log_time_ns: int | None = None, host_time_ns: int | None = None
) -> dict[str, Any]:
    """Arrays of a ``/link/raw_*`` message (``RAW_BATCH_SCHEMA``), ``data`` as ``bytes``; with
    the message's log and publish times, also the absolute ``log_time_ns`` and ``host_time_ns``
    of each read/write. Raises ValueError on a malformed message."""
    out = _decode_sequences(data, _RAW_FIELDS)
    _check_lengths(out, ("length", "log_time_delta_us", "host_time_delta_us"), "raw batch")
    total = int(out["length"].sum(dtype=np.int64))
    if total != len(out["data"]):
        raise ValueError(f"raw batch lengths add up to {total} bytes, data has {len(out['data'])}")
    out["data"] = out["data"].tobytes()
    if log_time_ns is not None:
        out["log_time_ns"] = _item_times(out["log_time_delta_us"], log_time_ns)
    if host_time_ns is not None:
        out["host_time_ns"] = _item_times(out["host_time_delta_us"], host_time_ns)
    return out


def decode_raw_rx_batch(
    data: bytes, log_time_ns: int | None = None, host_time_ns: int | None = None
) -> dict[str, Any]:
    """Arrays of a ``/link/raw_rx`` message (``RAW_RX_BATCH_SCHEMA``), ``data`` (the residues)
    as ``bytes``, plus ``stream_offset`` (int64, of each read); with the message's log and
    publish times, also the absolute ``log_time_ns`` and ``host_time_ns`` of each read. Raises
    ValueError on a malformed message."""
    out = _decode_sequences(data, _RAW_RX_FIELDS)
    names = ("offset_skip", "length", "stored", "log_time_delta_us", "host_time_delta_us")
    _check_lengths(out, names, "raw rx batch")
    if (out["stored"] > out["length"]).any():
        raise ValueError("raw rx batch stores more bytes of a read than it has")
    total = int(out["stored"].sum(dtype=np.int64))
    if total != len(out["data"]):
        raise ValueError(f"raw batch lengths add up to {total} bytes, data has {len(out['data'])}")
    out["data"] = out["data"].tobytes()
    length = out["length"].astype(np.int64)
    ends = np.cumsum(out["offset_skip"].astype(np.int64) + length)
    out["stream_offset"] = ends - length
    if log_time_ns is not None:
        out["log_time_ns"] = _item_times(out["log_time_delta_us"], log_time_ns)
    if host_time_ns is not None:
        out["host_time_ns"] = _item_times(out["host_time_delta_us"], host_time_ns)
    return out


# --------------------------------------------------------------------------------------------
# Telemetry: the raw fields from the engineering values

_I16: Final = np.arange(-(1 << 15), 1 << 15, dtype=np.int64)


def _scaled_back(values: np.ndarray, per_lsb: float) -> np.ndarray:
    """The integers that ``values`` (float32 of ``integer * per_lsb``) were made from."""
    return np.rint(np.asarray(values, dtype=np.float64) / per_lsb).astype(np.int64)


def check_scaling(scaling: Scaling) -> None:
    """Raise ValueError unless every int16 raw value survives the trip through the float32 of
    the telemetry message (``telemetry_raw_fields``) with this scaling: a recorder refuses a
    scaling under which the file could not give the raw protocol fields back exactly. (The
    fixed 1/1000 of mdeg, mV and mA passes; ``tests/recording`` checks it.)"""
    for name, per_lsb in (
        ("pot_deg_per_lsb", scaling.pot_deg_per_lsb),
        ("load_nm_per_lsb", scaling.load_nm_per_lsb),
    ):
        ok = bool(np.isfinite(per_lsb)) and per_lsb != 0
        if ok:
            with np.errstate(all="ignore"):  # overflow to inf, or underflow: refused below
                floats = (_I16 * float(per_lsb)).astype(np.float32)  # as TelemetryArrays does
                ok = bool(np.array_equal(_scaled_back(floats, per_lsb), _I16))
        if not ok:
            raise ValueError(
                f"scaling {name} = {per_lsb!r}: float32 cannot carry every int16 raw value "
                "exactly, so the recording could not give the raw telemetry back"
            )


def telemetry_raw_fields(rows: np.ndarray, scaling: Scaling) -> dict[str, np.ndarray]:
    """The raw protocol fields (int64 arrays ``ref_mdeg``, ``pot_raw``, ``load_raw``, ``u_mv``,
    ``current_ma``) of telemetry message bodies (``rows`` with the fields of
    ``TELEMETRY_DTYPE``), exactly as the OBC sent them, given the session's scaling."""
    with np.errstate(invalid="ignore"):  # a NaN (never written by the recorder) gives garbage
        return {
            "ref_mdeg": _scaled_back(rows["ref_deg"], 1e-3),
            "pot_raw": _scaled_back(rows["pot_deg"], scaling.pot_deg_per_lsb),
            "load_raw": _scaled_back(rows["load_nm"], scaling.load_nm_per_lsb),
            "u_mv": rows["u_mv"].astype(np.int64),
            "current_ma": rows["current_ma"].astype(np.int64),
        }


# --------------------------------------------------------------------------------------------
# Metadata


def metadata_strings(data: Mapping[str, Any]) -> dict[str, str]:
    """An MCAP metadata map (str -> str): strings kept, booleans ``true``/``false``, numbers
    in their shortest exact form, anything else as JSON."""
    out: dict[str, str] = {}
    for key, value in data.items():
        if not isinstance(key, str):
            raise TypeError(f"metadata keys must be str, not {type(key).__name__} ({key!r})")
        if isinstance(value, str):
            out[key] = value
        elif isinstance(value, bool) or value is None:
            out[key] = json.dumps(value)
        elif isinstance(value, int):
            out[key] = str(int(value))  # IntEnum members as their number
        elif isinstance(value, float):
            out[key] = repr(float(value))
        else:
            out[key] = json.dumps(value, sort_keys=True, default=str)
    return out


def ident_metadata(ident: p.Ident) -> dict[str, str]:
    """The ``obc_ident`` metadata record: every IDENT field, plus readable names."""
    data: dict[str, Any] = ident._asdict()
    data["firmware_id"] = ident.firmware_name
    data["firmware_version"] = ident.firmware_version
    data["protocol_version"] = f"{ident.proto_major}.{ident.proto_minor}"
    data["capability_names"] = ",".join(
        c.name for c in p.Capability if c.name and ident.capabilities & c
    )
    return metadata_strings(data)


def config_metadata(report: p.ConfigReport) -> dict[str, str]:
    """A ``config_start`` / ``config_end`` metadata record: the CONFIG_REPORT fields and hash."""
    data: dict[str, Any] = report._asdict()
    data["config_hash_hex"] = f"0x{report.config_hash:08X}"
    data["controller_name"] = _enum_name(p.ControllerKind, report.controller)
    data["feedback_name"] = _enum_name(p.FeedbackSource, report.feedback)
    data["telemetry_profile_name"] = _enum_name(p.TelemetryProfile, report.telemetry_profile)
    return metadata_strings(data)


def scaling_metadata(scaling: Scaling) -> dict[str, str]:
    """The ``scaling`` metadata record (exact: floats in their repr)."""
    return metadata_strings(scaling.to_dict())


def scaling_from_metadata(metadata: Mapping[str, Mapping[str, str]]) -> Scaling | None:
    """The Scaling of a session from its ``scaling`` record, else from ``obc_ident``."""
    record = metadata.get("scaling")
    try:
        if record is not None:
            return Scaling(
                tick_rate_hz=int(record["tick_rate_hz"]),
                encoder_counts_per_rev=int(record["encoder_counts_per_rev"]),
                gear_ratio=float(record["gear_ratio"]),
                gear_model=int(record["gear_model"]),
                pot_deg_per_lsb=float(record["pot_deg_per_lsb"]),
                load_nm_per_lsb=float(record["load_nm_per_lsb"]),
                max_current_a=float(record["max_current_a"]),
            )
        ident = metadata.get("obc_ident")
        if ident is not None:
            return Scaling(
                tick_rate_hz=int(ident["tick_rate_hz"]),
                encoder_counts_per_rev=int(ident["encoder_counts_per_rev"]),
                gear_ratio=float(ident["gear_ratio"]),
                gear_model=int(ident["gear_model"]),
                pot_deg_per_lsb=float(ident["pot_deg_per_lsb"]),
                load_nm_per_lsb=float(ident["load_nm_per_lsb"]),
                max_current_a=int(ident["max_current_ma"]) / 1000.0,
            )
    except (KeyError, ValueError) as error:
        raise ValueError(f"scaling metadata is incomplete or malformed: {error!r}") from error
    return None


def _enum_name(enum: Any, value: int) -> str:
    try:
        return str(enum(value).name)
    except ValueError:
        return f"UNKNOWN_{value}"


def _software_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("afc-bench")
    except PackageNotFoundError:
        return "0+unknown"


# --------------------------------------------------------------------------------------------
# The recorder


class RecordingError(BenchError, OSError):
    """The session file cannot be written (disk full, permission, I/O error, writer stalled).
    A :class:`bench.errors.BenchError` and an OSError (``errno`` set when the cause had one)."""

    @classmethod
    def wrap(cls, message: str, cause: BaseException | None = None) -> RecordingError:
        """A RecordingError carrying the errno of ``cause`` when it has one."""
        errno = getattr(cause, "errno", None)
        return cls(errno, message) if errno is not None else cls(message)


# zstd level of the chunks: mcap's writer compresses at zstandard's default (3); 19 makes the
# files about 12 % smaller (benchmarks/recorder.py) for about 10 ms of one core per 0.75 s chunk
ZSTD_LEVEL: Final = 19


class _LeveledZstd:
    """What ``mcap.writer`` uses of the ``zstandard`` module, compressing at ``ZSTD_LEVEL``."""

    def __init__(self, module: Any, level: int) -> None:
        self._module = module
        self._compressor = threading.local()
        self.level = level

    def compress(self, data: bytes) -> bytes:
        compressor = getattr(self._compressor, "value", None)
        if compressor is None:  # a ZstdCompressor is not thread-safe: one per thread
            compressor = self._module.ZstdCompressor(level=self.level)
            self._compressor.value = compressor
        return compressor.compress(data)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._module, name)


def _use_zstd_level(level: int) -> None:
    """Make ``mcap.writer`` compress chunks at ``level`` (it has no option for it)."""
    import mcap.writer

    module = getattr(mcap.writer, "zstandard", None)
    if module is None or isinstance(module, _LeveledZstd):
        return
    mcap.writer.zstandard = _LeveledZstd(module, level)  # type: ignore[attr-defined]


_use_zstd_level(ZSTD_LEVEL)


def close_chunk(writer: Writer) -> None:
    """Finish the MCAP chunk in progress (if it holds a message) and flush the stream to the OS.

    mcap's public ``Writer.flush()`` does exactly this (mcap 1.6, the release this project is
    tested with); a release without it only has the private ``__finalize_chunk``, which
    ``flush()`` wraps, so that is called instead.
    """
    flush = getattr(writer, "flush", None)
    if flush is not None:
        flush()
        return
    writer._Writer__finalize_chunk()  # type: ignore[attr-defined]  # mcap < flush()
    stream = writer._Writer__stream  # type: ignore[attr-defined]
    stream.flush()


# recorders not yet closed, finished at interpreter exit (the writer thread is a daemon)
_OPEN: weakref.WeakSet[Recorder] = weakref.WeakSet()


@atexit.register
def _close_open_recorders() -> None:
    for recorder in list(_OPEN):
        with contextlib.suppress(Exception):
            recorder.close()


# queue item kinds
_TEL, _SP, _RAW, _JSON, _END_META, _STOP = range(6)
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
        self._counts: dict[str, int] = {key: 0 for key in TOPICS}
        self._items: dict[str, int] = {"setpoints": 0, "raw_rx": 0, "raw_tx": 0}
        self._end_metadata: dict[str, dict[str, str]] = {}

        # writer-thread state
        self._last_tick: int | None = None  # unwrapped
        self._pending_tel: list[tuple[Any, int, int, int]] = []
        self._pending_sp: list[tuple[int, int, int, int, int]] = []
        # tx: (bytes, log, host); rx: (residue, log, host, stream offset, length)
        self._pending_raw: tuple[list[tuple[Any, ...]], ...] = ([], [])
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
            self._writer = Writer(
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
        self,
        msg: p.Telemetry | p.TelemetryFull,
        host_time_ns: int,
        *,
        seq: int = 0,
        stream_offset: int | None = None,
    ) -> None:
        """A TELEMETRY or TELEMETRY_FULL frame; ``host_time_ns`` is its receive time
        (``time.time_ns()``), ``seq`` its frame sequence number. The log time is its tick.
        ``stream_offset``: the frame's offset in the received stream when its bytes were left
        out of the reads given to :meth:`write_raw` (``bench.link.split_read``)."""
        if not isinstance(msg, p.Telemetry | p.TelemetryFull):
            raise TypeError(f"write_telemetry takes Telemetry or TelemetryFull, not {msg!r}")
        if stream_offset is None:
            skip = NO_STREAM_OFFSET
        else:
            skip = stream_offset - self._tel_end
            if skip < 0:
                raise ValueError(
                    f"telemetry frame at stream offset {stream_offset}, before the end of the "
                    f"previous one ({self._tel_end})"
                )
            self._tel_end = stream_offset + p.FRAME_OVERHEAD + msg.LAYOUT.size
        self._put((_TEL, msg, host_time_ns, seq, skip))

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
        *,
        stream_offset: int | None = None,
        length: int | None = None,
    ) -> None:
        """Bytes exactly as read from (``"rx"``) or written to (``"tx"``) the port, one call per
        read or write, at estimated OBC time ``log_time_ns`` and host time ``host_time_ns``
        (ns; the file keeps them to 1 us). More than 65535 bytes become several items with the
        same times. Do not pass SETPOINT frames: :meth:`write_setpoint` records them.

        A read split by ``bench.link.split_read`` (rx only): ``data`` is its residue,
        ``length`` the bytes read and ``stream_offset`` the offset of its first byte in the
        stream; its frames left out come with their offsets to :meth:`write_telemetry`, with
        ``host_time_ns`` as their receive time (the file keeps the read's time there only).
        Without them the read is stored whole, right after the previous one."""
        index = _DIRECTIONS.get(direction)
        if index is None:
            raise ValueError(f"direction must be 'rx' or 'tx', not {direction!r}")
        _check_times(log_time_ns, host_time_ns)
        data = bytes(data)
        if index == 1:
            if stream_offset is not None or length is not None:
                raise ValueError("stream_offset and length are for rx reads only")
            for start in range(0, max(len(data), 1), _MAX_RAW_ITEM):  # lengths are uint16
                item = (_RAW, index, data[start : start + _MAX_RAW_ITEM], log_time_ns, host_time_ns)
                self._put(item)
            return
        offset = self._rx_end if stream_offset is None else stream_offset
        if offset < self._rx_end:
            raise ValueError(f"read at stream offset {offset} before the end of the previous one")
        if length is None:
            length = len(data)
        elif length < len(data) or (length != len(data) and length > _MAX_RAW_ITEM):
            raise ValueError(f"a split read of {length} bytes with {len(data)} bytes of residue")
        if length > _MAX_RAW_ITEM:  # only a whole read: stored as items of at most 65535 bytes
            for start in range(0, length, _MAX_RAW_ITEM):
                piece = data[start : start + _MAX_RAW_ITEM]
                self._put((_RAW, 0, piece, log_time_ns, host_time_ns, offset + start, len(piece)))
        else:
            self._put((_RAW, 0, data, log_time_ns, host_time_ns, offset, length))
        self._rx_end = offset + length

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
        if not hasattr(msg, "_asdict"):
            raise TypeError(f"write_reply takes a protocol message, not {msg!r}")
        if isinstance(msg, p.Ack | p.Nak):
            payload: dict[str, Any] = {
                "type": "ACK" if isinstance(msg, p.Ack) else "NAK",
                **msg._asdict(),
                "cmd_name": _enum_name(p.MsgType, msg.cmd_type),
            }
            if isinstance(msg, p.Nak):
                payload["code_name"] = _enum_name(p.NakCode, msg.code)
            key = "replies"
        elif isinstance(msg, p.ConfigReport):
            payload = {**msg._asdict(), "config_hash_hex": f"0x{msg.config_hash:08X}"}
            key = "config"
        elif isinstance(msg, p.Ident):
            payload = {**msg._asdict(), "firmware_id": msg.firmware_name}
            payload["firmware"] = f"{msg.firmware_name} {msg.firmware_version}"
            key = "ident"
        else:  # anything else the OBC sent that is not telemetry or status: keep it too
            payload = {"type": type(msg).__name__, **msg._asdict()}
            key = "replies"
        payload["seq"] = seq
        payload["host_time_ns"] = host_time_ns
        self._put_json(key, payload, log_time_ns, None, host_time_ns, seq)

    def write_status(
        self, msg: p.Status | p.Fault | p.LinkCounters, host_time_ns: int, *, seq: int = 0
    ) -> None:
        """A STATUS, FAULT or LINK_COUNTERS received at ``host_time_ns``; the log time is its
        tick."""
        payload: dict[str, Any] = msg._asdict()
        if isinstance(msg, p.Status):
            payload["state_name"] = _enum_name(p.ObcState, msg.state)
            payload["prev_state_name"] = _enum_name(p.ObcState, msg.prev_state)
            payload["reason_name"] = _enum_name(p.StatusReason, msg.reason)
            key = "status"
        elif isinstance(msg, p.Fault):
            payload["code_name"] = _enum_name(p.FaultCode, msg.code)
            payload["state_name"] = _enum_name(p.ObcState, msg.state)
            key = "faults"
        elif isinstance(msg, p.LinkCounters):
            key = "link_counters"
        else:
            raise TypeError(f"write_status takes Status, Fault or LinkCounters, not {msg!r}")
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
        data = _json_bytes(payload)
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
        return dict(self._counts)

    @property
    def items_written(self) -> dict[str, int]:
        """Setpoints and raw reads/writes written so far (the elements of the batches)."""
        return dict(self._items)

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
                    f"recording to {self.path} is incomplete (read it with "
                    f"bench.session.read_session or recover_session): {_reason(failure)}",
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
            self._pending_tel.append(item[1:])
            tick = item[1].tick
            first = self._chunk_first_tick
            if first is None:
                self._chunk_first_tick = tick
            elif (tick - first) & 0xFFFFFFFF >= self._chunk_ticks:
                self._chunk_due = True
        elif kind == _SP:
            self._pending_sp.append(item[1:])
        elif kind == _RAW:
            self._pending_raw[item[1]].append(item[2:])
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
        if self._pending_tel:
            channel = self._channels["telemetry"]
            log_times, payloads, hosts, seqs = self._encode_telemetry(self._pending_tel)
            add = writer.add_message
            for log_time, data, host, seq in zip(log_times, payloads, hosts, seqs, strict=True):
                add(channel, log_time, data, host, seq)
            self._counts["telemetry"] += len(payloads)
            self._pending_tel = []
        if self._pending_sp:
            rows = self._pending_sp
            apply_tick, ref_mdeg, seq, log_ns, host_ns = (
                np.array(c, dtype=np.int64) for c in zip(*rows, strict=True)
            )
            for start, stop in _time_runs(log_ns, host_ns):
                data = _encode_sequences(
                    [
                        apply_tick[start:stop].astype("<u4"),
                        ref_mdeg[start:stop].astype("<i2"),
                        seq[start:stop].astype("<u2"),
                        _time_deltas(log_ns[start:stop]),
                        _time_deltas(host_ns[start:stop]),
                    ]
                )
                channel = self._channels["setpoints"]
                writer.add_message(channel, int(log_ns[start]), data, int(host_ns[start]))
                self._counts["setpoints"] += 1
            self._items["setpoints"] += len(rows)
            self._pending_sp = []
        for index, key in enumerate(("raw_rx", "raw_tx")):
            segments = self._pending_raw[index]
            if not segments:
                continue
            log_ns = np.array([s[1] for s in segments], dtype=np.int64)
            host_ns = np.array([s[2] for s in segments], dtype=np.int64)
            for start, stop in _time_runs(log_ns, host_ns):
                run = segments[start:stop]
                residues = np.frombuffer(b"".join(s[0] for s in run), dtype="u1")
                times = [_time_deltas(log_ns[start:stop]), _time_deltas(host_ns[start:stop])]
                if index == 0:
                    offsets = np.array([s[3] for s in run], dtype=np.int64)
                    lengths = np.array([s[4] for s in run], dtype=np.int64)
                    stored = np.array([len(s[0]) for s in run], dtype=np.int64)
                    skip = offsets - np.concatenate(([0], (offsets + lengths)[:-1]))
                    times[1] = _rx_host_deltas(host_ns[start:stop], stored < lengths)
                    arrays = [
                        skip.astype("<u8"),
                        lengths.astype("<u2"),
                        stored.astype("<u2"),
                        *times,
                        residues,
                    ]
                else:
                    arrays = [np.array([len(s[0]) for s in run], dtype="<u2"), *times, residues]
                data = _encode_sequences(arrays)
                writer.add_message(self._channels[key], run[0][1], data, run[0][2])
                self._counts[key] += 1
            self._items[key] += len(segments)
            segments.clear()
        for channel, key, log_time, host, data, seq in self._pending_json:
            writer.add_message(channel, log_time, data, host, seq & 0xFFFFFFFF)
            self._counts[key] += 1
        self._pending_json = []
        close_chunk(writer)
        self._chunk_started = None
        self._chunk_first_tick = None
        self._chunk_due = False
        now = time.monotonic()
        if self._fsync_interval_s is not None and now - self._last_fsync >= self._fsync_interval_s:
            os.fsync(self._file.fileno())
            self._last_fsync = now

    def _encode_telemetry(
        self, pending: list[tuple[Any, int, int, int]]
    ) -> tuple[list[int], list[bytes], list[int], list[int]]:
        """CDR payloads (engineering units from bench.telemetry) of the pending frames, with
        their log times (the ticks), publish times (host receive times) and MCAP sequences
        (the frames' sequence numbers)."""
        frames = []
        hosts: list[int] = []
        seqs: list[int] = []
        profile: list[int] = []
        sample_index: list[int] = []
        offsets: list[int] = []
        for msg, host, seq, offset in pending:
            frames.append(msg._replace(tick=self._unwrap(msg.tick)))
            full = isinstance(msg, p.TelemetryFull)
            n = len(msg.samples) if full else 1
            hosts.extend([host] * n)
            seqs.extend([seq & 0xFFFF] * n)
            profile.extend([1 if full else 0] * n)
            sample_index.extend(range(n) if full else (0,))
            offsets.extend([offset] * n)
        raw, _ = raw_rows(frames)
        eng = TelemetryArrays.from_raw(raw, self.scaling)
        rec = np.empty(len(eng), dtype=TELEMETRY_MESSAGE_DTYPE)
        rec["cdr_header"] = _CDR_HEADER_U32
        rec["state"] = raw["state"]
        rec["flags"] = raw["flags"]
        rec["profile"] = profile
        rec["sample_index"] = sample_index
        rec["encoder_count"] = raw["encoder_count"]
        for name in ("pot_deg", "load_nm", "ref_deg"):
            rec[name] = getattr(eng, name)
        rec["encoder_fin_deg"] = np.rint(eng.encoder_fin_deg * ENCODER_FIN_DEG_GRID) / (
            ENCODER_FIN_DEG_GRID
        )
        rec["u_mv"] = raw["u_mv"]
        rec["current_ma"] = raw["current_ma"]
        rec["stream_skip"] = np.array(offsets, dtype=np.uint64)
        blob = rec.tobytes()
        size = TELEMETRY_MESSAGE_SIZE
        payloads = [blob[i : i + size] for i in range(0, len(blob), size)]
        # a full-rate frame at tick 0 (boot) starts at tick -3: MCAP times are unsigned (the
        # reader takes those samples' ticks from the frame's last one)
        log_times = (np.maximum(eng.tick, 0) * self._ns_per_tick).tolist()
        return log_times, payloads, hosts, seqs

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
                    "messages": self._counts,
                    "items": self._items,
                    "complete": True,
                }
            ),
        )
        self._writer.finish()
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, bytes | bytearray):
        return bytes(value).hex()
    if isinstance(value, Mapping):
        return dict(value)
    if isinstance(value, tuple | list | set | frozenset | np.ndarray):
        return list(value)
    return str(value)


def _finite(value: Any) -> Any:
    """``value`` with every non-finite float replaced by None (JSON has no NaN)."""
    if isinstance(value, float):
        return value if value == value and abs(value) != float("inf") else None
    if isinstance(value, Mapping):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    return value


def _json_bytes(payload: Mapping[str, Any]) -> bytes:
    """Compact JSON; NaN and infinities become null, numpy scalars plain numbers, bytes hex."""
    try:
        text = json.dumps(payload, separators=(",", ":"), allow_nan=False, default=_json_default)
    except ValueError:
        plain = json.loads(json.dumps(payload, default=_json_default))
        text = json.dumps(_finite(plain), separators=(",", ":"), allow_nan=False)
    return text.encode()


def _reason(error: BaseException) -> str:
    """The text of an error without a repeated ``[Errno n]`` prefix."""
    strerror = getattr(error, "strerror", None)
    return str(strerror) if strerror else str(error) or type(error).__name__


def _check_times(log_time_ns: int, host_time_ns: int) -> None:
    if log_time_ns < 0 or host_time_ns < 0:
        raise ValueError(f"times must be >= 0 ns (log {log_time_ns}, host {host_time_ns})")
