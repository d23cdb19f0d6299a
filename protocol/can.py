"""The CAN mapping of the link protocol (``protocol/SPEC.md``, section 11): the same messages,
sequence numbers and payloads as the serial framing, carried in classic CAN 2.0A frames.

Pure, like the rest of ``protocol``: a CAN frame is a :class:`CanFrame` (11-bit identifier and
0..8 data bytes); ``bench`` and ``sim_obc`` turn them into python-can messages or slcan lines.

Identifier (11 bits): ``code << 5 | last << 4 | index``. ``code`` (6 bits) names the message
type (:data:`CAN_CODES`; a lower code wins arbitration), ``index`` (4 bits) is the segment's
place in its transfer and ``last`` marks the transfer's last segment. One transfer carries one
message: ``seq`` (u16 LE) then the payload, and when it takes more than one segment the
serial frame's CRC-16 at the end; segments but the last carry 8 bytes.

:class:`CanReassembler` turns received frames back into ``(seq, msg_type, payload)`` and counts
what it drops (:class:`CanCounters`); :func:`serial_frame_to_can` and :func:`transfer_to_serial`
translate between a transfer and the serial frame with the same type, seq and payload, so that a
serial stream decoder counts sequence gaps, unknown types and malformed payloads exactly as on
the serial line. :func:`frame_bits` counts a frame's bits on the bus (worst-case or exact bit
stuffing) and :func:`can_bus_load` the steady load of a telemetry profile at a bit rate.
"""

from __future__ import annotations

import struct
from binascii import crc_hqx
from dataclasses import asdict, dataclass, field
from typing import NamedTuple

from protocol.budget import (
    HEARTBEAT_RATE_HZ,
    LINK_COUNTERS_RATE_HZ,
    SETPOINT_RATE_HZ,
    TELEMETRY_RATE_HZ,
)
from protocol.framing import CRC_INIT, FRAME_OVERHEAD, FRAME_TIMEOUT_S, HEADER_SIZE, encode_frame
from protocol.messages import (
    Heartbeat,
    LinkCounters,
    MsgType,
    Setpoint,
    Telemetry,
    TelemetryFull,
    TelemetryProfile,
)

#: Message type -> CAN code (identifier bits 10..5), in priority order: ESTOP wins arbitration
#: over everything, SETPOINT over everything else.
CAN_CODES: dict[int, int] = {
    MsgType.ESTOP: 1,
    MsgType.SETPOINT: 2,
    MsgType.DISARM: 3,
    MsgType.FAULT: 4,
    MsgType.STATUS: 5,
    MsgType.HEARTBEAT: 6,
    MsgType.ACK: 7,
    MsgType.NAK: 8,
    MsgType.TELEMETRY: 9,
    MsgType.TELEMETRY_FULL: 10,
    MsgType.ARM: 11,
    MsgType.WAVEFORM: 12,
    MsgType.CONFIG: 13,
    MsgType.GET_CONFIG: 14,
    MsgType.CONFIG_REPORT: 15,
    MsgType.HELLO: 16,
    MsgType.IDENT: 17,
    MsgType.GET_COUNTERS: 18,
    MsgType.LINK_COUNTERS: 19,
}
#: A message of a type without a code of its own (a later minor version's): the type byte
#: leads its payload, on this lowest-priority code.
ESCAPE_CODE = 63
MSG_TYPES_BY_CODE: dict[int, int] = {code: msg_type for msg_type, code in CAN_CODES.items()}

CAN_MAX_DLC = 8
SEQ_SIZE = 2
CRC_SIZE = 2
MAX_SEGMENTS = 16
#: Bytes of payload one classic frame carries whole (with the 2-byte seq)
SINGLE_FRAME_MAX_PAYLOAD = CAN_MAX_DLC - SEQ_SIZE
#: The longest payload a transfer carries: 16 segments of 8 bytes, less seq and CRC
CAN_MAX_PAYLOAD = MAX_SEGMENTS * CAN_MAX_DLC - SEQ_SIZE - CRC_SIZE
#: A transfer still incomplete this long after its first segment is dropped (as SPEC 3, rule 4)
TRANSFER_TIMEOUT_S = FRAME_TIMEOUT_S
#: The bit rates the SPEC's budget tables give, and the one assumed when none is named
CAN_BITRATES = (125_000, 250_000, 500_000, 1_000_000)
NOMINAL_BITRATE = 1_000_000
MIN_CAN_HEADROOM = 0.30

