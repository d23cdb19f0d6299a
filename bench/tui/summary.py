"""One-line descriptions for the top bar and the event log (no textual)."""

from __future__ import annotations

from typing import Any

from rich.text import Text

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
    return "\N{EN DASH}" if value is None else format(value, spec)


def _edge_metrics(metrics: dict[str, Any]) -> str:
    rise = _num(metrics.get("rise_time_s"), ".3f")
    settle = _num(metrics.get("settling_time_s"), ".3f")
    overshoot = _num(metrics.get("overshoot_pct"), ".1f")
    return f"rise {rise} s, settle {settle} s, OS {overshoot} %"


def summarise_entry(entry: dict[str, Any]) -> str:
    """The headline metrics of a results.json test entry (fin)."""
    fin = entry.get("fin", {})
    kind = entry.get("kind")
    if kind == "square":
        return "; ".join(
            f"{direction} {_edge_metrics(fin.get(direction, {}))}"
            for direction in ("rising", "falling")
        )
    if kind == "step":
        return _edge_metrics(fin)
    return (
        f"mag {_num(fin.get('mag_db'), '+.2f')} dB, phase {_num(fin.get('phase_deg'), '+.1f')} deg"
    )
