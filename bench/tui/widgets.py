"""The widgets of the bench screen: identity and state, live numbers, link health, the trace,
the test form, the last test's metrics and the event log."""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from rich.segment import Segment
from rich.style import Style
from rich.table import Table
from rich.text import Text
from textual.app import ComposeResult
from textual.containers import Horizontal
from textual.strip import Strip
from textual.widget import Widget
from textual.widgets import (
    Button,
    Input,
    Label,
    ProgressBar,
    RadioButton,
    RadioSet,
    RichLog,
    Static,
)

import protocol as p
from bench.analysis import SineResponse, StepMetrics
from bench.results import SquareResult, TestResult
from bench.tui.live import LiveSample
from bench.tui.messages import StartRequested
from bench.tui.operations import CONTROLLERS, WAVEFORMS, field_problem

REF_STYLE = "bold yellow"
FIN_STYLE = "bold cyan"
AXIS_STYLE = "grey42"
NO_VALUE = "\N{EN DASH}"  # an undefined metric
FORM_FIELDS = ("amplitude", "freq", "cycles", "hold")
STATE_CLASSES = {
    p.ObcState.DISARMED: "state-disarmed",
    p.ObcState.ARMED: "state-armed",
    p.ObcState.ESTOP: "state-estop",
    p.ObcState.FAULT: "state-fault",
}


