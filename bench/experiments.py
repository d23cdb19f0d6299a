"""The paper's experiments on a bench session: square-wave and step tests analysed per edge,
sine tests and frequency sweeps analysed at the driving frequency, for the fin (potentiometer)
and for the motor side (encoder through the gear), so that backlash shows.

Results are the typed values of ``bench.results`` (the metric field names of
``bench.analysis``), written to ``results.json`` only at the end.
"""

from __future__ import annotations

import csv
import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

import protocol as p
from bench import analysis
from bench.analysis import SIGNALS, AnalysisSettings
from bench.errors import SetpointLimitError, UsageError
from bench.results import (
    AmplitudeMap,
    AmplitudeSweep,
    SquareResult,
    SweepComparisonResult,
    SweepResult,
)
from bench.runner import BenchSession, WaveformRun, gains_of, run_waveform
from bench.setpoints import (
    Multisine,
    PeriodicChirp,
    Sine,
    Waveform,
    amplitude_problem,
    check_limits,
)
from bench.streaming import MAX_SETPOINT_RATE_DEG_S

MAX_SWEEP_POINTS = 1000  # frequencies in one sweep (the paper's has 30)
FREQUENCY_RESPONSE_COLUMNS = (
    "controller",
    "freq_hz",
    "mag_db",
    "phase_deg",
    "thd_pct",
    "saturated_pct",
    "rate_limited",
    "mag_ratio",
    "mag_db_uncertainty",
    "phase_deg_uncertainty",
    "cycles_used",
    "motor_side_mag_db",
    "motor_side_phase_deg",
    "coherence",
    "low_coherence",
    "method",
    "amplitude_deg",
)
#: How a sweep measures: one sine per frequency (the paper's), or one broadband record.
SWEEP_METHODS = ("stepped", "chirp", "multisine")
#: Broadband sweeps: the transient discarded before the first segment, s; the segments (one
#: period each, half overlapping, so the record is settle + (segments + 1) / 2 periods); the
#: bins summed either side of a line (frequency smoothing, see analysis.broadband_response).
BROADBAND_SETTLE_S = 2.0
BROADBAND_SEGMENTS = 2
BROADBAND_SMOOTHING_BINS = 2
#: The longest period a broadband sweep may need (its frequencies' common spacing), s.
MAX_BROADBAND_PERIOD_S = 100.0
#: The broadband excitation's band around the sweep's: from BAND_LOW_FRAC of the lowest
#: frequency to at least BAND_HIGH_FRAC of the highest (so the smoothing has excitation at the
#: edges: with none beyond the last line, its sum is one-sided there, and biased).
BAND_LOW_FRAC = 0.75
BAND_HIGH_FRAC = 1.2


def analyse_square(run: WaveformRun, settings: AnalysisSettings) -> dict[str, SquareResult]:
    """Per-edge metrics for the fin and the motor side: ``{"fin": SquareResult, ...}``."""
    tel = run.telemetry
    out: dict[str, SquareResult] = {}
    for name, column in SIGNALS.items():
        metrics = analysis.square_wave_metrics(
            tel.t_s,
            tel.ref_deg,
            getattr(tel, column),
            discard_edges=settings.discard_edges,
            rise_limits=settings.rise_limits,
            settling_band_frac=settings.settling_band_frac,
            settling_band_deg=settings.settling_band_deg,
            steady_state_frac=settings.steady_state_frac,
        )
        out[name] = SquareResult.of(metrics)
    return out


def analyse_step(run: WaveformRun, settings: AnalysisSettings) -> dict[str, analysis.StepMetrics]:
    """Step metrics of the one edge of a step test, for the fin and the motor side."""
    tel = run.telemetry
    edge = np.flatnonzero(np.abs(np.diff(tel.ref_deg)) > 1e-9)
    out: dict[str, analysis.StepMetrics] = {}
    start = int(edge[0]) if len(edge) else 0
    for name, column in SIGNALS.items():
        metrics = analysis.step_metrics(
            tel.t_s[start:],
            tel.ref_deg[start:],
            getattr(tel, column)[start:],
            rise_limits=settings.rise_limits,
            settling_band_frac=settings.settling_band_frac,
            settling_band_deg=settings.settling_band_deg,
            steady_state_frac=settings.steady_state_frac,
        )
        out[name] = metrics
    return out


