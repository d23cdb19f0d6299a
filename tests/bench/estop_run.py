"""The e-stop check the end-to-end tests of every transport share (serial/TCP, CAN)."""

from __future__ import annotations

import threading
import time

import protocol as p
from bench.errors import EStopError
from bench.runner import BenchSession, run_waveform
from bench.setpoints import Sine


def estop_during_a_sine_is_acknowledged_and_latched(session: BenchSession) -> None:
    """A 0.5 Hz sine streams; E-STOP once the OBC is armed: acknowledged within 100 ms, the
    test stopped with EStopError, the OBC latched until Reset, then DISARMED."""
    link = session.link
    config = link.config_report.config()
    outcome: list[BaseException] = []

    def stream() -> None:
        try:
            run_waveform(session, "sine", Sine(5.0, 0.5, cycles=20), config)
        except BaseException as error:
            outcome.append(error)

    runner = threading.Thread(target=stream)
    runner.start()
    deadline = time.monotonic() + 10
    while link.state != p.ObcState.ARMED and time.monotonic() < deadline:
        time.sleep(0.01)
    ack = link.estop(operator="test").result(2.0, "E-STOP")
    runner.join(10)
    assert ack.latency_ms < 100
    assert outcome and isinstance(outcome[0], EStopError)
    session.client.wait_for_status(lambda s: s.state == p.ObcState.ESTOP, 5)
    assert link.estop_latched
    link.reset()
    session.client.wait_for_status(lambda s: s.state == p.ObcState.DISARMED, 5)