_SEQ = struct.Struct("<H")


class CanFrame(NamedTuple):
    """One classic CAN frame with an 11-bit identifier."""

    arbitration_id: int
    data: bytes


def can_id(code: int, index: int, last: bool) -> int:
    """The 11-bit identifier of segment ``index`` of a transfer on ``code``."""
    if not 0 < code < 64:
        raise ValueError(f"CAN code {code} is outside 1..63")
    if not 0 <= index < MAX_SEGMENTS:
        raise ValueError(f"segment index {index} is outside 0..{MAX_SEGMENTS - 1}")
    return code << 5 | int(last) << 4 | index


def split_id(arbitration_id: int) -> tuple[int, bool, int]:
    """``(code, last, index)`` of an 11-bit identifier."""
    return arbitration_id >> 5, bool(arbitration_id & 0x10), arbitration_id & 0x0F


def single_frame_id(msg_type: int) -> int:
    """The identifier of a message of ``msg_type`` that fits one frame (the DBC's)."""
    return can_id(CAN_CODES[msg_type], 0, True)


def direction_of(msg_type: int) -> str:
    """``"pc_to_obc"`` for types 0x01..0x7F, ``"obc_to_pc"`` for 0x80..0xFF (SPEC 5)."""
    return "pc_to_obc" if msg_type < 0x80 else "obc_to_pc"


def serial_crc(msg_type: int, seq: int, payload: bytes) -> int:
    """The CRC-16 the serial frame of this message carries (SPEC 2): the integrity check of a
    segmented transfer."""
    frame = encode_frame(msg_type, seq, payload)
    return frame[-2] | frame[-1] << 8


def encode_transfer(msg_type: int, seq: int, payload: bytes) -> list[CanFrame]:
    """The CAN frames of one message. ValueError for a payload longer than CAN_MAX_PAYLOAD
    (CAN_MAX_PAYLOAD - 1 for a type without a code) or a type outside 0..255."""
    if not 0 <= msg_type <= 0xFF:
        raise ValueError(f"message type {msg_type} is outside 0..255")
    code = CAN_CODES.get(msg_type)
    body = bytes(payload)
    if code is None:
        code = ESCAPE_CODE
        body = bytes((msg_type,)) + body
    if len(body) > CAN_MAX_PAYLOAD:
        raise ValueError(
            f"payload of {len(payload)} bytes (type 0x{msg_type:02x}) exceeds the CAN "
            f"mapping's {CAN_MAX_PAYLOAD} bytes per transfer"
        )
    seq_bytes = _SEQ.pack(seq & 0xFFFF)
    if len(body) <= SINGLE_FRAME_MAX_PAYLOAD:
        return [CanFrame(can_id(code, 0, True), seq_bytes + body)]
    data = seq_bytes + body + struct.pack("<H", serial_crc(msg_type, seq, bytes(payload)))
    chunks = [data[i : i + CAN_MAX_DLC] for i in range(0, len(data), CAN_MAX_DLC)]
    return [
        CanFrame(can_id(code, index, index == len(chunks) - 1), chunk)
        for index, chunk in enumerate(chunks)
    ]


def serial_frame_to_can(frame: bytes) -> list[CanFrame]:
    """The CAN frames of one complete serial frame (SPEC 2; as ``FrameEncoder`` makes them).
    ValueError if ``frame`` is not one well-formed frame."""
    if len(frame) < FRAME_OVERHEAD or frame[:2] != b"\xa5\x5a":
        raise ValueError(f"not a serial frame: {bytes(frame[:8]).hex()}")
    length, msg_type = frame[2], frame[3]
    if len(frame) != length + FRAME_OVERHEAD:
        raise ValueError(
            f"serial frame of {len(frame)} bytes, its header says {length + FRAME_OVERHEAD}"
        )
    seq = frame[4] | frame[5] << 8
    payload = bytes(frame[HEADER_SIZE : HEADER_SIZE + length])
    if crc_hqx(bytes(frame[2:-2]), CRC_INIT) != frame[-2] | frame[-1] << 8:
        raise ValueError(f"serial frame (type 0x{msg_type:02x}, seq {seq}) fails its CRC")
    return encode_transfer(msg_type, seq, payload)


