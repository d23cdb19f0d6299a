"""The report's HTML page: one self-contained document (inline CSS, the PNG figures embedded as
data URIs, links to the SVG and PNG files beside it), no script and nothing fetched.

It reads top-down as an engineer opens it: the table of contents and the notes, then the
verdict (the limit checks), the comparison with the paper and the figures; the step and sweep
tables next; the session, the OBC identity and the definitions used last.
"""

from __future__ import annotations

import base64
import datetime as _dt
import html
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

from bench import __version__
from bench.report.contents import (
    DIRECTIONS,
    SquareGroup,
    Sweep,
    controller_of,
    label,
    square_of,
    titled,
)
from bench.report.paper import PaperStatement, paper_claims
from bench.results import DirectionResult, ResultsDocument, SweepResult, TestResult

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

#: The sections in the order of the page: (id, heading).
SECTIONS = (
    ("verdict", "Verdict: limit checks"),
    ("paper", "Comparison with the paper"),
    ("figures", "Figures"),
    ("steps", "Step metrics"),
    ("sweeps", "Sweep summaries"),
    ("session", "Session"),
    ("obc", "OBC identity"),
    ("definitions", "Definitions used"),
)
#: The parts of the figures section: (id, heading).
FIGURE_GROUPS = (
    ("figures-time", "Square-wave responses (cf. paper Figs. 6-9)"),
    ("figures-frequency", "Frequency response (cf. paper Figs. 10-11, and a Bode view)"),
)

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
p.verdict { font-size: 1.15em; }
nav.toc { background: #f6f6f6; border: 1px solid #ddd; padding: 0.4em 1em; display: inline-block; }
nav.toc ol { margin: 0.3em 0; padding-left: 1.4em; } nav.toc ol ol { list-style: disc; }
figure { margin: 1em 0; } figure img { max-width: 100%; border: 1px solid #ddd; }
figcaption { font-size: 0.9em; color: #444; }
code { font-size: 0.9em; }
"""


@dataclass(frozen=True)
class FigureFile:
    """A figure written beside the page."""

    png: Path
    svg: Path
    caption: str


@dataclass(frozen=True)
class Page:
    """Everything the page shows."""

    title: str
    document: ResultsDocument
    source: Path | None
    """Where the results were read from (None: given in memory)."""
    metadata: Mapping[str, Mapping[str, str]]
    """The session's metadata (empty: no session read)."""
    session_path: Path | None
    notes: Sequence[str]
    groups: Sequence[SquareGroup]
    sweeps: Sequence[Sweep]
    statements: Sequence[PaperStatement]
    emulated: bool | None
    time_figures: Sequence[FigureFile]
    frequency_figures: Sequence[FigureFile]


def render(page: Page) -> str:
    """The whole HTML document of ``page``."""
    tests = page.document.tests
    bodies = {
        "verdict": _verdict_section(page.document),
        "paper": _paper_section(page.statements, page.emulated),
        "figures": _figures_section(page.time_figures, page.frequency_figures),
        "steps": _step_section(page.groups),
        "sweeps": _sweep_section(page.sweeps),
        "session": _session_section(page),
        "obc": _obc_section(page.metadata),
        "definitions": _definitions_section(tests),
    }
    parts = [
        '<!DOCTYPE html><html lang="en"><head><meta charset="utf-8">',
        f"<title>{_e(page.title)}</title><style>{_CSS}</style></head><body>",
        f"<h1>{_e(page.title)}</h1>",
        _contents(bool(page.notes)),
    ]
    if page.notes:
        parts.append(
            '<div class="note" id="notes"><ul>'
            + "".join(f"<li>{_e(n)}</li>" for n in page.notes)
            + "</ul></div>"
        )
    for anchor, heading in SECTIONS:
        parts.append(f'<section id="{anchor}"><h2>{_e(heading)}</h2>{bodies[anchor]}</section>')
    parts.append("</body></html>\n")
    return "".join(parts)


def _contents(notes: bool) -> str:
    """The table of contents: the notes if any, every section, the parts of the figures."""
    items = [_link("notes", "Notes")] if notes else []
    for anchor, heading in SECTIONS:
        sub = ""
        if anchor == "figures":
            sub = "<ol>" + "".join(_link(a, h) for a, h in FIGURE_GROUPS) + "</ol>"
        items.append(_link(anchor, heading, sub))
    return (
        '<nav class="toc" aria-label="Contents"><strong>Contents</strong><ol>'
        + "".join(items)
        + "</ol></nav>"
    )


def _link(anchor: str, heading: str, inner: str = "") -> str:
    return f'<li><a href="#{anchor}">{_e(heading)}</a>{inner}</li>'


# ---------------------------------------------------------------------------- small pieces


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


def _note(text: str) -> str:
    return f'<p class="note">{text}</p>'


# ---------------------------------------------------------------------------- the verdict


class Check(NamedTuple):
    """A row of the verdict."""

    test: str
    controller: str
    check: str
    value: str
    passed: bool
    note: str


def _verdict_section(document: ResultsDocument) -> str:
    rows = [row for test in document.tests for row in _checks(test)]
    parts = []
    if document.aborted:
        parts.append(
            _note(
                f"The campaign was aborted: {_e(document.aborted)}. The results hold the tests "
                "run until then."
            )
        )
    if not rows:
        parts.append(_note("The results hold no limit checks."))
        return "".join(parts)
    passed_count = sum(row.passed for row in rows)
    overall = passed_count == len(rows)
    parts.insert(
        0,
        f'<p class="verdict">{passed_count} of {len(rows)} checks passed: {_verdict(overall)}</p>',
    )
    body = [
        "<table><thead><tr><th>test</th><th>controller</th><th>limit</th><th>value</th>"
        "<th>result</th><th>note</th></tr></thead><tbody>"
    ]
    for row in rows:
        body.append(
            f"<tr><td>{_e(row.test)}</td><td>{_e(row.controller)}</td>"
            f'<td><code>{_e(row.check)}</code></td><td class="num">{_e(row.value)}</td>'
            f"<td>{_verdict(row.passed)}</td><td>{_e(row.note)}</td></tr>"
        )
    body.append("</tbody></table>")
    parts.append("".join(body))
    return "".join(parts)


def _checks(test: TestResult) -> list[Check]:
    """A test's rows of the verdict: its limit checks, no OBC fault in its runs, and no error
    that stopped it."""
    name = titled(test.name, test.repetition)
    sweep = test.kind == "sweep"
    default_controller = "" if sweep else controller_of(test)
    who = label(default_controller) if default_controller else "all"
    rows = [
        Check(
            name,
            label(item.controller or default_controller),
            item.limit,
            format_value(item.value),
            item.passed,
            item.note,
        )
        for item in test.limits
    ]
    if sweep:
        runs = [run for result in (test.controllers or {}).values() for run in result.runs]
    else:
        runs = [test.run] if test.run is not None else []
    # the campaign's own run-validity check says it for each waveform test (results version 2)
    checked = any(item.limit == "no OBC fault" for item in test.limits)
    if runs and not checked:
        faults = [fault for run in runs for fault in run.faults]
        rows.append(
            Check(
                name,
                who,
                "no OBC fault during the test",
                str(len(faults)),
                not faults,
                ", ".join(fault.code for fault in faults),
            )
        )
    if test.error is not None:
        rows.append(Check(name, who, "the test ran to its end", "-", False, test.error))
    return rows


# ---------------------------------------------------------------------------- paper, figures


def _paper_section(statements: Sequence[PaperStatement], emulated: bool | None) -> str:
    parts = [f"<p>{_e(paper_claims(emulated))}</p><ul>"]
    for statement in statements:
        parts.append(f"<li>{_verdict_paper(statement.agrees)} {_e(statement.text)}</li>")
    parts.append("</ul>")
    return "".join(parts)


def _verdict_paper(agrees: bool | None) -> str:
    if agrees is None:
        return '<span class="unknown">[cannot tell]</span>'
    if agrees:
        return '<span class="pass">[agrees]</span>'
    return '<span class="fail">[disagrees]</span>'


def _figures_section(
    time_figures: Sequence[FigureFile], frequency_figures: Sequence[FigureFile]
) -> str:
    parts = []
    for (anchor, heading), figures in zip(
        FIGURE_GROUPS, (time_figures, frequency_figures), strict=True
    ):
        parts.append(f'<h3 id="{anchor}">{_e(heading)}</h3>')
        parts.extend(_figure(figure) for figure in figures)
        if not figures:
            parts.append(_note("None (see the notes at the top)."))
    return "".join(parts)


def _figure(figure: FigureFile) -> str:
    data = base64.b64encode(figure.png.read_bytes()).decode("ascii")
    caption = _e(figure.caption)
    return (
        f'<figure id="fig-{_e(figure.png.stem)}"><img src="data:image/png;base64,{data}" '
        f'alt="{caption}"><figcaption>{caption} (<a href="{_e(figure.svg.name)}">SVG</a>, '
        f'<a href="{_e(figure.png.name)}">PNG</a>)</figcaption></figure>'
    )


# ---------------------------------------------------------------------------- step and sweep tables


def _step_section(groups: Sequence[SquareGroup]) -> str:
    if not groups:
        return _note(
            "No square-wave tests in the results: no step metrics and no time-response figures."
        )
    parts = [
        "<p>Per controller and edge direction, the mean over that direction's "
        "analysed edges where the metric is defined (per-edge values are in results.json). "
        "Peak time is undefined without overshoot.</p>"
    ]
    header = ["test", "controller", "edge", "edges", "config"] + [
        f"{name} ({unit})<small>{key}</small>" for key, name, unit in STEP_METRICS
    ]
    numeric = {3, *range(5, len(header))}
    for signal, heading in (("fin", "Fin (potentiometer)"), ("motor_side", "Motor side (encoder)")):
        rows = []
        for group in groups:
            for controller in group.controllers():
                test = group.entries[controller]
                results = square_of(test, signal)
                if results is None:
                    continue
                config = test.run.config_hash if test.run is not None else "-"
                for direction in DIRECTIONS:
                    side = results.rising if direction == "rising" else results.falling
                    rows.append(
                        [
                            group.title,
                            label(controller),
                            direction,
                            format_value(side.n_edges),
                            config,
                            *(_metric_cell(side, key) for key, _, _ in STEP_METRICS),
                        ]
                    )
        if rows:
            parts.append(f"<h3>{heading}</h3>")
            parts.append(_table(header, rows, numeric))
    return "".join(parts)


def _metric_cell(side: DirectionResult, key: str) -> str:
    """A direction's mean metric, with "(n of N edges)" when some edges left it undefined (the
    mean is over the others: an edge that never settled does not lengthen the mean)."""
    text = format_value(getattr(side, key))
    defined = getattr(side.stats, key).n
    if 0 < defined < side.n_edges:
        text += f" ({defined} of {side.n_edges} edges)"
    return text


def _bandwidth_text(result: SweepResult) -> str:
    if not math.isfinite(result.bandwidth_hz) and result.bandwidth_is_lower_bound:
        f_max = result.fin.freq_max_hz
        if math.isfinite(f_max):
            return f"> {format_value(f_max)} (lower bound)"
        return "above the sweep (lower bound)"
    return format_value(result.bandwidth_hz)


def _sweep_section(sweeps: Sequence[Sweep]) -> str:
    if not sweeps:
        return _note(
            "No sweep in the results: no frequency-response table and no magnitude or phase "
            "figures."
        )
    header = ["sweep", "controller", "config"] + [
        f"{name} ({unit})<small>{key}</small>" for key, name, unit in SWEEP_METRICS
    ]
    rows = []
    comparisons = []
    for sweep in sweeps:
        for controller, result in sweep.ordered():
            method = sweep.method
            rows.append(
                [
                    sweep.title if method == "stepped" else f"{sweep.title} ({method})",
                    label(controller),
                    result.config_hash,
                    _bandwidth_text(result),
                    *(format_value(getattr(result, key)) for key, _, _ in SWEEP_METRICS[1:]),
                ]
            )
        comparison = sweep.comparison
        if comparison is not None:
            deltas = [abs(v) for v in comparison.delta_mag_db if math.isfinite(v)]
            comparisons.append(
                [
                    sweep.title,
                    f"{label(comparison.b)} - {label(comparison.a)}",
                    format_value(comparison.delta_bandwidth_hz),
                    format_value(comparison.delta_phase_90_hz),
                    format_value(comparison.delta_peak_mag_db),
                    format_value(max(deltas) if deltas else None),
                ]
            )
    parts = [
        _table(header, rows, set(range(3, len(header)))),
        "<p>A bandwidth marked <em>lower bound</em> is above the highest frequency "
        "swept (the magnitude never fell to -3 dB).</p>",
    ]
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


# ---------------------------------------------------------------------------- identity, definitions


def _session_section(page: Page) -> str:
    document, meta = page.document, page.metadata
    info = meta.get("session", {})
    ident = meta.get("obc_ident", {})
    start = meta.get("config_start", {}).get("config_hash")
    end = meta.get("config_end", {}).get("config_hash")
    if start and end:
        change = "unchanged" if start == end else "differs from the start"
        end_text = f"{end} ({change})"
    else:
        end_text = end or "not recorded (session not closed cleanly, or no session)"
    obc = document.obc
    firmware = ident.get("firmware_name") or obc.firmware
    version = ident.get("firmware_version") or obc.firmware_version
    if not version and all(k in ident for k in ("fw_major", "fw_minor", "fw_patch")):
        version = f"{ident['fw_major']}.{ident['fw_minor']}.{ident['fw_patch']}"
    rows = [
        ("results", str(page.source) if page.source is not None else "given in memory"),
        ("session file", str(page.session_path) if page.session_path else "none read"),
        ("software version (results)", document.software_version or "not recorded"),
        (
            "software version (session)",
            info.get("software_version")
            or meta.get("recording", {}).get("software_version", "not recorded"),
        ),
        ("report generated by", f"afc-bench {__version__}"),
        ("OBC", f"{firmware or 'unknown'} {version or ''}".strip()),
        (
            "emulated or hardware",
            {True: "emulated OBC", False: "hardware OBC", None: "not recorded"}[page.emulated],
        ),
        ("configuration hash at start", start or "not recorded"),
        ("configuration hash at end", end_text),
    ]
    for key in ("campaign", "port", "command_line", "operator_note"):
        if info.get(key):
            rows.append((key.replace("_", " "), info[key]))
    if info.get("start_time_unix_ns", "").isdigit():
        started = _dt.datetime.fromtimestamp(int(info["start_time_unix_ns"]) / 1e9, _dt.UTC)
        rows.append(("session started", started.isoformat(timespec="seconds")))
    parts = [_table(("item", "value"), rows, set())]
    if not meta:
        parts.append(
            _note(
                "No session metadata: "
                + _e(
                    "; ".join(n for n in page.notes if "session" in n) or "no session file was read"
                )
            )
        )
    return "".join(parts)


def _obc_section(metadata: Mapping[str, Mapping[str, str]]) -> str:
    ident = metadata.get("obc_ident", {})
    if not ident:
        return _note("The session records no OBC identity (IDENT).")
    return _table(("field", "value"), sorted(ident.items()), set())


def _definitions_section(tests: Sequence[TestResult]) -> str:
    seen: list[tuple[list[str], Mapping[str, Any]]] = []
    for test in tests:
        definitions = test.settings.definitions
        for names, known in seen:
            if known == definitions:
                names.append(test.name)
                break
        else:
            seen.append(([test.name], definitions))
    if not seen:
        return _note("The results record no definitions.")
    parts = []
    for names, known in seen:
        if len(seen) > 1:
            parts.append(f"<p>For {_e(', '.join(dict.fromkeys(names)))}:</p>")
        rows = []
        for key, value in known.items():
            if isinstance(value, Mapping):
                value = "; ".join(f"{k}: {v}" for k, v in value.items())
            rows.append((str(key), str(value)))
        parts.append(_table(("quantity", "definition"), rows, set()))
    return "".join(parts)
