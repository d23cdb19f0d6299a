"""The recorded telemetry rows put to use in bulk: the columns of the telemetry table (made
when asked for), the tick of each row, and the frames re-encoded from them (the raw stream)."""

from __future__ import annotations

from typing import Any, Final

import numpy as np

import protocol as p
from bench.sessionfile.format import NO_STREAM_OFFSET, telemetry_raw_fields
from bench.sessionfile.model import SAMPLE_FIELDS, TELEMETRY_TABLE_DTYPE
from bench.sessionfile.rawstream import RawStream, encode_frames
from bench.telemetry import Scaling
from protocol.messages import SAMPLES_PER_FULL_FRAME

__all__ = ["TelemetryColumns", "frame_rows", "rebuilt_frames", "setpoint_frames", "stream_offsets"]

# the recorded fields that telemetry_raw_fields() scales back
_RAW_FROM: Final = ("ref_deg", "pot_deg", "load_nm", "u_mv", "current_ma")


class TelemetryColumns:
    """The columns of ``telemetry_table()`` (each of its dtype there), each made from the
    recorded rows when first asked for: what needs only a few of them (``bench info``, the
    engineering units, the frames) never builds the whole table."""

    def __init__(self, data: Any, scaling: Scaling) -> None:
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
# the payloads, as protocol.messages packs them (packed: no alignment)
_TELEMETRY_PAYLOAD: Final = np.dtype(
    [("tick", "<u4"), *SAMPLE_FIELDS, ("state", "u1"), ("flags", "u1")]
)
_FULL_PAYLOAD: Final = np.dtype(
    [
        ("tick", "<u4"),
        ("state", "u1"),
        ("samples", [*SAMPLE_FIELDS, ("flags", "u1")], (SAMPLES_PER_FULL_FRAME,)),
    ]
)
_SETPOINT_PAYLOAD: Final = np.dtype([("apply_tick", "<u4"), ("ref_mdeg", "<i2")])
assert _TELEMETRY_PAYLOAD.itemsize == p.Telemetry.LAYOUT.size
assert _FULL_PAYLOAD.itemsize == p.TelemetryFull.LAYOUT.size
assert _SETPOINT_PAYLOAD.itemsize == p.Setpoint.LAYOUT.size


def _byte_rows(records: np.ndarray) -> np.ndarray:
    return records.view(np.uint8).reshape(len(records), records.dtype.itemsize)


def frame_rows(table: Any) -> tuple[np.ndarray, np.ndarray]:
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


def rebuilt_frames(table: Any) -> tuple[np.ndarray, list[np.ndarray], np.ndarray]:
    """The telemetry frames left out of /link/raw_rx, re-encoded: their stream offsets, frame
    rows (a byte matrix per layout) and host receive times."""
    if table is None or not len(table):
        return np.zeros(0, np.int64), [], np.zeros(0, np.int64)
    offsets = stream_offsets(table)
    standard, full = frame_rows(table)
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
        for name, _ in [*SAMPLE_FIELDS, ("flags", "u1")]:
            payload["samples"][name][:, k] = table[name][row]
    rows.append(encode_frames(p.MsgType.TELEMETRY_FULL, table["seq"][full], _byte_rows(payload)))
    first = full - (SAMPLES_PER_FULL_FRAME - 1)
    offsets_out = np.concatenate((offsets[standard], offsets[full])).astype(np.int64)
    hosts = np.concatenate((table["host_time_ns"][standard], table["host_time_ns"][first]))
    return offsets_out, rows, hosts


def stream_offsets(table: Any) -> np.ndarray:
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


def setpoint_frames(setpoints: Any) -> RawStream:
    """The SETPOINT frames of the setpoints (``SetpointArrays``), re-encoded, as the writes
    they were (left out of /link/raw_tx)."""
    payloads = np.empty(len(setpoints), dtype=_SETPOINT_PAYLOAD)
    payloads["apply_tick"] = setpoints.apply_tick & 0xFFFFFFFF
    payloads["ref_mdeg"] = setpoints.ref_mdeg
    frames = encode_frames(p.MsgType.SETPOINT, setpoints.seq, _byte_rows(payloads))
    size = frames.shape[1]
    return RawStream(
        setpoints.log_time_ns,
        setpoints.host_time_ns,
        np.arange(len(setpoints), dtype=np.int64) * size,
        np.full(len(setpoints), size, dtype=np.int64),
        frames.tobytes(),
    )
