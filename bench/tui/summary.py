"""One-line descriptions for the top bar and the event log (no textual)."""

from __future__ import annotations

import math
from typing import Any

from rich.text import Text

from bench.analysis import SineResponse, StepMetrics
from bench.results import SquareResult, TestResult
from bench.runner import BenchSession


def describe_session(session: BenchSession, *, recording: bool = True) -> Text:
    """OBC identity, emulated or hardware, clock mode, port (and recording path)."""
    link = session.link
    assert link is not None and link.ident is not None
    ident = link.ident
    options = session.options
    if options.port is None:
        device = session.emulator_device
        port = f"embedded emulator ({device})" if device else "embedded emulator"
    else:
        port = options.port
    if link.lockstep:
        clock = "lockstep"
    elif options.port is None:
        clock = f"x{options.speed:g}"
    else:
        clock = "real time"
    text = Text()
    text.append(f"{ident.firmware_name} {ident.firmware_version}", "bold")
    text.append(
        f"  {'emulated' if link.emulated else 'HARDWARE'}",
        "cyan" if link.emulated else "bold magenta",
    )
    text.append(f" {clock}  port {port}")
    if recording and session.session_path is not None:
        text.append(f"  rec {session.session_path}", "grey62")
    return text


def _num(value: Any, spec: str) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "\N{EN DASH}"
    return format(value, spec)


def _edge_metrics(metrics: Any) -> str:
    rise = _num(metrics.rise_time_s, ".3f")
    settle = _num(metrics.settling_time_s, ".3f")
    overshoot = _num(metrics.overshoot_pct, ".1f")
    return f"rise {rise} s, settle {settle} s, OS {overshoot} %"


def summarise_entry(entry: TestResult) -> str:
    """The headline metrics of a test (fin)."""
    fin = entry.fin
    if isinstance(fin, SquareResult):
        return "; ".join(
            f"{direction} {_edge_metrics(getattr(fin, direction))}"
            for direction in ("rising", "falling")
        )
    if isinstance(fin, StepMetrics):
        return _edge_metrics(fin)
    if isinstance(fin, SineResponse):
        return f"mag {_num(fin.mag_db, '+.2f')} dB, phase {_num(fin.phase_deg, '+.1f')} deg"
    if entry.tracking is not None:
        return f"rms error {_num(entry.tracking.rms_error_deg, '.2f')} deg"
    return ""


# ---------------------------------------------------------------------------- results tables


def results_tables(
    entries: list[TestResult],
) -> tuple[list[str], list[list[str]], list[str], list[list[str]], list[str], list[list[str]]]:
    """The session's results as the report's tables define them (its columns, its number
    format): step metrics per test, controller and edge direction (fin); sweeps per controller;
    every limit check. Returns (step header, rows, sweep header, rows, limits header, rows).

    Imports the report's definitions on first use (call it from a worker thread: the report
    package brings matplotlib)."""
    from bench.report.html import STEP_METRICS, SWEEP_METRICS, format_value

    step_header = ["test", "ctrl", "edge", "n", *(name for _key, name, _unit in STEP_METRICS)]
    step_rows: list[list[str]] = []
    sweep_header = ["sweep", "ctrl", "config", *(name for _key, name, _unit in SWEEP_METRICS)]
    sweep_rows: list[list[str]] = []
    limit_header = ["test", "ctrl", "check", "value", "result"]
    limit_rows: list[list[str]] = []
    for entry in entries:
        fin = entry.fin
        controller = entry.controller or ""
        if isinstance(fin, SquareResult):
            for direction in ("rising", "falling"):
                side = getattr(fin, direction)
                step_rows.append(
                    [entry.name, controller, direction, format_value(side.n_edges)]
                    + [format_value(getattr(side, key)) for key, _name, _unit in STEP_METRICS]
                )
        elif isinstance(fin, StepMetrics):
            step_rows.append(
                [entry.name, controller, "step", "1"]
                + [format_value(getattr(fin, key)) for key, _name, _unit in STEP_METRICS]
            )
        for name, result in (entry.controllers or {}).items():
            bandwidth = format_value(result.bandwidth_hz)
            if result.bandwidth_is_lower_bound and not math.isfinite(result.bandwidth_hz):
                bandwidth = f"> {format_value(result.fin.freq_max_hz)}"
            sweep_rows.append(
                [entry.name, name, result.config_hash, bandwidth]
                + [format_value(getattr(result, key)) for key, _n, _u in SWEEP_METRICS[1:]]
            )
        if entry.error is not None:
            limit_rows.append([entry.name, controller, entry.error, "", "FAIL"])
        for check in entry.limits:
            limit_rows.append(
                [
                    entry.name,
                    check.controller or controller,
                    check.limit,
                    format_value(check.value),
                    "pass" if check.passed else "FAIL",
                ]
            )
    return step_header, step_rows, sweep_header, sweep_rows, limit_header, limit_rows
