"""Message types of the PC <-> OBC link: one immutable named tuple per message, with its codec.

Fields hold the values exactly as they travel (integers in the units their names carry:
``ref_mdeg`` is millidegrees, ``u_mv`` millivolts, ``current_ma`` milliamperes), so a decode is a
single ``struct.unpack_from`` and ``decode(encode(m)) == m`` holds exactly. Properties give the
engineering units (``ref_deg``, ``u_v``, ``current_a``). Layouts are little-endian and packed; see
``protocol/SPEC.md`` for the C structs.

Forward compatibility (minor versions): a receiver accepts a payload *longer* than the layout it
knows and ignores the trailing bytes (a newer minor version appends fields only at the end);
a payload shorter than the layout is malformed.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from enum import IntEnum, IntFlag
from typing import Any, ClassVar, NamedTuple

PROTOCOL_MAJOR = 1
PROTOCOL_MINOR = 1

MDEG_PER_DEG = 1000  # the wire's units: angles in mdeg, voltages in mV, currents in mA
MV_PER_V = 1000
MA_PER_A = 1000


class MsgType(IntEnum):
    """Message type byte. PC -> OBC in 0x01..0x7F, OBC -> PC in 0x80..0xFF."""

    HELLO = 0x01
    SETPOINT = 0x02
    CONFIG = 0x03
    GET_CONFIG = 0x04
    ARM = 0x05
    DISARM = 0x06
    ESTOP = 0x07
    HEARTBEAT = 0x08
    WAVEFORM = 0x09
    GET_COUNTERS = 0x0A

    IDENT = 0x81
    ACK = 0x82
    NAK = 0x83
    CONFIG_REPORT = 0x84
    TELEMETRY = 0x85
    TELEMETRY_FULL = 0x86
    STATUS = 0x87
    FAULT = 0x88
    LINK_COUNTERS = 0x89


class ControllerKind(IntEnum):
    PID = 0  # eq. (16) of the paper
    MPID = 1  # eqs. (17)-(18): the error replaced by sign(e) sqrt(|e|)


class FeedbackSource(IntEnum):
    ENCODER = 0  # motor side, through the gear model
    POT = 1  # fin side (potentiometer)


class TelemetryProfile(IntEnum):
    STANDARD = 0  # TELEMETRY at 500 Hz, one control-loop sample per frame
    FULL_RATE = 1  # TELEMETRY_FULL at 500 Hz, the four 2 kHz samples since the last frame


class ReferenceMode(IntEnum):
    HOLD = 0  # each setpoint held until the next (zero-order hold)
    LINEAR = 1  # first-order hold between consecutive setpoints at the 500 Hz stream rate


class GearModel(IntEnum):
    CONSTANT = 0  # N = N0
    COS = 1  # N(alpha) = N0 / cos(alpha)  (eq. 14); fin angle = atan(sinh(theta_m / N0))


class ObcState(IntEnum):
    DISARMED = 0
    ARMED = 1
    ESTOP = 2  # latched: DISARM then ARM to leave it
    FAULT = 3  # disarmed by a fault; ARM to leave it once the cause is gone


class NakCode(IntEnum):
    OUT_OF_RANGE = 1  # a value beyond its limit (detail: the value, in the field's wire unit)
    NOT_ARMED = 2
    BAD_CONFIG = 3  # detail: index of the offending CONFIG field
    UNSUPPORTED = 4  # unknown enum value or capability not present
    BUSY = 5
    MALFORMED = 6  # payload too short for its type
    VERSION = 7  # incompatible protocol major version (detail: the OBC's major)
    LATCHED = 8  # e-stop latched: DISARM first


class FaultCode(IntEnum):
    WATCHDOG = 1  # no valid frame for the watchdog period (detail: ms since last frame)
    LIMIT = 2  # fin at an end stop or beyond the travel limit (detail: fin mdeg)
    SENSOR_DISAGREEMENT = 3  # encoder vs potentiometer (detail: difference in mdeg)
    OVERRUN = 4  # control loop missed its deadline (detail: ticks late)
    ESTOP = 5


class StatusReason(IntEnum):
    COMMAND = 0  # ARM/DISARM/ESTOP received
    FAULT = 1
    BOOT = 2


class TelemetryFlag(IntFlag):
    SATURATED = 0x01  # controller output at its limit (current at +-I_max)
    RATE_LIMITED = 0x02  # motor at its speed limit
    END_STOP = 0x04  # fin against a mechanical end stop
    LATE_SETPOINT = 0x08  # a setpoint arrived after its tick (applied at once) since last frame
    DRIVER_ENABLED = 0x10
    WAVEFORM_ACTIVE = 0x20  # the on-OBC waveform generator supplies the reference


class Capability(IntFlag):
    FULL_RATE = 0x01
    WAVEFORM = 0x02
    MPID = 0x04
    POT_FEEDBACK = 0x08
    ENCODER_FEEDBACK = 0x10
    LOCKSTEP = 0x20  # emulator: time advances only as far as the host allows


class WaveformKind(IntEnum):
    STOP = 0
    SQUARE = 1
    SINE = 2


def enum_or_int(enum: type[IntEnum], value: int) -> IntEnum | int:
    """The member, or the number itself for a value this end does not know: a newer minor
    version may send one, and it is tolerated (SPEC section 4)."""
    try:
        return enum(value)
    except ValueError:
        return value


def enum_name(enum: type[IntEnum], value: int) -> str:
    """The member's name, or ``unknown <Enum> <value>`` for a value this end does not know."""
    member = enum_or_int(enum, value)
    return member.name if isinstance(member, IntEnum) else f"unknown {enum.__name__} {value}"