def analyse_sine(
    run: WaveformRun, freq_hz: float, settings: AnalysisSettings, max_current_a: float
) -> dict[str, analysis.SineResponse]:
    """Closed-loop response at ``freq_hz`` for the fin and the motor side."""
    tel = run.telemetry
    out = {}
    for name, column in SIGNALS.items():
        response = analysis.sine_response(
            tel.t_s,
            tel.ref_deg,
            getattr(tel, column),
            freq_hz,
            settle_cycles=settings.settle_cycles,
            thd_harmonics=settings.thd_harmonics,
            current_a=tel.current_a,
            current_limit_a=max_current_a,
            rate_limit_deg_s=settings.rate_limit_deg_s,
        )
        if settings.rate_limit_deg_s is None:
            # the OBC says when the motor is at its speed limit: use that measurement
            window = (tel.t_s >= response.t_start_s) & (tel.t_s < response.t_stop_s)
            response = dataclasses.replace(
                response, rate_limited=bool(np.any(tel.rate_limited[window]))
            )
        out[name] = response
    return out


# ---------------------------------------------------------------------------- sweeps


def parse_freqs(text: str) -> list[float]:
    """``START:STOP:STEP`` (inclusive) or a comma list, in Hz; at most MAX_SWEEP_POINTS."""
    try:
        if ":" in text:
            start, stop, step = (float(part) for part in text.split(":"))
            if not all(math.isfinite(v) for v in (start, stop, step)):
                raise ValueError
            if step <= 0 or stop < start or start <= 0:
                raise ValueError
            count = math.floor((stop - start) / step + 1e-9) + 1
            if count > MAX_SWEEP_POINTS:
                raise UsageError(
                    f"{text!r} gives {count:.3g} frequencies, more than the "
                    f"{MAX_SWEEP_POINTS} a sweep may have"
                )
            if count == 1 and stop > start:  # a typing slip far more often than one point
                raise UsageError(
                    f"{text!r} gives one frequency, {start:g} Hz: the step {step:g} Hz is "
                    f"larger than the span {start:g} to {stop:g} Hz (give START:START:STEP or "
                    "a single frequency for one point)"
                )
            return [round(start + k * step, 9) for k in range(count)]
        freqs = [float(part) for part in text.split(",") if part.strip()]
    except ValueError as error:
        if isinstance(error, UsageError):
            raise
        raise UsageError(
            f"expected START:STOP:STEP with 0 < START <= STOP and STEP > 0, or a comma "
            f"list of frequencies in Hz; got {text!r}"
        ) from None
    if not freqs or any(not (f > 0 and math.isfinite(f)) for f in freqs):
        raise UsageError(f"frequencies must be finite and > 0 Hz; got {text!r}")
    if len(freqs) > MAX_SWEEP_POINTS:
        raise UsageError(
            f"{len(freqs)} frequencies, more than the {MAX_SWEEP_POINTS} a sweep may have"
        )
    seen: set[float] = set()
    for f in freqs:
        if round(f, 9) in seen:
            raise UsageError(f"{f:g} Hz is given twice in {text!r}")
        seen.add(round(f, 9))
    return freqs


@dataclass(frozen=True)
class SweepRun:
    """One controller's sweep: a stepped sine (a run and a SineResponse per frequency) or a
    broadband one (one run, a BroadbandResponse per signal)."""

    controller: str
    config: p.ConfigReport
    runs: tuple[WaveformRun, ...]
    responses: tuple[dict[str, analysis.SineResponse], ...]
    method: str = "stepped"
    broadband: dict[str, analysis.BroadbandResponse] | None = None
    broadband_points: dict[str, tuple[analysis.SweepPoint, ...]] | None = None
    obc_time_s: float = math.nan
    """OBC time the sweep took, from the first run's start to the last one's end (the fin's
    returns to rest and the arming between runs included), s."""
    amplitude_deg: float = math.nan

    def summary(self, signal: str = "fin") -> analysis.SweepSummary:
        if self.broadband_points is not None:
            return analysis.summarise_points(self.broadband_points[signal])
        return analysis.summarise_sweep([r[signal] for r in self.responses])

    def fin_peak_rate_deg_s(self) -> float:
        """The fin's fastest (potentiometer, 11-sample smoothed derivative) over the analysed
        windows, deg/s."""
        if self.broadband is not None:
            window = self.broadband["fin"]
            tel = _bridged(self.runs[0].telemetry, self.method)
            inside = (tel.t_s >= window.t_start_s) & (tel.t_s < window.t_stop_s)
            return analysis.peak_rate_deg_s(tel.t_s[inside], tel.pot_deg[inside])
        rates = [r["fin"].peak_rate_deg_s for r in self.responses]
        finite = [v for v in rates if math.isfinite(v)]
        return max(finite) if finite else math.nan

    def cycles_used(self) -> list[int]:
        """Per frequency (increasing): the cycles analysed."""
        if self.broadband is not None:
            fin = self.broadband["fin"]
            record_s = fin.t_stop_s - fin.t_start_s
            return [round(f * record_s) for f in sorted(fin.freq_hz)]
        ordered = sorted(self.responses, key=lambda r: r["fin"].freq_hz)
        return [r["fin"].cycles_used for r in ordered]