def transfer_to_serial(seq: int, msg_type: int, payload: bytes) -> bytes:
    """The serial frame with the same type, seq and payload as a received transfer."""
    return encode_frame(msg_type, seq, payload)


@dataclass(slots=True)
class CanCounters:
    """What a CAN receiver saw (SPEC 11.2, 11.3). Definitions (exact, tested):

    frames_rx: frames on the mapping's identifiers of the direction received (standard
        identifiers, data frames, DLC 0..8).
    transfers_accepted: messages reassembled whole (and, segmented, with a matching CRC-16).
    segment_errors: transfers dropped for a segment out of its place (one missing, repeated,
        or a new first segment before the last) or a segment but the last shorter than 8 bytes.
    crc_failures: segmented transfers whose CRC-16 did not match.
    transfer_timeouts: transfers still incomplete TRANSFER_TIMEOUT_S after their first segment.
    malformed_frames: frames of the mapping too short to hold a seq (single frames under 2
        bytes, last segments leaving fewer than 4), or remote frames on its identifiers.
    bytes_discarded: data bytes of the frames that went into no accepted transfer.
    unknown_codes: transfers on a code this receiver does not know (a later minor version's),
        counted at their last segment, skipped.
    foreign_frames: frames that are not the mapping's: extended identifiers, CAN FD, and
        identifiers of the other direction (other nodes on a shared bus; not an error).
    error_frames: error frames the interface reported (set by the bus layer).
    bus_off: times the controller went bus-off (set by the bus layer).
    tx_errors: frames the interface refused to send (set by the bus layer).
    """

    frames_rx: int = 0
    transfers_accepted: int = 0
    segment_errors: int = 0
    crc_failures: int = 0
    transfer_timeouts: int = 0
    malformed_frames: int = 0
    bytes_discarded: int = 0
    unknown_codes: int = 0
    foreign_frames: int = 0
    error_frames: int = 0
    bus_off: int = 0
    tx_errors: int = 0

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


@dataclass(slots=True)
class _Partial:
    next_index: int
    started_s: float | None
    data: bytearray = field(default_factory=bytearray)


