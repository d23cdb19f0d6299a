"""Setpoint streaming: a waveform sampled at the telemetry rate, stamped with the OBC tick at
which each sample applies, sent a lead ahead of the OBC's clock; and the return of the fin to
rest at the end of every run.

The stream is clocked by the telemetry it receives, not by the host clock: whenever telemetry
reaches tick T it sends every setpoint due up to T + lead. Host jitter smaller than the lead never
reaches the waveform (the OBC applies each sample at its stamped tick), and the same rule drives a
lockstep emulator, which advances only as far as the setpoints received allow. In real time the
lead adapts to the host stalls measured (``LeadPolicy``), within the OBC's queue depth.

Runs in the link engine process (``bench.engine``), beside the link's reader thread.
"""

from __future__ import annotations

import gc
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

import protocol as p
from bench.errors import (
    BenchError,
    CommandRefusedError,
    EStopError,
    LinkError,
    LinkOutageError,
    LinkTimeoutError,
    ObcFaultError,
    ObcRestartedError,
    TestStopped,
)
from bench.health import HostStallMonitor
from bench.link import Capture, Link
from bench.setpoints import Ramp, Waveform, check_limits
from bench.telemetry import RAW_COLUMNS

# 100 ms (50 setpoints queued at the OBC): the least lead in real time; more when the host is
# seen to stall (LeadPolicy). The stamped setpoints make the lead invisible in the waveform.
# Measured on this project's 2-core machines: a process that only sleeps 1 ms at a time still
# sees a 30-70 ms stall every minute or so on an idle machine (the virtual machine's own
# scheduling); 50 ms let such a first stall make setpoints late before the lead had seen any.
REALTIME_LEAD_TICKS = 200
LOCKSTEP_LEAD_TICKS = 160  # 80 ms: fewer round trips; below the 100 ms watchdog and queue depth
MAX_LEAD_TICKS = 240  # 60 setpoints at 500 Hz: within the OBC's queue (p.SETPOINT_QUEUE_DEPTH)
STALL_LEAD_FACTOR = 1.5  # lead = this x the worst recent host stall (+ the margin below) ...
STALL_LEAD_MARGIN_S = 0.01  # ... when that exceeds the base lead
# A continuous reference faster than this would reach the OBC as a step (its interpolation
# limit, 1 deg per 2 ms; SPEC section 6): refused before streaming. Steps and square waves are
# steps by design and are not rate-checked. The fin itself follows at most ~144 deg/s.
MAX_SETPOINT_RATE_DEG_S = 500.0
TELEMETRY_TIMEOUT_S = 2.0
# A link lost meanwhile (a cable pulled and plugged back in; the OBC's own watchdog has disarmed
# the fin by then) is waited for this long from when the loss is seen, so that the run ends on
# what the OBC's telemetry says once it is back (a FAULT), not on a timeout of its own; a link
# that stays down ends the run as a link error after that. The wait is sliced so that a Stop or
# an E-STOP is seen meanwhile.
LINK_OUTAGE_WAIT_S = 10.0
WAIT_SLICE_S = 0.5
# The end of every run: the fin is ramped back to its rest angle (the torsion bar unloaded) at a
# rate far below its own limit (~144 deg/s) and the current limit, held there until it settles
# within the band (or for at most the timeout), and only then disarmed.
REST_ANGLE_DEG = 0.0
RETURN_RATE_DEG_S = 20.0
REST_BAND_DEG = 0.3
REST_HOLD_S = 0.1  # the fin must stay within the band this long
REST_SETTLE_TIMEOUT_S = 1.0
#: A test armed with the fin further than this from rest is brought to rest first (lead_in)
LEAD_IN_FROM_DEG = 1.0


@dataclass(frozen=True)
class StreamedWaveform:
    """What was sent: the apply tick and reference (mdeg) of every setpoint."""

    start_tick: int
    end_tick: int  # tick after the last setpoint's hold period
    apply_ticks: np.ndarray
    ref_mdeg: np.ndarray
    late_setpoints: int  # as counted by the OBC during the run (from LINK_COUNTERS)
    max_lead_ticks: int = 0  # the largest setpoint lead used (adapted to host stalls)


