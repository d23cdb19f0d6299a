"""The report's figures, drawn with matplotlib from the typed results and the telemetry.

* :func:`edge_figure`: the square-wave responses on one edge with the controllers overlaid on
  the reference (the paper's Figures 6 and 7), or their steady-state zoom around the final
  reference with the settling band (Figures 8 and 9); the edges are cut out of the session
  telemetry by :func:`edge_trace`.
* :func:`magnitude_phase_figures`: the closed-loop magnitude and phase of a sweep against a
  linear frequency axis from 0, as the paper's Figures 10 and 11.
* :func:`bode_figure`: the same data as a Bode view, magnitude over phase on a shared
  logarithmic frequency axis.

The figures are :class:`matplotlib.figure.Figure` objects with the Agg canvas attached
explicitly: no pyplot, no display, no global backend switch. Nothing here reads a file.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

from bench.analysis import StepMetrics
from bench.report.contents import Sweep, color, controller_of, label, square_of
from bench.results import AmplitudeMap, SquareResult, SweepResult, TestResult
from bench.telemetry import TelemetryArrays

#: Half-height of the steady-state zooms around the final reference, deg (widened to show a
#: wider settling band whole: see :func:`zoom_half_range_deg`).
ZOOM_HALF_RANGE_DEG = 0.5
#: Time shown before the edge in the time-response figures, s.
PRE_EDGE_S = 0.05
#: Shortest time shown after the edge, s (see :func:`time_window_s`).
MIN_WINDOW_S = 0.5


def new_figure(width_in: float = 7.0, height_in: float = 4.2) -> Figure:
    """A figure on an explicitly attached Agg canvas (no pyplot, no display)."""
    figure = Figure(figsize=(width_in, height_in), dpi=100, layout="constrained")
    FigureCanvasAgg(figure)
    return figure


def save(figure: Figure, out_dir: Path, stem: str) -> tuple[Path, Path]:
    """``stem.png`` and ``stem.svg`` in ``out_dir``, without dates or software versions."""
    png, svg = out_dir / f"{stem}.png", out_dir / f"{stem}.svg"
    figure.savefig(png, format="png", dpi=120, metadata={"Software": None})
    figure.savefig(svg, format="svg", metadata={"Date": None, "Creator": None})
    return png, svg


# ---------------------------------------------------------------------------- time responses


@dataclass(frozen=True)
class EdgeTrace:
    """One controller's response to one edge, cut from the telemetry, time from the edge."""

    controller: str
    direction: str
    """``rising`` or ``falling``."""
    t_rel_s: np.ndarray
    ref_deg: np.ndarray
    pot_deg: np.ndarray
    encoder_fin_deg: np.ndarray
    edge: StepMetrics
    """The edge's metrics from the results (``t_edge_s``, ``settling_time_s``, ...)."""
    edge_index: int
    """Position of the edge among the analysed edges of its direction (0-based)."""
    n_edges: int


def representative_edge(edges: Sequence[StepMetrics]) -> int | None:
    """The last of the full-size edges (the first edge of a square wave starting at rest is
    half the size of the others): the periodic response, the same choice for every
    controller."""
    steps = [abs(edge.step_deg) for edge in edges]
    finite = [s for s in steps if math.isfinite(s)]
    if not finite:
        return len(edges) - 1 if edges else None
    largest = max(finite)
    candidates = [i for i, s in enumerate(steps) if math.isfinite(s) and s >= 0.9 * largest]
    return candidates[-1]


