"""Keep the link engine's threads on time, in the engine process (``bench.engine.server``).

The reader, heartbeat and setpoint-streaming threads need the GIL within a few ms (the
real-time setpoint lead is 100 ms at least, the OBC watchdog 100 ms). Measured when the link
still ran in the UI's process, on a loaded 2-core PC, 2 s square waves at real time:

* A full (generation 2) garbage collection holds the GIL while it scans every tracked object:
  70-150 ms with a large heap, every few seconds: watchdog faults. The streamer pauses the
  collector while it streams; this policy also covers the rest (configure, arm, the end of a
  test, idle time): the objects that exist once the engine is up are frozen, no full
  collection starts by itself, and one runs every 30 s only while no test runs. Young
  collections (a few ms) stay automatic.
* With the default 5 ms switch interval the streamer still sent 15-56 late setpoints per test;
  with 1 ms, none in most runs.

The engine's own process keeps the UI's objects out of its heap altogether (the reason it is
a process of its own; see ``bench/engine/__init__.py``).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import sys
import time

IDLE_FULL_COLLECT_PERIOD_S = 30.0
SWITCH_INTERVAL_S = 0.001
_NEVER = 1 << 30  # a generation-2 threshold that is never reached


class RealtimePolicy:
    """``start()`` once the UI is built, ``idle()`` from a timer, ``stop()`` on exit."""

    def __init__(self, period_s: float = IDLE_FULL_COLLECT_PERIOD_S) -> None:
        self.period_s = period_s
        self._saved: tuple[tuple[int, int, int], float] | None = None
        self._last_full = time.monotonic()
        self.full_collections = 0

    @property
    def active(self) -> bool:
        return self._saved is not None

    def start(self) -> None:
        if self._saved is not None:
            return
        thresholds = gc.get_threshold()
        self._saved = (thresholds, sys.getswitchinterval())
        gc.collect()
        gc.freeze()
        gc.set_threshold(thresholds[0], thresholds[1], _NEVER)
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        self._last_full = time.monotonic()

    def idle(self) -> None:
        """Call when no test runs: a full collection if one is due, and the C heap's free
        pages given back (:func:`trim_heap`)."""
        if self._saved is None or time.monotonic() - self._last_full < self.period_s:
            return
        gc.collect()
        trim_heap()
        self.full_collections += 1
        self._last_full = time.monotonic()

    def stop(self) -> None:
        """Restore the collector's thresholds and the switch interval; unfreeze."""
        if self._saved is None:
            return
        thresholds, interval = self._saved
        gc.set_threshold(*thresholds)
        sys.setswitchinterval(interval)
        gc.unfreeze()
        self._saved = None


def _malloc_trim() -> object | None:
    """glibc's ``malloc_trim``, or None (another C library)."""
    name = ctypes.util.find_library("c")
    try:
        return getattr(ctypes.CDLL(name), "malloc_trim", None) if name else None
    except OSError:
        return None


_MALLOC_TRIM = _malloc_trim()


def trim_heap() -> None:
    """Give the free pages of the C heap back to the system (glibc's ``malloc_trim(0)``, as
    Dask's workers do): each test's arrays and frame lists are freed in pieces that glibc
    otherwise keeps (20 one-minute tests back to back: 3.0 MB of growth without, 1.0 MB
    with; ``benchmarks/soak.py``)."""
    if _MALLOC_TRIM is not None:
        _MALLOC_TRIM(0)  # type: ignore[operator]