@dataclass(frozen=True)
class RestReturn:
    """How the fin was brought back to rest at the end of a run."""

    from_deg: float
    start_tick: int
    end_tick: int
    settled: bool  # within REST_BAND_DEG of the rest angle for REST_HOLD_S before DISARM
    fin_deg: float  # the potentiometer's last reading before DISARM


@dataclass
class LeadPolicy:
    """The setpoint lead in OBC ticks: ``base_ticks``, or more when the host has recently stalled
    (``STALL_LEAD_FACTOR`` x the worst stall of the last seconds), at most ``max_ticks``."""

    base_ticks: int
    max_ticks: int = MAX_LEAD_TICKS
    stalls: HostStallMonitor | None = None
    ticks_per_s: float = 2000.0  # OBC ticks per host second (the tick rate x the time scale)

    def ticks(self) -> int:
        if self.stalls is None:
            return self.base_ticks
        wanted_s = STALL_LEAD_FACTOR * self.stalls.recent_worst_s() + STALL_LEAD_MARGIN_S
        return min(self.max_ticks, max(self.base_ticks, math.ceil(wanted_s * self.ticks_per_s)))

    @classmethod
    def for_link(cls, link: Link, stalls: HostStallMonitor | None = None) -> LeadPolicy:
        if link.lockstep:  # the OBC waits for the setpoints: no host stall can make one late
            return cls(LOCKSTEP_LEAD_TICKS)
        ticks_per_s = 1e9 / link.tick_ns * link.time_scale
        base = min(MAX_LEAD_TICKS, round(REALTIME_LEAD_TICKS * link.time_scale))
        return cls(base, MAX_LEAD_TICKS, stalls, ticks_per_s)


@dataclass
class StopRequest:
    """How a running test is asked to end: ``stop`` (the fin returns to rest, then DISARM) or
    ``estop`` (nothing more is sent: the ESTOP itself went out already)."""

    reason: str = ""
    estop: bool = False
    _event: threading.Event = field(default_factory=threading.Event)

    def stop(self, reason: str) -> None:
        if not self._event.is_set():
            self.reason = reason
        self._event.set()

    def emergency(self, reason: str = "E-STOP pressed") -> None:
        self.reason, self.estop = reason, True
        self._event.set()

    @property
    def requested(self) -> bool:
        return self._event.is_set()

    def clear(self) -> None:
        """Ready for the next test (the console keeps one for its session)."""
        self.reason, self.estop = "", False
        self._event.clear()


def sample_waveform(
    waveform: Waveform, start_tick: int, ticks_per_sample: int, tick_rate_hz: int
) -> tuple[np.ndarray, np.ndarray]:
    """Apply ticks and references (int mdeg) of the whole waveform."""
    sample_rate_hz = tick_rate_hz / ticks_per_sample
    t_s = waveform.sample_times_s(sample_rate_hz)
    ref_mdeg = np.rint(waveform.sample(t_s) * 1000.0).astype(np.int64)
    apply_ticks = start_tick + ticks_per_sample * np.arange(len(t_s), dtype=np.int64)
    return apply_ticks, ref_mdeg


