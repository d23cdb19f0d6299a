"""The client side of the link engine: start the engine process, call it, and mirror the
link's state for the UI and the CLI (``RemoteLink``), with the telemetry read from the ring.

Nothing here can hold up the link: requests are written to a socket the engine drains at once,
replies and status arrive on a receiving thread of this process, and the telemetry ring is read
at the client's own pace. A client frozen for seconds loses nothing but its own view.
"""

from __future__ import annotations

import itertools
import os
import queue
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np

import protocol as p
from bench.engine.ipc import Channel, Event, Progress, RemoteError, Reply, Request, Status
from bench.engine.ring import TelemetryRing, create_ring_file
from bench.engine.server import CloseInfo, EngineOptions, EStopAck, RunOrder, RunResult, SessionInfo
from bench.errors import LinkError, TestStopped

OPEN_TIMEOUT_S = 60.0  # the engine, the emulator, the port and the handshake
CALL_TIMEOUT_S = 10.0
CLOSE_TIMEOUT_S = 60.0  # a running test ends with the fin's return to rest first
STDERR_TAIL_LINES = 40
POLL_S = 0.1  # how often a waiting client thread looks at its interrupt flag


class _Call:
    """A request sent, its reply to come; ``progress`` receives a run's Progress messages."""

    def __init__(self, with_progress: bool = False) -> None:
        self.done = threading.Event()
        self.reply: Reply | None = None
        self.progress: queue.SimpleQueue[Progress | Reply] | None = (
            queue.SimpleQueue() if with_progress else None
        )

    def set(self, reply: Reply) -> None:
        self.reply = reply
        self.done.set()
        if self.progress is not None:
            self.progress.put(reply)

    def result(
        self, timeout_s: float | None, what: str, interrupt: threading.Event | None = None
    ) -> Any:
        """The reply's value (its error raised); KeyboardInterrupt once ``interrupt`` is set."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while not self.done.wait(POLL_S):
            if interrupt is not None and interrupt.is_set():
                raise KeyboardInterrupt
            if deadline is not None and time.monotonic() > deadline:
                raise LinkError(f"the link engine did not answer {what} within {timeout_s:g} s")
        return _value(self.reply)


def _value(reply: Reply | None) -> Any:
    assert reply is not None
    if reply.error is not None:
        raise reply.error.exception()
    return reply.value


class EngineClient:
    """One engine process and its session. ``open()`` once, ``close()`` once (idempotent)."""

    def __init__(
        self,
        options: EngineOptions,
        *,
        on_event: Callable[[str, str], None] | None = None,
        on_status: Callable[[Status], None] | None = None,
    ) -> None:
        self.options = options
        self.on_event = on_event
        self.on_status = on_status
        self.process: subprocess.Popen[bytes] | None = None
        self.channel: Channel | None = None
        self.ring: TelemetryRing | None = None
        self.info: SessionInfo | None = None
        self.status: Status | None = None
        self.faults: list[p.Fault] = []
        self.naks: list[p.Nak] = []
        self.health: dict[str, Any] = {}
        self.config_report: p.ConfigReport | None = None
        self.ident: p.Ident | None = None
        self.alive = False
        self.ended = ""  # why the engine ended, once it has
        self.closed_info: CloseInfo | None = None
        self.stderr_tail: list[str] = []
        # set by a signal handler (the CLI's Ctrl-C, SIGTERM): the client's waits end with
        # KeyboardInterrupt at a point where no lock is held, and the session's close (which
        # stops the test, brings the fin to rest and completes the recording) is never cut short
        self.interrupt = threading.Event()
        self._ids = itertools.count(1)
        self._calls: dict[int, _Call] = {}
        self._calls_lock = threading.Lock()
        self._status_changed = threading.Condition()

    # ------------------------------------------------------------------ lifecycle

    def open(self) -> SessionInfo:
        ring_path = create_ring_file()
        try:
            return self._open(ring_path)
        except BaseException:
            self._kill()
            raise
        finally:
            ring_path.unlink(missing_ok=True)  # both ends have it mapped (or it is not needed)

    def _open(self, ring_path: Path) -> SessionInfo:
        self.options.ring_path = str(ring_path)
        mine, theirs = socket.socketpair()
        try:
            self.process = subprocess.Popen(
                [sys.executable, "-m", "bench.engine", "--fd", str(theirs.fileno())],
                pass_fds=[theirs.fileno()],
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE,
                start_new_session=True,  # a Ctrl-C at the terminal reaches the client only
                env=_engine_environment(),
            )
        finally:
            theirs.close()
        threading.Thread(target=self._drain_stderr, name="engine-stderr", daemon=True).start()
        connection = Connection(mine.detach())
        self.channel = Channel(connection)
        self.channel.send(self.options)
        deadline = time.monotonic() + OPEN_TIMEOUT_S
        while not connection.poll(POLL_S):
            if self.interrupt.is_set():
                raise KeyboardInterrupt
            if time.monotonic() > deadline:
                raise LinkError(f"the link engine did not open the session in {OPEN_TIMEOUT_S} s")
        try:
            reply = self.channel.recv()
        except (EOFError, OSError):
            raise LinkError(
                f"the link engine ended before it opened: {self._why_ended()}"
            ) from None
        assert isinstance(reply, Reply)
        info = _value(reply)
        assert isinstance(info, SessionInfo)
        self.info, self.ident, self.config_report = info, info.ident, info.config_report
        self.ring = TelemetryRing(ring_path)
        self.alive = True
        threading.Thread(target=self._receive, name="engine-receiver", daemon=True).start()
        return info

    def close(self, timeout_s: float = CLOSE_TIMEOUT_S) -> CloseInfo | None:
        """End the session: a running test is stopped (the fin returns to rest), the fin
        disarmed, the recording completed; the engine then exits."""
        if self.closed_info is not None or self.process is None:
            return self.closed_info
        info: CloseInfo | None = None
        if self.alive:
            try:
                info = self.call("close", timeout_s=timeout_s)
            except LinkError as error:
                info = CloseInfo(None, self.info.session_path if self.info else None, str(error))
        self.closed_info = info
        try:
            self.process.wait(10.0)
        except subprocess.TimeoutExpired:
            self._kill()
        if self.channel is not None:
            self.channel.close()
        return info

    def _kill(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.kill()
            self.process.wait(5.0)
        if self.channel is not None:
            self.channel.close()

    def check_alive(self) -> None:
        """LinkError if the engine process has ended (crashed, killed); KeyboardInterrupt if
        the client was interrupted (a loop of the caller's own calls this between waits)."""
        if self.interrupt.is_set():
            raise KeyboardInterrupt
        if not self.alive:
            raise LinkError(f"the link engine ended: {self.ended or 'not open'}")

    # ------------------------------------------------------------------ calls

    def send(self, op: str, *, with_progress: bool = False, **args: Any) -> tuple[int, _Call]:
        if not self.alive:
            raise LinkError(f"the link engine ended: {self.ended or 'not open'}")
        assert self.channel is not None
        call = _Call(with_progress)
        request_id = next(self._ids)
        with self._calls_lock:
            self._calls[request_id] = call
        try:
            self.channel.send(Request(request_id, op, args))
        except OSError as error:
            with self._calls_lock:
                self._calls.pop(request_id, None)
            raise LinkError(f"the link engine is gone: {error}") from error
        return request_id, call

    def call(self, op: str, *, timeout_s: float | None = CALL_TIMEOUT_S, **args: Any) -> Any:
        return self.send_now(op, timeout_s=timeout_s, **args)()

    def send_now(
        self, op: str, *, timeout_s: float | None = CALL_TIMEOUT_S, **args: Any
    ) -> Callable[[], Any]:
        """Send ``op`` now, without waiting (a key handler's command goes out, and is recorded,
        as the key is pressed); the function returned waits for its reply (in a worker)."""
        _id, call = self.send(op, **args)
        return lambda: call.result(timeout_s, op, None if op == "close" else self.interrupt)

    def estop(self, operator: str = "") -> _Call:
        """Send E-STOP now and return at once; ``result()`` of the call is the EStopAck."""
        _id, call = self.send("estop", requested_ns=time.monotonic_ns(), operator=operator)
        return call

    def run(self, order: RunOrder, progress: Callable[[float], None] | None = None) -> RunResult:
        """Run one test in the engine; ``progress(fraction)`` is called in this thread. A
        progress callback that raises TestStopped stops the test (the fin returns to rest)."""
        _id, call = self.send("run", with_progress=True, order=order)
        assert call.progress is not None
        stopping = False
        while True:
            if self.interrupt.is_set():
                raise KeyboardInterrupt  # closing the session stops the test
            try:
                item = call.progress.get(timeout=POLL_S)
            except queue.Empty:
                continue
            if isinstance(item, Reply):
                return _value(item)
            if progress is not None and not stopping:
                try:
                    progress(item.fraction)
                except TestStopped as error:
                    stopping = True
                    self.send("stop", reason=str(error) or "stopped by the operator")

    # ------------------------------------------------------------------ receiving

    def _receive(self) -> None:
        assert self.channel is not None
        while True:
            try:
                message = self.channel.recv()
            except (EOFError, OSError):
                break
            if isinstance(message, Reply):
                with self._calls_lock:
                    call = self._calls.pop(message.id, None)
                if call is not None:
                    call.set(message)
            elif isinstance(message, Progress):
                with self._calls_lock:
                    call = self._calls.get(message.id)
                if call is not None and call.progress is not None:
                    call.progress.put(message)
            elif isinstance(message, Status):
                self._mirror(message)
            elif isinstance(message, Event) and self.on_event is not None:
                try:
                    self.on_event(message.kind, message.text)
                except Exception:  # a display callback must never stop the receiver
                    pass
        self.alive = False
        self.ended = self._why_ended()
        error = RemoteError.of(LinkError(f"the link engine ended: {self.ended}"))
        with self._calls_lock:
            calls, self._calls = list(self._calls.values()), {}
        for call in calls:
            call.set(Reply(0, error=error))
        with self._status_changed:
            self._status_changed.notify_all()

    def _mirror(self, status: Status) -> None:
        self.faults.extend(status.new_faults)
        self.naks.extend(status.new_naks)
        if status.health is not None:
            self.health = status.health
        if status.config_report is not None:
            self.config_report = status.config_report
        if status.ident is not None:
            self.ident = status.ident
        self.status = status
        with self._status_changed:
            self._status_changed.notify_all()
        if self.on_status is not None:
            try:
                self.on_status(status)
            except Exception:
                pass

    def wait_for_status(self, condition: Callable[[Status], bool], timeout_s: float) -> Status:
        """Block until a status satisfies ``condition``; LinkError on timeout or engine end."""
        deadline = time.monotonic() + timeout_s
        with self._status_changed:
            while True:
                status = self.status
                if status is not None and condition(status):
                    return status
                if not self.alive:
                    raise LinkError(f"the link engine ended: {self.ended}")
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise LinkError(f"no such link status within {timeout_s:g} s")
                self._status_changed.wait(remaining)

    def _drain_stderr(self) -> None:
        assert self.process is not None and self.process.stderr is not None
        for raw in self.process.stderr:
            line = raw.decode(errors="replace").rstrip()
            self.stderr_tail = [*self.stderr_tail[-(STDERR_TAIL_LINES - 1) :], line]

    def _why_ended(self) -> str:
        process = self.process
        code = None
        if process is not None:
            try:
                code = process.wait(2.0)
            except subprocess.TimeoutExpired:
                code = None
        tail = "\n".join(self.stderr_tail[-10:])
        return f"exit code {code}" + (f": {tail}" if tail else "")


def _engine_environment() -> dict[str, str]:
    """The engine imports this very ``bench``, even when it is not installed (a checkout)."""
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [root, env.get("PYTHONPATH", "")]))
    return env