class CanReassembler:
    """Received CAN frames -> ``(seq, msg_type, payload)`` per message, in the order their
    transfers complete. ``receives``: the direction this end receives, ``"obc_to_pc"`` (the PC)
    or ``"pc_to_obc"`` (the OBC). Never raises on any frame: what it drops is counted."""

    def __init__(self, receives: str) -> None:
        if receives not in ("obc_to_pc", "pc_to_obc"):
            raise ValueError(f"receives must be 'obc_to_pc' or 'pc_to_obc', not {receives!r}")
        self.receives = receives
        self._codes = {
            code: msg_type
            for code, msg_type in MSG_TYPES_BY_CODE.items()
            if direction_of(msg_type) == receives
        }
        self._other = set(MSG_TYPES_BY_CODE) - set(self._codes)
        self._partials: dict[int, _Partial] = {}
        self.counters = CanCounters()

    def reset(self) -> None:
        """Forget transfers in progress (after a reconnect), without counting them."""
        self._partials.clear()

    def feed(
        self,
        arbitration_id: int,
        data: bytes,
        now_s: float | None = None,
        *,
        is_extended_id: bool = False,
        is_remote_frame: bool = False,
        is_fd: bool = False,
    ) -> list[tuple[int, int, bytes]]:
        """One received frame: the messages it completes (none or one), after those that
        ``expire(now_s)`` drops."""
        c = self.counters
        if now_s is not None:
            self.expire(now_s)
        if is_extended_id or is_fd or not 0 <= arbitration_id < 0x800:
            c.foreign_frames += 1
            return []
        code, last, index = split_id(arbitration_id)
        if code in self._other or code == 0:
            c.foreign_frames += 1
            return []
        data = bytes(data)
        c.frames_rx += 1
        if is_remote_frame or len(data) > CAN_MAX_DLC:
            c.malformed_frames += 1
            c.bytes_discarded += len(data) if not is_remote_frame else 0
            return []
        partial = self._partials.get(code)
        if index == 0:
            if partial is not None:  # the last segment of the transfer before never came
                self._drop(code, segment_error=True)
            if last:  # a single frame
                return self._complete(code, data, segmented=False)
            if len(data) != CAN_MAX_DLC:
                c.segment_errors += 1
                c.bytes_discarded += len(data)
                return []
            self._partials[code] = _Partial(1, now_s, bytearray(data))
            return []
        if partial is None or partial.next_index != index:
            if partial is not None:
                self._drop(code, segment_error=True)
            else:
                c.segment_errors += 1
            c.bytes_discarded += len(data)
            return []
        partial.data += data
        partial.next_index += 1
        if last:
            del self._partials[code]
            return self._complete(code, bytes(partial.data), segmented=True)
        if len(data) != CAN_MAX_DLC:
            self._drop(code, segment_error=True)
        return []

    def expire(self, now_s: float) -> None:
        """Drop the transfers incomplete TRANSFER_TIMEOUT_S after their first segment."""
        for code, partial in list(self._partials.items()):
            if partial.started_s is not None and now_s - partial.started_s > TRANSFER_TIMEOUT_S:
                self._drop(code, segment_error=False)

    def _drop(self, code: int, *, segment_error: bool) -> None:
        partial = self._partials.pop(code)
        if segment_error:
            self.counters.segment_errors += 1
        else:
            self.counters.transfer_timeouts += 1
        self.counters.bytes_discarded += len(partial.data)

    def _complete(self, code: int, data: bytes, *, segmented: bool) -> list[tuple[int, int, bytes]]:
        c = self.counters
        tail = CRC_SIZE if segmented else 0
        if len(data) < SEQ_SIZE + tail + (code == ESCAPE_CODE):
            c.malformed_frames += 1
            c.bytes_discarded += len(data)
            return []
        seq = data[0] | data[1] << 8
        body = data[SEQ_SIZE : len(data) - tail]
        if code == ESCAPE_CODE:
            msg_type, payload = body[0], body[1:]
        elif code in self._codes:
            msg_type, payload = self._codes[code], body
        else:
            c.unknown_codes += 1
            c.bytes_discarded += len(data)
            return []
        if segmented and serial_crc(msg_type, seq, payload) != data[-2] | data[-1] << 8:
            c.crc_failures += 1
            c.bytes_discarded += len(data)
            return []
        c.transfers_accepted += 1
        return [(seq, msg_type, payload)]


# ---------------------------------------------------------------------------- bits on the bus

#: Bits of a classic base-format data frame outside its data field and stuffing: SOF 1,
#: identifier 11, RTR 1, IDE 1, r0 1, DLC 4, CRC 15, CRC delimiter 1, ACK 2, EOF 7, IFS 3
FRAME_FIXED_BITS = 47
#: Of those, the bits bit stuffing applies to (SOF to the end of the CRC)
STUFFED_FIXED_BITS = 34


def worst_case_frame_bits(dlc: int) -> int:
    """Bits a base-format frame of ``dlc`` data bytes takes on the bus with the most stuff bits
    it can have (one per 4 bits after the first of the stuffed region; Davis et al. 2007),
    interframe space included: 8 data bytes, 135 bits."""
    if not 0 <= dlc <= CAN_MAX_DLC:
        raise ValueError(f"DLC {dlc} is outside 0..8")
    stuffed = STUFFED_FIXED_BITS + 8 * dlc
    return FRAME_FIXED_BITS + 8 * dlc + (stuffed - 1) // 4


def _crc15(bits: list[int]) -> int:
    crc = 0
    for bit in bits:
        crc_next = bit ^ (crc >> 14 & 1)
        crc = crc << 1 & 0x7FFF
        if crc_next:
            crc ^= 0x4599
    return crc


def exact_frame_bits(frame: CanFrame) -> int:
    """Bits this frame takes on the bus: its stuffed SOF..CRC bit stream (CRC-15 computed, a
    stuff bit after every five equal bits) plus the fixed tail, interframe space included."""
    dlc = len(frame.data)
    bits = [0]  # SOF
    bits += [frame.arbitration_id >> (10 - i) & 1 for i in range(11)]
    bits += [0, 0, 0]  # RTR (data frame), IDE (base format), r0
    bits += [dlc >> (3 - i) & 1 for i in range(4)]
    for byte in frame.data:
        bits += [byte >> (7 - i) & 1 for i in range(8)]
    crc = _crc15(bits)
    bits += [crc >> (14 - i) & 1 for i in range(15)]
    stuff = 0
    run_bit, run = -1, 0
    for bit in bits:
        if bit == run_bit:
            run += 1
        else:
            run_bit, run = bit, 1
        if run == 5:  # a stuff bit of the other level follows, and starts a new run
            stuff += 1
            run_bit, run = 1 - bit, 1
    return FRAME_FIXED_BITS + 8 * dlc + stuff


