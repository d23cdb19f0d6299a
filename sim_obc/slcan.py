"""The emulated OBC on a CAN bus, behind an emulated slcan (Lawicel ASCII) USB-CAN adapter on a
pseudo-terminal: ``sim-obc --can-slcan-pty``.

A client opens the pty as it would the adapter's serial port (python-can:
``can.Bus(interface="slcan", channel=PATH, bitrate=...)``), sets the bit rate (``S0``..``S8``),
opens the channel (``O``, or ``L`` to listen only) and exchanges frames as ``tIIIL<data>``
lines. Behind the adapter is a bus with the OBC on it: the emulator turns the frames into the
firmware's messages with the CAN mapping (SPEC 11, ``protocol.can``) and its answers into
frames. What a real adapter and bus do and the emulator does too: a command it does not know,
or one in the wrong state (a frame sent while the channel is closed, a bit rate changed while it
is open), is answered with BEL; a channel at another bit rate than the bus's
(``--can-bitrate``) receives nothing and gets nothing through (error passive, status flag bit 5);
frames the OBC sends while the channel is closed go nowhere.

The transport has the methods ``sim_obc.serve.serve`` uses of a pty: ``read`` gives the
firmware the serial frames of the messages reassembled, ``write`` takes the serial frames the
firmware made, and ``attach`` adds the CAN receiver's counters to the OBC's LINK_COUNTERS
(SPEC 11.3) and runs its transfer timeout on the OBC's clock.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from protocol import can
from sim_obc.serve import RECONNECT_PAUSE_S, PtyTransport

#: Lawicel ``Sn`` -> bit/s (``S9``: 83.3 kbit/s, as CANable firmwares)
SLCAN_BITRATES = {
    "0": 10_000,
    "1": 20_000,
    "2": 50_000,
    "3": 100_000,
    "4": 125_000,
    "5": 250_000,
    "6": 500_000,
    "7": 750_000,
    "8": 1_000_000,
    "9": 83_300,
}
OK = b"\r"
ERROR = b"\a"
HARDWARE_VERSION = "V1013"  # hardware 10, software 13
SERIAL_NUMBER = "NAFC1"
STATUS_ERROR_PASSIVE = 0x20  # Lawicel F flags: bit 5 error passive
MAX_LINE = 64  # longer without a CR: not a command (line noise); dropped


class SlcanPtyTransport:
    """An slcan adapter on a raw pty, the OBC on its bus at ``bus_bitrate`` bit/s."""

    def __init__(self, link: Path | None = None, *, bus_bitrate: int = can.NOMINAL_BITRATE) -> None:
        if bus_bitrate not in SLCAN_BITRATES.values():
            rates = ", ".join(str(r) for r in sorted(SLCAN_BITRATES.values()))
            raise ValueError(f"--can-bitrate {bus_bitrate}: an slcan adapter runs at {rates}")
        self.bus_bitrate = bus_bitrate
        self._pty = PtyTransport(link)
        self.reassembler = can.CanReassembler("pc_to_obc")
        self._clock: Any = None  # () -> OBC seconds, for the transfer timeout
        self._reset_adapter()
        self.frames_tx = 0  # frames the OBC put on the bus
        self.frames_unsent = 0  # ... that no channel took (closed, or at another bit rate)
        self.commands_refused = 0

    def _reset_adapter(self) -> None:
        """The adapter as it powers up: channel closed, at the bus's rate, no timestamps."""
        self._line = bytearray()
        self.channel_open = False
        self.listen_only = False
        self.bitrate = self.bus_bitrate
        self.timestamps = False
        self._t0 = time.monotonic()
        self.reassembler.reset()

    # ---------------------------------------------------------------- what serve() uses

    @property
    def path(self) -> str:
        return self._pty.path

    @property
    def link(self) -> Path | None:
        return self._pty.link

    @property
    def bytes_dropped(self) -> int:
        return self._pty.bytes_dropped

    @property
    def has_pending(self) -> bool:
        return self._pty.has_pending

    def fileno(self) -> int:
        return self._pty.fileno()

    def attach(self, firmware: Any) -> None:
        """Serve ``firmware`` (at boot and after a reset, which clears the CAN controller's
        counters): its LINK_COUNTERS add this receiver's, its clock times the transfers."""
        self.reassembler = can.CanReassembler("pc_to_obc")
        rate_hz = firmware.k.tick_rate_hz
        self._clock = lambda: firmware.tick / rate_hz
        firmware.lower_link_counters = self.link_counters

    def link_counters(self) -> dict[str, int]:
        """What the CAN receiver adds to LINK_COUNTERS fields (SPEC 11.3)."""
        c = self.reassembler.counters
        return {
            "crc_failures": c.crc_failures,
            "header_failures": c.segment_errors + c.malformed_frames,
            "bytes_discarded": c.bytes_discarded,
            "unknown_types": c.unknown_codes,
            "frame_timeouts": c.transfer_timeouts,
        }

    def read(self) -> bytes:
        """The serial frames of the messages that the lines received complete."""
        data = self._pty.read()
        out = bytearray()
        replies: list[bytes] = []
        if self._clock is not None:
            self.reassembler.expire(self._clock())
        for byte in data:
            if byte in (0x0D, 0x0A):  # CR ends a command; a stray LF too
                if self._line:
                    reply, frames = self._command(self._line.decode("ascii", "replace"))
                    replies.append(reply)
                    out += frames
                    self._line.clear()
                continue
            self._line.append(byte)
            if len(self._line) > MAX_LINE:
                self._line.clear()
                replies.append(ERROR)
                self.commands_refused += 1
        if replies:
            self._pty.write(replies)
        return bytes(out)

    def write(self, frames: list[bytes]) -> None:
        """Put the firmware's messages on the bus: the adapter passes them to the client as
        ``t`` lines while its channel is open at the bus's rate."""
        lines = []
        for frame in frames:
            for can_frame in can.serial_frame_to_can(frame):
                self.frames_tx += 1
                if not self.channel_open or self.bitrate != self.bus_bitrate:
                    self.frames_unsent += 1
                    continue
                lines.append(self._frame_line(can_frame))
        self._pty.write(lines)

    def close(self) -> None:
        self._pty.close()

    def reopen(self, pause_s: float = RECONNECT_PAUSE_S) -> None:
        """The adapter unplugged and plugged in again: a new pty, the adapter powered up."""
        self._pty.reopen(pause_s)
        self._reset_adapter()

    # ---------------------------------------------------------------- Lawicel commands

    def _frame_line(self, frame: can.CanFrame) -> bytes:
        line = f"t{frame.arbitration_id:03X}{len(frame.data)}{frame.data.hex().upper()}"
        if self.timestamps:  # ms, wrapping at 60 s, as Lawicel's Z1
            line += f"{int((time.monotonic() - self._t0) * 1000) % 60000:04X}"
        return line.encode() + OK

    def _command(self, line: str) -> tuple[bytes, bytes]:
        """(the adapter's answer, the serial frames of a message it completed)."""
        head, rest = line[:1], line[1:]
        if head in "tTrR":
            return self._transmit(head, rest)
        if head == "S" and rest in SLCAN_BITRATES and not self.channel_open:
            self.bitrate = SLCAN_BITRATES[rest]
            return OK, b""
        if head == "s" and len(rest) == 4 and not self.channel_open:
            try:
                int(rest, 16)
            except ValueError:
                return self._refuse()
            # BTR0/BTR1 of an SJA1000 at 8 MHz: the emulator takes them as the bus's rate
            self.bitrate = self.bus_bitrate
            return OK, b""
        if head in "OL" and not rest and not self.channel_open:
            self.channel_open, self.listen_only = True, head == "L"
            self.reassembler.reset()
            return OK, b""
        if head == "C" and not rest:
            self.channel_open = self.listen_only = False  # closing a closed channel is OK too
            return OK, b""
        if head == "V" and not rest:
            return HARDWARE_VERSION.encode() + OK, b""
        if head == "N" and not rest:
            return SERIAL_NUMBER.encode() + OK, b""
        if head == "F" and not rest and self.channel_open:
            flags = STATUS_ERROR_PASSIVE if self.bitrate != self.bus_bitrate else 0
            return f"F{flags:02X}".encode() + OK, b""
        if head == "Z" and rest in ("0", "1") and not self.channel_open:
            self.timestamps = rest == "1"
            return OK, b""
        if head in "MmXUQW" and rest:  # filters, auto poll, UART rate, auto start: accepted
            return OK, b""
        return self._refuse()

    def _refuse(self) -> tuple[bytes, bytes]:
        self.commands_refused += 1
        return ERROR, b""

    def _transmit(self, head: str, rest: str) -> tuple[bytes, bytes]:
        """``tIIILDD..`` (``T``: 29-bit id; ``r``/``R``: remote frame)."""
        if not self.channel_open or self.listen_only:
            return self._refuse()
        extended = head in "TR"
        id_digits = 8 if extended else 3
        try:
            arbitration_id = int(rest[:id_digits], 16)
            dlc = int(rest[id_digits : id_digits + 1])
            data_hex = rest[id_digits + 1 :] if head in "tT" else ""
            data = bytes.fromhex(data_hex)
        except ValueError:
            return self._refuse()
        if (
            len(rest) < id_digits + 1
            or dlc > can.CAN_MAX_DLC
            or (head in "tT" and len(data) != dlc)
            or arbitration_id >= (1 << 29 if extended else 1 << 11)
        ):
            return self._refuse()
        answer = (b"Z" if extended else b"z") + OK
        if self.bitrate != self.bus_bitrate:  # nobody on the bus acknowledges it
            return answer, b""
        now_s = self._clock() if self._clock is not None else None
        messages = self.reassembler.feed(
            arbitration_id,
            data if head in "tT" else bytes(dlc),
            now_s,
            is_extended_id=extended,
            is_remote_frame=head in "rR",
        )
        frames = b"".join(can.transfer_to_serial(*message) for message in messages)
        return answer, frames
