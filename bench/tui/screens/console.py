"""The console: the screen of a live session. Identity, state and recording on top; live
numbers, link health and configuration at the side; the trace (angles, and output / current /
load) with its window, pause and channels; the work in tabs (test, sweep, campaign,
controller, results, log). The app decides, this screen shows."""

from __future__ import annotations

from typing import Any, ClassVar

from rich.text import Text
from textual.app import ComposeResult
from textual.binding import Binding, BindingType
from textual.screen import Screen
from textual.widgets import Footer, RadioSet, Static, TabbedContent, TabPane

import protocol as p
from bench.runner import BenchSession
from bench.tui.live import (
    ANGLE_CHANNELS,
    CHANNELS,
    DRIVE_CHANNELS,
    WINDOWS_S,
    TraceBuffer,
    TraceView,
)
from bench.tui.plotting import BodePoint
from bench.tui.summary import describe_session, summarise_entry
from bench.tui.widgets.choice import Choice, Tick
from bench.tui.widgets.forms import CampaignPanel, ControllerForm, SweepForm, TestForm
from bench.tui.widgets.layout import Box, Column, Row
from bench.tui.widgets.panels import (
    ENC_STYLE,
    FIN_STYLE,
    REF_STYLE,
    ConfigPanel,
    EventLog,
    HealthPanel,
    LivePanel,
    RecordingBadge,
    StateBadge,
)
from bench.tui.widgets.plot import BodePlot, TracePlot
from bench.tui.widgets.results import MetricsPanel, ResultsView

# in polls (20 Hz): idle, the trace moves at half the rate (sensor noise at 10 Hz reads as well
# and costs half), during a run at every poll; the numbers at 5 Hz are readable, and cheaper; the
# recording badge at 2 Hz (its clock shows seconds). Multiples of IDLE_TRACE_EVERY, so that the
# panels change on a poll that moves the trace: one screen update, not two
IDLE_TRACE_EVERY = 2
LIVE_NUMBERS_EVERY = 4
RECORDING_EVERY = 10
WIDE_MIN_COLUMNS, TALL_MIN_ROWS = 110, 30  # below: the compact (80x24) layout
XWIDE_MIN_COLUMNS = 150  # from here the event log stands beside the tabs
CHANNEL_STYLES = {
    "ref": REF_STYLE,
    "pot": FIN_STYLE,
    "enc": ENC_STYLE,
    "u": "bold green",
    "i": "bold red",
    "load": "bold blue",
}
CHANNEL_KEYS = {"ref": "ref", "pot": "pot", "enc": "enc", "u": "u", "i": "I", "load": "load"}
MAX_EVENTS = 1000
BODE_STYLES = {"pid": "bold yellow", "mpid": "bold cyan"}
TABS = {
    "test": "tab-test",
    "sweep": "tab-sweep",
    "campaign": "tab-campaign",
    "controller": "tab-controller",
    "results": "tab-results",
    "log": "tab-log",
}
ZOOMS = ("", "-zoom-plots", "-zoom-panel")


def legend(names: tuple[str, ...], unit: str) -> str:
    parts = [Text(f"━ {CHANNELS[n][0]}", CHANNEL_STYLES[n]) for n in names]
    text = Text(" ").join(parts)
    if unit:
        text.append(f"  ({unit})")
    return text.markup