def edge_trace(
    telemetry: TelemetryArrays,
    test: TestResult,
    direction: str,
    *,
    fin: SquareResult | None = None,
) -> EdgeTrace | None:
    """Cut one edge of a square test out of the session telemetry.

    The test's samples are those with ``run.start_tick <= tick < run.end_tick``; the edge is
    the representative one (see :func:`representative_edge`) of ``fin.<direction>.edges``,
    and the trace runs from :data:`PRE_EDGE_S` before it to the end of its segment
    (``duration_s``). ``fin`` overrides the test's own fin results. None if there is no such
    edge or no telemetry for it.
    """
    fin_results = fin if fin is not None else square_of(test)
    if fin_results is None:
        return None
    edges = (fin_results.rising if direction == "rising" else fin_results.falling).edges
    index = representative_edge(edges)
    if index is None:
        return None
    edge = edges[index]
    if not math.isfinite(edge.t_edge_s):
        return None
    tel = telemetry
    if test.run is not None:
        tel = telemetry.between_ticks(test.run.start_tick, test.run.end_tick)
    stop = edge.t_edge_s + (edge.duration_s if math.isfinite(edge.duration_s) else 1.0)
    window = (tel.t_s >= edge.t_edge_s - PRE_EDGE_S) & (tel.t_s <= stop + 1e-9)
    if np.count_nonzero(window) < 2:
        return None
    cut = tel.select(window)
    return EdgeTrace(
        controller=controller_of(test),
        direction=direction,
        t_rel_s=cut.t_s - edge.t_edge_s,
        ref_deg=cut.ref_deg,
        pot_deg=cut.pot_deg,
        encoder_fin_deg=cut.encoder_fin_deg,
        edge=edge,
        edge_index=index,
        n_edges=len(edges),
    )


def time_window_s(traces: Sequence[EdgeTrace]) -> float:
    """End of the time axis after the edge: three times the longest settling time (at least
    :data:`MIN_WINDOW_S`), but not past the shortest trace (the next edge)."""
    available = min(float(trace.t_rel_s[-1]) for trace in traces)
    settling = [trace.edge.settling_time_s for trace in traces]
    finite = [value for value in settling if math.isfinite(value)]
    if len(finite) < len(settling):  # some never settled: show the whole segment
        return available
    return min(available, max(MIN_WINDOW_S, 3.0 * max(finite)))


def zoom_half_range_deg(traces: Sequence[EdgeTrace]) -> float:
    """Half-height of a steady-state zoom: :data:`ZOOM_HALF_RANGE_DEG`, or 1.5 times the widest
    settling band of the traces if that is wider (a band given as a fraction of the step,
    5 % of 20 deg = 1 deg, would otherwise fill the whole zoom)."""
    bands = [trace.edge.settling_band_deg for trace in traces]
    widest = max((b for b in bands if math.isfinite(b)), default=0.0)
    return max(ZOOM_HALF_RANGE_DEG, 1.5 * widest)


def edge_figure(
    traces: Sequence[EdgeTrace],
    *,
    title: str,
    zoom_half_range_deg: float | None = None,
    motor_side: bool = True,
) -> Figure:
    """Fin angle of each controller against time from the edge, over the reference.

    The time axis runs from :data:`PRE_EDGE_S` before the edge to :func:`time_window_s`.
    With ``zoom_half_range_deg`` the y axis spans the final reference +- that (the paper's
    steady-state accuracy figures), the settling band is shaded and each controller's
    settling time is marked. ``motor_side`` adds the fin-equivalent encoder angle, dashed.
    """
    if not traces:
        raise ValueError("traces: nothing to plot")
    figure = new_figure()
    ax = figure.add_subplot()
    reference = traces[0]
    ax.plot(
        reference.t_rel_s,
        reference.ref_deg,
        color="black",
        lw=1.0,
        ls="-",
        label="reference",
        drawstyle="steps-post",
    )
    for index, trace in enumerate(traces):
        line_color = color(trace.controller, index)
        ax.plot(
            trace.t_rel_s,
            trace.pot_deg,
            color=line_color,
            lw=1.4,
            label=f"{label(trace.controller)}: fin (potentiometer)",
        )
        if motor_side:
            ax.plot(
                trace.t_rel_s,
                trace.encoder_fin_deg,
                color=line_color,
                lw=0.9,
                ls="--",
                alpha=0.8,
                label=f"{label(trace.controller)}: motor side (encoder)",
            )
        settling = trace.edge.settling_time_s
        if zoom_half_range_deg is not None and math.isfinite(settling):
            ax.axvline(settling, color=line_color, lw=0.9, ls=":")
            ax.annotate(
                f"{settling * 1e3:.0f} ms",
                (settling, 1.0),
                xycoords=("data", "axes fraction"),
                xytext=(3, -12 - 12 * index),
                textcoords="offset points",
                color=line_color,
                fontsize=8,
            )
    ax.set_xlim(-PRE_EDGE_S, time_window_s(traces))
    if zoom_half_range_deg is not None:
        final = reference.edge.final_ref_deg
        if not math.isfinite(final):
            final = float(reference.ref_deg[-1])
        band = reference.edge.settling_band_deg
        if math.isfinite(band):
            ax.axhspan(
                final - band,
                final + band,
                color="0.88",
                alpha=0.7,
                lw=0,
                label=f"settling band +-{band:.3g} deg",
            )
            for level in (final - band, final + band):
                ax.axhline(level, color="0.55", lw=0.7, ls="-.")
        ax.set_ylim(final - zoom_half_range_deg, final + zoom_half_range_deg)
    ax.set_xlabel("time from the edge (s)")
    ax.set_ylabel("fin angle (deg)")
    ax.set_title(title, fontsize=10)
    ax.grid(True, lw=0.4, alpha=0.6)
    ax.legend(fontsize=7, loc="best")  # the traces are cut to one segment: "best" stays quick
    return figure


