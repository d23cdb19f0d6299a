"""The test report: figures and an offline HTML page from a results directory.

``build_report(source, out_dir)`` reads ``results.json`` (as written by ``bench run``,
``bench sweep`` or ``bench square``) and the session's telemetry and metadata (MCAP, through
:mod:`bench.session`), and writes into ``out_dir``:

* the square-wave responses on the rising and falling edges with the PID and the modified PID
  overlaid on the reference (the paper's Figures 6 and 7), and their steady-state zooms around
  the final reference with the settling band (Figures 8 and 9);
* the closed-loop magnitude and phase against frequency of both controllers from the sweep
  (Figures 10 and 11), with the rate-limited points marked and the -3 dB line;
* ``report.html``: one self-contained page (inline CSS, the PNGs embedded as data URIs, the
  SVGs beside it) with the session metadata, the definitions used, the step metrics, the sweep
  summaries, the limit checks, the figures and a comparison with the paper computed from the
  data.

The figures are drawn on :class:`matplotlib.figure.Figure` objects with the Agg canvas attached
explicitly: no pyplot, no display, no global backend switch. The plotting functions take
:class:`~bench.telemetry.TelemetryArrays` and results dicts, so they run without a session
file; reading the session is :func:`load_session` alone.
"""

from __future__ import annotations

import base64
import datetime as _dt
import html
import math
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from bench import __version__
from bench.errors import BenchError, UsageError
from bench.results import ResultsDocument
from bench.telemetry import TelemetryArrays

__all__ = [
    "CONTROLLER_LABELS",
    "PAPER_BACKLASH_DEG",
    "PAPER_SETTLING_ADVANTAGE_S",
    "EdgeTrace",
    "PaperStatement",
    "ReportResult",
    "SessionData",
    "bode_figures",
    "build_report",
    "compare_with_paper",
    "edge_figure",
    "edge_trace",
    "format_value",
    "load_results",
    "load_session",
    "render_report",
    "time_window_s",
    "zoom_half_range_deg",
]

#: How the report names the controllers (results use ``pid`` and ``mpid``).
CONTROLLER_LABELS = {"pid": "PID", "mpid": "modified PID"}
_COLORS = {"pid": "tab:blue", "mpid": "tab:red"}
_OTHER_COLORS = ("tab:green", "tab:purple", "tab:orange", "tab:brown")

#: The paper's claim (section 4.3): "the settling time with modified PID is approximately
#: 100 ms smaller than with conventional PID". The paper's number, not a result.
PAPER_SETTLING_ADVANTAGE_S = 0.100

#: The gear backlash of the paper's bench (section 3), deg: "taking into account gear backlash,
#: the steady-state error is eliminated" (section 4.3) reads as |error| within it.
PAPER_BACKLASH_DEG = 0.2

#: Settling times closer than this are reported as the same: one 500 Hz telemetry period.
SAME_SETTLING_TOL_S = 0.002
#: Bandwidths closer than this are reported as the same, Hz.
SAME_BANDWIDTH_TOL_HZ = 0.005

#: Half-height of the steady-state zooms around the final reference, deg (widened to show a
#: wider settling band whole: see :func:`zoom_half_range_deg`).
ZOOM_HALF_RANGE_DEG = 0.5
#: Time shown before the edge in the time-response figures, s.
PRE_EDGE_S = 0.05
#: Shortest time shown after the edge, s (see :func:`time_window_s`).
MIN_WINDOW_S = 0.5

STEP_METRICS = (
    ("rise_time_s", "rise time", "s"),
    ("settling_time_s", "settling time", "s"),
    ("overshoot_pct", "overshoot", "%"),
    ("peak_time_s", "peak time", "s"),
    ("steady_state_error_deg", "steady-state error", "deg"),
    ("peak_rate_deg_s", "peak rate", "deg/s"),
)
SWEEP_METRICS = (
    ("bandwidth_hz", "-3 dB bandwidth", "Hz"),
    ("phase_90_hz", "-90 deg phase", "Hz"),
    ("peak_mag_db", "peak magnitude", "dB"),
    ("first_rate_limited_hz", "first rate-limited", "Hz"),
)


# ---------------------------------------------------------------------------- data


@dataclass(frozen=True)
class ReportResult:
    """What :func:`build_report` wrote."""

    out_dir: Path
    html: Path
    figures: tuple[Path, ...]
    """Every figure file, PNG and SVG, in the order they appear in the report."""
    notes: tuple[str, ...] = ()
    """What the report had to leave out or work around, as stated in the HTML."""


@dataclass(frozen=True)
class SessionData:
    """What the report needs from a session file."""

    telemetry: TelemetryArrays | None
    metadata: Mapping[str, Mapping[str, str]]
    path: Path | None = None
    notes: tuple[str, ...] = ()
    """Problems met reading the session (truncated file, no telemetry), for the report."""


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
    edge: Mapping[str, Any]
    """The edge's metrics from the results (``t_edge_s``, ``settling_time_s``, ...)."""
    edge_index: int
    """Position of the edge among the analysed edges of its direction (0-based)."""
    n_edges: int


@dataclass
class _Group:
    """The square tests of one name and repetition: one entry per controller."""

    name: str
    repetition: int
    entries: dict[str, Mapping[str, Any]] = field(default_factory=dict)

    @property
    def title(self) -> str:
        return self.name + (f" #{self.repetition}" if self.repetition > 1 else "")


# ---------------------------------------------------------------------------- loading


def _paths(source: Path) -> tuple[Path, Path]:
    """(results.json, session.mcap) for a results directory, a session file or results.json."""
    source = Path(source)
    if source.is_dir():
        return source / "results.json", source / "session.mcap"
    if source.suffix == ".mcap":
        return source.parent / "results.json", source
    if source.suffix == ".json":
        return source, source.parent / "session.mcap"
    if not source.exists():
        raise UsageError(f"{source}: no such results directory or session file")
    raise UsageError(
        f"{source}: expected a results directory, a session file (.mcap) or a results.json"
    )


def load_results(path: Path) -> dict[str, Any]:
    """Read results.json through the results model (``bench.results``): its version checked,
    a version-1 document upgraded; UsageError names the path and the problem."""
    return ResultsDocument.load(path).to_json()


