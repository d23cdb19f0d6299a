"""A fake serial port with a small scripted OBC at its far end, in process (in the spirit of
moteus's ``test/mock_serial.py`` and python-can's virtual bus).

``Link(..., port_opener=obc.open)`` opens it: each open is a :class:`FakePort`, the link's
``Transport``. The :class:`FakeObc` outlives the opens, as an OBC outlives its cable. What the
link writes is decoded (``protocol.StreamDecoder``) and answered at once, in the writing thread,
with frames of its own ``protocol.FrameEncoder``:

* HELLO -> IDENT (NAK VERSION if the majors differ), GET_CONFIG -> CONFIG_REPORT,
  CONFIG -> ACK + CONFIG_REPORT, ARM / DISARM / ESTOP -> ACK (+ FAULT) + STATUS on a change,
  WAVEFORM -> ACK, GET_COUNTERS -> LINK_COUNTERS, SETPOINT and HEARTBEAT -> nothing;
  ``script`` / ``nak`` replace an answer (a scripted NAK, a wrong IDENT, silence).

There is no clock and no thread: telemetry goes out only when the test asks for it
(``emit_telemetry``, ``run_to``), or, with ``auto_run`` (a lockstep OBC), as far as each
HEARTBEAT's ``lockstep_until_tick`` grants. Failures are injected by the test: replies dropped,
corrupted, held back and released (late or out of order), reads split into tiny pieces, reads or
writes that raise, a cable pull (the open port dies, opens are refused until ``plug_in``), opens
refused a number of times, an OBC restart (its clock back to 0), frames of unknown types and
messages with unknown enum values (``emit``, ``emit_frame``, ``emit_bytes``).

Everything the host sent is in ``received`` (``wait_for`` blocks, bounded, for a frame to come).
The fake imports ``protocol`` and the bench's error types only: it is not the emulator.
"""

from __future__ import annotations

import errno
import threading
from collections.abc import Callable
from typing import Any, NamedTuple

import serial

import protocol as p
from bench.errors import LinkError, PortBusyError

READ_TIMEOUT_S = 0.02  # the timeout open_port gives pyserial: a read returns b"" after it
WAIT_S = 2.0  # default bound of the waits

# an answer: the messages (or raw frames: bytes) sent back for one frame from the host
Answer = list[Any]
Handler = Callable[[Any, int], Answer | None]  # (message, seq) -> answer; None: the default


class Received(NamedTuple):
    """One frame the host sent, as the fake OBC decoded it."""

    connection: int  # which open of the port carried it (0: the first)
    seq: int
    msg: Any
    last_telemetry_tick: int  # the OBC's latest telemetry tick when it arrived (-1: none yet)


def _read_error() -> serial.SerialException:  # what pyserial raises for a vanished device
    return serial.SerialException(
        "device reports readiness to read but returned no data "
        "(device disconnected or multiple access on port?)"
    )


def _write_error() -> serial.SerialException:
    return serial.SerialException(f"write failed: {OSError(errno.EIO, 'Input/output error')}")


class FakePort:
    """One open of the fake port (the link's ``Transport``); pyserial's semantics: ``read``
    waits up to READ_TIMEOUT_S for data, a closed port raises SerialException, a port whose
    cable was pulled raises on every call."""

    def __init__(self, obc: FakeObc, number: int) -> None:
        self._obc = obc
        self.number = number
        self.rx = bytearray()  # OBC -> host bytes not read yet
        self.closed = False
        self.dead = False  # the cable was pulled while it was open

    @property
    def is_open(self) -> bool:
        return not self.closed

    def _check(self) -> None:
        if self.closed:
            raise serial.SerialException("Attempting to use a port that is not open")
        if self.dead:
            raise _read_error()

    @property
    def in_waiting(self) -> int:
        with self._obc._cond:
            self._check()
            return len(self.rx)

    def read(self, size: int = 1) -> bytes:
        obc = self._obc
        with obc._cond:
            self._check()
            if not self.rx and not obc._read_failures:
                obc._cond.wait_for(
                    lambda: self.rx or self.closed or self.dead or obc._read_failures,
                    READ_TIMEOUT_S,
                )
                self._check()
            if obc._read_failures:
                raise obc._read_failures.pop(0)
            n = min(size, len(self.rx))
            if obc.max_read is not None:
                n = min(n, obc.max_read)
            data = bytes(self.rx[:n])
            del self.rx[:n]
            return data

    def write(self, data: bytes) -> int:
        obc = self._obc
        with obc._cond:
            self._check()
            msg_type = data[3] if len(data) > 3 and data[:2] == p.SYNC else None
            for index, (only_type, error) in enumerate(obc._write_failures):
                if only_type is None or only_type == msg_type:
                    del obc._write_failures[index]
                    raise error
            obc._receive(self.number, bytes(data))
        return len(data)

    def close(self) -> None:
        with self._obc._cond:
            self.closed = True
            self._obc._cond.notify_all()

    def reset_input_buffer(self) -> None:
        with self._obc._cond:
            self._check()
            self.rx.clear()