# ---------------------------------------------------------------------------- frequency response

Quantity = Literal["magnitude", "phase"]


def _points(result: SweepResult) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(frequency, magnitude, phase, rate-limited) of the fin's sweep points by frequency."""
    points = sorted(result.fin.points, key=lambda point: point.freq_hz)
    return (
        np.array([point.freq_hz for point in points], dtype=float),
        np.array([point.mag_db for point in points], dtype=float),
        np.array([point.phase_deg for point in points], dtype=float),
        np.array([point.rate_limited for point in points], dtype=bool),
    )


def _draw_response(ax: Axes, sweep: Sweep, quantity: Quantity) -> float:
    """Every controller's magnitude (dB) or phase (deg) on ``ax``: points joined, rate-limited
    points ringed, lines of a broadband sweep with a low coherence crossed, the -3 dB (-90 deg)
    line drawn and each controller's bandwidth (-90 deg frequency) marked. Returns the highest
    frequency drawn (0 if none)."""
    f_max = 0.0
    for index, (controller, result) in enumerate(sweep.ordered()):
        freq, mag, phase, limited = _points(result)
        if freq.size == 0:
            continue
        values = mag if quantity == "magnitude" else phase
        f_max = max(f_max, float(np.nanmax(freq)))
        line_color, name = color(controller, index), label(controller)
        ax.plot(freq, values, color=line_color, lw=1.0, marker="o", ms=3.5, label=name)
        if np.any(limited):
            ax.plot(
                freq[limited],
                values[limited],
                ls="none",
                marker="o",
                ms=9,
                mfc="none",
                mec=line_color,
                mew=1.2,
                label=f"{name}: rate-limited",
            )
        weak = np.array(
            [
                point.low_coherence
                for point in sorted(result.fin.points, key=lambda point: point.freq_hz)
            ],
            dtype=bool,
        )
        if np.any(weak):
            ax.plot(
                freq[weak],
                values[weak],
                ls="none",
                marker="x",
                ms=8,
                color=line_color,
                label=f"{name}: coherence < 0.9 (not used)",
            )
        if quantity == "magnitude" and math.isfinite(result.bandwidth_hz):
            ax.axvline(result.bandwidth_hz, color=line_color, lw=0.8, ls=":")
            ax.annotate(
                f"{result.bandwidth_hz:.2f} Hz",
                (result.bandwidth_hz, -3.0),
                xytext=(4, 6 + 12 * index),
                textcoords="offset points",
                color=line_color,
                fontsize=8,
            )
        if quantity == "phase" and math.isfinite(result.phase_90_hz):
            ax.axvline(result.phase_90_hz, color=line_color, lw=0.8, ls=":")
    if quantity == "magnitude":
        ax.axhline(-3.0, color="0.3", lw=0.9, ls="--", label="-3 dB")
        ax.set_ylabel("magnitude (dB)")
    else:
        ax.axhline(-90.0, color="0.3", lw=0.9, ls="--", label="-90 deg")
        ax.set_ylabel("phase (deg)")
    ax.grid(True, which="both", lw=0.4, alpha=0.6)
    ax.legend(fontsize=7, loc="lower left")
    return f_max