def broadband_points(
    response: analysis.BroadbandResponse,
    *,
    saturated_pct: float = math.nan,
    rate_limited: Sequence[bool] | None = None,
) -> tuple[analysis.SweepPoint, ...]:
    """The lines of a broadband estimate as sweep points (no THD: the lines share the record)."""
    limited = list(rate_limited) if rate_limited is not None else [False] * len(response.freq_hz)
    return tuple(
        analysis.SweepPoint(
            freq_hz=f,
            mag_ratio=response.mag_ratio[i],
            mag_db=response.mag_db[i],
            phase_deg=response.phase_deg[i],
            mag_db_uncertainty=response.mag_db_uncertainty[i],
            phase_deg_uncertainty=response.phase_deg_uncertainty[i],
            thd_pct=math.nan,
            saturated_pct=saturated_pct,
            rate_limited=bool(limited[i]),
            coherence=response.coherence[i],
            low_coherence=response.low_coherence[i],
        )
        for i, f in enumerate(response.freq_hz)
    )


def broadband_period_s(freqs_hz: Sequence[float]) -> float:
    """The period whose harmonics hold every frequency: 1 / their common spacing (the largest
    frequency of which each is a whole multiple, to 1e-6 Hz). UsageError if it is longer
    than MAX_BROADBAND_PERIOD_S."""
    fractions = [Fraction(f).limit_denominator(1_000_000) for f in freqs_hz]
    spacing = fractions[0]
    for value in fractions[1:]:
        spacing = Fraction(
            math.gcd(spacing.numerator * value.denominator, value.numerator * spacing.denominator),
            spacing.denominator * value.denominator,
        )
    period = float(1 / spacing)
    if period > MAX_BROADBAND_PERIOD_S:
        raise UsageError(
            f"the frequencies' common spacing is {float(spacing):.6g} Hz, which needs a "
            f"{period:.6g} s period, more than the {MAX_BROADBAND_PERIOD_S:g} s a broadband "
            "sweep may use; put the frequencies on a coarser grid (e.g. multiples of 0.1 Hz)"
        )
    return period


