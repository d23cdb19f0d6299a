"""The replay's spans: a recorded test is analysed over its waveform, as it was live, not with
the lead-in and the return to rest its events also hold."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from bench.tui.replay import _waveform_span, analyse_span, load_replay

pytestmark = pytest.mark.e2e


def test_a_replayed_step_gives_the_metrics_it_had_live(tmp_path):
    out = tmp_path / "step"
    done = subprocess.run(
        [
            *(sys.executable, "-m", "bench.cli", "step", "--amplitude-deg", "5", "--hold-s", "1"),
            *("--lockstep", "--seed", "1", "--out", str(out)),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    (live,) = json.loads((out / "results.json").read_text())["tests"]
    data = load_replay(out / "session.mcap")
    (run,) = data.runs
    rate_hz = 2000
    assert run.t_start_s == pytest.approx(live["run"]["start_tick"] / rate_hz)
    assert run.t_end_s == pytest.approx(live["run"]["end_tick"] / rate_hz)
    replayed = analyse_span(data, run.t_start_s, run.t_end_s, run.analysis)
    # before, the span ran to the end of the return to rest, whose edge the step analysis took
    assert replayed.fin.t_edge_s == pytest.approx(run.t_start_s + 0.2, abs=0.003)
    assert replayed.fin.step_deg == pytest.approx(live["fin"]["step_deg"])
    assert replayed.fin.rise_time_s == pytest.approx(live["fin"]["rise_time_s"])
    # a session written before test_end carried the waveform's ticks: the events' span
    assert _waveform_span(data.telemetry, 0.0, 9.0, None) == (0.0, 9.0)