def _with_title(what: str, title: str) -> str:
    return what + (f": {title}" if title else "")


def magnitude_phase_figures(sweep: Sweep) -> tuple[Figure, Figure]:
    """Closed-loop magnitude (dB) and phase (deg) against frequency, every controller of the
    sweep overlaid (see :func:`_draw_response`), on a linear axis from 0 as in the paper's
    Figures 10-11."""
    if not sweep.controllers:
        raise ValueError("sweep: no controllers")
    figures = []
    for quantity in ("magnitude", "phase"):
        figure = new_figure()
        ax = figure.add_subplot()
        f_max = _draw_response(ax, sweep, quantity)
        ax.set_xlim(0.0, max(f_max * 1.03, 0.1))
        ax.set_xlabel("frequency (Hz)")
        ax.set_title(_with_title(f"closed-loop {quantity}", sweep.title), fontsize=10)
        figures.append(figure)
    return figures[0], figures[1]


def bode_figure(sweep: Sweep) -> Figure:
    """The Bode view of a sweep: closed-loop magnitude (dB) over phase (deg), two stacked
    axes on one logarithmic frequency axis, every controller overlaid and marked as in
    :func:`magnitude_phase_figures`."""
    if not sweep.controllers:
        raise ValueError("sweep: no controllers")
    figure = new_figure(7.0, 6.4)
    ax_mag, ax_phase = figure.subplots(2, 1, sharex=True)
    _draw_response(ax_mag, sweep, "magnitude")
    _draw_response(ax_phase, sweep, "phase")
    ax_phase.set_xscale("log")  # shared: both axes
    ax_phase.xaxis.set_major_locator(LogLocator(base=10.0, subs=(1.0, 2.0, 5.0)))
    ax_phase.xaxis.set_major_formatter(FuncFormatter(lambda value, _: f"{value:g}"))
    ax_phase.xaxis.set_minor_formatter(NullFormatter())
    freqs = [
        point.freq_hz
        for _, result in sweep.ordered()
        for point in result.fin.points
        if point.freq_hz > 0 and math.isfinite(point.freq_hz)
    ]
    if freqs:
        ax_phase.set_xlim(min(freqs) / 1.15, max(freqs) * 1.15)
    ax_phase.set_xlabel("frequency (Hz, logarithmic)")
    ax_mag.set_title(_with_title("closed-loop response (Bode view)", sweep.title), fontsize=10)
    return figure


def _edges(centres: np.ndarray, log: bool) -> np.ndarray:
    """Cell edges around sorted centres: midpoints (geometric if ``log``), the ends mirrored."""
    values = np.log(centres) if log else centres.astype(float)
    if values.size == 1:
        half = 0.5 if not log else 0.3
        edges = np.array([values[0] - half, values[0] + half])
    else:
        mid = 0.5 * (values[1:] + values[:-1])
        edges = np.concatenate(
            [[values[0] - (mid[0] - values[0])], mid, [values[-1] + (values[-1] - mid[-1])]]
        )
    return np.exp(edges) if log else edges