def load_session(path: Path) -> SessionData:
    """Telemetry and metadata of a session file, through :func:`bench.session.read_session`.

    The one place the report touches the MCAP file. A truncated file is read up to its damage
    and a session without usable telemetry keeps its metadata; both are noted. Raises
    ``bench.session.SessionFileError`` (a ValueError) for a file that is no session at all.
    """
    from bench.sessionfile.reader import read_session

    session = read_session(path)
    notes: list[str] = []
    if session.truncated:
        notes.append(
            f"session {path} is truncated ({session.damage or 'cut short'}): read up to the "
            "damage; run `bench recover` for a complete copy"
        )
    telemetry: TelemetryArrays | None = None
    try:
        telemetry = session.telemetry()
    except ValueError as error:
        notes.append(f"session telemetry not read: {error}")
    return SessionData(
        telemetry=telemetry, metadata=session.metadata, path=Path(path), notes=tuple(notes)
    )


# ---------------------------------------------------------------------------- results access


def _kind(entry: Mapping[str, Any]) -> str:
    kind = entry.get("kind")
    if not isinstance(kind, str):
        waveform = entry.get("waveform")
        kind = waveform.get("kind") if isinstance(waveform, Mapping) else None
    return kind if isinstance(kind, str) else "unknown"


def _run(entry: Mapping[str, Any]) -> Mapping[str, Any]:
    """The run summary of a test entry (``bench square`` writes the summary as the entry)."""
    run = entry.get("run")
    return run if isinstance(run, Mapping) else entry


def _name(entry: Mapping[str, Any], index: int) -> str:
    for key in ("name", "test"):
        if isinstance(entry.get(key), str) and entry[key]:
            return str(entry[key])
    return f"test{index + 1}"


def _controller(entry: Mapping[str, Any]) -> str:
    value = entry.get("controller", _run(entry).get("controller"))
    return str(value) if value is not None else "unknown"


