"""Live data for the display: telemetry rows from the link engine's ring turned into the
latest sample and a few seconds of trace, in engineering units (deg, N m, V, A, OBC seconds).

Imports no textual. Fed at the UI's poll rate (about 20 Hz) with a batch of rows each time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

import protocol as p
from bench.engine.ring import TelemetryRing
from bench.telemetry import Scaling, TelemetryArrays

TRACE_WINDOW_S = 8.0
MAX_TRACE_SAMPLES = 40_000  # 8 s of full-rate telemetry (2 kHz), or 80 s at 500 Hz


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
    """The last ``window_s`` of OBC time: reference and both fin angles, plus the latest sample."""

    def __init__(self, scaling: Scaling, window_s: float = TRACE_WINDOW_S) -> None:
        self.scaling = scaling
        self.window_s = window_s
        self.t_s = np.empty(0)
        self.ref_deg = np.empty(0)
        self.pot_deg = np.empty(0)
        self.encoder_fin_deg = np.empty(0)
        self.latest: LiveSample | None = None
        self.samples = 0  # samples added in total

    def add(self, rows: np.ndarray) -> None:
        """Append rows as ``RemoteLink.telemetry_since`` returns them (ring ROW_COLUMNS)."""
        if not len(rows):
            return
        self.samples += len(rows)
        columns = TelemetryRing.columns(rows)
        tel = TelemetryArrays.from_raw(columns, self.scaling, columns["host_time_ns"])
        if len(self.t_s) and tel.t_s[0] < self.t_s[-1] - 1.0:
            self.clear()  # the OBC restarted (reconnect): its clock began again
        self.t_s = np.concatenate((self.t_s, tel.t_s))
        self.ref_deg = np.concatenate((self.ref_deg, tel.ref_deg))
        self.pot_deg = np.concatenate((self.pot_deg, tel.pot_deg))
        self.encoder_fin_deg = np.concatenate((self.encoder_fin_deg, tel.encoder_fin_deg))
        start = max(
            int(np.searchsorted(self.t_s, self.t_s[-1] - self.window_s, side="left")),
            len(self.t_s) - MAX_TRACE_SAMPLES,
        )
        if start > 0:
            self.t_s = self.t_s[start:]
            self.ref_deg = self.ref_deg[start:]
            self.pot_deg = self.pot_deg[start:]
            self.encoder_fin_deg = self.encoder_fin_deg[start:]
        last = len(tel) - 1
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
        self.t_s = self.ref_deg = self.pot_deg = self.encoder_fin_deg = np.empty(0)


def _state(value: int) -> p.ObcState | int:
    """A state this bench does not know (a newer OBC) stays a number (SPEC section 4)."""
    try:
        return p.ObcState(value)
    except ValueError:
        return value