# --------------------------------------------------------------------------------------------
# Registry


MESSAGE_CLASSES: dict[int, type] = {}
# (buffer, payload offset, payload length) -> message, or None when the payload is too short
DECODERS: dict[int, Callable[[Any, int, int], Any]] = {}


def _fixed_decoder(cls: type, layout: struct.Struct) -> Callable[[Any, int, int], Any]:
    size = layout.size
    unpack_from = layout.unpack_from
    new = tuple.__new__
    # a message that grew in a minor version (fields appended) also decodes from the shorter
    # payload of the first version that had it, the newer fields at their defaults (SPEC 4)
    first: struct.Struct | None = getattr(cls, "FIRST_LAYOUT", None)
    defaults: tuple[Any, ...] = ()
    if first is not None:
        names = cls._fields[len(first.unpack(bytes(first.size))) :]  # type: ignore[attr-defined]
        defaults = tuple(cls._field_defaults[name] for name in names)  # type: ignore[attr-defined]

    def decode(buf: Any, offset: int, length: int) -> Any:
        if length >= size:
            return new(cls, unpack_from(buf, offset))
        if first is not None and length >= first.size:
            return new(cls, first.unpack_from(buf, offset) + defaults)
        return None

    return decode


def _register(cls: type, decode: Callable[[Any, int, int], Any] | None = None) -> type:
    msg_type = cls.TYPE  # type: ignore[attr-defined]
    if msg_type in MESSAGE_CLASSES:
        raise RuntimeError(f"message type 0x{msg_type:02X} registered twice")
    MESSAGE_CLASSES[msg_type] = cls
    DECODERS[msg_type] = decode or _fixed_decoder(cls, cls.LAYOUT)  # type: ignore[attr-defined]
    return cls


def decode_payload(msg_type: int, payload: bytes) -> Any:
    """Decode one payload of a known type; raises ValueError if unknown or too short."""
    decoder = DECODERS.get(msg_type)
    if decoder is None:
        raise ValueError(f"unknown message type 0x{msg_type:02X}")
    msg = decoder(payload, 0, len(payload))
    if msg is None:
        raise ValueError(f"payload of {len(payload)} bytes too short for type 0x{msg_type:02X}")
    return msg


