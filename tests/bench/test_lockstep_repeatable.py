"""``--lockstep`` is deterministic across a whole session, not only in its first test: the same
campaign with the same seed gives the same measurements every time. The end of every test (the
fin held at rest until it settles, then DISARM) sets the OBC tick where the next test starts; it
once depended on how much telemetry the host had read when it looked, so from the second test on
every measurement differed from run to run in the 4th digit."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

pytestmark = pytest.mark.e2e

BENCH = [sys.executable, "-m", "bench.cli"]
# two tests (one [[test]], two controllers), 2 s of OBC time each: a couple of seconds a run
CAMPAIGN = """\
name = "two"
[[test]]
name = "sq"
kind = "square"
controllers = ["pid", "mpid"]
amplitude_deg = 10
freq_hz = 1
cycles = 2
"""


def run_campaign(campaign: Path, out: Path) -> dict[str, Any]:
    done = subprocess.run(
        [*BENCH, "run", str(campaign), "--lockstep", "--seed", "7", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    results = json.loads((out / "results.json").read_text())
    del results["session"]  # the path of the session file: the --out directory
    return results


def test_the_same_lockstep_campaign_gives_the_same_measurements(tmp_path):
    campaign = tmp_path / "two.toml"
    campaign.write_text(CAMPAIGN)
    first = run_campaign(campaign, tmp_path / "first")
    second = run_campaign(campaign, tmp_path / "second")
    assert len(first["tests"]) == 2
    for one, other in zip(first["tests"], second["tests"], strict=True):
        name = one["run"]["test"]
        # where each test ended (the rest hold, the DISARM) and so where the next one began
        assert one["run"]["return_to_rest"] == other["run"]["return_to_rest"], name
        assert (one["run"]["start_tick"], one["run"]["end_tick"]) == (
            other["run"]["start_tick"],
            other["run"]["end_tick"],
        ), name
        assert one["fin"] == other["fin"], name  # the measurements, bit for bit
    assert first == second  # and everything else in the results
