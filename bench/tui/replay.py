"""Replay of a recorded session, without any widget: the telemetry in engineering units, the
tests it recorded (from their test_start / test_end events), and the campaign's analysis run
on a span the operator chooses.

Imports no textual. ``load_replay`` reads the whole file: call it from a worker thread.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np

from bench.analysis import AnalysisSettings
from bench.experiments import analyse_sine, analyse_square, analyse_step
from bench.results import TestResult
from bench.runner import WaveformRun
from bench.sessionfile.reader import read_session
from bench.telemetry import TelemetryArrays

ANALYSES = ("square", "step", "sine")
DEFAULT_MAX_CURRENT_A = 6.0


@dataclass(frozen=True)
class RecordedRun:
    """A test the session recorded: its name, waveform and span on the OBC clock."""

    name: str
    kind: str
    params: dict[str, Any]
    t_start_s: float
    t_end_s: float

    @property
    def analysis(self) -> str:
        """The analysis that fits its waveform (sine for a sine, else step metrics)."""
        return self.kind if self.kind in ANALYSES else "square"


@dataclass
class ReplayData:
    path: Path
    telemetry: TelemetryArrays
    runs: list[RecordedRun] = field(default_factory=list)
    truncated: bool = False
    message_count: int = 0
    max_current_a: float = DEFAULT_MAX_CURRENT_A
    damage: str | None = None  # where and why the reading stopped, if it did
    recording_now: bool = False  # the file this bench is writing: its end is not written yet

    @property
    def t_first_s(self) -> float:
        return float(self.telemetry.t_s[0]) if len(self.telemetry) else 0.0

    @property
    def t_last_s(self) -> float:
        return float(self.telemetry.t_s[-1]) if len(self.telemetry) else 0.0

    def describe(self) -> str:
        if self.recording_now and self.truncated:
            state = "being recorded now (read up to its last whole chunk)"
        elif self.damage:  # cut short, or a damaged stretch skipped (the rest read)
            state = f"damaged: {self.damage}"
        elif self.truncated:
            state = "cut short (read up to there)"
        else:
            state = "complete"
        # the path is in the field above: what the file holds first, so that a narrow
        # screen's two lines show it
        return (
            f"{len(self.runs)} test(s), {self.t_last_s - self.t_first_s:.1f} s of OBC time, "
            f"{state}; {len(self.telemetry):,} samples, {self.message_count:,} messages"
        )


def load_replay(path: str | Path, *, recording_now: bool = False) -> ReplayData:
    """Read a session file (complete, in progress or cut short); SessionFileError if it is
    not one. ``recording_now``: it is the file this bench is writing."""
    session = read_session(path)
    tel = session.telemetry()
    runs: list[RecordedRun] = []
    open_runs: dict[str, tuple[float, dict[str, Any]]] = {}
    for event in session.events():
        t_s = event.log_time_ns / 1e9
        if event.kind == "test_start":
            waveform = event.fields.get("waveform", {})
            open_runs[event.text] = (t_s, waveform if isinstance(waveform, dict) else {})
        elif event.kind == "test_end" and event.text in open_runs:
            start, waveform = open_runs.pop(event.text)
            kind = str(waveform.get("kind", ""))
            params = {k: v for k, v in waveform.items() if k != "kind"}
            start, end = _waveform_span(tel, start, t_s, event.fields.get("waveform_ticks"))
            runs.append(RecordedRun(event.text, kind, params, start, end))
    max_current = session.scaling.max_current_a if session.scaling else DEFAULT_MAX_CURRENT_A
    return ReplayData(
        Path(path),
        tel,
        runs,
        session.truncated,
        session.message_count,
        max_current,
        session.damage,
        recording_now,
    )


def _waveform_span(
    tel: TelemetryArrays, start_s: float, end_s: float, ticks: Any
) -> tuple[float, float]:
    """The span of a test's waveform, on the OBC clock: the telemetry from its first tick to
    the tick after its last setpoint's hold, within the test's events (which also hold the
    lead-in and the return to rest, which the live analysis never sees: a step analysed with
    its return to rest took the return's edge). Sessions recorded before test_end carried
    ``waveform_ticks``, or a test stopped before its waveform began: the events' span."""
    if not (isinstance(ticks, list) and len(ticks) == 2 and all(type(v) is int for v in ticks)):
        return start_s, end_s
    within = np.flatnonzero((tel.t_s >= start_s) & (tel.t_s <= end_s))
    ticks_in = tel.tick[within]
    first = within[ticks_in >= ticks[0]]
    if first.size == 0:
        return start_s, end_s
    after = within[ticks_in >= ticks[1]]
    stop = float(tel.t_s[after[0]]) if after.size else end_s
    return float(tel.t_s[first[0]]), stop


@dataclass(frozen=True)
class _Span:
    """What the analysis functions read of a run: its telemetry."""

    telemetry: TelemetryArrays


def analyse_span(
    data: ReplayData,
    t_start_s: float,
    t_end_s: float,
    analysis: str,
    freq_hz: float | None = None,
    settings: AnalysisSettings | None = None,
) -> TestResult:
    """The campaign's analysis (``analyse_square`` / ``analyse_step`` / ``analyse_sine``) on
    ``t_start_s <= t < t_end_s``; ValueError names what is wrong with the span."""
    if analysis not in ANALYSES:
        raise ValueError(f"analysis: pick one of {', '.join(ANALYSES)}")
    for name, value in (("from", t_start_s), ("to", t_end_s)):
        if not math.isfinite(value):
            raise ValueError(f"span: '{name}' must be a finite time in s, got {value:g}")
    if t_end_s <= t_start_s:
        raise ValueError(f"span: 'to' must be after 'from' (got {t_start_s:g} to {t_end_s:g} s)")
    tel = data.telemetry
    span = tel.select((tel.t_s >= t_start_s) & (tel.t_s < t_end_s))
    if len(span) < 10:
        raise ValueError(
            f"span: {len(span)} samples between {t_start_s:g} and {t_end_s:g} s (the recording "
            f"covers {data.t_first_s:.1f} to {data.t_last_s:.1f} s)"
        )
    settings = settings or AnalysisSettings()
    run = cast(WaveformRun, _Span(span))  # the analysis reads run.telemetry only
    signals: dict[str, Any]
    if analysis == "square":
        signals = dict(analyse_square(run, settings))
    elif analysis == "step":
        signals = dict(analyse_step(run, settings))
    else:
        if freq_hz is None or not freq_hz > 0:
            raise ValueError("frequency: give the sine's frequency (> 0 Hz)")
        signals = dict(analyse_sine(run, freq_hz, settings, data.max_current_a))
    name = f"replay {t_start_s:.2f}-{t_end_s:.2f} s"
    return TestResult(name, analysis, 1, settings, True, **signals)
