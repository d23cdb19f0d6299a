"""The console's read-only panels: OBC state, live numbers, link health, the OBC's
configuration, the recording indicator and the event log."""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from rich.segment import Segment
from rich.style import Style
from rich.text import Text
from textual.events import Resize
from textual.strip import Strip
from textual.widget import Widget
from textual.widgets import RichLog, Static

import protocol as p
from bench.tui.live import LiveSample
from bench.tui.widgets.layout import KeepsLines

REF_STYLE = "bold yellow"
FIN_STYLE = "bold cyan"
ENC_STYLE = "magenta"
AXIS_STYLE = "grey50"
NO_VALUE = "\N{EN DASH}"  # an undefined metric
STATE_CLASSES = {
    p.ObcState.DISARMED: "state-disarmed",
    p.ObcState.ARMED: "state-armed",
    p.ObcState.ESTOP: "state-estop",
    p.ObcState.FAULT: "state-fault",
}


def fmt(value: Any, spec: str, unit: str = "") -> str:
    """``value`` formatted, or an en dash when it is undefined (None or nan)."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return NO_VALUE
    return f"{value:{spec}}{unit}"


def rows_text(rows: Sequence[tuple[str, str | Text]], label_width: int) -> Text:
    """Label/value lines as one Text (cheaper to redraw than a Rich Table)."""
    text = Text(no_wrap=True, overflow="ellipsis")
    for number, (label, value) in enumerate(rows):
        if number:
            text.append("\n")
        text.append(f"{label:<{label_width}} ", AXIS_STYLE)
        text.append(value)
    return text


class StateBadge(Static):
    """The OBC state in large letters (or that there is no link)."""

    _text = ""
    _css = ""

    def show(self, state: p.ObcState | int | None, *, connected: bool, latched: bool) -> None:
        if state is None or not connected:
            text, css = ("NO LINK" if state is not None else "CONNECTING"), "state-offline"
        elif not isinstance(state, p.ObcState):  # a state this bench does not know
            text, css = f"STATE {state}", "state-fault"
        else:
            text, css = state.name, STATE_CLASSES[state]
            if latched and state != p.ObcState.ESTOP:
                text = f"{text} (E-STOP latched)"
                css = "state-estop"
        if text != self._text:
            self._text = text
            self.update(text, layout=False)
        if css != self._css:
            self._css = css
            for name in (*STATE_CLASSES.values(), "state-offline"):
                self.set_class(name == css, name)


class TextPanel(KeepsLines, Widget):
    """A Static's job for text redrawn several times a second: the text's lines are turned into
    segments once per update and width (Rich, no wrapping: a line longer than the panel is cut at
    its edge, with an ellipsis if the text's overflow asks) and served through the line API,
    where a Static would re-measure and re-wrap its content on every redraw; the border, padding
    and title are Textual's as for any widget."""

    def __init__(self, text: str | Text = "", **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self._text = Text(text) if isinstance(text, str) else text
        self._lines: list[Text] | None = None
        self._strips: dict[tuple[int, int], Strip] = {}
        self._base: Style | None = None  # rich_style, which walks the ancestors: once per look

    def update(self, text: str | Text, *, layout: bool = False) -> None:
        self._text = Text(text) if isinstance(text, str) else text
        self._lines = None
        self._strips.clear()
        self.refresh(layout=layout)

    def notify_style_update(self) -> None:
        super().notify_style_update()
        self._strips.clear()  # the base style (colour, background) may have changed
        self._base = None

    def render_line(self, y: int) -> Strip:
        width = self.content_size.width
        strip = self._strips.get((y, width))
        if strip is None:
            if self._lines is None:
                self._lines = list(self._text.split("\n", allow_blank=True))
            line = self._lines[y].copy() if y < len(self._lines) else Text()
            if line.cell_len > width:  # cut at the edge, with an ellipsis if the text asks
                line.truncate(width, overflow=self._text.overflow or "crop")
            base = self._base
            if base is None:
                base = self._base = self.rich_style
            segments = Segment.apply_style(line.render(self.app.console, end=""), base)
            strip = Strip(list(segments)).adjust_cell_length(width, base)
            self._strips[(y, width)] = strip
        return strip


class LivePanel(TextPanel):
    """The latest sample: reference, fin angle (pot and encoder side), load, output, current."""

    _shown: tuple[Any, ...] = ()

    def show(self, sample: LiveSample | None, *, compact: bool) -> None:
        key = (sample, compact)
        if key == self._shown:
            return
        self._shown = key
        if sample is None:
            self.update("waiting for telemetry…", layout=False)
            return
        flags = ", ".join(sample.flag_names) or NO_VALUE
        # the OBC reports its last reference whatever its state, but only an armed loop applies
        # it: after an E-STOP or a DISARM the fin is free, and a reference would mislead
        armed = sample.state == p.ObcState.ARMED
        if compact:
            text = Text(no_wrap=True, overflow="ellipsis")
            text.append(f"ref {sample.ref_deg:+.2f}" if armed else f"ref {NO_VALUE}", REF_STYLE)
            text.append(" ")
            text.append(f"pot {sample.pot_deg:+.2f}", FIN_STYLE)
            text.append(" ")
            text.append(f"enc {sample.encoder_fin_deg:+.2f}", ENC_STYLE)
            text.append(f" deg  t {sample.t_s:.1f} s\n")
            text.append(
                f"u {sample.u_v:+5.2f} V  I {sample.current_a:+5.2f} A  "
                f"load {sample.load_nm:+5.2f} N m  {flags}"
            )
            self.update(text, layout=False)
            return
        rows: list[tuple[str, str | Text]] = [
            ("OBC time", f"{sample.t_s:10.3f} s"),
            (
                "reference",
                Text(
                    f"{sample.ref_deg:+10.3f} deg" if armed else f"{'not applied':>14}",
                    REF_STYLE,
                ),
            ),
            ("fin (pot)", Text(f"{sample.pot_deg:+10.3f} deg", FIN_STYLE)),
            ("fin (encoder)", Text(f"{sample.encoder_fin_deg:+10.3f} deg", ENC_STYLE)),
            (
                "error",
                f"{sample.ref_deg - sample.pot_deg:+10.3f} deg" if armed else f"{NO_VALUE:>10}",
            ),
            ("load", f"{sample.load_nm:+10.3f} N m"),
            ("output", f"{sample.u_v:+10.3f} V"),
            ("current", f"{sample.current_a:+10.3f} A"),
            ("flags", Text(flags, "bold" if sample.flags & 0x0F else "")),
        ]
        self.update(rows_text(rows, 13), layout=False)


class HealthPanel(KeepsLines, Static):
    """Link health from ``link.health.last`` (published once a second by the engine)."""

    def show(self, health: dict[str, Any], *, disconnects: int, compact: bool) -> None:
        if not health:
            self.update("link statistics after 1 s…", layout=False)
            return
        rx = fmt(health.get("rx_frames_per_s"), ".0f")
        crc = f"{health.get('rx_crc_failures', 0)}/{health.get('obc_crc_failures', NO_VALUE)}"
        lost = f"{health.get('rx_frames_lost', 0)}/{health.get('obc_frames_lost', NO_VALUE)}"
        p99 = fmt(health.get("rx_latency_p99_ms"), ".1f", " ms")
        drift = fmt(health.get("clock_drift_ppm"), "+.0f", " ppm")
        late = health.get("obc_late_setpoints", NO_VALUE)
        stall = fmt(health.get("host_stall_worst_ms"), ".0f", " ms")
        stall_now = fmt(health.get("host_stall_max_ms"), ".0f", " ms")
        lead = fmt(health.get("setpoint_lead_ms"), ".0f", " ms")
        if compact:
            self.update(
                Text(
                    f"rx {rx}/s CRC {crc} lost {lost}\n"
                    f"late {late} disc {disconnects} stall {stall}",
                    no_wrap=True,
                    overflow="ellipsis",
                ),
                layout=False,
            )
            return
        rows: list[tuple[str, str | Text]] = [
            ("frames/s", f"rx {rx}, tx {fmt(health.get('tx_frames_per_s'), '.0f')}"),
            ("CRC failures", f"{crc} (rx/OBC)"),
            ("frames lost", f"{lost} (rx/OBC)"),
            ("latency p99", f"{p99} (p50 {fmt(health.get('rx_latency_p50_ms'), '.1f')})"),
            ("clock drift", drift),
            ("late setpoints", str(late)),
            ("disconnects", str(disconnects)),
            ("host stalls", f"{stall_now} (worst {stall})"),
            ("setpoint lead", lead),
        ]
        self.update(rows_text(rows, 14), layout=False)


def config_rows(report: p.ConfigReport) -> list[tuple[str, str | Text]]:
    profile = p.enum_name(p.TelemetryProfile, report.telemetry_profile).lower().replace("_", "-")
    return [
        ("controller", p.enum_name(p.ControllerKind, report.controller).lower()),
        (
            "Kp Ki Kd",
            f"{report.kp_v_per_deg:g} {report.ki_v_per_deg_s:g} {report.kd_v_s_per_deg:g}",
        ),
        ("feedback", p.enum_name(p.FeedbackSource, report.feedback).lower()),
        ("output limit", f"{report.output_limit_v:g} V"),
        ("telemetry", profile),
        ("fin limit", f"+-{report.fin_limit_deg:g} deg"),
        ("watchdog", f"{report.watchdog_ms} ms"),
        ("config hash", f"{report.config_hash:08x}"),
    ]


class ConfigPanel(KeepsLines, Static):
    """The OBC's configuration as it last reported it (CONFIG_REPORT)."""

    def show(self, report: p.ConfigReport | None) -> None:
        if report is None:
            self.update("no CONFIG_REPORT yet")
            return
        self.update(rows_text(config_rows(report), 12), layout=False)


def size_text(size: int) -> str:
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if size >= scale:
            return f"{size / scale:.1f} {unit}"
    return f"{size} B"


def fit_path(path: str, width: int) -> str:
    """``path`` in ``width`` characters: its start elided, so the file and its folder show."""
    return path if len(path) <= width else "…" + path[len(path) - width + 1 :]


class RecordingBadge(Static):
    """Always on: ``● REC`` with the file, the time recorded, its size and message count; what
    stopped it when it stopped."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.path: Path | None = None
        self.started = time.monotonic()
        self._shown = ""

    def start(self, path: Path | None) -> None:
        self.path = path
        self.started = time.monotonic()

    def show(self, *, messages: int, error: str, compact: bool) -> None:
        if self.path is None:
            text, css = "not recording", "rec-off"
        elif error:
            text, css = f"REC STOPPED: {error}", "rec-error"
        else:
            elapsed = int(time.monotonic() - self.started)
            clock = f"{elapsed // 3600:d}:{elapsed % 3600 // 60:02d}:{elapsed % 60:02d}"
            try:
                size = size_text(self.path.stat().st_size)
            except OSError:
                size = "?"
            head = f"● REC {clock} {size} {messages:,} msg  "
            room = max(self.size.width - 2 - len(head), 12)
            text = head + fit_path(str(self.path), room)
            css = "rec-on"
        if text != self._shown:
            self._shown = text
            self.update(text, layout=False)
            for name in ("rec-off", "rec-error", "rec-on"):
                self.set_class(name == css, name)


class EventLog(RichLog):
    """Timestamped events: faults, NAKs, link, tests, operator actions and notes. A RichLog
    wraps each line at the width it has when the line is written; this one wraps them all
    again when its width changes (a hidden tab shown, the terminal resized), so that no line
    runs past the edge with its end out of sight."""

    def __init__(self, *args: Any, max_lines: int = 1000, **kwargs: Any) -> None:
        super().__init__(*args, max_lines=max_lines, **kwargs)
        self._entries: deque[Text] = deque(maxlen=max_lines)
        self._wrapped_width = 0
        self._stale = False  # a line written while hidden, at a width other than the shown one

    def log_event(self, text: str | Text, style: str = "") -> None:
        line = Text(time.strftime("%H:%M:%S "), AXIS_STYLE)
        line.append(text if isinstance(text, Text) else Text(text, style))
        self._entries.append(line)
        if not self.display or self.scrollable_content_region.width != self._wrapped_width:
            self._stale = True
        self.write(line)

    def on_resize(self, event: Resize) -> None:  # RichLog's own runs too (after this one)
        self._rewrap()

    def on_show(self) -> None:  # shown again at the size it had: lines written meanwhile
        self._rewrap()

    def _rewrap(self) -> None:
        width = self.scrollable_content_region.width
        if width and (width != self._wrapped_width or self._stale):
            if (self._wrapped_width or self._stale) and self._entries:
                self.clear()
                for line in self._entries:
                    self.write(line)
            self._wrapped_width = width
            self._stale = False
