"""What the reader keeps of each channel of a session file, as it scans it."""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, Final

import numpy as np
from mcap.records import Channel

from bench.sessionfile.format import (
    BATCH_FIELDS,
    TELEMETRY_MESSAGE_DTYPE,
    TELEMETRY_MESSAGE_SIZE,
    decode_batches,
    decode_can_batch,
    decode_raw_batch,
    decode_raw_rx_batch,
    decode_setpoint_batch,
)
from bench.sessionfile.scan import MessageRun, run_dtype

__all__ = ["ChannelData", "decoder_for"]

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
class ChannelData:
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


def decoder_for(data: ChannelData) -> Callable[[bytes, int, int], Any]:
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
    if data.key == "can":
        return _tolerant(decode_can_batch)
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
