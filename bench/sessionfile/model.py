"""What a session file gives: the types of :mod:`bench.sessionfile.reader`'s results."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Final

import numpy as np

from bench.sessionfile.format import TELEMETRY_DTYPE

__all__ = [
    "SAMPLE_FIELDS",
    "TELEMETRY_TABLE_DTYPE",
    "Event",
    "FaultEvent",
    "Gap",
    "RawSegment",
    "RecordedMessage",
    "SetpointArrays",
    "TopicInfo",
]

# the raw fields of a telemetry sample (protocol.TelemetrySample's but the flags), as the
# protocol packs them
SAMPLE_FIELDS: Final = [
    ("ref_mdeg", "<i2"),
    ("encoder_count", "<i4"),
    ("pot_raw", "<i2"),
    ("load_raw", "<i2"),
    ("u_mv", "<i2"),
    ("current_ma", "<i2"),
]
# Session.telemetry_table(): the recorded fields, the raw protocol fields they give back, and
# what the MCAP record carries (tick from the log time, seq, host receive time)
TELEMETRY_TABLE_DTYPE: Final = np.dtype(
    [
        ("tick", "<i8"),  # OBC tick, unwrapped past 2**32 (the wire carries it modulo 2**32)
        ("seq", "<u2"),
        *SAMPLE_FIELDS,
        *[
            (name, field[0])
            for name, field in (TELEMETRY_DTYPE.fields or {}).items()
            if name not in ("encoder_count", "u_mv", "current_ma")
        ],
        ("host_time_ns", "<i8"),
        ("log_time_ns", "<i8"),
    ]
)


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
class CanFrames:
    """The CAN frames of a CAN link (``/link/can``), in order: frame ``i`` has the identifier
    ``arbitration_id[i]``, the ``flags[i]`` of CAN_BATCH_SCHEMA and the data
    ``data[start[i]:start[i] + length[i]]``, at ``log_time_ns[i]`` and ``host_time_ns[i]``
    (int64 arrays, times to 1 us)."""

    log_time_ns: np.ndarray
    host_time_ns: np.ndarray
    arbitration_id: np.ndarray
    flags: np.ndarray
    start: np.ndarray
    length: np.ndarray
    data: bytes

    def __len__(self) -> int:
        return len(self.length)

    def frame_data(self, i: int) -> bytes:
        start = int(self.start[i])
        return self.data[start : start + int(self.length[i])]

    @classmethod
    def empty(cls) -> CanFrames:
        none = np.zeros(0, dtype=np.int64)
        return cls(none, none, none, none, none, none, b"")


@dataclass(frozen=True)
class RawSegment:
    """One read (rx) or write (tx) of the serial port (times in ns, to 1 us)."""

    log_time_ns: int
    host_time_ns: int
    data: bytes