def broadband_waveform(
    method: str,
    freqs_hz: Sequence[float],
    *,
    amplitude_deg: float,
    offset_deg: float = 0.0,
    settle_s: float = BROADBAND_SETTLE_S,
    segments: int = BROADBAND_SEGMENTS,
) -> tuple[Waveform, float]:
    """The excitation of a broadband sweep and its period, over the band (BAND_LOW_FRAC,
    BAND_HIGH_FRAC) around ``freqs_hz``, checked against the fin and setpoint-rate limits like
    every sweep:

    * chirp: a periodic logarithmic chirp of amplitude ``amplitude_deg``;
    * multisine: a Schroeder multisine with the chirp's spectrum, a line at every multiple of
      ``1 / period`` in the band (``freqs_hz`` among them), amplitudes in proportion to
      ``f ** -0.5``, falling through the lines, at the level of a sine of ``amplitude_deg``
      (the same mean square: its peak is about 1.4 times that).

    Why the level and the shape: a Schroeder multisine is a sweep in disguise whose envelope is
    its sine level, and the fin's Coulomb friction makes the response depend on the amplitude
    of the motion, not on that of each line. Equal lines at the sweep's frequencies only, with
    a peak of ``amplitude_deg`` (each line 0.73 deg at 5 deg), put the PID 0.38 dB / 3.2 deg
    off the stepped sine at 5 deg: the other lines' dither hid the friction at 0.2 Hz and made
    it a damping above 0.7 Hz. This design: 0.13 dB / 1.94 deg (at 0.2 Hz). Rising through
    the lines it is 2.1 deg there: its lowest lines then follow its fastest.
    """
    if method not in ("chirp", "multisine"):
        raise UsageError(f"method: {method!r} is not a broadband method (chirp, multisine)")
    freqs = sorted(float(f) for f in freqs_hz)
    period = broadband_period_s(freqs)
    duration = settle_s + 0.5 * (segments + 1) * period
    waveform: Waveform
    what = f"the {method} of the sweep"
    if method == "chirp":
        waveform = PeriodicChirp.spanning(
            amplitude_deg,
            BAND_LOW_FRAC * freqs[0],
            BAND_HIGH_FRAC * freqs[-1],
            period,
            duration,
            offset_deg,
        )
    else:
        first = max(1, math.floor(BAND_LOW_FRAC * freqs[0] * period + 1e-9))
        last = math.ceil(BAND_HIGH_FRAC * freqs[-1] * period - 1e-9)
        waveform = Multisine.at_sine_level(
            amplitude_deg,
            [k / period for k in range(first, last + 1)],
            period,
            duration,
            offset_deg,
            spectrum="logarithmic",
            sweep="falling",
        )
        if amplitude_deg > 0.0:
            crest = waveform.amplitude_deg / amplitude_deg
            what += (
                f", at the level of a {amplitude_deg:g} deg sine (its peak is {crest:.3g} times "
                "that)"
            )
    _check_sweep_limits(waveform, what)
    return waveform, period


def _check_sweep_limits(waveform: Waveform, what: str) -> None:
    """``check_limits`` against the fin and setpoint-rate limits, the error saying which part of
    the sweep (``what``) is beyond them."""
    try:
        check_limits(
            waveform, fin_limit_deg=p.FIN_LIMIT_DEG, rate_limit_deg_s=MAX_SETPOINT_RATE_DEG_S
        )
    except SetpointLimitError as error:
        raise SetpointLimitError(
            f"{what}: {error}",
            limit=error.limit,
            value=error.value,
            limit_value=error.limit_value,
            excess=error.excess,
        ) from None


def sweep_duration_s(
    method: str,
    freqs_hz: Sequence[float],
    *,
    cycles_per_point: int,
    settle_s: float = BROADBAND_SETTLE_S,
) -> float:
    """The OBC time a sweep streams (without the returns to rest), s."""
    if method == "stepped":
        return sum(cycles_per_point / f for f in freqs_hz)
    period = broadband_period_s(freqs_hz)
    return settle_s + 0.5 * (BROADBAND_SEGMENTS + 1) * period


def sweep_waveforms(
    freqs_hz: Sequence[float], *, amplitude_deg: float, offset_deg: float, cycles: int
) -> list[Waveform]:
    """The sine of each point of a sweep, every one checked against the fin and setpoint-rate
    limits before the first is streamed (SetpointLimitError naming the first beyond them): a
    sweep never stops at its fastest point after measuring the others."""
    waveforms: list[Waveform] = []
    for freq_hz in freqs_hz:
        sine = Sine(
            amplitude_deg=amplitude_deg, freq_hz=freq_hz, offset_deg=offset_deg, cycles=cycles
        )
        _check_sweep_limits(sine, f"the {freq_hz:g} Hz point of the sweep")
        waveforms.append(sine)
    return waveforms


