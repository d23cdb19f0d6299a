"""The work the operator starts from the console (a test, a sweep, a campaign, a
configuration, a note, a campaign file read) in thread workers that only post messages, and
what those messages change on screen. Mixed into the app (``bench.tui.app.BenchApp``), which
owns the session, the safety keys and the run state this reads."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from rich.text import Text
from textual import on, work
from textual.widgets import Button, DataTable

import protocol as p
from bench.campaign import Campaign, campaign_duration_s, load_campaign
from bench.errors import BenchError, CommandRefusedError, FormError
from bench.results import TestResult
from bench.runner import BenchSession
from bench.streaming import StopRequest
from bench.tui.messages import (
    ApplyRequested,
    CampaignDone,
    CampaignEntries,
    CampaignLoaded,
    ConfigApplied,
    LoadCampaignRequested,
    NoteAdded,
    NoteRecorded,
    ResultsTables,
    RunDone,
    RunProgress,
    RunStarted,
    StartRequested,
    SweepPoint,
)
from bench.tui.operations import (
    CampaignOutcome,
    SweepRequest,
    TestBook,
    TestOutcome,
    TestRequest,
    nak_field,
    nak_text,
    parse_controller,
    parse_request,
    parse_sweep,
    run_campaign_file,
    run_request,
    run_sweep_request,
)
from bench.tui.summary import results_tables
from bench.tui.widgets.plot import BodePlot
from bench.tui.widgets.progress import ProgressLine

if TYPE_CHECKING:
    from bench.engine.client import RemoteLink
    from bench.tui.screens.console import ConsoleScreen

BODE_STYLES = {"pid": "bold yellow", "mpid": "bold cyan"}


@dataclass(frozen=True)
class CampaignRequest:
    """A campaign file to run (read and checked)."""

    campaign: Campaign

    kind = "campaign"

    @property
    def duration_s(self) -> float:
        return campaign_duration_s(self.campaign)

    def describe(self) -> str:
        return f"campaign {self.campaign.name} ({len(self.campaign.tests)} tests)"


class RunsMixin:
    """Tests, sweeps, campaigns and configuration (see the module)."""

    if TYPE_CHECKING:  # what the app provides
        session: BenchSession | None
        book: TestBook
        running: Any
        view: ConsoleScreen
        _stop: StopRequest
        _shutting_down: bool
        campaign: Campaign | None

        @property
        def link(self) -> RemoteLink | None: ...
        @property
        def estop_latched(self) -> bool: ...
        def post_message(self, message: Any) -> bool: ...
        def refresh_bindings(self) -> None: ...

    # ------------------------------------------------------------------ starting

    def start_refusal(self) -> str:
        """Why nothing may start now ("" if it may)."""
        link = self.link
        if self._shutting_down:
            return "closing the session"
        if link is None:
            return "no OBC link: connect first"
        if self.running is not None:
            return f"{self.running.describe()} is running: Stop it first (Esc)"
        if self.estop_latched or link.state == p.ObcState.ESTOP:
            return "E-STOP is latched: press F9 to reset (DISARM) before a new test"
        if not link.connected:
            return "the link is down"
        return ""

    def on_start_requested(self, message: StartRequested) -> None:
        view = self.view
        what = message.what
        target: Any = {
            "sweep": view.sweep_form,
            "campaign": view.campaign_panel,
        }.get(what, view.form)
        refusal = self.start_refusal()
        if refusal:
            target.show_message(f"not started: {refusal}", error=True)
            return
        link = self.link
        assert link is not None
        report = link.config_report
        fin_limit = report.fin_limit_deg if report else p.FIN_LIMIT_DEG
        request: Any
        try:
            if what == "sweep":
                request = parse_sweep(message.values, fin_limit)
            elif what == "campaign":
                if self.campaign is None:
                    raise FormError("campaign-path", "load a campaign file first (Load, or Enter)")
                request = CampaignRequest(self.campaign)
            else:
                request = parse_request(message.values, fin_limit_deg=fin_limit)
        except FormError as error:
            target.show_message(f"refused, nothing sent: {error}", error=True, field=error.field)
            view.log_event(f"input refused: {error}", "yellow")
            return
        self.running = request
        self._stop.clear()
        self.refresh_bindings()
        if what == "sweep":
            self._run_sweep(request)
        elif what == "campaign":
            self._run_campaign(request)
        else:
            self._run_test(request)

    def _progress(self, label: str, fraction: float, detail: str) -> None:
        self.post_message(RunProgress(fraction, label, detail))

    # ------------------------------------------------------------------ workers

    @work(thread=True, exclusive=True, group="test", exit_on_error=False)
    def _run_test(self, request: TestRequest) -> None:
        session = self.session
        assert session is not None
        self.post_message(RunStarted(request))
        try:
            outcome = run_request(
                session, self.book, request, self._stop, lambda f: self._progress("", f, "")
            )
        except Exception as error:  # a bug here must still reach the operator
            outcome = TestOutcome("failed", request.kind, f"unexpected error: {error!r}")
        self.post_message(RunDone(outcome))

    @work(thread=True, exclusive=True, group="test", exit_on_error=False)
    def _run_sweep(self, request: SweepRequest) -> None:
        session = self.session
        assert session is not None
        self.post_message(RunStarted(request))

        def point(controller: str, freq_hz: float, responses: dict[str, Any]) -> None:
            self.post_message(SweepPoint(controller, freq_hz, dict(responses)))

        # one bar for the whole sweep: each controller's run is its share (a bar restarting
        # at the second controller read as the sweep starting over)
        labels: list[str] = []

        def progress(label: str, fraction: float, detail: str) -> None:
            if label not in labels:
                labels.append(label)
            share = len(request.controllers)
            self._progress(label, (min(labels.index(label), share - 1) + fraction) / share, detail)

        try:
            outcome = run_sweep_request(session, self.book, request, self._stop, progress, point)
        except Exception as error:
            outcome = TestOutcome("failed", "sweep", f"unexpected error: {error!r}")
        self.post_message(RunDone(outcome))

    @work(thread=True, exclusive=True, group="test", exit_on_error=False)
    def _run_campaign(self, request: CampaignRequest) -> None:
        session = self.session
        assert session is not None
        self.post_message(RunStarted(request))

        def entries_so_far(entries: list[TestResult]) -> None:
            self.post_message(CampaignEntries(list(entries)))

        def point(controller: str, freq_hz: float, responses: dict[str, Any]) -> None:
            self.post_message(SweepPoint(controller, freq_hz, dict(responses)))

        try:
            outcome = run_campaign_file(
                session,
                self.book,
                request.campaign,
                self._stop,
                self._progress,
                entries_so_far,
                point,
            )
        except Exception as error:
            outcome = CampaignOutcome("failed", [], None, f"unexpected error: {error!r}")
        self.post_message(CampaignDone(outcome))

    @work(thread=True, group="tables", exit_on_error=False)
    def _build_tables(self, entries: list[TestResult]) -> None:
        self.post_message(ResultsTables(results_tables(entries)))

    # ------------------------------------------------------------------ what the runs show

    def on_run_started(self, message: RunStarted) -> None:
        request = message.request
        if isinstance(request, CampaignRequest):
            self.view.campaign_panel.show_message(
                f"running {request.describe()}: {request.duration_s:.0f} s of OBC time; "
                "Esc stops it safely"
            )
            self._show_campaign(request.campaign, [])
            self.view.log_event(f"campaign start: {request.describe()}", "bold")
            return
        self.view.show_started(request)

    def on_run_progress(self, message: RunProgress) -> None:
        if isinstance(self.running, CampaignRequest):
            panel = self.view.campaign_panel
            panel.query_one("#campaign-progress", ProgressLine).set(message.fraction)
            panel.query_one("#campaign-now").update(  # type: ignore[attr-defined]
                f"{message.label} {message.detail}".strip(), layout=False
            )
            return
        self.view.show_progress(message.fraction, message.label, message.detail)

    def on_sweep_point(self, message: SweepPoint) -> None:
        bode = self.view.sweep_form.query_one("#bode", BodePlot)
        if isinstance(self.running, CampaignRequest) and not bode.points:
            freqs: list[float] = next(
                (s.sweep["freqs_hz"] for s in self.running.campaign.tests if s.kind == "sweep"),
                [],
            )
            bode.reset(freqs, BODE_STYLES)
        self.view.show_point(message.controller, message.freq_hz, message.responses)

    def on_run_done(self, message: RunDone) -> None:
        self.running = None
        self.view.show_outcome(message.outcome)
        self.refresh_bindings()
        self._build_tables(list(self.book.entries))

    def on_campaign_entries(self, message: CampaignEntries) -> None:
        if isinstance(self.running, CampaignRequest):
            self._show_campaign(self.running.campaign, message.entries)

    def on_campaign_done(self, message: CampaignDone) -> None:
        request, self.running = self.running, None
        outcome = message.outcome
        if isinstance(request, CampaignRequest):
            self._show_campaign(request.campaign, outcome.entries, final=True)
        panel = self.view.campaign_panel
        verdict = "pass" if outcome.passed else "FAIL"
        if outcome.text not in ("pass", "FAIL"):
            text = logged = f"campaign {outcome.status}: {outcome.text}"
        else:  # the panel's two lines say why it failed; the log says where the results are
            why = "" if outcome.passed else outcome.why_failed()
            text = f"campaign {outcome.status}: {verdict}{': ' + why if why else ''}"
            logged = f"{text}; {outcome.results_path}"
        panel.show_message(text, error=not outcome.passed)
        style = "bold green" if outcome.passed else "bold red"
        self.view.log_event(logged, style)
        self.refresh_bindings()
        self._build_tables(list(self.book.entries))

    def _show_campaign(self, campaign: Campaign, entries: list[TestResult], final: bool = False):
        """The campaign's tests with their status, and every limit check so far."""
        panel = self.view.campaign_panel
        tests = panel.query_one("#campaign-tests", DataTable)
        tests.clear()
        done: dict[str, list[TestResult]] = {}
        for entry in entries:
            done.setdefault(entry.name, []).append(entry)
        running_shown = False
        for spec in campaign.tests:
            runs = spec.repetitions * (1 if spec.kind == "sweep" else len(spec.controllers))
            made = done.get(spec.name, [])
            if len(made) >= runs or (final and made):
                ok = all(e.passed for e in made)
                status = Text("pass" if ok else "FAIL", "bold green" if ok else "bold red")
            elif not running_shown and not final and self.running is not None:
                status, running_shown = Text(f"running {len(made)}/{runs}", "bold"), True
            else:
                status = Text("not run" if final else "to run", "grey50")
            duration = campaign_duration_s(Campaign("", "", campaign.path, (spec,)))
            tests.add_row(
                status,
                spec.name,
                spec.kind,
                "+".join(spec.controllers),
                f"{duration:.0f}",
            )
        limits = panel.query_one("#campaign-limits", DataTable)
        limits.clear()
        for entry in entries:
            if entry.error is not None:
                limits.add_row(
                    Text("FAIL", "bold red"), entry.name, entry.controller or "", entry.error, ""
                )
            for check in entry.limits:
                value = "" if check.value is None else f"{check.value:.4g}"
                result = Text("pass", "bold green") if check.passed else Text("FAIL", "bold red")
                limits.add_row(
                    result,
                    entry.name,
                    check.controller or entry.controller or "",
                    check.limit,
                    value,
                )

    def on_results_tables(self, message: ResultsTables) -> None:
        self.view.results_view.show_tables(message.tables)

    # ------------------------------------------------------------------ campaign files

    def on_load_campaign_requested(self, message: LoadCampaignRequested) -> None:
        self.view.campaign_panel.show_message(f"reading {message.path}…")
        self._load_campaign(message.path)

    @work(thread=True, group="campaign-file", exclusive=True, exit_on_error=False)
    def _load_campaign(self, path: str) -> None:
        try:
            campaign = load_campaign(path)  # type: ignore[arg-type]
        except (BenchError, ValueError, OSError) as error:
            self.post_message(CampaignLoaded(path, error=str(error)))
        else:
            self.post_message(CampaignLoaded(path, campaign))

    def on_campaign_loaded(self, message: CampaignLoaded) -> None:
        panel = self.view.campaign_panel
        if message.error:
            self.campaign = None
            panel.show_message(message.error, error=True, field="campaign-path")
            return
        campaign = message.campaign
        self.campaign = campaign
        panel.query_one("#campaign-path").remove_class("error")
        self._show_campaign(campaign, [])
        panel.show_message(
            f"{campaign.name}: {len(campaign.tests)} tests, "
            f"{campaign_duration_s(campaign):.0f} s of OBC time; F5 runs it, Esc stops it"
        )

    @on(Button.Pressed, "#campaign-start")
    def _campaign_start(self) -> None:
        self.post_message(StartRequested("campaign"))

    @on(Button.Pressed, "#sweep-start")
    def _sweep_start(self) -> None:
        self.post_message(StartRequested("sweep", self.view.sweep_form.values()))

    # ------------------------------------------------------------------ configuration

    def on_apply_requested(self, message: ApplyRequested) -> None:
        form = self.view.controller_form
        link = self.link
        refusal = self.start_refusal()
        if refusal:
            form.show_message(f"not applied: {refusal}", error=True)
            return
        assert link is not None and link.config_report is not None
        try:
            config = parse_controller(message.values, link.config_report.config())
        except FormError as error:
            form.show_message(f"refused, nothing sent: {error}", error=True, field=error.field)
            return
        form.show_message("CONFIG sent…")
        self._apply(config)

    @work(thread=True, group="configure", exclusive=True, exit_on_error=False)
    def _apply(self, config: p.Config) -> None:
        link = self.link
        assert link is not None
        started = time.monotonic()
        try:
            report = link.configure(config)
        except CommandRefusedError as error:
            self.post_message(ConfigApplied(error=nak_text(error), field=nak_field(error)))
        except BenchError as error:
            self.post_message(ConfigApplied(error=str(error)))
        else:
            elapsed_ms = (time.monotonic() - started) * 1e3
            self.post_message(ConfigApplied(report, elapsed_ms=elapsed_ms))

    def on_config_applied(self, message: ConfigApplied) -> None:
        form = self.view.controller_form
        if message.error:
            field = f" ({message.field})" if message.field else ""
            form.show_message(f"{message.error}{field}", error=True, field=message.field)
            self.view.log_event(f"CONFIG refused: {message.error}", "bold red")
            return
        report = message.report
        kind = p.enum_name(p.ControllerKind, report.controller).lower()
        text = (
            f"ACK in {message.elapsed_ms:.0f} ms: {kind} Kp {report.kp_v_per_deg:g} "
            f"Ki {report.ki_v_per_deg_s:g} Kd {report.kd_v_s_per_deg:g}, "
            f"config hash {report.config_hash:08x}"
        )
        form.show_message(text)
        form.load(report)
        self.view.config_panel.show(report)
        self.view.controller_config.show(report)
        self.view.log_event(f"CONFIG {text}", "green")

    @on(Button.Pressed, "#ctrl-reload")
    def _reload_config(self) -> None:
        link = self.link
        if link is not None and link.config_report is not None:
            self.view.controller_form.load(link.config_report)
            self.view.controller_form.show_message("the form holds the OBC's configuration")

    # ------------------------------------------------------------------ notes

    def on_note_added(self, message: NoteAdded) -> None:
        self._record_note(message.text)

    @work(thread=True, group="note", exit_on_error=False)
    def _record_note(self, text: str) -> None:
        session = self.session
        if session is None:
            return
        try:
            session.record_event("note", text)
        except BenchError as error:
            self.post_message(NoteRecorded(text, str(error)))
        else:
            self.post_message(NoteRecorded(text))

    def on_note_recorded(self, message: NoteRecorded) -> None:
        if message.error:
            self.view.log_event(f"note NOT recorded: {message.error}", "bold red")
        else:
            self.view.log_event(f"note: {message.text}", "bold")
