"""The fault matrix (issue 10): line faults during a sweep, link loss mid-run, a frozen bench,
kill -9 of the link engine at random moments, and OBCs of other protocol versions, each end to
end with the ``bench`` and ``sim-obc`` commands (scenarios.py runs them)."""

from __future__ import annotations

import random

import numpy as np
import pytest
from faults.scenarios import (
    cable_pull_mid_run,
    frozen_bench,
    kill9_engine_at_random,
    sine_through_a_cable_pull,
    square_against_protocol_minor,
    sweep_under_line_faults,
)

import protocol as p
from bench.sessionfile.reader import read_session
from sim_obc.firmware import NEWER_TELEMETRY_FLAG

pytestmark = pytest.mark.e2e

WATCHDOG_MS = 100
KILL9_TRIALS = 10


def test_bit_errors_both_ways_during_a_sweep_are_all_caught_and_change_no_result(tmp_path):
    """BER 1e-4 each way: every corrupted frame is counted and none accepted; the frequency
    response stays within 0.2 dB and 2 deg of the fault-free run; points that lost data say
    so; commands whose frame or reply was lost are sent again."""
    figures = sweep_under_line_faults(tmp_path)
    assert figures.corrupted_to_pc > 50 and figures.corrupted_to_obc > 30, figures
    assert figures.corrupted_accepted == 0
    assert figures.bench_frames_lost == figures.corrupted_to_pc  # each one counted, exactly
    assert figures.obc_frames_lost == figures.corrupted_to_obc
    assert figures.max_delta_db <= 0.2 and figures.max_delta_deg <= 2.0, figures
    assert figures.points_saying_lost >= 1 and figures.frames_missing_in_runs > 0


def test_a_frozen_bench_is_disarmed_by_the_watchdog_and_the_test_stopped(tmp_path):
    trip = frozen_bench(tmp_path)
    assert trip.watchdog_ms <= WATCHDOG_MS
    assert trip.zero_current_ms <= WATCHDOG_MS + 2  # the next telemetry frame shows it
    assert not trip.test_passed and "watchdog" in trip.fault_in_results.lower()
    assert trip.exit_code == 1, trip.stderr
    assert "watchdog" in trip.stderr.lower()
    assert trip.state_after == p.ObcState.DISARMED  # the bench disarmed after the fault


@pytest.mark.parametrize("outage_s", [0.5, 3.0])
def test_a_cable_pull_mid_run_trips_the_watchdog_stops_the_test_and_reconnects(tmp_path, outage_s):
    """Plugged back in at once, or after longer than the 2 s the stream waits for telemetry
    (as on a loaded machine, where the emulator's reopen was seen to take that long): the run
    waits for the link and ends on what the OBC says once back, its FAULT, not on a timeout."""
    pull = cable_pull_mid_run(tmp_path, outage_s=outage_s)
    assert pull.watchdog_ms <= WATCHDOG_MS, pull
    assert pull.state_on_return == p.ObcState.FAULT and pull.current_on_return_a == 0.0, pull
    # stopped by the FAULT state or by the NAK of the next setpoint, whichever came first
    assert not pull.test_passed and "FAULT" in pull.stopped_by, pull.stopped_by
    assert pull.exit_code == 1, pull.stderr
    assert "lost" in pull.stderr and "back" in pull.stderr
    assert pull.reconnect_s <= 2.0, pull
    # the OBC time it lasted
    assert pull.outage_s >= outage_s - 0.1 and pull.gap_marked_s >= outage_s - 0.1, pull
    assert pull.info_agrees


def test_a_cable_pull_the_obc_rides_out_armed_ends_the_test_with_the_fin_brought_to_rest(
    tmp_path,
):
    """No watchdog (0): the OBC stays armed through the outage, holding the last reference it
    applied. The setpoints it missed are not replayed; the bench ramps the fin from that
    reference back to rest at the return rate, then DISARMs; the run ends as a link error."""
    out = tmp_path / "run"
    _obc, done = sine_through_a_cable_pull(
        tmp_path / "obc", out, pull_at_s=2.3, outage_s=0.5, obc_args=("--watchdog-ms", "0"),
        sine=("8", "0.5", "4"),
    )  # fmt: skip
    assert done.returncode == 3, done.stderr
    assert "stayed armed" in done.stderr and "brought back to rest" in done.stderr, done.stderr
    session = read_session(out / "session.mcap")
    events = session.events()
    (end,) = [e for e in events if e.kind == "test_end"]
    assert end.fields["status"] == "link_lost", end.fields
    assert end.fields["rest"]["settled"] is True and abs(end.fields["rest"]["fin_deg"]) < 0.5
    (back,) = [e for e in events if e.kind == "link_back"]
    telemetry = session.telemetry()
    assert telemetry.host_time_ns is not None
    after = telemetry.host_time_ns > back.host_time_ns
    armed = after & (telemetry.state == p.ObcState.ARMED)
    ref = telemetry.ref_deg[armed]
    held = ref[0]
    assert abs(held) > 2.0, held  # the sine was well away from rest when the cable went
    # from where the OBC held it down to rest, never faster than the 20 deg/s ramp allows
    assert np.abs(np.diff(ref)).max() <= 20.0 / 500 + 0.002, np.abs(np.diff(ref)).max()
    assert ref[-1] == 0.0 and telemetry.state[-1] == p.ObcState.DISARMED


def test_kill_9_of_the_link_engine_at_random_moments_loses_at_most_a_second(tmp_path):
    rng = random.Random(20261215)
    trials = [kill9_engine_at_random(tmp_path, rng) for _ in range(KILL9_TRIALS)]
    assert all(trial.recovered for trial in trials), trials
    assert max(trial.lost_s for trial in trials) <= 1.0, trials
    assert max(trial.killed_after_s for trial in trials) > 2.0  # some while the test streamed


@pytest.mark.parametrize(("minor", "profile"), [(0, "standard"), (9, "standard"), (9, "full-rate")])
def test_an_obc_of_another_minor_version_runs_a_test(tmp_path, minor, profile):
    """1.0 (48-byte LINK_COUNTERS, STATUS only on a change) and a newer 1.9 (fields appended to
    every payload, a message type, a telemetry flag and a STATUS reason this bench does not
    know): the test passes, the unknown is counted, nothing is lost or malformed."""
    seen = square_against_protocol_minor(tmp_path, minor, profile)
    assert seen.exit_code == 0, seen.stderr
    assert seen.protocol == f"1.{minor}"
    assert seen.frames_lost == 0 and seen.malformed == 0
    assert seen.unknown_types == seen.unknown_frames_sent
    if minor > p.PROTOCOL_MINOR:
        assert seen.unknown_types >= 1
        if profile == "standard":  # TELEMETRY_FULL has no flags
            assert seen.telemetry_flags_seen & NEWER_TELEMETRY_FLAG