def run_sweep(
    session: BenchSession,
    config: p.Config,
    freqs_hz: Sequence[float],
    *,
    amplitude_deg: float,
    offset_deg: float = 0.0,
    cycles: int,
    settings: AnalysisSettings,
    progress: Callable[[float, str], None] | None = None,
    on_point: Callable[[float, dict[str, Any]], None] | None = None,
    on_partial: Callable[[SweepRun], None] | None = None,
    method: str = "stepped",
) -> SweepRun:
    """One sine test per frequency (settle cycles + measured cycles), analysed as it goes;
    or, for ``method`` chirp or multisine, one broadband run (:func:`run_broadband_sweep`).
    ``on_point(freq_hz, responses)`` is called as each stepped frequency's analysis is done
    (the terminal UI's Bode view fills in with it), ``responses`` as ``analyse_sine`` returns
    them; ``on_partial(sweep_so_far)`` then too, with the frequencies done (the CLI keeps them
    in results.json, should the sweep not finish; a fault keeps them too). A broadband run's
    points all come once its record is analysed, ``responses`` then its ``SweepPoint`` per
    signal (the same ``mag_db``, ``phase_deg`` and ``rate_limited``)."""
    if method != "stepped":
        broadband = run_broadband_sweep(
            session,
            config,
            freqs_hz,
            method=method,
            amplitude_deg=amplitude_deg,
            offset_deg=offset_deg,
            progress=progress,
        )
        points = broadband.broadband_points or {}
        if on_point is not None and "fin" in points:
            for i, fin in enumerate(points["fin"]):
                on_point(fin.freq_hz, {name: signal[i] for name, signal in points.items()})
        return broadband
    link = session.link
    assert link is not None and link.ident is not None
    ticks_before = link.obc_ticks_elapsed
    waveforms = sweep_waveforms(
        freqs_hz,
        amplitude_deg=amplitude_deg,
        offset_deg=offset_deg,
        cycles=math.ceil(settings.settle_cycles) + cycles,
    )
    total_s = sum(w.duration_s for w in waveforms)
    done_s = 0.0
    runs, responses = [], []
    controller = p.ControllerKind(config.controller).name.lower()
    max_current_a = link.ident.max_current_a
    report = None
    for freq, waveform in zip(freqs_hz, waveforms, strict=True):

        def step_progress(
            fraction: float, _w: Waveform = waveform, _f: float = freq, _done: float = done_s
        ) -> None:
            if progress is not None:
                progress((_done + fraction * _w.duration_s) / total_s, f"{_f:g} Hz")

        run = run_waveform(
            session, f"sweep {controller} {freq:g} Hz", waveform, config, progress=step_progress
        )
        report = run.config
        runs.append(run)
        response = analyse_sine(run, freq, settings, max_current_a)
        responses.append(response)
        if on_point is not None:
            on_point(freq, response)
        done_s += waveform.duration_s
        sweep = SweepRun(
            controller,
            report,
            tuple(runs),
            tuple(responses),
            obc_time_s=(link.obc_ticks_elapsed - ticks_before) / link.ident.tick_rate_hz,
            amplitude_deg=amplitude_deg,
        )
        if on_partial is not None:
            on_partial(sweep)
    return sweep


def run_broadband_sweep(
    session: BenchSession,
    config: p.Config,
    freqs_hz: Sequence[float],
    *,
    method: str,
    amplitude_deg: float,
    offset_deg: float = 0.0,
    progress: Callable[[float, str], None] | None = None,
) -> SweepRun:
    """One periodic chirp or multisine run over the band, analysed at ``freqs_hz`` for the fin
    and the motor side (``analysis.broadband_response``)."""
    waveform, period_s = broadband_waveform(
        method, freqs_hz, amplitude_deg=amplitude_deg, offset_deg=offset_deg
    )
    link = session.link
    assert link is not None and link.ident is not None
    ticks_before = link.obc_ticks_elapsed
    controller = p.ControllerKind(config.controller).name.lower()

    def run_progress(fraction: float) -> None:
        if progress is not None:
            progress(fraction, method)

    run = run_waveform(
        session, f"sweep {controller} {method}", waveform, config, progress=run_progress
    )
    obc_time_s = (link.obc_ticks_elapsed - ticks_before) / link.ident.tick_rate_hz
    tel = _bridged(run.telemetry, method)
    freqs = sorted(float(f) for f in freqs_hz)
    responses = {}
    points = {}
    for name, column in SIGNALS.items():
        response = analysis.broadband_response(
            tel.t_s,
            tel.ref_deg,
            getattr(tel, column),
            freqs,
            period_s=period_s,
            settle_s=BROADBAND_SETTLE_S,
            smoothing_bins=BROADBAND_SMOOTHING_BINS,
        )
        window = (tel.t_s >= response.t_start_s) & (tel.t_s < response.t_stop_s)
        limit_a = link.ident.max_current_a
        saturated = 100.0 * float(np.mean(np.abs(tel.current_a[window]) >= 0.99 * limit_a))
        limited_at = tel.rate_limited[window]
        if isinstance(waveform, PeriodicChirp):
            # a line is rate-limited if the OBC said so while the chirp was within its band
            t0 = float(tel.t_s[0])
            inst = waveform.instantaneous_freq_hz(tel.t_s[window] - t0)
            half_band = (BROADBAND_SMOOTHING_BINS + 0.5) / period_s
            limited = [bool(np.any(limited_at & (np.abs(inst - f) <= half_band))) for f in freqs]
        else:
            limited = [bool(np.any(limited_at))] * len(freqs)
        responses[name] = response
        points[name] = broadband_points(response, saturated_pct=saturated, rate_limited=limited)
    return SweepRun(
        controller,
        run.config,
        (run,),
        (),
        method=method,
        broadband=responses,
        broadband_points=points,
        obc_time_s=obc_time_s,
        amplitude_deg=amplitude_deg,
    )