def _fixed_payload(self: Any) -> bytes:
    layout: struct.Struct = self.LAYOUT
    return layout.pack(*self)


def mdeg_to_deg(angle_mdeg: int) -> float:
    return angle_mdeg / MDEG_PER_DEG


def deg_to_mdeg(angle_deg: float) -> int:
    """Quantise an angle to the wire's millidegree grid (round half away from zero)."""
    scaled = angle_deg * MDEG_PER_DEG
    return int(scaled + 0.5) if scaled >= 0 else -int(-scaled + 0.5)


# --------------------------------------------------------------------------------------------
# PC -> OBC


class _HelloFields(NamedTuple):
    proto_major: int = PROTOCOL_MAJOR
    proto_minor: int = PROTOCOL_MINOR
    reserved: int = 0


class Hello(_HelloFields):
    """Opens a session; the OBC answers IDENT (or NAK VERSION on a major mismatch)."""

    __slots__ = ()

    TYPE: ClassVar[MsgType] = MsgType.HELLO
    LAYOUT: ClassVar[struct.Struct] = struct.Struct("<BBH")
    payload = _fixed_payload


class _SetpointFields(NamedTuple):
    apply_tick: int
    ref_mdeg: int


class Setpoint(_SetpointFields):
    """Fin angle reference, applied at OBC tick ``apply_tick`` and held until the next one."""

    __slots__ = ()

    TYPE: ClassVar[MsgType] = MsgType.SETPOINT
    LAYOUT: ClassVar[struct.Struct] = struct.Struct("<Ih")
    payload = _fixed_payload

    @classmethod
    def from_deg(cls, apply_tick: int, ref_deg: float) -> Setpoint:
        return cls(apply_tick, deg_to_mdeg(ref_deg))

    @property
    def ref_deg(self) -> float:
        return self.ref_mdeg / MDEG_PER_DEG


_CONFIG_FORMAT = "BBBBffffHHHH"


class _ConfigFields(NamedTuple):
    controller: int = ControllerKind.PID
    feedback: int = FeedbackSource.ENCODER
    telemetry_profile: int = TelemetryProfile.STANDARD
    reference_mode: int = ReferenceMode.LINEAR
    kp_v_per_deg: float = 1.5
    ki_v_per_deg_s: float = 0.1
    kd_v_s_per_deg: float = 0.1
    output_limit_v: float = 2.5
    fin_limit_mdeg: int = 10_000  # |setpoint| above this is refused
    watchdog_ms: int = 100  # 0 disables the watchdog
    disagreement_limit_mdeg: int = 1_000  # |pot - encoder-side angle| that raises a FAULT
    reserved2: int = 0


class Config(_ConfigFields):
    """Controller and safety configuration. Gains are continuous-time, on the error in fin
    degrees with the output in volts: Kp V/deg, Ki V/(deg s), Kd V s/deg."""

    __slots__ = ()

    TYPE: ClassVar[MsgType] = MsgType.CONFIG
    LAYOUT: ClassVar[struct.Struct] = struct.Struct("<" + _CONFIG_FORMAT)
    payload = _fixed_payload

    def config_hash(self) -> int:
        """CRC-32 (binascii.crc32, the zlib/IEEE polynomial) of this CONFIG payload."""
        import binascii

        return binascii.crc32(self.LAYOUT.pack(*self))


class _GetConfigFields(NamedTuple):
    pass


class GetConfig(_GetConfigFields):
    __slots__ = ()

    TYPE: ClassVar[MsgType] = MsgType.GET_CONFIG
    LAYOUT: ClassVar[struct.Struct] = struct.Struct("<")
    payload = _fixed_payload


class _ArmFields(NamedTuple):
    pass


class Arm(_ArmFields):
    __slots__ = ()

    TYPE: ClassVar[MsgType] = MsgType.ARM
    LAYOUT: ClassVar[struct.Struct] = struct.Struct("<")
    payload = _fixed_payload


class _DisarmFields(NamedTuple):
    pass