class SetpointStream:
    """Setpoints to an armed OBC, in order, stamped ahead of its clock; one per run.

    ``send`` streams a batch and returns once the last has been sent; ``wait_applied`` waits
    until the OBC's telemetry has passed a tick; ``return_to_rest`` ramps the fin from the last
    setpoint sent back to rest. Raises ObcFaultError if the OBC faults or disarms, EStopError
    or TestStopped when ``stop`` asks, ObcRestartedError if the OBC restarts,
    CommandRefusedError if it refuses a setpoint, LinkOutageError if a real-time OBC stayed
    armed through a link loss (TestStopped and LinkOutageError: ``return_to_rest`` next).
    """

    def __init__(
        self, link: Link, lead: LeadPolicy | None = None, stop: StopRequest | None = None
    ) -> None:
        ident = link.ident
        if ident is None:
            raise BenchError("streaming needs an open link (no IDENT yet)")
        self.link = link
        self.lead = lead or LeadPolicy.for_link(link)
        self.stop = stop or StopRequest()
        self.tick_rate_hz = ident.tick_rate_hz
        self.ticks_per_sample = ident.tick_rate_hz // ident.telemetry_rate_hz
        self.epoch = link.epoch
        self.disconnects_seen = link.disconnects  # link losses this stream has dealt with
        self.naks_before = len(link.nak_log)
        self.faults_before = len(link.faults)
        self.last_apply_tick: int | None = None
        self.last_ref_mdeg = 0
        self.max_lead_ticks = 0
        # [first tick, tick after the last setpoint's hold) of the waveform streamed last
        self.waveform_ticks: tuple[int, int] | None = None

    @property
    def sample_rate_hz(self) -> float:
        return self.tick_rate_hz / self.ticks_per_sample

    def next_start_tick(self) -> int:
        """The first apply tick of a new stream: the next sample slot after the last one sent,
        or a lead ahead of the OBC's clock (aligned to the sample grid)."""
        if self.last_apply_tick is not None:
            return self.last_apply_tick + self.ticks_per_sample
        link = self.link
        now = max(link.last_tick, link.latest_obc_tick, 0)  # lockstep: frozen, no telemetry yet
        lead = self.lead.ticks()
        return int(math.ceil((now + lead) / self.ticks_per_sample) * self.ticks_per_sample)

    def send(
        self,
        apply_ticks: list[int],
        refs_mdeg: list[int],
        *,
        progress: Callable[[float], None] | None = None,
        stoppable: bool = True,
        until: Callable[[], bool] | None = None,
    ) -> None:
        """Stream these setpoints (the GC paused meanwhile: a full collection over a long
        capture was measured at up to 100 ms on a loaded machine). ``stoppable``: a Stop ends
        the stream (an E-STOP always does). ``until``: asked as the telemetry arrives; once it
        answers True, the rest is not sent; in lockstep it is asked only once the OBC has
        applied every setpoint sent before, so that it answers on the same telemetry (and the
        stream ends at the same tick) whatever the host's timing."""
        was_enabled = gc.isenabled()
        gc.disable()
        try:
            self._send(apply_ticks, refs_mdeg, progress, stoppable, until)
        finally:
            if was_enabled:
                gc.enable()

    def _send(
        self,
        ticks: list[int],
        refs: list[int],
        progress: Callable[[float], None] | None,
        stoppable: bool,
        until: Callable[[], bool] | None,
    ) -> None:
        link = self.link
        total = len(ticks)
        sent = 0
        # lockstep with ``until``: every batch waits for the OBC to apply the one before, and
        # is sent from that tick. Pipelined, ``until`` would see whatever telemetry the reader
        # happened to have and the OBC would have been let run a host-timed stretch further:
        # the stream (the rest hold), the DISARM after it and every later test would end at
        # ticks set by the host's timing. A few round trips per hold; no other stream uses it.
        in_step = until is not None and link.lockstep
        while sent < total:
            self._check_stop(stoppable)
            if in_step and self.last_apply_tick is not None:
                self._wait_reached(self.last_apply_tick, stoppable=stoppable)
            if until is not None and until():
                return
            seen_tick = link.reached_tick()  # read once: the reader thread moves it on meanwhile
            if in_step and self.last_apply_tick is not None:
                seen_tick = self.last_apply_tick  # reached: the batch's origin, not a later frame
            if not link.lockstep and self._link_lost():
                # lost (and maybe back) since the last wait: what the OBC says then decides
                # before anything more is sent, or the setpoints it missed would go as a burst
                self._wait_for_telemetry(seen_tick, grant_tick=seen_tick + 1, stoppable=stoppable)
                continue
            lead = self.lead.ticks()
            self.max_lead_ticks = max(self.max_lead_ticks, lead)
            horizon = max(seen_tick + lead, ticks[0])
            try:
                while sent < total and ticks[sent] <= horizon:
                    link.send(p.Setpoint(ticks[sent], refs[sent]))
                    self.last_apply_tick, self.last_ref_mdeg = ticks[sent], refs[sent]
                    sent += 1
            except LinkError as error:
                # the link went down between the telemetry and this setpoint (a cable pulled):
                # as in a wait, what the OBC says once it is back decides (_wait_for_telemetry)
                losses_before = self.disconnects_seen
                granted = max(seen_tick + 2, (self.last_apply_tick or 0) + 1)  # as already sent
                # in real time, telemetry newer than any yet: the reader may not have seen the
                # port vanish, and what came before the write proves nothing
                after = seen_tick if link.lockstep else max(seen_tick, link.last_tick)
                try:
                    self._wait_for_telemetry(after, grant_tick=granted, stoppable=stoppable)
                except LinkTimeoutError as timeout:
                    raise LinkTimeoutError(
                        f"{error}, and {timeout} after {sent} of {total} setpoints"
                    ) from error
                if self.disconnects_seen == losses_before:
                    raise  # a write that failed on a link that stayed up
                continue  # lockstep: the OBC waited (in real time _after_outage raised)
            self.check_run()
            if progress is not None:
                progress(sent / total)
            if sent < total:
                try:
                    self._wait_for_telemetry(
                        seen_tick,
                        grant_tick=ticks[sent - 1] + 1,  # what the setpoints sent allow
                        stoppable=stoppable,
                    )
                except LinkTimeoutError as error:
                    raise LinkTimeoutError(
                        f"{error} after {sent} of {total} setpoints: the OBC stopped streaming"
                    ) from error

    def wait_applied(self, end_tick: int, *, stoppable: bool = True) -> None:
        """Wait until telemetry reaches ``end_tick`` (a lockstep OBC is let run to it)."""
        if self.link.lockstep:
            self.link.send(p.Heartbeat(0, end_tick + 1))
        self._wait_reached(end_tick, stoppable=stoppable)

    def _wait_reached(self, end_tick: int, *, stoppable: bool) -> None:
        """Wait until telemetry reaches ``end_tick``, as far as the frames sent let a lockstep
        OBC run (ticks below ``end_tick + 1``)."""
        link = self.link
        while link.reached_tick() < end_tick:
            self._check_stop(stoppable)
            self._wait_for_telemetry(
                link.reached_tick(), grant_tick=end_tick + 1, stoppable=stoppable
            )
            self.check_run()

    def _link_lost(self) -> bool:
        """Whether the link is down or was lost since this stream last dealt with a loss."""
        link = self.link
        return not link.connected or link.disconnects != self.disconnects_seen

    def _wait_for_telemetry(self, after_tick: int, *, grant_tick: int, stoppable: bool) -> None:
        """Wait for telemetry past ``after_tick``: TELEMETRY_TIMEOUT_S, or LINK_OUTAGE_WAIT_S
        from when the link is seen lost (it is being reconnected, or is back and handshaking).
        LinkTimeoutError when neither comes. Telemetry after a loss is checked before anything
        more is sent (``_after_outage``)."""
        link = self.link
        deadline = time.monotonic() + TELEMETRY_TIMEOUT_S
        outage_deadline: float | None = None
        while True:
            slice_s = max(0.0, min(WAIT_SLICE_S, deadline - time.monotonic()))
            try:
                link.wait_for_telemetry(
                    after_tick, slice_s, epoch=self.epoch, grant_tick=grant_tick
                )
                if link.lockstep or not self._link_lost() or link.telemetry_since_loss():
                    break
                # it came before a loss the reader saw just after: in real time what the OBC
                # says after the loss decides, so wait for telemetry newer than any yet
                after_tick = max(after_tick, link.last_tick)
                raise LinkTimeoutError(f"no telemetry from {link.port} since the link was lost")
            except LinkTimeoutError as error:
                now = time.monotonic()
                if outage_deadline is None and link.reconnect_enabled and self._link_lost():
                    outage_deadline = now + LINK_OUTAGE_WAIT_S
                    deadline = max(deadline, outage_deadline)
                if now >= deadline:
                    if outage_deadline is not None:
                        raise LinkTimeoutError(
                            f"{error}; the link was lost and its telemetry not back within "
                            f"{LINK_OUTAGE_WAIT_S:g} s"
                        ) from error
                    raise
            self._check_stop(stoppable)
        if link.disconnects != self.disconnects_seen:
            self._after_outage()

    def _after_outage(self) -> None:
        """The link is back after a loss: the OBC's state decides (its watchdog FAULT, a
        restart: ``check_run`` raises). A lockstep OBC did not run meanwhile, so the stream goes
        on. One in real time that is still armed ran on without setpoints, holding the last it
        applied; those it missed are never replayed (they would reach it as a burst of steps):
        LinkOutageError, with the stream moved on to the OBC's present (its clock, the reference
        its telemetry shows), so that ``return_to_rest`` ramps from where the fin is held."""
        link = self.link
        self.disconnects_seen = link.disconnects
        self.check_run()
        if not link.lockstep:
            self.last_apply_tick = None  # the next setpoint a lead ahead of the OBC's clock
            self.last_ref_mdeg = link.obc_ref_mdeg
            raise LinkOutageError(
                f"the link to {link.port} was lost during the test and the OBC stayed armed; "
                "the setpoints it missed are not replayed: the test is stopped and the fin "
                "brought back to rest"
            )

    def stream_waveform(
        self,
        waveform: Waveform,
        *,
        rate_limit_deg_s: float | None = None,
        progress: Callable[[float], None] | None = None,
        then_rest: bool = False,
        limits_checked: bool = False,
    ) -> StreamedWaveform:
        """Check ``waveform`` against the limits (before anything is sent; ``limits_checked``:
        the caller did, with ``check_waveform``), stream it, and wait until its last sample has
        been applied; with ``then_rest`` return without waiting (the caller streams
        ``return_to_rest`` straight after, and counts the late setpoints: ``late_setpoints`` is
        then -1)."""
        link = self.link
        if not limits_checked:
            self.check_waveform(waveform, rate_limit_deg_s)
        # sampled before the start tick is chosen: the first sampling of a kind can take a
        # second (a chirp's scipy.signal import), which would make that much of it late
        offsets, ref_mdeg = sample_waveform(waveform, 0, self.ticks_per_sample, self.tick_rate_hz)
        start_tick = self.next_start_tick()
        apply_ticks = offsets + start_tick
        end_tick = int(apply_ticks[-1]) + self.ticks_per_sample
        self.waveform_ticks = (start_tick, end_tick)  # known even if the test is stopped
        late_before = 0 if then_rest else late_setpoints(link)
        self.send(apply_ticks.tolist(), ref_mdeg.tolist(), progress=progress)
        if then_rest:
            late = -1
        else:
            self.wait_applied(end_tick)
            late = late_setpoints(link) - late_before
        return StreamedWaveform(
            start_tick, end_tick, apply_ticks, ref_mdeg, late, self.max_lead_ticks
        )

    @property
    def fin_limit_deg(self) -> float:
        """The OBC's fin limit (its CONFIG_REPORT), never beyond +-10 deg."""
        report = self.link.config_report
        return min(p.FIN_LIMIT_DEG, report.fin_limit_deg if report else p.FIN_LIMIT_DEG)

    def check_waveform(self, waveform: Waveform, rate_limit_deg_s: float | None = None) -> None:
        """``check_limits`` against the fin limit and the rate limit: a UsageError naming the
        limit, before anything is sent."""
        check_limits(
            waveform,
            fin_limit_deg=self.fin_limit_deg,
            rate_limit_deg_s=rate_limit_deg_s or MAX_SETPOINT_RATE_DEG_S,
            sample_rate_hz=self.sample_rate_hz,
        )

    def lead_in(self, fin_deg: float | None) -> RestReturn | None:
        """Before a test's waveform: an OBC armed with the fin ``fin_deg`` away from rest by
        more than LEAD_IN_FROM_DEG is brought to rest first, as at the end of a test (a ramp at
        RETURN_RATE_DEG_S, then held until settled). ARM takes the reference from where the fin
        is (SPEC 8), which after an E-STOP and its Reset is wherever the fin was left: the
        waveform's first setpoint would otherwise be a step from there, driven at the output
        limit. None (nothing sent) when the fin is at rest or not known."""
        if fin_deg is None or abs(fin_deg - REST_ANGLE_DEG) <= LEAD_IN_FROM_DEG:
            return None
        # from within the fin limit: ARM holds a fin left beyond it at the limit (SPEC 8), and
        # no setpoint beyond it is sent
        limit_deg = self.fin_limit_deg
        self.last_ref_mdeg = p.messages.deg_to_mdeg(max(-limit_deg, min(limit_deg, fin_deg)))
        rest = self.return_to_rest()
        # it waited until the OBC had applied its last setpoint: the waveform begins a lead
        # ahead of the OBC's clock (which holds the rest meanwhile), not at the slot after it
        self.last_apply_tick = None
        return rest

    def return_to_rest(
        self, rest_deg: float = REST_ANGLE_DEG, rate_deg_s: float = RETURN_RATE_DEG_S
    ) -> RestReturn:
        """Ramp from the last setpoint sent to ``rest_deg`` at ``rate_deg_s``, then hold there
        until the fin (potentiometer) has stayed within REST_BAND_DEG for REST_HOLD_S, for at
        most REST_SETTLE_TIMEOUT_S. A Stop cannot cut it short; an E-STOP or a fault can."""
        link = self.link
        from_deg = p.messages.mdeg_to_deg(self.last_ref_mdeg)
        rest_mdeg = p.messages.deg_to_mdeg(rest_deg)
        start_tick = self.next_start_tick()
        capture = link.start_capture()
        try:
            if self.last_ref_mdeg != rest_mdeg:
                ramp = Ramp(start_deg=from_deg, end_deg=rest_deg, rate_deg_s=rate_deg_s)
                ticks, refs = sample_waveform(
                    ramp, start_tick, self.ticks_per_sample, self.tick_rate_hz
                )
                self.send(ticks.tolist(), refs.tolist(), stoppable=False)
            hold_start = self.next_start_tick()
            count = math.ceil(REST_SETTLE_TIMEOUT_S * self.sample_rate_hz)
            hold = [hold_start + k * self.ticks_per_sample for k in range(count)]
            settle = _SettleWatch(
                capture, link.ident.pot_deg_per_lsb if link.ident else 0.0, rest_deg, hold_start
            )
            settle.hold_ticks = round(REST_HOLD_S * self.tick_rate_hz)
            self.send(hold, [rest_mdeg] * count, stoppable=False, until=settle.settled)
            end_tick = (self.last_apply_tick or hold_start) + self.ticks_per_sample
            self.wait_applied(end_tick, stoppable=False)
            settle.settled()
            return RestReturn(from_deg, start_tick, end_tick, settle.is_settled, settle.fin_deg)
        finally:
            link.stop_capture(capture)

    def _check_stop(self, stoppable: bool) -> None:
        stop = self.stop
        if stop.estop:
            raise EStopError(
                f"{stop.reason}: the motor current is cut, the fin is free (E-STOP latched)"
            )
        if stoppable and stop.requested:
            raise TestStopped(stop.reason or "stopped by the operator")

    def check_run(self) -> None:
        """Raise if the OBC restarted, faulted, refused a setpoint or left the armed state."""
        link = self.link
        if link.epoch != self.epoch:
            raise ObcRestartedError(
                f"the OBC restarted during the test (its clock began again at tick "
                f"{link.last_tick}); the fin is disarmed"
            )
        if len(link.faults) > self.faults_before:
            fault = link.faults[self.faults_before]
            kind = EStopError if fault.code == p.FaultCode.ESTOP else ObcFaultError
            code = p.enum_name(p.FaultCode, fault.code).lower()
            raise kind(
                f"the OBC faulted at tick {fault.tick}: {code} (detail {fault.detail}); "
                "the fin is disarmed"
            )
        for nak in link.nak_log[self.naks_before :]:
            if nak.cmd_type == p.MsgType.SETPOINT:
                raise CommandRefusedError(
                    f"the OBC refused a setpoint: {p.enum_name(p.NakCode, nak.code).lower()} "
                    f"({_setpoint_nak_detail(nak)})",
                    nak.code,
                    nak.detail,
                )
        if link.state != p.ObcState.ARMED:
            raise ObcFaultError(
                f"the OBC left the armed state ({p.enum_name(p.ObcState, int(link.state))})"
            )


