"""The bench's terminal UI: the connect screen, the console of a live session, replay, help.

The link, its heartbeats, the setpoint streaming and the recorder run in the link engine, a
process of its own (``bench.engine``): nothing this UI does, draws or waits for can hold them
up. The app owns the session, the keys and the 20 Hz poll of the engine's telemetry ring; the
work the operator starts runs in thread workers (``bench.tui.runs``) that only post messages.
E-STOP is written to the engine at once from the key handler and shown as sent at once; its
ACK is shown when it comes.

Keys are function keys and Ctrl combinations only (``?`` opens help only when no field has
the focus), so that no field being edited can swallow them: F12 E-STOP, Esc Stop, F9 Reset
(while an e-stop or fault is latched), F5 Start, Ctrl+Q Quit (Ctrl+C too); the rest are in the
footer, the help (F1) and the command palette (Ctrl+P).
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import signal
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, ClassVar

from rich.text import Text
from textual import events, on, work
from textual.app import App, SystemCommand
from textual.binding import Binding, BindingType
from textual.screen import ModalScreen, Screen
from textual.widgets import Button

import protocol as p
from bench.campaign import Campaign
from bench.engine.client import RemoteLink
from bench.errors import BenchError, ExitCode
from bench.runner import BenchSession, SessionOptions
from bench.streaming import StopRequest
from bench.tui.live import TraceBuffer
from bench.tui.messages import (
    CommandDone,
    ConnectRequested,
    EStopDone,
    LinkEvent,
    SessionClosed,
    SessionFailed,
    SessionOpened,
    StartRequested,
)
from bench.tui.operations import STOPPED, TestBook
from bench.tui.runs import RunsMixin
from bench.tui.screens.connect import ConnectScreen
from bench.tui.screens.console import ConsoleScreen
from bench.tui.screens.help import HelpScreen
from bench.tui.screens.note import NoteScreen
from bench.tui.screens.replay import ReplayScreen
from bench.tui.summary import describe_session

HERE = Path(__file__).resolve().parent
POLL_PERIOD_S = 0.05
ESTOP_ACK_WAIT_S = 2.0
#: The keys bound to E-STOP (the bindings below), which the input thread acts on at once.
ESTOP_KEYS = frozenset({"f12", "ctrl+x"})
SAFETY_ACTIONS = ("estop", "stop", "reset", "start", "quit")

#: (action, palette title, help): every action the palette offers
COMMANDS: tuple[tuple[str, str, str], ...] = (
    ("estop", "E-STOP (F12)", "Send ESTOP now; latched until Reset"),
    ("stop", "Stop (Esc)", "Stop the test: the fin returns to rest, then DISARM"),
    ("reset", "Reset E-STOP or fault (F9)", "DISARM, releasing a latched e-stop or fault"),
    ("start", "Start (F5)", "Start the test, sweep or campaign of the tab shown"),
    ("tab('test')", "Test tab (F2)", "Square, sine, step, chirp, CSV"),
    ("tab('sweep')", "Sweep tab (F3)", "Frequency sweep and its Bode view"),
    ("tab('campaign')", "Campaign tab (F4)", "Run a campaign file"),
    ("browse", "Pick a campaign file", "Choose a campaign file in a file tree and load it"),
    ("tab('controller')", "Controller tab (F6)", "PID or modified PID, gains, feedback"),
    ("tab('results')", "Results tab (Ctrl+R)", "Step, sweep and limit tables"),
    ("tab('log')", "Log tab (Ctrl+L)", "Events, faults, NAKs, notes"),
    ("pause", "Pause / resume the trace (F7)", "The recording never pauses"),
    ("window", "Trace window: 2, 10, 60 s (F8)", "Cycle the trace's time window"),
    ("zoom", "Zoom (F10)", "The trace, then the tabs, over the whole screen"),
    ("note", "Operator note (Ctrl+N)", "Add a note to the session recording"),
    ("replay", "Replay a recording (Ctrl+O)", "Open a session file, scrub, analyse a span"),
    ("help", "Help (F1)", "Keys and what they do"),
    ("quit", "Quit (Ctrl+Q)", "Stop, fin to rest, DISARM, close the recording, exit"),
)


class BenchApp(RunsMixin, App[int]):
    """The terminal UI of one bench session.

    ``source``: options to open (and close, on quit) a session of its own, or an open
    BenchSession the caller closes. ``connect=True`` starts on the connect screen with the
    options preselected (``bench`` without ``--port``); ``connect_error`` shows there.
    """

    # every screen's styles (a default screen's own CSS_PATH would not be loaded), found
    # beside this module whatever subclass runs it
    CSS_PATH: ClassVar = [
        HERE / "app.tcss",
        HERE / "screens" / "console.tcss",
        HERE / "screens" / "connect.tcss",
        HERE / "screens" / "replay.tcss",
        HERE / "screens" / "pick_file.tcss",
        HERE / "screens" / "modal.tcss",
    ]
    TITLE = "afc-bench"
    ENABLE_COMMAND_PALETTE = True
    BINDINGS: ClassVar[list[BindingType]] = [
        # priority bindings of keys no Input takes: they work whatever has the focus
        Binding("f12", "estop", "E-STOP", key_display="F12", priority=True),
        Binding("ctrl+x", "estop", "E-STOP", show=False, priority=True),
        Binding("escape", "stop", "Stop", key_display="Esc", priority=True),
        Binding("f9", "reset", "Reset e-stop", key_display="F9", priority=True),
        Binding("f5", "start", "Start", key_display="F5", priority=True),
        Binding("ctrl+q", "quit", "Quit", key_display="^q", priority=True),
        Binding("ctrl+c", "quit", "Quit", show=False, priority=True),
        Binding("f1", "help", "Help", key_display="F1", priority=True),
        Binding("f2", "tab('test')", "Test", key_display="F2", show=False, priority=True),
        Binding("f3", "tab('sweep')", "Sweep", key_display="F3", show=False, priority=True),
        Binding("f4", "tab('campaign')", "Campaign", key_display="F4", show=False, priority=True),
        Binding("f6", "tab('controller')", "Ctrl", key_display="F6", show=False, priority=True),
        Binding("ctrl+r", "tab('results')", "Results", show=False, priority=True),
        Binding("ctrl+l", "tab('log')", "Log", show=False, priority=True),
        Binding("f7", "pause", "Pause", key_display="F7", priority=True),
        Binding("f8", "window", "Window", key_display="F8", show=False, priority=True),
        Binding("f10", "zoom", "Zoom", key_display="F10", show=False, priority=True),
        Binding("ctrl+n", "note", "Note", key_display="^n", priority=True),
        Binding("ctrl+o", "replay", "Replay", key_display="^o", priority=True),
        Binding("question_mark", "help", "Help", show=False),  # a field takes "?" first
        # the same keys when their action does not apply now (not in the footer): say why
        Binding("escape", "explain('stop')", show=False, priority=True),
        Binding("f9", "explain('reset')", show=False, priority=True),
        Binding("f5", "explain('start')", show=False, priority=True),
        Binding("f7", "explain('pause')", show=False, priority=True),
        Binding("f8", "explain('window')", show=False, priority=True),
        Binding("f10", "explain('zoom')", show=False, priority=True),
        Binding("ctrl+n", "explain('note')", show=False, priority=True),
        Binding("f2,f3,f4,f6,ctrl+r,ctrl+l", "explain('tab')", show=False, priority=True),
    ]

    def __init__(
        self,
        source: BenchSession | SessionOptions,
        *,
        connect: bool = False,
        connect_error: str = "",
    ) -> None:
        super().__init__()
        self.session: BenchSession | None
        if isinstance(source, BenchSession):
            self.options, self.session, self.owns_session = source.options, source, False
            connect = False
        else:
            self.options, self.session, self.owns_session = source, None, True
        self.start_on_connect = connect
        self.connect_error = connect_error
        self.book = TestBook(self.options.out_dir)
        self.trace: TraceBuffer | None = None
        self.estop_pending = False  # E-STOP sent, not yet seen latched in the engine's status
        self.engine_lost = ""  # what the loss of the link engine means, once it is lost
        self.hung_up = False  # the terminal closed (SIGHUP): the exit code says so
        self.open_error = ""  # why the session did not open
        self.running: Any = None  # a TestRequest, SweepRequest or CampaignRequest
        self.campaign: Campaign | None = None  # the campaign file loaded
        self._stop = StopRequest()  # the running test's progress callback stops it
        self._opened = threading.Event()  # no open worker is running (opened or failed)
        self._opened.set()
        self._close_lock = threading.Lock()
        self._shutting_down = False
        self._cursor = 0
        self._bindings_for: tuple[Any, ...] = ()
        self.polls = 0  # polls that found the console on screen (the benchmark reads it)
        self.rows_lost = 0  # telemetry rows the ring overwrote before the UI read them
        self._frozen = False  # the heap out of the collector's sight (_freeze_heap)
        self.view = ConsoleScreen()
        self.connect_screen: ConnectScreen | None = None
        # E-STOPs the terminal's input thread sent as it read the key, one per key press, not
        # yet taken by the key's action (_install_estop_hotline)
        self._hotline_calls: list[Any] = []
        self._hotline_lock = threading.Lock()

    def get_default_screen(self) -> Screen[Any]:
        if self.start_on_connect:
            self.connect_screen = ConnectScreen(self.options, self.connect_error)
            return self.connect_screen
        return self.view

    def on_mount(self) -> None:
        self._install_estop_hotline()
        try:  # the terminal closed (SIGHUP) or the process told to end: as Ctrl+Q does
            loop = asyncio.get_running_loop()
            for signum in (signal.SIGHUP, signal.SIGTERM):
                loop.add_signal_handler(signum, self._quit_on_signal, signum)
        except (NotImplementedError, RuntimeError, ValueError):  # not on this platform/thread
            pass
        self.set_interval(POLL_PERIOD_S, self._poll)
        if self.session is not None:
            self.call_after_refresh(self._attach_session, self.session)  # once composed
        elif not self.start_on_connect:
            self._open(self.options)

    @property
    def link(self) -> RemoteLink | None:
        return self.session.link if self.session is not None else None

    @property
    def estop_latched(self) -> bool:
        """E-STOP latched: sent from here, or reported by the engine (until Reset)."""
        link = self.link
        return self.estop_pending or (link is not None and link.estop_latched)

    # ------------------------------------------------------------------ session

    def on_connect_requested(self, message: ConnectRequested) -> None:
        if self.session is not None or not self._opened.is_set():
            return
        self.options = message.options
        self.book = TestBook(self.options.out_dir)
        self._open(message.options)

    def _open(self, options: SessionOptions) -> None:
        self._opened.clear()
        self._open_session(options)

    @work(thread=True, group="session", exit_on_error=False)
    def _open_session(self, options: SessionOptions) -> None:
        session = BenchSession(options, self._post_link_event)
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

    async def on_session_opened(self, message: SessionOpened) -> None:
        if self.connect_screen is not None:
            self.connect_screen.show_identity(describe_session(message.session))
            self.view = ConsoleScreen()  # composed afresh on the running app
            await self.push_screen(self.view)
            # shown once the console's widgets are composed
            self.call_after_refresh(self._attach_session, message.session)
            return
        self._attach_session(message.session)

    def on_session_failed(self, message: SessionFailed) -> None:
        """A failed connection never exits: the connect screen shows the reason."""
        self.open_error = message.error
        if self.connect_screen is None:
            self.connect_screen = ConnectScreen(self.options, message.error)
            self.push_screen(self.connect_screen)
        else:
            self.connect_screen.show_failure(message.error)

    def _attach_session(self, session: BenchSession) -> None:
        link = session.link
        assert link is not None
        if not self.owns_session:
            previous = session.on_event

            def chained(kind: str, text: str) -> None:
                self.post_message(LinkEvent(kind, text))
                if previous is not None:
                    previous(kind, text)

            session.on_event = chained
        self.open_error = ""
        self._cursor = 0  # this session's ring, from its start
        self.trace = TraceBuffer(session.scaling)
        self.view.show_session(session)
        self._command("free-run", lambda: link.set_free_run("paced"))  # lockstep: OBC time runs
        self.refresh_bindings()
        self.call_after_refresh(self._freeze_heap)

    def _freeze_heap(self) -> None:
        """What start-up made (modules, the widget tree, styles: some 180 000 objects) out of
        the garbage collector's sight: each redraw allocates thousands of short-lived objects, and
        every collection they trigger would otherwise walk those too (a third of the UI's CPU
        time at 20 redraws a second). Undone when the app ends (``on_unmount``)."""
        gc.collect()
        gc.freeze()
        self._frozen = True

    def on_unmount(self) -> None:
        if self._frozen:  # the app's objects collectable again (a test runs many apps)
            gc.unfreeze()
            self._frozen = False

    def close_session(self) -> str:
        """Close an owned session (idempotent, any thread): a running test is stopped (the fin
        returns to rest), the fin disarmed, the recording completed. Returns an error."""
        with self._close_lock:
            session = self.session
            if session is None:
                return ""
            try:
                if self.owns_session:
                    link = session.link
                    if self._stop.requested and link is not None and link.running:
                        # the test ends with why the console closed, not as "the session was
                        # closed" (which would be read as an operator's Stop)
                        with contextlib.suppress(BenchError, OSError):  # the close still runs
                            link.stop(self._stop.reason)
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
        self._opened.wait(90.0)
        self.post_message(SessionClosed(self.close_session()))

    def on_session_closed(self, message: SessionClosed) -> None:
        if self.hung_up:  # closed as Ctrl+Q closes it; the exit code of a hang-up
            self.exit(0, 128 + signal.SIGHUP)
            return
        if self.engine_lost:  # the session ended badly: not a clean exit, whatever closing said
            error = message.error or self.engine_lost
            self.exit(0, int(ExitCode.LINK), Text(error, "red"))
            return
        self.exit(0, 0, Text(message.error, "red") if message.error else None)

    def _check_engine(self) -> None:
        """The link engine gone (killed, crashed): said once, loudly, with what it means. The
        OBC's watchdog disarms the fin without heartbeats; the session file has no summary
        (``bench recover`` mends it); nothing more can be run or recorded in this session."""
        session = self.session
        if session is None or self.engine_lost or self._shutting_down:
            return
        client = session.client
        if client.alive:
            return
        path = session.session_path
        recording = (
            f"{path} is incomplete: `bench recover {path}` mends it" if path else "no recording"
        )
        self.engine_lost = (
            f"the link engine ended ({client.ended or 'no reason given'}): the OBC link and the "
            f"recording stopped (the OBC's watchdog disarms the fin); {recording}. Quit "
            "(Ctrl+Q) and start again."
        )
        self.view.log_event(self.engine_lost, "bold red reverse")
        self.view.say(self.engine_lost, error=True)
        self.notify(self.engine_lost, severity="error", timeout=60)

    def on_link_event(self, message: LinkEvent) -> None:
        if message.kind == "estop_unsent":
            style = "bold red reverse"
        elif message.kind in ("disconnected", "recording", "restart"):
            style = "bold red"
        else:
            style = "green"
        if message.kind != "fault":  # faults are logged from link.faults by the poll
            self.view.log_event(f"{message.kind}: {message.text}", style)

    # ------------------------------------------------------------------ live view

    def _poll(self) -> None:
        """20 Hz: the telemetry since the last poll from the engine's ring, then redraw the
        console if it is on screen (the buffer fills whatever is shown)."""
        link, trace = self.link, self.trace
        if link is None or trace is None or not self.screen_stack:  # not yet, or exiting
            return
        cursor, rows = link.telemetry_since(self._cursor)
        if self._cursor:  # rows the ring overwrote before this reader saw them
            self.rows_lost += max(cursor - self._cursor - len(rows), 0)
        self._cursor = cursor
        trace.add(rows)
        self._check_engine()
        if self.estop_pending and link.estop_latched:
            self.estop_pending = False  # the engine holds the latch now
        if self._console_visible():
            self.view.show_live(
                link,
                trace,
                poll=self.polls,  # from 0: the first shows everything
                running=self.running is not None,
                latched=self.estop_latched,
            )
            self.polls += 1
        context = (
            self.estop_latched,
            self.running is None,
            link.state,
            link.connected,
            self.screen,
        )
        if context != self._bindings_for:  # the footer shows the keys that apply now
            self._bindings_for = context
            self.refresh_bindings()

    def _console_visible(self) -> bool:
        """The console on screen, or under a dialog (the note, a file picker): its state and
        live values stay current there (a dialog left open over a test showed ARMED after
        the test had ended or been E-STOPped)."""
        stack = self.screen_stack
        return self.screen is self.view or (
            isinstance(self.screen, ModalScreen) and len(stack) >= 2 and stack[-2] is self.view
        )

    def check_action(self, action: str, parameters: tuple[object, ...]) -> bool | None:
        link = self.link
        if not self.screen_stack:
            return action in SAFETY_ACTIONS
        on_console = self.screen is self.view
        if action == "reset":
            return self.estop_latched or (link is not None and link.state == p.ObcState.FAULT)
        if action == "start":  # elsewhere (the replay) F5 says where it works
            return (
                on_console and link is not None and self.running is None and not self.estop_latched
            )
        if action == "stop":
            return self.running is not None or (link is not None and link.state == p.ObcState.ARMED)
        if action in ("tab", "pause", "zoom", "browse"):
            return on_console
        if action == "window":
            return on_console or isinstance(self.screen, ReplayScreen)
        if action == "note":
            return link is not None and not isinstance(self.screen, ModalScreen)
        return True

    def action_explain(self, action: str) -> None:
        """A key whose action does not apply now: say why, and send nothing."""
        if action in ("stop", "reset", "start"):
            if action == "stop" and isinstance(self.screen, ModalScreen | ReplayScreen):
                self.screen.dismiss(None)  # Esc with nothing to stop closes a dialog or the replay
                return
            {"start": self.action_start, "stop": self.action_stop}.get(action, self.action_reset)()
            return
        if action == "note" and isinstance(self.screen, NoteScreen):
            self.screen.dismiss(None)  # Ctrl+N again cancels the note, as the dialog says
            return
        reason = {
            "note": "a note needs a session: connect first",
            "window": "the trace's window is set on the console or the replay",
        }.get(
            action,
            "the console's keys work on the console: close this screen first (Esc)"
            if self.link is not None
            else "the console's keys work once connected, on the console",
        )
        self.notify(reason, severity="warning", timeout=3)

    def get_system_commands(self, screen: Screen[Any]) -> Iterable[SystemCommand]:
        """Every action of the app by name (the command palette, Ctrl+P)."""
        for action, title, text in COMMANDS:
            yield SystemCommand(title, text, lambda a=action: self.run_action(a))
        yield from super().get_system_commands(screen)

    # ------------------------------------------------------------------ view actions

    def action_tab(self, name: str) -> None:
        self.view.show_tab(name)

    def action_browse(self) -> None:
        self.view.show_tab("campaign")
        self.view.campaign_panel.browse()

    def action_pause(self) -> None:
        paused = self.view.toggle_pause(self.trace)
        self.view.log_event("trace paused" if paused else "trace resumed (nothing was lost)")

    def action_window(self) -> None:
        if isinstance(self.screen, ReplayScreen):
            self.screen.next_window()
            return
        seconds = self.view.trace_view.next_window()
        self.view.set_window(seconds, self.trace)

    def action_zoom(self) -> None:
        self.notify(f"zoom: {self.view.cycle_zoom()} (F10 again: next)", timeout=2)

    def action_help(self) -> None:
        if isinstance(self.screen, HelpScreen):
            self.pop_screen()
            return
        context = ""
        session = self.session
        if session is not None and session.session_path is not None:
            context = f"recording to {session.session_path}; results in {self.book.results_path}"
        self.push_screen(HelpScreen(context))

    def action_note(self) -> None:
        self.push_screen(NoteScreen())

    def action_replay(self) -> None:
        if isinstance(self.screen, ReplayScreen):
            self.pop_screen()
            return
        path = ""
        session = self.session
        if session is not None and session.session_path is not None:
            path = str(session.session_path)
        else:
            found = sorted(Path(self.options.out_dir).parent.glob("*/session.mcap"))
            path = str(found[-1]) if found else ""
        self.push_screen(ReplayScreen(path))

    # ------------------------------------------------------------------ tests

    def action_start(self) -> None:
        if self.session is None:
            if self.connect_screen is not None and self.screen is self.connect_screen:
                self.connect_screen.connect()
            else:
                self.notify("connect first", severity="warning")
            return
        if self.screen is not self.view:
            how = "Ctrl+O leaves the replay" if isinstance(self.screen, ReplayScreen) else "Esc"
            self.notify(f"Start works on the console ({how})", timeout=3)
            return
        tab = self.view.active_tab
        if tab == "sweep":
            self.post_message(StartRequested("sweep", self.view.sweep_form.values()))
        elif tab == "campaign":
            self.post_message(StartRequested("campaign"))
        else:
            self.post_message(StartRequested("test", self.view.form.values()))

    @on(Button.Pressed, "#start")
    def _start_pressed(self) -> None:
        self.post_message(StartRequested("test", self.view.form.values()))

    @on(Button.Pressed, "#stop")
    def _stop_pressed(self) -> None:
        self.action_stop()

    @on(Button.Pressed, "#estop")
    def _estop_pressed(self) -> None:
        self.action_estop()

    # ------------------------------------------------------------------ stop, e-stop, quit

    def _install_estop_hotline(self) -> None:
        """E-STOP sent from the terminal's input thread as it reads F12 or Ctrl+X, before the
        key joins the app's queue: keys queued before it (a burst, on a busy machine: 200 took
        14 s to work through) and whatever the app is drawing cannot delay it. The key then
        reaches ``action_estop`` as usual, which shows it and awaits the ACK of the E-STOP
        already sent. Drivers that read no terminal (tests) leave the action to send it."""
        driver = getattr(self, "_driver", None)
        if driver is None:
            return
        forward = driver.process_message

        def process_message(message: Any) -> None:
            if isinstance(message, events.Key) and message.key in ESTOP_KEYS:
                self._estop_from_input_thread()
            forward(message)

        driver.process_message = process_message

    def _estop_from_input_thread(self) -> None:
        self._stop.stop(STOPPED)
        link = self.link
        if link is None:
            return  # the action says there is no link
        try:
            call = self._send_estop(link)
        except BenchError:
            return  # the action tries again and says why it failed
        self.estop_pending = True
        with self._hotline_lock:
            self._hotline_calls.append(call)

    @staticmethod
    def _send_estop(link: RemoteLink | None) -> Any:
        assert link is not None
        return link.estop(operator="E-STOP pressed")

    def action_estop(self) -> None:
        """ESTOP to the engine now (it writes the frame at once), unless the input thread sent
        it as the key was read; the ACK is awaited in a worker and shown when it comes."""
        self.estop_pending = True
        self._stop.stop(STOPPED)
        with self._hotline_lock:
            sent = self._hotline_calls.pop(0) if self._hotline_calls else None
        link = self.link
        if link is None and sent is None:
            self.estop_pending = False
            self.view.log_event("E-STOP: no link to the OBC", "bold red")
            self.notify("E-STOP: no link to the OBC", severity="error")
            return
        try:
            call = sent if sent is not None else self._send_estop(link)
        except BenchError as error:
            self.view.log_event(f"E-STOP NOT SENT: {error}", "bold red reverse")
            self.view.say(f"E-STOP not sent: {error}", error=True)
            return
        self.view.log_event("E-STOP sent", "bold red")
        self.view.say("E-STOP sent: motor current cut, the fin is free. F9 resets (DISARM)")
        if self.screen is not self.view:
            self.notify("E-STOP sent; F9 resets (DISARM)", severity="error")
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
        self._stop.stop(STOPPED)
        self.view.say("stopping: the fin returns to rest, then DISARM")
        self._command_now("Stop", lambda: link.send_stop(operator="Stop pressed"))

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
        self._command_now("Reset", lambda: link.send_reset(operator="Reset pressed"))

    def _command_now(self, name: str, send: Callable[[], Callable[[], Any]]) -> None:
        """A command sent to the engine from the key handler, so that it goes out (and is
        recorded) as the key is pressed whatever the load; its reply awaited in a worker."""
        try:
            wait = send()
        except BenchError as error:  # shown as any failed command is
            self.post_message(CommandDone(name, f"{error}", failed=True))
            return
        self._command(name, wait)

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

    def _quit_on_signal(self, signum: int) -> None:
        """The quit path for SIGHUP (the terminal window closed) and SIGTERM: the test that
        is running is stopped and kept in results.json as stopped, the fin brought to rest and
        disarmed, the recording completed; without it the process died with the test unsaid."""
        name = signal.Signals(signum).name
        self.view.log_event(f"{name}: closing the session", "yellow")
        why = "the terminal closed" if signum == signal.SIGHUP else "the process was told to end"
        self._stop.stop(f"stopped: {why} ({name})")  # not an operator's Stop
        driver = getattr(self, "_driver", None)
        if signum == signal.SIGHUP and driver is not None:
            # the terminal is gone: nothing more is drawn (a redraw blocked on its dead output
            # had kept the process alive, spinning, after the session had closed)
            setattr(driver, "write", lambda data: None)  # noqa: B010 (an instance's method)
            setattr(driver, "flush", lambda: None)  # noqa: B010
            self.hung_up = True
        self.call_later(self.action_quit)

    async def action_quit(self) -> None:
        """Stop any test (the fin returns to rest), disarm, complete the recording, exit."""
        if self._shutting_down:
            return
        self._shutting_down = True
        self._stop.stop("stopped: the operator quit the console")
        self.view.say("closing the session: the fin returns to rest and is disarmed…")
        if self.session is None and self._opened.is_set():
            self.exit(0, 0)
            return
        self._close_worker()
