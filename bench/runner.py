"""A bench session (port or embedded emulator, link, recording) and the waveform test run on it.

Shared by the headless CLI and (later) the terminal UI. Headless: never imports textual.
"""

from __future__ import annotations

import contextlib
import json
import shlex
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import protocol as p
from bench import __version__
from bench.emulator import EmbeddedEmulator
from bench.errors import LinkError
from bench.link import DEFAULT_BAUD, Link
from bench.setpoints import Waveform
from bench.streaming import StreamedWaveform, stream_waveform
from bench.telemetry import Scaling, TelemetryArrays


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


class BenchSession(contextlib.AbstractContextManager["BenchSession"]):
    """Emulator (if no port) + link + recorder; closes all of them, in order, whatever happens."""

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
        self.emulator: EmbeddedEmulator | None = None
        self.link: Link | None = None
        self.recorder: Any = None  # bench.recorder.Recorder
        self.session_path: Path | None = None
        self._stack = contextlib.ExitStack()

    def __enter__(self) -> BenchSession:
        try:
            self._open()
        except BaseException:
            self._stack.close()
            raise
        return self

    def _open(self) -> None:
        o = self.options
        port = o.port
        if port is None:
            self.emulator = EmbeddedEmulator(
                speed=o.speed,
                lockstep=o.lockstep,
                seed=o.seed,
                params=o.emulator_params,
                extra_args=o.emulator_args,
            )
            self._stack.enter_context(self.emulator)
            port = self.emulator.port
        link = Link(
            port,
            o.baud,
            reconnect=o.reconnect,
            on_event=self.on_event,
            time_scale=o.speed if o.port is None and not o.lockstep else 1.0,
        )
        self._stack.enter_context(link)
        self.link = link
        assert link.ident is not None
        if o.record:
            from bench.recorder import Recorder

            o.out_dir.mkdir(parents=True, exist_ok=True)
            self.session_path = o.out_dir / "session.mcap"
            self.recorder = Recorder(self.session_path, self._start_metadata(), ident=link.ident)
            self._stack.enter_context(self.recorder)
            # closing runs in reverse: disarm, end metadata, detach, then the recorder closes
            self._stack.callback(self._detach_recorder)
            self._stack.callback(self._end_metadata)
            link.sink = self.recorder
        self._stack.callback(self._disarm)

    def _detach_recorder(self) -> None:
        if self.link is not None:
            self.link.sink = None

    def _disarm(self) -> None:
        link = self.link
        # only an armed fin: a DISARM after an e-stop would release its latch
        if link is not None and link.connected and link.state == p.ObcState.ARMED:
            self.disarm_acknowledged = link.safe_disarm()

    def _start_metadata(self) -> dict[str, dict[str, str]]:
        link = self.link
        assert link is not None and link.ident is not None
        ident = link.ident
        report = link.config_report
        o = self.options
        return {
            "session": {
                "software": "afc-bench",
                "software_version": __version__,
                "command_line": shlex.join(sys.argv),
                "campaign": o.campaign,
                "operator_note": o.note,
                "port": o.port or "embedded emulator",
                "baud": str(o.baud),
                "emulated": "true" if ident.emulated else "false",
                "lockstep": "true" if link.lockstep else "false",
                "speed": str(o.speed),
                "start_time_unix_ns": str(time.time_ns()),
            },
            "obc_ident": {
                name: (value.hex() if isinstance(value, bytes) else str(value))
                for name, value in zip(ident._fields, ident, strict=True)
            }
            | {"firmware_name": ident.firmware_name},
            "config_start": _config_metadata(report),
        }

    def _end_metadata(self) -> None:
        link, recorder = self.link, self.recorder
        if link is None or recorder is None:
            return
        report: p.ConfigReport | None
        try:
            report = link.get_config() if link.connected else link.config_report
        except LinkError:
            report = link.config_report
        recorder.set_end_metadata("config_end", _config_metadata(report))
        recorder.set_end_metadata(
            "link_end",
            {k: json.dumps(v) for k, v in link.health.last.items()}
            | {"disconnects": str(link.disconnects)},
        )

    def __exit__(self, *exc: object) -> None:
        # a second Ctrl-C (or SIGTERM) must not cut the disarm or the recorder's close short
        in_main = threading.current_thread() is threading.main_thread()
        saved = {}
        if in_main:
            for sig in (signal.SIGINT, signal.SIGTERM):
                saved[sig] = signal.signal(sig, signal.SIG_IGN)
        try:
            self._stack.close()
        finally:
            for sig, handler in saved.items():
                signal.signal(sig, handler)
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
        if self.recorder is None:
            return fin
        return f"{fin}; the session file {self.session_path} is closed"

    @property
    def scaling(self) -> Scaling:
        assert self.link is not None and self.link.ident is not None
        return Scaling.from_ident(self.link.ident)


