"""How the recorder encodes what it records (writer side only): the split of each read into what
the file stores and what it re-creates, the batch messages, and the JSON payloads.

The deduplication of the received bytes (format 4, ``RAW_RX_BATCH_SCHEMA``): a read keeps only
its *residue*, its bytes without those of every TELEMETRY/TELEMETRY_FULL frame of this protocol
version's layout that ends in it (also the part of such a frame that is in this read when it
began in an earlier one; the earlier read keeps its part). Those frames are re-encoded from their
``/obc/telemetry`` messages, which give their place in the stream (``stream_skip``); the
reader's ``Session.raw("rx")`` puts each read back together.
"""

from __future__ import annotations

import itertools
import json
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Final, NamedTuple

import numpy as np

import protocol as p
from bench.sessionfile.format import (
    CDR_HEADER,
    ENCODER_FIN_DEG_GRID,
    REBUILT_PAYLOAD_SIZES,
    TELEMETRY_MESSAGE_DTYPE,
    TELEMETRY_MESSAGE_SIZE,
    encode_sequences,
)
from bench.sessionfile.metadata import enum_name
from bench.sessionfile.summary import encoded_item_times
from bench.telemetry import Scaling, TelemetryArrays, raw_rows

__all__ = [
    "Batch",
    "ReadSplit",
    "TelemetryMessages",
    "can_batches",
    "json_bytes",
    "raw_batches",
    "reply_payload",
    "setpoint_batches",
    "split_read",
    "status_payload",
    "telemetry_messages",
]

# one decoded frame, as protocol.StreamDecoder.feed_frames_at gives it: (seq, msg_type, message
# or None if malformed, stream offset of its first byte, payload length)
DecodedFrame = tuple[int, int, Any, int, int]


@dataclass(slots=True)
class ReadSplit:
    """One read split for the file (:func:`split_read`)."""

    stream_offset: int  # offset of the read's first byte in the received stream
    length: int  # bytes read
    residue: bytes  # the read's bytes minus those of the frames in ``rebuilt``
    # (seq, message, stream offset) of every telemetry frame left out of ``residue``
    rebuilt: list[tuple[int, Any, int]]


def split_read(data: bytes, stream_offset: int, frames: Sequence[DecodedFrame]) -> ReadSplit:
    """Split the read ``data`` at ``stream_offset`` given the frames decoded from it (those that
    end in it): leave out of it every accepted TELEMETRY/TELEMETRY_FULL frame of the layout's
    exact size (the file re-creates those from their telemetry records)."""
    start = stream_offset
    rebuilt: list[tuple[int, Any, int]] = []
    pieces: list[bytes] = []
    pos = start  # stream offset up to which ``data`` has been split
    sizes = REBUILT_PAYLOAD_SIZES
    for seq, msg_type, msg, offset, length in frames:
        if msg is not None and sizes.get(msg_type) == length:
            cut = offset if offset > start else start
            if cut > pos:
                pieces.append(data[pos - start : cut - start])
            pos = offset + length + p.FRAME_OVERHEAD
            rebuilt.append((seq, msg, offset))
    if pos == start:
        residue = bytes(data)
    else:
        pieces.append(data[pos - start :])
        residue = b"".join(pieces)
    return ReadSplit(start, len(data), residue, rebuilt)


# --------------------------------------------------------------------------------------------
# Batches (SETPOINT_BATCH_SCHEMA, RAW_BATCH_SCHEMA, RAW_RX_BATCH_SCHEMA)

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


# one batch message: (log_time_ns, host_time_ns, payload, its items' log times as a reader
# decodes them)
Batch = tuple[int, int, bytes, np.ndarray]


def setpoint_batches(rows: list[tuple[int, int, int, int, int]]) -> Iterator[Batch]:
    """The ``/bench/setpoints`` messages (:data:`Batch`) of the setpoints ``(apply_tick,
    ref_mdeg, seq, log_ns, host_ns)`` of one chunk."""
    apply_tick, ref_mdeg, seq, log_ns, host_ns = (
        np.array(c, dtype=np.int64) for c in zip(*rows, strict=True)
    )
    for start, stop in _time_runs(log_ns, host_ns):
        data = encode_sequences(
            [
                apply_tick[start:stop].astype("<u4"),
                ref_mdeg[start:stop].astype("<i2"),
                seq[start:stop].astype("<u2"),
                _time_deltas(log_ns[start:stop]),
                _time_deltas(host_ns[start:stop]),
            ]
        )
        items = encoded_item_times(log_ns[start:stop])
        yield int(log_ns[start]), int(host_ns[start]), data, items


def can_batches(frames: list[tuple[int, int, int, int, bytes]]) -> Iterator[Batch]:
    """The ``/link/can`` messages (CAN_BATCH_SCHEMA, :data:`Batch`) of one chunk's frames
    ``(log ns, host ns, arbitration id, flags, data)``."""
    log_ns = np.array([f[0] for f in frames], dtype=np.int64)
    host_ns = np.array([f[1] for f in frames], dtype=np.int64)
    for start, stop in _time_runs(log_ns, host_ns):
        run = frames[start:stop]
        arrays = [
            np.array([f[2] for f in run], dtype="<u4"),
            np.array([f[3] for f in run], dtype="u1"),
            np.array([len(f[4]) for f in run], dtype="u1"),
            _time_deltas(log_ns[start:stop]),
            _time_deltas(host_ns[start:stop]),
            np.frombuffer(b"".join(f[4] for f in run), dtype="u1"),
        ]
        items = encoded_item_times(log_ns[start:stop])
        yield int(log_ns[start]), int(host_ns[start]), encode_sequences(arrays), items