def _num(value: Any) -> float:
    """A results number as a float; ``None`` (non-finite in the results) and junk as nan."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return math.nan
    return float(value)


def _label(controller: str) -> str:
    return CONTROLLER_LABELS.get(controller, controller)


def _color(controller: str, index: int) -> str:
    return _COLORS.get(controller, _OTHER_COLORS[index % len(_OTHER_COLORS)])


def _ordered(controllers: Iterable[str]) -> list[str]:
    """PID first, then the modified PID, then anything else in the given order."""
    names = list(controllers)
    rank = {"pid": 0, "mpid": 1}
    return sorted(names, key=lambda c: (rank.get(c, 2), names.index(c)))


def _square_groups(tests: Sequence[Mapping[str, Any]]) -> list[_Group]:
    groups: dict[tuple[str, int], _Group] = {}
    for index, entry in enumerate(tests):
        if _kind(entry) != "square":
            continue
        name = _name(entry, index)
        repetition = _repetition(entry)
        group = groups.setdefault((name, repetition), _Group(name, repetition))
        group.entries.setdefault(_controller(entry), entry)
    return list(groups.values())


def _repetition(entry: Mapping[str, Any]) -> int:
    value = entry.get("repetition", 1)
    return value if isinstance(value, int) and not isinstance(value, bool) else 1


def _sweeps(tests: Sequence[Mapping[str, Any]]) -> list[tuple[str, Mapping[str, Any]]]:
    """(title, entry) of every sweep entry with per-controller results."""
    out = []
    for index, entry in enumerate(tests):
        if _kind(entry) == "sweep" and isinstance(entry.get("controllers"), Mapping):
            repetition = _repetition(entry)
            title = _name(entry, index) + (f" #{repetition}" if repetition > 1 else "")
            out.append((title, entry))
    return out


def _new_figure(width_in: float = 7.0, height_in: float = 4.2) -> tuple[Figure, Axes]:
    """A figure on an explicitly attached Agg canvas (no pyplot, no display)."""
    figure = Figure(figsize=(width_in, height_in), dpi=100, layout="constrained")
    FigureCanvasAgg(figure)
    return figure, figure.add_subplot()


def _save(figure: Figure, out_dir: Path, stem: str) -> tuple[Path, Path]:
    png, svg = out_dir / f"{stem}.png", out_dir / f"{stem}.svg"
    figure.savefig(png, format="png", dpi=120, metadata={"Software": None})
    figure.savefig(svg, format="svg", metadata={"Date": None, "Creator": None})
    return png, svg


def _representative_edge(edges: Sequence[Mapping[str, Any]]) -> int | None:
    """The last of the full-size edges (the first edge of a square wave starting at rest is
    half the size of the others): the periodic response, the same choice for every
    controller."""
    steps = [abs(_num(edge.get("step_deg"))) for edge in edges]
    finite = [s for s in steps if math.isfinite(s)]
    if not finite:
        return len(edges) - 1 if edges else None
    largest = max(finite)
    candidates = [i for i, s in enumerate(steps) if math.isfinite(s) and s >= 0.9 * largest]
    return candidates[-1]


def edge_trace(
    telemetry: TelemetryArrays,
    entry: Mapping[str, Any],
    direction: str,
    *,
    fin: Mapping[str, Any] | None = None,
) -> EdgeTrace | None:
    """Cut one edge of a square test out of the session telemetry.

    The test's samples are those with ``run.start_tick <= tick < run.end_tick``; the edge is
    the representative one (see :func:`_representative_edge`) of ``fin.<direction>.edges``,
    and the trace runs from :data:`PRE_EDGE_S` before it to the end of its segment
    (``duration_s``). ``fin`` overrides the entry's own fin results. None if there is no such
    edge or no telemetry for it.
    """
    fin_results = fin if fin is not None else entry.get("fin")
    if not isinstance(fin_results, Mapping):
        return None
    side = fin_results.get(direction)
    if not isinstance(side, Mapping):
        return None
    edges = [e for e in side.get("edges", []) if isinstance(e, Mapping)]
    index = _representative_edge(edges)
    if index is None:
        return None
    edge = edges[index]
    t_edge = _num(edge.get("t_edge_s"))
    if not math.isfinite(t_edge):
        return None
    run = _run(entry)
    start, end = run.get("start_tick"), run.get("end_tick")
    tel = telemetry
    if isinstance(start, int) and isinstance(end, int):
        tel = telemetry.between_ticks(start, end)
    duration = _num(edge.get("duration_s"))
    stop = t_edge + (duration if math.isfinite(duration) else 1.0)
    window = (tel.t_s >= t_edge - PRE_EDGE_S) & (tel.t_s <= stop + 1e-9)
    if np.count_nonzero(window) < 2:
        return None
    cut = tel.select(window)
    return EdgeTrace(
        controller=_controller(entry),
        direction=direction,
        t_rel_s=cut.t_s - t_edge,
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
    settling = [_num(trace.edge.get("settling_time_s")) for trace in traces]
    finite = [value for value in settling if math.isfinite(value)]
    if len(finite) < len(settling):  # some never settled: show the whole segment
        return available
    return min(available, max(MIN_WINDOW_S, 3.0 * max(finite)))


def zoom_half_range_deg(traces: Sequence[EdgeTrace]) -> float:
    """Half-height of a steady-state zoom: :data:`ZOOM_HALF_RANGE_DEG`, or 1.5 times the widest
    settling band of the traces if that is wider (a band given as a fraction of the step,
    5 % of 20 deg = 1 deg, would otherwise fill the whole zoom)."""
    bands = [_num(trace.edge.get("settling_band_deg")) for trace in traces]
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
    figure, ax = _new_figure()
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
        color = _color(trace.controller, index)
        ax.plot(
            trace.t_rel_s,
            trace.pot_deg,
            color=color,
            lw=1.4,
            label=f"{_label(trace.controller)}: fin (potentiometer)",
        )
        if motor_side:
            ax.plot(
                trace.t_rel_s,
                trace.encoder_fin_deg,
                color=color,
                lw=0.9,
                ls="--",
                alpha=0.8,
                label=f"{_label(trace.controller)}: motor side (encoder)",
            )
        settling = _num(trace.edge.get("settling_time_s"))
        if zoom_half_range_deg is not None and math.isfinite(settling):
            ax.axvline(settling, color=color, lw=0.9, ls=":")
            ax.annotate(
                f"{settling * 1e3:.0f} ms",
                (settling, 1.0),
                xycoords=("data", "axes fraction"),
                xytext=(3, -12 - 12 * index),
                textcoords="offset points",
                color=color,
                fontsize=8,
            )
    ax.set_xlim(-PRE_EDGE_S, time_window_s(traces))
    if zoom_half_range_deg is not None:
        final = _num(reference.edge.get("final_ref_deg"))
        if not math.isfinite(final):
            final = float(reference.ref_deg[-1])
        band = _num(reference.edge.get("settling_band_deg"))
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


def _sweep_points(controller_results: Mapping[str, Any]) -> dict[str, np.ndarray]:
    fin = controller_results.get("fin")
    points = fin.get("points", []) if isinstance(fin, Mapping) else []
    points = sorted(
        (p for p in points if isinstance(p, Mapping)), key=lambda p: _num(p.get("freq_hz"))
    )
    return {
        "freq_hz": np.array([_num(p.get("freq_hz")) for p in points]),
        "mag_db": np.array([_num(p.get("mag_db")) for p in points]),
        "phase_deg": np.array([_num(p.get("phase_deg")) for p in points]),
        "rate_limited": np.array([bool(p.get("rate_limited")) for p in points], dtype=bool),
    }


def bode_figures(
    sweep_entry: Mapping[str, Any], *, title: str = "", log_freq: bool = False
) -> tuple[Figure, Figure]:
    """Closed-loop magnitude (dB) and phase (deg) against frequency, every controller of a
    sweep entry overlaid; rate-limited points ringed, the -3 dB and -90 deg lines drawn and
    each controller's bandwidth / -90 deg frequency marked. The x axis is linear from 0 as in
    the paper's Figures 10-11, or logarithmic with ``log_freq``."""
    controllers = sweep_entry.get("controllers")
    if not isinstance(controllers, Mapping) or not controllers:
        raise ValueError("sweep_entry: no controllers")
    magnitude, ax_mag = _new_figure()
    phase, ax_phase = _new_figure()
    f_max = 0.0
    for index, controller in enumerate(_ordered(controllers)):
        results = controllers[controller]
        if not isinstance(results, Mapping):
            continue
        data = _sweep_points(results)
        if data["freq_hz"].size == 0:
            continue
        f_max = max(f_max, float(np.nanmax(data["freq_hz"])))
        color = _color(controller, index)
        label = _label(controller)
        for ax, key in ((ax_mag, "mag_db"), (ax_phase, "phase_deg")):
            ax.plot(
                data["freq_hz"], data[key], color=color, lw=1.0, marker="o", ms=3.5, label=label
            )
            limited = data["rate_limited"]
            if np.any(limited):
                ax.plot(
                    data["freq_hz"][limited],
                    data[key][limited],
                    ls="none",
                    marker="o",
                    ms=9,
                    mfc="none",
                    mec=color,
                    mew=1.2,
                    label=f"{label}: rate-limited",
                )
        bandwidth = _num(results.get("bandwidth_hz"))
        if math.isfinite(bandwidth):
            ax_mag.axvline(bandwidth, color=color, lw=0.8, ls=":")
            ax_mag.annotate(
                f"{bandwidth:.2f} Hz",
                (bandwidth, -3.0),
                xytext=(4, 6 + 12 * index),
                textcoords="offset points",
                color=color,
                fontsize=8,
            )
        phase_90 = _num(results.get("phase_90_hz"))
        if math.isfinite(phase_90):
            ax_phase.axvline(phase_90, color=color, lw=0.8, ls=":")
    ax_mag.axhline(-3.0, color="0.3", lw=0.9, ls="--", label="-3 dB")
    ax_phase.axhline(-90.0, color="0.3", lw=0.9, ls="--", label="-90 deg")
    for ax, ylabel, what in (
        (ax_mag, "magnitude (dB)", "magnitude"),
        (ax_phase, "phase (deg)", "phase"),
    ):
        if log_freq:
            ax.set_xscale("log")
        else:
            ax.set_xlim(0.0, max(f_max * 1.03, 0.1))
        ax.set_xlabel("frequency (Hz)")
        ax.set_ylabel(ylabel)
        ax.set_title(f"closed-loop {what}" + (f": {title}" if title else ""), fontsize=10)
        ax.grid(True, which="both", lw=0.4, alpha=0.6)
        ax.legend(fontsize=7, loc="lower left")
    return magnitude, phase


