"""Building the report: read the results and the session, draw the figures, write the page.

:func:`build_report` finds ``results.json`` and ``session.mcap`` for a source, reads the
results through :class:`bench.results.ResultsDocument` and the session through
:func:`load_session` (the one place the report touches the MCAP file), and hands both to
:func:`render_report`, which writes the figures (PNG and SVG) and ``report.html``.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from matplotlib.figure import Figure

from bench.errors import BenchError, UsageError
from bench.report import figures as fig
from bench.report import html
from bench.report.contents import (
    DIRECTIONS,
    amplitude_maps,
    emulated,
    label,
    ordered,
    square_groups,
    sweeps,
)
from bench.report.paper import compare_with_paper
from bench.results import ResultsDocument
from bench.telemetry import TelemetryArrays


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


def load_session(path: Path) -> SessionData:
    """Telemetry and metadata of a session file
    (:func:`bench.sessionfile.reader.read_session`).

    A truncated file is read up to its damage and a session without usable telemetry keeps
    its metadata; both are noted. Raises ``bench.errors.SessionFileError`` (a ValueError)
    for a file that is no session at all.
    """
    from bench.sessionfile.reader import read_session

    session = read_session(path)
    notes: list[str] = []
    if not session.complete:  # cut short, or a damaged stretch skipped: what was lost
        notes.append(
            f"session {path} is damaged ({session.damage or 'cut short'}): what could be read "
            "is used; run `bench recover` for a complete copy"
        )
    telemetry: TelemetryArrays | None = None
    try:
        telemetry = session.telemetry()
    except ValueError as error:
        notes.append(f"session telemetry not read: {error}")
    return SessionData(
        telemetry=telemetry, metadata=session.metadata, path=Path(path), notes=tuple(notes)
    )


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "_", text).strip("_").lower() or "test"


def render_report(
    document: ResultsDocument,
    session: SessionData | None,
    out_dir: Path,
    *,
    notes: Sequence[str] = (),
    source: Path | None = None,
    motor_side: bool = True,
    against: ResultsDocument | None = None,
    against_source: Path | None = None,
) -> ReportResult:
    """Write the figures and ``report.html`` for ``document`` (read from ``source``) and the
    session's telemetry and metadata (None: no time-response figures). ``notes`` are shown at
    the top of the page beside the report's own. With ``against`` (a second results document,
    e.g. a sweep of the emulator fitted to this bench), the Bode difference of the sweeps the
    two share (same title, same controller) is drawn and stated."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    notes_list = [*notes, *(session.notes if session is not None else ())]
    telemetry = session.telemetry if session is not None else None
    written: list[Path] = []

    def add(into: list[html.FigureFile], figure: Figure, stem: str, caption: str) -> None:
        png, svg = fig.save(figure, out_dir, stem)
        written.extend((png, svg))
        into.append(html.FigureFile(png, svg, caption))

    groups = square_groups(document.tests)
    if groups and telemetry is None:
        notes_list.append("Time-response figures omitted: no session telemetry was read.")
    if not groups:
        notes_list.append("No square-wave tests: the time-response figures are omitted.")
    time_figures: list[html.FigureFile] = []
    for group in groups:
        if telemetry is None:
            break
        for direction, number, zoom_number in zip(DIRECTIONS, (6, 7), (8, 9), strict=True):
            traces = [
                trace
                for controller in group.controllers()
                if (trace := fig.edge_trace(telemetry, group.entries[controller], direction))
                is not None
            ]
            if not traces:
                notes_list.append(
                    f"{group.title}: no {direction} edge with telemetry: figure omitted."
                )
                continue
            which = ", ".join(
                f"{label(t.controller)} edge {t.edge_index + 1} of {t.n_edges} at "
                f"{t.edge.t_edge_s:.3f} s"
                for t in traces
            )
            stem = f"{_slug(group.title)}_{direction}"
            add(
                time_figures,
                fig.edge_figure(
                    traces,
                    title=f"square wave, {direction} edge: {group.title}",
                    motor_side=motor_side,
                ),
                stem,
                f"Square-wave response on the {direction} edge (cf. paper Fig. {number}); {which}.",
            )
            zoom = fig.zoom_half_range_deg(traces)
            add(
                time_figures,
                fig.edge_figure(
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

    sweep_list = sweeps(document.tests)
    if not sweep_list:
        notes_list.append("No sweep: the magnitude and phase figures are omitted.")
    frequency_figures: list[html.FigureFile] = []
    for sweep in sweep_list:
        amplitude = sweep.amplitude_deg
        method = sweep.method
        level = "the level of a {:g} deg sine" if method == "multisine" else "{:g} deg amplitude"
        at = f" at {level.format(amplitude)}" if math.isfinite(amplitude) else ""
        if method != "stepped":
            at += (
                f", by {'periodic log chirp' if method == 'chirp' else 'Schroeder multisine'} "
                "(H1 = Sxy/Sxx; lines with a coherence below 0.9 crossed and not used)"
            )
        stem = _slug(sweep.title)
        magnitude, phase = fig.magnitude_phase_figures(sweep)
        add(
            frequency_figures,
            magnitude,
            f"{stem}_magnitude",
            f"Closed-loop magnitude{at} (cf. paper Fig. 10); rate-limited points ringed.",
        )
        add(
            frequency_figures,
            phase,
            f"{stem}_phase",
            f"Closed-loop phase{at} (cf. paper Fig. 11); rate-limited points ringed.",
        )
        add(
            frequency_figures,
            fig.bode_figure(sweep),
            f"{stem}_bode",
            f"Bode view: closed-loop magnitude over phase{at} on a logarithmic frequency "
            "axis; rate-limited points ringed.",
        )

    for title, _test, amplitude_map in amplitude_maps(document.tests):
        stem = _slug(title)
        for controller in ordered(amplitude_map.sweeps[0].controllers):
            for quantity in ("magnitude", "phase"):
                add(
                    frequency_figures,
                    fig.amplitude_map_figure(amplitude_map, controller, quantity, title),
                    f"{stem}_{controller}_{quantity}_map",
                    f"{label(controller)}: closed-loop {quantity} against frequency and "
                    "amplitude; the dashed curve is the fin's rate-limit boundary, amplitude x "
                    f"2 pi f = {amplitude_map.fin_peak_rate_deg_s:.0f} deg/s (the fin's fastest "
                    "measured): above and to the right of it the fin cannot follow.",
                )
        add(
            frequency_figures,
            fig.bandwidth_amplitude_figure(amplitude_map, title),
            f"{stem}_bandwidth",
            "The -3 dB bandwidth against amplitude, per controller (a bandwidth above the "
            "sweep drawn as a triangle at its top). " + amplitude_map.bandwidth_statement,
        )

    if against is not None:
        other = {sweep.title: sweep for sweep in sweeps(against.tests)}
        pairs = [(sweep, other[sweep.title]) for sweep in sweep_list if sweep.title in other]
        where = str(against_source) if against_source is not None else "the other results"
        if not pairs:
            notes_list.append(
                f"No sweep of {where} has the title of one of these: no Bode difference."
            )
        for mine, theirs in pairs:
            figure, worst = fig.bode_difference_figure(mine, theirs, f"{mine.title}: {where}")
            words = "; ".join(
                f"{label(c)}: at most {db:.2f} dB and {deg:.1f} deg over {n} frequencies"
                for c, (db, deg, n) in worst.items()
            )
            if not worst:
                notes_list.append(f"The sweep {mine.title!r} of {where} shares no controller.")
                continue
            add(
                frequency_figures,
                figure,
                f"{_slug(mine.title)}_bode_difference",
                f"Bode difference, this sweep minus the same sweep of {where} (fin, at the "
                f"frequencies both measured): {words}.",
            )

    metadata = session.metadata if session is not None else {}
    from_emulator = emulated(document, metadata.get("session", {}))
    campaign = document.campaign.name
    page = html.Page(
        title="afc-bench report" + (f": {campaign}" if campaign else ""),
        document=document,
        source=source,
        metadata=metadata,
        session_path=session.path if session is not None else None,
        notes=notes_list,
        groups=groups,
        sweeps=sweep_list,
        statements=compare_with_paper(document, emulated=from_emulator),
        emulated=from_emulator,
        time_figures=time_figures,
        frequency_figures=frequency_figures,
    )
    html_path = out_dir / "report.html"
    html_path.write_text(html.render(page), encoding="utf-8")
    return ReportResult(out_dir, html_path, tuple(written), tuple(notes_list))


def build_report(source: Path, out_dir: Path, against: Path | None = None) -> ReportResult:
    """Report of a results directory (``results.json`` + ``session.mcap``) or of a session file
    ``X.mcap`` (with ``results.json`` beside it), written into ``out_dir`` (created).

    Raises UsageError naming the path when results.json is missing or malformed. A missing or
    unreadable session file is not an error: the time-response figures and the session
    metadata are left out and the report says why.
    """
    results_path, session_path = _paths(Path(source))
    document = ResultsDocument.load(results_path)
    notes: list[str] = []
    session: SessionData | None = None
    if not session_path.exists() and document.session and Path(document.session).is_file():
        session_path = Path(document.session)
    if session_path.exists():
        try:
            session = load_session(session_path)
        except (BenchError, OSError, ValueError) as error:
            notes.append(f"session {session_path} not read: {error}")
    else:
        notes.append(f"session file {session_path} not found: no telemetry or metadata")
    other = None
    if against is not None:
        other_path, _ = _paths(Path(against))
        other = ResultsDocument.load(other_path)
    return render_report(
        document,
        session,
        Path(out_dir),
        notes=notes,
        source=results_path,
        against=other,
        against_source=Path(against) if against is not None else None,
    )