def _config_metadata(report: p.ConfigReport | None) -> dict[str, str]:
    if report is None:
        return {"config_hash": "unknown"}
    out = {name: str(value) for name, value in zip(report._fields, report, strict=True)}
    out["config_hash"] = f"{report.config_hash:08x}"
    out["controller_name"] = p.ControllerKind(report.controller).name.lower()
    out["feedback_name"] = p.FeedbackSource(report.feedback).name.lower()
    return out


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

    def summary(self) -> dict[str, Any]:
        """The run's summary for results.json (the analysis adds the metrics)."""
        ticks_per_sample = (
            int(np.median(np.diff(self.streamed.apply_ticks)))
            if len(self.streamed.apply_ticks) > 1
            else 4
        )
        expected = (self.streamed.end_tick - self.streamed.start_tick) // ticks_per_sample
        tel = self.telemetry
        frames = np.unique(tel.tick[tel.tick % ticks_per_sample == 0])
        missing = expected - len(frames)
        echo = echo_mismatches(self.streamed, tel)
        return {
            "test": self.name,
            "waveform": self.waveform.to_dict(),
            "controller": p.ControllerKind(self.config.controller).name.lower(),
            "gains": {
                "kp_v_per_deg": self.config.kp_v_per_deg,
                "ki_v_per_deg_s": self.config.ki_v_per_deg_s,
                "kd_v_s_per_deg": self.config.kd_v_s_per_deg,
            },
            "feedback": p.FeedbackSource(self.config.feedback).name.lower(),
            "config_hash": f"{self.config.config_hash:08x}",
            "start_tick": self.streamed.start_tick,
            "end_tick": self.streamed.end_tick,
            "duration_s": (self.streamed.end_tick - self.streamed.start_tick) / self.tick_rate_hz,
            "setpoints_sent": len(self.streamed.apply_ticks),
            "samples": len(tel),
            "telemetry_frames_expected": int(expected),
            "telemetry_frames_missing": int(max(missing, 0)),
            "reference_echo_mismatches": echo,
            "late_setpoints": self.streamed.late_setpoints,
            "faults": [
                {"tick": f.tick, "code": p.FaultCode(f.code).name.lower(), "detail": f.detail}
                for f in self.faults
            ],
        }


def echo_mismatches(streamed: StreamedWaveform, tel: TelemetryArrays) -> int:
    """Samples whose echoed reference differs from the setpoint in force at that tick."""
    if len(tel) == 0:
        return len(streamed.apply_ticks)
    index = np.searchsorted(streamed.apply_ticks, tel.tick, side="right") - 1
    valid = index >= 0
    expected = streamed.ref_mdeg[index[valid]]
    echoed = np.rint(tel.ref_deg[valid] * 1000).astype(np.int64)
    return int(np.count_nonzero(expected != echoed))


def run_waveform(
    session: BenchSession,
    name: str,
    waveform: Waveform,
    config: p.Config,
    *,
    progress: Callable[[float], None] | None = None,
) -> WaveformRun:
    """Configure, arm, stream ``waveform``, disarm (always), and collect the run's telemetry."""
    link = session.link
    assert link is not None
    report = link.configure(config)
    recorder = session.recorder
    if recorder is not None:
        recorder.write_event(
            "test_start", name, link.obc_time_ns(), time.time_ns(), waveform=waveform.to_dict()
        )
    faults_before = len(link.faults)
    capture = link.start_capture()
    try:
        link.arm()
        streamed = stream_waveform(link, waveform, progress=progress)
    finally:
        link.stop_capture(capture)
        # not after an e-stop: DISARM releases the latch, which is the operator's to release
        if link.connected and link.state != p.ObcState.ESTOP:
            session.disarm_acknowledged = link.safe_disarm()
    telemetry = TelemetryArrays.from_messages(
        capture.messages, session.scaling, capture.host_time_ns
    ).between_ticks(streamed.start_tick, streamed.end_tick)
    if recorder is not None:
        recorder.write_event("test_end", name, link.obc_time_ns(), time.time_ns())
    return WaveformRun(
        name,
        waveform,
        report,
        streamed,
        telemetry,
        link.faults[faults_before:],
        session.scaling.tick_rate_hz,
    )