# ---------------------------------------------------------------------------- comparison


@dataclass(frozen=True)
class PaperStatement:
    """One of the paper's claims checked against the data."""

    text: str
    agrees: bool | None
    """True: the data agree with the paper; False: they disagree; None: cannot tell."""


def _settling_statement(group: _Group, direction: str, source: str) -> PaperStatement:
    values = {}
    for controller in ("pid", "mpid"):
        fin = group.entries[controller].get("fin")
        side = fin.get(direction) if isinstance(fin, Mapping) else None
        values[controller] = (
            _num(side.get("settling_time_s")) if isinstance(side, Mapping) else math.nan
        )
    pid, mpid = values["pid"], values["mpid"]
    where = f"{direction} edge ({group.title})"
    if not (math.isfinite(pid) and math.isfinite(mpid)):
        missing = [_label(c) for c, v in values.items() if not math.isfinite(v)]
        return PaperStatement(
            f"On the {where} the comparison cannot be made: the {' and the '.join(missing)} "
            "never settled within the band (settling time undefined).",
            None,
        )
    difference = pid - mpid
    numbers = f"(modified PID {mpid * 1e3:.0f} ms, PID {pid * 1e3:.0f} ms)"
    paper = f"the paper reports about {PAPER_SETTLING_ADVANTAGE_S * 1e3:.0f} ms faster"
    if abs(difference) < SAME_SETTLING_TOL_S:
        return PaperStatement(
            f"On the {where} both controllers settled in the same time within "
            f"{SAME_SETTLING_TOL_S * 1e3:.0f} ms {numbers}: {source} do not show the modified "
            f"PID's advantage ({paper}).",
            False,
        )
    if difference > 0:
        if difference < 0.5 * PAPER_SETTLING_ADVANTAGE_S:
            paper = f"less of an advantage than {paper}"
        elif difference > 2.0 * PAPER_SETTLING_ADVANTAGE_S:
            paper = f"more of an advantage than {paper}"
        return PaperStatement(
            f"On the {where} the modified PID settled {difference * 1e3:.0f} ms faster than "
            f"the PID {numbers}; {paper}.",
            True,
        )
    return PaperStatement(
        f"On the {where} the modified PID settled {-difference * 1e3:.0f} ms slower than the "
        f"PID {numbers}: {source} disagree with the paper, which reports the modified PID "
        f"about {PAPER_SETTLING_ADVANTAGE_S * 1e3:.0f} ms faster.",
        False,
    )


def _steady_state_statement(group: _Group, source: str) -> PaperStatement:
    """The paper's steady-state claim: the error is within the gear backlash on both edges."""
    errors: list[tuple[str, str, float]] = []
    for controller in _ordered(group.entries):
        fin = group.entries[controller].get("fin")
        for direction in ("rising", "falling"):
            side = fin.get(direction) if isinstance(fin, Mapping) else None
            if isinstance(side, Mapping):
                errors.append((controller, direction, _num(side.get("steady_state_error_deg"))))
    measured = [(c, d, e) for c, d, e in errors if math.isfinite(e)]
    if not measured:
        return PaperStatement(
            f"In {group.title} no steady-state error was measured: the paper's steady-state "
            "claim cannot be checked.",
            None,
        )
    listing = ", ".join(f"{_label(c)} {d} {e:+.3f} deg" for c, d, e in measured)
    outside = [(c, d, e) for c, d, e in measured if abs(e) > PAPER_BACKLASH_DEG]
    if not outside:
        return PaperStatement(
            f"In {group.title} the steady-state error is within the "
            f"{PAPER_BACKLASH_DEG:g} deg gear backlash on every edge ({listing}), as the paper "
            "reports.",
            True,
        )
    return PaperStatement(
        f"In {group.title} the steady-state error exceeds the {PAPER_BACKLASH_DEG:g} deg gear "
        f"backlash for "
        + ", ".join(f"the {_label(c)} on the {d} edge" for c, d, _ in outside)
        + f" ({listing}): {source} disagree with the paper, which reports the steady-state "
        "error eliminated up to the backlash.",
        False,
    )


def _bandwidth_statement(title: str, entry: Mapping[str, Any], source: str) -> PaperStatement:
    controllers = entry["controllers"]
    pid, mpid = controllers["pid"], controllers["mpid"]
    bw_pid, bw_mpid = _num(pid.get("bandwidth_hz")), _num(mpid.get("bandwidth_hz"))
    above_pid = bool(pid.get("bandwidth_is_lower_bound"))
    above_mpid = bool(mpid.get("bandwidth_is_lower_bound"))
    f_max = _num((mpid.get("fin") or {}).get("freq_max_hz"))
    top = f"{f_max:g} Hz" if math.isfinite(f_max) else "the highest frequency swept"
    where = f"In the sweep {title!r}"
    claim = "the paper says the modified PID gives the broader bandwidth"
    if above_pid and above_mpid:
        return PaperStatement(
            f"{where} both controllers stay above -3 dB up to {top}: the sweep cannot show "
            f"which bandwidth is wider ({claim})." + _top_magnitudes(pid, mpid),
            None,
        )
    if above_mpid and math.isfinite(bw_pid):
        return PaperStatement(
            f"{where} the modified PID's -3 dB bandwidth is wider: above {top} (not reached), "
            f"against {bw_pid:.2f} Hz for the PID; {claim}.",
            True,
        )
    if above_pid and math.isfinite(bw_mpid):
        return PaperStatement(
            f"{where} the modified PID's -3 dB bandwidth is narrower: {bw_mpid:.2f} Hz, while "
            f"the PID stays above -3 dB up to {top}. {source.capitalize()} disagree with the "
            f"paper, which says the modified PID gives the broader bandwidth.",
            False,
        )
    if not (math.isfinite(bw_pid) and math.isfinite(bw_mpid)):
        return PaperStatement(
            f"{where} the -3 dB bandwidth is undefined for "
            + " and ".join(
                _label(c) for c, v in (("pid", bw_pid), ("mpid", bw_mpid)) if not math.isfinite(v)
            )
            + " (already below -3 dB at the lowest frequency): no comparison.",
            None,
        )
    difference = bw_mpid - bw_pid
    numbers = f"(modified PID {bw_mpid:.2f} Hz, PID {bw_pid:.2f} Hz)"
    if abs(difference) < SAME_BANDWIDTH_TOL_HZ:
        return PaperStatement(
            f"{where} both controllers have the same -3 dB bandwidth {numbers}: "
            f"{source} do not show the broader bandwidth the paper reports.",
            False,
        )
    if difference > 0:
        return PaperStatement(
            f"{where} the modified PID's -3 dB bandwidth is wider by {difference:.2f} Hz "
            f"{numbers}; {claim}.",
            True,
        )
    return PaperStatement(
        f"{where} the modified PID's -3 dB bandwidth is narrower by {-difference:.2f} Hz "
        f"{numbers}: {source} disagree with the paper, which says the modified PID gives the "
        "broader bandwidth.",
        False,
    )


