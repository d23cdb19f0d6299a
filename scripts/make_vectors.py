"""Regenerate protocol/vectors.json, the machine-readable test vectors of protocol/SPEC.md.

Run after a deliberate change of the wire format (and bump the protocol version):
    python scripts/make_vectors.py
The tests load the file and check both directions (hex -> fields, fields -> hex), and the
corrupted streams against the exact decoder counters they list.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import protocol as p
from protocol import can
from protocol.framing import encode_frame

OUT = Path(__file__).resolve().parent.parent / "protocol" / "vectors.json"


def fields_of(msg) -> dict:
    out = {}
    for name, value in zip(msg._fields, msg, strict=True):
        if isinstance(value, bytes):
            out[name] = {"hex": value.hex()}
        elif isinstance(value, tuple):
            out[name] = [fields_of(v) for v in value]
        else:
            out[name] = value
    return out


SAMPLES = [
    (p.Hello(1, 0, 0), 0),
    (p.Setpoint(2000, 10000), 1),
    (p.Setpoint(0xFFFFFFFF, -10000), 65535),
    (p.Config(1, 0, 0, 0, 1.5, 0.1, 0.1, 2.5, 10000, 100, 1000, 0), 2),
    (p.GetConfig(), 3),
    (p.Arm(), 4),
    (p.Disarm(), 5),
    (p.EStop(), 6),
    (p.Heartbeat(123456789, 0), 7),
    (p.Waveform(p.WaveformKind.SINE, 0, 10000, 0, 5, 500, 4000), 8),
    (p.GetCounters(), 9),
    (
        p.Ident(
            1,
            0,
            1,
            p.GearModel.COS,
            b"SIM-OBC\0",
            0,
            1,
            0,
            0,
            2000,
            500,
            1024,
            6500,
            395.0,
            60 / 4096,
            80 / 65536,
            10000,
            2500,
            0x3F,
        ),
        0,
    ),
    (p.Ack(p.MsgType.CONFIG, 0, 2), 1),
    (p.Nak(p.MsgType.SETPOINT, p.NakCode.OUT_OF_RANGE, 10, 12000), 2),
    (p.ConfigReport.of(p.Config()), 3),
    (p.Telemetry(1234, 10000, -5, 100, -200, 2500, 6500, 1, 0x11), 4),
    (p.Telemetry(0, -1, 0x7FFFFFFF, -2048, 32767, -2500, -6500, 0, 0), 5),
    (
        p.TelemetryFull(
            8,
            1,
            tuple(p.TelemetrySample(100 * k, k, k, -k, 10 * k, 20 * k, 0x10) for k in range(4)),
        ),
        6,
    ),
    (p.Status(40, p.ObcState.ARMED, p.ObcState.DISARMED, 0), 7),
    (p.Fault(200, p.FaultCode.WATCHDOG, p.ObcState.DISARMED, 0, 105), 8),
    (p.LinkCounters(2000, 1000, 1, 2, 30, 1, 3, 0, 0, 4, 1500, 0, 2), 9),
]

# payloads of the first protocol version that had the message, shorter than today's layout:
# a receiver decodes them with the appended fields at their defaults (SPEC section 4)
FIRST_VERSION_SAMPLES = [
    (p.LinkCounters(2000, 1000, 1, 2, 30, 1, 3, 0, 0, 4, 1500, 0), "1.0", 9),
]


def corrupted_streams() -> list[dict]:
    t0 = encode_frame(p.MsgType.TELEMETRY, 0, p.Telemetry(4, 1, 2, 3, 4, 5, 6, 1, 0).payload())
    t1 = encode_frame(p.MsgType.TELEMETRY, 1, p.Telemetry(8, 1, 2, 3, 4, 5, 6, 1, 0).payload())
    t2 = encode_frame(p.MsgType.TELEMETRY, 2, p.Telemetry(12, 1, 2, 3, 4, 5, 6, 1, 0).payload())
    t5 = encode_frame(p.MsgType.TELEMETRY, 5, p.Telemetry(24, 1, 2, 3, 4, 5, 6, 1, 0).payload())
    flipped = bytearray(t1)
    flipped[10] ^= 0x04  # a payload bit: CRC failure
    bad_header = bytearray(t1)
    bad_header[3] ^= 0x01  # the type byte: header check failure
    unknown = encode_frame(0x7E, 1, b"\x01\x02\x03")
    short = encode_frame(p.MsgType.TELEMETRY, 1, b"\x00" * 5)
    # a false sync whose header claims 200 bytes: must not swallow the frame after it
    false_sync = b"\xa5\x5a\xc8\x85\x00\x00\x00"
    oversize = bytearray(encode_frame(p.MsgType.TELEMETRY, 1, b""))[:7]
    oversize[2] = 0xF0  # 240 > MAX_PAYLOAD, header check recomputed below
    from binascii import crc_hqx

    oversize[6] = crc_hqx(bytes(oversize[2:6]), 0xFFFF) & 0xFF

    def case(name, parts, counters, types):
        zero = {k: 0 for k in p.DecoderCounters().as_dict()}
        zero.update(counters)
        return {
            "name": name,
            "hex": b"".join(parts).hex(),
            "counters": zero,
            "message_types": types,
        }

    tel = int(p.MsgType.TELEMETRY)
    return [
        case("clean", [t0, t1, t2], {"frames_accepted": 3}, [tel] * 3),
        case(
            "garbage_between",
            [b"\x00\xff\x13", t0, b"\xa5\x00", t1, b"\xa5", t2],
            {"frames_accepted": 3, "bytes_discarded": 6},
            [tel] * 3,
        ),
        case(
            "bit_flip_payload",
            [t0, bytes(flipped), t2],
            {
                "frames_accepted": 2,
                "crc_failures": 1,
                "bytes_discarded": 29,
                "seq_gaps": 1,
                "frames_lost": 1,
            },
            [tel] * 2,
        ),
        case(
            "bit_flip_header",
            [t0, bytes(bad_header), t2],
            {
                "frames_accepted": 2,
                "header_failures": 1,
                "bytes_discarded": 29,
                "seq_gaps": 1,
                "frames_lost": 1,
            },
            [tel] * 2,
        ),
        case(
            "truncated_frame",
            [t0, t1[:15], t2],
            {
                "frames_accepted": 2,
                "crc_failures": 1,
                "bytes_discarded": 15,
                "seq_gaps": 1,
                "frames_lost": 1,
            },
            [tel] * 2,
        ),
        case(
            "false_sync_claiming_200_bytes",
            [t0, false_sync, t1],
            {"frames_accepted": 2, "header_failures": 1, "bytes_discarded": 7},
            [tel] * 2,
        ),
        case(
            "oversize_header",
            [t0, bytes(oversize), t1],
            {"frames_accepted": 2, "oversize_frames": 1, "bytes_discarded": 7},
            [tel] * 2,
        ),
        case(
            "unknown_type_skipped",
            [t0, unknown, t2],
            {"frames_accepted": 3, "unknown_types": 1},
            [tel] * 2,
        ),
        case(
            "short_payload_malformed",
            [t0, short, t2],
            {"frames_accepted": 3, "malformed": 1},
            [tel] * 2,
        ),
        case(
            "sequence_gap",
            [t0, t1, t5],
            {"frames_accepted": 3, "seq_gaps": 1, "frames_lost": 3},
            [tel] * 3,
        ),
    ]


def timed_streams() -> list[dict]:
    """Streams fed in chunks at given times, then expired at a time (SPEC 3, rule 4: a frame
    still incomplete FRAME_TIMEOUT_S after its header arrived is dropped)."""
    from binascii import crc_hqx

    t0 = encode_frame(p.MsgType.TELEMETRY, 0, p.Telemetry(4, 1, 2, 3, 4, 5, 6, 1, 0).payload())
    t1 = encode_frame(p.MsgType.TELEMETRY, 1, p.Telemetry(8, 1, 2, 3, 4, 5, 6, 1, 0).payload())
    head = bytearray(b"\xa5\x5a\xc8\x85\x00\x00\x00")  # claims 200 bytes ...
    head[6] = crc_hqx(bytes(head[2:6]), 0xFFFF) & 0xFF  # ... and its check byte passes
    zero = {k: 0 for k in p.DecoderCounters().as_dict()}
    tel = int(p.MsgType.TELEMETRY)
    return [
        {
            "name": "false_header_dropped_after_the_timeout",
            "chunks": [
                {"hex": (t0 + bytes(head)).hex(), "at_s": 0.0},
                {"hex": t1.hex(), "at_s": 0.01},
            ],
            "expire_at_s": 0.051 + p.FRAME_TIMEOUT_S,
            "message_types": [tel, tel],
            "counters": {**zero, "frames_accepted": 2, "frame_timeouts": 1, "bytes_discarded": 7},
        },
        {
            "name": "slow_frame_within_the_timeout_kept",
            "chunks": [
                {"hex": t0[:10].hex(), "at_s": 0.0},
                {"hex": t0[10:].hex(), "at_s": p.FRAME_TIMEOUT_S * 0.9},
            ],
            "expire_at_s": p.FRAME_TIMEOUT_S * 2,
            "message_types": [tel],
            "counters": {**zero, "frames_accepted": 1},
        },
    ]


def _frame(msg: object, seq: int) -> str:
    return encode_frame(msg.TYPE, seq, msg.payload()).hex()  # type: ignore[attr-defined]


def behaviour() -> list[dict]:
    """The OBC's answers to commands in a given state (SPEC 1.1, section 8), written from the
    SPEC (not produced by the emulator, which a test checks against them). ``given`` is the
    state reached first (with HELLO, then ARM / ESTOP as needed); each answer lists the
    message and the fields it must have (``tick`` fields are left out)."""
    S, N, M = p.ObcState, p.NakCode, p.MsgType

    def nak(cmd: int, code: int, detail: int) -> dict:
        return {"message": "Nak", "fields": {"cmd_type": cmd, "code": code, "detail": detail}}

    def status(state: int, prev: int, reason: int = 0) -> dict:
        return {
            "message": "Status",
            "fields": {"state": state, "prev_state": prev, "reason": reason},
        }

    def ack(cmd: int) -> dict:
        return {"message": "Ack", "fields": {"cmd_type": cmd}}

    cases = [
        ("boot_status", "boot", None, [status(S.DISARMED, S.DISARMED, p.StatusReason.BOOT)]),
        (
            "setpoint_in_estop_is_latched",
            "estop",
            p.Setpoint(100, 500),
            [nak(M.SETPOINT, N.LATCHED, 0)],
        ),
        (
            "setpoint_disarmed",
            "disarmed",
            p.Setpoint(100, 500),
            [nak(M.SETPOINT, N.NOT_ARMED, S.DISARMED)],
        ),
        (
            "setpoint_out_of_range_armed",
            "armed",
            p.Setpoint(100, 12000),
            [nak(M.SETPOINT, N.OUT_OF_RANGE, 12000)],
        ),
        (
            "setpoint_out_of_range_disarmed_is_not_armed_first",
            "disarmed",
            p.Setpoint(100, 12000),
            [nak(M.SETPOINT, N.NOT_ARMED, S.DISARMED)],
        ),
        ("arm_while_armed", "armed", p.Arm(), [ack(M.ARM), status(S.ARMED, S.ARMED)]),
        ("arm_in_estop", "estop", p.Arm(), [nak(M.ARM, N.LATCHED, 0)]),
        (
            "disarm_while_disarmed",
            "disarmed",
            p.Disarm(),
            [ack(M.DISARM), status(S.DISARMED, S.DISARMED)],
        ),
        (
            "disarm_releases_the_latch",
            "estop",
            p.Disarm(),
            [ack(M.DISARM), status(S.DISARMED, S.ESTOP)],
        ),
        (
            "estop_from_armed",
            "armed",
            p.EStop(),
            [
                ack(M.ESTOP),
                {
                    "message": "Fault",
                    "fields": {"code": p.FaultCode.ESTOP, "state": S.ESTOP, "detail": S.ARMED},
                },
                status(S.ESTOP, S.ARMED),
            ],
        ),
        (
            "estop_again",
            "estop",
            p.EStop(),
            [
                ack(M.ESTOP),
                {
                    "message": "Fault",
                    "fields": {"code": p.FaultCode.ESTOP, "state": S.ESTOP, "detail": S.ESTOP},
                },
                status(S.ESTOP, S.ESTOP),
            ],
        ),
        ("config_while_armed", "armed", p.Config(), [nak(M.CONFIG, N.BUSY, 3)]),
        (
            "config_reserved2_not_zero",
            "disarmed",
            p.Config(reserved2=1),
            [nak(M.CONFIG, N.BAD_CONFIG, 11)],
        ),
        (
            "config_watchdog_too_long",
            "disarmed",
            p.Config(watchdog_ms=6000),
            [nak(M.CONFIG, N.BAD_CONFIG, 9)],
        ),
        (
            "config_unknown_controller",
            "disarmed",
            p.Config(controller=7),
            [nak(M.CONFIG, N.BAD_CONFIG, 0)],
        ),
        (
            "waveform_unknown_kind",
            "armed",
            p.Waveform(7, 0, 1000, 0, 1, 1000, 0),
            [nak(M.WAVEFORM, N.UNSUPPORTED, 7)],
        ),
        (
            "waveform_disarmed",
            "disarmed",
            p.Waveform(p.WaveformKind.SINE, 0, 1000, 0, 1, 1000, 0),
            [nak(M.WAVEFORM, N.NOT_ARMED, S.DISARMED)],
        ),
        (
            "waveform_in_estop",
            "estop",
            p.Waveform(p.WaveformKind.SINE, 0, 1000, 0, 1, 1000, 0),
            [nak(M.WAVEFORM, N.LATCHED, 0)],
        ),
    ]
    return [
        {
            "name": name,
            "given": given,
            "send_hex": None if msg is None else _frame(msg, 50),
            "answers": answers,
        }
        for name, given, msg, answers in cases
    ]


def waveform_references() -> list[dict]:
    """The on-OBC generator's reference at chosen ticks (SPEC 1.1, section 8, "Waveform
    generator"), written from the SPEC's formula: integers for the phase, a double-precision
    ``sin`` rounded half away from zero for a sine. ``null``: the generator is not running at
    that tick (before ``start_tick``, or once its cycles are done: the setpoint in force
    holds). The ticks include the half-period and cycle boundaries, a frequency whose period
    is not a whole number of ticks, a negative amplitude, and a 7 mdeg sine sampled where its
    rounded value steps (its products pass n + 0.5 between ticks 166 and 167)."""
    period_q = 1000 * TICK_RATE_HZ  # P: mHz x ticks in one period

    def reference(w: p.Waveform, tick: int) -> int | None:
        n = tick - w.start_tick
        if n < 0:
            return None
        q = n * w.freq_mhz
        if w.cycles and q >= w.cycles * period_q:
            return None
        r = q % period_q
        if w.kind == p.WaveformKind.SQUARE:
            value = w.amplitude_mdeg if 2 * r < period_q else -w.amplitude_mdeg
        else:
            x = w.amplitude_mdeg * math.sin(2 * math.pi * r / period_q)
            value = math.floor(abs(x) + 0.5) * (1 if x >= 0 else -1)  # C's lround
        return w.offset_mdeg + value

    S, Q = p.WaveformKind.SINE, p.WaveformKind.SQUARE
    cases = [
        # (name, waveform: kind, reserved, amplitude_mdeg, offset_mdeg, cycles, freq_mhz,
        # start_tick; ticks)
        ("square_1hz_two_cycles", p.Waveform(Q, 0, 5000, -1000, 2, 1000, 100),
         [99, 100, 101, 1099, 1100, 2099, 2100, 3099, 3100, 4099, 4100, 4101]),
        ("square_period_not_whole_ticks", p.Waveform(Q, 0, 2000, 0, 1, 3000, 0),
         [0, 333, 334, 335, 666, 667, 668]),
        ("sine_rising_from_offset", p.Waveform(S, 0, 3000, 500, 0, 500, 40),
         [40, 41, 340, 540, 1040, 2040, 3040, 4040, 4041]),
        ("sine_rounding_in_double_precision", p.Waveform(S, 0, 7, 0, 1, 1000, 0),
         [*range(0, 12), 166, 167, 168, 333, 334, 1000, 1166, 1167, 1999, 2000]),
        ("sine_negative_amplitude", p.Waveform(S, 0, -2500, 0, 3, 250, 10),
         [10, 1010, 2010, 3010, 4010, 24009, 24010]),
    ]  # fmt: skip
    return [
        {
            "name": name,
            "tick_rate_hz": TICK_RATE_HZ,
            "waveform": fields_of(w),
            "references": [[tick, reference(w, tick)] for tick in ticks],
        }
        for name, w, ticks in cases
    ]


TICK_RATE_HZ = 2000  # the emulated OBC's (IDENT tick_rate_hz)

QUEUED_APPLY_TICK, QUEUED_REF_MDEG = 400, 3000
WATCHDOG_TICKS = 100 * TICK_RATE_HZ // 1000  # the default watchdog_ms, in ticks


def lockstep() -> list[dict]:
    """A lockstep OBC (capability LOCKSTEP, SPEC 1.1, section 6) from boot, the frames of
    ``send_hex`` received at once, the last a GET_COUNTERS: the FAULT and NAK frames it
    answers with, in order (``answers``), and ``ticks_run``, the ``tick`` of the LINK_COUNTERS
    that answers the GET_COUNTERS (the last one sent). GET_COUNTERS runs every tick allowed
    before it, so that is the tick the OBC has run to: a HEARTBEAT allows the
    ticks below its ``lockstep_until_tick``, an accepted SETPOINT those up to and including its
    ``apply_tick`` (a refused one allows nothing), one frame at most 4000 beyond the OBC's
    tick; the watchdog counts OBC ticks from the tick a frame was processed at and fires at
    the first tick more than ``watchdog_ms`` of ticks after it."""
    F, M, N, S = p.FaultCode, p.MsgType, p.NakCode, p.ObcState

    watchdog = {
        "message": "Fault",
        "fields": {
            "tick": WATCHDOG_TICKS + 1,
            "code": F.WATCHDOG,
            "state": S.FAULT,
            "detail": (WATCHDOG_TICKS + 1) * 1000 // TICK_RATE_HZ,
        },
    }
    cases = [
        ("a_heartbeat_allows_the_ticks_below_its_own",
         [p.Heartbeat(0, 400), p.GetCounters()], [], 400),
        ("one_frame_allows_at_most_4000_ticks",
         [p.Heartbeat(0, 10_000), p.GetCounters()], [], 4000),
        ("an_accepted_setpoint_allows_its_apply_tick",
         [p.Hello(), p.Arm(), p.Setpoint(150, 0), p.GetCounters()], [], 151),
        ("a_refused_setpoint_allows_nothing",
         [p.Setpoint(150, 0), p.GetCounters()],
         [{"message": "Nak", "fields": {"cmd_type": M.SETPOINT, "code": N.NOT_ARMED}}], 0),
        ("the_watchdog_counts_obc_ticks",
         [p.Hello(), p.Arm(), p.Heartbeat(0, 1000), p.GetCounters()], [watchdog], 1000),
    ]  # fmt: skip
    return [
        {
            "name": name,
            "send_hex": "".join(_frame(m, 50 + k) for k, m in enumerate(frames)),
            "commands": [type(m).__name__ for m in frames],
            "answers": answers,
            "ticks_run": ticks_run,
        }
        for name, frames, answers, ticks_run in cases
    ]


def queued_setpoints() -> list[dict]:
    """Whether a queued SETPOINT still applies after other commands (SPEC 1.1, section 8: the
    queue is dropped by ARM from disarmed or fault, DISARM, ESTOP, a fault and a WAVEFORM start,
    and by nothing else). ``given`` armed (as ``behaviour``); ``send_hex``: a SETPOINT applying
    ``ref_mdeg`` at ``apply_tick``, then the commands listed; the OBC then runs past
    ``apply_tick`` with a HEARTBEAT every 50 ticks; ``applied``: whether the reference is
    ``ref_mdeg`` from ``apply_tick`` on."""
    sine = p.Waveform(p.WaveformKind.SINE, 0, 1000, 0, 1, 1000, 50)
    stop = p.Waveform(p.WaveformKind.STOP)
    cases = [
        ("nothing_else", [], True),
        ("arm_while_armed_keeps_it", [p.Arm()], True),
        ("heartbeat_and_queries_keep_it",
         [p.Heartbeat(0, 0), p.GetConfig(), p.GetCounters()], True),
        ("waveform_stop_alone_keeps_it", [stop], True),
        ("config_refused_while_armed_keeps_it", [p.Config()], True),
        ("disarm_drops_it", [p.Disarm()], False),
        ("disarm_then_arm_drops_it", [p.Disarm(), p.Arm()], False),
        ("estop_drops_it", [p.EStop()], False),
        ("waveform_start_drops_it", [sine, stop], False),
    ]  # fmt: skip
    out = []
    for name, commands, applied in cases:
        frames = [p.Setpoint(QUEUED_APPLY_TICK, QUEUED_REF_MDEG), *commands]
        out.append(
            {
                "name": name,
                "given": "armed",
                "apply_tick": QUEUED_APPLY_TICK,
                "ref_mdeg": QUEUED_REF_MDEG,
                "send_hex": "".join(_frame(m, 50 + k) for k, m in enumerate(frames)),
                "commands": [type(m).__name__ for m in commands],
                "applied": applied,
            }
        )
    return out


def _can(frames) -> list[dict]:
    return [{"id": f"0x{f.arbitration_id:03X}", "data_hex": f.data.hex()} for f in frames]


def can_frames() -> list[dict]:
    """Every SAMPLES message as the CAN frames of its transfer (SPEC 11.2), beside the serial
    frame with the same type, seq and payload."""
    out = []
    for msg, seq in SAMPLES:
        out.append(
            {
                "message": type(msg).__name__,
                "type": int(msg.TYPE),
                "seq": seq,
                "frame_hex": encode_frame(msg.TYPE, seq, msg.payload()).hex(),
                "can": _can(can.encode_transfer(msg.TYPE, seq, msg.payload())),
            }
        )
    # a type without a code of its own (a later minor version's) travels on code 63
    out.append(
        {
            "message": "unknown type 0x7E",
            "type": 0x7E,
            "seq": 10,
            "frame_hex": encode_frame(0x7E, 10, b"\x01\x02\x03").hex(),
            "can": _can(can.encode_transfer(0x7E, 10, b"\x01\x02\x03")),
        }
    )
    return out


def can_streams() -> list[dict]:
    """CAN frames fed to a receiver in order, each at its time: the message types it yields,
    and every counter of its reassembler afterwards, expired at ``expire_at_s`` (SPEC 11.2 and
    11.3). Each case is what the SPEC's numbered rules say of it; the generator only writes
    down what protocol/can.py does, and the tests check the file against it."""

    def transfer(msg, seq):
        return can.encode_transfer(msg.TYPE, seq, msg.payload())

    tel = [transfer(p.Telemetry(4 * k, 1, 2, 3, 4, 5, 6, 1, 0), k) for k in range(4)]
    status = transfer(p.Status(40, p.ObcState.ARMED, p.ObcState.DISARMED, 0), 9)
    ack = transfer(p.Ack(p.MsgType.ARM, 0, 2), 10)
    setpoint = transfer(p.Setpoint(2000, 1000), 3)
    flipped = [*tel[1]]  # a payload bit of the second segment: the CRC-16 fails
    flipped[1] = can.CanFrame(flipped[1].arbitration_id, bytes([flipped[1].data[0] ^ 1]))
    flipped[1] = can.CanFrame(flipped[1].arbitration_id, flipped[1].data + tel[1][1].data[1:])
    reserved = can.CanFrame(can.can_id(20, 0, True), b"\x05\x00\x01")  # code 20: reserved

    def frames(*groups, start_s=0.0, step_s=0.0002, flags=None):
        out, at = [], start_s
        for group in groups:
            for frame in group:
                row = {"id": f"0x{frame.arbitration_id:03X}", "data_hex": frame.data.hex()}
                row["at_s"] = round(at, 6)
                row.update((flags or {}).get(frame, {}))
                out.append(row)
                at += step_s
        return out

    def case(name, receives, rows, expire_at_s=None):
        receiver = can.CanReassembler(receives)
        types = []
        for row in rows:
            types += [
                t
                for _seq, t, _payload in receiver.feed(
                    int(row["id"], 16),
                    bytes.fromhex(row["data_hex"]),
                    row["at_s"],
                    is_extended_id=row.get("extended", False),
                    is_remote_frame=row.get("remote", False),
                    is_fd=row.get("fd", False),
                )
            ]
        last_s = rows[-1]["at_s"] if rows else 0.0
        expire = expire_at_s if expire_at_s is not None else last_s
        receiver.expire(expire)
        counters = receiver.counters.as_dict()
        for bus_layer in ("error_frames", "bus_off", "tx_errors"):  # the interface's counts
            counters.pop(bus_layer)
        return {
            "name": name,
            "receives": receives,
            "frames": rows,
            "expire_at_s": expire,
            "message_types": types,
            "counters": counters,
        }

    return [
        case("whole_transfers", "obc_to_pc", frames(tel[0], ack, tel[1])),
        case(
            "a_status_and_an_ack_between_the_segments_of_a_telemetry",
            "obc_to_pc",
            frames(tel[0][:1], status, tel[0][1:2], ack, tel[0][2:]),
        ),
        case("a_missing_middle_segment", "obc_to_pc", frames(tel[0][:1], tel[0][2:], tel[1])),
        case("a_repeated_segment", "obc_to_pc", frames(tel[0][:2], tel[0][1:], tel[1])),
        case(
            "a_new_first_segment_before_the_last",
            "obc_to_pc",
            frames(tel[0][:2], tel[1], tel[2]),
        ),
        case(
            "a_segment_but_the_last_shorter_than_8_bytes",
            "obc_to_pc",
            frames([tel[0][0], can.CanFrame(tel[0][1].arbitration_id, tel[0][1].data[:5])], tel[1]),
        ),
        case("a_crc_failure", "obc_to_pc", frames(flipped, tel[2])),
        case(
            "a_single_frame_of_one_byte_is_malformed",
            "obc_to_pc",
            frames([can.CanFrame(ack[0].arbitration_id, b"\x01")], tel[1]),
        ),
        case(
            "a_single_frame_on_code_63_without_its_type_byte_is_malformed",
            "obc_to_pc",
            frames([can.CanFrame(can.can_id(can.ESCAPE_CODE, 0, True), b"\x07\x00")], tel[1]),
        ),
        case(
            "a_transfer_incomplete_after_the_timeout",
            "obc_to_pc",
            # the next transfer on the code comes after the timeout: no segment error
            frames(tel[0][:2]) + frames(tel[1], start_s=can.TRANSFER_TIMEOUT_S + 0.01),
        ),
        case(
            "a_slow_transfer_within_the_timeout_kept",
            "obc_to_pc",
            frames(tel[0][:2]) + frames(tel[0][2:], start_s=can.TRANSFER_TIMEOUT_S * 0.9),
            expire_at_s=can.TRANSFER_TIMEOUT_S * 2,
        ),
        case(
            "foreign_frames_ignored",
            "obc_to_pc",
            frames(setpoint, [tel[0][0]], start_s=0.0, flags={tel[0][0]: {"extended": True}})
            + frames([ack[0]], start_s=0.001, flags={ack[0]: {"fd": True}})
            + frames(tel[1], start_s=0.002),
        ),
        case(
            "a_remote_frame_on_the_links_identifiers_is_malformed",
            "obc_to_pc",
            frames([can.CanFrame(ack[0].arbitration_id, b"")], flags={ack[0]: {"remote": True}})
            + frames(tel[1], start_s=0.001),
        ),
        case("a_reserved_code_skipped_and_counted", "obc_to_pc", frames([reserved], tel[1])),
        case("a_setpoint_to_the_obc", "pc_to_obc", frames(setpoint, tel[0])),
    ]


def main() -> None:
    vectors = []
    for msg, seq in SAMPLES:
        frame = encode_frame(msg.TYPE, seq, msg.payload())
        msg = p.messages.decode_payload(msg.TYPE, msg.payload())  # floats as float32 gives them
        vectors.append(
            {
                "message": type(msg).__name__,
                "type": int(msg.TYPE),
                "seq": seq,
                "fields": fields_of(msg),
                "frame_hex": frame.hex(),
            }
        )
    doc = {
        "protocol_version": f"{p.PROTOCOL_MAJOR}.{p.PROTOCOL_MINOR}",
        "crc": {
            "name": "CRC-16/CCITT-FALSE",
            "poly": "0x1021",
            "init": "0xFFFF",
            "refin": False,
            "refout": False,
            "xorout": "0x0000",
            "check_ascii_123456789": f"0x{p.CRC_CHECK_VALUE:04X}",
        },
        "frames": vectors,
        "first_version_payloads": [
            {
                "message": type(msg).__name__,
                "type": int(msg.TYPE),
                "version": version,
                "seq": seq,
                "fields": fields_of(msg),
                "frame_hex": encode_frame(
                    msg.TYPE,
                    seq,
                    msg.FIRST_LAYOUT.pack(
                        *msg[: len(msg.FIRST_LAYOUT.unpack(bytes(msg.FIRST_LAYOUT.size)))]
                    ),
                ).hex(),
            }
            for msg, version, seq in FIRST_VERSION_SAMPLES
        ],
        "corrupted_streams": corrupted_streams(),
        "timed_streams": timed_streams(),
        "behaviour": behaviour(),
        "waveform_references": waveform_references(),
        "queued_setpoints": queued_setpoints(),
        "lockstep": lockstep(),
        "can_frames": can_frames(),
        "can_streams": can_streams(),
    }
    OUT.write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {OUT} ({len(vectors)} frames, {len(doc['corrupted_streams'])} streams)")


if __name__ == "__main__":
    main()
