"""The session file format: topics, schemas, message layouts and the constants that the writer
(:mod:`bench.sessionfile.writer`) and the readers (:mod:`bench.sessionfile.reader`) share.

A session is one MCAP file. Its channels are ``TOPICS``; the high-rate ones are CDR with
``ros2msg`` schemas (Foxglove decodes them natively), the low-rate ones JSON with JSON schemas.
The layouts are described in the schemas themselves (``TELEMETRY_SCHEMA``,
``SETPOINT_BATCH_SCHEMA``, ``RAW_BATCH_SCHEMA``, ``RAW_RX_BATCH_SCHEMA``); this module also
has their codecs: :func:`encode_sequences` and the batch decoders, and
:func:`telemetry_raw_fields`, which gives the raw protocol fields back from the recorded floats.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Final

import numpy as np

import protocol as p
from bench.telemetry import Scaling

__all__ = [
    "CAN_BATCH_SCHEMA",
    "CDR_HEADER",
    "ENCODER_FIN_DEG_GRID",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "MAX_RAW_ITEM",
    "NO_STREAM_OFFSET",
    "RAW_BATCH_SCHEMA",
    "RAW_RX_BATCH_SCHEMA",
    "REBUILT_PAYLOAD_SIZES",
    "SETPOINT_BATCH_SCHEMA",
    "TELEMETRY_DTYPE",
    "TELEMETRY_MESSAGE_DTYPE",
    "TELEMETRY_MESSAGE_SIZE",
    "TELEMETRY_SCHEMA",
    "TELEMETRY_UNITS",
    "TOPICS",
    "Topic",
    "check_scaling",
    "decode_batches",
    "decode_can_batch",
    "decode_raw_batch",
    "decode_raw_rx_batch",
    "decode_setpoint_batch",
    "encode_sequences",
    "telemetry_raw_fields",
]

FORMAT_NAME: Final = "afc-bench-session"
# 2: telemetry without duplicated fields (raw fields scaled back from the floats), batch times as
# 1 us deltas. 4: the raw link bytes without what other records re-create exactly (telemetry
# frames in /link/raw_rx, SETPOINT frames in /link/raw_tx; see ``Session.raw``), the controller
# output and current as integers. No session was kept in an earlier version, so the readers
# know only 4.
FORMAT_VERSION: Final = "4"

# TELEMETRY and TELEMETRY_FULL frames that a session re-creates exactly from their telemetry
# record, by message type: the payload size of this protocol version's layout (SPEC section 5;
# a longer payload, from a newer minor version, is kept raw)
REBUILT_PAYLOAD_SIZES: Final[dict[int, int]] = {
    int(p.MsgType.TELEMETRY): p.Telemetry.LAYOUT.size,
    int(p.MsgType.TELEMETRY_FULL): p.TelemetryFull.LAYOUT.size,
}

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
MAX_RAW_ITEM: Final = 0xFFFF  # bytes of one raw item (the lengths are uint16)

CAN_BATCH_SCHEMA: Final = f"""\
# CAN frames sent and received on a CAN link (/link/can; protocol/SPEC.md section 11), in order
# of their host times: one message per recorder chunk, one array element per frame. These are
# the frames on the bus; the messages they carry are in the other topics too (/link/raw_rx and
# /link/raw_tx hold them as the serial frames with the same type, seq and payload).
{_TIMES_DOC}
# The host times are the interface's timestamps of the frames.
uint32[] arbitration_id  # identifier: 11 bits, or 29 with flag bit 1
uint8[] flags            # bit0 received (else sent), bit1 extended identifier, bit2 remote
                         # frame, bit3 error frame, bit4 CAN FD
