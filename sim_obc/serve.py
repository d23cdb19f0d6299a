"""Serving the emulated OBC behind a pseudo-terminal: the clock (real time, ``--speed``,
``--lockstep``), the transport, and fault injection.

The pty is created in raw mode and its slave side is held open by the emulator itself, so a
client closing the port (or a second one opening it later) does not hang up the master: the
emulator keeps serving across disconnects and reconnects. Output that no client reads is dropped
once the pty's buffer is full; a client should flush its input when it opens the port.
"""

from __future__ import annotations

import errno
import json
import os
import select
import signal
import socket
import sys
import time
import tty
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import protocol as p
from protocol.framing import FRAME_OVERHEAD, SYNC
from sim_obc.firmware import Firmware

MAX_PENDING_OUTPUT_BYTES = 64 * 1024
LOCKSTEP_CHUNK_TICKS = 200  # ticks run between two looks at the input, in lockstep
OVERRUN_LAG_TICKS = 20  # real time: a catch-up larger than this (10 ms) counts as an overrun
IDLE_POLL_S = 0.05
RECONNECT_PAUSE_S = 0.5
MAX_OUTAGE_S = 3600.0


@dataclass(frozen=True, slots=True)
class FaultInjection:
    """Faults on the line (all off by default). Bit errors are drawn per frame, so the
    emulator knows which frames it corrupted (``LineFaults``, the ``--fault-log``)."""

    bit_error_rate: float = 0.0  # OBC -> PC: probability that any one bit is flipped
    drop_rate: float = 0.0  # OBC -> PC: probability that a whole frame is dropped
    rx_bit_error_rate: float = 0.0  # PC -> OBC: the same, on what the OBC receives
    stall_ms: int = 0  # the OBC goes silent once for this long (frames discarded) ...
    stall_at_s: float = 1.0  # ... starting at this OBC time
    disconnect_after_s: float | None = None  # close the pty at this OBC time, then reopen it
    outage_s: float = RECONNECT_PAUSE_S  # ... this long (host time) after closing it
    reset_after_s: float | None = None  # the OBC resets at this OBC time (the pty stays open)
    # the two above count from the first ARM instead of boot: a fault at a known moment of the
    # first test, however long the host takes to start it
    from_first_arm: bool = False
    seed: int = 1

    def __post_init__(self) -> None:
        for name in ("bit_error_rate", "drop_rate", "rx_bit_error_rate"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"--{name.replace('_', '-')} must be within [0, 1], got {value}")
        if self.stall_ms < 0:
            raise ValueError(f"--stall-ms must be >= 0, got {self.stall_ms}")
        if self.disconnect_after_s is not None and self.disconnect_after_s <= 0:
            raise ValueError(f"--disconnect-after must be > 0 s, got {self.disconnect_after_s}")
        if not 0 < self.outage_s <= MAX_OUTAGE_S:
            raise ValueError(
                f"--outage-s must be within (0, {MAX_OUTAGE_S:g}] s, got {self.outage_s}"
            )
        if self.reset_after_s is not None and self.reset_after_s <= 0:
            raise ValueError(f"--reset-after must be > 0 s, got {self.reset_after_s}")


