"""The bench's terminal UI: one screen on one bench session (emulator or hardware).

The link, its heartbeats, the setpoint streaming and the recorder run in the link engine, a
process of its own (``bench.engine``): nothing this UI does, draws or waits for can hold them
up. The app composes the widgets, binds the keys, reads the engine's telemetry ring at 20 Hz and
runs tests in a thread worker that only posts messages back. E-STOP is written to the engine at
once from the key handler and shown as sent at once; its ACK is shown when it comes.

Keys are function keys and Ctrl combinations only, so that no field being edited can swallow
them: F12 E-STOP, Esc Stop, F9 Reset (while an e-stop or fault is latched), F5 Start, Ctrl+Q
Quit (Ctrl+C too).
"""

from __future__ import annotations

import threading
import time
from typing import Any, ClassVar

from rich.text import Text
from textual import on, work
from textual.app import App
from textual.binding import Binding, BindingType
from textual.widgets import Button

import protocol as p
from bench.engine.client import RemoteLink
from bench.errors import BenchError, ExitCode
from bench.runner import BenchSession, SessionOptions
from bench.tui.live import TraceBuffer
from bench.tui.messages import (
    CommandDone,
    EStopDone,
    LinkEvent,
    RunDone,
    RunProgress,
    RunStarted,
    SessionClosed,
    SessionFailed,
    SessionOpened,
    StartRequested,
)
from bench.tui.operations import (
    FormError,
    TestBook,
    TestOutcome,
    TestRequest,
    parse_request,
    run_request,
)
from bench.tui.screens import BenchScreen

POLL_PERIOD_S = 0.05
ESTOP_ACK_WAIT_S = 2.0