class RemoteHealth:
    """``link.health.last`` as the UI reads it: the latest health published by the engine."""

    def __init__(self, client: EngineClient) -> None:
        self._client = client

    @property
    def last(self) -> dict[str, Any]:
        return self._client.health


class RemoteLink:
    """The client's view of the link that runs in the engine process: the OBC's identity,
    state, faults, NAKs, health and configuration as last reported, the telemetry ring, and
    the commands an operator gives (each one a request to the engine)."""

    def __init__(self, client: EngineClient) -> None:
        assert client.info is not None
        self.client = client
        self.info = client.info
        self.port = client.info.port
        self.lockstep = client.info.lockstep
        self.emulated = client.info.emulated
        self.time_scale = client.info.time_scale
        self.health = RemoteHealth(client)

    # ------------------------------------------------------------------ state

    @property
    def ident(self) -> p.Ident:
        assert self.client.ident is not None
        return self.client.ident

    @property
    def config_report(self) -> p.ConfigReport | None:
        return self.client.config_report

    @property
    def _status(self) -> Status | None:
        return self.client.status

    @property
    def state(self) -> p.ObcState | int:
        status = self._status
        value = status.state if status is not None else int(p.ObcState.DISARMED)
        try:
            return p.ObcState(value)
        except ValueError:
            return value

    @property
    def connected(self) -> bool:
        status = self._status
        return self.client.alive and (status.connected if status is not None else True)

    @property
    def disconnects(self) -> int:
        status = self._status
        return status.disconnects if status is not None else 0

    @property
    def estop_latched(self) -> bool:
        status = self._status
        return status.estop_latched if status is not None else False

    @property
    def running(self) -> str:
        status = self._status
        return status.running if status is not None else ""

    @property
    def recording_error(self) -> str:
        """Why the recording stopped ("" while it records; the engine's end stops it too)."""
        if not self.client.alive and self.client.ended:
            return f"the link engine ended ({self.client.ended}): the file is incomplete"
        status = self._status
        return status.recording_error if status is not None else ""

    @property
    def recording_messages(self) -> int:
        """MCAP messages written to the session file so far (batches count once)."""
        status = self._status
        return status.recording_messages if status is not None else 0

    @property
    def tx_commands(self) -> int:
        status = self._status
        return status.tx_commands if status is not None else 0

    @property
    def faults(self) -> list[p.Fault]:
        return self.client.faults

    @property
    def nak_log(self) -> list[p.Nak]:
        return self.client.naks

    @property
    def last_tick(self) -> int:
        ring = self.client.ring
        return ring.last_tick if ring is not None else -1

    @property
    def epoch(self) -> int:
        ring = self.client.ring
        return ring.epoch if ring is not None else 0

    @property
    def obc_ticks_elapsed(self) -> int:
        ring = self.client.ring
        return ring.obc_ticks_elapsed if ring is not None else 0

    def obc_time_ns(self) -> int:
        return max(self.last_tick, 0) * (1_000_000_000 // self.ident.tick_rate_hz)

    def telemetry_since(self, cursor: int) -> tuple[int, np.ndarray]:
        """The telemetry rows (``bench.engine.ring.ROW_COLUMNS``) since ``cursor``."""
        ring = self.client.ring
        if ring is None:
            return cursor, np.empty((0, 10), dtype=np.int64)
        return ring.read_since(cursor)

    # ------------------------------------------------------------------ commands

    def configure(self, config: p.Config) -> p.ConfigReport:
        report = self.client.call("configure", config=config)
        self.client.config_report = report
        return report

    def get_config(self) -> p.ConfigReport:
        report = self.client.call("get_config")
        self.client.config_report = report
        return report

    def estop(self, operator: str = "") -> _Call:
        """E-STOP, sent now; the returned call's ``result(timeout)`` is the EStopAck."""
        return self.client.estop(operator)

    def stop(self, reason: str = "stopped by the operator", operator: str = "") -> str:
        """Stop a running test: the fin returns to rest, then DISARM."""
        return self.send_stop(reason, operator)()

    def send_stop(
        self, reason: str = "stopped by the operator", operator: str = ""
    ) -> Callable[[], str]:
        """``stop``, sent now; the function returned waits for the reply."""
        return self.client.send_now("stop", reason=reason, operator=operator)

    def reset(self, operator: str = "") -> str:
        """Release a latched e-stop or a fault (DISARM): the operator's decision."""
        return self.send_reset(operator)()

    def send_reset(self, operator: str = "") -> Callable[[], str]:
        """``reset``, sent now; the function returned waits for the reply."""
        return self.client.send_now("reset", operator=operator)

    def set_free_run(self, mode: str | None) -> None:
        self.client.call("free_run", mode=mode)

    def counters(self) -> p.LinkCounters:
        return self.client.call("counters")


__all__ = ["EStopAck", "EngineClient", "RemoteLink"]