def _fmt(value: Any, spec: str, unit: str = "") -> str:
    """``value`` formatted, or an en dash when it is undefined (None or nan)."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return NO_VALUE
    return f"{value:{spec}}{unit}"


class StateBadge(Static):
    """The OBC state in large, coloured letters (or that there is no link)."""

    _text = ""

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
        for name in (*STATE_CLASSES.values(), "state-offline"):
            self.set_class(name == css, name)


def _rows(rows: Sequence[tuple[str, str | Text]], label_width: int) -> Text:
    """Label/value lines as one Text (cheaper to redraw at 20 Hz than a Rich Table)."""
    text = Text(no_wrap=True, overflow="ellipsis")
    for number, (label, value) in enumerate(rows):
        if number:
            text.append("\n")
        text.append(f"{label:<{label_width}} ", AXIS_STYLE)
        text.append(value)
    return text


class LivePanel(Static):
    """The latest sample: reference, fin angle (pot and encoder side), load, output, current."""

    def show(self, sample: LiveSample | None, *, compact: bool) -> None:
        if sample is None:
            self.update("waiting for telemetry…", layout=False)
            return
        flags = ", ".join(sample.flag_names) or NO_VALUE
        if compact:
            text = Text(no_wrap=True, overflow="ellipsis")
            text.append(f"ref {sample.ref_deg:+7.2f}", REF_STYLE)
            text.append("  ")
            text.append(f"fin {sample.pot_deg:+7.2f}", FIN_STYLE)
            text.append(f"  enc {sample.encoder_fin_deg:+7.2f} deg\n")
            text.append(
                f"load {sample.load_nm:+6.2f} N m  u {sample.u_v:+5.2f} V  "
                f"I {sample.current_a:+5.2f} A\n"
            )
            text.append(f"t {sample.t_s:9.2f} s  flags {flags}")
            self.update(text, layout=False)
            return
        rows: list[tuple[str, str | Text]] = [
            ("OBC time", f"{sample.t_s:10.3f} s"),
            ("reference", Text(f"{sample.ref_deg:+10.3f} deg", REF_STYLE)),
            ("fin (pot)", Text(f"{sample.pot_deg:+10.3f} deg", FIN_STYLE)),
            ("fin (encoder)", f"{sample.encoder_fin_deg:+10.3f} deg"),
            ("error", f"{sample.ref_deg - sample.pot_deg:+10.3f} deg"),
            ("load", f"{sample.load_nm:+10.3f} N m"),
            ("output", f"{sample.u_v:+10.3f} V"),
            ("current", f"{sample.current_a:+10.3f} A"),
            ("flags", Text(flags, "bold" if sample.flags & 0x0F else "")),
        ]
        self.update(_rows(rows, 13), layout=False)


class HealthPanel(Static):
    """Link health from ``Link.health.last`` (published once a second by the reader)."""

    def show(self, health: dict[str, Any], *, disconnects: int, compact: bool) -> None:
        if not health:
            self.update("link statistics after 1 s…", layout=False)
            return
        rx = _fmt(health.get("rx_frames_per_s"), ".0f")
        crc = f"{health.get('rx_crc_failures', 0)}/{health.get('obc_crc_failures', NO_VALUE)}"
        lost = f"{health.get('rx_frames_lost', 0)}/{health.get('obc_frames_lost', NO_VALUE)}"
        p99 = _fmt(health.get("rx_latency_p99_ms"), ".1f", " ms")
        drift = _fmt(health.get("clock_drift_ppm"), "+.0f", " ppm")
        late = health.get("obc_late_setpoints", NO_VALUE)
        stall = _fmt(health.get("host_stall_worst_ms"), ".0f", " ms")
        stall_now = _fmt(health.get("host_stall_max_ms"), ".0f", " ms")
        lead = _fmt(health.get("setpoint_lead_ms"), ".0f", " ms")
        if compact:
            self.update(
                f"rx {rx} frames/s  CRC {crc}\nlost {lost}  late {late}  disc {disconnects}\n"
                f"host stall {stall}  lead {lead}",
                layout=False,
            )
            return
        rows: list[tuple[str, str | Text]] = [
            ("frames/s", f"rx {rx}, tx {_fmt(health.get('tx_frames_per_s'), '.0f')}"),
            ("CRC failures", f"{crc} (rx/OBC)"),
            ("frames lost", f"{lost} (rx/OBC)"),
            ("latency p99", f"{p99} (p50 {_fmt(health.get('rx_latency_p50_ms'), '.1f')})"),
            ("clock drift", drift),
            ("late setpoints", str(late)),
            ("disconnects", str(disconnects)),
            ("host stalls", f"{stall_now} (worst {stall})"),
            ("setpoint lead", lead),
        ]
        self.update(_rows(rows, 14), layout=False)


class ConfigPanel(Static):
    """The OBC's configuration as it last reported it (CONFIG_REPORT)."""

    def show(self, report: p.ConfigReport | None) -> None:
        if report is None:
            self.update("no CONFIG_REPORT yet")
            return
        table = Table.grid(padding=(0, 1))
        table.add_column(style="grey70")
        table.add_column()
        table.add_row("controller", p.ControllerKind(report.controller).name.lower())
        table.add_row(
            "Kp Ki Kd",
            f"{report.kp_v_per_deg:g} {report.ki_v_per_deg_s:g} {report.kd_v_s_per_deg:g}",
        )
        table.add_row("feedback", p.FeedbackSource(report.feedback).name.lower())
        table.add_row("output limit", f"{report.output_limit_v:g} V")
        table.add_row("fin limit", f"+-{report.fin_limit_deg:g} deg")
        table.add_row("watchdog", f"{report.watchdog_ms} ms")
        table.add_row("config hash", f"{report.config_hash:08x}")
        self.update(table)


# ---------------------------------------------------------------------------- trace

# braille dot bits by (row in the cell 0..3, column in the cell 0..1)
_BRAILLE_BITS = np.array([[0x01, 0x08], [0x02, 0x10], [0x04, 0x20], [0x40, 0x80]])
_NICE_LIMITS = (1.0, 2.0, 5.0, 10.0, 12.0, 15.0, 20.0, 30.0, 45.0, 90.0)
AXIS_WIDTH = 7


def nice_limit(peak: float) -> float:
    """The symmetric y-axis half-range shown for a trace whose largest |value| is ``peak``."""
    for limit in _NICE_LIMITS:
        if peak <= limit * 0.98:
            return limit
    return float(np.ceil(peak / 10.0) * 10.0)