#: The longest telemetry gap a broadband run bridges (linear interpolation), s; the run's
#: validity check still reports the missing frames.
MAX_BRIDGED_GAP_S = 0.02


@dataclass(frozen=True)
class _EvenTelemetry:
    t_s: np.ndarray
    ref_deg: np.ndarray
    pot_deg: np.ndarray
    encoder_fin_deg: np.ndarray
    current_a: np.ndarray
    rate_limited: np.ndarray


def _bridged(tel: Any, method: str) -> _EvenTelemetry:
    """The run's telemetry on an even time base: a few lost frames (up to MAX_BRIDGED_GAP_S)
    bridged by linear interpolation (the rate-limited flag held); a longer gap is refused."""
    t = np.asarray(tel.t_s, dtype=np.float64)
    columns = ("ref_deg", "pot_deg", "encoder_fin_deg", "current_a")
    if t.size < 2:
        raise UsageError(f"the {method} run recorded {t.size} telemetry samples")
    steps = np.diff(t)
    dt = float(np.median(steps))
    if not np.any(steps > 1.5 * dt):
        values = {c: np.asarray(getattr(tel, c), dtype=np.float64) for c in columns}
        return _EvenTelemetry(
            t_s=t, rate_limited=np.asarray(tel.rate_limited, dtype=bool), **values
        )
    worst = int(np.argmax(steps))
    if steps[worst] > MAX_BRIDGED_GAP_S:
        raise UsageError(
            f"the telemetry of the {method} run has a gap of {steps[worst] * 1e3:.3g} ms at "
            f"t = {t[worst]:.6g} s; a broadband estimate needs an unbroken record (gaps up to "
            f"{MAX_BRIDGED_GAP_S * 1e3:g} ms are bridged)"
        )
    grid = t[0] + dt * np.arange(round((t[-1] - t[0]) / dt) + 1)
    held = np.clip(np.searchsorted(t, grid + 1e-9 * dt, side="right") - 1, 0, t.size - 1)
    values = {c: np.interp(grid, t, np.asarray(getattr(tel, c), dtype=np.float64)) for c in columns}
    return _EvenTelemetry(
        t_s=grid, rate_limited=np.asarray(tel.rate_limited, dtype=bool)[held], **values
    )


def frequency_response_rows(sweeps: Sequence[SweepRun]) -> list[dict[str, Any]]:
    rows = []
    for sweep in sweeps:
        summary = sweep.summary("fin")
        motor = sweep.summary("motor_side")
        for point, motor_point, cycles in zip(
            summary.points, motor.points, sweep.cycles_used(), strict=True
        ):
            rows.append(
                {
                    "controller": sweep.controller,
                    "freq_hz": point.freq_hz,
                    "mag_db": point.mag_db,
                    "phase_deg": point.phase_deg,
                    "thd_pct": point.thd_pct,
                    "saturated_pct": point.saturated_pct,
                    "rate_limited": point.rate_limited,
                    "mag_ratio": point.mag_ratio,
                    "mag_db_uncertainty": point.mag_db_uncertainty,
                    "phase_deg_uncertainty": point.phase_deg_uncertainty,
                    "cycles_used": cycles,
                    "motor_side_mag_db": motor_point.mag_db,
                    "motor_side_phase_deg": motor_point.phase_deg,
                    "coherence": point.coherence,
                    "low_coherence": point.low_coherence,
                    "method": sweep.method,
                    "amplitude_deg": sweep.amplitude_deg,
                }
            )
    return rows


