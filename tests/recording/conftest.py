"""Fixtures for the session recorder tests: synthetic sessions written with the Recorder."""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))

from synthetic_bench import NS_PER_TICK, Frame, SyntheticSession, drive  # noqa: E402

import protocol as p  # noqa: E402
from bench.sessionfile.metadata import config_metadata  # noqa: E402
from bench.sessionfile.writer import Recorder  # noqa: E402

CONFIG = p.ConfigReport.of(p.Config(controller=p.ControllerKind.MPID, kp_v_per_deg=1.25))


@dataclass
class Written:
    """A session file and exactly what was written into it."""

    path: Path
    synthetic: SyntheticSession
    frames: list[Frame]
    calls: int


def write_session(
    path: Path, synthetic: SyntheticSession, *, extras: bool = True, **recorder_options
) -> Written:
    """Record ``synthetic`` (telemetry, setpoints, raw, counters, health) plus, with ``extras``,
    one of everything else: commands, replies, config, ident, status, fault, events, a gap."""
    frames = list(synthetic.frames())
    metadata = {
        "session": {"operator_note": "round trip", "emulated": True, "campaign": "test"},
        "config_start": config_metadata(CONFIG),
    }
    with Recorder(path, metadata, ident=synthetic.ident, **recorder_options) as rec:
        if extras:
            t0 = synthetic.tick0 * NS_PER_TICK
            host0 = synthetic.host0_ns
            rec.write_command("ARM", {}, 3, t0, host0)
            rec.write_reply(p.Ack(p.MsgType.ARM, 0, 3), t0 + 10, host0 + 10, seq=40)
            rec.write_reply(p.Nak(p.MsgType.SETPOINT, p.NakCode.BUSY, 4, 7), t0 + 20, host0 + 20)
            rec.write_reply(CONFIG, t0 + 30, host0 + 30)
            rec.write_reply(synthetic.ident, t0 + 40, host0 + 40)
            rec.write_status(
                p.Status(synthetic.tick0, p.ObcState.ARMED, 0, p.StatusReason.COMMAND),
                host0 + 50,
            )
            rec.write_event("note", "operator says hello", t0 + 60, host0 + 60, step=1)
        calls = drive(rec, synthetic, frames=frames)
        if extras:
            end_tick = synthetic.frame_tick(len(frames) - 1)
            rec.write_status(p.Fault(end_tick, p.FaultCode.WATCHDOG, 3, 0, 120), host0 + 70)
            rec.mark_gap(
                (end_tick - 400) * NS_PER_TICK, (end_tick - 200) * NS_PER_TICK, "link lost", 5
            )
            rec.set_end_metadata("config_end", config_metadata(CONFIG))
            rec.set_end_metadata("counters_end", {"frames": len(frames)})
    return Written(path, synthetic, frames, calls)


@pytest.fixture(scope="module")
def standard_session(tmp_path_factory: pytest.TempPathFactory) -> Written:
    path = tmp_path_factory.mktemp("standard") / "session.mcap"
    return write_session(path, SyntheticSession(4.0))


@pytest.fixture(scope="module")
def full_session(tmp_path_factory: pytest.TempPathFactory) -> Written:
    path = tmp_path_factory.mktemp("full") / "session.mcap"
    return write_session(path, SyntheticSession(2.0, profile="full"), extras=False)