def _setpoint_nak_detail(nak: p.Nak) -> str:
    """What a SETPOINT NAK's detail means (SPEC 1.1, 8)."""
    if nak.code == p.NakCode.OUT_OF_RANGE:
        return f"ref {p.messages.mdeg_to_deg(nak.detail):.3f} deg"
    if nak.code == p.NakCode.NOT_ARMED:
        return f"it is {p.enum_name(p.ObcState, nak.detail)}"
    if nak.code == p.NakCode.BUSY and nak.detail in _BUSY_DETAILS:
        return _BUSY_DETAILS[nak.detail]
    return f"detail {nak.detail}"


_BUSY_DETAILS = {1: "its waveform generator runs", 2: "its setpoint queue is full"}


class _SettleWatch:
    """Whether the fin has stayed within REST_BAND_DEG of ``rest_deg`` for ``hold_ticks``, from
    the telemetry captured since ``from_tick`` (read incrementally as it arrives)."""

    def __init__(self, capture: Capture, pot_deg_per_lsb: float, rest_deg: float, from_tick: int):
        self.capture = capture
        self.pot_deg_per_lsb = pot_deg_per_lsb
        self.rest_deg = rest_deg
        self.from_tick = from_tick
        self.hold_ticks = 0
        self.fin_deg = math.nan
        self.is_settled = False
        self._seen = 0
        self._in_band_since: int | None = None

    def settled(self) -> bool:
        table = self.capture.rows.table(self._seen)  # the rows the reader added since
        self._seen += len(table)
        tick_col, pot_col = RAW_COLUMNS.index("tick"), RAW_COLUMNS.index("pot_raw")
        for tick, pot_raw in table[:, (tick_col, pot_col)].tolist():
            self.fin_deg = pot_raw * self.pot_deg_per_lsb
            if tick < self.from_tick:
                continue
            if abs(self.fin_deg - self.rest_deg) > REST_BAND_DEG:
                self._in_band_since = None
            elif self._in_band_since is None:
                self._in_band_since = tick
            if self._in_band_since is not None and tick - self._in_band_since >= self.hold_ticks:
                self.is_settled = True
        return self.is_settled


def stream_waveform(
    link: Link,
    waveform: Waveform,
    *,
    lead_ticks: int | None = None,
    rate_limit_deg_s: float | None = None,
    progress: Callable[[float], None] | None = None,
) -> StreamedWaveform:
    """Stream ``waveform`` to an armed OBC (one stream, no return to rest); returns once its
    last sample has been applied. ``lead_ticks``: a fixed lead instead of the link's policy."""
    lead = LeadPolicy(lead_ticks) if lead_ticks is not None else None
    return SetpointStream(link, lead).stream_waveform(
        waveform, rate_limit_deg_s=rate_limit_deg_s, progress=progress
    )


def late_setpoints(link: Link) -> int:
    """The OBC's count of late setpoints, asked for now (LINK_COUNTERS is otherwise 1 Hz)."""
    counters = link.request(p.GetCounters(), lambda m, _seq: isinstance(m, p.LinkCounters))
    return int(counters.late_setpoints)
