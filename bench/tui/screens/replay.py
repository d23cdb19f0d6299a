"""The replay screen: a recorded session in the same trace as the live view, scrubbed with the
arrow keys, its recorded tests listed, and the analysis run on a chosen span. The live session
(if any) goes on underneath: its safety keys work here too."""

from __future__ import annotations

import math
from pathlib import Path
from typing import ClassVar

from rich.text import Text
from textual import work
from textual.app import ComposeResult
from textual.binding import Binding, BindingType
from textual.containers import Horizontal, Vertical
from textual.screen import Screen
from textual.widgets import Button, DataTable, Footer, Input, Label, RadioSet, Static

from bench.errors import BenchError
from bench.tui.live import ANGLE_CHANNELS, CHANNELS, DRIVE_CHANNELS, TraceView
from bench.tui.messages import ReplayAnalysed, ReplayLoaded
from bench.tui.replay import ANALYSES, ReplayData, analyse_span, load_replay
from bench.tui.screens.console import CHANNEL_STYLES, legend
from bench.tui.widgets.field import Field
from bench.tui.widgets.forms import radio_set
from bench.tui.widgets.layout import Box
from bench.tui.widgets.plot import TracePlot
from bench.tui.widgets.results import MetricsPanel

SCRUB_WIDTH = 60