class Disarm(_DisarmFields):
    __slots__ = ()

    TYPE: ClassVar[MsgType] = MsgType.DISARM
    LAYOUT: ClassVar[struct.Struct] = struct.Struct("<")
    payload = _fixed_payload


class _EStopFields(NamedTuple):
    pass


class EStop(_EStopFields):
    __slots__ = ()

    TYPE: ClassVar[MsgType] = MsgType.ESTOP
    LAYOUT: ClassVar[struct.Struct] = struct.Struct("<")
    payload = _fixed_payload


class _GetCountersFields(NamedTuple):
    pass


class GetCounters(_GetCountersFields):
    __slots__ = ()

    TYPE: ClassVar[MsgType] = MsgType.GET_COUNTERS
    LAYOUT: ClassVar[struct.Struct] = struct.Struct("<")
    payload = _fixed_payload


class _HeartbeatFields(NamedTuple):
    host_time_us: int = 0  # low 32 bits of the host's monotonic clock, microseconds
    lockstep_until_tick: int = 0


class Heartbeat(_HeartbeatFields):
    """Keeps the OBC watchdog fed. ``lockstep_until_tick`` lets a lockstep emulator advance its
    clock while no setpoints stream (0: no request); hardware ignores it."""

    __slots__ = ()

    TYPE: ClassVar[MsgType] = MsgType.HEARTBEAT
    LAYOUT: ClassVar[struct.Struct] = struct.Struct("<II")
    payload = _fixed_payload


class _WaveformFields(NamedTuple):
    kind: int = WaveformKind.STOP
    reserved: int = 0
    amplitude_mdeg: int = 0
    offset_mdeg: int = 0
    cycles: int = 0  # 0: until stopped
    freq_mhz: int = 0  # millihertz
    start_tick: int = 0


class Waveform(_WaveformFields):
    """On-OBC waveform generator: the OBC computes the reference itself from ``start_tick``.
    Setpoints received while it runs are refused with NAK BUSY."""

    __slots__ = ()

    TYPE: ClassVar[MsgType] = MsgType.WAVEFORM
    LAYOUT: ClassVar[struct.Struct] = struct.Struct("<BBhhHII")
    payload = _fixed_payload


# --------------------------------------------------------------------------------------------
# OBC -> PC


class _IdentFields(NamedTuple):
    proto_major: int
    proto_minor: int
    emulated: int  # 1: emulated OBC, 0: hardware
    gear_model: int  # GearModel
    firmware_id: bytes  # 8 bytes, NUL padded ASCII
    fw_major: int
    fw_minor: int
    fw_patch: int
    reserved: int
    tick_rate_hz: int
    telemetry_rate_hz: int
    encoder_counts_per_rev: int
    max_current_ma: int
    gear_ratio: float  # N0, total ratio motor -> fin at alpha = 0
    pot_deg_per_lsb: float
    load_nm_per_lsb: float
    fin_limit_mdeg: int
    output_limit_mv: int
    capabilities: int  # Capability bits


class Ident(_IdentFields):
    """The OBC's identity and the scalings the PC needs to convert raw telemetry."""

    __slots__ = ()

    TYPE: ClassVar[MsgType] = MsgType.IDENT
    LAYOUT: ClassVar[struct.Struct] = struct.Struct("<BBBB8sBBBBHHHHfffHHI")
    payload = _fixed_payload

    @property
    def firmware_name(self) -> str:
        return self.firmware_id.rstrip(b"\0").decode("ascii", "replace")

    @property
    def firmware_version(self) -> str:
        return f"{self.fw_major}.{self.fw_minor}.{self.fw_patch}"

    @property
    def max_current_a(self) -> float:
        return self.max_current_ma / MA_PER_A

    @property
    def fin_limit_deg(self) -> float:
        return self.fin_limit_mdeg / MDEG_PER_DEG


class _AckFields(NamedTuple):
    cmd_type: int
    reserved: int
    cmd_seq: int  # sequence number of the acknowledged frame


