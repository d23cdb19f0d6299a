"""The link engine process: the OBC link, heartbeats, setpoint streaming, the recorder and the
telemetry ring, answering one client (the UI or the CLI) over a socket.

Threads: the main thread receives requests (an E-STOP is sent from there at once, a Stop is
flagged at once); a command worker runs the short commands in order (configure, reset, notes);
a test thread runs one test at a time (configure, arm, stream, return to rest, disarm); the
sender thread sends replies, events, progress and status snapshots (a frozen client blocks only
that thread); the link's reader and heartbeat threads, the recorder's writer thread and the host
stall monitor run as they would in any process. The client going away (its end of the socket
closes: it quit, crashed or was killed) is a Stop: the fin is brought back to rest, disarmed,
and the recording completed.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import queue
import shlex
import sys
import threading
import time
import traceback
from collections import deque
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

import protocol as p
from bench import __version__
from bench.emulator import EmbeddedEmulator
from bench.engine.ipc import Channel, Event, Progress, RemoteError, Reply, Request, Status
from bench.engine.realtime import RealtimePolicy
from bench.engine.ring import TelemetryRing
from bench.errors import (
    BenchError,
    EStopError,
    LinkError,
    LinkOutageError,
    ObcFaultError,
    ObcRestartedError,
    TestStopped,
    UsageError,
)
from bench.health import HostStallMonitor
from bench.link import DEFAULT_BAUD, Link, is_can_port
from bench.sessionfile.metadata import config_metadata, ident_metadata
from bench.setpoints import Waveform
from bench.streaming import (
    RETURN_RATE_DEG_S,
    LeadPolicy,
    RestReturn,
    SetpointStream,
    StopRequest,
    StreamedWaveform,
    late_setpoints,
)

STATUS_PERIOD_S = 0.05
PROGRESS_PERIOD_S = 0.05
ESTOP_ACK_TIMEOUT_S = 1.0
LINK_RETURN_WAIT_S = 3.0  # after a test, how long a lost link is waited for, to DISARM
ESTOP_AGAIN_WITHIN_S = 10.0  # an ESTOP owed since an outage: tried this long once the link is back
ESTOP_ATTEMPTS = 20  # an ESTOP lost on the line goes out again every 50 ms until acknowledged
CLOSE_TEST_TIMEOUT_S = 30.0
FINAL_STATE_FRAMES = 5  # telemetry frames recorded after the last command, before closing
FINAL_STATE_WAIT_S = 1.0
# link events the operator sees (the others only refresh the status)
OPERATOR_EVENTS = ("disconnected", "reconnected", "restart", "fault", "recording", "reader")


@dataclass
class EngineOptions:
    """What the client asks the engine to open."""

    port: str | None = None  # None: the embedded emulator
    baud: int = DEFAULT_BAUD
    speed: float = 1.0
    lockstep: bool = False
    seed: int | None = None
    emulator_params: Path | None = None
    emulator_args: list[str] = field(default_factory=list)
    out_dir: Path = Path("out")
    record: bool = True
    reconnect: bool = True
    session_metadata: dict[str, str] = field(default_factory=dict)  # command line, note, ...
    ring_path: str = ""


@dataclass(frozen=True)
class SessionInfo:
    """The engine's answer to a successful open."""

    ident: p.Ident
    config_report: p.ConfigReport | None
    lockstep: bool
    emulated: bool
    port: str  # as the operator gave it, or "embedded emulator"
    emulator_device: str | None  # the pty the embedded emulator serves
    session_path: Path | None
    time_scale: float
    engine_pid: int


@dataclass(frozen=True)
class RunOrder:
    """One test for the test thread."""

    name: str
    waveform: Waveform
    config: p.Config
    rate_limit_deg_s: float | None = None


@dataclass(frozen=True)
class RunResult:
    """What a test run measured: the engine's answer to ``run``."""

    config: p.ConfigReport
    streamed: StreamedWaveform
    raw: dict[str, np.ndarray]  # the captured telemetry, raw columns (bench.telemetry)
    host_time_ns: np.ndarray
    faults: tuple[p.Fault, ...]
    rest: RestReturn | None