class ReplayScreen(Screen[None]):
    """Open a session file, scrub through it, analyse a span."""

    HORIZONTAL_BREAKPOINTS = [(0, "-narrow"), (110, "-wide")]  # noqa: RUF012
    BINDINGS: ClassVar[list[BindingType]] = [
        # a focused field keeps the arrows; elsewhere they scrub
        Binding("left", "scrub(-0.1)", "◀", show=False),
        Binding("right", "scrub(0.1)", "▶", show=False),
        Binding("pageup", "scrub(-1)", "◀◀", show=False),
        Binding("pagedown", "scrub(1)", "▶▶", show=False),
        Binding("home", "scrub_to(0)", "start", show=False),
        Binding("end", "scrub_to(1)", "end", show=False),
        Binding("ctrl+o", "close", "Back", key_display="^o", priority=True),
    ]

    def __init__(self, path: str = "") -> None:
        super().__init__()
        self.initial_path = path
        self.data: ReplayData | None = None
        self.view = TraceView(window_s=10.0)
        self.view.paused_at_s = 0.0  # a replay is always a positioned view

    def compose(self) -> ComposeResult:
        with Horizontal(classes="form-row", id="replay-top"):
            yield Label("session", classes="form-label")
            yield Field(self.initial_path, id="replay-path", compact=True)
            yield Button("Open", id="replay-open", compact=True)
            yield Button("Back ^o", id="replay-back", compact=True)
        yield Static("", id="replay-info", classes="message")
        # each plot in a box that draws its border and legend (the plot draws only its rows)
        yield Box(TracePlot(id="replay-trace-plot"), id="replay-trace")
        yield Box(TracePlot(id="replay-drive-plot"), id="replay-drive")
        yield Static("", id="replay-scrub")
        with Horizontal(id="replay-lower"):
            yield DataTable(id="replay-runs", cursor_type="row", zebra_stripes=True)
            with Vertical(id="replay-analysis"):
                with Horizontal(classes="form-row"):
                    yield Label("from s", classes="form-label")
                    yield Field("", id="span-from", compact=True)
                    yield Label("to s", classes="form-label")
                    yield Field("", id="span-to", compact=True)
                    yield Label("f Hz", classes="form-label")
                    yield Field("1", id="span-freq", compact=True)
                yield radio_set("span-kind", ANALYSES)
                with Horizontal(classes="form-row"):  # on a row of its own: in sight at 80x24
                    yield Button("Analyse", id="analyse", variant="primary", compact=True)
                    yield Static("", id="span-message", classes="message")
                yield MetricsPanel("choose a recorded test or a span", id="replay-metrics")
        yield Footer()

    def on_mount(self) -> None:
        self.query_one("#replay-trace").border_title = legend(ANGLE_CHANNELS, "deg")
        self.query_one("#replay-drive").border_title = legend(DRIVE_CHANNELS, "V, A, N m")
        runs = self.query_one("#replay-runs", DataTable)
        runs.add_columns("test", "kind", "from s", "to s")
        runs.border_title = "recorded tests (Enter: analyse)"
        self.query_one("#replay-metrics").border_title = "analysis of the span (fin)"
        if self.initial_path:
            self.open(self.initial_path)
        else:
            self.query_one("#replay-path", Input).focus()

    # ------------------------------------------------------------------ loading

    def open(self, path: str) -> None:
        self._say(f"reading {path}…")
        self._load(path)

    @work(thread=True, exclusive=True, group="replay-load", exit_on_error=False)
    def _load(self, path: str) -> None:
        try:
            data = load_replay(path, recording_now=self._recording_now(path))
        except (BenchError, ValueError, OSError) as error:
            self.post_message(ReplayLoaded(path, error=str(error)))
        else:
            self.post_message(ReplayLoaded(path, data))

    def _recording_now(self, path: str) -> bool:
        """Whether ``path`` is the session file this bench is recording (still open)."""
        session = getattr(self.app, "session", None)
        recording = getattr(session, "session_path", None)
        try:
            return recording is not None and Path(path).resolve() == Path(recording).resolve()
        except OSError:
            return False

    def on_replay_loaded(self, message: ReplayLoaded) -> None:
        if message.error:
            self._say(f"cannot replay {message.path}: {message.error}", error=True)
            return
        data = message.data
        assert isinstance(data, ReplayData)
        self.data = data
        self._say(data.describe())
        runs = self.query_one("#replay-runs", DataTable)
        runs.clear()
        for number, run in enumerate(data.runs):
            runs.add_row(
                run.name, run.kind, f"{run.t_start_s:.2f}", f"{run.t_end_s:.2f}", key=str(number)
            )
        self.view.paused_at_s = min(data.t_first_s + self.view.window_s, data.t_last_s)
        if data.runs:
            self.choose_run(0)
        self.draw()

    # ------------------------------------------------------------------ the view

    def draw(self) -> None:
        data = self.data
        if data is None or not len(data.telemetry):
            return
        tel = data.telemetry
        t_end = self.view.t_end(data.t_last_s)
        for plot_id, names in (
            ("#replay-trace-plot", ANGLE_CHANNELS),
            ("#replay-drive-plot", DRIVE_CHANNELS),
        ):
            plot = self.query_one(plot_id, TracePlot)
            series = [(getattr(tel, CHANNELS[n][2]), CHANNEL_STYLES[n]) for n in names]
            plot.set_data(tel.t_s, series, t_end=t_end, window_s=self.view.window_s)
        span = max(data.t_last_s - data.t_first_s, 1e-9)
        where = (t_end - data.t_first_s) / span
        position = min(max(round(where * (SCRUB_WIDTH - 1)), 0), SCRUB_WIDTH - 1)
        bar = "─" * position + "●" + "─" * (SCRUB_WIDTH - 1 - position)
        text = Text(f"{data.t_first_s:.1f} s ├{bar}┤ {data.t_last_s:.1f} s   ")
        text.append(f"view ends at {t_end:.2f} s, window {self.view.window_s:g} s", "bold")
        text.append("   ←/→ PgUp/PgDn Home/End scrub, F8 window", "grey50")
        self.query_one("#replay-scrub", Static).update(text)

    def action_scrub(self, windows: float) -> None:
        data = self.data
        if data is None or self.view.paused_at_s is None:
            return
        t_end = self.view.paused_at_s + windows * self.view.window_s
        self.view.paused_at_s = min(max(t_end, data.t_first_s), data.t_last_s)
        self.draw()

    def action_scrub_to(self, fraction: float) -> None:
        data = self.data
        if data is None:
            return
        first = min(data.t_first_s + self.view.window_s, data.t_last_s)
        self.view.paused_at_s = first if fraction == 0 else data.t_last_s
        self.draw()

    def next_window(self) -> float:
        seconds = self.view.next_window()
        self.draw()
        return seconds

    def action_close(self) -> None:
        self.app.pop_screen()

    # ------------------------------------------------------------------ span and analysis

    def choose_run(self, index: int) -> None:
        data = self.data
        if data is None or not 0 <= index < len(data.runs):
            return
        run = data.runs[index]
        self.query_one("#span-from", Input).value = f"{run.t_start_s:.3f}"
        self.query_one("#span-to", Input).value = f"{run.t_end_s:.3f}"
        if "freq_hz" in run.params:
            self.query_one("#span-freq", Input).value = f"{run.params['freq_hz']:g}"
        button = self.query_one(f"#span-kind-{run.analysis}")
        button.value = True  # type: ignore[attr-defined]
        self.view.window_s = max(min(run.t_end_s - run.t_start_s, 60.0), 2.0)
        self.view.paused_at_s = run.t_end_s
        self.draw()

    def on_data_table_row_selected(self, event: DataTable.RowSelected) -> None:
        if event.data_table.id == "replay-runs" and event.row_key.value is not None:
            self.choose_run(int(event.row_key.value))
            self.analyse()

    def on_data_table_row_highlighted(self, event: DataTable.RowHighlighted) -> None:
        if event.data_table.id == "replay-runs" and event.row_key.value is not None:
            self.choose_run(int(event.row_key.value))

    def on_button_pressed(self, event: Button.Pressed) -> None:
        if event.button.id == "replay-open":
            self.open(self.query_one("#replay-path", Input).value.strip())
        elif event.button.id == "replay-back":
            self.action_close()
        elif event.button.id == "analyse":
            self.analyse()

    def on_input_submitted(self, event: Input.Submitted) -> None:
        event.stop()
        if event.input.id == "replay-path":
            self.open(event.value.strip())
        else:
            self.analyse()

    def analyse(self) -> None:
        data = self.data
        if data is None:
            self._say("open a session first", error=True, where="#span-message")
            return
        values = {}
        for name in ("span-from", "span-to", "span-freq"):
            text = self.query_one(f"#{name}", Input).value.strip()
            try:
                values[name] = float(text)
            except ValueError:
                label = {"span-from": "from", "span-to": "to", "span-freq": "frequency"}[name]
                self._say(f"{label}: {text!r} is not a number", error=True, where="#span-message")
                return
        kind_index = self.query_one("#span-kind", RadioSet).pressed_index
        kind = ANALYSES[kind_index] if 0 <= kind_index < len(ANALYSES) else "square"
        freq = values["span-freq"] if math.isfinite(values["span-freq"]) else None
        self._say(f"analysing {kind} on {values['span-from']:g} to {values['span-to']:g} s…",
                  where="#span-message")  # fmt: skip
        self._analyse(data, values["span-from"], values["span-to"], kind, freq)

    @work(thread=True, exclusive=True, group="replay-analysis", exit_on_error=False)
    def _analyse(
        self, data: ReplayData, t0: float, t1: float, kind: str, freq: float | None
    ) -> None:
        try:
            entry = analyse_span(data, t0, t1, kind, freq)
        except (ValueError, ArithmeticError) as error:
            self.post_message(ReplayAnalysed([], error=str(error)))
        else:
            self.post_message(ReplayAnalysed([entry.name], entry=entry))

    def on_replay_analysed(self, message: ReplayAnalysed) -> None:
        if message.error:
            self._say(f"not analysed: {message.error}", error=True, where="#span-message")
            return
        self._say(f"{message.lines[0]}: {message.entry.kind} analysis", where="#span-message")
        self.query_one("#replay-metrics", MetricsPanel).show_entry(
            message.entry, str(self.data.path if self.data else "")
        )

    def _say(self, text: str, *, error: bool = False, where: str = "#replay-info") -> None:
        widget = self.query_one(where, Static)
        widget.update(text)
        widget.set_class(error, "error")
