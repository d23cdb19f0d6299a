"""The OBC link: the port, the handshake, one reader thread, commands and their replies,
heartbeats, link health, reconnection and OBC restarts.

It runs inside the link engine process (``bench.engine``), never in a UI or CLI process. Data
flow: the reader thread turns bytes into messages and fans them out to the recorder (which only
enqueues: it never blocks the reader), to telemetry listeners (the engine's shared-memory ring),
to captures read by the test thread, and to command waiters. Writes go through one lock.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, ParamSpec, Protocol

import serial

import protocol as p
from bench.errors import (
    CommandRefusedError,
    LinkError,
    LinkTimeoutError,
    ObcRestartedError,
    PortBusyError,
    ProtocolVersionError,
    SetpointLimitError,
    UsageError,
)
from bench.health import ClockEstimator, LinkHealth
from bench.telemetry import RawRows, frame_rows
from protocol import can as pcan

_P = ParamSpec("_P")

DEFAULT_BAUD = 921_600
HANDSHAKE_TIMEOUT_S = 1.0
HANDSHAKE_ATTEMPTS = 3
COMMAND_TIMEOUT_S = 1.0  # the whole wait for a reply, its repeats included
# A request whose frame or reply was lost on the line is sent again (a new seq) after each
# 1/COMMAND_ATTEMPTS of the timeout, if repeating it changes nothing (SPEC 8, "PC")
COMMAND_ATTEMPTS = 4
HEARTBEAT_PERIOD_S = 0.05
HEALTH_PERIOD_S = 1.0
RECONNECT_PERIOD_S = 0.25
READ_SIZE = 4096
MAX_TIME_SCALE = 10.0
# ... and the slowest: the link's timeouts are host time (a reply within a second, telemetry
# every 2 ms of OBC time), and at 0.01 a test already streams hundreds of late setpoints
MIN_TIME_SCALE = 0.1
# Free-running a lockstep OBC (record, monitor, the UI while idle): a grant lets it run this far
# past the latest telemetry received (95 ms, under the 100 ms watchdog) ...
FREE_RUN_GRANT_TICKS = 190
# ... and, running as fast as it can, a new grant goes out as soon as fewer than this many
# ticks are left, from the reader thread, so the OBC never waits for a heartbeat period
FREE_RUN_REFILL_TICKS = 130
FREE_RUN_MODES = (None, "paced", "fast")  # off; about real time; as fast as the OBC can
# A tick that goes back, or after a reconnect falls short of where the outage should have
# brought a real-time OBC by more than this, means the OBC restarted
RESTART_SLACK_S = 1.0
# Lockstep: a wait for telemetry that has seen none for this long grants the ticks again (the
# SETPOINT or HEARTBEAT that allowed them may have been lost on the line)
LOCKSTEP_REGRANT_S = 0.1


# one frame decoded from a read, as protocol.StreamDecoder.feed_frames_at gives it: (seq,
# msg_type, message or None if malformed, stream offset of its first byte, payload length)
DecodedFrame = tuple[int, int, Any, int, int]


def time_scale_problem(time_scale: float) -> str | None:
    """Why an emulator at ``time_scale`` OBC seconds per host second cannot be run in real
    time (the reason, to follow "speed X is"), or None."""
    if time_scale > MAX_TIME_SCALE:
        return (
            "beyond what a real-time link can keep fed (the OBC watchdog is 100 ms of OBC "
            f"time); use at most {MAX_TIME_SCALE:g}, or --lockstep"
        )
    if not time_scale >= MIN_TIME_SCALE:
        return (
            "too slow for the link's timeouts, which are host time (a reply within 1 s, "
            f"telemetry every 2 ms of OBC time): use at least {MIN_TIME_SCALE:g}"
        )
    return None


class Sink(Protocol):
    """What the link feeds (the recorder, ``bench.sessionfile.writer.Recorder``, implements it).
    Called from the reader thread and the sending threads; must not block. A call that raises
    stops the recording (``Link.sink_error``), never the link."""

    def write_rx(
        self,
        data: bytes,
        log_time_ns: int,
        host_time_ns: int,
        *,
        stream_offset: int,
        frames: Sequence[DecodedFrame],
    ) -> None:
        """One read of the port: its bytes, where they start in the received stream, and the
        frames decoded from it (telemetry included: the link records it no other way)."""

    def write_telemetry(self, msg: Any, host_time_ns: int, *, seq: int = 0) -> None:
        """A telemetry frame whose bytes went to :meth:`write_rx` in reads that did not decode
        it (a frame released by the decoder's frame timeout)."""

    def write_raw(self, direction: str, data: bytes, log_time_ns: int, host_time_ns: int) -> None:
        """Bytes written to the port (``"tx"``), one call per write but SETPOINT frames."""

    def write_can(self, frames: Sequence[tuple[bool, Any]], log_time_ns: int) -> None:
        """CAN frames sent and received (a CAN link only): ``(received, can.Message)`` in
        order of their timestamps (host time, s)."""

    def write_reply(self, msg: Any, log_time_ns: int, host_time_ns: int) -> None: ...  # ACK..
    def write_status(self, msg: Any, host_time_ns: int) -> None: ...
    def write_health(self, stats: dict[str, Any], log_time_ns: int, host_time_ns: int) -> None: ...
    def write_setpoint(
        self, setpoint: p.Setpoint, seq: int, log_time_ns: int, host_time_ns: int
    ) -> None: ...
    def write_command(
        self, name: str, fields: dict[str, Any], seq: int, log_time_ns: int, host_time_ns: int
    ) -> None: ...
    def write_event(
        self, kind: str, text: str, log_time_ns: int, host_time_ns: int, **fields: Any
    ) -> None: ...
    def mark_gap(self, start_log_time_ns: int, end_log_time_ns: int, reason: str) -> None: ...


@dataclass(eq=False)
class PendingReply:
    """A request sent, its reply to come (matched by the reader thread)."""

    matches: Callable[[Any, int], bool]  # (received message, seq of the request frame)
    request: Any = None
    seqs: list[int] = field(default_factory=list)  # every frame sent for it (repeats too)
    done: threading.Event = field(default_factory=threading.Event)
    reply: Any = None
    reply_monotonic_ns: int = 0  # when the reader thread matched the reply
    description: str = ""  # what is awaited, for the timeout error (default: the request)

    def answered_by(self, msg: Any) -> bool:
        return any(self.matches(msg, seq) for seq in self.seqs) or (
            not self.seqs and self.matches(msg, -1)
        )

    def wait(self, timeout_s: float = COMMAND_TIMEOUT_S, *, check_nak: bool = True) -> Any:
        """The reply; LinkTimeoutError if none within ``timeout_s``, CommandRefusedError for a
        NAK (with ``check_nak``)."""
        if not self.done.wait(timeout_s):
            raise self.timeout_error(timeout_s)
        return self.result(check_nak=check_nak)

    def timeout_error(self, waited_s: float) -> LinkTimeoutError:
        name = self.description or type(self.request).__name__
        sent = f", sent {len(self.seqs)} times" if len(self.seqs) > 1 else ""
        return LinkTimeoutError(f"no answer from the OBC to {name} within {waited_s:.1f} s{sent}")

    def result(self, *, check_nak: bool = True) -> Any:
        """The reply received (``done`` is set); CommandRefusedError for a NAK."""
        name = type(self.request).__name__
        reply = self.reply
        if check_nak and isinstance(reply, p.Nak):
            raise CommandRefusedError(
                f"the OBC refused {name}: {p.enum_name(p.NakCode, reply.code).lower()}"
                f" (detail {reply.detail})",
                reply.code,
                reply.detail,
            )
        return reply


class Transport(Protocol):
    """What the link uses of an open port: a pyserial object (:func:`open_port`), or a test's
    in-process fake. ``read`` returns within a short timeout (b"" if nothing came) and, like
    ``write``, ``in_waiting`` and ``close``, raises ``serial.SerialException`` or OSError when
    the port is gone."""

    @property
    def in_waiting(self) -> int: ...
    def read(self, size: int = 1) -> bytes: ...
    def write(self, data: bytes, /) -> int | None: ...
    def close(self) -> None: ...


def is_can_port(port: str) -> bool:
    """Whether ``port`` names a CAN bus (``can:INTERFACE:CHANNEL[@BITRATE]``, bench.canport)."""
    return port.startswith("can:")


# opens a port for ``Link(port, baud)``: the first open and every reconnect attempt; raises
# LinkError (PortBusyError) when it cannot, as :func:`open_port` does
PortOpener = Callable[[str, int], Transport]


class Capture:
    """Telemetry collected by the reader thread between ``start`` and ``stop``: its samples
    as compact rows (``rows.columns()``, ``rows.table(start)`` while it runs)."""

    def __init__(self) -> None:
        self.rows = RawRows()


def open_port(port: str, baud: int) -> Transport:
    """Open a device path or pyserial URL exclusively, with clear errors. ``socket://HOST:PORT``
    opens a raw TCP connection (``bench.transport.TcpPort``: pyserial's own handler cannot
    say how many bytes wait); ``can:INTERFACE:CHANNEL[@BITRATE]`` a python-can bus with the
    CAN mapping (``bench.canport.CanPort``; ``baud`` is not used); ``rfc2217://`` and the rest
    go to pyserial (``rfc2217://`` through ``bench.serialurl.rfc2217``)."""
    handle: Any
    try:
        if is_can_port(port):
            from bench.canport import CanPort, spec_of_port

            handle = CanPort(spec_of_port(port))
        elif port.startswith("socket://"):
            from bench.transport import TcpPort

            handle = TcpPort(port)
        elif port.startswith("rfc2217://"):  # its client has no write timeout, no lock
            from bench.serialurl.rfc2217 import Serial as Rfc2217Serial

            handle = Rfc2217Serial(port, baudrate=baud, timeout=0.02)
        else:
            handle = serial.serial_for_url(
                port, baudrate=baud, timeout=0.02, write_timeout=1.0, exclusive=True
            )
    except serial.SerialException as error:
        text = str(error)
        if "lock" in text.lower() or "busy" in text.lower():
            raise PortBusyError(
                f"port {port} is in use by another program (another bench?): {text}"
            ) from error
        where = f"CAN bus {port.removeprefix('can:')}" if is_can_port(port) else f"port {port}"
        raise LinkError(f"cannot open {where}: {text}") from error
    except (ValueError, NotImplementedError) as error:
        raise LinkError(f"bad port or baud rate {port!r} @ {baud}: {error}") from error
    try:
        handle.reset_input_buffer()
    except (serial.SerialException, OSError, NotImplementedError):
        pass
    return handle


class Link:
    """One session with an OBC. Use as a context manager; ``close()`` is idempotent.

    ``port_opener(port, baud)`` opens the port, at ``open()`` and at every reconnect attempt
    (default :func:`open_port`; the tests' in-process fake OBC passes its own)."""

    def __init__(
        self,
        port: str,
        baud: int = DEFAULT_BAUD,
        *,
        profile: p.TelemetryProfile = p.TelemetryProfile.STANDARD,
        sink: Sink | None = None,
        reconnect: bool = True,
        on_event: Callable[[str, str], None] | None = None,
        time_scale: float = 1.0,
        port_opener: PortOpener = open_port,
    ) -> None:
        self.port = port
        self.port_opener = port_opener
        self.baud = baud
        self.check_budget(profile)  # LinkBudgetError before the port is touched
        self.profile = profile
        self.sink = sink
        self.reconnect_enabled = reconnect
        # OBC seconds per host second, when known (an emulator at --speed X): heartbeats and
        # the setpoint lead are scaled so that the OBC's watchdog (OBC time) stays fed
        if problem := time_scale_problem(time_scale):
            raise UsageError(f"--speed {time_scale:g} is {problem}")
        self.time_scale = time_scale
        self.on_event = on_event
        self.encoder = p.FrameEncoder()
        self.decoder = p.StreamDecoder()
        self.ident: p.Ident | None = None
        self.config_report: p.ConfigReport | None = None
        self.obc_counters: p.LinkCounters | None = None
        self.state: p.ObcState | int = p.ObcState.DISARMED  # a number from a newer OBC
        self.faults: list[p.Fault] = []
        self.nak_log: list[p.Nak] = []
        self.last_tick = -1  # tick of the latest telemetry frame
        self.latest_obc_tick = -1  # latest tick in any message (STATUS carries it on ARM)
        self._last_telemetry: p.Telemetry | p.TelemetryFull | None = None
        # the OBC's restarts: ``epoch`` counts them (a wait for a tick of an earlier epoch ends
        # with ObcRestartedError); ``obc_ticks_elapsed`` sums OBC time across them
        self.epoch = 0
        self.obc_ticks_elapsed = 0
        self.free_run: str | None = None  # one of FREE_RUN_MODES (lockstep only)
        self._granted_tick = 0  # free-run: the tick the OBC may run to
        self._pace: tuple[float, int] = (0.0, 0)  # paced free-run: (monotonic s, tick) origin
        self.health = LinkHealth()
        self.health_sources: list[Callable[[], dict[str, Any]]] = []  # merged into health
        self.clock = ClockEstimator()
        self.tick_ns = 500_000  # one 2 kHz tick until IDENT says otherwise
        # called from the reader thread for every telemetry frame; must not block
        self.telemetry_listeners: list[Callable[[Any, int], None]] = []
        self.connected = False
        self.disconnects = 0
        self._outage: tuple[int, float] | None = None  # (tick, monotonic s) when the link went
        self.tx_commands = 0  # frames sent other than HEARTBEAT and SETPOINT
        self.command_repeats = 0  # requests sent again for want of an answer (lossy line)
        self.lockstep_regrants = 0  # lockstep grants sent again for want of telemetry
        self._serial: Transport | None = None
        self._lower_totals: dict[str, int] = {}  # counters of CAN ports closed (reconnects)
        self._write_lock = threading.Lock()
        self._health_lock = threading.Lock()
        self._state_lock = threading.Lock()
        self._telemetry_cond = threading.Condition()
        self._waiters: list[PendingReply] = []
        self._captures: list[Capture] = []
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._tx_frames = 0
        self._closed = False
        self.sink_error: Exception | None = None
        self.reader_error: Exception | None = None

    # ------------------------------------------------------------------ lifecycle

    def open(self) -> Link:
        self._serial = self.port_opener(self.port, self.baud)
        self.connected = True
        reader = threading.Thread(target=self._reader, name="obc-link-reader", daemon=True)
        reader.start()
        self._threads.append(reader)
        try:
            self.handshake()
        except BaseException:
            self.close()
            raise
        beat = threading.Thread(target=self._heartbeat, name="obc-heartbeat", daemon=True)
        beat.start()
        self._threads.append(beat)
        return self

    def __enter__(self) -> Link:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        for thread in self._threads:
            if thread is not threading.current_thread():
                thread.join(2.0)
        self._drop_port()
        self.connected = False

    def _drop_port(self) -> None:
        """Forget the port and close it (it may be gone already), never in the middle of a
        write: a writer sees either the open port or None (send). A lower transport's frames
        go to the recording and its counters into the link's totals first."""
        with self._write_lock:
            handle, self._serial = self._serial, None
            if handle is not None:
                self._record_lower_frames(handle)
                health = getattr(handle, "health", None)
                for name, value in (health() if health is not None else {}).items():
                    self._lower_totals[name] = self._lower_totals.get(name, 0) + value
                try:
                    handle.close()
                except (serial.SerialException, OSError):
                    pass

    # ------------------------------------------------------------------ handshake

    def handshake(self) -> p.Ident:
        """HELLO -> IDENT (retried), then GET_CONFIG -> CONFIG_REPORT."""
        for _attempt in range(HANDSHAKE_ATTEMPTS):
            try:
                reply = self.request(
                    p.Hello(),
                    lambda m, seq: (
                        isinstance(m, p.Ident) or (isinstance(m, p.Nak) and m.cmd_seq == seq)
                    ),
                    timeout_s=HANDSHAKE_TIMEOUT_S,
                    check_nak=False,
                )
            except LinkTimeoutError:
                continue
            if isinstance(reply, p.Nak):
                if reply.code == p.NakCode.VERSION:
                    raise ProtocolVersionError(
                        f"the OBC on {self.port} speaks protocol {reply.detail}.x, this bench "
                        f"{p.PROTOCOL_MAJOR}.{p.PROTOCOL_MINOR}: incompatible major version"
                    )
                raise LinkError(f"the OBC refused HELLO: {p.enum_name(p.NakCode, reply.code)}")
            if reply.proto_major != p.PROTOCOL_MAJOR:
                raise ProtocolVersionError(
                    f"the OBC on {self.port} speaks protocol {reply.proto_major}."
                    f"{reply.proto_minor}, this bench {p.PROTOCOL_MAJOR}.{p.PROTOCOL_MINOR}"
                )
            self.ident = reply
            self.get_config()
            return reply
        line = (
            "on the bus, at its bit rate" if is_can_port(self.port) else f"and at {self.baud} baud"
        )
        raise LinkTimeoutError(
            f"no IDENT from {self.port} within {HANDSHAKE_ATTEMPTS} x {HANDSHAKE_TIMEOUT_S:.1f} s: "
            f"is an OBC connected, powered, {line}? "
            f"({self.decoder.counters.frames_accepted} valid frames, "
            f"{self.decoder.counters.bytes_discarded} bytes of noise received)"
        )

    def check_budget(self, profile: p.TelemetryProfile | int) -> None:
        """LinkBudgetError (CanBusLoadError on CAN) if ``profile`` does not fit the line: the
        serial port's baud rate, or the CAN bus's bit rate (SPEC 7, 11.4)."""
        if is_can_port(self.port):
            from bench.canport import spec_of_port

            pcan.check_can_profile_fits(profile, spec_of_port(self.port).budget_bitrate_bit_s)
        else:
            p.check_profile_fits(profile, self.baud)

    @property
    def lockstep(self) -> bool:
        return self.ident is not None and bool(self.ident.capabilities & p.Capability.LOCKSTEP)

    @property
    def emulated(self) -> bool:
        return self.ident is not None and bool(self.ident.emulated)

    # ------------------------------------------------------------------ sending

    def obc_time_ns(self) -> int:
        """OBC time of the latest telemetry: the log time of host-side events."""
        return max(self.last_tick, 0) * self.tick_ns

    def set_free_run(self, mode: str | None) -> None:
        """Let a lockstep OBC run while no test streams: ``"paced"`` at about real time (the UI
        while idle), ``"fast"`` as fast as it can (``bench record``), None not at all."""
        if mode not in FREE_RUN_MODES:
            raise UsageError(f"free-run mode {mode!r}: one of {FREE_RUN_MODES}")
        tick = max(self.last_tick, self.latest_obc_tick, 0)
        self._pace = (time.monotonic(), tick)
        self.free_run = mode
        if mode == "fast" and self.lockstep and self.connected:
            self._grant(tick + FREE_RUN_GRANT_TICKS)

    def _grant(self, until_tick: int) -> None:
        """Lockstep: let the OBC run up to ``until_tick`` (a HEARTBEAT)."""
        self._granted_tick = until_tick
        try:
            self.send(p.Heartbeat(time.monotonic_ns() // 1000 & 0xFFFFFFFF, until_tick))
        except LinkError:
            pass  # the link is down: the reader reconnects, the heartbeat thread grants again

    def send(self, msg: Any, *, _waiter: PendingReply | None = None) -> int:
        """Frame and write one message; returns its sequence number.

        Refuses a SETPOINT beyond the +-10 deg fin limit whatever the OBC would accept."""
        if isinstance(msg, p.Setpoint) and abs(msg.ref_mdeg) > p.FIN_LIMIT_MDEG:
            raise SetpointLimitError(
                f"setpoint {msg.ref_deg:.3f} deg exceeds the fin limit +-{p.FIN_LIMIT_DEG:g} deg "
                f"by {abs(msg.ref_deg) - p.FIN_LIMIT_DEG:.3f} deg: not sent",
                limit="fin",
                value=abs(msg.ref_deg),
                limit_value=p.FIN_LIMIT_DEG,
                excess=abs(msg.ref_deg) - p.FIN_LIMIT_DEG,
            )
        if self.sink_error is not None and not isinstance(msg, (p.Disarm, p.EStop, p.Heartbeat)):
            raise self.sink_error
        with self._write_lock:
            handle = self._serial  # checked under the lock: the reader drops it on a disconnect
            if not self.connected or handle is None:
                raise LinkError(f"link to {self.port} is down")
            frame = self.encoder.encode(msg)
            seq = self.encoder.last_seq
            if _waiter is not None:
                # registered before the frame leaves, with the frame's own seq: no other
                # thread's frame can take that number, and no reply can arrive first
                with self._state_lock:
                    _waiter.seqs.append(seq)
                    if len(_waiter.seqs) == 1:
                        self._waiters.append(_waiter)
            host_ns = time.time_ns()
            try:
                handle.write(frame)
            except (serial.SerialException, OSError) as error:
                raise LinkError(f"write to {self.port} failed: {error}") from error
            self._tx_frames += 1
            if not isinstance(msg, (p.Heartbeat, p.Setpoint)):
                self.tx_commands += 1
        sink = self.sink
        if sink is not None:  # sent, but not recorded: the test stops at the next send
            log_ns = self.obc_time_ns()
            if isinstance(msg, p.Setpoint):
                # the frame's bytes are re-created from the setpoint record
                self._record(sink.write_setpoint, msg, seq, log_ns, host_ns)
            elif self._record(sink.write_raw, "tx", frame, log_ns, host_ns) and not isinstance(
                msg, p.Heartbeat
            ):
                name = type(msg).__name__
                self._record(sink.write_command, name, _fields(msg), seq, log_ns, host_ns)
        return seq

    def send_request(self, msg: Any, matches: Callable[[Any, int], bool]) -> PendingReply:
        """Send ``msg`` and return at once; the reply is the first received message that
        ``matches(message, seq_of_msg)`` (``PendingReply.wait``)."""
        pending = PendingReply(matches, msg)
        try:
            self.send(msg, _waiter=pending)
        except BaseException:
            self.forget(pending)
            raise
        return pending

    def forget(self, pending: PendingReply) -> None:
        """Stop waiting for ``pending``'s reply (it timed out); a matched one is gone already."""
        with self._state_lock:
            if pending in self._waiters:
                self._waiters.remove(pending)

    def request(
        self,
        msg: Any,
        matches: Callable[[Any, int], bool],
        *,
        timeout_s: float = COMMAND_TIMEOUT_S,
        check_nak: bool = True,
    ) -> Any:
        """Send ``msg`` and wait for the first received message that ``matches(message,
        seq_of_msg)``, sending it again meanwhile where that is safe (:meth:`repeatable`)."""
        pending = self.send_request(msg, matches)
        try:
            return self.await_reply(pending, timeout_s=timeout_s, check_nak=check_nak)
        finally:
            self.forget(pending)

    def repeatable(self, msg: Any) -> bool:
        """Whether sending ``msg`` twice has the effect of sending it once (SPEC 8): CONFIG
        (the same configuration), DISARM, ESTOP and the queries; ARM only to an OBC of 1.1 or
        later (a 1.0 OBC may re-arm: a new reference). Never a SETPOINT or WAVEFORM (a repeat
        restarts the generator)."""
        if isinstance(msg, (p.Config, p.GetConfig, p.GetCounters, p.Disarm, p.EStop)):
            return True
        return isinstance(msg, p.Arm) and self.ident is not None and self.ident.proto_minor >= 1

    def await_reply(
        self,
        pending: PendingReply,
        *,
        timeout_s: float = COMMAND_TIMEOUT_S,
        check_nak: bool = True,
        attempts: int = COMMAND_ATTEMPTS,
        resend: Callable[[], bool] | None = None,
    ) -> Any:
        """Wait for ``pending``'s reply for ``timeout_s`` in all. A repeatable request goes out
        again after each 1/``attempts`` of it, through ``resend`` if given (it sends the
        frame with ``send(msg, _waiter=pending)``, or returns False to stop the repeats); a
        reply to any of its frames answers it."""
        repeat = resend is not None or self.repeatable(pending.request)
        attempts = attempts if repeat else 1
        deadline = time.monotonic() + timeout_s
        for attempt in range(attempts):
            if attempt and repeat:
                try:
                    if resend is None:
                        self.resend(pending)
                    else:
                        repeat = resend()
                except LinkError:
                    pass  # the link is down: it may be back before the deadline
                if repeat:
                    self.command_repeats += 1
                    self._notify(
                        "repeat", f"{type(pending.request).__name__} sent again: no answer yet"
                    )
            share_s = (deadline - time.monotonic()) / (attempts - attempt)
            if pending.done.wait(max(share_s, 0.0)):
                return pending.result(check_nak=check_nak)
        raise pending.timeout_error(timeout_s)

    def resend(self, pending: PendingReply) -> bool:
        """Send ``pending``'s request again, a reply to either frame answering it."""
        self.send(pending.request, _waiter=pending)
        return True

    def command(self, msg: Any, *, timeout_s: float = COMMAND_TIMEOUT_S) -> p.Ack:
        """Send a command and wait for its ACK; NAK raises CommandRefusedError."""
        return self.request(msg, _answers_seq, timeout_s=timeout_s)

    def get_config(self) -> p.ConfigReport:
        report = self.request(p.GetConfig(), lambda m, _seq: isinstance(m, p.ConfigReport))
        self.config_report = report
        return report

    def configure(self, config: p.Config) -> p.ConfigReport:
        """Send CONFIG; returns the CONFIG_REPORT that follows its ACK."""
        if config.telemetry_profile != self.profile:
            self.check_budget(config.telemetry_profile)
        self.command(config)
        report = self.get_config()
        if report.config().payload() != config.payload():  # compared as sent: float32
            raise LinkError(f"the OBC reports a configuration other than the one sent: {report}")
        self.profile = p.TelemetryProfile(config.telemetry_profile)
        return report

    def expect(self, matches: Callable[[Any, int], bool]) -> PendingReply:
        """Wait for a message that no request of ours answers directly (``wait``, then
        ``forget`` it if it did not come)."""
        pending = PendingReply(matches)
        with self._state_lock:
            self._waiters.append(pending)
        return pending

    def arm(self) -> None:
        """ARM, and wait for its STATUS too (SPEC 8: "ACK, STATUS"): the tick it carries is
        where the OBC armed, which a stream's first setpoint is stamped from; in lockstep
        that makes the stream's start the same whatever the host's timing."""
        status = self.expect(
            lambda m, _seq: isinstance(m, p.Status) and m.state == p.ObcState.ARMED
        )
        status.description = "ARM (its STATUS)"
        repeats = COMMAND_ATTEMPTS - 1 if self.repeatable(p.Arm()) else 0
        share_s = COMMAND_TIMEOUT_S / (repeats + 1)
        try:
            self.command(p.Arm())
            for _repeat in range(repeats):
                if status.done.is_set() or status.done.wait(share_s):
                    break
                # the STATUS was lost on the line: a 1.1 OBC answers a repeat ARM with ACK and
                # STATUS and changes nothing else
                self.command_repeats += 1
                self.command(p.Arm())
            if not status.done.wait(share_s):
                raise status.timeout_error(COMMAND_TIMEOUT_S)
        finally:
            self.forget(status)

    def disarm(self) -> None:
        self.command(p.Disarm())

    def estop(self) -> None:
        self.command(p.EStop())

    def safe_disarm(self) -> bool:
        """Best effort DISARM (on Ctrl-C or errors): True if the OBC acknowledged it."""
        for _ in range(3):
            try:
                self.disarm()
                return True
            except (LinkError, CommandRefusedError):
                time.sleep(0.05)
        return False

    # ------------------------------------------------------------------ receiving

    def wait_for_tick(
        self,
        tick: int,
        timeout_s: float,
        *,
        epoch: int | None = None,
        grant_tick: int | None = None,
    ) -> int:
        """Block until telemetry reaches ``tick``; returns the latest tick. ``epoch``: the
        OBC epoch ``tick`` belongs to (default: the current one); if the OBC restarts
        meanwhile, ObcRestartedError. ``grant_tick``: what the frames sent let a lockstep OBC
        run to (ticks below it); the frame that allowed it may be lost on the line, so while
        the wait lasts it is granted again (a HEARTBEAT) every LOCKSTEP_REGRANT_S, with a
        GET_COUNTERS: the telemetry frame that showed the OBC at the grant may be the one lost,
        and a lockstep OBC sends no other until granted more, so its LINK_COUNTERS tell that it
        got there (:meth:`reached_tick`)."""
        epoch = self.epoch if epoch is None else epoch
        deadline = time.monotonic() + timeout_s
        regrant_at = time.monotonic() + LOCKSTEP_REGRANT_S
        while True:
            with self._telemetry_cond:
                if self.epoch != epoch:
                    raise ObcRestartedError(
                        f"the OBC restarted (its clock began again at tick {self.last_tick}) "
                        f"while the bench waited for tick {tick}"
                    )
                reached = self.reached_tick() if grant_tick is not None else self.last_tick
                if reached >= tick:
                    return reached
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise LinkTimeoutError(
                        f"telemetry stopped at tick {self.last_tick} (waiting for {tick})"
                    )
                self._telemetry_cond.wait(min(remaining, 0.1))
            if grant_tick is not None and self.lockstep and time.monotonic() >= regrant_at:
                regrant_at = time.monotonic() + LOCKSTEP_REGRANT_S
                try:
                    self.send(p.Heartbeat(0, grant_tick))
                    self.send(p.GetCounters())
                    self.lockstep_regrants += 1
                except LinkError:
                    pass  # the link is down: the wait runs on to its deadline

    def reached_tick(self) -> int:
        """The OBC tick the bench knows was reached: the last telemetry's; in lockstep, also
        any other message's (a LINK_COUNTERS), since a telemetry frame lost on the line is not
        followed by another until the OBC is granted more."""
        if self.lockstep:
            return max(self.last_tick, self.latest_obc_tick)
        return self.last_tick

    def wait_connected(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` for a lost link to come back (True if it is up)."""
        deadline = time.monotonic() + timeout_s
        while not self.connected and self.reconnect_enabled and not self._stop.is_set():
            if time.monotonic() >= deadline:
                break
            time.sleep(0.02)
        return self.connected

    def wait_for_telemetry(
        self,
        after_tick: int,
        timeout_s: float,
        *,
        epoch: int | None = None,
        grant_tick: int | None = None,
    ) -> int:
        return self.wait_for_tick(after_tick + 1, timeout_s, epoch=epoch, grant_tick=grant_tick)

    def start_capture(self) -> Capture:
        capture = Capture()
        with self._state_lock:
            self._captures.append(capture)
        return capture

    def stop_capture(self, capture: Capture) -> Capture:
        with self._state_lock:
            if capture in self._captures:
                self._captures.remove(capture)
        return capture

    def _dispatch(self, msg: Any, host_ns: int) -> None:
        if isinstance(msg, (p.Telemetry, p.TelemetryFull)):
            tick = msg.tick
            previous = self.last_tick
            restarted = self._restarted(previous, tick)
            if restarted:  # before the state: a stream sees the restart, not a disarm
                with self._telemetry_cond:
                    self.epoch += 1
                    self.latest_obc_tick = tick
                    self._granted_tick = 0
                self.clock.reset()
            self.clock.add(tick, host_ns)
            state = p.enum_or_int(p.ObcState, msg.state)
            self._last_telemetry = msg
            if state != self.state:
                self.state = state
                self._notify("state", p.enum_name(p.ObcState, state))
            with self._state_lock:
                if self._captures:
                    rows = frame_rows(msg, host_ns)
                    for capture in self._captures:
                        capture.rows.add(rows)
            with self._telemetry_cond:
                if restarted:
                    self.obc_ticks_elapsed += max(tick, 0)
                elif previous >= 0:
                    self.obc_ticks_elapsed += (tick - previous) & 0xFFFFFFFF
                self.last_tick = tick
                if tick > self.latest_obc_tick:
                    self.latest_obc_tick = tick
                self._outage = None  # telemetry since the loss: its state, epoch, ref are set
                self._telemetry_cond.notify_all()
            for listener in self.telemetry_listeners:
                try:
                    listener(msg, host_ns)
                except Exception as error:  # a listener must never stop the reader
                    self._notify("reader", f"telemetry listener failed: {error!r}")
            if restarted:
                self._on_restart(previous, tick, host_ns)
            if (
                self.free_run == "fast"
                and self.lockstep
                and tick + FREE_RUN_REFILL_TICKS >= self._granted_tick
            ):
                self._grant(tick + FREE_RUN_GRANT_TICKS)
            return
        log_ns = self.obc_time_ns()
        message_tick: int | None = getattr(msg, "tick", None)
        if message_tick is not None and message_tick > self.latest_obc_tick:
            self.latest_obc_tick = message_tick
        if isinstance(msg, (p.Status, p.Fault)):
            if isinstance(msg, p.Fault):
                self.faults.append(msg)
                self._notify(
                    "fault", f"OBC fault {p.enum_name(p.FaultCode, msg.code)} at tick {msg.tick}"
                )
            else:
                self.state = p.enum_or_int(p.ObcState, msg.state)
                self._notify("state", p.enum_name(p.ObcState, msg.state))
            if (sink := self.sink) is not None:
                self._record(sink.write_status, msg, host_ns)
        elif isinstance(msg, p.LinkCounters):
            self.obc_counters = msg
            if (sink := self.sink) is not None:
                self._record(sink.write_status, msg, host_ns)
        else:
            if isinstance(msg, p.Nak):
                self.nak_log.append(msg)
                self._notify("nak", p.enum_name(p.MsgType, msg.cmd_type))
            elif isinstance(msg, p.Ack) and msg.cmd_type == p.MsgType.ARM:
                self.state = p.ObcState.ARMED  # in stream order: a later FAULT still wins
            elif isinstance(msg, p.Ident):
                self.ident = msg  # also after a reconnect: the OBC may have restarted
                if msg.tick_rate_hz:
                    self.tick_ns = 1_000_000_000 // msg.tick_rate_hz
                    self.clock.tick_s = 1.0 / msg.tick_rate_hz
            elif isinstance(msg, p.ConfigReport):
                self.config_report = msg
                self._notify("config", f"configuration {msg.config_hash:08x}")
            if (sink := self.sink) is not None:
                self._record(sink.write_reply, msg, log_ns, host_ns)
        with self._state_lock:
            for waiter in self._waiters:
                if not waiter.done.is_set() and waiter.answered_by(msg):
                    waiter.reply = msg
                    waiter.reply_monotonic_ns = time.monotonic_ns()
                    waiter.done.set()
                    self._waiters.remove(waiter)
                    break

    @property
    def _latest_sample(self) -> p.Telemetry | p.TelemetrySample | None:
        """The latest control-loop sample telemetry brought (a full-rate frame's last)."""
        msg = self._last_telemetry
        return msg.samples[-1] if isinstance(msg, p.TelemetryFull) else msg

    @property
    def obc_ref_mdeg(self) -> int:
        """The reference the OBC applied, as its latest telemetry says (0 before any)."""
        sample = self._latest_sample
        return 0 if sample is None else sample.ref_mdeg

    @property
    def fin_pot_deg(self) -> float | None:
        """The fin angle the potentiometer gave in the latest telemetry, deg (None before any
        telemetry or IDENT)."""
        sample, ident = self._latest_sample, self.ident
        if sample is None or ident is None:
            return None
        return sample.pot_raw * ident.pot_deg_per_lsb

    def telemetry_since_loss(self) -> bool:
        """Whether telemetry has come since the link was last lost (True if it never was)."""
        return self._outage is None

    def _restarted(self, previous: int, tick: int) -> bool:
        """Whether telemetry at ``tick`` after ``previous`` means that the OBC restarted."""
        outage = self._outage  # cleared by _dispatch once the frame's state is known
        if previous < 0:
            return False
        back = (previous - tick) & 0xFFFFFFFF
        if 0 < back < (1 << 31):  # went back (a u32 wrap goes forward)
            return True
        if outage is None or self.lockstep:  # a lockstep OBC does not run while disconnected
            return False
        outage_ticks = (time.monotonic() - outage[1]) * (1e9 / self.tick_ns) * self.time_scale
        slack = RESTART_SLACK_S * 1e9 / self.tick_ns
        return ((tick - previous) & 0xFFFFFFFF) < outage_ticks - slack

    def _on_restart(self, previous: int, tick: int, host_ns: int) -> None:
        """Name the restart, mark it in the recording, and read the new OBC's configuration
        (it starts from its defaults) without holding up the reader."""
        text = f"the OBC restarted: its clock went from tick {previous} back to {tick}"
        self._notify("restart", text)
        at_ns = max(previous, 0) * self.tick_ns
        if (sink := self.sink) is not None:
            self._record(sink.write_event, "obc_restart", text, at_ns, host_ns, from_tick=previous)
        if (sink := self.sink) is not None:
            self._record(sink.mark_gap, at_ns, at_ns, text)

        def reread() -> None:
            try:
                self.get_config()
            except Exception as error:  # also a failed recording's error, which send raises
                self._notify("reader", f"configuration after the restart not read: {error}")

        threading.Thread(target=reread, name="obc-restart-config", daemon=True).start()

    def _notify(self, kind: str, text: str) -> None:
        if self.on_event is not None:
            try:
                self.on_event(kind, text)
            except Exception:  # a display callback must never kill the reader
                pass

    def _reader(self) -> None:
        try:
            self._read_loop()
        except Exception as error:  # a bug here must not leave heartbeats feeding the OBC
            self.reader_error = error
            self._notify("reader", f"link reader stopped: {error!r}")

    def _read_loop(self) -> None:
        next_health = time.monotonic() + HEALTH_PERIOD_S
        while not self._stop.is_set():
            handle = self._serial
            if handle is None:  # lost, and not reconnecting: idle (health is still published)
                self._stop.wait(RECONNECT_PERIOD_S)
            try:
                data = handle.read(max(1, min(handle.in_waiting, READ_SIZE))) if handle else b""
                if len(data) == 1 and handle is not None:
                    # woke on the first byte of a burst (a frame): take the rest with it, so
                    # reads stay frame-aligned and the recorder rebuilds whole frames
                    waiting = handle.in_waiting
                    if waiting:
                        data += handle.read(min(waiting, READ_SIZE))
            except (serial.SerialException, OSError, TypeError) as error:
                if self._stop.is_set():
                    return
                self._on_disconnect(str(error))
                continue
            host_ns = time.time_ns()
            now = time.monotonic()
            if handle is not None:
                self._record_lower_frames(handle)
            if data:
                log_ns = self.obc_time_ns()
                offset = self.decoder.bytes_fed
                frames = self.decoder.feed_frames_at(data, now)
                if (sink := self.sink) is not None:
                    self._record(
                        sink.write_rx, data, log_ns, host_ns, stream_offset=offset, frames=frames
                    )
                for _seq, _msg_type, msg, _offset, _length in frames:
                    if msg is not None:  # malformed frames are counted by the decoder
                        self._dispatch(msg, host_ns)
            # a false header that passed its check holds no frame up for long (SPEC 3): the
            # frames behind it are in reads recorded whole already, so their telemetry goes to
            # the file without a place in the received stream
            for seq, _msg_type, msg, _offset, _length in self.decoder.expire(now, 2):
                if msg is None:
                    continue
                if isinstance(msg, (p.Telemetry, p.TelemetryFull)):
                    if (sink := self.sink) is not None:
                        self._record(sink.write_telemetry, msg, host_ns, seq=seq)
                self._dispatch(msg, host_ns)
            if now >= next_health:
                next_health = now + HEALTH_PERIOD_S
                self.publish_health(host_ns)

    def _record_lower_frames(self, handle: Transport) -> None:
        """The frames of a transport below the framing (CAN), to the recording."""
        take = getattr(handle, "take_frames", None)
        if take is None:
            return
        frames = take()
        if frames and (sink := self.sink) is not None:
            self._record(sink.write_can, frames, self.obc_time_ns())

    def _lower_health(self) -> dict[str, Any]:
        """A lower transport's counters (CAN), summed over the ports of every reconnection."""
        handle = self._serial
        health = getattr(handle, "health", None)
        current = health() if health is not None else {}
        totals = dict(self._lower_totals)
        for name, value in current.items():
            totals[name] = totals.get(name, 0) + value
        return totals

    def _sink_failed(self, error: Exception) -> None:
        """Keep reading (the watchdog and the fin need the link) and stop recording; the next
        send() raises the error in the thread that runs the test."""
        if self.sink_error is None:
            self.sink_error = error
            self._notify("recording", f"recording failed: {error}")
        self.sink = None

    def _record(self, write: Callable[_P, None], /, *args: _P.args, **kwargs: _P.kwargs) -> bool:
        """``write(*args, **kwargs)``, a method of the sink the caller read (once: the session
        may detach it meanwhile); a failing sink stops the recording, never the caller (the
        reader thread, a sending thread). True if it was written."""
        try:
            write(*args, **kwargs)
        except Exception as error:
            self._sink_failed(error)
            return False
        return True

    def publish_health(self, host_ns: int | None = None) -> dict[str, Any]:
        """Link health now (the reader publishes it once a second; the session's end takes
        a last one, so that its counters are the closing ones): recorded, and returned."""
        host_ns = time.time_ns() if host_ns is None else host_ns
        with self._health_lock:
            return self._publish_health(host_ns)

    def _publish_health(self, host_ns: int) -> dict[str, Any]:
        stats = self.health.update(
            self.decoder.counters, self._tx_frames, self.obc_counters, self.clock, host_ns
        )
        stats["connected"] = self.connected
        stats["disconnects"] = self.disconnects
        stats["obc_restarts"] = self.epoch
        stats["command_repeats"] = self.command_repeats
        stats["lockstep_regrants"] = self.lockstep_regrants
        stats.update(self._lower_health())
        for source in self.health_sources:
            try:
                stats.update(source())
            except Exception as error:  # a health source must never stop the reader
                self._notify("reader", f"health source failed: {error!r}")
        self.health.last = stats
        log_ns = self.obc_time_ns()
        if (sink := self.sink) is not None:
            self._record(sink.write_health, stats, log_ns, host_ns)
        return stats

    def _on_disconnect(self, reason: str) -> None:
        """The port vanished: report, retry until it is back, re-handshake, mark the gap."""
        self.connected = False
        self.disconnects += 1
        if self._outage is None:  # else no telemetry since the last outage: it goes on
            self._outage = (self.last_tick, time.monotonic())
        gap_start_ns = self.obc_time_ns()
        gap_host_start_ns = time.time_ns()
        self._notify("disconnected", f"link to {self.port} lost: {reason}")
        lost_ns = time.time_ns()
        if (sink := self.sink) is not None:
            self._record(
                sink.write_event, "link_lost", reason, gap_start_ns, lost_ns, port=self.port
            )
        self._drop_port()
        if not self.reconnect_enabled:
            return
        while not self._stop.is_set():
            time.sleep(RECONNECT_PERIOD_S)
            try:
                handle = self.port_opener(self.port, self.baud)
            except LinkError:
                continue
            self.decoder.reset_sequence()
            self._serial = handle
            self.connected = True
            # whether the OBC restarted meanwhile, its first telemetry tells (_restarted)
            try:
                with self._write_lock:
                    handle.write(self.encoder.encode(p.Hello()))
            except (serial.SerialException, OSError):
                self.connected = False
                self._drop_port()  # an open port left behind would keep the next open busy
                continue
            self._notify("reconnected", f"link to {self.port} back")
            # the OBC clock of the new connection is not known yet (a restarted OBC starts
            # again from tick 0): the gap is marked at its start, with its host-time length
            lost_s = (time.time_ns() - gap_host_start_ns) / 1e9
            back_ns = time.time_ns()
            text = f"reconnected after {lost_s:.2f} s"
            if (sink := self.sink) is not None:
                self._record(
                    sink.write_event, "link_back", text, gap_start_ns, back_ns, outage_s=lost_s
                )
            gap = f"link lost for {lost_s:.2f} s: {reason}"
            if (sink := self.sink) is not None:
                self._record(sink.mark_gap, gap_start_ns, gap_start_ns, gap)
            return

    def _heartbeat(self) -> None:
        period_s = HEARTBEAT_PERIOD_S / self.time_scale
        reader = self._threads[0]
        while not self._stop.wait(period_s):
            if not self.connected:
                continue
            if not reader.is_alive():
                # nobody reads the OBC's answers any more: let its watchdog disarm the fin
                return
            until = 0
            if self.lockstep and self.free_run is not None:
                ceiling = max(self.last_tick, 0) + FREE_RUN_GRANT_TICKS
                if self.free_run == "paced":  # about real time: the origin plus the time since
                    start_s, start_tick = self._pace
                    ticks_per_s = 1e9 / self.tick_ns
                    paced = start_tick + round((time.monotonic() - start_s) * ticks_per_s)
                    if paced > ceiling:  # fell behind (a stall): do not catch up in a burst
                        self._pace = (time.monotonic(), max(self.last_tick, 0))
                    until = min(paced, ceiling)
                else:  # "fast": the reader grants; this only restarts a stalled exchange
                    until = ceiling
                self._granted_tick = max(self._granted_tick, until)
            try:
                self.send(p.Heartbeat(time.monotonic_ns() // 1000 & 0xFFFFFFFF, until))
            except LinkError:
                continue


def _answers_seq(msg: Any, seq: int) -> bool:
    return isinstance(msg, (p.Ack, p.Nak)) and msg.cmd_seq == seq


def _fields(msg: Any) -> dict[str, Any]:
    return {
        name: (value.hex() if isinstance(value, bytes) else value)
        for name, value in zip(msg._fields, msg, strict=True)
    }
