"""The paper's experiments on a bench session: square-wave and step tests analysed per edge,
sine tests and frequency sweeps analysed at the driving frequency, for the fin (potentiometer)
and for the motor side (encoder through the gear), so that backlash shows.

Results are plain dicts ready for ``results.json``, with the metric field names of
``bench.analysis`` and the definitions used.
"""

from __future__ import annotations

import csv
import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

import protocol as p
from bench import analysis
from bench.errors import UsageError
from bench.runner import BenchSession, WaveformRun, run_waveform
from bench.setpoints import Sine, Waveform

SIGNALS = {"fin": "pot_deg", "motor_side": "encoder_fin_deg"}
SIGNAL_DESCRIPTIONS = {
    "fin": "fin angle from the potentiometer (output shaft, after the backlash)",
    "motor_side": "fin-equivalent angle of the gear output from the motor encoder "
    "(before the backlash)",
}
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


@dataclass(frozen=True)
class AnalysisSettings:
    """The definitions used; recorded in results.json beside the metrics."""

    rise_limits: tuple[float, float] = (0.1, 0.9)
    # a fraction of the step by default; give settling_band_deg for an absolute band (e.g. one
    # that accounts for the 0.2 deg backlash, the droop and the sensor noise)
    settling_band_deg: float | None = None
    settling_band_frac: float | None = 0.05
    discard_edges: int = 0
    steady_state_frac: float = 0.1
    settle_cycles: float = 1.0
    thd_harmonics: int = 10
    rate_limit_deg_s: float | None = None  # None: use the OBC's RATE_LIMITED telemetry flag

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["rise_limits"] = list(self.rise_limits)
        out["definitions"] = {
            "rise_time_s": f"first crossing of {self.rise_limits[0]:.0%} to first crossing of "
            f"{self.rise_limits[1]:.0%} of the step, interpolated",
            "settling_time_s": "from the edge until the output enters and stays within "
            + (
                f"+-{self.settling_band_deg} deg"
                if self.settling_band_deg is not None
                else f"+-{self.settling_band_frac:.0%} of the step"
            )
            + " of the final reference",
            "overshoot_pct": "peak beyond the final reference in the step's direction, % of step",
            "steady_state_error_deg": "final reference minus the mean output over the last "
            f"{self.steady_state_frac:.0%} of the edge's segment",
            "mag_db, phase_deg": "least-squares fit of a sine at the driving frequency (with "
            f"harmonics up to {self.thd_harmonics}) to the applied (echoed) reference and to "
            f"the output over whole cycles after {self.settle_cycles:g} settle cycle(s)",
            "thd_pct": "harmonics 2.. of the output relative to its fundamental",
            "bandwidth_hz": "lowest frequency where mag_db falls to -3 dB (absolute)",
            "signals": SIGNAL_DESCRIPTIONS,
        }
        return out


def analyse_square(run: WaveformRun, settings: AnalysisSettings) -> dict[str, Any]:
    """Per-edge metrics for the fin and the motor side: ``{"fin": {"rising": ...}, ...}``."""
    tel = run.telemetry
    out: dict[str, Any] = {}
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
        out[name] = _square_dict(metrics)
    return out


def _square_dict(metrics: analysis.SquareWaveMetrics) -> dict[str, Any]:
    """Every metric under its field name per direction (the mean over that direction's edges),
    with the statistics and the edges beside it."""
    out: dict[str, Any] = {"n_edges": len(metrics.edges)}
    for direction in ("rising", "falling"):
        summary: analysis.DirectionSummary = getattr(metrics, direction)
        entry: dict[str, Any] = {"n_edges": summary.n_edges}
        stats: dict[str, Any] = {}
        for field in (
            "rise_time_s",
            "settling_time_s",
            "overshoot_pct",
            "peak_time_s",
            "steady_state_error_deg",
            "peak_rate_deg_s",
        ):
            value: analysis.MetricStats = getattr(summary, field)
            entry[field] = _finite_or_none(value.mean)
            stats[field] = value.to_dict()
        entry["stats"] = stats
        entry["edges"] = [edge.to_dict() for edge in summary.edges]
        out[direction] = entry
    return out