def _data_words(emulated: bool | None) -> str:
    if emulated is None:
        return "the data"
    return "the emulator's data" if emulated else "the bench's data"


def _top_magnitudes(pid: Mapping[str, Any], mpid: Mapping[str, Any]) -> str:
    """The two magnitudes at the highest frequency both sweeps measured, as a sentence."""
    a, b = _sweep_points(pid), _sweep_points(mpid)
    common = sorted(set(a["freq_hz"].tolist()) & set(b["freq_hz"].tolist()))
    if not common:
        return ""
    f = common[-1]
    mag_a = float(a["mag_db"][a["freq_hz"] == f][0])
    mag_b = float(b["mag_db"][b["freq_hz"] == f][0])
    if not (math.isfinite(mag_a) and math.isfinite(mag_b)):
        return ""
    return (
        f" At {f:g} Hz, the highest frequency both swept, the magnitude is {mag_b:.2f} dB with "
        f"the modified PID and {mag_a:.2f} dB with the PID."
    )


def compare_with_paper(
    results: Mapping[str, Any], *, emulated: bool | None
) -> list[PaperStatement]:
    """The paper's claims checked against the data: the modified PID settling about 100 ms
    faster (one statement per square-wave edge direction), the steady-state error within the
    gear backlash (one per square-wave test) and the wider -3 dB bandwidth (one per sweep).
    ``emulated`` picks the wording ("the emulator's data", "the bench's data")."""
    source = _data_words(emulated)
    tests = results.get("tests", [])
    statements: list[PaperStatement] = []
    groups = [g for g in _square_groups(tests) if {"pid", "mpid"} <= g.entries.keys()]
    for group in groups:
        for direction in ("rising", "falling"):
            statements.append(_settling_statement(group, direction, source))
        statements.append(_steady_state_statement(group, source))
    if not groups:
        statements.append(
            PaperStatement(
                "No square-wave test with both the PID and the modified PID in the results: the "
                "settling-time claim cannot be checked.",
                None,
            )
        )
    sweeps = [
        (title, entry)
        for title, entry in _sweeps(tests)
        if {"pid", "mpid"} <= set(entry["controllers"])
    ]
    for title, entry in sweeps:
        statements.append(_bandwidth_statement(title, entry, source))
    if not sweeps:
        statements.append(
            PaperStatement(
                "No sweep with both the PID and the modified PID in the results: the bandwidth "
                "claim cannot be checked.",
                None,
            )
        )
    return statements


# ---------------------------------------------------------------------------- HTML

_CSS = """
body { font-family: system-ui, -apple-system, 'Segoe UI', sans-serif; margin: 2em auto;
       max-width: 72em; padding: 0 1em; color: #222; line-height: 1.4; }
h1 { font-size: 1.6em; } h2 { margin-top: 2em; border-bottom: 1px solid #ccc; }
table { border-collapse: collapse; margin: 0.8em 0; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: left; vertical-align: top; }
th { background: #f1f1f1; } td.num { text-align: right; font-variant-numeric: tabular-nums; }
th small { display: block; font-weight: normal; color: #666; }
.pass { color: #176117; font-weight: bold; } .fail { color: #a01010; font-weight: bold; }
.unknown { color: #8a6d00; font-weight: bold; }
.note { background: #fff8e0; border-left: 4px solid #e0b000; padding: 0.4em 0.8em; }
figure { margin: 1em 0; } figure img { max-width: 100%; border: 1px solid #ddd; }
figcaption { font-size: 0.9em; color: #444; }
code { font-size: 0.9em; }
"""


def format_value(value: Any) -> str:
    """A results value as the report's tables show it (4 significant digits; '-' if none)."""
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return f"{value:.4g}" if math.isfinite(value) else "-"
    return str(value)


def _e(value: Any) -> str:
    return html.escape(str(value))


def _table(header: Sequence[str], rows: Iterable[Sequence[str]], numeric: set[int]) -> str:
    """An HTML table; ``header`` cells are trusted HTML, row cells are escaped text."""
    out = ["<table><thead><tr>", *(f"<th>{h}</th>" for h in header), "</tr></thead><tbody>"]
    for row in rows:
        out.append("<tr>")
        for index, cell in enumerate(row):
            css = ' class="num"' if index in numeric else ""
            out.append(f"<td{css}>{_e(cell)}</td>")
        out.append("</tr>")
    out.append("</tbody></table>")
    return "".join(out)


def _verdict(passed: bool | None) -> str:
    if passed is None:
        return '<span class="unknown">n/a</span>'
    return '<span class="pass">PASS</span>' if passed else '<span class="fail">FAIL</span>'