def braille_cells(
    t: np.ndarray, y: np.ndarray, t_end: float, window_s: float, ylim: float, rows: int, cols: int
) -> np.ndarray:
    """Braille dot codes (rows x cols cells) of the line through (t, y), drawn as the vertical
    span of each dot column joined to the previous sample (so that edges show)."""
    dot_rows, dot_cols = rows * 4, cols * 2
    visible = t >= t_end - window_s
    if not visible.any():
        return np.zeros((rows, cols), dtype=np.int64)
    first = max(int(np.argmax(visible)) - 1, 0)  # one sample before the window joins the edge
    t, y = t[first:], y[first:]
    col = np.clip(
        ((t - (t_end - window_s)) / window_s * dot_cols).astype(np.int64), 0, dot_cols - 1
    )
    row = np.clip(
        np.rint((ylim - y) / (2 * ylim) * (dot_rows - 1)).astype(np.int64), 0, dot_rows - 1
    )
    prev = np.concatenate((row[:1], row[:-1]))
    low = np.full(dot_cols, dot_rows, dtype=np.int64)
    high = np.full(dot_cols, -1, dtype=np.int64)
    np.minimum.at(low, col, np.minimum(row, prev))
    np.maximum.at(high, col, np.maximum(row, prev))
    index = np.arange(dot_rows)[:, None]
    dots = (index >= low[None, :]) & (index <= high[None, :])
    cells = dots.reshape(rows, 4, cols, 2)
    return np.einsum("rasb,ab->rs", cells.astype(np.int64), _BRAILLE_BITS)