class ConsoleScreen(Screen[None]):
    """The whole test day on one live session; laid out for 160x48, complete at 80x24."""

    BLANK = True  # no border or content of its own: see bench.tui.widgets.layout

    HORIZONTAL_BREAKPOINTS = [  # noqa: RUF012
        (0, "-narrow"),
        (WIDE_MIN_COLUMNS, "-wide"),
        (XWIDE_MIN_COLUMNS, "-xwide"),
    ]
    VERTICAL_BREAKPOINTS = [(0, "-short"), (TALL_MIN_ROWS, "-tall")]  # noqa: RUF012
    BINDINGS: ClassVar[list[BindingType]] = [
        # arrows move a paused view; a focused field keeps them (they never reach here)
        Binding("left", "pan(0.25)", "Back", show=False),
        Binding("right", "pan(-0.25)", "Forward", show=False),
    ]

    def __init__(self) -> None:
        super().__init__()
        self.ident_bar = Static("afc-bench: opening the OBC link…", id="ident")
        self.state_badge = StateBadge("CONNECTING", id="state", classes="state-offline")
        self.rec_badge = RecordingBadge("", id="rec")
        self.live_panel = LivePanel("waiting for the OBC…", id="live")
        self.health_panel = HealthPanel("", id="health")
        self.config_panel = ConfigPanel("", id="config")
        # each plot in a box that draws its border and legend (the plot redraws its rows only)
        self.trace_plot = TracePlot(id="trace-plot")
        self.drive_plot = TracePlot(id="drive-plot")
        self.trace_box = Box(self.trace_plot, id="trace")
        self.drive_box = Box(self.drive_plot, id="drive")
        self.view_state = Static("", id="view-state")
        self.form = TestForm(id="form")
        self.sweep_form = SweepForm(id="sweep")
        self.campaign_panel = CampaignPanel(id="campaign")
        self.controller_form = ControllerForm(id="ctrl")
        self.controller_config = ConfigPanel("", id="ctrl-config")
        self.metrics_panel = MetricsPanel("no test yet", id="metrics")
        self.results_view = ResultsView(id="results")
        self.log_view = EventLog(id="log", wrap=True, markup=False, max_lines=1000, min_width=20)
        self.log_tab = EventLog(id="log-tab", wrap=True, markup=False, max_lines=1000, min_width=20)
        self.trace_view = TraceView()
        self.zoom = ""
        self.events: list[str] = []  # the event log's lines, as logged
        self._seen_faults = 0
        self._seen_naks = 0
        self._drawn: tuple[Any, ...] = ()
        self._health: dict[str, Any] | None = None
        self._config: p.ConfigReport | None = None

    def compose(self) -> ComposeResult:
        with Column(id="topbar"):
            with Row(id="topline"):
                yield self.ident_bar
                yield self.state_badge
            yield self.rec_badge
        with Row(id="body"):
            with Column(id="side"):
                yield self.live_panel
                yield self.health_panel
                yield self.config_panel
            with Column(id="center"):
                with Column(id="plots"):
                    yield self.trace_box
                    yield self.drive_box
                    with Row(id="viewbar"):
                        with RadioSet(id="window", compact=True):
                            for seconds in WINDOWS_S:
                                yield Choice(
                                    f"{seconds:g} s",
                                    value=seconds == self.trace_view.window_s,
                                    id=f"window-{seconds:g}",
                                )
                        for name in CHANNELS:
                            yield Tick(
                                CHANNEL_KEYS[name],
                                value=name in self.trace_view.channels,
                                id=f"chan-{name}",
                                compact=True,
                            )
                        yield self.view_state
                with Row(id="lower"):
                    with TabbedContent(id="tabs", initial="tab-test"):
                        with TabPane("Test F2", id="tab-test"):
                            with Row(id="test-pane"):
                                yield self.form
                                yield self.metrics_panel
                        with TabPane("Sweep F3", id="tab-sweep"):
                            yield self.sweep_form
                        with TabPane("Campaign F4", id="tab-campaign"):
                            yield self.campaign_panel
                        with TabPane("Controller F6", id="tab-controller"):
                            with Row(id="ctrl-pane"):
                                yield self.controller_form
                                yield self.controller_config
                        with TabPane("Results", id="tab-results"):
                            yield self.results_view
                        with TabPane("Log", id="tab-log"):
                            yield self.log_tab
                    yield self.log_view
        yield Footer(compact=True)

    def on_mount(self) -> None:
        titles = {
            self.live_panel: "live",
            self.health_panel: "link health",
            self.config_panel: "OBC configuration",
            self.controller_config: "OBC configuration (as reported)",
            self.metrics_panel: "last test (fin)",
            self.log_view: "events",
        }
        for widget, title in titles.items():
            widget.border_title = title
        self.trace_box.border_title = legend(ANGLE_CHANNELS, "deg")
        self.drive_box.border_title = legend(DRIVE_CHANNELS, "V, A, N m")
        self._show_view_state()

    # ------------------------------------------------------------------ session and live view

    @property
    def compact(self) -> bool:
        return self.size.width < WIDE_MIN_COLUMNS or self.size.height < TALL_MIN_ROWS

    def show_session(self, session: BenchSession) -> None:
        link = session.link
        assert link is not None and link.ident is not None
        self._seen_faults, self._seen_naks = len(link.faults), len(link.nak_log)
        self.ident_bar.update(describe_session(session, recording=False))
        self.rec_badge.start(session.session_path)
        ident = link.ident
        self.log_event(
            f"connected to {ident.firmware_name} {ident.firmware_version}"
            + (f", recording {session.session_path}" if session.session_path else "")
        )
        whole = True
        if link.config_report is not None:
            self.controller_form.load(link.config_report)
            for form in (self.form, self.sweep_form):  # amplitudes checked as typed against it
                whole = form.set_fin_limit(link.config_report.fin_limit_deg) and whole
        if whole:  # else the form names what breaks the OBC's limit
            self.say("ready: set the test and press Start (F5 or Enter); F1 help, Ctrl+P commands")

    def show_live(
        self, link: Any, trace: TraceBuffer, *, poll: int, running: bool, latched: bool
    ) -> None:
        """Poll number ``poll`` (20 Hz) from the link and the trace buffer: the state at once,
        the trace (if it has new data) and the slower panels at their rates (IDLE_TRACE_EVERY)."""
        compact = self.compact
        self.state_badge.show(link.state, connected=link.connected, latched=latched)
        if not running and poll % IDLE_TRACE_EVERY:
            return
        if self._drawn[:1] != (trace.version,):
            self.draw_trace(trace)
        if poll % LIVE_NUMBERS_EVERY == 0:  # no stale numbers that look live
            self.live_panel.show(trace.latest if link.connected else None, compact=compact)
        if poll % RECORDING_EVERY == 0:
            self.rec_badge.show(
                messages=link.recording_messages, error=link.recording_error, compact=compact
            )
        health = link.health.last
        if health is not self._health:  # a new dict once a second
            self._health = health
            self.health_panel.show(health, disconnects=link.disconnects, compact=compact)
        if link.config_report is not self._config:
            self._config = link.config_report
            self.config_panel.show(link.config_report)
            self.controller_config.show(link.config_report)
        self._log_new_faults_and_naks(link)

    def draw_trace(self, trace: TraceBuffer, *, force: bool = False) -> None:
        """Redraw the plots that are on screen from ``trace`` (paused: only when the view
        itself changed)."""
        view = self.trace_view
        latest = float(trace.t_s[-1]) if len(trace) else 0.0
        t_end = view.t_end(latest)
        key = (
            trace.version if not view.paused else -1,
            t_end,
            view.window_s,
            tuple(sorted(view.channels)),
            self.size,
            self.zoom,
        )
        if key == self._drawn and not force:
            return
        self._drawn = key
        t = trace.t_s
        note = f"paused at {view.paused_at_s:.1f} s" if view.paused else ""
        for box, plot, names in (
            (self.trace_box, self.trace_plot, ANGLE_CHANNELS),
            (self.drive_box, self.drive_plot, DRIVE_CHANNELS),
        ):
            if not box.display or plot.size.height == 0:
                continue
            series = [(trace.column(n), CHANNEL_STYLES[n]) for n in names if n in view.channels]
            plot.set_data(t, series, t_end=t_end, window_s=view.window_s, note=note)

    def _log_new_faults_and_naks(self, link: Any) -> None:
        for fault in link.faults[self._seen_faults :]:
            code = p.enum_name(p.FaultCode, fault.code)
            self.log_event(f"FAULT {code} at tick {fault.tick} (detail {fault.detail})", "bold red")
        self._seen_faults = len(link.faults)
        new_naks = link.nak_log[self._seen_naks :]
        self._seen_naks += len(new_naks)
        counts: dict[tuple[str, str], int] = {}
        for nak in new_naks:  # a refused stream NAKs every setpoint in flight: one line
            key = (p.enum_name(p.MsgType, nak.cmd_type), p.enum_name(p.NakCode, nak.code).lower())
            counts[key] = counts.get(key, 0) + 1
        for (command, code), count in counts.items():
            times = f"{count} x " if count > 1 else ""
            self.log_event(f"{times}NAK {command}: {code}", "yellow")

    # ------------------------------------------------------------------ the view's controls

    def _show_view_state(self) -> None:
        view = self.trace_view
        if view.paused:
            back = f", {view.offset_s:.1f} s back (←/→)" if view.offset_s else " (←/→ pan)"
            text = Text(f"❚❚ PAUSED{back} F7 resumes", "bold reverse")
        else:
            text = Text("▶ live  F7 pause  F8 window  F10 zoom", "grey50")
        self.view_state.update(text, layout=False)

    def toggle_pause(self, trace: TraceBuffer | None) -> bool:
        latest = float(trace.t_s[-1]) if trace is not None and len(trace) else 0.0
        paused = self.trace_view.toggle_pause(latest)
        self._show_view_state()
        if trace is not None:
            self.draw_trace(trace, force=True)
        return paused

    def set_window(self, seconds: float, trace: TraceBuffer | None) -> None:
        self.trace_view.window_s = seconds
        button = self.query_one(f"#window-{seconds:g}", Choice)
        if not button.value:
            button.value = True
        if trace is not None:
            self.draw_trace(trace, force=True)

    def pan(self, fraction: float, trace: TraceBuffer | None) -> None:
        if trace is None or not self.trace_view.paused:
            return
        self.trace_view.pan(fraction, trace.history_s)
        self._show_view_state()
        self.draw_trace(trace, force=True)

    def action_pan(self, fraction: float) -> None:
        trace = getattr(self.app, "trace", None)
        if not self.trace_view.paused:
            self.say("the view is live: F7 pauses it, then ←/→ move it back and forth")
            return
        self.pan(fraction, trace)

    def on_radio_set_changed(self, event: RadioSet.Changed) -> None:
        if event.radio_set.id == "window":
            seconds = WINDOWS_S[event.radio_set.pressed_index]
            self.trace_view.window_s = seconds
            self._redraw()

    def on_checkbox_changed(self, event: Tick.Changed) -> None:
        name = (event.checkbox.id or "").removeprefix("chan-")
        if name in CHANNELS:
            if event.value:
                self.trace_view.channels.add(name)
            else:
                self.trace_view.channels.discard(name)
            self._redraw()

    def _redraw(self) -> None:
        trace = getattr(self.app, "trace", None)
        if trace is not None:
            self.draw_trace(trace, force=True)

    def cycle_zoom(self) -> str:
        """Normal, then the plots over the whole body, then the tabs over it, then normal."""
        self.zoom = ZOOMS[(ZOOMS.index(self.zoom) + 1) % len(ZOOMS)]
        for name in ZOOMS[1:]:
            self.set_class(name == self.zoom, name)
        self.call_after_refresh(self._redraw)
        return {"": "normal layout", "-zoom-plots": "the trace", "-zoom-panel": "the tabs"}[
            self.zoom
        ]

    def show_tab(self, name: str) -> None:
        tabs = self.query_one("#tabs", TabbedContent)
        focused = self.focused
        if focused is not None and tabs in focused.ancestors:
            # the focus leaves the pane first: a field of the pane being hidden would pass it
            # to its neighbour, and the tabs would follow the focus back to that pane
            self.set_focus(None)
        tabs.active = TABS[name]

    @property
    def active_tab(self) -> str:
        active = self.query_one("#tabs", TabbedContent).active
        return next((name for name, tab in TABS.items() if tab == active), "test")

    # ------------------------------------------------------------------ tests

    def show_started(self, request: Any) -> None:
        text = f"running {request.describe()} ({request.duration_s:g} s of OBC time)"
        if request.kind == "sweep":
            self.sweep_form.show_message(text)
            self.sweep_form.set_progress(0.0, "")
            styles = {c: BODE_STYLES.get(c, "bold") for c in request.controllers}
            self.sweep_form.query_one("#bode", BodePlot).reset(request.freqs_hz, styles)
        else:
            self.say(text)
            self.form.set_progress(0.0)
        self.log_event(f"test start: {request.describe()}", "bold")

    def show_progress(self, fraction: float, label: str, detail: str) -> None:
        if self.active_tab == "sweep" or detail.endswith(" Hz"):
            self.sweep_form.set_progress(fraction, f"{label} {detail}".strip())
        else:
            self.form.set_progress(fraction)

    def show_point(self, controller: str, freq_hz: float, responses: dict[str, Any]) -> None:
        fin = responses["fin"]
        point = BodePoint(controller, freq_hz, fin.mag_db, fin.phase_deg, bool(fin.rate_limited))
        self.sweep_form.query_one("#bode", BodePlot).add_point(point)
        limited = ", rate-limited" if point.rate_limited else ""
        self.sweep_form.show_message(
            f"{controller} {freq_hz:g} Hz: {fin.mag_db:+.2f} dB, {fin.phase_deg:+.1f} deg{limited}"
        )

    def show_outcome(self, outcome: Any) -> None:
        sweep = outcome.entry is not None and outcome.entry.kind == "sweep"
        target = self.sweep_form if sweep else self.form
        if outcome.entry is not None and not sweep:
            self.metrics_panel.show_entry(outcome.entry, str(outcome.results_path))
        if outcome.status == "finished" and outcome.entry is not None:
            summary = summarise_entry(outcome.entry)
            target.show_message(
                f"{outcome.name}: {outcome.text}, {outcome.results_path}",
                error=not outcome.entry.passed,
            )
            style = "bold green" if outcome.entry.passed else "bold red"
            self.log_event(f"test end: {outcome.name} {outcome.text}; {summary}", style)
        else:
            target.set_progress(None)
            target.show_message(f"{outcome.name} {outcome.status}: {outcome.text}", error=True)
            self.log_event(f"test {outcome.status}: {outcome.name}: {outcome.text}", "bold red")

    # ------------------------------------------------------------------ messages

    def say(self, text: str, *, error: bool = False, field: str = "") -> None:
        """The one-line message under the test form (``field``: the input to mark wrong)."""
        if self.form.is_mounted:
            self.form.show_message(text, error=error, field=field)

    def log_event(self, text: str, style: str = "") -> None:
        """A timestamped line in the event log (beside the tabs, and in the Log tab); kept in
        ``events`` too (a log that is not on screen renders its lines only once shown)."""
        self.events.append(text)
        del self.events[:-MAX_EVENTS]
        self.log_view.log_event(text, style)
        self.log_tab.log_event(text, style)
