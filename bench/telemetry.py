"""Telemetry in engineering units: raw protocol samples -> numpy columns (deg, N m, V, A, s).

One place for the conversion that recording, export, analysis and display all need. Times are
on the OBC clock: ``t_s = tick / tick_rate_hz``.
"""

from __future__ import annotations

import threading
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

import protocol as p
from protocol.messages import MA_PER_A, MDEG_PER_DEG, MV_PER_V
from protocol.scaling import encoder_fin_deg_array

# raw columns, in protocol units, as recorded
RAW_COLUMNS = (
    "tick",
    "ref_mdeg",
    "encoder_count",
    "pot_raw",
    "load_raw",
    "u_mv",
    "current_ma",
    "state",
    "flags",
)


@dataclass(frozen=True, slots=True)
class Scaling:
    """The conversions the OBC publishes in IDENT."""

    tick_rate_hz: int
    encoder_counts_per_rev: int
    gear_ratio: float
    gear_model: int
    pot_deg_per_lsb: float
    load_nm_per_lsb: float
    max_current_a: float

    @classmethod
    def from_ident(cls, ident: p.Ident) -> Scaling:
        return cls(
            tick_rate_hz=ident.tick_rate_hz,
            encoder_counts_per_rev=ident.encoder_counts_per_rev,
            gear_ratio=ident.gear_ratio,
            gear_model=ident.gear_model,
            pot_deg_per_lsb=ident.pot_deg_per_lsb,
            load_nm_per_lsb=ident.load_nm_per_lsb,
            max_current_a=ident.max_current_a,
        )

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class TelemetryArrays:
    """Telemetry columns in engineering units, one row per control-loop sample."""

    tick: np.ndarray  # int64, OBC ticks (unwrapped past 2**32)
    t_s: np.ndarray  # OBC clock, s
    ref_deg: np.ndarray  # reference applied by the OBC
    encoder_count: np.ndarray  # int64
    motor_deg: np.ndarray  # motor shaft angle from the encoder
    encoder_fin_deg: np.ndarray  # fin-equivalent angle of the gear output (no backlash)
    pot_deg: np.ndarray  # fin angle from the potentiometer
    load_nm: np.ndarray  # torsion-bar torque from the load cell
    u_v: np.ndarray  # controller output
    current_a: np.ndarray  # commanded driver current
    state: np.ndarray  # ObcState
    flags: np.ndarray  # TelemetryFlag bits
    host_time_ns: np.ndarray | None = None  # host receive time, per frame (repeated per sample)

    def __len__(self) -> int:
        return len(self.tick)

    @property
    def saturated(self) -> np.ndarray:
        return (self.flags & p.TelemetryFlag.SATURATED) != 0

    @property
    def rate_limited(self) -> np.ndarray:
        return (self.flags & p.TelemetryFlag.RATE_LIMITED) != 0

    def select(self, mask: np.ndarray) -> TelemetryArrays:
        values: dict[str, Any] = {
            name: (None if getattr(self, name) is None else getattr(self, name)[mask])
            for name in self.__dataclass_fields__
        }
        return TelemetryArrays(**values)

    def between_ticks(self, start_tick: int, end_tick: int) -> TelemetryArrays:
        """Rows with start_tick <= tick < end_tick."""
        return self.select((self.tick >= start_tick) & (self.tick < end_tick))

    @classmethod
    def from_raw(
        cls,
        raw: Mapping[str, np.ndarray],
        scaling: Scaling,
        host_time_ns: np.ndarray | None = None,
    ) -> TelemetryArrays:
        """From raw columns (RAW_COLUMNS, protocol units)."""
        tick = unwrap_ticks(np.asarray(raw["tick"], dtype=np.int64))
        encoder = np.asarray(raw["encoder_count"], dtype=np.int64)
        return cls(
            tick=tick,
            t_s=tick / float(scaling.tick_rate_hz),
            ref_deg=np.asarray(raw["ref_mdeg"], dtype=np.float64) / MDEG_PER_DEG,
            encoder_count=encoder,
            motor_deg=encoder * (360.0 / scaling.encoder_counts_per_rev),
            encoder_fin_deg=encoder_fin_deg_array(
                encoder, scaling.encoder_counts_per_rev, scaling.gear_ratio, scaling.gear_model
            ),
            pot_deg=np.asarray(raw["pot_raw"], dtype=np.float64) * scaling.pot_deg_per_lsb,
            load_nm=np.asarray(raw["load_raw"], dtype=np.float64) * scaling.load_nm_per_lsb,
            u_v=np.asarray(raw["u_mv"], dtype=np.float64) / MV_PER_V,
            current_a=np.asarray(raw["current_ma"], dtype=np.float64) / MA_PER_A,
            state=np.asarray(raw["state"], dtype=np.int64),
            flags=np.asarray(raw["flags"], dtype=np.int64),
            host_time_ns=None if host_time_ns is None else np.asarray(host_time_ns, np.int64),
        )

    @classmethod
    def from_messages(
        cls,
        messages: Iterable[p.Telemetry | p.TelemetryFull],
        scaling: Scaling,
        host_time_ns: Iterable[int] | None = None,
    ) -> TelemetryArrays:
        """From decoded TELEMETRY / TELEMETRY_FULL frames (full-rate frames give 4 rows)."""
        raw, hosts = raw_rows(messages, host_time_ns)
        return cls.from_raw(raw, scaling, hosts)