def write_frequency_response_csv(path: Path, rows: Sequence[dict[str, Any]]) -> None:
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=FREQUENCY_RESPONSE_COLUMNS)
        writer.writeheader()
        for row in rows:
            writer.writerow(
                {
                    key: (f"{value:.6g}" if isinstance(value, float) else value)
                    for key, value in row.items()
                }
            )


def sweep_results(sweep: SweepRun) -> SweepResult:
    """The results of one controller's sweep."""
    fin = sweep.summary("fin")
    return SweepResult(
        controller=sweep.controller,
        config_hash=f"{sweep.config.config_hash:08x}",
        gains=gains_of(sweep.config),
        bandwidth_hz=fin.bandwidth_hz,
        bandwidth_is_lower_bound=fin.bandwidth_is_lower_bound,
        phase_90_hz=fin.phase_90_hz,
        peak_mag_db=fin.peak_mag_db,
        first_rate_limited_hz=fin.first_rate_limited_hz,
        fin=fin,
        motor_side=sweep.summary("motor_side"),
        runs=tuple(run.summary() for run in sweep.runs),
        method=sweep.method,
        obc_time_s=sweep.obc_time_s,
        amplitude_deg=sweep.amplitude_deg,
        fin_peak_rate_deg_s=sweep.fin_peak_rate_deg_s(),
    )


def compare_results(a: SweepRun, b: SweepRun) -> SweepComparisonResult:
    comparison = analysis.compare_sweeps(a.summary("fin"), b.summary("fin"))
    return SweepComparisonResult.of(a.controller, b.controller, comparison)


# ---------------------------------------------------------------------------- amplitude maps

#: Bandwidths closer than this are the same for the amplitude map's statement, Hz.
SAME_BANDWIDTH_TOL_HZ = 0.005


