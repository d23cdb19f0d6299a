"""A test armed with the fin away from rest (after an E-STOP and its Reset the fin stays where
it was stopped, and ARM takes the reference from there) begins with the fin brought to rest at
the return rate, not with a step from there to the waveform's first setpoint."""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import protocol as p
from bench.errors import EStopError
from bench.runner import BenchSession, SessionOptions, run_waveform
from bench.sessionfile.reader import read_session
from bench.setpoints import Sine, Step
from bench.streaming import LEAD_IN_FROM_DEG, RETURN_RATE_DEG_S
from bench.telemetry import RAW_COLUMNS

pytestmark = pytest.mark.e2e

TICK, REF, POT, STATE = (RAW_COLUMNS.index(c) for c in ("tick", "ref_mdeg", "pot_raw", "state"))


@pytest.mark.parametrize("limit_deg", [None, 3.0], ids=["fin_limit", "lower_config_limit"])
def test_a_test_after_an_estop_and_reset_brings_the_fin_to_rest_first(tmp_path, limit_deg):
    """``limit_deg``: the second test's CONFIG fin limit, below where the fin was left: the OBC
    holds it at the limit as it arms, and the lead-in starts there (never beyond it)."""
    events: list[tuple[str, str]] = []
    options = SessionOptions(out_dir=tmp_path, speed=2.0)
    with BenchSession(options, on_event=lambda kind, text: events.append((kind, text))) as session:
        link = session.link
        config = link.config_report.config()
        pot_lsb = link.ident.pot_deg_per_lsb
        outcome: list[BaseException] = []

        def step_then_estop() -> None:
            try:
                run_waveform(session, "step", Step(amplitude_deg=6.0, hold_s=20.0), config)
            except BaseException as error:
                outcome.append(error)

        runner = threading.Thread(target=step_then_estop)
        runner.start()
        cursor, deadline = 0, time.monotonic() + 20
        while time.monotonic() < deadline:  # E-STOP once the fin is well away from rest
            cursor, rows = link.telemetry_since(cursor)
            if len(rows) and rows[-1, POT] * pot_lsb > 4.0:
                break
            time.sleep(0.01)
        link.estop(operator="test").result(2.0, "E-STOP")
        runner.join(20)
        assert outcome and isinstance(outcome[0], EStopError), outcome
        link.reset()
        session.client.wait_for_status(lambda s: s.state == p.ObcState.DISARMED, 5)
        time.sleep(0.2)
        cursor, rows = link.telemetry_since(cursor)
        held_deg = rows[-1, POT] * pot_lsb
        assert held_deg > LEAD_IN_FROM_DEG + 1.0, held_deg  # the fin stayed out: the case

        second = config
        if limit_deg is not None:
            second = config._replace(fin_limit_mdeg=round(limit_deg * 1000))
        run = run_waveform(session, "sine", Sine(2.0, 1.0, cycles=2), second)
        _cursor, rows = link.telemetry_since(cursor)
    armed = rows[(rows[:, STATE] == p.ObcState.ARMED) & (rows[:, TICK] < run.streamed.start_tick)]
    ref_deg = armed[:, REF] / 1000.0
    assert len(ref_deg) > 50, len(ref_deg)
    # from where the fin was held, never a step: the ramp begins at the potentiometer's angle,
    # ARM's reference is the encoder side's (the backlash, 0.2 deg, and noise between them),
    # then at most the return rate between samples (2 ms), plus a millidegree of rounding
    start_deg = held_deg if limit_deg is None else limit_deg
    assert abs(ref_deg[0] - start_deg) < 0.5, (ref_deg[0], held_deg)
    assert np.all(np.abs(ref_deg) <= (limit_deg or 10.0) + 1e-9), ref_deg.max()
    steps_deg = np.abs(np.diff(ref_deg))
    first_move = int(np.flatnonzero(steps_deg)[0])
    assert steps_deg[first_move] < 0.3, steps_deg[first_move]
    dt_s = np.diff(armed[:, TICK]) / link.ident.tick_rate_hz
    later = slice(first_move + 1, None)
    assert np.all(steps_deg[later] <= RETURN_RATE_DEG_S * dt_s[later] + 0.002), steps_deg.max()
    assert abs(ref_deg[-1]) < 1e-9  # at rest when the sine begins
    assert any(kind == "lead_in" and "brought to rest" in text for kind, text in events), events
    assert run.streamed.late_setpoints == 0
    recorded = [e for e in read_session(tmp_path / "session.mcap").events() if e.kind == "lead_in"]
    assert len(recorded) == 1 and recorded[0].fields.get("test") == "sine", recorded


class SlowSine(Sine):
    """A sine slow to sample (a second a call), as a chirp's first sampling was (the
    scipy.signal import): the setpoints must still all go out ahead of the OBC's clock."""

    def _sample(self, t):  # type: ignore[no-untyped-def]
        if np.size(t) > 10:  # not the one-sample probes (the final value)
            time.sleep(1.0)
        return super()._sample(t)


def test_a_waveform_slow_to_sample_is_sampled_before_its_start_is_chosen(tmp_path, monkeypatch):
    # the link engine (its own process) unpickles the waveform: it imports this module
    paths = [str(Path(__file__).parent), *filter(None, [os.environ.get("PYTHONPATH")])]
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(paths))
    with BenchSession(SessionOptions(out_dir=tmp_path)) as session:
        config = session.link.config_report.config()
        run = run_waveform(session, "sine", SlowSine(2.0, 2.0, cycles=2), config)
    assert run.streamed.late_setpoints == 0