class BenchApp(App[int]):
    """Live view, test runner and e-stop of one bench session.

    ``source``: options to open (and close, on quit) a session of its own, or an open
    BenchSession the caller closes.
    """

    CSS_PATH = "bench.tcss"
    TITLE = "afc-bench"
    ENABLE_COMMAND_PALETTE = False
    BINDINGS: ClassVar[list[BindingType]] = [
        # priority bindings of keys no Input takes: they work whatever has the focus
        Binding("f12", "estop", "E-STOP", key_display="F12", priority=True),
        Binding("ctrl+x", "estop", "E-STOP", show=False, priority=True),
        Binding("escape", "stop", "Stop", key_display="Esc", priority=True),
        Binding("f9", "reset", "Reset e-stop", key_display="F9", priority=True),
        Binding("f5", "start", "Start", key_display="F5", priority=True),
        Binding("ctrl+q", "quit", "Quit", key_display="^q", priority=True),
        Binding("ctrl+c", "quit", "Quit", show=False, priority=True),
        # the same keys when their action does not apply now (not in the footer): say why
        Binding("escape", "explain('stop')", show=False, priority=True),
        Binding("f9", "explain('reset')", show=False, priority=True),
        Binding("f5", "explain('start')", show=False, priority=True),
    ]

    def __init__(self, source: BenchSession | SessionOptions) -> None:
        super().__init__()
        self.session: BenchSession | None
        if isinstance(source, BenchSession):
            self.options, self.session, self.owns_session = source.options, source, False
        else:
            self.options, self.session, self.owns_session = source, None, True
        self.book = TestBook(self.options.out_dir)
        self.trace: TraceBuffer | None = None
        self.estop_pending = False  # E-STOP sent, not yet seen latched in the engine's status
        self.open_error = ""  # why the session did not open
        self.running: TestRequest | None = None
        self._stop = threading.Event()  # the running test's progress callback stops it
        self._opened = threading.Event()  # the open worker is done (opened or failed)
        self._close_lock = threading.Lock()
        self._shutting_down = False
        self._cursor = 0
        self._bindings_for: tuple[Any, ...] = ()
        self.view = BenchScreen()

    def get_default_screen(self) -> BenchScreen:
        return self.view

    def on_mount(self) -> None:
        self.set_interval(POLL_PERIOD_S, self._poll)
        if self.session is None:
            self._open_session()
        else:
            self._attach_session(self.session)

    @property
    def link(self) -> RemoteLink | None:
        return self.session.link if self.session is not None else None

    @property
    def estop_latched(self) -> bool:
        """E-STOP latched: sent from here, or reported by the engine (until Reset)."""
        link = self.link
        return self.estop_pending or (link is not None and link.estop_latched)

    # ------------------------------------------------------------------ session

    @work(thread=True, group="session", exit_on_error=False)
    def _open_session(self) -> None:
        session = BenchSession(self.options, self._post_link_event)
        try:
            session.__enter__()
        except BenchError as error:
            self.post_message(SessionFailed(f"{error.label}: {error}", int(error.exit_code)))
        except (ValueError, OSError) as error:
            self.post_message(SessionFailed(f"error: {error}", int(ExitCode.USAGE)))
        else:
            self.session = session
            self.post_message(SessionOpened(session))
        finally:
            self._opened.set()

    def _post_link_event(self, kind: str, text: str) -> None:
        self.post_message(LinkEvent(kind, text))

    def on_session_opened(self, message: SessionOpened) -> None:
        self._attach_session(message.session)

    def on_session_failed(self, message: SessionFailed) -> None:
        self.open_error = message.error
        self.exit(message.return_code, message.return_code, Text(message.error, "red"))

    def _attach_session(self, session: BenchSession) -> None:
        self._opened.set()
        link = session.link
        assert link is not None
        if not self.owns_session:
            previous = session.on_event

            def chained(kind: str, text: str) -> None:
                self.post_message(LinkEvent(kind, text))
                if previous is not None:
                    previous(kind, text)

            session.on_event = chained
        self.trace = TraceBuffer(session.scaling)
        self.view.show_session(session)
        self._command("free-run", lambda: link.set_free_run("paced"))  # lockstep: OBC time runs

    def close_session(self) -> str:
        """Close an owned session (idempotent, any thread): a running test is stopped (the fin
        returns to rest), the fin disarmed, the recording completed. Returns an error."""
        with self._close_lock:
            session = self.session
            if session is None:
                return ""
            try:
                if self.owns_session:
                    session.close()
                    return session.close_error
                if session.link is not None and session.link.running:
                    session.link.stop("the terminal UI quit")
            except (BenchError, OSError) as error:
                return f"closing the session: {error}"
            finally:
                self.session = None
            return ""

    @work(thread=True, group="close", exit_on_error=False)
    def _close_worker(self) -> None:
        self._opened.wait(30.0)
        self.post_message(SessionClosed(self.close_session()))

    def on_session_closed(self, message: SessionClosed) -> None:
        self.exit(0, 0, Text(message.error, "red") if message.error else None)

    def on_link_event(self, message: LinkEvent) -> None:
        style = "bold red" if message.kind in ("disconnected", "recording", "restart") else "green"
        if message.kind != "fault":  # faults are logged from link.faults by the poll
            self.view.log_event(f"{message.kind}: {message.text}", style)

    # ------------------------------------------------------------------ live view

    def _poll(self) -> None:
        """20 Hz: the telemetry since the last poll from the engine's ring, then redraw."""
        link, trace = self.link, self.trace
        if link is None or trace is None:
            return
        self._cursor, rows = link.telemetry_since(self._cursor)
        trace.add(rows)
        if self.estop_pending and link.estop_latched:
            self.estop_pending = False  # the engine holds the latch now
        self.view.show_live(link, trace, new_frames=len(rows) > 0, latched=self.estop_latched)
        context = (self.estop_latched, self.running is None, link.state, link.connected)
        if context != self._bindings_for:  # the footer shows the keys that apply now
            self._bindings_for = context
            self.refresh_bindings()

    def check_action(self, action: str, parameters: tuple[object, ...]) -> bool | None:
        link = self.link
        if action == "reset":
            return self.estop_latched or (link is not None and link.state == p.ObcState.FAULT)
        if action == "start":
            return self.running is None and not self.estop_latched
        if action == "stop":
            return self.running is not None or (link is not None and link.state == p.ObcState.ARMED)
        return True

    def action_explain(self, action: str) -> None:
        """A key whose action does not apply now: its handler says why, and sends nothing."""
        handlers = {"start": self.action_start, "stop": self.action_stop}
        handlers.get(action, self.action_reset)()

    # ------------------------------------------------------------------ tests

    def action_start(self) -> None:
        self.post_message(StartRequested(self.view.form.values()))

    @on(Button.Pressed, "#start")
    def _start_pressed(self) -> None:
        self.action_start()

    @on(Button.Pressed, "#stop")
    def _stop_pressed(self) -> None:
        self.action_stop()

    @on(Button.Pressed, "#estop")
    def _estop_pressed(self) -> None:
        self.action_estop()

    def on_start_requested(self, message: StartRequested) -> None:
        link = self.link
        refusal = ""
        if self._shutting_down:
            refusal = "closing the session"
        elif link is None:
            refusal = "no OBC link yet"
        elif self.running is not None:
            refusal = f"a test is running ({self.running.describe()}): Stop it first"
        elif self.estop_latched or link.state == p.ObcState.ESTOP:
            refusal = "E-STOP is latched: press F9 to reset (DISARM) before a new test"
        elif not link.connected:
            refusal = "the link is down"
        if refusal:
            self.view.say(f"not started: {refusal}", error=True)
            return
        assert link is not None
        report = link.config_report
        fin_limit = report.fin_limit_deg if report else p.FIN_LIMIT_DEG
        try:
            request = parse_request(message.values, fin_limit_deg=fin_limit)
        except FormError as error:
            self.view.say(f"refused, nothing sent: {error}", error=True, field=error.field)
            self.view.log_event(f"input refused: {error}", "yellow")
            return
        self.running = request
        self._stop.clear()
        self.refresh_bindings()
        self._run_test(request)

    @work(thread=True, exclusive=True, group="test", exit_on_error=False)
    def _run_test(self, request: TestRequest) -> None:
        session = self.session
        assert session is not None
        self.post_message(RunStarted(request))

        def progress(fraction: float) -> None:
            self.post_message(RunProgress(fraction))

        try:
            outcome = run_request(session, self.book, request, self._stop, progress)
        except Exception as error:  # a bug here must still reach the operator
            outcome = TestOutcome("failed", request.kind, f"unexpected error: {error!r}")
        self.post_message(RunDone(outcome))

    def on_run_started(self, message: RunStarted) -> None:
        self.view.show_started(message.request)

    def on_run_progress(self, message: RunProgress) -> None:
        self.view.form.set_progress(message.fraction)

    def on_run_done(self, message: RunDone) -> None:
        self.running = None
        self.view.show_outcome(message.outcome)
        self.refresh_bindings()

    # ------------------------------------------------------------------ stop, e-stop, quit

    def action_estop(self) -> None:
        """ESTOP to the engine now (it writes the frame at once); the ACK is awaited in a
        worker and shown when it comes."""
        self.estop_pending = True
        self._stop.set()
        link = self.link
        if link is None:
            self.view.log_event("E-STOP: no link to the OBC", "bold red")
            return
        try:
            call = link.estop(operator="E-STOP pressed")
        except BenchError as error:
            self.view.log_event(f"E-STOP NOT SENT: {error}", "bold red reverse")
            self.view.say(f"E-STOP not sent: {error}", error=True)
            return
        self.view.log_event("E-STOP sent", "bold red")
        self.view.say("E-STOP sent; the fin is held where it stands. F9 resets (DISARM)")
        self.refresh_bindings()
        self._await_estop(call)

    @work(thread=True, group="estop", exit_on_error=False)
    def _await_estop(self, call: Any) -> None:
        try:
            ack = call.result(ESTOP_ACK_WAIT_S, "E-STOP")
        except BenchError as error:
            self.post_message(EStopDone(error=str(error)))
        else:
            self.post_message(EStopDone(latency_ms=ack.latency_ms))

    def on_estop_done(self, message: EStopDone) -> None:
        if message.error:
            self.estop_pending = False
            self.view.log_event(f"E-STOP NOT ACKNOWLEDGED: {message.error}", "bold red reverse")
            self.view.say(f"E-STOP not acknowledged: {message.error}", error=True)
        else:
            self.view.log_event(
                f"E-STOP acknowledged by the OBC {message.latency_ms:.1f} ms after the key",
                "bold red",
            )

    def action_stop(self) -> None:
        """Stop a running test: the fin returns to rest, then DISARM (an e-stop needs Reset)."""
        link = self.link
        if link is None:
            return
        if self.running is None and link.state != p.ObcState.ARMED:
            if self.estop_latched or link.state == p.ObcState.ESTOP:
                self.view.say("E-STOP latched: press F9 to reset it", error=True)
            else:
                self.view.say("nothing to stop: no test running, fin disarmed")
            return
        self._stop.set()
        self.view.say("stopping: the fin returns to rest, then DISARM")
        self._command("Stop", lambda: link.stop(operator="Stop pressed"))

    def action_reset(self) -> None:
        """Release a latched e-stop or a fault (DISARM) once no test is running."""
        link = self.link
        if link is None:
            return
        if self.running is not None:
            self.view.say("a test is still ending; reset after it", error=True)
            return
        if not self.estop_latched and link.state not in (p.ObcState.ESTOP, p.ObcState.FAULT):
            self.view.say("no e-stop or fault to reset")
            return
        self._command("Reset", lambda: link.reset(operator="Reset pressed"))

    @work(thread=True, group="commands", exit_on_error=False)
    def _command(self, name: str, call: Any) -> None:
        started = time.monotonic()
        try:
            text = call()
        except BenchError as error:
            self.post_message(CommandDone(name, f"{error}", failed=True))
        else:
            elapsed_ms = (time.monotonic() - started) * 1e3
            self.post_message(CommandDone(name, f"{text or 'done'} ({elapsed_ms:.0f} ms)"))

    def on_command_done(self, message: CommandDone) -> None:
        if message.name == "free-run" and not message.failed:
            return
        style = "bold red" if message.failed else "yellow"
        self.view.log_event(f"{message.name}: {message.text}", style)
        if message.name == "Reset" and not message.failed:
            self.estop_pending = False
            self.view.say("reset: the fin is disarmed, ready")
        elif message.failed:
            self.view.say(f"{message.name} failed: {message.text}", error=True)
        self.refresh_bindings()

    async def action_quit(self) -> None:
        """Stop any test (the fin returns to rest), disarm, complete the recording, exit."""
        if self._shutting_down:
            return
        self._shutting_down = True
        self._stop.set()
        self.view.say("closing the session: the fin returns to rest and is disarmed…")
        self._close_worker()