def frame_bits(frame: CanFrame, *, worst_case: bool = True) -> int:
    """Bits on the bus of one frame (worst-case stuffing, or this frame's own)."""
    return worst_case_frame_bits(len(frame.data)) if worst_case else exact_frame_bits(frame)


def transfer_bits(msg_type: int, payload_size: int) -> int:
    """Worst-case bits of one message of ``payload_size`` bytes."""
    frames = encode_transfer(msg_type, 0, bytes(payload_size))
    return sum(worst_case_frame_bits(len(f.data)) for f in frames)


@dataclass(frozen=True, slots=True)
class CanBusLoad:
    """Steady worst-case load of the bus (both directions share it) for a telemetry profile."""

    profile: TelemetryProfile
    bitrate: int
    telemetry_bits_per_s: int
    setpoint_bits_per_s: int
    other_bits_per_s: int  # heartbeats and LINK_COUNTERS

    @property
    def bits_per_s(self) -> int:
        return self.telemetry_bits_per_s + self.setpoint_bits_per_s + self.other_bits_per_s

    @property
    def utilisation(self) -> float:
        return self.bits_per_s / self.bitrate

    @property
    def headroom(self) -> float:
        return 1.0 - self.utilisation

    @property
    def fits(self) -> bool:
        return self.headroom >= MIN_CAN_HEADROOM


def can_bus_load(profile: TelemetryProfile | int, bitrate: int) -> CanBusLoad:
    """Worst-case load of 500 Hz telemetry of ``profile``, 500 Hz setpoints, 20 Hz heartbeats
    and 1 Hz LINK_COUNTERS at ``bitrate`` bit/s."""
    if bitrate <= 0:
        raise ValueError(f"CAN bit rate must be positive, got {bitrate}")
    profile = TelemetryProfile(profile)
    telemetry = (
        transfer_bits(MsgType.TELEMETRY, Telemetry.LAYOUT.size)
        if profile == TelemetryProfile.STANDARD
        else transfer_bits(MsgType.TELEMETRY_FULL, TelemetryFull.LAYOUT.size)
    )
    return CanBusLoad(
        profile=profile,
        bitrate=bitrate,
        telemetry_bits_per_s=telemetry * TELEMETRY_RATE_HZ,
        setpoint_bits_per_s=transfer_bits(MsgType.SETPOINT, Setpoint.LAYOUT.size)
        * SETPOINT_RATE_HZ,
        other_bits_per_s=transfer_bits(MsgType.HEARTBEAT, Heartbeat.LAYOUT.size) * HEARTBEAT_RATE_HZ
        + transfer_bits(MsgType.LINK_COUNTERS, LinkCounters.LAYOUT.size) * LINK_COUNTERS_RATE_HZ,
    )


class CanBusLoadError(ValueError):
    """A telemetry profile does not fit the CAN bit rate with the required headroom."""


def check_can_profile_fits(profile: TelemetryProfile | int, bitrate: int) -> CanBusLoad:
    """The load, or CanBusLoadError naming the profile, the load and the bit rate needed."""
    load = can_bus_load(profile, bitrate)
    if not load.fits:
        need = load.bits_per_s / (1.0 - MIN_CAN_HEADROOM)
        fitting = [b for b in CAN_BITRATES if b >= need]
        hint = f"; use {fitting[0]} bit/s" if fitting else "; no classic CAN bit rate fits it"
        raise CanBusLoadError(
            f"telemetry profile {load.profile.name.lower()} loads the CAN bus with "
            f"{load.bits_per_s} bit/s (worst-case stuffing), {load.utilisation * 100:.0f}% of "
            f"{bitrate} bit/s; at least {MIN_CAN_HEADROOM * 100:.0f}% headroom is required "
            f"(>= {need:.0f} bit/s){hint}"
        )
    return load
