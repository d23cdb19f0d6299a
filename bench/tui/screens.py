"""The bench screen: the layout, and everything that turns the session's state into what the
operator sees (the app decides, this shows)."""

from __future__ import annotations

from typing import Any

from rich.text import Text
from textual.app import ComposeResult
from textual.containers import Horizontal, Vertical
from textual.screen import Screen
from textual.widgets import Footer, Static

import protocol as p
from bench.runner import BenchSession
from bench.tui.live import TRACE_WINDOW_S, TraceBuffer
from bench.tui.operations import TestOutcome, TestRequest
from bench.tui.summary import describe_session, summarise_entry
from bench.tui.widgets import (
    FIN_STYLE,
    REF_STYLE,
    ConfigPanel,
    EventLog,
    HealthPanel,
    LivePanel,
    MetricsPanel,
    StateBadge,
    TestForm,
    TracePlot,
)

LIVE_NUMBERS_EVERY = 2  # refreshes: the numbers at 10 Hz are readable, and cheaper
WIDE_MIN_COLUMNS, TALL_MIN_ROWS = 110, 30  # below: the compact (80x24) layout


class BenchScreen(Screen[None]):
    """Identity and state, live numbers, link health, configuration, the trace, the test form,
    the last test's metrics and the event log; laid out for 120x35, usable at 80x24."""

    HORIZONTAL_BREAKPOINTS = [(0, "-narrow"), (WIDE_MIN_COLUMNS, "-wide")]  # noqa: RUF012
    VERTICAL_BREAKPOINTS = [(0, "-short"), (TALL_MIN_ROWS, "-tall")]  # noqa: RUF012

    def __init__(self) -> None:
        super().__init__()
        self.ident_bar = Static("afc-bench: opening the OBC link…", id="ident")
        self.state_badge = StateBadge("CONNECTING", id="state", classes="state-offline")
        self.live_panel = LivePanel("waiting for the OBC…", id="live")
        self.health_panel = HealthPanel("", id="health")
        self.config_panel = ConfigPanel("", id="config")
        self.trace_plot = TracePlot(TRACE_WINDOW_S, id="trace")
        self.form = TestForm(id="form")
        self.metrics_panel = MetricsPanel("no test yet", id="metrics")
        self.log_view = EventLog(id="log", wrap=True, markup=False, max_lines=1000, min_width=20)
        self._refreshes = 0
        self._seen_faults = 0
        self._seen_naks = 0
        self._health: dict[str, Any] | None = None
        self._config: p.ConfigReport | None = None

    def compose(self) -> ComposeResult:
        with Horizontal(id="topbar"):
            yield self.ident_bar
            yield self.state_badge
        with Horizontal(id="body"):
            with Vertical(id="side"):
                yield self.live_panel
                yield self.health_panel
                yield self.config_panel
            with Vertical(id="center"):
                yield self.trace_plot
                yield self.form
                with Horizontal(id="results"):
                    yield self.metrics_panel
                    yield self.log_view
        yield Footer()

    def on_mount(self) -> None:
        titles = {
            self.live_panel: "live",
            self.health_panel: "link health",
            self.config_panel: "OBC configuration",
            self.form: "test",
            self.metrics_panel: "last test (fin)",
            self.log_view: "events",
        }
        for widget, title in titles.items():
            widget.border_title = title
        legend = Text.assemble(("━ reference", REF_STYLE), "  ", ("━ fin (pot)", FIN_STYLE), " deg")
        self.trace_plot.border_title = legend.markup

    # ------------------------------------------------------------------ session and live view

    def show_session(self, session: BenchSession) -> None:
        link = session.link
        assert link is not None and link.ident is not None
        self._seen_faults, self._seen_naks = len(link.faults), len(link.nak_log)
        self.ident_bar.update(describe_session(session))
        ident = link.ident
        self.log_event(
            f"connected to {ident.firmware_name} {ident.firmware_version}"
            + (f", recording {session.session_path}" if session.session_path else "")
        )
        self.say("ready: set the test and press Start (F5 or Enter)")

    def show_live(self, link: Any, trace: TraceBuffer, *, new_frames: bool, latched: bool) -> None:
        """One refresh (at the poll rate) from the link and the trace buffer."""
        compact = self.size.width < WIDE_MIN_COLUMNS or self.size.height < TALL_MIN_ROWS
        self._refreshes += 1
        if new_frames:
            self.trace_plot.set_data(
                trace.t_s, [(trace.ref_deg, REF_STYLE), (trace.pot_deg, FIN_STYLE)]
            )
        if self._refreshes % LIVE_NUMBERS_EVERY == 0:
            self.live_panel.show(trace.latest, compact=compact)
        self.state_badge.show(link.state, connected=link.connected, latched=latched)
        health = link.health.last
        if health is not self._health:  # a new dict once a second
            self._health = health
            self.health_panel.show(health, disconnects=link.disconnects, compact=compact)
        if link.config_report is not self._config:
            self._config = link.config_report
            self.config_panel.show(link.config_report)
        self._log_new_faults_and_naks(link)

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

    # ------------------------------------------------------------------ tests

    def show_started(self, request: TestRequest) -> None:
        self.say(f"running {request.describe()} ({request.duration_s:g} s)")
        self.form.set_progress(0.0)
        self.log_event(f"test start: {request.describe()}", "bold")

    def show_outcome(self, outcome: TestOutcome) -> None:
        if outcome.entry is not None:
            self.metrics_panel.show_entry(outcome.entry, str(outcome.results_path))
        if outcome.status == "finished" and outcome.entry is not None:
            self.say(f"{outcome.name}: {outcome.text}, {outcome.results_path}")
            style = "bold green" if outcome.entry.passed else "bold red"
            summary = summarise_entry(outcome.entry)
            self.log_event(f"test end: {outcome.name} {outcome.text}; {summary}", style)
        else:
            self.form.set_progress(None)
            self.say(f"{outcome.name} {outcome.status}: {outcome.text}", error=True)
            self.log_event(f"test {outcome.status}: {outcome.name}: {outcome.text}", "bold red")

    # ------------------------------------------------------------------ messages

    def say(self, text: str, *, error: bool = False, field: str = "") -> None:
        """The one-line message under the form (``field``: the input to mark as wrong)."""
        self.form.show_message(text, error=error, field=field)

    def log_event(self, text: str, style: str = "") -> None:
        """A timestamped line in the event log."""
        self.log_view.log_event(text, style)
