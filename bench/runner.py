"""A bench session (port or embedded emulator, link, recording) and the waveform test run on it.

The session's link, heartbeats, streaming and recorder run in the link engine, a process of
their own (``bench.engine``); ``BenchSession`` is its client, shared by the headless CLI and the
terminal UI. Headless: never imports textual.
"""

from __future__ import annotations

import contextlib
import shlex
import signal
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import protocol as p
from bench.engine.client import EngineClient, RemoteLink
from bench.engine.server import EngineOptions, RunOrder
from bench.link import DEFAULT_BAUD
from bench.results import FaultRecord, Gains, RestRecord, RunRecord
from bench.setpoints import Waveform
from bench.streaming import RestReturn, StreamedWaveform
from bench.telemetry import Scaling, TelemetryArrays
from protocol.messages import MDEG_PER_DEG


@dataclass
class SessionOptions:
    port: str | None = None  # None: the embedded emulator
    baud: int = DEFAULT_BAUD
    speed: float = 1.0
    lockstep: bool = False
    seed: int | None = None
    emulator_params: Path | None = None
    emulator_args: list[str] = field(default_factory=list)
    out_dir: Path = Path("out")
    record: bool = True
    note: str = ""
    campaign: str = ""
    reconnect: bool = True

    def engine_options(self) -> EngineOptions:
        return EngineOptions(
            port=self.port,
            baud=self.baud,
            speed=self.speed,
            lockstep=self.lockstep,
            seed=self.seed,
            emulator_params=self.emulator_params,
            emulator_args=list(self.emulator_args),
            out_dir=self.out_dir,
            record=self.record,
            reconnect=self.reconnect,
            session_metadata={
                "command_line": shlex.join(sys.argv),
                "campaign": self.campaign,
                "operator_note": self.note,
            },
        )