class Ack(_AckFields):
    __slots__ = ()

    TYPE: ClassVar[MsgType] = MsgType.ACK
    LAYOUT: ClassVar[struct.Struct] = struct.Struct("<BBH")
    payload = _fixed_payload


class _NakFields(NamedTuple):
    cmd_type: int
    code: int  # NakCode
    cmd_seq: int
    detail: int  # the offending value in its wire unit, or a field index (see NakCode)


class Nak(_NakFields):
    __slots__ = ()

    TYPE: ClassVar[MsgType] = MsgType.NAK
    LAYOUT: ClassVar[struct.Struct] = struct.Struct("<BBHi")
    payload = _fixed_payload


class _ConfigReportFields(NamedTuple):
    controller: int
    feedback: int
    telemetry_profile: int
    reference_mode: int
    kp_v_per_deg: float
    ki_v_per_deg_s: float
    kd_v_s_per_deg: float
    output_limit_v: float
    fin_limit_mdeg: int
    watchdog_ms: int
    disagreement_limit_mdeg: int
    reserved2: int
    config_hash: int


class ConfigReport(_ConfigReportFields):
    """The active configuration (CONFIG's fields in CONFIG's order) and its CRC-32 hash."""

    __slots__ = ()

    TYPE: ClassVar[MsgType] = MsgType.CONFIG_REPORT
    LAYOUT: ClassVar[struct.Struct] = struct.Struct("<" + _CONFIG_FORMAT + "I")
    payload = _fixed_payload

    @classmethod
    def of(cls, config: Config) -> ConfigReport:
        return cls(*config, config.config_hash())

    def config(self) -> Config:
        return Config._make(self[: len(Config._fields)])

    @property
    def fin_limit_deg(self) -> float:
        return self.fin_limit_mdeg / MDEG_PER_DEG

    @property
    def disagreement_limit_deg(self) -> float:
        return self.disagreement_limit_mdeg / MDEG_PER_DEG


class _TelemetryFields(NamedTuple):
    tick: int  # OBC 2 kHz tick of the sample
    ref_mdeg: int  # reference actually applied
    encoder_count: int  # motor encoder, 1024 counts/rev (IDENT)
    pot_raw: int  # potentiometer ADC, signed; deg = pot_raw * pot_deg_per_lsb
    load_raw: int  # load-cell ADC, signed; N m = load_raw * load_nm_per_lsb
    u_mv: int  # controller output, mV
    current_ma: int  # commanded driver current, mA
    state: int  # ObcState
    flags: int  # TelemetryFlag bits


class Telemetry(_TelemetryFields):
    """Standard profile, 500 Hz: the control-loop sample of the frame's tick."""

    __slots__ = ()

    TYPE: ClassVar[MsgType] = MsgType.TELEMETRY
    LAYOUT: ClassVar[struct.Struct] = struct.Struct("<IhihhhhBB")
    payload = _fixed_payload

    @property
    def ref_deg(self) -> float:
        return self.ref_mdeg / MDEG_PER_DEG

    @property
    def u_v(self) -> float:
        return self.u_mv / 1000.0

    @property
    def current_a(self) -> float:
        return self.current_ma / 1000.0


class _TelemetrySampleFields(NamedTuple):
    ref_mdeg: int
    encoder_count: int
    pot_raw: int
    load_raw: int
    u_mv: int
    current_ma: int
    flags: int


class TelemetrySample(_TelemetrySampleFields):
    """One 2 kHz control-loop sample inside TELEMETRY_FULL (same units as TELEMETRY)."""

    __slots__ = ()

    LAYOUT: ClassVar[struct.Struct] = struct.Struct("<hihhhhB")


SAMPLES_PER_FULL_FRAME = 4
_FULL_LAYOUT = struct.Struct("<IB" + "hihhhhB" * SAMPLES_PER_FULL_FRAME)


