"""Link health: rates, decoder and OBC counters, receive latency, OBC clock offset and drift."""

from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

import protocol as p

CLOCK_WINDOW = 5000  # telemetry frames kept for the clock fit (10 s at 500 Hz)


class ClockEstimator:
    """OBC clock against the host clock, from (tick, host receive time) pairs.

    offset: host time minus OBC time, from the *minimum* over the window (the frames that met
    the least delay), so that jitter does not bias it. drift: slope of host-minus-OBC time
    against OBC time, in ppm (a clock running at --speed X shows (1/X - 1) * 1e6).
    latency: each frame's delay beyond that minimum (the receive jitter the host adds).
    """

    def __init__(self, tick_rate_hz: int = 2000) -> None:
        self.tick_s = 1.0 / tick_rate_hz
        # (tick, host receive time ns) pairs: one deque, so that a pair is added (by the link's
        # reader) and copied (by whoever asks for an estimate) whole, never one half of it
        self._pairs: collections.deque[tuple[int, int]] = collections.deque(maxlen=CLOCK_WINDOW)
        self._lock = threading.Lock()

    def reset(self) -> None:
        with self._lock:
            self._pairs.clear()

    def add(self, tick: int, host_ns: int) -> None:
        with self._lock:
            self._pairs.append((tick, host_ns))

    def estimate(self) -> dict[str, float | None]:
        with self._lock:  # a copy only: the reader waits for no conversion
            copied = list(self._pairs)
        pairs = np.array(copied, dtype=np.int64).reshape(-1, 2)
        if len(pairs) < 10:
            return {
                "clock_offset_s": None,
                "clock_drift_ppm": None,
                "rx_latency_p50_ms": None,
                "rx_latency_p99_ms": None,
            }
        # times from the first pair's, in integers first: an epoch time in ns as a float64 is
        # good to 256 ns only, a drift of 13 ppm over the first 20 ms
        first_tick, first_host_ns = (int(x) for x in pairs[0])
        obc_s = (pairs[:, 0] - first_tick) * self.tick_s
        host_s = (pairs[:, 1] - first_host_ns) * 1e-9
        diff = host_s - obc_s
        slope, _intercept = np.polyfit(obc_s, diff, 1)
        detrended = diff - slope * obc_s
        floor = float(detrended.min())
        latency_ms = (detrended - floor) * 1e3
        offset_s = first_host_ns * 1e-9 - first_tick * self.tick_s
        return {
            "clock_offset_s": offset_s + float(diff[-1] - (detrended[-1] - floor)),
            "clock_drift_ppm": float(slope * 1e6),
            "rx_latency_p50_ms": float(np.percentile(latency_ms, 50)),
            "rx_latency_p99_ms": float(np.percentile(latency_ms, 99)),
        }


@dataclass
class LinkHealth:
    """Per-second link statistics, published live and recorded."""

    last: dict[str, Any] = field(default_factory=dict)
    _prev_rx: int = 0
    _prev_tx: int = 0
    _prev_host_ns: int = 0

    def update(
        self,
        counters: p.DecoderCounters,
        tx_frames: int,
        obc: p.LinkCounters | None,
        clock: ClockEstimator,
        host_ns: int,
    ) -> dict[str, Any]:
        elapsed_s = (host_ns - self._prev_host_ns) * 1e-9 if self._prev_host_ns else None
        stats: dict[str, Any] = {
            "rx_frames_per_s": (counters.frames_accepted - self._prev_rx) / elapsed_s
            if elapsed_s
            else None,
            "tx_frames_per_s": (tx_frames - self._prev_tx) / elapsed_s if elapsed_s else None,
            **{f"rx_{name}": value for name, value in counters.as_dict().items()},
            "tx_frames": tx_frames,
            **clock.estimate(),
        }
        if obc is not None:
            stats.update(
                obc_rx_frames=obc.frames_rx,
                obc_crc_failures=obc.crc_failures,
                obc_header_failures=obc.header_failures,
                obc_seq_gaps=obc.seq_gaps,
                obc_frames_lost=obc.frames_lost,
                obc_late_setpoints=obc.late_setpoints,
                obc_overruns=obc.overruns,
                obc_frame_timeouts=obc.frame_timeouts,
            )
        self._prev_rx = counters.frames_accepted
        self._prev_tx = tx_frames
        self._prev_host_ns = host_ns
        self.last = stats
        return stats


class HostStallMonitor:
    """How late this process's threads get to run: a thread that sleeps ``period_s`` over and
    over and records how much longer each sleep took (the OS scheduler, the GIL held by another
    thread, a garbage-collection pass, a frozen process). The setpoint lead adapts to the
    recent worst (``recent_worst_s``); link health shows the worst per second and overall."""

    def __init__(self, period_s: float = 0.005, window_s: float = 10.0) -> None:
        self.period_s = period_s
        self.window_s = window_s
        self.worst_s = 0.0  # since start
        self._period_worst_s = 0.0  # since the last ``take_period_worst_s``
        self._recent: collections.deque[tuple[float, float]] = collections.deque()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="host-stall-monitor", daemon=True)

    def start(self) -> HostStallMonitor:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(1.0)

    def record(self, stall_s: float, now: float | None = None) -> None:
        """One measured stall (s); public so that tests can feed it."""
        now = time.monotonic() if now is None else now
        with self._lock:
            self.worst_s = max(self.worst_s, stall_s)
            self._period_worst_s = max(self._period_worst_s, stall_s)
            if stall_s >= 0.001:
                self._recent.append((now, stall_s))
            while self._recent and self._recent[0][0] < now - self.window_s:
                self._recent.popleft()

    def recent_worst_s(self) -> float:
        """The worst stall of the last ``window_s``."""
        now = time.monotonic()
        with self._lock:
            while self._recent and self._recent[0][0] < now - self.window_s:
                self._recent.popleft()
            return max((stall for _t, stall in self._recent), default=0.0)

    def take_period_worst_s(self) -> float:
        with self._lock:
            worst, self._period_worst_s = self._period_worst_s, 0.0
            return worst

    def _run(self) -> None:
        period = self.period_s
        while not self._stop.is_set():
            before = time.monotonic()
            time.sleep(period)
            after = time.monotonic()
            self.record(max(0.0, after - before - period), after)