def _metadata_section(
    results: Mapping[str, Any],
    session: SessionData | None,
    source: Path | None,
    notes: list[str],
) -> str:
    meta = session.metadata if session is not None else {}
    info = meta.get("session", {})
    ident = meta.get("obc_ident", {})
    obc = results.get("obc") if isinstance(results.get("obc"), Mapping) else {}
    start = meta.get("config_start", {}).get("config_hash")
    end = meta.get("config_end", {}).get("config_hash")
    if "emulated" in info:
        emulated_text = "emulated OBC" if info["emulated"] == "true" else "hardware OBC"
    elif isinstance(obc.get("emulated"), bool):
        emulated_text = "emulated OBC" if obc["emulated"] else "hardware OBC"
    else:
        emulated_text = "unknown"
    if start and end:
        change = "unchanged" if start == end else "differs from the start"
        end_text = f"{end} ({change})"
    else:
        end_text = end or "not recorded (session not closed cleanly, or no session)"
    firmware = ident.get("firmware_name") or ident.get("firmware_id") or obc.get("firmware")
    version = ident.get("firmware_version") or obc.get("version")
    if not version and all(k in ident for k in ("fw_major", "fw_minor", "fw_patch")):
        version = f"{ident['fw_major']}.{ident['fw_minor']}.{ident['fw_patch']}"
    rows = [
        ("results", str(source) if source is not None else "given in memory"),
        ("session file", str(session.path) if session and session.path else "none read"),
        ("software version (results)", str(results.get("software_version", "not recorded"))),
        (
            "software version (session)",
            info.get("software_version")
            or meta.get("recording", {}).get("software_version", "not recorded"),
        ),
        ("report generated by", f"afc-bench {__version__}"),
        ("OBC", f"{firmware or 'unknown'} {version or ''}".strip()),
        ("emulated or hardware", emulated_text),
        ("configuration hash at start", start or "not recorded"),
        ("configuration hash at end", end_text),
    ]
    for key in ("campaign", "port", "command_line", "operator_note"):
        if info.get(key):
            rows.append((key.replace("_", " "), info[key]))
    if info.get("start_time_unix_ns", "").isdigit():
        started = _dt.datetime.fromtimestamp(int(info["start_time_unix_ns"]) / 1e9, _dt.UTC)
        rows.append(("session started", started.isoformat(timespec="seconds")))
    parts = ["<h2>Session</h2>", _table(("item", "value"), rows, set())]
    if ident:
        parts.append("<h3>OBC identity</h3>")
        parts.append(_table(("field", "value"), sorted(ident.items()), set()))
    if not meta:
        parts.append(
            '<p class="note">No session metadata: '
            + _e("; ".join(n for n in notes if "session" in n) or "no session file was read")
            + "</p>"
        )
    return "".join(parts)


def _definitions_section(tests: Sequence[Mapping[str, Any]]) -> str:
    seen: list[tuple[list[str], Mapping[str, Any]]] = []
    for index, entry in enumerate(tests):
        settings = entry.get("settings")
        definitions = settings.get("definitions") if isinstance(settings, Mapping) else None
        if not isinstance(definitions, Mapping):
            continue
        for names, known in seen:
            if known == definitions:
                names.append(_name(entry, index))
                break
        else:
            seen.append(([_name(entry, index)], definitions))
    parts = ["<h2>Definitions used</h2>"]
    if not seen:
        parts.append('<p class="note">The results record no definitions.</p>')
    for names, definitions in seen:
        if len(seen) > 1:
            parts.append(f"<p>For {_e(', '.join(dict.fromkeys(names)))}:</p>")
        rows = []
        for key, text in definitions.items():
            if isinstance(text, Mapping):
                text = "; ".join(f"{k}: {v}" for k, v in text.items())
            rows.append((str(key), str(text)))
        parts.append(_table(("quantity", "definition"), rows, set()))
    return "".join(parts)


def _step_section(groups: Sequence[_Group]) -> str:
    parts = ["<h2>Step metrics</h2>"]
    if not groups:
        parts.append(
            '<p class="note">No square-wave tests in the results: no step metrics '
            "and no time-response figures.</p>"
        )
        return "".join(parts)
    parts.append(
        "<p>Per controller and edge direction, the mean over that direction's "
        "analysed edges where the metric is defined (per-edge values are in results.json). "
        "Peak time is undefined without overshoot.</p>"
    )
    header = ["test", "controller", "edge", "edges", "config"] + [
        f"{label} ({unit})<small>{key}</small>" for key, label, unit in STEP_METRICS
    ]
    numeric = {3, *range(5, len(header))}
    for signal, heading in (("fin", "Fin (potentiometer)"), ("motor_side", "Motor side (encoder)")):
        rows = []
        for group in groups:
            for controller in _ordered(group.entries):
                entry = group.entries[controller]
                results = entry.get(signal)
                if not isinstance(results, Mapping):
                    continue
                for direction in ("rising", "falling"):
                    side = results.get(direction)
                    if not isinstance(side, Mapping):
                        continue
                    rows.append(
                        [
                            group.title,
                            _label(controller),
                            direction,
                            format_value(side.get("n_edges")),
                            str(_run(entry).get("config_hash", "-")),
                            *(_metric_cell(side, key) for key, _, _ in STEP_METRICS),
                        ]
                    )
        if rows:
            parts.append(f"<h3>{heading}</h3>")
            parts.append(_table(header, rows, numeric))
    return "".join(parts)


def _metric_cell(side: Mapping[str, Any], key: str) -> str:
    """A direction's mean metric, with "(n of N edges)" when some edges left it undefined (the
    mean is over the others: an edge that never settled does not lengthen the mean)."""
    text = format_value(side.get(key))
    stats = side.get("stats")
    entry = stats.get(key) if isinstance(stats, Mapping) else None
    n_edges = side.get("n_edges")
    if isinstance(entry, Mapping) and isinstance(entry.get("n"), int) and isinstance(n_edges, int):
        if 0 < entry["n"] < n_edges:
            text += f" ({entry['n']} of {n_edges} edges)"
    return text


def _bandwidth_text(results: Mapping[str, Any]) -> str:
    if results.get("bandwidth_hz") is None and results.get("bandwidth_is_lower_bound"):
        f_max = _num((results.get("fin") or {}).get("freq_max_hz"))
        return (
            f"> {format_value(f_max)} (lower bound)"
            if math.isfinite(f_max)
            else ("above the sweep (lower bound)")
        )
    return format_value(results.get("bandwidth_hz"))