def amplitude_map_figure(
    amplitude_map: AmplitudeMap, controller: str, quantity: Quantity, title: str = ""
) -> Figure:
    """One controller's closed-loop magnitude (dB) or phase (deg) against frequency (x) and
    amplitude (y, logarithmic): a cell per measured point, rate-limited points ringed, lines of
    low coherence crossed, and the rate-limit boundary ``amplitude x 2 pi f`` = the fin's
    fastest measured rate drawn across."""
    rows = []
    for entry in amplitude_map.sweeps:
        result = entry.controllers.get(controller)
        if result is None:
            raise ValueError(f"amplitude_map: no {controller} sweep at {entry.amplitude_deg:g} deg")
        rows.append(result)
    freq = np.array(sorted({p.freq_hz for r in rows for p in r.fin.points}), dtype=float)
    amplitudes = np.array(amplitude_map.amplitudes_deg, dtype=float)
    values = np.full((amplitudes.size, freq.size), np.nan)
    figure = new_figure(7.0, 4.6)
    ax = figure.add_subplot()
    for i, result in enumerate(rows):
        for point in result.fin.points:
            j = int(np.searchsorted(freq, point.freq_hz))
            values[i, j] = point.mag_db if quantity == "magnitude" else point.phase_deg
            marker: dict[str, Any] | None = None
            if point.low_coherence:
                marker = dict(marker="x", color="k", ms=6)
            elif point.rate_limited:
                marker = dict(marker="o", mfc="none", mec="k", ms=6)
            if marker is not None:
                ax.plot(point.freq_hz, amplitudes[i], ls="none", **marker)
    mesh = ax.pcolormesh(
        _edges(freq, log=False),
        _edges(amplitudes, log=True),
        np.ma.masked_invalid(values),
        cmap="viridis",
        shading="flat",
    )
    colorbar = figure.colorbar(mesh, ax=ax)
    colorbar.set_label("magnitude (dB)" if quantity == "magnitude" else "phase (deg)")
    rate = amplitude_map.fin_peak_rate_deg_s
    if math.isfinite(rate) and rate > 0:
        a_line = np.geomspace(amplitudes[0] * 0.7, amplitudes[-1] * 1.4, 200)
        f_line = rate / (2.0 * math.pi * a_line)
        ax.plot(
            f_line,
            a_line,
            color="w",
            lw=2.2,
            ls="--",
            label=f"rate limit: A x 2 pi f = {rate:.0f} deg/s",
        )
        ax.plot(f_line, a_line, color="k", lw=0.9, ls="--")
    ax.set_yscale("log")
    ax.set_yticks(amplitudes)
    ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _pos: f"{v:g}"))
    ax.yaxis.set_minor_formatter(NullFormatter())
    edges_f = _edges(freq, log=False)
    ax.set_xlim(edges_f[0], edges_f[-1])
    edges_a = _edges(amplitudes, log=True)
    ax.set_ylim(edges_a[0], edges_a[-1])
    ax.set_xlabel("frequency (Hz)")
    ax.set_ylabel("amplitude (deg)")
    if math.isfinite(rate) and rate > 0:
        ax.legend(fontsize=7, loc="upper right")
    what = f"{label(controller)}: closed-loop {quantity} against frequency and amplitude"
    ax.set_title(_with_title(what, title), fontsize=10)
    return figure


