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
from pathlib import Path
from typing import Any

import numpy as np

import protocol as p
from bench import analysis
from bench.analysis import SIGNALS, AnalysisSettings
from bench.errors import SetpointLimitError, UsageError
from bench.results import SquareResult, SweepComparisonResult, SweepResult
from bench.runner import BenchSession, WaveformRun, gains_of, run_waveform
from bench.setpoints import Sine, Waveform, check_limits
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
)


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
    return freqs


@dataclass(frozen=True)
class SweepRun:
    controller: str
    config: p.ConfigReport
    runs: tuple[WaveformRun, ...]
    responses: tuple[dict[str, analysis.SineResponse], ...]

    def summary(self, signal: str = "fin") -> analysis.SweepSummary:
        return analysis.summarise_sweep([r[signal] for r in self.responses])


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
        try:
            check_limits(
                sine, fin_limit_deg=p.FIN_LIMIT_DEG, rate_limit_deg_s=MAX_SETPOINT_RATE_DEG_S
            )
        except SetpointLimitError as error:
            raise SetpointLimitError(
                f"the {freq_hz:g} Hz point of the sweep: {error}",
                limit=error.limit,
                value=error.value,
                limit_value=error.limit_value,
                excess=error.excess,
            ) from None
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
) -> SweepRun:
    """One sine test per frequency (settle cycles + measured cycles), analysed as it goes."""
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
    link = session.link
    assert link is not None and link.ident is not None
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
        responses.append(analyse_sine(run, freq, settings, max_current_a))
        done_s += waveform.duration_s
    assert report is not None
    return SweepRun(controller, report, tuple(runs), tuple(responses))


def frequency_response_rows(sweeps: Sequence[SweepRun]) -> list[dict[str, Any]]:
    rows = []
    for sweep in sweeps:
        summary = sweep.summary("fin")
        motor = sweep.summary("motor_side")
        for point, motor_point, response in zip(
            summary.points,
            motor.points,
            sorted(sweep.responses, key=lambda r: r["fin"].freq_hz),
            strict=True,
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
                    "cycles_used": response["fin"].cycles_used,
                    "motor_side_mag_db": motor_point.mag_db,
                    "motor_side_phase_deg": motor_point.phase_deg,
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
    )


def compare_results(a: SweepRun, b: SweepRun) -> SweepComparisonResult:
    comparison = analysis.compare_sweeps(a.summary("fin"), b.summary("fin"))
    return SweepComparisonResult.of(a.controller, b.controller, comparison)