class TracePlot(Widget):
    """Reference and fin angle over the last seconds of OBC time, in braille dots.

    A line-API widget: the rows are built once per data update as segments with a few style
    runs each, which redraws much more cheaply than a Text of the same size.
    """

    def __init__(self, window_s: float, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.window_s = window_s
        self._t = np.empty(0)
        self._series: list[tuple[np.ndarray, Style]] = []
        self._lines: list[Strip] = []
        self._built_for: tuple[int, int] | None = None
        self._axis = Style.parse(AXIS_STYLE)

    def set_data(self, t: np.ndarray, series: Sequence[tuple[np.ndarray, str]]) -> None:
        """``series``: (values, style) pairs drawn in order (the last on top)."""
        self._t = t
        self._series = [(values, Style.parse(style)) for values, style in series]
        self._built_for = None
        self.refresh()

    def render_line(self, y: int) -> Strip:
        width, height = self.content_size
        if self._built_for != (width, height):
            self._lines = self._build(width, height)
            self._built_for = (width, height)
        return self._lines[y] if y < len(self._lines) else Strip.blank(width)

    def _build(self, width: int, height: int) -> list[Strip]:
        cols, rows = width - AXIS_WIDTH, height - 1
        if cols < 4 or rows < 2 or len(self._t) == 0:
            note = "waiting for telemetry…" if len(self._t) == 0 else "(too small)"
            return [Strip([Segment(note[:width], self._axis)])]
        t_end = float(self._t[-1])
        window = self._t >= t_end - self.window_s
        peak = max(float(np.max(np.abs(values[window]))) for values, _style in self._series)
        ylim = nice_limit(peak)
        codes = np.zeros((rows, cols), dtype=np.int64)
        owner = np.full((rows, cols), -1)
        zero_row = round(ylim / (2 * ylim) * (rows * 4 - 1))
        zero = np.zeros((rows, cols), dtype=np.int64)
        zero[zero_row // 4, ::2] = _BRAILLE_BITS[zero_row % 4, 0]
        for number, (values, _style) in enumerate(self._series):
            cells = braille_cells(self._t, values, t_end, self.window_s, ylim, rows, cols)
            codes |= cells
            owner[cells != 0] = number
        # blank and axis cells share the axis style, so a row has few style runs
        codes = np.where(codes != 0, codes, zero)
        styles = [self._axis, *(style for _values, style in self._series)]
        owner += 1
        labels = {0: f"{ylim:+g}", rows // 2: "0", rows - 1: f"{-ylim:+g}"}
        lines = []
        for r in range(rows):
            chars = "".join(chr(0x2800 + c) if c else " " for c in codes[r].tolist())
            segments = [Segment(f"{labels.get(r, ''):>{AXIS_WIDTH - 2}} ┤", self._axis)]
            row_owner = owner[r]
            breaks = np.flatnonzero(np.diff(row_owner)) + 1
            start = 0
            for stop in [*breaks.tolist(), cols]:
                segments.append(Segment(chars[start:stop], styles[row_owner[start]]))
                start = stop
            lines.append(Strip(segments, width))
        left = f"-{self.window_s:g} s"
        right = f"t = {t_end:.1f} s"
        gap = max(cols - len(left) - len(right), 1)
        footer = " " * AXIS_WIDTH + left + " " * gap + right
        lines.append(Strip([Segment(footer[:width], self._axis)]))
        return lines


# ---------------------------------------------------------------------------- test form


class TestForm(Widget):
    """Waveform, controller, amplitude, frequency, cycles (hold for steps), and the buttons."""

    def compose(self) -> ComposeResult:
        with Horizontal(classes="form-row"):
            yield Label("wave", classes="form-label")
            with RadioSet(id="waveform", compact=True):
                for index, kind in enumerate(WAVEFORMS):
                    yield RadioButton(kind, value=index == 0, id=f"wave-{kind}")
            yield Label("ctrl", classes="form-label")
            with RadioSet(id="controller", compact=True):
                for index, name in enumerate(CONTROLLERS):
                    yield RadioButton(name, value=index == 0, id=f"ctrl-{name}")
        with Horizontal(classes="form-row"):
            yield Label("amp deg", classes="form-label")
            # free text, checked as typed: a field never drops or changes what is typed
            yield Input("10", id="amplitude", compact=True)
            yield Label("f Hz", classes="form-label")
            yield Input("1", id="freq", compact=True)
            yield Label("cycles", classes="form-label")
            yield Input("2", id="cycles", compact=True)
            yield Label("hold s", classes="form-label")
            yield Input("1", id="hold", compact=True, disabled=True)
        with Horizontal(classes="form-row"):
            yield Button("Start F5", id="start", variant="success", compact=True)
            yield Button("Stop Esc", id="stop", variant="warning", compact=True)
            yield Button("E-STOP F12", id="estop", variant="error", compact=True)
            yield ProgressBar(total=1.0, show_eta=False, id="progress")
        yield Static("", id="form-message")

    def values(self) -> dict[str, str]:
        """The form's fields as text (checked by ``operations.parse_request``)."""
        out = {name: self.query_one(f"#{name}", Input).value for name in FORM_FIELDS}
        for name, choices in (("waveform", WAVEFORMS), ("controller", CONTROLLERS)):
            index = self.query_one(f"#{name}", RadioSet).pressed_index
            out[name] = choices[index] if 0 <= index < len(choices) else ""
        return out

    def on_radio_set_changed(self, event: RadioSet.Changed) -> None:
        if event.radio_set.id == "waveform":
            step = self.values()["waveform"] == "step"
            self.query_one("#freq", Input).disabled = step
            self.query_one("#cycles", Input).disabled = step
            self.query_one("#hold", Input).disabled = not step

    def on_input_submitted(self, event: Input.Submitted) -> None:
        event.stop()
        self.post_message(StartRequested(self.values()))

    def on_input_changed(self, event: Input.Changed) -> None:
        """Check the field as typed: a wrong value is named at once, a corrected one clears
        its error."""
        name = event.input.id or ""
        problem = field_problem(name, event.value) if name in FORM_FIELDS else None
        event.input.set_class(problem is not None, "error")
        if problem is not None:
            self.show_message(problem, error=True, field=name)
        elif self._message_field == name:
            self.show_message("")

    _message_field = ""

    def show_message(self, text: str | Text, *, error: bool = False, field: str = "") -> None:
        message = self.query_one("#form-message", Static)
        message.update(text, layout=False)  # one line, always
        message.set_class(error, "error")
        self._message_field = field
        if field:
            self.query_one(f"#{field}", Input).add_class("error")

    def set_progress(self, fraction: float | None) -> None:
        """Show the fraction of the waveform streamed (None: no test)."""
        fraction = 0.0 if fraction is None else min(max(fraction, 0.0), 1.0)
        self.query_one("#progress", ProgressBar).update(progress=fraction)


# ---------------------------------------------------------------------------- results


def _metric_row(label: str, edge: Any, when: str | None = None) -> list[str]:
    """A table row of step metrics (an ``analysis.StepMetrics`` or a ``DirectionResult``)."""
    return [
        label,
        when if when is not None else _fmt(getattr(edge, "t_edge_s", None), ".2f"),
        _fmt(edge.rise_time_s, ".3f"),
        _fmt(edge.settling_time_s, ".3f"),
        _fmt(edge.overshoot_pct, ".1f"),
        _fmt(edge.steady_state_error_deg, "+.2f"),
    ]


def _table(*headers: str) -> Table:
    table = Table(*headers, box=None, padding=(0, 1, 0, 0), pad_edge=False, header_style="bold")
    table.columns[0].style = "grey70"
    for column in table.columns[1:]:
        column.justify = "right"
    return table


def metrics_table(entry: TestResult) -> Table:
    """The fin's metrics of one test: per edge (square, step) or at the driving frequency
    (sine)."""
    fin = entry.fin
    if isinstance(fin, SquareResult | StepMetrics) or entry.kind in ("square", "step"):
        table = _table("edge", "t", "rise", "settle", "OS", "sse")
        if isinstance(fin, StepMetrics):
            table.add_row(*_metric_row("step", fin))
            return table
        if not isinstance(fin, SquareResult):
            return table
        arrows = {"rising": "↑", "falling": "↓"}
        edges = [
            (arrows[name], edge)
            for name in ("rising", "falling")
            for edge in getattr(fin, name).edges
        ]
        for arrow, edge in sorted(edges, key=lambda item: item[1].t_edge_s):
            table.add_row(*_metric_row(arrow, edge))
        for name, arrow in arrows.items():
            summary = getattr(fin, name)
            if summary.n_edges:
                row = _metric_row(f"{arrow} mean", summary, f"n={summary.n_edges}")
                table.add_row(*row, style="bold")
        return table
    table = _table("signal", "mag dB", "phase", "THD %", "rate lim")
    for name in ("fin", "motor_side"):
        response = entry.signal(name)
        if not isinstance(response, SineResponse):
            continue
        table.add_row(
            "fin (pot)" if name == "fin" else "motor side",
            _fmt(response.mag_db, "+.2f"),
            _fmt(response.phase_deg, "+.1f"),
            _fmt(response.thd_pct, ".1f"),
            "yes" if response.rate_limited else "no",
        )
    return table


class MetricsPanel(Static):
    """The last test's metrics (fin): per edge for square and step, mag/phase for sine."""

    def show_entry(self, entry: TestResult, results_path: str) -> None:
        failed = [
            f"{item.limit} ({_fmt(item.value, 'g')})" for item in entry.limits if not item.passed
        ]
        head = Text(f"{entry.name} {entry.controller or ''}: ")
        head.append(
            "pass" if entry.passed else "FAIL",
            "bold green" if entry.passed else "bold red",
        )
        if entry.tracking is not None:
            head.append(f"  rms error {_fmt(entry.tracking.rms_error_deg, '.2f', ' deg')}")
        grid = Table.grid()
        grid.add_row(head)
        if entry.error is not None:
            grid.add_row(Text(entry.error, "red"))
            grid.add_row(Text(results_path, AXIS_STYLE, overflow="ellipsis", no_wrap=True))
            self.update(grid)
            return
        if failed:
            grid.add_row(Text("failed: " + "; ".join(failed), "red"))
        grid.add_row(metrics_table(entry))
        if entry.kind in ("square", "step"):
            grid.add_row(Text("t, rise, settle in s; OS (overshoot) %; sse deg", AXIS_STYLE))
        else:
            grid.add_row(Text("phase in deg", AXIS_STYLE))
        grid.add_row(Text(results_path, AXIS_STYLE, overflow="ellipsis", no_wrap=True))
        self.update(grid)


class EventLog(RichLog):
    """Timestamped events: faults, NAKs, link, tests, operator actions."""

    def log_event(self, text: str | Text, style: str = "") -> None:
        line = Text(time.strftime("%H:%M:%S "), AXIS_STYLE)
        line.append(text if isinstance(text, Text) else Text(text, style))
        self.write(line)