def analyse_step(run: WaveformRun, settings: AnalysisSettings) -> dict[str, Any]:
    """Step metrics of the one edge of a step test, for the fin and the motor side."""
    tel = run.telemetry
    edge = np.flatnonzero(np.abs(np.diff(tel.ref_deg)) > 1e-9)
    out: dict[str, Any] = {}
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
        out[name] = metrics.to_dict()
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


def _finite_or_none(value: float) -> float | None:
    return value if value is not None and math.isfinite(value) else None


# ---------------------------------------------------------------------------- sweeps


def parse_freqs(text: str) -> list[float]:
    """``START:STOP:STEP`` (inclusive) or a comma list, in Hz."""
    try:
        if ":" in text:
            start, stop, step = (float(part) for part in text.split(":"))
            if step <= 0 or stop < start or start <= 0:
                raise ValueError
            count = math.floor((stop - start) / step + 1e-9) + 1
            return [round(start + k * step, 9) for k in range(count)]
        freqs = [float(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise UsageError(
            f"--freqs: expected START:STOP:STEP with 0 < START <= STOP and STEP > 0, or a comma "
            f"list of frequencies in Hz; got {text!r}"
        ) from None
    if not freqs or any(not f > 0 for f in freqs):
        raise UsageError(f"--freqs: frequencies must be > 0 Hz; got {text!r}")
    return freqs


@dataclass(frozen=True)
class SweepResult:
    controller: str
    config: p.ConfigReport
    runs: tuple[WaveformRun, ...]
    responses: tuple[dict[str, analysis.SineResponse], ...]

    def summary(self, signal: str = "fin") -> analysis.SweepSummary:
        return analysis.summarise_sweep([r[signal] for r in self.responses])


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
) -> SweepResult:
    """One sine test per frequency (settle cycles + measured cycles), analysed as it goes."""
    waveforms: list[Waveform] = [
        Sine(
            amplitude_deg=amplitude_deg,
            freq_hz=f,
            offset_deg=offset_deg,
            cycles=math.ceil(settings.settle_cycles) + cycles,
        )
        for f in freqs_hz
    ]
    total_s = sum(w.duration_s for w in waveforms)
    done_s = 0.0
    runs, responses = [], []
    controller = p.ControllerKind(config.controller).name.lower()
    link = session.link
    assert link is not None and link.ident is not None
    max_current_a = link.ident.max_current_ma / 1000.0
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
    return SweepResult(controller, report, tuple(runs), tuple(responses))


def frequency_response_rows(sweeps: Sequence[SweepResult]) -> list[dict[str, Any]]:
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


def sweep_results(sweep: SweepResult) -> dict[str, Any]:
    """results.json entry of one controller's sweep."""
    fin = sweep.summary("fin")
    motor = sweep.summary("motor_side")
    return {
        "controller": sweep.controller,
        "config_hash": f"{sweep.config.config_hash:08x}",
        "gains": {
            "kp_v_per_deg": sweep.config.kp_v_per_deg,
            "ki_v_per_deg_s": sweep.config.ki_v_per_deg_s,
            "kd_v_s_per_deg": sweep.config.kd_v_s_per_deg,
        },
        "bandwidth_hz": _finite_or_none(fin.bandwidth_hz),
        "bandwidth_is_lower_bound": fin.bandwidth_is_lower_bound,
        "phase_90_hz": _finite_or_none(fin.phase_90_hz),
        "peak_mag_db": _finite_or_none(fin.peak_mag_db),
        "first_rate_limited_hz": _finite_or_none(fin.first_rate_limited_hz),
        "fin": fin.to_dict(),
        "motor_side": motor.to_dict(),
        "runs": [run.summary() for run in sweep.runs],
    }


def compare_results(a: SweepResult, b: SweepResult) -> dict[str, Any]:
    comparison = analysis.compare_sweeps(a.summary("fin"), b.summary("fin"))
    out = comparison.to_dict()
    out.pop("a", None)
    out.pop("b", None)
    out["a"] = a.controller
    out["b"] = b.controller
    return out