class FakeObc:
    """A scripted OBC at the far end of a fake serial port. Thread-safe: the link's reader,
    heartbeat and test threads call it concurrently; one lock, never held while calling out."""

    def __init__(
        self,
        *,
        lockstep: bool = False,
        auto_run: bool | None = None,
        proto_major: int = p.PROTOCOL_MAJOR,
        proto_minor: int = p.PROTOCOL_MINOR,
        config: p.Config | None = None,
        tick_rate_hz: int = 2000,
        telemetry_rate_hz: int = 500,
    ) -> None:
        self._cond = threading.Condition(threading.RLock())
        self.lockstep = lockstep
        self.auto_run = lockstep if auto_run is None else auto_run  # run to each grant
        self.proto_major = proto_major
        self.default_config = config or p.Config()
        self.decimation = tick_rate_hz // telemetry_rate_hz
        caps = p.Capability.FULL_RATE | p.Capability.MPID | p.Capability.ENCODER_FEEDBACK
        if lockstep:
            caps |= p.Capability.LOCKSTEP
        ident = p.Ident(
            proto_major, proto_minor, 1, int(p.GearModel.CONSTANT), b"FAKE-OBC",
            0, 1, 0, 0, tick_rate_hz, telemetry_rate_hz, 1024, 3000, 100.0,
            0.01, 0.001, 10_000, 2500, int(caps),
        )  # fmt: skip
        self.ident = p.Ident._make(p.Ident.LAYOUT.unpack(ident.payload()))  # as float32 sent
        self.max_read: int | None = None  # split every read into pieces of at most this
        # the cable and the opens
        self.ports: list[FakePort] = []  # every successful open, in order
        self.open_attempts = 0
        self.refused_opens = 0
        self.plugged = True
        self._refuse = 0
        # what the host sent, across opens and restarts
        self.received: list[Received] = []
        self.restarts = 0
        self.dropped_replies = 0
        # injections
        self._scripts: dict[int, list[tuple[Handler, int | None]]] = {}
        self._drop = 0
        self._corrupt = 0
        self._held: list[list[bytes]] | None = None
        self._release_at: int | None = None
        self._release_reversed = False
        self._read_failures: list[BaseException] = []
        self._write_failures: list[tuple[int | None, BaseException]] = []
        self._boot()

    def _boot(self) -> None:
        self.tick = 0  # the next tick to run
        self.last_telemetry_tick = -1
        self.granted_tick = 0  # lockstep: may run ticks below this
        self.state = p.ObcState.DISARMED
        self.config = self.default_config
        self.encoder = p.FrameEncoder()
        self.decoder = p.StreamDecoder()

    # ------------------------------------------------------------ the port (link side)

    @property
    def port(self) -> FakePort | None:
        """The latest open, if it is still open and alive."""
        port = self.ports[-1] if self.ports else None
        return port if port is not None and not port.closed and not port.dead else None

    def open(self, port: str, baud: int) -> FakePort:
        """The link's ``port_opener``: refused (LinkError) while unplugged or for the opens
        ``refuse_opens`` asked for; PortBusyError while a live earlier open is not closed
        (pyserial's ``exclusive=True``)."""
        with self._cond:
            self.open_attempts += 1
            try:
                if not self.plugged or self._refuse:
                    self._refuse = max(self._refuse - 1, 0)
                    self.refused_opens += 1
                    raise LinkError(
                        f"cannot open port {port}: [Errno 2] could not open port {port}: "
                        "No such file or directory"
                    )
                if self.port is not None:
                    self.refused_opens += 1
                    raise PortBusyError(
                        f"port {port} is in use by another program (another bench?): "
                        f"Could not exclusively lock port {port}"
                    )
                handle = FakePort(self, len(self.ports))
                self.ports.append(handle)
                return handle
            finally:
                self._cond.notify_all()

    def pull_cable(self) -> None:
        """The open port dies (every call on it raises) and opens are refused until
        ``plug_in``; what the OBC sends meanwhile is lost."""
        with self._cond:
            self.plugged = False
            for handle in self.ports:
                handle.dead = True
            self._cond.notify_all()

    def plug_in(self) -> None:
        with self._cond:
            self.plugged = True
            self._cond.notify_all()

    def refuse_opens(self, count: int) -> None:
        """The next ``count`` opens fail as a missing device does (LinkError)."""
        with self._cond:
            self._refuse += count

    def fail_reads(self, count: int = 1, error: BaseException | None = None) -> None:
        """The next ``count`` reads raise ``error`` (default OSError EIO) once each."""
        with self._cond:
            for _ in range(count):
                self._read_failures.append(error or OSError(errno.EIO, "Input/output error"))
            self._cond.notify_all()

    def fail_writes(
        self, count: int = 1, error: BaseException | None = None, *, msg_type: int | None = None
    ) -> None:
        """The next ``count`` writes (of frames of ``msg_type`` only, if given) raise ``error``
        (default SerialException, as pyserial's write on an I/O error); nothing is received."""
        with self._cond:
            for _ in range(count):
                self._write_failures.append((msg_type, error or _write_error()))

    # ------------------------------------------------------------ what the host sent

    def mark(self) -> int:
        """An index into ``received``: ``wait_for(..., after=mark)`` sees later frames only."""
        with self._cond:
            return len(self.received)

    def received_of(self, kind: type, after: int = 0) -> list[Received]:
        with self._cond:
            return [r for r in self.received[after:] if isinstance(r.msg, kind)]

    def wait_for(
        self,
        kind: type | Callable[[Received], bool],
        timeout_s: float = WAIT_S,
        *,
        after: int = 0,
        count: int = 1,
    ) -> Received:
        """The ``count``-th frame from ``after`` on that is a ``kind`` (or satisfies it); waits
        up to ``timeout_s``, then AssertionError."""

        def matching() -> list[Received]:
            if isinstance(kind, type):
                return [r for r in self.received[after:] if isinstance(r.msg, kind)]
            return [r for r in self.received[after:] if kind(r)]

        with self._cond:
            if not self._cond.wait_for(lambda: len(matching()) >= count, timeout_s):
                got = [type(r.msg).__name__ for r in self.received[after:]][-20:]
                raise AssertionError(f"no {kind} (x{count}) within {timeout_s} s; got {got}")
            return matching()[count - 1]

    def wait_until(self, condition: Callable[[], bool], timeout_s: float = WAIT_S) -> None:
        """Wait (bounded) for a condition on the fake's state: opens, ports, refusals."""
        with self._cond:
            if not self._cond.wait_for(condition, timeout_s):
                raise AssertionError(f"fake OBC: condition not met within {timeout_s} s")

    # ------------------------------------------------------------ scripted answers

    def script(self, msg_type: int, handler: Handler, *, times: int | None = None) -> None:
        """Answer frames of ``msg_type`` with ``handler(msg, seq)`` (a list of messages or raw
        frames; [] is silence; None the default answer), ``times`` times or for good."""
        with self._cond:
            self._scripts.setdefault(int(msg_type), []).append((handler, times))

    def nak(self, msg_type: int, code: int, detail: int = 0, *, times: int | None = 1) -> None:
        """A scripted NAK ``code`` for the next ``times`` frames of ``msg_type`` (None: all)."""
        self.script(msg_type, lambda _msg, seq: [p.Nak(msg_type, code, seq, detail)], times=times)

    def drop_replies(self, count: int) -> None:
        """The answers to the next ``count`` frames that get one are lost on the wire (the OBC
        acted on them and numbered its frames: the host sees a sequence gap)."""
        with self._cond:
            self._drop += count

    def corrupt_replies(self, count: int) -> None:
        """The answers to the next ``count`` frames that get one arrive with a CRC error."""
        with self._cond:
            self._corrupt += count

    def hold_replies(self, *, release_at: int | None = None, reverse: bool = False) -> None:
        """Hold answers back (a slow OBC) until ``release_replies``, or until ``release_at``
        answers are held; ``reverse``: release them newest first."""
        with self._cond:
            self._held = []
            self._release_at = release_at
            self._release_reversed = reverse

    def release_replies(self, *, stop_holding: bool = True) -> int:
        """Send the held answers; returns how many."""
        with self._cond:
            held = self._held or []
            if self._release_reversed:
                held.reverse()
            self._held = None if stop_holding else []
            for frames in held:
                for frame in frames:
                    self._transmit(frame)
            return len(held)

    # ------------------------------------------------------------ OBC -> host

    def emit(self, *messages: Any) -> None:
        """Send messages as they are (any field values, known to the bench or not)."""
        with self._cond:
            for msg in messages:
                self._transmit(self.encoder.encode(msg))

    def emit_frame(self, msg_type: int, payload: bytes) -> None:
        """A well-formed frame of any type (one the bench does not know) and payload."""
        with self._cond:
            self._transmit(p.encode_frame(msg_type, self.encoder.next_seq, payload))
            self.encoder.next_seq = (self.encoder.next_seq + 1) & 0xFFFF

    def emit_bytes(self, data: bytes) -> None:
        """Raw bytes on the line (noise, a torn frame)."""
        with self._cond:
            self._transmit(bytes(data))

    def telemetry(self, tick: int, **fields: Any) -> p.Telemetry:
        values = {name: 0 for name in p.Telemetry._fields}
        values.update(tick=tick, state=int(self.state))
        values.update(fields)
        return p.Telemetry(**values)

    def emit_telemetry(self, count: int = 1, **fields: Any) -> int:
        """``count`` TELEMETRY frames at the next telemetry ticks; returns the last tick.
        ``fields`` override the frames' fields (``state=7``: a state the bench does not know)."""
        with self._cond:
            for _ in range(count):
                tick = -(-self.tick // self.decimation) * self.decimation
                self._send_telemetry(tick, fields)
                self.tick = tick + 1
            return self.last_telemetry_tick

    def run_to(self, end_tick: int) -> None:
        """Run the clock to ``end_tick`` (exclusive), a TELEMETRY frame at each telemetry tick."""
        with self._cond:
            for tick in range(self.tick, end_tick):
                if tick % self.decimation == 0:
                    self._send_telemetry(tick, {})
            self.tick = max(self.tick, end_tick)

    def set_auto_run(self, on: bool) -> int:
        """A lockstep OBC runs to each grant (on) or only records it (off); returns the latest
        telemetry tick."""
        with self._cond:
            self.auto_run = on
            return self.last_telemetry_tick

    def advance(self, ticks: int) -> None:
        """The clock runs ``ticks`` on without a word (what the OBC did while nobody listened)."""
        with self._cond:
            self.tick += ticks

    def restart(self) -> None:
        """The OBC resets (a brown-out): clock back to 0, DISARMED, default configuration, its
        frame numbering and decoder afresh. The port stays open."""
        with self._cond:
            self._boot()
            self.restarts += 1

    # ------------------------------------------------------------ internals

    def _send_telemetry(self, tick: int, fields: dict[str, Any]) -> None:
        self._transmit(self.encoder.encode(self.telemetry(tick, **fields)))
        self.last_telemetry_tick = tick

    def _transmit(self, frame: bytes) -> None:
        port = self.port
        if port is not None and self.plugged:
            port.rx += frame
            self._cond.notify_all()

    def _receive(self, connection: int, data: bytes) -> None:
        """Bytes written by the host (under the lock, from the writing thread)."""
        for seq, msg_type, msg in self.decoder.feed_frames(data):
            if msg is None:
                self._reply([p.Nak(msg_type, p.NakCode.MALFORMED, seq, 0)])
                continue
            self.received.append(Received(connection, seq, msg, self.last_telemetry_tick))
            answer = self._scripted(msg_type, msg, seq)
            if answer is None:
                answer = self._answer(msg, seq)
            if answer:
                self._reply(answer)
        self._cond.notify_all()

    def _scripted(self, msg_type: int, msg: Any, seq: int) -> Answer | None:
        handlers = self._scripts.get(msg_type)
        if not handlers:
            return None
        handler, times = handlers[0]
        if times is not None:
            if times <= 1:
                handlers.pop(0)
            else:
                handlers[0] = (handler, times - 1)
        return handler(msg, seq)

    def _set_state(self, state: p.ObcState, answer: Answer) -> None:
        # 1.1: a STATUS after every ARM, DISARM and ESTOP; 1.0 only on a change
        if state != self.state or self.ident.proto_minor >= 1:
            answer.append(p.Status(self.tick, state, self.state, p.StatusReason.COMMAND))
            self.state = state

    def _answer(self, msg: Any, seq: int) -> Answer:
        """The default answer of a well-behaved OBC (protocol/SPEC.md section 8, in short)."""
        ack = [p.Ack(msg.TYPE, 0, seq)]
        if isinstance(msg, p.Hello):
            if msg.proto_major != self.proto_major:
                return [p.Nak(p.MsgType.HELLO, p.NakCode.VERSION, seq, self.proto_major)]
            self.decoder.reset_sequence()
            return [self.ident]
        if isinstance(msg, p.GetConfig):
            return [p.ConfigReport.of(self.config)]
        if isinstance(msg, p.Config):
            self.config = msg
            return [*ack, p.ConfigReport.of(msg)]
        if isinstance(msg, p.Arm):
            self._set_state(p.ObcState.ARMED, ack)
            return ack
        if isinstance(msg, p.Disarm):
            self._set_state(p.ObcState.DISARMED, ack)
            return ack
        if isinstance(msg, p.EStop):
            ack.append(p.Fault(self.tick, p.FaultCode.ESTOP, p.ObcState.ESTOP, 0, 0))
            self._set_state(p.ObcState.ESTOP, ack)
            return ack
        if isinstance(msg, p.Waveform):
            return ack
        if isinstance(msg, p.GetCounters):
            c = self.decoder.counters
            return [
                p.LinkCounters(
                    self.tick, c.frames_accepted, c.crc_failures,
                    c.header_failures + c.oversize_frames, c.bytes_discarded, c.seq_gaps,
                    c.frames_lost, c.unknown_types, c.malformed, 0, self.encoder.frames_encoded, 0,
                )
            ]  # fmt: skip
        if isinstance(msg, p.Heartbeat) and self.lockstep:
            self.granted_tick = max(self.granted_tick, msg.lockstep_until_tick)
            if self.auto_run:
                self.run_to(self.granted_tick)
        return []  # HEARTBEAT, SETPOINT

    def _reply(self, answer: Answer) -> None:
        frames = [m if isinstance(m, bytes) else self.encoder.encode(m) for m in answer]
        if self._drop:
            self._drop -= 1
            self.dropped_replies += 1
            return
        if self._corrupt:
            self._corrupt -= 1
            frames = [f[:-1] + bytes((f[-1] ^ 0xFF,)) for f in frames]  # the CRC's high byte
        if self._held is not None:
            self._held.append(frames)
            if self._release_at is not None and len(self._held) >= self._release_at:
                self.release_replies(stop_holding=False)
            return
        for frame in frames:
            self._transmit(frame)