def frame_rows(msg: p.Telemetry | p.TelemetryFull, host_ns: int = 0) -> list[tuple[int, ...]]:
    """The samples of one frame as rows of RAW_COLUMNS plus its host receive time (a full-rate
    frame gives its four, the last at the frame's tick)."""
    if isinstance(msg, p.TelemetryFull):
        n = len(msg.samples)
        return [
            (msg.tick - (n - 1 - k), *s[:6], msg.state, s.flags, host_ns)
            for k, s in enumerate(msg.samples)
        ]
    return [(*msg, host_ns)]


ROW_BLOCK = 4096  # rows gathered before they are packed into an array


class RawRows:
    """Telemetry rows (RAW_COLUMNS and the host receive time), appended frame by frame by one
    thread and read by others, kept compact: 80 bytes a sample in int64 blocks, where decoded
    frames kept in a list take about a kilobyte (an hour-long test at 500 Hz: 144 MB, not
    2 GB)."""

    COLUMNS = (*RAW_COLUMNS, "host_time_ns")

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._blocks: list[np.ndarray] = []
        self._pending: list[tuple[int, ...]] = []
        self.count = 0  # rows so far

    def add(self, rows: list[tuple[int, ...]]) -> None:
        with self._lock:
            self._pending.extend(rows)
            self.count += len(rows)
            if len(self._pending) >= ROW_BLOCK:
                self._blocks.append(np.array(self._pending, dtype=np.int64))
                self._pending = []

    def table(self, start: int = 0) -> np.ndarray:
        """Rows ``start`` onwards as one int64 array, a column per name in COLUMNS."""
        with self._lock:
            blocks, pending = list(self._blocks), list(self._pending)
        parts, offset = [], 0
        for block in blocks:
            if offset + len(block) > start:
                parts.append(block[max(start - offset, 0) :])
            offset += len(block)
        if pending:
            tail = np.array(pending, dtype=np.int64)
            parts.append(tail[max(start - offset, 0) :])
        if not parts:
            return np.empty((0, len(self.COLUMNS)), dtype=np.int64)
        return np.concatenate(parts) if len(parts) > 1 else parts[0]

    def columns(self) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """Raw columns (``TelemetryArrays.from_raw``) and the host receive times."""
        table = self.table()
        raw = {name: table[:, i] for i, name in enumerate(RAW_COLUMNS)}
        return raw, table[:, len(RAW_COLUMNS)]


def raw_rows(
    messages: Iterable[p.Telemetry | p.TelemetryFull], host_time_ns: Iterable[int] | None = None
) -> tuple[dict[str, np.ndarray], np.ndarray | None]:
    """Raw columns from frames, expanding full-rate frames to their four samples."""
    rows = RawRows()
    if host_time_ns is None:
        for msg in messages:
            rows.add(frame_rows(msg))
        return rows.columns()[0], None
    for msg, host in zip(messages, host_time_ns, strict=True):
        rows.add(frame_rows(msg, host))
    return rows.columns()


def unwrap_ticks(tick: np.ndarray) -> np.ndarray:
    """Undo the u32 wrap of the OBC tick counter (monotonic input assumed)."""
    if len(tick) < 2:
        return tick
    wraps = np.cumsum(np.diff(tick) < -(1 << 31))
    return tick + np.concatenate(([0], wraps)) * (1 << 32)