uint8[] length           # data bytes of each frame (0..8; CAN FD up to 64)
{_TIME_FIELDS_DOC}
uint8[] data             # the data bytes, concatenated
"""
_CAN_FIELDS: Final = (
    ("arbitration_id", np.dtype("<u4")),
    ("flags", np.dtype("u1")),
    ("length", np.dtype("u1")),
    ("log_time_delta_us", np.dtype("<i4")),
    ("host_time_delta_us", np.dtype("<i4")),
    ("data", np.dtype("u1")),
)
#: CAN_BATCH_SCHEMA's flag bits
CAN_FLAG_RX: Final = 0x01
CAN_FLAG_EXTENDED: Final = 0x02
CAN_FLAG_REMOTE: Final = 0x04
CAN_FLAG_ERROR: Final = 0x08
CAN_FLAG_FD: Final = 0x10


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
        _cdr_topic("can", "/link/can", "afc_bench/msg/CanFrames", CAN_BATCH_SCHEMA),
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


def encode_sequences(arrays: list[np.ndarray]) -> bytes:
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


def _sequence_layout(
    data: bytes, fields: tuple[tuple[str, np.dtype], ...]
) -> list[tuple[int, int]]:
    """``(offset, count)`` of each sequence of a message body made by :func:`encode_sequences`;
    raises ValueError on a malformed body."""
    if data[:4] != CDR_HEADER:
        raise ValueError(f"not a little-endian CDR message (header {data[:4].hex()})")
    out = []
    pos = 4
    unpack = _U32.unpack_from
    for name, dtype in fields:
        pos += -(pos - 4) % 4
        if pos + 4 > len(data):
            raise ValueError(f"CDR message ends before the length of {name!r}")
        (count,) = unpack(data, pos)
        pos += 4
        if count:
            pos += -(pos - 4) % dtype.itemsize
        end = pos + count * dtype.itemsize
        if end > len(data):
            raise ValueError(f"CDR message ends inside {name!r} ({count} elements)")
        out.append((pos, count))
        pos = end
    return out


_U32: Final = struct.Struct("<I")
# the fields of the batch topics, and what names their items (the data is bytes)
BATCH_FIELDS: Final[dict[str, tuple[tuple[str, np.dtype], ...]]] = {
    "setpoints": _SETPOINT_FIELDS,
    "raw_rx": _RAW_RX_FIELDS,
    "raw_tx": _RAW_FIELDS,
    "can": _CAN_FIELDS,
}
_BATCH_NAMES: Final = {
    "setpoints": "setpoint batch",
    "raw_rx": "raw rx batch",
    "raw_tx": "raw batch",
    "can": "CAN frame batch",
}


def decode_batches(
    key: str, payloads: Sequence[bytes]
) -> tuple[dict[str, Any], np.ndarray, dict[int, str]]:
    """The batch messages of one topic (``key``: ``setpoints``, ``raw_rx`` or ``raw_tx``) at
    once: the items of all of them one after the other (each array field, and ``data`` as
    bytes for the raw topics), the number of items of each message, and why each message that
    is malformed was left out (by index; it has no items)."""
    fields = BATCH_FIELDS[key]
    names = [name for name, _ in fields]
    parts: list[list[np.ndarray]] = [[] for _ in fields]
    refused: dict[int, str] = {}
    counts = np.zeros((len(payloads), len(fields)), dtype=np.int64)
    for i, payload in enumerate(payloads):
        try:
            layout = _sequence_layout(payload, fields)
        except ValueError as error:
            refused[i] = str(error)
            continue
        for k, ((offset, count), (_, dtype)) in enumerate(zip(layout, fields, strict=True)):
            counts[i, k] = count
            parts[k].append(np.frombuffer(payload, dtype=dtype, count=count, offset=offset))
    items = [k for k, name in enumerate(names) if name != "data"]
    unequal = (counts[:, items] != counts[:, items[:1]]).any(axis=1)
    for i in np.flatnonzero(unequal).tolist():
        lengths = {names[k]: int(counts[i, k]) for k in items}
        refused[i] = f"{_BATCH_NAMES[key]} message with arrays of different lengths: {lengths}"
    out: dict[str, Any] = {  # arrays; "data" becomes bytes
        name: np.concatenate(part) if part else np.zeros(0, dtype)
        for part, (name, dtype) in zip(parts, fields, strict=True)
    }
    if "data" in names and not unequal.any():
        batch = np.repeat(np.arange(len(payloads)), counts[:, items[0]])
        stored = out["stored" if key == "raw_rx" else "length"]
        total = np.bincount(batch, weights=stored, minlength=len(payloads)).astype(np.int64)
        if key == "raw_rx":
            over = np.bincount(batch, weights=stored > out["length"], minlength=len(payloads))
            for i in np.flatnonzero(over).tolist():
                refused[i] = "raw rx batch stores more bytes of a read than it has"
        data_count = counts[:, names.index("data")]
        for i in np.flatnonzero(total != data_count).tolist():
            message = f"raw batch lengths add up to {total[i]} bytes, data has {data_count[i]}"
            refused.setdefault(i, message)
    if any(counts[i].any() for i in refused):  # it gave items: read the others again
        keep = [i for i in range(len(payloads)) if i not in refused]
        out, kept_counts, _ = decode_batches(key, [payloads[i] for i in keep])
        per_message = np.zeros(len(payloads), dtype=np.int64)
        per_message[keep] = kept_counts
        return out, per_message, refused
    if "data" in out:
        out["data"] = out["data"].tobytes()
    return out, counts[:, items[0]], refused


def _decode_batch(key: str, data: bytes) -> dict[str, Any]:
    """One batch message (``decode_batches``); raises ValueError on a malformed one."""
    out, _, refused = decode_batches(key, [data])
    if refused:
        raise ValueError(refused[0])
    return out


def _item_times(deltas_us: np.ndarray, first_ns: int) -> np.ndarray:
    """Absolute times (ns) of a batch's items from their deltas and the first item's time."""
    return first_ns + np.cumsum(deltas_us, dtype=np.int64) * 1000


def decode_setpoint_batch(
    data: bytes, log_time_ns: int | None = None, host_time_ns: int | None = None
) -> dict[str, np.ndarray]:
    """Arrays of a ``/bench/setpoints`` message (``SETPOINT_BATCH_SCHEMA``). Given the message's
    log and publish times, adds the absolute ``log_time_ns`` and ``host_time_ns`` of each
    setpoint (int64 ns). Raises ValueError on a malformed message."""
    out = _decode_batch("setpoints", data)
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
    out = _decode_batch("raw_tx", data)
    if log_time_ns is not None:
        out["log_time_ns"] = _item_times(out["log_time_delta_us"], log_time_ns)
    if host_time_ns is not None:
        out["host_time_ns"] = _item_times(out["host_time_delta_us"], host_time_ns)
    return out


def decode_can_batch(
    data: bytes, log_time_ns: int | None = None, host_time_ns: int | None = None
) -> dict[str, Any]:
    """Arrays of a ``/link/can`` message (``CAN_BATCH_SCHEMA``), ``data`` as bytes; given the
    message's times, the absolute ``log_time_ns`` and ``host_time_ns`` of each frame. Raises
    ValueError on a malformed message."""
    out = _decode_batch("can", data)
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
    out = _decode_batch("raw_rx", data)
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


def telemetry_raw_fields(rows: Any, scaling: Scaling) -> dict[str, np.ndarray]:
    """The raw protocol fields (int64 arrays ``ref_mdeg``, ``pot_raw``, ``load_raw``, ``u_mv``,
    ``current_ma``) of telemetry message bodies (``rows`` with the fields of
    ``TELEMETRY_DTYPE``, or a mapping of them), exactly as the OBC sent them, given the
    session's scaling."""
    with np.errstate(invalid="ignore"):  # a NaN (never written by the recorder) gives garbage
        return {
            "ref_mdeg": _scaled_back(rows["ref_deg"], 1e-3),
            "pot_raw": _scaled_back(rows["pot_deg"], scaling.pot_deg_per_lsb),
            "load_raw": _scaled_back(rows["load_nm"], scaling.load_nm_per_lsb),
            "u_mv": rows["u_mv"].astype(np.int64),
            "current_ma": rows["current_ma"].astype(np.int64),
        }