def _sweep_section(sweeps: Sequence[tuple[str, Mapping[str, Any]]]) -> str:
    parts = ["<h2>Frequency response</h2>"]
    if not sweeps:
        parts.append(
            '<p class="note">No sweep in the results: no frequency-response table '
            "and no magnitude or phase figures.</p>"
        )
        return "".join(parts)
    header = ["sweep", "controller", "config"] + [
        f"{label} ({unit})<small>{key}</small>" for key, label, unit in SWEEP_METRICS
    ]
    rows = []
    comparisons = []
    for title, entry in sweeps:
        controllers = entry["controllers"]
        for controller in _ordered(controllers):
            results = controllers[controller]
            if not isinstance(results, Mapping):
                continue
            rows.append(
                [
                    title,
                    _label(controller),
                    str(results.get("config_hash", "-")),
                    _bandwidth_text(results),
                    *(format_value(results.get(key)) for key, _, _ in SWEEP_METRICS[1:]),
                ]
            )
        comparison = entry.get("comparison")
        if isinstance(comparison, Mapping):
            comparisons.append(
                [
                    title,
                    f"{_label(str(comparison.get('b')))} - {_label(str(comparison.get('a')))}",
                    format_value(comparison.get("delta_bandwidth_hz")),
                    format_value(comparison.get("delta_phase_90_hz")),
                    format_value(comparison.get("delta_peak_mag_db")),
                    format_value(_max_abs(comparison.get("delta_mag_db"))),
                ]
            )
    parts.append(_table(header, rows, set(range(3, len(header)))))
    parts.append(
        "<p>A bandwidth marked <em>lower bound</em> is above the highest frequency "
        "swept (the magnitude never fell to -3 dB).</p>"
    )
    if comparisons:
        parts.append("<h3>Comparison</h3>")
        parts.append(
            _table(
                [
                    "sweep",
                    "difference",
                    "bandwidth (Hz)<small>delta_bandwidth_hz</small>",
                    "-90 deg frequency (Hz)<small>delta_phase_90_hz</small>",
                    "peak magnitude (dB)<small>delta_peak_mag_db</small>",
                    "largest magnitude difference (dB)<small>max |delta_mag_db|</small>",
                ],
                comparisons,
                {2, 3, 4, 5},
            )
        )
        parts.append(
            "<p>A difference is blank where a bandwidth or -90 deg frequency is "
            "undefined (see the summaries above).</p>"
        )
    return "".join(parts)


def _max_abs(values: Any) -> float | None:
    if not isinstance(values, list):
        return None
    numbers = [abs(_num(v)) for v in values if math.isfinite(_num(v))]
    return max(numbers) if numbers else None


def _limits_section(tests: Sequence[Mapping[str, Any]]) -> str:
    rows = []
    passed_count = total = 0
    for index, entry in enumerate(tests):
        name = _name(entry, index)
        default_controller = _controller(entry) if _kind(entry) != "sweep" else ""
        for item in entry.get("limits", []) or []:
            if not isinstance(item, Mapping):
                continue
            passed = bool(item.get("passed"))
            total += 1
            passed_count += passed
            rows.append(
                (
                    name,
                    _label(str(item.get("controller", default_controller))),
                    str(item.get("limit", "")),
                    format_value(item.get("value")),
                    passed,
                    str(item.get("note", "")),
                )
            )
        runs = (
            [_run(entry)]
            if _kind(entry) != "sweep"
            else [
                run
                for results in (entry.get("controllers") or {}).values()
                if isinstance(results, Mapping)
                for run in results.get("runs", [])
                if isinstance(run, Mapping)
            ]
        )
        faults = [f for run in runs for f in (run.get("faults") or []) if isinstance(f, Mapping)]
        if any("faults" in run for run in runs):
            total += 1
            passed_count += not faults
            rows.append(
                (
                    name,
                    _label(default_controller) if default_controller else "all",
                    "no OBC fault during the test",
                    str(len(faults)),
                    not faults,
                    ", ".join(str(f.get("code", "?")) for f in faults),
                )
            )
    parts = ["<h2>Limit checks</h2>"]
    if not rows:
        parts.append('<p class="note">The results hold no limit checks.</p>')
        return "".join(parts)
    overall = passed_count == total
    parts.append(f"<p>{passed_count} of {total} checks passed: {_verdict(overall)}</p>")
    body = [
        "<table><thead><tr><th>test</th><th>controller</th><th>limit</th><th>value</th>"
        "<th>result</th><th>note</th></tr></thead><tbody>"
    ]
    for name, controller, limit, value, passed, note in rows:
        body.append(
            f"<tr><td>{_e(name)}</td><td>{_e(controller)}</td><td><code>{_e(limit)}</code></td>"
            f'<td class="num">{_e(value)}</td><td>{_verdict(passed)}</td><td>{_e(note)}</td></tr>'
        )
    body.append("</tbody></table>")
    parts.append("".join(body))
    return "".join(parts)


def _figure_html(png: Path, svg: Path, caption: str) -> str:
    data = base64.b64encode(png.read_bytes()).decode("ascii")
    return (
        f'<figure><img src="data:image/png;base64,{data}" alt="{_e(caption)}">'
        f'<figcaption>{_e(caption)} (<a href="{_e(svg.name)}">SVG</a>, '
        f'<a href="{_e(png.name)}">PNG</a>)</figcaption></figure>'
    )


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "_", text).strip("_").lower() or "test"


# ---------------------------------------------------------------------------- building


