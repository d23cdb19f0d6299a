"""Setpoint streaming: a waveform sampled at the telemetry rate, stamped with the OBC tick at
which each sample applies, sent a lead ahead of the OBC's clock.

The streamer is clocked by the telemetry it receives, not by the host clock: whenever telemetry
reaches tick T it sends every setpoint due up to T + lead. Host jitter smaller than the lead never
reaches the waveform (the OBC applies each sample at its stamped tick), and the same rule drives a
lockstep emulator, which advances only as far as the setpoints received allow.
"""

from __future__ import annotations

import gc
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

import protocol as p
from bench.errors import BenchError, CommandRefusedError, LinkTimeoutError
from bench.link import Link
from bench.setpoints import Waveform, check_limits

# 50 ms (25 setpoints queued at the OBC): a Python host on a loaded machine stalls for tens
# of ms at times; the stamped setpoints make the lead invisible in the waveform
REALTIME_LEAD_TICKS = 100
LOCKSTEP_LEAD_TICKS = 160  # 80 ms: fewer round trips; below the 100 ms watchdog and queue depth
MAX_LEAD_TICKS = 240  # 60 setpoints: within the OBC's 64-deep queue (SPEC section 6)
# A continuous reference faster than this would reach the OBC as a step (its interpolation
# limit, 1 deg per 2 ms; SPEC section 6): refused before streaming. Steps and square waves are
# steps by design and are not rate-checked. The fin itself follows at most ~144 deg/s.
MAX_SETPOINT_RATE_DEG_S = 500.0
FIN_LIMIT_DEG = 10.0
TELEMETRY_TIMEOUT_S = 2.0


class ObcFaultError(BenchError):
    """The OBC faulted or disarmed while a waveform was streaming."""


@dataclass(frozen=True)
class StreamedWaveform:
    """What was sent: the apply tick and reference (mdeg) of every setpoint."""

    start_tick: int
    end_tick: int  # tick after the last setpoint's hold period
    apply_ticks: np.ndarray
    ref_mdeg: np.ndarray
    late_setpoints: int  # as counted by the OBC during the run (from LINK_COUNTERS)


def sample_waveform(
    waveform: Waveform, start_tick: int, ticks_per_sample: int, tick_rate_hz: int
) -> tuple[np.ndarray, np.ndarray]:
    """Apply ticks and references (int mdeg) of the whole waveform."""
    sample_rate_hz = tick_rate_hz / ticks_per_sample
    t_s = waveform.sample_times_s(sample_rate_hz)
    ref_mdeg = np.rint(waveform.sample(t_s) * 1000.0).astype(np.int64)
    apply_ticks = start_tick + ticks_per_sample * np.arange(len(t_s), dtype=np.int64)
    return apply_ticks, ref_mdeg


def stream_waveform(link: Link, waveform: Waveform, **kwargs: Any) -> StreamedWaveform:
    """Stream ``waveform`` to an armed OBC; returns once its last sample has been applied.

    Raises SetpointLimitError before sending anything if the waveform exceeds the fin limit
    or the setpoint rate limit; ObcFaultError if the OBC faults or disarms;
    CommandRefusedError if it refuses a setpoint. Keyword arguments: ``lead_ticks``,
    ``rate_limit_deg_s``, ``progress``.

    The cyclic garbage collector is paused while streaming: a full collection over the
    telemetry captured so far (about 100 k tuples after a few minutes) was measured at up to
    100 ms on a loaded machine, longer than the 50 ms setpoint lead. Captured telemetry holds
    no reference cycles; reference counting frees everything else meanwhile.
    """
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        return _stream(link, waveform, **kwargs)
    finally:
        if was_enabled:
            gc.enable()