def raw_batches(segments: list[tuple[Any, ...]], rx: bool) -> Iterator[Batch]:
    """The ``/link/raw_rx`` (``rx``: segments ``(residue, log, host, stream offset, length)``)
    or ``/link/raw_tx`` messages (segments ``(bytes, log, host)``) of one chunk
    (:data:`Batch`)."""
    log_ns = np.array([s[1] for s in segments], dtype=np.int64)
    host_ns = np.array([s[2] for s in segments], dtype=np.int64)
    for start, stop in _time_runs(log_ns, host_ns):
        run = segments[start:stop]
        residues = np.frombuffer(b"".join(s[0] for s in run), dtype="u1")
        times = [_time_deltas(log_ns[start:stop]), _time_deltas(host_ns[start:stop])]
        if rx:
            offsets = np.array([s[3] for s in run], dtype=np.int64)
            lengths = np.array([s[4] for s in run], dtype=np.int64)
            stored = np.array([len(s[0]) for s in run], dtype=np.int64)
            skip = offsets - np.concatenate(([0], (offsets + lengths)[:-1]))
            times[1] = _rx_host_deltas(host_ns[start:stop], stored < lengths)
            arrays = [skip.astype("<u8"), lengths.astype("<u2"), stored.astype("<u2")]
        else:
            arrays = [np.array([len(s[0]) for s in run], dtype="<u2")]
        items = encoded_item_times(log_ns[start:stop])
        yield run[0][1], run[0][2], encode_sequences([*arrays, *times, residues]), items


# --------------------------------------------------------------------------------------------
# Telemetry (TELEMETRY_SCHEMA)

_CDR_HEADER_U32: Final = int.from_bytes(CDR_HEADER, "little")


class TelemetryMessages(NamedTuple):
    """The ``/obc/telemetry`` messages of some frames (a full-rate frame gives four)."""

    log_times: list[int]  # ns: the ticks (at least 0)
    payloads: list[bytes]  # CDR, engineering units from bench.telemetry
    hosts: list[int]  # publish times: host receive times
    seqs: list[int]  # MCAP sequences: the frames' sequence numbers
    ticks: np.ndarray  # each row's tick (a full-rate frame at boot has some below 0)
    profile: np.ndarray  # each row's profile (0 standard, 1 full-rate)


def telemetry_messages(
    pending: list[tuple[Any, int, int, int]], scaling: Scaling, ns_per_tick: int
) -> TelemetryMessages:
    """The ``/obc/telemetry`` messages of frames ``(message with its tick unwrapped, host time,
    seq, stream_skip)``."""
    frames = []
    hosts: list[int] = []
    seqs: list[int] = []
    profile: list[int] = []
    sample_index: list[int] = []
    offsets: list[int] = []
    for msg, host, seq, offset in pending:
        frames.append(msg)
        full = isinstance(msg, p.TelemetryFull)
        n = len(msg.samples) if full else 1
        hosts.extend([host] * n)
        seqs.extend([seq & 0xFFFF] * n)
        profile.extend([1 if full else 0] * n)
        sample_index.extend(range(n) if full else (0,))
        offsets.extend([offset] * n)
    raw, _ = raw_rows(frames)
    eng = TelemetryArrays.from_raw(raw, scaling)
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
    log_times = (np.maximum(eng.tick, 0) * ns_per_tick).tolist()
    return TelemetryMessages(log_times, payloads, hosts, seqs, eng.tick, rec["profile"])


# --------------------------------------------------------------------------------------------
# JSON payloads


def reply_payload(msg: Any) -> tuple[str, dict[str, Any]]:
    """The topic key and JSON payload of an ACK, NAK, CONFIG_REPORT or IDENT (``Recorder.
    write_reply``); any other protocol message goes to ``replies`` with its type name."""
    if not hasattr(msg, "_asdict"):
        raise TypeError(f"write_reply takes a protocol message, not {msg!r}")
    if isinstance(msg, p.Ack | p.Nak):
        payload: dict[str, Any] = {
            "type": "ACK" if isinstance(msg, p.Ack) else "NAK",
            **msg._asdict(),
            "cmd_name": enum_name(p.MsgType, msg.cmd_type),
        }
        if isinstance(msg, p.Nak):
            payload["code_name"] = enum_name(p.NakCode, msg.code)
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
    return key, payload


def status_payload(msg: Any) -> tuple[str, dict[str, Any]]:
    """The topic key and JSON payload of a STATUS, FAULT or LINK_COUNTERS
    (``Recorder.write_status``)."""
    payload: dict[str, Any] = msg._asdict()
    if isinstance(msg, p.Status):
        payload["state_name"] = enum_name(p.ObcState, msg.state)
        payload["prev_state_name"] = enum_name(p.ObcState, msg.prev_state)
        payload["reason_name"] = enum_name(p.StatusReason, msg.reason)
        key = "status"
    elif isinstance(msg, p.Fault):
        payload["code_name"] = enum_name(p.FaultCode, msg.code)
        payload["state_name"] = enum_name(p.ObcState, msg.state)
        key = "faults"
    elif isinstance(msg, p.LinkCounters):
        key = "link_counters"
    else:
        raise TypeError(f"write_status takes Status, Fault or LinkCounters, not {msg!r}")
    return key, payload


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


def json_bytes(payload: Mapping[str, Any]) -> bytes:
    """Compact JSON; NaN and infinities become null, numpy scalars plain numbers, bytes hex."""
    try:
        text = json.dumps(payload, separators=(",", ":"), allow_nan=False, default=_json_default)
    except ValueError:
        plain = json.loads(json.dumps(payload, default=_json_default))
        text = json.dumps(_finite(plain), separators=(",", ":"), allow_nan=False)
    return text.encode()
