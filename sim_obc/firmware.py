"""The OBC main loop, written against ``protocol/`` only: 2 kHz control ticks, 500 Hz telemetry,
command handling, safety (limits, watchdog, sensor disagreement, e-stop latch).

Transport-agnostic and clock-agnostic: ``receive(data)`` takes bytes from the PC, ``run_to(tick)``
advances the control loop, ``take_output()`` returns the frames to send. ``serve.py`` decides when
ticks happen (real time, ``--speed``, or ``--lockstep``). The behaviour is that of protocol/SPEC.md
section 8.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import protocol as p
from protocol.messages import MDEG_PER_DEG
from sim_obc.loop import ActuatorLoop, TickSample

FIRMWARE_ID = b"SIM-OBC\0"
FIRMWARE_VERSION = (0, 1, 0)
# lockstep: one frame may let the OBC run at most this far ahead of where it is (2 s), so a
# stray far-future stamp cannot freeze the emulator in a long run without I/O
LOCKSTEP_MAX_AHEAD_TICKS = 4000
LINK_COUNTERS_PERIOD_S = 1.0
# What an emulated OBC of a later minor version sends that this protocol does not define, so
# that the bench's tolerance of it (SPEC 4) is tried end to end: fields appended to every
# payload, a frame of a type it does not know (with each LINK_COUNTERS), a telemetry flag bit
# and a STATUS reason it does not know
NEWER_PAYLOAD_TAIL = b"\x5a\xa5\x00\xff"
NEWER_MSG_TYPE = 0xC7
NEWER_TELEMETRY_FLAG = 0x80
NEWER_STATUS_REASON = 9

_CONFIG_FIELD_INDEX = {name: i for i, name in enumerate(p.Config._fields)}
# NAK BUSY details (SPEC 1.1, 5)
BUSY_WAVEFORM, BUSY_QUEUE_FULL, BUSY_ARMED = 1, 2, 3
_CONTROLLER_NAMES = {p.ControllerKind.PID: "pid", p.ControllerKind.MPID: "mpid"}
_FEEDBACK_NAMES = {p.FeedbackSource.ENCODER: "encoder", p.FeedbackSource.POT: "pot"}


@dataclass(frozen=True, slots=True)
class ObcConstants:
    """What the firmware publishes in IDENT and needs for its own checks."""

    tick_rate_hz: int
    telemetry_rate_hz: int
    encoder_counts_per_rev: int
    gear_ratio: float
    gear_model: p.GearModel
    pot_deg_per_lsb: float
    load_nm_per_lsb: float
    max_current_a: float
    fin_limit_deg: float
    default_config: p.Config
    emulated: bool = True
    lockstep: bool = False


class Firmware:
    """One emulated OBC. Not thread-safe: one owner drives it."""

    def __init__(
        self, constants: ObcConstants, loop: ActuatorLoop, *, protocol_minor: int | None = None
    ) -> None:
        """``protocol_minor``: the version 1.N this OBC speaks (default this package's). 0 is
        1.0 on the wire: 48-byte LINK_COUNTERS, STATUS only on a change of state, none at
        boot. Above this package's minor, a newer OBC: see NEWER_PAYLOAD_TAIL."""
        if constants.tick_rate_hz % constants.telemetry_rate_hz:
            raise ValueError("tick rate must be a multiple of the telemetry rate")
        minor = p.PROTOCOL_MINOR if protocol_minor is None else protocol_minor
        if not 0 <= minor <= 255:
            raise ValueError(f"protocol minor version must be within 0..255, got {minor}")
        self.protocol_minor = minor
        self.newer = minor > p.PROTOCOL_MINOR
        self.k = constants
        self.loop = loop
        self.decimation = constants.tick_rate_hz // constants.telemetry_rate_hz
        self.decoder = p.StreamDecoder()
        self.encoder = p.FrameEncoder()
        self.tick = 0  # the next tick to run
        self.state = p.ObcState.DISARMED
        self._samples: list[TickSample] = []  # full-rate profile: samples since the last frame
        self._sample_refs: list[int] = []
        self.config = constants.default_config
        self._apply_config(self.config)
        self.ref_mdeg = 0  # the reference applied at the current tick
        self._segment_tick = 0  # apply tick and value of the setpoint in force
        self._segment_ref_mdeg = 0
        self._queue_ticks: list[int] = []  # pending setpoints, sorted by apply tick
        self._queue_refs: list[int] = []
        self.lockstep_allowed_tick = 0  # lockstep: may run ticks < this
        self.last_rx_tick = 0
        self.late_setpoints = 0
        self.overruns = 0
        self.faults: list[p.Fault] = []  # every fault raised (sent, or lost on the line)
        self._late_since_frame = False
        self._waveform: p.Waveform | None = None
        self._out: list[bytes] = []
        # a transport below the framing (CAN, SPEC 11.3) adds what its receiver dropped
        self.lower_link_counters: Callable[[], dict[str, int]] | None = None
        self._last_sample: TickSample | None = None
        self._counters_period_ticks = int(LINK_COUNTERS_PERIOD_S * constants.tick_rate_hz)
        self._handlers: dict[type, Callable[[Any, int], None]] = {
            p.Hello: self._on_hello,
            p.Setpoint: self._on_setpoint,
            p.Config: self._on_config,
            p.GetConfig: self._on_get_config,
            p.Arm: self._on_arm,
            p.Disarm: self._on_disarm,
            p.EStop: self._on_estop,
            p.Heartbeat: self._on_heartbeat,
            p.Waveform: self._on_waveform,
            p.GetCounters: self._on_get_counters,
        }
        if minor >= 1:  # at boot (SPEC 1.1, 8): the state, once, before any telemetry
            reason = NEWER_STATUS_REASON if self.newer else p.StatusReason.BOOT
            self.send(p.Status(0, p.ObcState.DISARMED, p.ObcState.DISARMED, reason))

    # ---------------------------------------------------------------- I/O

    def send(self, msg: Any) -> None:
        if self.protocol_minor == 0 and isinstance(msg, p.LinkCounters):
            payload = p.LinkCounters.FIRST_LAYOUT.pack(*msg[:12])
        elif self.newer:
            if isinstance(msg, p.Telemetry):  # TELEMETRY_FULL has no flags
                msg = msg._replace(flags=msg.flags | NEWER_TELEMETRY_FLAG)
            payload = msg.payload() + NEWER_PAYLOAD_TAIL
        else:
            payload = msg.payload()
        self._out.append(self.encoder.encode_payload(msg.TYPE, payload))
        if self.newer and isinstance(msg, p.LinkCounters):
            self._out.append(self.encoder.encode_payload(NEWER_MSG_TYPE, b"from a later minor"))

    def take_output(self) -> list[bytes]:
        """The frames produced since the last call, one bytes object per frame."""
        out, self._out = self._out, []
        return out

    def receive(self, data: bytes, now_s: float | None = None) -> None:
        """Handle the bytes received from the PC (``now_s``: when, for the frame timeout).
        In lockstep, a command other than SETPOINT and HEARTBEAT first lets the loop run up to
        what the frames before it allowed, so that it takes effect at a tick fixed by the
        command stream alone (SPEC 6)."""
        self._handle_frames(self.decoder.feed_frames(data, now_s))

    def expire(self, now_s: float) -> None:
        """A frame still incomplete FRAME_TIMEOUT_S after its header is dropped (SPEC 3)."""
        self._handle_frames(self.decoder.expire(now_s))

    def _handle_frames(self, frames: list[tuple[int, int, Any]]) -> None:
        if frames:
            self.last_rx_tick = self.tick
        for seq, msg_type, msg in frames:
            if msg is None:
                self.send(p.Nak(msg_type, p.NakCode.MALFORMED, seq, 0))
                continue
            handler = self._handlers.get(type(msg))
            if handler is None:
                continue  # an OBC -> PC message looped back: ignore
            if self.k.lockstep and not isinstance(msg, (p.Setpoint, p.Heartbeat)):
                self.run_to(self.lockstep_allowed_tick)
            handler(msg, seq)

    # ---------------------------------------------------------------- commands

    def _ack(self, msg: object, seq: int) -> None:
        self.send(p.Ack(msg.TYPE, 0, seq))  # type: ignore[attr-defined]

    def _nak(self, msg: object, seq: int, code: p.NakCode, detail: int = 0) -> None:
        self.send(p.Nak(msg.TYPE, code, seq, detail))  # type: ignore[attr-defined]

    def ident(self) -> p.Ident:
        k = self.k
        caps = (
            p.Capability.FULL_RATE
            | p.Capability.WAVEFORM
            | p.Capability.MPID
            | p.Capability.POT_FEEDBACK
            | p.Capability.ENCODER_FEEDBACK
        )
        if k.lockstep:
            caps |= p.Capability.LOCKSTEP
        return p.Ident(
            p.PROTOCOL_MAJOR,
            self.protocol_minor,
            int(k.emulated),
            int(k.gear_model),
            FIRMWARE_ID,
            *FIRMWARE_VERSION,
            0,
            k.tick_rate_hz,
            k.telemetry_rate_hz,
            k.encoder_counts_per_rev,
            round(k.max_current_a * 1000),
            k.gear_ratio,
            k.pot_deg_per_lsb,
            k.load_nm_per_lsb,
            round(k.fin_limit_deg * MDEG_PER_DEG),
            round(k.default_config.output_limit_v * 1000),
            int(caps),
        )

    def _on_hello(self, msg: p.Hello, seq: int) -> None:
        if msg.proto_major != p.PROTOCOL_MAJOR:
            self._nak(msg, seq, p.NakCode.VERSION, p.PROTOCOL_MAJOR)
            return
        self.decoder.reset_sequence()
        self.send(self.ident())

    def _on_setpoint(self, msg: p.Setpoint, seq: int) -> None:
        # the order of the checks is SPEC 8's: latched, not armed, out of range, busy
        if self.state == p.ObcState.ESTOP:
            self._nak(msg, seq, p.NakCode.LATCHED)
            return
        if self.state != p.ObcState.ARMED:
            self._nak(msg, seq, p.NakCode.NOT_ARMED, int(self.state))
            return
        if abs(msg.ref_mdeg) > self.config.fin_limit_mdeg:
            self._nak(msg, seq, p.NakCode.OUT_OF_RANGE, msg.ref_mdeg)
            return
        if self._waveform is not None:
            self._nak(msg, seq, p.NakCode.BUSY, BUSY_WAVEFORM)
            return
        if msg.apply_tick <= self.tick:
            # stamped in the past (or now): apply at once, and say so
            self.late_setpoints += 1
            self._late_since_frame = True
            self._apply_setpoint(self.tick, msg.ref_mdeg)
        else:
            if len(self._queue_ticks) >= p.SETPOINT_QUEUE_DEPTH:
                self._nak(msg, seq, p.NakCode.BUSY, BUSY_QUEUE_FULL)
                return
            at = bisect.bisect_right(self._queue_ticks, msg.apply_tick)
            self._queue_ticks.insert(at, msg.apply_tick)
            self._queue_refs.insert(at, msg.ref_mdeg)
        self._allow_lockstep_to(msg.apply_tick + 1)

    def _apply_setpoint(self, tick: int, ref_mdeg: int) -> None:
        self._segment_tick = tick
        self._segment_ref_mdeg = ref_mdeg
        self.ref_mdeg = ref_mdeg

    def _reference_at(self, tick: int) -> int:
        """The reference for ``tick``: the setpoint in force, or in LINEAR mode the value
        interpolated towards the next queued setpoint."""
        ref = self._segment_ref_mdeg
        if self.config.reference_mode == p.ReferenceMode.LINEAR and self._queue_ticks:
            next_tick = self._queue_ticks[0]
            span = next_tick - self._segment_tick
            delta = self._queue_refs[0] - ref
            if 0 < span <= p.INTERPOLATE_MAX_TICKS and abs(delta) <= p.INTERPOLATE_MAX_STEP_MDEG:
                # integers only, rounded half away from zero, as SPEC section 6 gives it in C
                step = (2 * abs(delta) * (tick - self._segment_tick) + span) // (2 * span)
                ref += step if delta >= 0 else -step
        return ref

    def _on_heartbeat(self, msg: p.Heartbeat, seq: int) -> None:
        self._allow_lockstep_to(msg.lockstep_until_tick)

    def _allow_lockstep_to(self, tick: int) -> None:
        tick = min(tick, self.tick + LOCKSTEP_MAX_AHEAD_TICKS)
        if tick > self.lockstep_allowed_tick:
            self.lockstep_allowed_tick = tick

    def validate_config(self, config: p.Config) -> str | None:
        """The name of the first invalid CONFIG field, or None."""
        checks = (
            ("controller", config.controller in _CONTROLLER_NAMES),
            ("feedback", config.feedback in _FEEDBACK_NAMES),
            ("telemetry_profile", config.telemetry_profile in (0, 1)),
            ("reference_mode", config.reference_mode in (0, 1)),
            ("kp_v_per_deg", math.isfinite(config.kp_v_per_deg) and config.kp_v_per_deg >= 0),
            ("ki_v_per_deg_s", math.isfinite(config.ki_v_per_deg_s) and config.ki_v_per_deg_s >= 0),
            ("kd_v_s_per_deg", math.isfinite(config.kd_v_s_per_deg) and config.kd_v_s_per_deg >= 0),
            (
                "output_limit_v",
                math.isfinite(config.output_limit_v)
                and 0 < config.output_limit_v <= p.MAX_OUTPUT_LIMIT_V,
            ),
            (
                "fin_limit_mdeg",
                0 < config.fin_limit_mdeg <= round(self.k.fin_limit_deg * MDEG_PER_DEG),
            ),
            ("watchdog_ms", config.watchdog_ms <= p.MAX_WATCHDOG_MS),
            (
                "disagreement_limit_mdeg",
                config.disagreement_limit_mdeg >= p.MIN_DISAGREEMENT_LIMIT_MDEG,
            ),
            ("reserved2", config.reserved2 == 0),
        )
        for name, ok in checks:
            if not ok:
                return name
        return None

    def _apply_config(self, config: p.Config) -> None:
        self.loop.configure(
            controller=_CONTROLLER_NAMES[p.ControllerKind(config.controller)],
            kp=config.kp_v_per_deg,
            ki=config.ki_v_per_deg_s,
            kd=config.kd_v_s_per_deg,
            output_limit_v=config.output_limit_v,
            feedback=_FEEDBACK_NAMES[p.FeedbackSource(config.feedback)],
        )
        self.config = config
        self._samples.clear()
        self._sample_refs.clear()

    def _on_config(self, msg: p.Config, seq: int) -> None:
        if self.state == p.ObcState.ARMED:
            self._nak(msg, seq, p.NakCode.BUSY, BUSY_ARMED)
            return
        bad = self.validate_config(msg)
        if bad is not None:
            self._nak(msg, seq, p.NakCode.BAD_CONFIG, _CONFIG_FIELD_INDEX[bad])
            return
        self._apply_config(msg)
        self._ack(msg, seq)
        self.send(p.ConfigReport.of(self.config))

    def _on_get_config(self, msg: p.GetConfig, seq: int) -> None:
        self.send(p.ConfigReport.of(self.config))

    def _set_state(self, state: p.ObcState, reason: int) -> None:
        """Change state and say so; a command (ARM, DISARM, ESTOP) is answered with a STATUS
        even when the state stays the same (SPEC 1.1, 8; 1.0 only on a change), a fault only
        on a change."""
        if state != self.state or (reason == p.StatusReason.COMMAND and self.protocol_minor >= 1):
            self.send(p.Status(self.tick, state, self.state, reason))
            self.state = state

    def _clear_reference_queue(self) -> None:
        self._queue_ticks.clear()
        self._queue_refs.clear()
        self._waveform = None

    def _on_arm(self, msg: p.Arm, seq: int) -> None:
        if self.state == p.ObcState.ESTOP:
            self._nak(msg, seq, p.NakCode.LATCHED)
            return
        if self.state != p.ObcState.ARMED:  # ARM while armed changes nothing (SPEC 1.1, 8)
            self.loop.reset()
            self._clear_reference_queue()
            # bumpless: hold the fin where the feedback sensor (CONFIG feedback) sees it, within
            # the fin limit (a fin left beyond it, e.g. a lower CONFIG limit after an E-STOP,
            # is brought back to the limit)
            last = self._last_sample
            held_mdeg = round(last.feedback_deg * MDEG_PER_DEG) if last is not None else 0
            limit_mdeg = min(
                self.config.fin_limit_mdeg, math.floor(self.loop.ref_limit_deg * MDEG_PER_DEG)
            )
            self._apply_setpoint(self.tick, max(-limit_mdeg, min(limit_mdeg, held_mdeg)))
        self._ack(msg, seq)
        self._set_state(p.ObcState.ARMED, p.StatusReason.COMMAND)

    def _on_disarm(self, msg: p.Disarm, seq: int) -> None:
        self._clear_reference_queue()
        self._ack(msg, seq)
        self._set_state(p.ObcState.DISARMED, p.StatusReason.COMMAND)

    def _on_estop(self, msg: p.EStop, seq: int) -> None:
        self._clear_reference_queue()
        self._ack(msg, seq)
        # detail: the state the e-stop came in (SPEC 1.1, 5)
        self.send(p.Fault(self.tick, p.FaultCode.ESTOP, p.ObcState.ESTOP, 0, int(self.state)))
        self._set_state(p.ObcState.ESTOP, p.StatusReason.COMMAND)

    def _on_waveform(self, msg: p.Waveform, seq: int) -> None:
        if msg.kind == p.WaveformKind.STOP:
            self._waveform = None
            self._ack(msg, seq)
            return
        # SPEC 8's order: latched, not armed, unsupported, out of range
        if self.state == p.ObcState.ESTOP:
            self._nak(msg, seq, p.NakCode.LATCHED)
            return
        if self.state != p.ObcState.ARMED:
            self._nak(msg, seq, p.NakCode.NOT_ARMED, int(self.state))
            return
        if msg.kind not in (p.WaveformKind.SQUARE, p.WaveformKind.SINE):
            self._nak(msg, seq, p.NakCode.UNSUPPORTED, msg.kind)
            return
        peak = abs(msg.offset_mdeg) + abs(msg.amplitude_mdeg)
        if peak > self.config.fin_limit_mdeg:
            self._nak(msg, seq, p.NakCode.OUT_OF_RANGE, peak)
            return
        if msg.freq_mhz == 0:
            self._nak(msg, seq, p.NakCode.OUT_OF_RANGE, 0)
            return
        self._clear_reference_queue()
        self._waveform = msg
        self._ack(msg, seq)

    def _on_get_counters(self, msg: p.GetCounters, seq: int) -> None:
        self.send(self.link_counters())

    def link_counters(self) -> p.LinkCounters:
        c = self.decoder.counters
        lower = self.lower_link_counters() if self.lower_link_counters is not None else {}
        return p.LinkCounters(
            self.tick,
            c.frames_accepted,
            c.crc_failures + lower.get("crc_failures", 0),
            c.header_failures + c.oversize_frames + lower.get("header_failures", 0),
            c.bytes_discarded + lower.get("bytes_discarded", 0),
            c.seq_gaps,
            c.frames_lost,
            c.unknown_types + lower.get("unknown_types", 0),
            c.malformed,
            self.late_setpoints,
            self.encoder.frames_encoded,
            self.overruns,
            c.frame_timeouts + lower.get("frame_timeouts", 0),
        )

    # ---------------------------------------------------------------- the control loop

    def _fault(self, code: p.FaultCode, detail: int) -> None:
        self._clear_reference_queue()
        self.faults.append(p.Fault(self.tick, code, p.ObcState.FAULT, 0, detail))
        self.send(self.faults[-1])
        self._set_state(p.ObcState.FAULT, p.StatusReason.FAULT)

    def _waveform_ref_mdeg(self, wave: p.Waveform, tick: int) -> int | None:
        """The generator's reference at ``tick`` (SPEC 1.1, 8, in exact arithmetic): with
        ``n = tick - start_tick`` and ``q = n * freq_mhz`` (mHz ticks), it ends once
        ``q >= cycles * 1000 * tick_rate_hz``; the phase is ``(q mod (1000 tick_rate)) /
        (1000 tick_rate)``; a square wave is +amplitude for a phase below one half; a sine is
        ``amplitude sin(2 pi phase)`` rounded half away from zero."""
        n = tick - wave.start_tick
        if n < 0:
            return None
        per_cycle = 1000 * self.k.tick_rate_hz  # mHz x ticks in one period
        q = n * wave.freq_mhz
        if wave.cycles and q >= wave.cycles * per_cycle:
            self._waveform = None
            return None
        phase_q = q % per_cycle
        if wave.kind == p.WaveformKind.SQUARE:
            value = wave.amplitude_mdeg if 2 * phase_q < per_cycle else -wave.amplitude_mdeg
        else:
            value = p.messages.deg_to_mdeg(
                wave.amplitude_mdeg * math.sin(2.0 * math.pi * phase_q / per_cycle) / 1000.0
            )
        return wave.offset_mdeg + value

    def run_to(self, end_tick: int) -> None:
        """Run control ticks until ``self.tick == end_tick``."""
        k = self.k
        loop = self.loop
        decimation = self.decimation
        watchdog_ticks = self.config.watchdog_ms * k.tick_rate_hz // 1000
        disagreement_deg = self.config.disagreement_limit_mdeg / MDEG_PER_DEG
        full_rate = self.config.telemetry_profile == p.TelemetryProfile.FULL_RATE
        queue_ticks = self._queue_ticks
        while self.tick < end_tick:
            tick = self.tick
            while queue_ticks and queue_ticks[0] <= tick:
                self._apply_setpoint(queue_ticks.pop(0), self._queue_refs.pop(0))
            self.ref_mdeg = self._reference_at(tick)
            if self._waveform is not None:
                ref = self._waveform_ref_mdeg(self._waveform, tick)
                if ref is not None:
                    self.ref_mdeg = ref
            armed = self.state == p.ObcState.ARMED
            sample = loop.tick(self.ref_mdeg / MDEG_PER_DEG, armed)
            self._last_sample = sample
            if armed:
                if watchdog_ticks and tick - self.last_rx_tick > watchdog_ticks:
                    self._fault(
                        p.FaultCode.WATCHDOG, (tick - self.last_rx_tick) * 1000 // k.tick_rate_hz
                    )
                elif sample.at_end_stop:
                    self._fault(p.FaultCode.LIMIT, round(sample.pot_deg * MDEG_PER_DEG))
                else:
                    # the loop's conversion is the one IDENT publishes (a test cross-checks it)
                    difference = abs(loop.sensor_disagreement_deg(sample))
                    if difference > disagreement_deg:
                        self._fault(
                            p.FaultCode.SENSOR_DISAGREEMENT, round(difference * MDEG_PER_DEG)
                        )
            if full_rate:
                self._samples.append(sample)
                self._sample_refs.append(self.ref_mdeg)
            if tick % decimation == 0:
                self._send_telemetry(tick, sample, full_rate)
            if tick % self._counters_period_ticks == 0 and tick:
                self.send(self.link_counters())
            self.tick = tick + 1

    def _flags(self, sample: TickSample) -> int:
        flags = 0
        if sample.saturated:
            flags |= p.TelemetryFlag.SATURATED
        if sample.rate_limited:
            flags |= p.TelemetryFlag.RATE_LIMITED
        if sample.at_end_stop:
            flags |= p.TelemetryFlag.END_STOP
        if self.state == p.ObcState.ARMED:
            flags |= p.TelemetryFlag.DRIVER_ENABLED
        if self._waveform is not None:
            flags |= p.TelemetryFlag.WAVEFORM_ACTIVE
        return int(flags)

    def _send_telemetry(self, tick: int, sample: TickSample, full_rate: bool) -> None:
        late = p.TelemetryFlag.LATE_SETPOINT if self._late_since_frame else 0
        self._late_since_frame = False
        if not full_rate:
            self.send(
                p.Telemetry(
                    tick,
                    self.ref_mdeg,
                    sample.encoder_count,
                    sample.pot_raw,
                    sample.load_raw,
                    _clip_i16(round(sample.u_v * 1000)),
                    _clip_i16(round(sample.current_a * 1000)),
                    int(self.state),
                    self._flags(sample) | late,
                )
            )
            return
        samples = self._samples[-p.messages.SAMPLES_PER_FULL_FRAME :]
        refs = self._sample_refs[-p.messages.SAMPLES_PER_FULL_FRAME :]
        while len(samples) < p.messages.SAMPLES_PER_FULL_FRAME:  # first frame after a config
            samples.insert(0, samples[0])
            refs.insert(0, refs[0])
        packed = tuple(
            p.TelemetrySample(
                ref,
                s.encoder_count,
                s.pot_raw,
                s.load_raw,
                _clip_i16(round(s.u_v * 1000)),
                _clip_i16(round(s.current_a * 1000)),
                self._flags(s) | (late if i == len(samples) - 1 else 0),
            )
            for i, (s, ref) in enumerate(zip(samples, refs, strict=True))
        )
        self._samples.clear()
        self._sample_refs.clear()
        self.send(p.TelemetryFull(tick, int(self.state), packed))


def _clip_i16(value: int) -> int:
    return -32768 if value < -32768 else 32767 if value > 32767 else value
