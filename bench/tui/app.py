"""The bench's terminal UI: one screen on one bench session (emulator or hardware).

The app composes the widgets, binds the keys, polls the link's ring buffer at 20 Hz and runs
tests in a thread worker that only posts messages back. E-STOP and Stop are sent from the UI
thread at once (they wait at most a second for the ACK), never queued behind the test.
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
from bench.errors import BenchError, LinkError
from bench.runner import BenchSession, SessionOptions
from bench.tui.live import TraceBuffer
from bench.tui.messages import (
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
    record_operator_event,
    run_request,
    send_disarm,
    send_estop,
)
from bench.tui.realtime import RealtimePolicy
from bench.tui.screens import BenchScreen

EXIT_OK, EXIT_USAGE, EXIT_LINK = 0, 2, 3
POLL_PERIOD_S = 0.05


class BenchApp(App[int]):
    """Live view, test runner and e-stop of one bench session.

    ``source``: options to open (and close, on quit) a session of its own, or an open
    BenchSession the caller closes.
    """

    CSS_PATH = "bench.tcss"
    TITLE = "afc-bench"
    ENABLE_COMMAND_PALETTE = False
    BINDINGS: ClassVar[list[BindingType]] = [
        # the e-stop and stop keys are priority bindings: they work whatever has the focus
        Binding("f12", "estop", "E-STOP", key_display="x/F12", priority=True),
        Binding("x", "estop", "E-STOP", show=False, priority=True),
        Binding("escape", "stop", "Stop", key_display="s/Esc", priority=True),
        Binding("s", "stop", "Stop", show=False, priority=True),
        Binding("f5", "start", "Start", key_display="F5", priority=True),
        Binding("r", "reset", "Reset e-stop", priority=True),
        Binding("q", "quit", "Quit", priority=True),
        Binding("ctrl+c", "quit", "Quit", show=False, priority=True),
    ]

    def __init__(self, source: BenchSession | SessionOptions) -> None:
        super().__init__()
        if isinstance(source, BenchSession):
            self.options, self.session, self.owns_session = source.options, source, False
        else:
            self.options, self.session, self.owns_session = source, None, True
        self.book = TestBook(self.options.out_dir)
        self.trace: TraceBuffer | None = None
        self.estop_latched = False  # set by E-STOP, cleared only by Reset
        self.open_error = ""  # why the session did not open
        self.running: TestRequest | None = None
        self._stop = threading.Event()  # ends the running test at its next setpoint batch
        self._test_idle = threading.Event()
        self._test_idle.set()
        self._opened = threading.Event()  # the open worker is done (opened or failed)
        self._close_lock = threading.Lock()
        self._shutting_down = False
        self._cursor = 0
        self.realtime = RealtimePolicy()
        self.view = BenchScreen()

    def get_default_screen(self) -> BenchScreen:
        return self.view

    def on_mount(self) -> None:
        self.set_interval(POLL_PERIOD_S, self._poll)
        if self.session is None:
            self._open_session()
        else:
            self._attach(self.session)

    @property
    def link(self) -> Any:
        return self.session.link if self.session is not None else None

    # ------------------------------------------------------------------ session

    @work(thread=True, group="session", exit_on_error=False)
    def _open_session(self) -> None:
        session = BenchSession(
            self.options, lambda kind, text: self.post_message(LinkEvent(kind, text))
        )
        try:
            session.__enter__()
        except LinkError as error:
            self.post_message(SessionFailed(f"link error: {error}", EXIT_LINK))
        except (BenchError, ValueError, OSError) as error:
            self.post_message(SessionFailed(f"error: {error}", EXIT_USAGE))
        else:
            self.session = session
            self.post_message(SessionOpened(session))
        finally:
            self._opened.set()

    def on_session_opened(self, message: SessionOpened) -> None:
        self._attach(message.session)

    def on_session_failed(self, message: SessionFailed) -> None:
        self.open_error = message.error
        self.exit(message.return_code, message.return_code, Text(message.error, "red"))

    def _attach(self, session: BenchSession) -> None:
        self._opened.set()
        link = session.link
        assert link is not None and link.ident is not None
        if not self.owns_session:
            previous = link.on_event

            def chained(kind: str, text: str) -> None:
                self.post_message(LinkEvent(kind, text))
                if previous is not None:
                    previous(kind, text)

            link.on_event = chained
        link.lockstep_free_run = True  # lockstep: let OBC time run while idle
        self.trace = TraceBuffer(session.scaling)
        self.view.show_session(session)
        self.call_after_refresh(self.realtime.start)

    def on_unmount(self) -> None:
        self.realtime.stop()

    def close_session(self) -> str:
        """Disarm and close an owned session (idempotent, any thread); returns an error."""
        with self._close_lock:
            session = self.session
            if session is None:
                return ""
            try:
                if self.owns_session:
                    session.__exit__(None, None, None)
                elif session.link is not None and session.link.state == p.ObcState.ARMED:
                    session.link.safe_disarm()
            except (BenchError, OSError) as error:
                return f"closing the session: {error}"
            finally:
                self.session = None
            return ""

    @work(thread=True, group="close", exit_on_error=False)
    def _close_worker(self) -> None:
        self._opened.wait(30.0)
        self._test_idle.wait(10.0)
        self.post_message(SessionClosed(self.close_session()))

    def on_session_closed(self, message: SessionClosed) -> None:
        self.exit(EXIT_OK, EXIT_OK, Text(message.error, "red") if message.error else None)

    def on_link_event(self, message: LinkEvent) -> None:
        style = "bold red" if message.kind in ("disconnected", "recording") else "green"
        if message.kind != "fault":  # faults are logged from link.faults by the poll
            self.view.log_event(f"{message.kind}: {message.text}", style)

    # ------------------------------------------------------------------ live view

    def _poll(self) -> None:
        """20 Hz: the telemetry since the last poll from the link's ring buffer, then redraw."""
        link, trace = self.link, self.trace
        if link is None or trace is None:
            return
        self._cursor, items = link.telemetry_since(self._cursor)
        trace.add(items)
        self.view.show_live(link, trace, new_frames=bool(items), latched=self.estop_latched)
        if self.running is None and link.state != p.ObcState.ARMED:
            self.realtime.idle()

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
            refusal = "E-STOP is latched: press r to reset (DISARM) before a new test"
        elif not link.connected:
            refusal = "the link is down"
        if refusal:
            self.view.say(f"not started: {refusal}", error=True)
            return
        fin_limit = (link.config_report.fin_limit_mdeg if link.config_report else 10_000) / 1000
        try:
            request = parse_request(message.values, fin_limit_deg=fin_limit)
        except FormError as error:
            self.view.say(f"refused, nothing sent: {error}", error=True, field=error.field)
            self.view.log_event(f"input refused: {error}", "yellow")
            return
        self.running = request
        self._stop.clear()
        self._test_idle.clear()
        self._run_test(request)

    @work(thread=True, exclusive=True, group="test", exit_on_error=False)
    def _run_test(self, request: TestRequest) -> None:
        session = self.session
        assert session is not None and session.link is not None
        link = session.link
        self.post_message(RunStarted(request))
        last = {"fraction": -1.0, "time": 0.0}

        def progress(fraction: float) -> None:
            now = time.monotonic()
            if fraction >= 1.0 or (
                fraction - last["fraction"] >= 0.01 and now - last["time"] >= POLL_PERIOD_S
            ):
                last.update(fraction=fraction, time=now)
                self.post_message(RunProgress(fraction))

        link.lockstep_free_run = False  # lockstep: the stream alone clocks the OBC
        try:
            outcome = run_request(session, self.book, request, self._stop, progress)
        except Exception as error:  # a bug here must still reach the operator
            outcome = TestOutcome("failed", request.kind, f"unexpected error: {error!r}")
        finally:
            link.lockstep_free_run = True
            self._test_idle.set()
        self.post_message(RunDone(outcome))

    def on_run_started(self, message: RunStarted) -> None:
        self.view.show_started(message.request)

    def on_run_progress(self, message: RunProgress) -> None:
        self.view.form.set_progress(message.fraction)

    def on_run_done(self, message: RunDone) -> None:
        self.running = None
        self.view.show_outcome(message.outcome)

    # ------------------------------------------------------------------ stop, e-stop, quit

    def action_estop(self) -> None:
        """ESTOP through the link, now, from the UI thread; latch it in the UI too."""
        self.estop_latched = True
        self._stop.set()
        link = self.link
        if link is None:
            self.view.log_event("E-STOP: no link to the OBC", "bold red")
            return
        try:
            text = send_estop(link)
        except (BenchError, OSError) as error:
            self.view.log_event(f"E-STOP NOT ACKNOWLEDGED: {error}", "bold red reverse")
            self.view.say(f"E-STOP not acknowledged: {error}", error=True)
        else:
            self.view.log_event(text, "bold red")
            self.view.say("E-STOP: press r to reset (DISARM) before the next test")
        record_operator_event(self.session, "E-STOP pressed")

    def action_stop(self) -> None:
        """DISARM now if a test runs or the fin is armed (an e-stop needs Reset)."""
        link = self.link
        if link is None:
            return
        if self.running is None and link.state != p.ObcState.ARMED:
            if self.estop_latched or link.state == p.ObcState.ESTOP:
                self.view.say("E-STOP latched: press r to reset it", error=True)
            else:
                self.view.say("nothing to stop: no test running, fin disarmed")
            return
        self._stop.set()
        self._disarm("Stop")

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
        if self._disarm("Reset"):
            self.estop_latched = False
            self.view.say("reset: the fin is disarmed, ready")

    def _disarm(self, why: str) -> bool:
        try:
            text = send_disarm(self.link)
        except (BenchError, OSError) as error:
            self.view.log_event(f"{why}: DISARM failed: {error}", "bold red")
            return False
        self.view.log_event(f"{why}: {text}", "yellow")
        record_operator_event(self.session, f"{why} pressed")
        return True

    async def action_quit(self) -> None:
        """Stop any test, disarm, close the session (recording complete), then exit."""
        if self._shutting_down:
            return
        self._shutting_down = True
        self._stop.set()
        link = self.link
        if (
            link is not None
            and link.connected
            and (self.running is not None or link.state == p.ObcState.ARMED)
        ):
            self._disarm("Quit")
        self.view.say("closing the session…")
        self._close_worker()
