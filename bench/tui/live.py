"""Live data for the display: telemetry rows from the link engine's ring (or a recorded
session) kept as a minute or two of channels in engineering units (deg, V, A, N m against OBC
seconds), the latest sample, and the view on them (window, pause, channels).

Imports no textual. Fed at the UI's poll rate (about 20 Hz) with a batch of rows each time; the
columns are preallocated and appended in place (no copy of the whole history per batch).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

import protocol as p
from bench.engine.ring import TelemetryRing
from bench.telemetry import Scaling, TelemetryArrays

WINDOWS_S = (2.0, 10.0, 60.0)  # the view's time windows
TRACE_WINDOW_S = 10.0  # the default one
HISTORY_S = 130.0  # kept behind the newest sample: a paused 60 s view survives a minute more
MAX_SAMPLES = 270_000  # HISTORY_S of full-rate (2 kHz) telemetry

#: name -> (label, unit, TelemetryArrays column); the first three share the angle plot, drawn
#: in this order (the fin's potentiometer on top)
CHANNELS: dict[str, tuple[str, str, str]] = {
    "ref": ("reference", "deg", "ref_deg"),
    "enc": ("motor side (enc)", "deg", "encoder_fin_deg"),
    "pot": ("fin (pot)", "deg", "pot_deg"),
    "u": ("output", "V", "u_v"),
    "i": ("current", "A", "current_a"),
    "load": ("load", "N m", "load_nm"),
}
ANGLE_CHANNELS = ("ref", "enc", "pot")
DRIVE_CHANNELS = ("u", "i", "load")


@dataclass(frozen=True)
class LiveSample:
    """The latest control-loop sample."""

    tick: int
    t_s: float
    state: p.ObcState | int
    ref_deg: float
    pot_deg: float
    encoder_fin_deg: float
    encoder_count: int
    load_nm: float
    u_v: float
    current_a: float
    flags: int

    @property
    def flag_names(self) -> list[str]:
        return [flag.name.lower() for flag in p.TelemetryFlag if self.flags & flag and flag.name]


class TraceBuffer:
    """The last ``history_s`` of OBC time for every channel, plus the latest sample.

    ``t_s`` and the channel arrays (``column(name)``) are views of preallocated storage: valid
    until the next ``add``.
    """

    def __init__(
        self,
        scaling: Scaling,
        window_s: float = TRACE_WINDOW_S,
        *,
        history_s: float = HISTORY_S,
        max_samples: int = MAX_SAMPLES,
    ) -> None:
        self.scaling = scaling
        self.window_s = window_s  # kept for callers that read it; the view has its own
        self.history_s = max(history_s, window_s)
        self.max_samples = max_samples
        self._capacity = 2 * max_samples
        self._t = np.empty(self._capacity)
        self._data = {name: np.empty(self._capacity) for name in CHANNELS}
        self._start = self._end = 0
        self.latest: LiveSample | None = None
        self.samples = 0  # samples added in total
        self.version = 0  # bumped by every add that changed the data

    # ------------------------------------------------------------------ reading

    @property
    def t_s(self) -> np.ndarray:
        return self._t[self._start : self._end]

    def column(self, name: str) -> np.ndarray:
        return self._data[name][self._start : self._end]

    @property
    def ref_deg(self) -> np.ndarray:
        return self.column("ref")

    @property
    def pot_deg(self) -> np.ndarray:
        return self.column("pot")

    @property
    def encoder_fin_deg(self) -> np.ndarray:
        return self.column("enc")

    def __len__(self) -> int:
        return self._end - self._start

    # ------------------------------------------------------------------ writing

    def add(self, rows: np.ndarray) -> None:
        """Append rows as ``RemoteLink.telemetry_since`` returns them (ring ROW_COLUMNS)."""
        if not len(rows):
            return
        columns = TelemetryRing.columns(rows)
        self.add_arrays(TelemetryArrays.from_raw(columns, self.scaling, columns["host_time_ns"]))

    def add_arrays(self, tel: TelemetryArrays) -> None:
        """Append telemetry in engineering units (a replay feeds a recorded session)."""
        count = len(tel)
        if not count:
            return
        self.samples += count
        self.version += 1
        if len(self) and tel.t_s[0] < self._t[self._end - 1] - 1.0:
            self.clear()  # the OBC restarted (reconnect): its clock began again
        if count > self.max_samples:
            tel = tel.select(np.arange(count) >= count - self.max_samples)
            count = self.max_samples
        if self._end + count > self._capacity:  # move the kept history to the front
            keep = min(len(self), self.max_samples - count)
            first = self._end - keep
            self._t[:keep] = self._t[first : self._end]
            for values in self._data.values():
                values[:keep] = values[first : self._end]
            self._start, self._end = 0, keep
        end = self._end + count
        self._t[self._end : end] = tel.t_s
        for name, (_label, _unit, attribute) in CHANNELS.items():
            self._data[name][self._end : end] = getattr(tel, attribute)
        self._end = end
        horizon = self._t[end - 1] - self.history_s
        first = int(np.searchsorted(self._t[self._start : end], horizon, side="left"))
        self._start = max(self._start + first, end - self.max_samples)
        last = count - 1
        self.latest = LiveSample(
            tick=int(tel.tick[last]),
            t_s=float(tel.t_s[last]),
            state=_state(int(tel.state[last])),
            ref_deg=float(tel.ref_deg[last]),
            pot_deg=float(tel.pot_deg[last]),
            encoder_fin_deg=float(tel.encoder_fin_deg[last]),
            encoder_count=int(tel.encoder_count[last]),
            load_nm=float(tel.load_nm[last]),
            u_v=float(tel.u_v[last]),
            current_a=float(tel.current_a[last]),
            flags=int(tel.flags[last]),
        )

    def clear(self) -> None:
        self._start = self._end = 0
        self.version += 1


@dataclass
class TraceView:
    """What the operator looks at: the window, whether it is paused (and where), the channels.

    Paused, the view stays on the OBC time it was paused at while the buffer keeps filling, so
    that resuming loses nothing; ``offset_s`` pans a paused view back in time.
    """

    window_s: float = TRACE_WINDOW_S
    paused_at_s: float | None = None
    offset_s: float = 0.0
    channels: set[str] = field(default_factory=lambda: {"ref", "pot", "enc", "u", "i"})

    @property
    def paused(self) -> bool:
        return self.paused_at_s is not None

    def t_end(self, latest_s: float) -> float:
        """The right edge of the view, OBC s."""
        if self.paused_at_s is None:
            return latest_s
        return self.paused_at_s - self.offset_s

    def toggle_pause(self, latest_s: float) -> bool:
        """Pause at ``latest_s`` or resume; returns whether it is paused now."""
        if self.paused_at_s is None:
            self.paused_at_s = latest_s
        else:
            self.paused_at_s, self.offset_s = None, 0.0
        return self.paused

    def next_window(self) -> float:
        """The next of WINDOWS_S (2, 10, 60 s, then 2 again)."""
        index = WINDOWS_S.index(self.window_s) if self.window_s in WINDOWS_S else -1
        self.window_s = WINDOWS_S[(index + 1) % len(WINDOWS_S)]
        return self.window_s

    def pan(self, fraction: float, history_s: float) -> None:
        """Move a paused view by ``fraction`` of its window (positive: back in time)."""
        if self.paused_at_s is None:
            return
        limit = max(history_s - self.window_s, 0.0)
        self.offset_s = min(max(self.offset_s + fraction * self.window_s, 0.0), limit)


def _state(value: int) -> p.ObcState | int:
    """A state this bench does not know (a newer OBC) stays a number (SPEC section 4)."""
    try:
        return p.ObcState(value)
    except ValueError:
        return value
