"""The link on a CAN bus: ``bench --can INTERFACE:CHANNEL[@BITRATE]``.

:class:`CanPort` is a transport for ``bench.link.Link`` like a serial port (``bench.link
.Transport``): the link writes serial frames and reads a serial byte stream, so its handshake,
commands, heartbeats, health, reconnection, safety behaviour and recording are the serial
link's. Underneath, the port speaks the CAN mapping (SPEC 11, ``protocol.can``) on any
python-can interface: each frame written goes out as the CAN frames of its message, and each
message reassembled from the bus comes back as the serial frame with its type, seq and payload,
so the link's stream decoder counts sequence gaps, unknown types and malformed payloads as on a
serial line. What only CAN has, the port counts itself (:meth:`CanPort.health`: segment errors,
CRC failures, transfer timeouts, error frames, bus-off, ...) and keeps every frame it sent and
received, with its time, for the recording (:meth:`CanPort.take_frames`).

A bus that fails (the adapter unplugged, the interface down) raises ``serial.SerialException``
from ``read`` and ``write``, as a serial port does, and the link reconnects.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from dataclasses import dataclass
from typing import Any

import can
import serial

from protocol import can as pcan
from protocol.framing import FRAME_OVERHEAD

PORT_PREFIX = "can:"  # Link.port of a CAN link: "can:INTERFACE:CHANNEL[@BITRATE]"
RECV_TIMEOUT_S = 0.02
MAX_FRAMES_PER_READ = 512  # frames taken from the interface at once, before the link reads
SEND_TIMEOUT_S = 0.2
# a received frame's timestamp further than this from the host clock is not on it (s)
HOST_CLOCK_TOLERANCE_S = 600.0
# SocketCAN error frames (linux/can/error.h): the class bits in the identifier
CAN_ERR_BUSOFF = 0x00000040


class CanSpecError(ValueError):
    """A ``--can`` value that does not name an interface, a channel and a bit rate."""


@dataclass(frozen=True, slots=True)
class CanSpec:
    """``INTERFACE:CHANNEL[@BITRATE]``: a python-can interface, its channel, and the bus's bit
    rate (None: the interface's own setting; the budget then assumes 1 Mbit/s)."""

    interface: str
    channel: str
    bitrate_bit_s: int | None = None

    @property
    def budget_bitrate_bit_s(self) -> int:
        return self.bitrate_bit_s or pcan.NOMINAL_BITRATE

    def __str__(self) -> str:
        rate = f"@{self.bitrate_bit_s}" if self.bitrate_bit_s is not None else ""
        return f"{self.interface}:{self.channel}{rate}"

    @property
    def port(self) -> str:
        """The link's name for it (``Link.port``, the session's ``port`` metadata)."""
        return PORT_PREFIX + str(self)


def parse_can_spec(text: str) -> CanSpec:
    """``INTERFACE:CHANNEL[@BITRATE]`` -> CanSpec; CanSpecError naming what is wrong. The
    last ``@N`` is the bit rate, so an slcan channel may carry its serial rate
    (``slcan:/dev/ttyACM0@115200@500000``)."""
    interface, sep, rest = text.partition(":")
    if not sep or not interface:
        raise CanSpecError(
            f"--can {text!r}: expected INTERFACE:CHANNEL[@BITRATE], e.g. "
            "socketcan:can0@500000 or slcan:/dev/ttyACM0@1000000"
        )
    interface = interface.strip().lower()
    if interface not in can.VALID_INTERFACES:
        known = ", ".join(sorted(can.VALID_INTERFACES))
        raise CanSpecError(f"--can {text!r}: unknown python-can interface {interface!r} ({known})")
    channel, bitrate_bit_s = rest, None
    head, at, tail = rest.rpartition("@")
    if at:
        bitrate_bit_s = _bitrate(tail)
        if bitrate_bit_s is None:
            raise CanSpecError(
                f"--can {text!r}: the bit rate {tail!r} after '@' is not a number of bit/s "
                "(e.g. 500000, 500k, 1M)"
            )
        channel = head
    if not channel:
        raise CanSpecError(
            f"--can {text!r}: no channel after {interface}: (e.g. can0, PCAN_USBBUS1)"
        )
    if bitrate_bit_s is not None and not 5_000 <= bitrate_bit_s <= 1_000_000:
        raise CanSpecError(
            f"--can {text!r}: bit rate {bitrate_bit_s} bit/s is outside classic CAN's 5000..1000000"
        )
    return CanSpec(interface, channel, bitrate_bit_s)


def _bitrate(text: str) -> int | None:
    """``500000``, ``500k``, ``1M`` -> bit/s; None if it is none of these."""
    text = text.strip().lower()
    factor = {"k": 1000, "m": 1_000_000}.get(text[-1:], 1)
    digits = text[:-1] if factor != 1 else text
    return int(digits) * factor if digits.isdigit() else None


def is_can_port(port: str) -> bool:
    return port.startswith(PORT_PREFIX)


def spec_of_port(port: str) -> CanSpec:
    return parse_can_spec(port[len(PORT_PREFIX) :])


SLCAN_READAHEAD = "readahead://"


def _register_serial_handlers() -> None:
    """Let pyserial open ``readahead://`` devices (bench.serialurl.protocol_readahead)."""
    if "bench.serialurl" not in serial.protocol_handler_packages:
        serial.protocol_handler_packages.append("bench.serialurl")


def _is_pty(channel: str) -> bool:
    """A pseudo-terminal (an emulated adapter): no USB device to wait for after opening."""
    try:
        return os.path.realpath(channel.split("@")[0]).startswith("/dev/pts/")
    except OSError:
        return False


class CanPort:
    """A python-can bus with the serial-port methods the link calls (``bench.link.Transport``)."""

    def __init__(self, spec: CanSpec, *, timeout_s: float = RECV_TIMEOUT_S) -> None:
        self.spec = spec
        self.timeout_s = timeout_s
        options: dict[str, Any] = {}
        if spec.bitrate_bit_s is not None:
            options["bitrate"] = spec.bitrate_bit_s
        channel = spec.channel
        if spec.interface == "slcan":
            if _is_pty(channel):
                options["sleep_after_open"] = 0  # python-can waits 2 s for a USB adapter's reset
            if "://" not in channel:  # a device path: read it in bulk (bench.serialurl)
                _register_serial_handlers()
                channel = SLCAN_READAHEAD + channel
        try:
            self.bus = can.ThreadSafeBus(interface=spec.interface, channel=channel, **options)
        except (can.CanError, OSError, ValueError, NotImplementedError, ImportError) as error:
            raise serial.SerialException(
                f"python-can {spec.interface} interface, channel {spec.channel}: {error}"
            ) from error
        self.reassembler = pcan.CanReassembler("obc_to_pc")
        self.frames_tx = 0
        self._rx = bytearray()  # serial frames of the messages received, not read yet
        self._trace: list[tuple[bool, can.Message]] = []  # (received, frame), for the recording
        self._trace_lock = threading.Lock()
        self._state = self._bus_state()
        self._closed = False

    # ------------------------------------------------------------------ the link's methods

    @property
    def in_waiting(self) -> int:
        """Bytes of serial frames ready (taking what the interface holds now)."""
        self._check_open()
        if not self._rx:
            self._pump(0.0)
        return len(self._rx)

    def read(self, size: int = 1) -> bytes:
        """Up to ``size`` bytes of the received messages' serial frames, waiting at most the
        read timeout for a frame (b"" if none came)."""
        self._check_open()
        if not self._rx:
            self._pump(self.timeout_s)
        out = bytes(self._rx[:size])
        del self._rx[:size]
        return out

    def write(self, data: bytes, /) -> int:
        """Send the serial frames in ``data`` (whole frames, as the link writes them) as CAN
        frames; SerialException if the interface refuses one."""
        self._check_open()
        data = bytes(data)
        pos = 0
        while pos < len(data):
            end = pos + data[pos + 2] + FRAME_OVERHEAD if pos + 2 < len(data) else len(data)
            try:
                frames = pcan.serial_frame_to_can(data[pos:end])
            except ValueError as error:  # the link writes only whole frames: a bug if not
                raise serial.SerialException(f"{self.spec}: {error}") from error
            for frame in frames:
                message = can.Message(
                    timestamp=time.time(),
                    arbitration_id=frame.arbitration_id,
                    is_extended_id=False,
                    data=frame.data,
                )
                try:
                    self.bus.send(message, timeout=SEND_TIMEOUT_S)
                except can.CanError as error:
                    self.reassembler.counters.tx_errors += 1
                    raise serial.SerialException(
                        f"CAN {self.spec}: send failed: {error}"
                    ) from error
                self.frames_tx += 1
                with self._trace_lock:
                    self._trace.append((False, message))
            pos = end
        return len(data)

    def reset_input_buffer(self) -> None:
        """Drop the frames the interface holds now (as a serial port's flush when it is
        opened: what an OBC sent before the link was there)."""
        self._rx.clear()
        try:
            for _ in range(MAX_FRAMES_PER_READ * 8):
                if self.bus.recv(0.0) is None:
                    break
        except can.CanError as error:
            raise serial.SerialException(f"CAN {self.spec}: {error}") from error
        self.reassembler.reset()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self.bus.shutdown()
        except (can.CanError, OSError):
            pass

    # ------------------------------------------------------------------ CAN only

    def take_frames(self) -> list[tuple[bool, can.Message]]:
        """The frames sent and received since the last call, in order of their times:
        ``(received, message)``."""
        with self._trace_lock:
            frames, self._trace = self._trace, []
        frames.sort(key=lambda item: item[1].timestamp)
        return frames

    def health(self) -> dict[str, Any]:
        """What the CAN layer counted (SPEC 11.3), as ``can_*`` link-health entries."""
        stats: dict[str, Any] = {
            f"can_{k}": v for k, v in self.reassembler.counters.as_dict().items()
        }
        stats["can_frames_tx"] = self.frames_tx
        return stats

    # ------------------------------------------------------------------ receiving

    def _check_open(self) -> None:
        if self._closed:
            raise serial.SerialException(f"CAN {self.spec} is closed")

    def _bus_state(self) -> Any:
        try:
            return self.bus.state
        except (can.CanError, NotImplementedError):
            return can.BusState.ACTIVE

    def _pump(self, timeout_s: float) -> None:
        """Take the frames the interface holds (waiting up to ``timeout_s`` for the first)."""
        counters = self.reassembler.counters
        try:
            message = self.bus.recv(timeout_s)
            taken = 0
            while message is not None:
                self._receive(message)
                taken += 1
                if taken >= MAX_FRAMES_PER_READ:
                    break
                message = self.bus.recv(0.0)
        except can.CanError as error:
            raise serial.SerialException(f"CAN {self.spec}: {error}") from error
        if message is None:
            # the interface holds nothing more: a transfer whose next segment has not come by
            # now is late (the frames' own timestamps time the others, as they are received)
            self.reassembler.expire(time.time())
        state = self._bus_state()
        if state == can.BusState.ERROR and self._state != can.BusState.ERROR:
            counters.bus_off += 1
        self._state = state

    def _receive(self, message: can.Message) -> None:
        now_s = time.time()
        if abs(now_s - message.timestamp) > HOST_CLOCK_TOLERANCE_S:
            # an interface whose timestamps count from its own start (or boot), not Unix time:
            # the recording and the transfer timeout take the host's receive time
            message.timestamp = now_s
        with self._trace_lock:
            self._trace.append((True, message))
        counters = self.reassembler.counters
        if message.is_error_frame:
            counters.error_frames += 1
            if message.arbitration_id & CAN_ERR_BUSOFF:
                counters.bus_off += 1
            return
        for seq, msg_type, payload in self.reassembler.feed(
            message.arbitration_id,
            bytes(message.data),
            message.timestamp,  # the interface's receive time (s, host clock)
            is_extended_id=message.is_extended_id,
            is_remote_frame=message.is_remote_frame,
            is_fd=message.is_fd,
        ):
            self._rx += pcan.transfer_to_serial(seq, msg_type, payload)


def open_can_port(spec: CanSpec) -> CanPort:
    return CanPort(spec)


def detect_can_interfaces() -> list[dict[str, Any]]:
    """The CAN interfaces and channels python-can finds on this machine (its notes on the
    vendor libraries it does not find are not shown)."""
    logger = logging.getLogger("can")
    level = logger.level
    logger.setLevel(logging.CRITICAL)
    try:
        return [dict(config) for config in can.detect_available_configs()]
    except Exception:  # a broken vendor driver must not break the listing
        return []
    finally:
        logger.setLevel(level)
