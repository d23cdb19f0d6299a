"""Live data for the display: telemetry frames from the link's ring buffer turned into the
latest sample and a few seconds of trace, in engineering units (deg, N m, V, A, OBC seconds).

Imports no textual. Fed at the UI's poll rate (about 20 Hz) with a batch of frames each time.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

import protocol as p
from bench.telemetry import Scaling, TelemetryArrays

TRACE_WINDOW_S = 8.0
MAX_TRACE_SAMPLES = 40_000  # 8 s of full-rate telemetry (2 kHz), or 80 s at 500 Hz


@dataclass(frozen=True)
class LiveSample:
    """The latest control-loop sample."""

    tick: int
    t_s: float
    state: p.ObcState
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
        self.frames = 0  # frames added in total

    def add(self, items: Sequence[tuple[int, Any]]) -> None:
        """Append ``(host_time_ns, frame)`` pairs as returned by ``Link.telemetry_since``."""
        messages = [msg for _host, msg in items]
        if not messages:
            return
        self.frames += len(messages)
        tel = TelemetryArrays.from_messages(messages, self.scaling)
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
            state=p.ObcState(int(tel.state[last])),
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