class BenchSession(contextlib.AbstractContextManager["BenchSession"]):
    """The link engine (emulator if no port, link, recorder) for one session; closing it
    stops a running test (the fin returns to rest), disarms and completes the recording."""

    def __init__(
        self,
        options: SessionOptions,
        on_event: Callable[[str, str], None] | None = None,
        on_closed: Callable[[str], None] | None = None,
    ):
        self.options = options
        self.on_event = on_event
        self.on_closed = on_closed  # told, after closing, what became of the fin and the file
        self.disarm_acknowledged: bool | None = None  # None: the fin was not armed
        self.client = EngineClient(options.engine_options(), on_event=self._event)
        self.link: RemoteLink | None = None
        self.session_path: Path | None = None
        self.close_error = ""
        self._closed = False
        self._saved_handlers: dict[int, Any] = {}

    def _event(self, kind: str, text: str) -> None:
        if self.on_event is not None:
            self.on_event(kind, text)

    def __enter__(self) -> BenchSession:
        # in the main thread, a Ctrl-C or SIGTERM while the session is open only sets a flag:
        # the client's waits end with KeyboardInterrupt where it is safe, never inside a lock
        self._saved_handlers = {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._saved_handlers[sig] = signal.signal(sig, self._interrupted)
        try:
            info = self.client.open()
        except BaseException:
            self._restore_handlers()
            raise
        self.link = RemoteLink(self.client)
        self.session_path = info.session_path
        return self

    def _interrupted(self, _signum: int, _frame: object) -> None:
        self.client.interrupt.set()

    def _restore_handlers(self) -> None:
        for sig, handler in self._saved_handlers.items():
            signal.signal(sig, handler)
        self._saved_handlers = {}

    @property
    def emulator_device(self) -> str | None:
        return self.client.info.emulator_device if self.client.info else None

    def close(self) -> None:
        """Idempotent: see the class."""
        if self._closed:
            return
        self._closed = True
        info = self.client.close()
        if info is not None:
            self.disarm_acknowledged = info.disarm_acknowledged
            self.close_error = info.error
        elif self.client.ended:
            self.close_error = f"the link engine ended: {self.client.ended}"

    def __exit__(self, *exc: object) -> None:
        # a second Ctrl-C (or SIGTERM) only sets the flag again: it cannot cut the fin's return
        # to rest, the disarm or the recorder's close short
        try:
            self.close()
        finally:
            self._restore_handlers()
        if self.on_closed is not None:
            self.on_closed(self.close_report())

    def close_report(self) -> str:
        """What became of the fin and the recording, in a sentence."""
        fin = {
            None: "the fin was not armed",
            True: "the fin is disarmed (the OBC acknowledged DISARM)",
            False: "DISARM was NOT acknowledged: check the fin (the OBC watchdog disarms it "
            "100 ms after the last frame)",
        }[self.disarm_acknowledged]
        if self.session_path is None:
            return fin
        if self.close_error:
            return (
                f"{fin}; the session file {self.session_path} is NOT complete: {self.close_error}"
            )
        return f"{fin}; the session file {self.session_path} is closed"

    @property
    def scaling(self) -> Scaling:
        assert self.link is not None
        return Scaling.from_ident(self.link.ident)

    def record_event(self, kind: str, text: str, **fields: Any) -> None:
        """An event in the session recording (operator notes, campaign steps)."""
        self.client.call("event", kind=kind, text=text, fields=fields)


@dataclass(frozen=True)
class WaveformRun:
    """One waveform test: what was streamed and the telemetry of its window."""

    name: str
    waveform: Waveform
    config: p.ConfigReport
    streamed: StreamedWaveform
    telemetry: TelemetryArrays
    faults: list[p.Fault]
    tick_rate_hz: int = 2000  # the OBC's (IDENT)
    rest: RestReturn | None = None  # how the fin was brought back to rest after the run

    def summary(self) -> RunRecord:
        """The run's summary for results.json (the analysis adds the metrics)."""
        streamed = self.streamed
        # the setpoints' spacing is the telemetry period (IDENT's rates), 1 setpoint or many
        ticks_per_sample = (streamed.end_tick - streamed.start_tick) // len(streamed.apply_ticks)
        expected = (streamed.end_tick - streamed.start_tick) // ticks_per_sample
        tel = self.telemetry
        frames = np.unique(tel.tick[tel.tick % ticks_per_sample == 0])
        missing = expected - len(frames)
        rest = self.rest
        return RunRecord(
            test=self.name,
            waveform=self.waveform.to_dict(),
            controller=p.enum_name(p.ControllerKind, self.config.controller).lower(),
            gains=gains_of(self.config),
            feedback=p.enum_name(p.FeedbackSource, self.config.feedback).lower(),
            config_hash=f"{self.config.config_hash:08x}",
            start_tick=self.streamed.start_tick,
            end_tick=self.streamed.end_tick,
            duration_s=(self.streamed.end_tick - self.streamed.start_tick) / self.tick_rate_hz,
            setpoints_sent=len(self.streamed.apply_ticks),
            samples=len(tel),
            telemetry_frames_expected=int(expected),
            telemetry_frames_missing=int(max(missing, 0)),
            reference_echo_mismatches=echo_mismatches(
                self.streamed, tel, self.config.reference_mode
            ),
            late_setpoints=self.streamed.late_setpoints,
            faults=tuple(
                FaultRecord(f.tick, p.enum_name(p.FaultCode, f.code).lower(), f.detail)
                for f in self.faults
            ),
            max_setpoint_lead_ms=self.streamed.max_lead_ticks * 1000 / self.tick_rate_hz,
            telemetry_profile=p.enum_name(p.TelemetryProfile, self.config.telemetry_profile)
            .lower()
            .replace("_", "-"),
            return_to_rest=None
            if rest is None
            else RestRecord(
                from_deg=rest.from_deg,
                duration_s=(rest.end_tick - rest.start_tick) / self.tick_rate_hz,
                settled=rest.settled,
                fin_deg_at_disarm=rest.fin_deg,
            ),
        )


def gains_of(config: p.Config | p.ConfigReport) -> Gains:
    return Gains(config.kp_v_per_deg, config.ki_v_per_deg_s, config.kd_v_s_per_deg)


def echo_mismatches(
    streamed: StreamedWaveform, tel: TelemetryArrays, reference_mode: int = p.ReferenceMode.HOLD
) -> int:
    """Samples whose echoed reference differs from the reference the OBC should apply at that
    tick: the setpoint in force, or in reference mode LINEAR the value interpolated towards
    the next setpoint as SPEC section 6 defines it (integers, rounded half away from zero).
    The difference shows in full-rate telemetry, whose 2 kHz samples fall between setpoints."""
    if len(tel) == 0:
        return len(streamed.apply_ticks)
    apply_ticks = np.asarray(streamed.apply_ticks, dtype=np.int64)
    refs = np.asarray(streamed.ref_mdeg, dtype=np.int64)
    index = np.searchsorted(apply_ticks, tel.tick, side="right") - 1
    valid = index >= 0
    index, ticks = index[valid], tel.tick[valid]
    expected = refs[index]
    if reference_mode == p.ReferenceMode.LINEAR and len(apply_ticks) > 1:
        has_next = index + 1 < len(apply_ticks)
        following = np.minimum(index + 1, len(apply_ticks) - 1)
        span = apply_ticks[following] - apply_ticks[index]
        delta = refs[following] - expected
        ramp = (
            has_next
            & (span > 0)
            & (span <= p.INTERPOLATE_MAX_TICKS)
            & (np.abs(delta) <= p.INTERPOLATE_MAX_STEP_MDEG)
        )
        safe_span = np.where(span > 0, span, 1)
        step = (2 * np.abs(delta) * (ticks - apply_ticks[index]) + safe_span) // (2 * safe_span)
        expected = np.where(ramp, expected + np.sign(delta) * step, expected)
    echoed = np.rint(tel.ref_deg[valid] * MDEG_PER_DEG).astype(np.int64)
    return int(np.count_nonzero(expected != echoed))


def run_waveform(
    session: BenchSession,
    name: str,
    waveform: Waveform,
    config: p.Config,
    *,
    progress: Callable[[float], None] | None = None,
) -> WaveformRun:
    """Configure, arm, stream ``waveform``, bring the fin back to rest and disarm (all in the
    link engine), then collect the run's telemetry."""
    assert session.link is not None
    result = session.client.run(RunOrder(name, waveform, config), progress)
    scaling = session.scaling
    telemetry = TelemetryArrays.from_raw(result.raw, scaling, result.host_time_ns)
    streamed = result.streamed
    return WaveformRun(
        name,
        waveform,
        result.config,
        streamed,
        telemetry.between_ticks(streamed.start_tick, streamed.end_tick),
        list(result.faults),
        scaling.tick_rate_hz,
        result.rest,
    )