def render_report(
    results: Mapping[str, Any],
    session: SessionData | None,
    out_dir: Path,
    *,
    notes: Sequence[str] = (),
    source: Path | None = None,
    log_freq: bool = False,
    motor_side: bool = True,
) -> ReportResult:
    """Write the figures and ``report.html`` for ``results`` (a parsed results.json, read from
    ``source``) and the session's telemetry and metadata (None: no time-response figures).
    ``notes`` are shown at the top of the page beside the report's own."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    notes_list = [*notes, *(session.notes if session is not None else ())]
    tests: list[Mapping[str, Any]] = list(results.get("tests", []))
    telemetry = session.telemetry if session is not None else None
    figure_paths: list[Path] = []
    figure_html: list[str] = []

    def add(figure: Figure, stem: str, caption: str) -> None:
        png, svg = _save(figure, out_dir, stem)
        figure_paths.extend((png, svg))
        figure_html.append(_figure_html(png, svg, caption))

    groups = _square_groups(tests)
    if groups and telemetry is None:
        notes_list.append("Time-response figures omitted: no session telemetry was read.")
    if not groups:
        notes_list.append("No square-wave tests: the time-response figures are omitted.")

    if telemetry is not None:
        for group in groups:
            for direction, number, zoom_number in (("rising", 6, 8), ("falling", 7, 9)):
                traces = [
                    trace
                    for controller in _ordered(group.entries)
                    if (trace := edge_trace(telemetry, group.entries[controller], direction))
                    is not None
                ]
                if not traces:
                    notes_list.append(
                        f"{group.title}: no {direction} edge with telemetry: figure omitted."
                    )
                    continue
                which = ", ".join(
                    f"{_label(t.controller)} edge {t.edge_index + 1} of {t.n_edges} at "
                    f"{_num(t.edge.get('t_edge_s')):.3f} s"
                    for t in traces
                )
                stem = f"{_slug(group.title)}_{direction}"
                add(
                    edge_figure(
                        traces,
                        title=f"square wave, {direction} edge: {group.title}",
                        motor_side=motor_side,
                    ),
                    stem,
                    f"Square-wave response on the {direction} edge (cf. paper Fig. {number}); "
                    f"{which}.",
                )
                zoom = zoom_half_range_deg(traces)
                add(
                    edge_figure(
                        traces,
                        title=f"steady-state accuracy, {direction} edge: {group.title}",
                        zoom_half_range_deg=zoom,
                        motor_side=motor_side,
                    ),
                    f"{stem}_zoom",
                    f"Steady-state accuracy on the {direction} edge (cf. paper Fig. "
                    f"{zoom_number}): final reference +-{zoom:.3g} deg, settling band shaded, "
                    "settling times dotted.",
                )

    sweeps = _sweeps(tests)
    if not sweeps:
        notes_list.append("No sweep: the magnitude and phase figures are omitted.")
    for title, entry in sweeps:
        try:
            magnitude, phase = bode_figures(entry, title=title, log_freq=log_freq)
        except ValueError as error:
            notes_list.append(f"Sweep {title}: figures omitted ({error}).")
            continue
        amplitude = _num((entry.get("sweep") or {}).get("amplitude_deg"))
        at = f" at {amplitude:g} deg amplitude" if math.isfinite(amplitude) else ""
        add(
            magnitude,
            f"{_slug(title)}_magnitude",
            f"Closed-loop magnitude{at} (cf. paper Fig. 10); rate-limited points ringed.",
        )
        add(
            phase,
            f"{_slug(title)}_phase",
            f"Closed-loop phase{at} (cf. paper Fig. 11); rate-limited points ringed.",
        )

    emulated = _emulated(results, session)
    statements = compare_with_paper(results, emulated=emulated)

    campaign = results.get("campaign")
    campaign_name = campaign.get("name") if isinstance(campaign, Mapping) else campaign
    title = "afc-bench report" + (
        f": {campaign_name}" if isinstance(campaign_name, str) and campaign_name else ""
    )
    parts = [
        '<!DOCTYPE html><html lang="en"><head><meta charset="utf-8">',
        f"<title>{_e(title)}</title><style>{_CSS}</style></head><body>",
        f"<h1>{_e(title)}</h1>",
    ]
    if notes_list:
        parts.append(
            '<div class="note"><ul>'
            + "".join(f"<li>{_e(n)}</li>" for n in notes_list)
            + "</ul></div>"
        )
    parts.append(_metadata_section(results, session, source, notes_list))
    parts.append(_definitions_section(tests))
    parts.append(_step_section(groups))
    parts.append(_sweep_section(sweeps))
    parts.append(_limits_section(tests))
    parts.append("<h2>Figures</h2>")
    parts.extend(figure_html or ['<p class="note">No figures (see the notes above).</p>'])
    parts.append("<h2>Comparison with the paper</h2>")
    parts.append(
        "<p>Ristanovi&#263;, Lazi&#263;, In&#273;in (FME Transactions 2006), section "
        "4.3: the modified PID settles the +-10 deg square wave about "
        f"{PAPER_SETTLING_ADVANTAGE_S * 1e3:.0f} ms faster "
        "than the PID, removes the steady-state error up to the "
        f"{PAPER_BACKLASH_DEG:g} deg gear backlash "
        "and gives the broader closed-loop bandwidth. Checked against "
        + _e(_data_words(emulated))
        + ":</p><ul>"
    )
    for statement in statements:
        parts.append(f"<li>{_verdict_paper(statement.agrees)} {_e(statement.text)}</li>")
    parts.append("</ul></body></html>\n")
    html_path = out_dir / "report.html"
    html_path.write_text("".join(parts), encoding="utf-8")
    return ReportResult(out_dir, html_path, tuple(figure_paths), tuple(notes_list))


def _verdict_paper(agrees: bool | None) -> str:
    if agrees is None:
        return '<span class="unknown">[cannot tell]</span>'
    if agrees:
        return '<span class="pass">[agrees]</span>'
    return '<span class="fail">[disagrees]</span>'


def _emulated(results: Mapping[str, Any], session: SessionData | None) -> bool | None:
    info = session.metadata.get("session", {}) if session is not None else {}
    if info.get("emulated") in ("true", "false"):
        return info["emulated"] == "true"
    obc = results.get("obc")
    if isinstance(obc, Mapping) and isinstance(obc.get("emulated"), bool):
        return bool(obc["emulated"])
    return None


def build_report(source: Path, out_dir: Path) -> ReportResult:
    """Report of a results directory (``results.json`` + ``session.mcap``) or of a session file
    ``X.mcap`` (with ``results.json`` beside it), written into ``out_dir`` (created).

    Raises UsageError naming the path when results.json is missing or malformed. A missing or
    unreadable session file is not an error: the time-response figures and the session
    metadata are left out and the report says why.
    """
    results_path, session_path = _paths(Path(source))
    results = load_results(results_path)
    notes: list[str] = []
    session: SessionData | None = None
    if not session_path.exists():
        recorded = results.get("session")
        if isinstance(recorded, str) and Path(recorded).is_file():
            session_path = Path(recorded)
    if session_path.exists():
        try:
            session = load_session(session_path)
        except (BenchError, OSError, ValueError) as error:
            notes.append(f"session {session_path} not read: {error}")
    else:
        notes.append(f"session file {session_path} not found: no telemetry or metadata")
    return render_report(results, session, Path(out_dir), notes=notes, source=results_path)