def _stream(
    link: Link,
    waveform: Waveform,
    *,
    lead_ticks: int | None = None,
    rate_limit_deg_s: float | None = None,
    progress: Callable[[float], None] | None = None,
) -> StreamedWaveform:
    ident = link.ident
    if ident is None:
        raise BenchError("stream_waveform needs an open link (no IDENT yet)")
    obc_limit_mdeg = link.config_report.fin_limit_mdeg if link.config_report else 10_000
    fin_limit_deg = min(FIN_LIMIT_DEG, obc_limit_mdeg / 1000.0)  # never beyond +-10 deg
    check_limits(
        waveform,
        fin_limit_deg=fin_limit_deg,
        rate_limit_deg_s=rate_limit_deg_s or MAX_SETPOINT_RATE_DEG_S,
    )
    ticks_per_sample = ident.tick_rate_hz // ident.telemetry_rate_hz
    if lead_ticks is None:
        lead_ticks = (
            LOCKSTEP_LEAD_TICKS
            if link.lockstep
            else min(MAX_LEAD_TICKS, round(REALTIME_LEAD_TICKS * link.time_scale))
        )
    lead = lead_ticks
    now = max(link.last_tick, link.latest_obc_tick, 0)  # lockstep: frozen, no telemetry yet
    start_tick = int(math.ceil((now + lead) / ticks_per_sample) * ticks_per_sample)
    apply_ticks, ref_mdeg = sample_waveform(
        waveform, start_tick, ticks_per_sample, ident.tick_rate_hz
    )
    late_before = _late_setpoints(link)
    naks_before = len(link.nak_log)
    faults_before = len(link.faults)
    total = len(apply_ticks)
    sent = 0
    ticks_list = apply_ticks.tolist()
    refs_list = ref_mdeg.tolist()
    while sent < total:
        seen_tick = link.last_tick  # read once: the reader thread moves it on meanwhile
        horizon = max(seen_tick + lead, start_tick)
        while sent < total and ticks_list[sent] <= horizon:
            link.send(p.Setpoint(ticks_list[sent], refs_list[sent]))
            sent += 1
        _check_run(link, naks_before, faults_before)
        if progress is not None:
            progress(sent / total)
        if sent < total:
            try:
                link.wait_for_telemetry(seen_tick, TELEMETRY_TIMEOUT_S)
            except LinkTimeoutError as error:
                raise LinkTimeoutError(
                    f"{error} after {sent} of {total} setpoints: the OBC stopped streaming"
                ) from error
    end_tick = ticks_list[-1] + ticks_per_sample
    if link.lockstep:
        # a lockstep OBC runs only as far as the setpoints allow: let it finish the last hold
        link.send(p.Heartbeat(0, end_tick + 1))
    while link.last_tick < end_tick:
        link.wait_for_telemetry(link.last_tick, TELEMETRY_TIMEOUT_S)
        _check_run(link, naks_before, faults_before)
    return StreamedWaveform(
        start_tick, end_tick, apply_ticks, ref_mdeg, _late_setpoints(link) - late_before
    )


def _late_setpoints(link: Link) -> int:
    """The OBC's count of late setpoints, asked for now (LINK_COUNTERS is otherwise 1 Hz)."""
    counters = link.request(p.GetCounters(), lambda m, _seq: isinstance(m, p.LinkCounters))
    return int(counters.late_setpoints)


def _check_run(link: Link, naks_before: int, faults_before: int) -> None:
    if len(link.faults) > faults_before:
        fault = link.faults[faults_before]
        raise ObcFaultError(
            f"the OBC faulted at tick {fault.tick}: {p.FaultCode(fault.code).name.lower()} "
            f"(detail {fault.detail}); the fin is disarmed"
        )
    for nak in link.nak_log[naks_before:]:
        if nak.cmd_type == p.MsgType.SETPOINT:
            raise CommandRefusedError(
                f"the OBC refused a setpoint: {p.NakCode(nak.code).name.lower()} "
                f"(ref {nak.detail / 1000:.3f} deg)",
                nak.code,
                nak.detail,
            )
    if link.state != p.ObcState.ARMED:
        raise ObcFaultError(f"the OBC left the armed state ({p.ObcState(link.state).name})")
