"""One-line descriptions for the top bar and the event log (no textual)."""

from __future__ import annotations

import math
from typing import Any

from rich.text import Text

from bench.analysis import SineResponse, StepMetrics
from bench.results import SquareResult, TestResult
from bench.runner import BenchSession


def describe_session(session: BenchSession) -> Text:
    """OBC identity, emulated or hardware, clock mode, port and recording path."""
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
    if session.session_path is not None:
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