@dataclass(frozen=True)
class EStopAck:
    """The OBC acknowledged ESTOP: when the client asked (its monotonic clock, ns), when the
    engine wrote the frame and when the ACK arrived (the same clock: CLOCK_MONOTONIC)."""

    requested_ns: int
    sent_ns: int
    acknowledged_ns: int

    @property
    def latency_ms(self) -> float:
        """From the client's request to the OBC's ACK."""
        return (self.acknowledged_ns - self.requested_ns) / 1e6


@dataclass(frozen=True)
class CloseInfo:
    disarm_acknowledged: bool | None  # None: the fin was not armed
    session_path: Path | None
    error: str = ""


class Engine:
    """One session with one OBC on behalf of one client."""

    def __init__(self, channel: Channel, options: EngineOptions) -> None:
        self.channel = channel
        self.options = options
        self.link: Link | None = None
        self.recorder: Any = None
        self.emulator: EmbeddedEmulator | None = None
        self.ring: TelemetryRing | None = None
        self.session_path: Path | None = None
        self.stalls = HostStallMonitor()
        self.realtime = RealtimePolicy()
        self.estop_latched = False
        self.disarm_acknowledged: bool | None = None
        self.idle_free_run: str | None = None  # the client's wish while no test runs
        self._stack = contextlib.ExitStack()
        self._disarm_lock = threading.Lock()  # a DISARM is never written after an ESTOP
        self._stop: StopRequest | None = None
        self._running = ""
        self._test_thread: threading.Thread | None = None
        self._commands: queue.SimpleQueue[Request | None] = queue.SimpleQueue()
        self._outbox: deque[object] = deque()
        self._progress: dict[int, Progress] = {}
        self._out_cond = threading.Condition()
        self._status_due = True
        self._sender_stop = False
        self._faults_sent = 0
        self._naks_sent = 0
        self._health_sent: object = None
        self._config_sent: object = None
        self._ident_sent: object = None

    # ------------------------------------------------------------------ the process

    def run(self) -> int:
        sys.setswitchinterval(0.001)
        try:
            info = self._open()
        except BaseException as error:
            self._stack.close()
            self.channel.send(Reply(0, error=RemoteError.of(error)))
            return 1
        self.channel.send(Reply(0, info))
        self.stalls.start()
        threads = [
            threading.Thread(target=self._sender, name="engine-sender", daemon=True),
            threading.Thread(target=self._command_worker, name="engine-commands", daemon=True),
        ]
        for thread in threads:
            thread.start()
        self.realtime.start()
        close_id, reason = None, "the bench client went away"
        try:
            while True:
                try:
                    request = self.channel.recv()
                except (EOFError, OSError):
                    break
                if not isinstance(request, Request):
                    continue
                if request.op == "close":
                    close_id, reason = request.id, "the session was closed"
                    break
                self._dispatch(request)
        finally:
            info_closed = self._close(reason)
            if close_id is not None:
                self._post(Reply(close_id, info_closed))
            with self._out_cond:
                self._sender_stop = True
                self._out_cond.notify_all()
            threads[0].join(5.0)
            self.stalls.stop()
            self.channel.close()
        return 0

    def _open(self) -> SessionInfo:
        o = self.options
        port = o.port
        if port is None:
            self.emulator = EmbeddedEmulator(
                speed=o.speed,
                lockstep=o.lockstep,
                seed=o.seed,
                params=o.emulator_params,
                extra_args=o.emulator_args,
            )
            self._stack.enter_context(self.emulator)
            port = self.emulator.port
        link = Link(
            port,
            o.baud,
            reconnect=o.reconnect,
            on_event=self._on_link_event,
            time_scale=o.speed if o.port is None and not o.lockstep else 1.0,
        )
        if o.ring_path:
            self.ring = TelemetryRing(Path(o.ring_path))
            link.telemetry_listeners.append(self._to_ring)
        link.health_sources.append(self._host_health)
        self._stack.enter_context(link)
        self.link = link
        assert link.ident is not None
        if o.record:
            from bench.sessionfile.writer import Recorder

            o.out_dir.mkdir(parents=True, exist_ok=True)
            self.session_path = o.out_dir / "session.mcap"
            self.recorder = Recorder(self.session_path, self._start_metadata(), ident=link.ident)
            self._stack.enter_context(self.recorder)
            # closing runs in reverse: end metadata, detach, then the recorder closes
            self._stack.callback(self._detach_recorder)
            self._stack.callback(self._end_metadata)
            link.sink = self.recorder
        return SessionInfo(
            ident=link.ident,
            config_report=link.config_report,
            lockstep=link.lockstep,
            emulated=link.emulated,
            port=o.port or "embedded emulator",
            emulator_device=self.emulator.device if self.emulator else None,
            session_path=self.session_path,
            time_scale=link.time_scale,
            engine_pid=os.getpid(),
        )

    def _close(self, reason: str) -> CloseInfo:
        """Stop a running test (the fin returns to rest), disarm, complete the recording."""
        error = ""
        stop, thread = self._stop, self._test_thread
        if stop is not None:
            stop.stop(reason)
        if thread is not None:
            thread.join(CLOSE_TEST_TIMEOUT_S)
        self._commands.put(None)
        link = self.link
        if link is not None:
            link.set_free_run(None)
            if link.connected and link.state == p.ObcState.ARMED:
                self._guarded_disarm()
            self._record_final_state(link)
        try:
            self._stack.close()
        except (BenchError, OSError) as exc:  # RecordingError: the file could not be completed
            error = str(exc)
        if self.ring is not None:
            self.ring.close()
        return CloseInfo(self.disarm_acknowledged, self.session_path, error)

    def _record_final_state(self, link: Link) -> None:
        """Let the recording end on telemetry sent after the last command (the fin's final,
        disarmed state), a few frames, waited for at most FINAL_STATE_WAIT_S; a lockstep OBC
        is let run that far."""
        if not link.connected or link.ident is None:
            return
        ticks = FINAL_STATE_FRAMES * (link.ident.tick_rate_hz // link.ident.telemetry_rate_hz)
        target = max(link.last_tick, link.latest_obc_tick, 0) + ticks
        try:
            if link.lockstep:
                link.send(p.Heartbeat(0, target + 1))
            link.wait_for_tick(target, FINAL_STATE_WAIT_S, grant_tick=target + 1)
        except BenchError:  # the link went meanwhile: nothing more to record
            pass

    # ------------------------------------------------------------------ requests

    def _dispatch(self, request: Request) -> None:
        op = request.op
        if op == "estop":
            self._estop(request)
        elif op == "stop":
            self._stop_test(request)
        elif op == "run":
            self._start_test(request)
        else:
            self._commands.put(request)

    def _estop(self, request: Request) -> None:
        """ESTOP at once, from the receiving thread; the ACK is awaited in a thread of its own."""
        requested_ns = int(request.args.get("requested_ns") or time.monotonic_ns())
        self.estop_latched = True
        if self._stop is not None:
            self._stop.emergency("E-STOP pressed")
        link = self.link
        assert link is not None
        try:
            with self._disarm_lock:
                sent_ns = time.monotonic_ns()
                pending = link.send_request(p.EStop(), _answers)
        except BenchError as error:
            # the latch stands: _on_link_event sends ESTOP again the moment the link is back
            self._event(
                "estop_unsent",
                f"E-STOP not sent ({error}): it goes out as soon as the link is back",
            )
            self._post(Reply(request.id, error=RemoteError.of(error)))
            self._status_due = True
            return
        self._record_operator(request)

        def await_ack() -> None:
            try:
                link.await_reply(pending, timeout_s=ESTOP_ACK_TIMEOUT_S, attempts=ESTOP_ATTEMPTS)
                self._post(
                    Reply(request.id, EStopAck(requested_ns, sent_ns, pending.reply_monotonic_ns))
                )
            except BenchError as error:
                link.forget(pending)
                self._post(Reply(request.id, error=RemoteError.of(error)))

        threading.Thread(target=await_ack, name="engine-estop-ack", daemon=True).start()

    def _estop_again(self) -> None:
        """ESTOP to an OBC whose link came back while the e-stop is latched here: the one
        pressed during the outage never reached it, and one that did may have reached an OBC
        that restarted since. Called on the link's reader thread, so the ACK is awaited on a
        thread of its own (SPEC 8: ESTOP is repeatable, a second one changes nothing)."""
        link = self.link
        assert link is not None
        pending: Any = None

        def resend_while_latched() -> bool:
            with self._disarm_lock:  # a Reset meanwhile: no ESTOP after its DISARM
                return self.estop_latched and link.resend(pending)

        def send_and_await() -> None:
            nonlocal pending
            lives = link.disconnects  # a loss meanwhile: the next "reconnected" tries again
            deadline = time.monotonic() + ESTOP_AGAIN_WITHIN_S
            while True:
                try:
                    with self._disarm_lock:
                        if not self.estop_latched:
                            return
                        pending = link.send_request(p.EStop(), _answers)
                    try:
                        link.await_reply(
                            pending,
                            timeout_s=ESTOP_ACK_TIMEOUT_S,
                            attempts=ESTOP_ATTEMPTS,
                            resend=resend_while_latched,
                        )
                    finally:
                        link.forget(pending)
                except BenchError as error:
                    # an OBC slow to answer on a port just back: again, while it is this link
                    if time.monotonic() < deadline and link.disconnects == lives:
                        time.sleep(0.1)
                        continue
                    text = f"E-STOP after the reconnect not acknowledged: {error}"
                    self._event("estop_unsent", text)
                else:
                    self._event(
                        "estop_resent", "E-STOP sent again after the reconnect: acknowledged"
                    )
                self._status_due = True
                return

        threading.Thread(target=send_and_await, name="engine-estop-again", daemon=True).start()

    def _stop_test(self, request: Request) -> None:
        reason = str(request.args.get("reason") or "stopped by the operator")
        if self._stop is not None:
            self._stop.stop(reason)
            self._record_operator(request)
            self._post(Reply(request.id, "the test stops: the fin returns to rest, then DISARM"))
            return
        link = self.link
        if link is not None and link.state == p.ObcState.ARMED:  # armed without a test
            self._record_operator(request)
            self._commands.put(Request(request.id, "disarm_guarded"))
            return
        self._post(Reply(request.id, "nothing to stop: no test running, the fin is disarmed"))

    def _start_test(self, request: Request) -> None:
        if self._running:
            error = UsageError(f"a test is running ({self._running}): stop it first")
            self._post(Reply(request.id, error=RemoteError.of(error)))
            return
        order: RunOrder = request.args["order"]
        self._running = order.name
        self._stop = StopRequest()
        self._status_due = True
        self._test_thread = threading.Thread(
            target=self._test_worker, args=(request, order, self._stop), name="engine-test"
        )
        self._test_thread.start()

    def _command_worker(self) -> None:
        while True:
            request = self._commands.get()
            if request is None:
                return
            try:
                value = self._command(request)
            except BaseException as error:
                self._post(Reply(request.id, error=RemoteError.of(error)))
            else:
                self._post(Reply(request.id, value))
            self._status_due = True

    def _command(self, request: Request) -> Any:
        link = self.link
        assert link is not None
        op, args = request.op, request.args
        if op == "configure":
            if self._running:
                raise UsageError(f"a test is running ({self._running}): configure after it")
            return link.configure(args["config"])
        if op == "get_config":
            return link.get_config()
        if op == "reset":  # the operator releases a latched e-stop or a fault
            if self._running:
                raise UsageError("a test is still ending: reset after it")
            self._record_operator(request)
            with self._disarm_lock:  # an ESTOP sent again after a reconnect is not sent after
                self.estop_latched = False
            link.disarm()
            return "the fin is disarmed, ready"
        if op == "disarm_guarded":
            return "DISARM acknowledged" if self._guarded_disarm() else "DISARM not acknowledged"
        if op == "event":
            self.record_event(args["kind"], args["text"], **args.get("fields", {}))
            return None
        if op == "free_run":
            self.idle_free_run = args["mode"]
            if not self._running:
                link.set_free_run(self.idle_free_run)
            return None
        if op == "counters":
            return link.request(p.GetCounters(), lambda m, _seq: isinstance(m, p.LinkCounters))
        if op == "ping":
            return None
        raise UsageError(f"the engine has no operation {op!r}")

    # ------------------------------------------------------------------ tests

    def _test_worker(self, request: Request, order: RunOrder, stop: StopRequest) -> None:
        link = self.link
        assert link is not None
        link.set_free_run(None)  # lockstep: the stream alone clocks the OBC
        last_sent = [0.0]

        def progress(fraction: float) -> None:
            now = time.monotonic()
            if fraction >= 1.0 or now - last_sent[0] >= PROGRESS_PERIOD_S:
                last_sent[0] = now
                self._post(Progress(request.id, fraction))

        try:
            result = self._run_test(order, stop, progress)
        except BaseException as error:
            reply = Reply(request.id, error=RemoteError.of(error))
            if not isinstance(error, BenchError | ValueError | OSError):
                self._event("reader", f"the test thread failed: {traceback.format_exc()}")
        else:
            reply = Reply(request.id, result)
        finally:
            self._running = ""
            self._stop = None
            if self.link is not None:
                self.link.set_free_run(self.idle_free_run)
            self._status_due = True
        self._post(reply)

    def _run_test(self, order: RunOrder, stop: StopRequest, progress: Any) -> RunResult:
        """Configure, arm, stream, bring the fin back to rest, disarm; the telemetry captured."""
        link = self.link
        assert link is not None
        if self.estop_latched:
            raise EStopError("E-STOP is latched: reset it (DISARM) before a test")
        report = link.configure(order.config)
        self.record_event("test_start", order.name, waveform=order.waveform.to_dict())
        faults_before = len(link.faults)
        capture = link.start_capture()
        stream = SetpointStream(link, LeadPolicy.for_link(link, self.stalls), stop)
        status, reason = "error", ""
        rest: RestReturn | None = None
        try:
            stream.check_waveform(order.waveform, order.rate_limit_deg_s)  # before the fin moves
            late_before = late_setpoints(link)
            fin_deg = link.fin_pot_deg  # where the fin is: ARM holds it there
            link.arm()
            try:
                lead_in = stream.lead_in(fin_deg)
                if lead_in is not None:  # said live and kept in the session
                    text = (
                        f"the fin was at {lead_in.from_deg:+.2f} deg: brought to rest at "
                        f"{RETURN_RATE_DEG_S:g} deg/s before the test"
                        + ("" if lead_in.settled else " (not settled within the band)")
                    )
                    self._event("lead_in", text)
                    self.record_event("lead_in", text, test=order.name)
                streamed = stream.stream_waveform(
                    order.waveform,
                    rate_limit_deg_s=order.rate_limit_deg_s,
                    progress=progress,
                    then_rest=True,
                    limits_checked=True,
                )
            except (TestStopped, LinkOutageError):
                rest = stream.return_to_rest()
                raise
            rest = stream.return_to_rest()
            streamed = replace(streamed, late_setpoints=late_setpoints(link) - late_before)
            status = "finished"
        except TestStopped as error:
            status, reason = "stopped", str(error)
            raise
        except EStopError as error:
            status, reason = "estop", str(error)
            raise
        except ObcRestartedError as error:
            status, reason = "obc_restarted", str(error)
            raise
        except ObcFaultError as error:
            status, reason = "fault", str(error)
            raise
        except LinkOutageError as error:
            status, reason = "link_lost", str(error)
            raise
        except BaseException as error:
            reason = str(error)
            raise
        finally:
            link.stop_capture(capture)
            # a link lost mid-run: the OBC's watchdog has disarmed the fin; wait a little for
            # the port to return, so that the DISARM leaves the OBC in a known state
            if link.wait_connected(LINK_RETURN_WAIT_S) and link.state in (
                p.ObcState.ARMED,
                p.ObcState.FAULT,
            ):
                self._guarded_disarm()
            fields: dict[str, Any] = {"status": status}
            if reason:
                fields["reason"] = reason
            if rest is not None:
                fields["rest"] = {"settled": rest.settled, "fin_deg": _finite(rest.fin_deg)}
            if stream.waveform_ticks is not None:  # the test itself, without lead-in and rest
                fields["waveform_ticks"] = list(stream.waveform_ticks)
            self.record_event("test_end", order.name, **fields)
        raw, hosts = capture.rows.columns()
        return RunResult(report, streamed, raw, hosts, tuple(link.faults[faults_before:]), rest)

    def _guarded_disarm(self) -> bool:
        """DISARM unless an e-stop is latched (which only the operator releases): the latch is
        checked and the frame written under the lock the ESTOP is written under, so a DISARM
        can never follow an ESTOP."""
        link = self.link
        assert link is not None

        def resend_unless_latched() -> bool:
            with self._disarm_lock:
                if self.estop_latched:
                    return False
                return link.resend(pending)

        for _attempt in range(3):
            try:
                with self._disarm_lock:
                    if self.estop_latched:
                        return False
                    pending = link.send_request(p.Disarm(), _answers)
            except BenchError:  # the link is down at the moment
                time.sleep(0.05)
                continue
            try:
                link.await_reply(pending, resend=resend_unless_latched)
                self.disarm_acknowledged = True
                return True
            except BenchError:
                time.sleep(0.05)
            finally:
                link.forget(pending)
        self.disarm_acknowledged = False
        return False

    # ------------------------------------------------------------------ recording

    def record_event(self, kind: str, text: str, **fields: Any) -> None:
        if self.recorder is None or self.link is None:
            return
        try:
            self.recorder.write_event(kind, text, self.link.obc_time_ns(), time.time_ns(), **fields)
        except (BenchError, ValueError, OSError) as error:  # RecordingError is both
            self._event("recording", f"event {kind!r} not recorded: {error}")

    def _record_operator(self, request: Request) -> None:
        text = request.args.get("operator")
        if text:
            self.record_event("operator", str(text))

    def _start_metadata(self) -> dict[str, dict[str, str]]:
        link = self.link
        assert link is not None and link.ident is not None
        ident = link.ident
        o = self.options
        return {
            "session": {
                "software": "afc-bench",
                "software_version": __version__,
                "command_line": shlex.join(sys.argv),
                "campaign": "",
                "operator_note": "",
                **o.session_metadata,
                "port": o.port or "embedded emulator",
                **self._line_metadata(),
                "emulated": "true" if ident.emulated else "false",
                "lockstep": "true" if link.lockstep else "false",
                "speed": str(o.speed),
                "start_time_unix_ns": str(time.time_ns()),
            },
            "obc_ident": ident_metadata(ident),
            "config_start": config_metadata(link.config_report),
        }

    def _line_metadata(self) -> dict[str, str]:
        """The serial line's baud rate, or the CAN bus's bit rate (as given to --can)."""
        port = self.options.port
        if port is not None and is_can_port(port):
            from bench.canport import spec_of_port

            rate = spec_of_port(port).bitrate_bit_s
            return {"can_bitrate": str(rate) if rate is not None else "interface setting"}
        return {"baud": str(self.options.baud)}

    def _end_metadata(self) -> None:
        link, recorder = self.link, self.recorder
        if link is None or recorder is None:
            return
        report: p.ConfigReport | None
        try:
            report = link.get_config() if link.connected else link.config_report
        except LinkError:
            report = link.config_report
        recorder.set_end_metadata("config_end", config_metadata(report))
        if link.connected:  # the closing counters, not the last 1 Hz snapshot
            with contextlib.suppress(BenchError):
                link.request(p.GetCounters(), lambda m, _seq: isinstance(m, p.LinkCounters))
        recorder.set_end_metadata(
            "link_end",
            {k: json.dumps(v) for k, v in link.publish_health().items()}
            | {"disconnects": str(link.disconnects)},
        )

    def _detach_recorder(self) -> None:
        if self.link is not None:
            self.link.sink = None

    # ------------------------------------------------------------------ link callbacks

    def _to_ring(self, msg: Any, host_ns: int) -> None:
        ring, link = self.ring, self.link
        if ring is not None and link is not None:
            ring.set_counters(epoch=link.epoch, obc_ticks_elapsed=link.obc_ticks_elapsed)
            ring.write_frame(msg, host_ns)

    def _host_health(self) -> dict[str, Any]:
        link = self.link
        lead_ms = None
        if link is not None and link.ident is not None:
            policy = LeadPolicy.for_link(link, self.stalls)
            lead_ms = policy.ticks() * link.tick_ns / 1e6 / (link.time_scale or 1.0)
        return {
            "host_stall_max_ms": self.stalls.take_period_worst_s() * 1e3,
            "host_stall_worst_ms": self.stalls.worst_s * 1e3,
            "setpoint_lead_ms": lead_ms,
        }

    def _on_link_event(self, kind: str, text: str) -> None:
        if kind in OPERATOR_EVENTS:
            self._event(kind, text)
        if kind == "reconnected" and self.estop_latched:
            self._estop_again()
        self._status_due = True
        with self._out_cond:
            self._out_cond.notify_all()

    # ------------------------------------------------------------------ to the client

    def _event(self, kind: str, text: str) -> None:
        self._post(Event(kind, text))

    def _post(self, message: object) -> None:
        with self._out_cond:
            if isinstance(message, Progress):
                self._progress[message.id] = message  # only the latest of each run is sent
            else:
                self._outbox.append(message)
            self._out_cond.notify_all()

    def _sender(self) -> None:
        next_status = 0.0
        while True:
            with self._out_cond:
                timeout = max(0.0, next_status - time.monotonic())
                if not self._outbox and not self._progress and not self._sender_stop:
                    self._out_cond.wait(timeout if not self._status_due else 0.0)
                batch = list(self._outbox)
                self._outbox.clear()
                batch[:0] = self._progress.values()
                self._progress.clear()
                stopping = self._sender_stop
            now = time.monotonic()
            if self._status_due or now >= next_status:
                self._status_due = False
                next_status = now + STATUS_PERIOD_S
                batch.insert(0, self._status())
                if not self._running:
                    self.realtime.idle()
            try:
                for message in batch:
                    self.channel.send(message)
            except (OSError, ValueError):
                return  # the client is gone: the receiving thread sees it too
            if stopping:
                return

    def _recording_messages(self) -> int:
        recorder = self.recorder
        return sum(recorder.messages_written.values()) if recorder is not None else 0

    def _status(self) -> Status:
        link = self.link
        assert link is not None
        faults, naks = link.faults, link.nak_log
        new_faults = tuple(faults[self._faults_sent :])
        new_naks = tuple(naks[self._naks_sent :])
        self._faults_sent += len(new_faults)
        self._naks_sent += len(new_naks)
        health = link.health.last
        config = link.config_report
        ident = link.ident
        status = Status(
            state=int(link.state),
            connected=link.connected,
            disconnects=link.disconnects,
            epoch=link.epoch,
            last_tick=link.last_tick,
            estop_latched=self.estop_latched,
            running=self._running,
            tx_commands=link.tx_commands,
            recording_error=str(link.sink_error) if link.sink_error is not None else "",
            recording_messages=self._recording_messages(),
            new_faults=new_faults,
            new_naks=new_naks,
            health=dict(health) if health is not self._health_sent else None,
            config_report=config if config is not self._config_sent else None,
            ident=ident if ident is not self._ident_sent else None,
        )
        self._health_sent, self._config_sent, self._ident_sent = health, config, ident
        return status


def _answers(msg: Any, seq: int) -> bool:
    return isinstance(msg, (p.Ack, p.Nak)) and msg.cmd_seq == seq


def _finite(value: float) -> float | None:
    return value if math.isfinite(value) else None
