"""The sweep's per-point callback (the terminal UI's Bode view fills in with it), end to end on
a lockstep emulator: one call per frequency and controller, in order, as each is analysed."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from bench.analysis import SineResponse
from bench.campaign import Campaign, parse_test, run_campaign
from bench.runner import BenchSession, SessionOptions

pytestmark = pytest.mark.e2e


def test_run_campaign_calls_on_point_for_each_frequency_of_each_controller(tmp_path):
    spec = parse_test(
        {
            "name": "sweep",
            "kind": "sweep",
            "freqs": "0.5,1.0",
            "amplitude_deg": 5.0,
            "cycles": 1,
            "settle_cycles": 0,
            "controllers": ["pid", "mpid"],
        }
    )
    campaign = Campaign("points", "", Path("<test>"), (spec,))
    points: list[tuple[str, float, dict[str, Any]]] = []
    entries_seen: list[int] = []
    options = SessionOptions(lockstep=True, seed=3, out_dir=tmp_path)
    with BenchSession(options) as session:

        def on_point(controller: str, freq_hz: float, responses: dict[str, Any]) -> None:
            assert not entries_seen  # each point arrives before the sweep's entry
            points.append((controller, freq_hz, responses))

        (entry,) = run_campaign(
            session,
            campaign,
            on_point=on_point,
            on_entry=lambda entries: entries_seen.append(len(entries)),
        )
        # the engine's status counts what the recorder has written (the UI shows it live)
        assert session.client.wait_for_status(lambda s: s.recording_messages > 100, 5.0)
    assert [(c, f) for c, f, _r in points] == [
        ("pid", 0.5),
        ("pid", 1.0),
        ("mpid", 0.5),
        ("mpid", 1.0),
    ]
    for _controller, freq_hz, responses in points:
        assert set(responses) == {"fin", "motor_side"}
        assert isinstance(responses["fin"], SineResponse)
        assert responses["fin"].freq_hz == pytest.approx(freq_hz)
    # the points are the ones the sweep's summary is made of
    assert entry.controllers is not None
    summary = entry.controllers["mpid"].fin
    assert [pt.mag_db for pt in summary.points] == pytest.approx(
        [r["fin"].mag_db for c, _f, r in points if c == "mpid"]
    )