def bandwidth_amplitude_figure(amplitude_map: AmplitudeMap, title: str = "") -> Figure:
    """The -3 dB bandwidth against amplitude (logarithmic), one line per controller; a
    bandwidth above the sweep is a triangle up at the sweep's top frequency, one below it
    (under -3 dB already at the lowest frequency) a triangle down at its lowest."""
    figure = new_figure(6.0, 3.8)
    ax = figure.add_subplot()
    amplitudes = np.array(amplitude_map.amplitudes_deg, dtype=float)
    for index, controller in enumerate(amplitude_map.bandwidth_hz):
        line_color, name = color(controller, index), label(controller)
        bandwidth = np.array(amplitude_map.bandwidth_hz[controller], dtype=float)
        ax.plot(amplitudes, bandwidth, color=line_color, marker="o", lw=1.2, label=name)
        above = np.array(amplitude_map.bandwidth_is_lower_bound[controller], dtype=bool)
        if np.any(above):
            tops = np.array(
                [entry.controllers[controller].fin.freq_max_hz for entry in amplitude_map.sweeps]
            )
            ax.plot(
                amplitudes[above],
                tops[above],
                ls="none",
                marker="^",
                ms=8,
                color=line_color,
                label=f"{name}: above the sweep",
            )
        below = [
            (a, entry.controllers[controller])
            for a, entry, bw, up in zip(
                amplitudes, amplitude_map.sweeps, bandwidth, above, strict=True
            )
            if not math.isfinite(bw) and not up
        ]
        below = [(a, r) for a, r in below if r.fin.points and r.fin.points[0].mag_db <= -3.0]
        if below:
            ax.plot(
                [a for a, _ in below],
                [r.fin.freq_min_hz for _, r in below],
                ls="none",
                marker="v",
                ms=8,
                color=line_color,
                label=f"{name}: below the sweep",
            )
    rate = amplitude_map.fin_peak_rate_deg_s
    if math.isfinite(rate) and rate > 0:
        a_line = np.geomspace(amplitudes[0], amplitudes[-1], 100)
        ax.plot(
            a_line,
            rate / (2 * math.pi * a_line),
            color="0.4",
            ls="--",
            lw=0.9,
            label="rate-limit boundary",
        )
        top = max(
            entry.controllers[c].fin.freq_max_hz
            for entry in amplitude_map.sweeps
            for c in entry.controllers
        )
        ax.set_ylim(0.0, top * 1.15)
    ax.set_xscale("log")
    ax.set_xticks(amplitudes)
    ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _pos: f"{v:g}"))
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.set_xlabel("amplitude (deg)")
    ax.set_ylabel("-3 dB bandwidth (Hz)")
    ax.grid(True, which="both", lw=0.4, alpha=0.6)
    ax.legend(fontsize=7)
    ax.set_title(_with_title("bandwidth against amplitude", title), fontsize=10)
    return figure


def bode_difference_figure(
    mine: Sweep, theirs: Sweep, title: str = ""
) -> tuple[Figure, dict[str, tuple[float, float, int]]]:
    """Magnitude (dB) and phase (deg, wrapped) of ``mine`` minus ``theirs`` against frequency
    (logarithmic), per controller both have, at the frequencies both measured (lines of low
    coherence in either left out). Returns the figure and, per controller, the largest
    |delta dB|, |delta deg| and the number of frequencies compared."""
    from bench.analysis import compare_sweeps

    figure = new_figure(7.0, 5.0)
    ax_mag, ax_phase = figure.subplots(2, 1, sharex=True)
    worst: dict[str, tuple[float, float, int]] = {}
    for index, (controller, result) in enumerate(mine.ordered()):
        other = theirs.controllers.get(controller)
        if other is None:
            continue
        try:
            comparison = compare_sweeps(other.fin, result.fin)
        except ValueError:
            continue
        flagged = {p.freq_hz for p in (*result.fin.points, *other.fin.points) if p.low_coherence}
        keep = [i for i, f in enumerate(comparison.freq_hz) if f not in flagged]
        if not keep:
            continue
        freq = np.array([comparison.freq_hz[i] for i in keep])
        d_mag = np.array([comparison.delta_mag_db[i] for i in keep])
        d_phase = np.array([comparison.delta_phase_deg[i] for i in keep])
        line_color, name = color(controller, index), label(controller)
        ax_mag.plot(freq, d_mag, color=line_color, marker="o", ms=3.5, lw=1.0, label=name)
        ax_phase.plot(freq, d_phase, color=line_color, marker="o", ms=3.5, lw=1.0, label=name)
        worst[controller] = (
            float(np.nanmax(np.abs(d_mag))),
            float(np.nanmax(np.abs(d_phase))),
            len(keep),
        )
    for ax, unit in ((ax_mag, "dB"), (ax_phase, "deg")):
        ax.axhline(0.0, color="0.3", lw=0.8)
        ax.set_xscale("log")
        ax.grid(True, which="both", lw=0.4, alpha=0.6)
        ax.set_ylabel(f"difference ({unit})")
    ax_phase.set_xlabel("frequency (Hz)")
    if worst:
        ax_mag.legend(fontsize=7)
    ax_mag.set_title(_with_title("Bode difference", title), fontsize=10)
    return figure, worst