class _TelemetryFullFields(NamedTuple):
    tick: int  # tick of the last sample
    state: int
    samples: tuple[TelemetrySample, ...]


class TelemetryFull(_TelemetryFullFields):
    """Full-rate profile, 500 Hz: the four 2 kHz samples at ticks tick-3 .. tick."""

    __slots__ = ()

    TYPE: ClassVar[MsgType] = MsgType.TELEMETRY_FULL
    LAYOUT: ClassVar[struct.Struct] = _FULL_LAYOUT

    def payload(self) -> bytes:
        if len(self.samples) != SAMPLES_PER_FULL_FRAME:
            raise ValueError(f"TELEMETRY_FULL carries exactly {SAMPLES_PER_FULL_FRAME} samples")
        flat: list[int] = [self.tick, self.state]
        for sample in self.samples:
            flat.extend(sample)
        return _FULL_LAYOUT.pack(*flat)


def _decode_full(buf: Any, offset: int, length: int) -> TelemetryFull | None:
    if length < _FULL_LAYOUT.size:
        return None
    values = _FULL_LAYOUT.unpack_from(buf, offset)
    n = len(TelemetrySample._fields)
    samples = tuple(
        TelemetrySample._make(values[2 + k * n : 2 + (k + 1) * n])
        for k in range(SAMPLES_PER_FULL_FRAME)
    )
    return TelemetryFull(values[0], values[1], samples)


class _StatusFields(NamedTuple):
    tick: int
    state: int  # ObcState after the change
    prev_state: int
    reason: int  # StatusReason
    reserved: int = 0


class Status(_StatusFields):
    """State transition of the OBC (sent on every change)."""

    __slots__ = ()

    TYPE: ClassVar[MsgType] = MsgType.STATUS
    LAYOUT: ClassVar[struct.Struct] = struct.Struct("<IBBBB")
    payload = _fixed_payload


class _FaultFields(NamedTuple):
    tick: int
    code: int  # FaultCode
    state: int  # ObcState after the fault
    reserved: int
    detail: int  # see FaultCode


class Fault(_FaultFields):
    """A fault event; the OBC has already disarmed (zero current) when it sends this."""

    __slots__ = ()

    TYPE: ClassVar[MsgType] = MsgType.FAULT
    LAYOUT: ClassVar[struct.Struct] = struct.Struct("<IBBHi")
    payload = _fixed_payload


class _LinkCountersFields(NamedTuple):
    tick: int
    frames_rx: int
    crc_failures: int
    header_failures: int
    bytes_discarded: int
    seq_gaps: int
    frames_lost: int
    unknown_types: int
    malformed: int
    late_setpoints: int
    frames_tx: int
    overruns: int
    frame_timeouts: int = 0  # protocol 1.1


class LinkCounters(_LinkCountersFields):
    """The OBC's own link statistics for the PC -> OBC direction (1 Hz and on GET_COUNTERS)."""

    __slots__ = ()

    TYPE: ClassVar[MsgType] = MsgType.LINK_COUNTERS
    LAYOUT: ClassVar[struct.Struct] = struct.Struct("<13I")
    FIRST_LAYOUT: ClassVar[struct.Struct] = struct.Struct("<12I")  # protocol 1.0
    payload = _fixed_payload


Message = (
    Hello
    | Setpoint
    | Config
    | GetConfig
    | Arm
    | Disarm
    | EStop
    | Heartbeat
    | Waveform
    | GetCounters
    | Ident
    | Ack
    | Nak
    | ConfigReport
    | Telemetry
    | TelemetryFull
    | Status
    | Fault
    | LinkCounters
)

for _cls in (
    Hello,
    Setpoint,
    Config,
    GetConfig,
    Arm,
    Disarm,
    EStop,
    Heartbeat,
    Waveform,
    GetCounters,
    Ident,
    Ack,
    Nak,
    ConfigReport,
    Telemetry,
    Status,
    Fault,
    LinkCounters,
):
    _register(_cls)
_register(TelemetryFull, _decode_full)