class PtyTransport:
    """A raw-mode pseudo-terminal; ``path`` is the device a client opens."""

    def __init__(self, link: Path | None = None) -> None:
        self.link = link
        self.bytes_dropped = 0
        self._open()

    def _open(self) -> None:
        self.master, self._slave = os.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self._slave)
        self._pending = bytearray()
        if self.link is not None:
            tmp = self.link.with_name(f".{self.link.name}.{os.getpid()}")
            tmp.unlink(missing_ok=True)
            tmp.symlink_to(self.path)
            os.replace(tmp, self.link)  # atomic: a client never sees a missing link

    def fileno(self) -> int:
        return self.master

    def read(self) -> bytes:
        try:
            return os.read(self.master, 65536)
        except BlockingIOError:
            return b""
        except OSError as error:
            if error.errno == errno.EIO:  # no client side at the moment
                return b""
            raise

    def write(self, frames: list[bytes]) -> None:
        if frames:
            self._pending += b"".join(frames)
        if len(self._pending) > MAX_PENDING_OUTPUT_BYTES:
            # nobody reads: drop the backlog rather than grow without bound
            self.bytes_dropped += len(self._pending)
            self._pending.clear()
        while self._pending:
            try:
                written = os.write(self.master, self._pending)
            except BlockingIOError:
                return
            except OSError as error:
                if error.errno == errno.EIO:
                    self.bytes_dropped += len(self._pending)
                    self._pending.clear()
                    return
                raise
            del self._pending[:written]

    @property
    def has_pending(self) -> bool:
        return bool(self._pending)

    def close(self) -> None:
        for fd in (self.master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass
        if self.link is not None and self.link.is_symlink():
            try:
                if os.readlink(self.link) == self.path:
                    self.link.unlink()
            except OSError:
                pass

    def reopen(self, pause_s: float = RECONNECT_PAUSE_S) -> None:
        """Simulate a cable pull and re-plug: the old device disappears, a new one (and the
        link, if any) appears ``pause_s`` later."""
        self.close()
        time.sleep(pause_s)
        self._open()


class _TcpClient:
    """What pyserial's RFC 2217 PortManager writes its negotiation to: the client socket."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock

    def write(self, data: bytes) -> None:
        try:
            self.sock.sendall(data)
        except OSError:
            pass  # the client is gone: the next read says so


class _VirtualSerialPort:
    """The serial port an RFC 2217 client believes it configures: the OBC has none, so its
    settings are kept (and reported back) and the modem lines are those of a port that is
    up; nothing changes the emulator's timing."""

    def __init__(self) -> None:
        self.baudrate, self.bytesize, self.parity, self.stopbits = 921_600, 8, "N", 1
        self.xonxoff = self.rtscts = self.break_condition = False
        self.dtr = self.rts = True
        self.cts = self.dsr = self.cd = True
        self.ri = False

    def reset_input_buffer(self) -> None:
        pass

    def reset_output_buffer(self) -> None:
        pass


class TcpTransport:
    """The OBC on a TCP port: one client at a time (a second is refused while one is
    connected); when the client goes, the next one is served. With ``rfc2217`` the bytes go
    through pyserial's RFC 2217 server side (``serial.rfc2217.PortManager``), so that
    ``rfc2217://HOST:PORT`` clients connect as to a networked serial port."""

    def __init__(self, host: str, port: int, *, rfc2217: bool = False) -> None:
        self.rfc2217 = rfc2217
        self.bytes_dropped = 0
        self._listener = socket.create_server((host, port))
        self._listener.setblocking(False)
        bound_host, bound_port = self._listener.getsockname()[:2]
        scheme = "rfc2217" if rfc2217 else "socket"
        self.path = f"{scheme}://{bound_host}:{bound_port}"
        self._client: socket.socket | None = None
        self._manager: Any = None
        self._pending = bytearray()

    def fileno(self) -> int:
        return self._client.fileno() if self._client is not None else self._listener.fileno()

    def _accept(self) -> None:
        try:
            client, _address = self._listener.accept()
        except BlockingIOError:
            return
        if self._client is not None:  # one client at a time, as one serial port
            client.close()
            return
        client.setblocking(False)
        client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._client = client
        self._pending.clear()
        if self.rfc2217:
            from serial.rfc2217 import PortManager

            # PortManager only calls the few methods of a Serial that these two have
            self._manager = PortManager(_VirtualSerialPort(), _TcpClient(client))  # type: ignore[arg-type]

    def read(self) -> bytes:
        if self._client is None:
            self._accept()
            return b""
        self._accept()  # refuse a second client early
        try:
            data = self._client.recv(65536)
        except BlockingIOError:
            return b""
        except OSError:
            data = b""
        if not data:  # the client went: serve the next one
            self._drop_client()
            return b""
        if self._manager is not None:
            data = b"".join(self._manager.filter(data))
        return data

    def write(self, frames: list[bytes]) -> None:
        if self._client is None:
            self.bytes_dropped += sum(len(f) for f in frames)
            return
        if frames:
            data = b"".join(frames)
            if self._manager is not None:
                data = b"".join(self._manager.escape(data))
            self._pending += data
        if len(self._pending) > MAX_PENDING_OUTPUT_BYTES:
            self.bytes_dropped += len(self._pending)
            self._pending.clear()
        while self._pending:
            try:
                sent = self._client.send(self._pending)
            except BlockingIOError:
                return
            except OSError:
                self._drop_client()
                return
            del self._pending[:sent]

    @property
    def has_pending(self) -> bool:
        return bool(self._pending) and self._client is not None

    def _drop_client(self) -> None:
        if self._client is not None:
            try:
                self._client.close()
            except OSError:
                pass
        self._client = None
        self._manager = None
        self._pending.clear()

    def close(self) -> None:
        self._drop_client()
        try:
            self._listener.close()
        except OSError:
            pass

    def reopen(self, pause_s: float = RECONNECT_PAUSE_S) -> None:
        """A cable pull: the client's connection is closed; the next one is served."""
        self._drop_client()
        time.sleep(pause_s)


@dataclass
class LineFaults:
    """What the injection did, for the ``--fault-log`` and the fault-matrix tests: the ``seq``
    of every frame corrupted or dropped, each way (a frame's seq as it was sent)."""

    tx_corrupted: list[int] = field(default_factory=list)  # OBC -> PC
    tx_dropped: list[int] = field(default_factory=list)
    tx_frames: int = 0
    rx_corrupted: list[int] = field(default_factory=list)  # PC -> OBC
    rx_frames: int = 0
    # what the OBC did about it: every fault it raised, [tick, code, detail]
    obc_faults: list[list[int]] = field(default_factory=list)

    def summary(self) -> str:
        return (
            f"injected faults: OBC->PC {len(self.tx_corrupted)} of {self.tx_frames} frames "
            f"corrupted, {len(self.tx_dropped)} dropped; PC->OBC {len(self.rx_corrupted)} of "
            f"{self.rx_frames} frames corrupted"
        )

    def write(self, path: Path) -> None:
        path.write_text(json.dumps(asdict(self)) + "\n")


def _frame_seq(frame: bytes | bytearray) -> int:
    return int.from_bytes(frame[4:6], "little")


def _flip_bits(rng: np.random.Generator, frame: bytes, flips: int) -> bytes:
    data = bytearray(frame)
    for bit in rng.choice(len(data) * 8, size=flips, replace=False):
        data[bit >> 3] ^= 1 << (bit & 7)
    return bytes(data)


class _FaultyOutput:
    def __init__(self, faults: FaultInjection, tick_rate_hz: int, log: LineFaults) -> None:
        self.faults = faults
        self.rng = np.random.default_rng(faults.seed)
        self.stall_start_tick = round(faults.stall_at_s * tick_rate_hz)
        self.stall_end_tick = self.stall_start_tick + faults.stall_ms * tick_rate_hz // 1000
        self.log = log

    @property
    def frames_dropped(self) -> int:
        return len(self.log.tx_dropped)

    def apply(self, frames: list[bytes], tick: int) -> list[bytes]:
        f, log = self.faults, self.log
        log.tx_frames += len(frames)
        if f.stall_ms and self.stall_start_tick <= tick < self.stall_end_tick:
            log.tx_dropped += [_frame_seq(frame) for frame in frames]
            return []
        if f.drop_rate and frames:
            keep = self.rng.random(len(frames)) >= f.drop_rate
            log.tx_dropped += [_frame_seq(fr) for fr, k in zip(frames, keep, strict=True) if not k]
            frames = [frame for frame, k in zip(frames, keep, strict=True) if k]
        if f.bit_error_rate and frames:
            bits = np.array([len(frame) * 8 for frame in frames])
            flips = self.rng.binomial(bits, f.bit_error_rate)
            for i in np.flatnonzero(flips):
                log.tx_corrupted.append(_frame_seq(frames[i]))
                frames[i] = _flip_bits(self.rng, frames[i], int(flips[i]))
        return frames


class _FaultyInput:
    """Bit errors on what the OBC receives, drawn per frame of the (well-formed) stream the PC
    sends: bytes are passed on as complete frames, a frame's tail waiting for its next read."""

    def __init__(self, faults: FaultInjection, log: LineFaults) -> None:
        self.rate = faults.rx_bit_error_rate
        self.rng = np.random.default_rng(faults.seed + 1)
        self.log = log
        self._pending = bytearray()

    def apply(self, data: bytes) -> bytes:
        if not self.rate:
            return data
        self._pending += data
        out = bytearray()
        while True:
            start = self._pending.find(SYNC)
            if start < 0:  # not a frame: passed on as it is (the PC only sends frames)
                keep = 1 if self._pending.endswith(SYNC[:1]) else 0
                out += self._pending[: len(self._pending) - keep]
                del self._pending[: len(self._pending) - keep]
                break
            out += self._pending[:start]
            del self._pending[:start]
            if len(self._pending) < 3:
                break
            size = self._pending[2] + FRAME_OVERHEAD
            if len(self._pending) < size:
                break
            frame = bytes(self._pending[:size])
            del self._pending[:size]
            self.log.rx_frames += 1
            flips = int(self.rng.binomial(size * 8, self.rate))
            if flips:
                self.log.rx_corrupted.append(_frame_seq(frame))
                frame = _flip_bits(self.rng, frame, flips)
            out += frame
        return bytes(out)


def serve(
    firmware: Firmware,
    transport: Any,  # PtyTransport, TcpTransport, sim_obc.slcan.SlcanPtyTransport
    *,
    speed: float = 1.0,
    lockstep: bool = False,
    faults: FaultInjection | None = None,
    announce=print,
    lifeline_fd: int | None = None,
    rebuild: Callable[[], Firmware] | None = None,
    fault_log: LineFaults | None = None,
) -> int:
    """Run the OBC until SIGINT/SIGTERM (or, with ``lifeline_fd``, until that descriptor
    reaches end of file). Returns the exit code (0). ``rebuild`` makes the fresh firmware of
    an OBC reset (``faults.reset_after_s``: a brown-out behind a USB adapter that stays).
    ``fault_log`` collects what the fault injection did."""
    stopping = False

    def stop(_signum: int, _frame: object) -> None:
        nonlocal stopping
        stopping = True

    previous = {sig: signal.signal(sig, stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    rate_hz = firmware.k.tick_rate_hz
    decimation = firmware.decimation
    log = fault_log if fault_log is not None else LineFaults()
    output = _FaultyOutput(faults or FaultInjection(), rate_hz, log)
    line_in = _FaultyInput(faults or FaultInjection(), log)
    disconnect_tick: int | None = None  # OBC ticks of the cable pull and the reset, once known
    reset_tick: int | None = None
    fault_origin: int | None = None  # the tick they count from: boot, or the first ARM

    def schedule(origin: int) -> None:
        nonlocal disconnect_tick, reset_tick, fault_origin
        fault_origin = origin
        if faults is not None and faults.disconnect_after_s is not None:
            disconnect_tick = origin + round(faults.disconnect_after_s * rate_hz)
        if faults is not None and faults.reset_after_s is not None and rebuild is not None:
            reset_tick = origin + round(faults.reset_after_s * rate_hz)

    if faults is None or not faults.from_first_arm:
        schedule(0)
    # a transport below the framing (CAN) counts into LINK_COUNTERS and times on the OBC clock
    attach = getattr(transport, "attach", None)
    if attach is not None:
        attach(firmware)
    t0 = time.monotonic()
    tick0 = firmware.tick
    try:
        while not stopping:
            now = time.monotonic()
            if lockstep:
                timeout = 0.0 if firmware.tick < firmware.lockstep_allowed_tick else IDLE_POLL_S
            else:
                next_due = t0 + (firmware.tick + decimation - tick0) / (rate_hz * speed)
                timeout = min(max(0.0, next_due - now), IDLE_POLL_S)
            wlist = [transport] if transport.has_pending else []
            rlist: list = [transport] if lifeline_fd is None else [transport, lifeline_fd]
            readable, _, _ = select.select(rlist, wlist, [], timeout)
            if lifeline_fd is not None and lifeline_fd in readable:
                if not os.read(lifeline_fd, 4096):
                    break  # the parent is gone
                readable = [r for r in readable if r != lifeline_fd]
            received = False
            obc_s = firmware.tick / rate_hz  # the frame timeout runs on the OBC's own clock
            if readable:
                data = line_in.apply(transport.read())
                if data:
                    firmware.receive(data, obc_s)
                    received = True
            firmware.expire(obc_s)
            if lockstep:
                firmware.run_to(
                    min(firmware.lockstep_allowed_tick, firmware.tick + LOCKSTEP_CHUNK_TICKS)
                )
            else:
                target = tick0 + int((time.monotonic() - t0) * rate_hz * speed)
                if target - firmware.tick > OVERRUN_LAG_TICKS:
                    # this process was descheduled: before its clock jumps ahead, take what the
                    # host sent meanwhile (it may have come after select() returned), so that
                    # only a silent host trips the watchdog, never the emulator's own stall
                    firmware.overruns += 1
                    if not received:
                        data = line_in.apply(transport.read())
                        if data:
                            firmware.receive(data, obc_s)
                            received = True
                    if received:  # the host was on time: its frames feed the watchdog to now
                        firmware.last_rx_tick = target
                firmware.run_to(target)
            transport.write(output.apply(firmware.take_output(), firmware.tick))
            if fault_origin is None and firmware.state == p.ObcState.ARMED:
                schedule(firmware.tick)
            if reset_tick is not None and firmware.tick >= reset_tick and rebuild is not None:
                reset_tick = None
                log.obc_faults += [[f.tick, f.code, f.detail] for f in firmware.faults]
                firmware = rebuild()  # tick 0, disarmed, the default configuration
                if attach is not None:
                    attach(firmware)
                announce("reset")
                t0, tick0 = time.monotonic(), firmware.tick
            if disconnect_tick is not None and firmware.tick >= disconnect_tick:
                disconnect_tick = None
                transport.reopen(faults.outage_s if faults is not None else RECONNECT_PAUSE_S)
                if not lockstep:
                    # the OBC's clock ran on while the port was gone (its watchdog fires), and
                    # what it sent meanwhile went nowhere
                    firmware.run_to(tick0 + int((time.monotonic() - t0) * rate_hz * speed))
                    log.tx_dropped += [_frame_seq(frame) for frame in firmware.take_output()]
                announce(f"reconnected {transport.path}")
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        transport.close()
        log.obc_faults += [[f.tick, f.code, f.detail] for f in firmware.faults]
    return 0


def announce_stdout(line: str) -> None:
    sys.stdout.write(line + "\n")
    sys.stdout.flush()