def parse_amplitudes(text: str) -> list[float]:
    """A comma list of amplitudes in deg (``1,2,5,10``): each finite and > 0, none twice."""
    try:
        values = [float(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise UsageError(
            f"amplitudes: expected a comma list of amplitudes in deg (e.g. 1,2,5,10); got {text!r}"
        ) from None
    return check_amplitudes(values, text)


def check_amplitudes(values: Sequence[Any], shown: Any = None) -> list[float]:
    shown = values if shown is None else shown
    if not values:
        raise UsageError(f"amplitudes: give at least one amplitude in deg; got {shown!r}")
    out = []
    for value in values:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise UsageError(f"amplitudes: {value!r} is not an amplitude in deg")
        if not (math.isfinite(value) and value > 0):
            raise UsageError(
                f"amplitudes: every amplitude must be finite and > 0 deg; got {value!r}"
            )
        if problem := amplitude_problem(value):
            raise UsageError(f"amplitudes: {problem}")
        out.append(float(value))
    if len(set(out)) != len(out):
        raise UsageError(f"amplitudes: an amplitude is given twice in {shown!r}")
    return sorted(out)


def _bandwidth_interval(result: SweepResult) -> tuple[float, float] | None:
    """Where the bandwidth lies, Hz: the value; above the sweep (a lower bound); below its
    lowest frequency (already at -3 dB there); None when the sweep cannot place it."""
    if math.isfinite(result.bandwidth_hz):
        return result.bandwidth_hz, result.bandwidth_hz
    if result.bandwidth_is_lower_bound:
        return result.fin.freq_max_hz, math.inf
    used = [pt for pt in result.fin.points if not pt.low_coherence]
    if used and math.isfinite(used[0].mag_db) and used[0].mag_db <= result.fin.bandwidth_drop_db:
        return 0.0, used[0].freq_hz
    return None


def _wider(pid: SweepResult, mpid: SweepResult) -> bool | None:
    """Is the modified PID's bandwidth wider? None: the sweep cannot tell (both above it, or a
    bandwidth it cannot place)."""
    a, b = _bandwidth_interval(pid), _bandwidth_interval(mpid)
    if a is None or b is None:
        return None
    if b[0] - a[1] >= SAME_BANDWIDTH_TOL_HZ:
        return True
    if math.isinf(a[1]) and math.isinf(b[1]):
        return None
    if b[1] - a[0] < SAME_BANDWIDTH_TOL_HZ or (a[0] == a[1] and b[0] == b[1]):
        return False
    return None


def _bandwidth_words(result: SweepResult) -> str:
    if result.bandwidth_is_lower_bound:
        return f"above {result.fin.freq_max_hz:g} Hz"
    if math.isfinite(result.bandwidth_hz):
        return f"{result.bandwidth_hz:.2f} Hz"
    place = _bandwidth_interval(result)
    if place is not None:
        return f"below {place[1]:g} Hz (already under -3 dB at the lowest frequency)"
    return "undefined"


def amplitude_map(sweeps: Sequence[AmplitudeSweep]) -> AmplitudeMap:
    """The map of sweeps at several amplitudes: bandwidth per controller and amplitude, the
    rate-limit boundary from the fin's fastest measured rate, and at which amplitudes the
    modified PID's bandwidth is wider than the PID's (said in words too)."""
    ordered = sorted(sweeps, key=lambda s: s.amplitude_deg)
    amplitudes = tuple(s.amplitude_deg for s in ordered)
    controllers = sorted({c for s in ordered for c in s.controllers})
    # a controller not (yet) swept at an amplitude (a map in progress) has no bandwidth there
    bandwidth = {
        c: tuple(s.controllers[c].bandwidth_hz if c in s.controllers else math.nan for s in ordered)
        for c in controllers
    }
    bound = {
        c: tuple(
            s.controllers[c].bandwidth_is_lower_bound if c in s.controllers else False
            for s in ordered
        )
        for c in controllers
    }
    rates = [
        r.fin_peak_rate_deg_s
        for s in ordered
        for r in s.controllers.values()
        if math.isfinite(r.fin_peak_rate_deg_s)
    ]
    peak_rate = max(rates) if rates else math.nan
    boundary = tuple(peak_rate / (2.0 * math.pi * a) for a in amplitudes)
    wider: list[float] = []
    unknown: list[float] = []
    both = [s for s in ordered if {"pid", "mpid"} <= set(s.controllers)]
    if both:
        verdicts = [
            (s.amplitude_deg, _wider(s.controllers["pid"], s.controllers["mpid"])) for s in both
        ]
        wider = [a for a, v in verdicts if v]
        narrower = [a for a, v in verdicts if v is False]
        unknown = [a for a, v in verdicts if v is None]
        detail = "; ".join(
            f"{s.amplitude_deg:g} deg: modified PID {_bandwidth_words(s.controllers['mpid'])}, "
            f"PID {_bandwidth_words(s.controllers['pid'])}"
            for s in both
        )

        def listed(values: list[float]) -> str:
            return ", ".join(f"{v:g}" for v in values) + " deg"

        if wider:
            text = f"The modified PID's -3 dB bandwidth is wider at {listed(wider)}"
        else:
            text = "The modified PID's -3 dB bandwidth is wider at none of the amplitudes"
        places = {
            s.amplitude_deg: (
                _bandwidth_interval(s.controllers["pid"]),
                _bandwidth_interval(s.controllers["mpid"]),
            )
            for s in both
        }
        strictly = [
            a
            for a in narrower
            if (pair := places[a])[0] is not None
            and pair[1] is not None
            and pair[0][0] - pair[1][1] >= SAME_BANDWIDTH_TOL_HZ
        ]
        same = [a for a in narrower if a not in strictly]
        if strictly:
            text += f"; narrower at {listed(strictly)}"
        if same:
            text += f"; the same (within {SAME_BANDWIDTH_TOL_HZ:g} Hz) at {listed(same)}"
        if unknown:
            text += f"; the sweep cannot tell at {listed(unknown)}"
        statement = f"{text} ({detail})."
    else:
        statement = (
            f"Only {', '.join(controllers)} swept: no comparison of the two controllers' "
            "bandwidths."
        )
    return AmplitudeMap(
        amplitudes_deg=amplitudes,
        sweeps=tuple(ordered),
        bandwidth_hz=bandwidth,
        bandwidth_is_lower_bound=bound,
        fin_peak_rate_deg_s=peak_rate,
        rate_limit_boundary_hz=boundary,
        mpid_wider_at_deg=tuple(wider),
        undecided_at_deg=tuple(unknown),
        bandwidth_statement=statement,
    )
