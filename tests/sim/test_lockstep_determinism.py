"""SPEC section 6's promise for a lockstep emulator: a given command stream gives the same
telemetry whatever the host's timing. The same commands and setpoints are sent to a real
``sim-obc --pty --lockstep`` several times with a different pacing each time (the setpoint
lead, random pauses of the host, extra heartbeats that grant nothing), and the telemetry is
compared frame for frame."""

from __future__ import annotations

import math
import random
import time

import pytest

import protocol as p

pytestmark = pytest.mark.e2e

SEED = "11"
TICKS_PER_SAMPLE = 4


def command_stream(start_tick: int) -> list[p.Setpoint]:
    """A 0.5 s square step then a 0.5 s, 2 Hz sine, 500 Hz setpoints from ``start_tick``."""
    setpoints = []
    for k in range(500):
        t_s = k / 500
        ref = 5000 if t_s < 0.5 else round(5000 * math.cos(2 * math.pi * 2.0 * (t_s - 0.5)))
        setpoints.append(p.Setpoint(start_tick + TICKS_PER_SAMPLE * k, ref))
    return setpoints


def run_once(sim_obc, obc_client, pacing: random.Random, lead_ticks: int) -> list[p.Telemetry]:
    obc = sim_obc("--lockstep", "--seed", SEED)
    client = obc_client(obc.port)
    client.hello()
    client.command(p.Config(controller=p.ControllerKind.MPID))
    # let the OBC run a fixed stretch before arming (a heartbeat grant), then arm
    client.send(p.Heartbeat(0, 400))
    client.wait_for(lambda m: isinstance(m, p.Telemetry) and m.tick >= 396, heartbeat=False)
    assert isinstance(client.command(p.Arm()), p.Ack)
    setpoints = command_stream(start_tick=480)  # within the watchdog of the ARM at tick 400
    sent = 0
    deadline = time.monotonic() + 30
    while sent < len(setpoints):
        assert time.monotonic() < deadline, f"stuck after {sent} setpoints"
        horizon = max(client.last_tick + lead_ticks, setpoints[0].apply_tick)
        while sent < len(setpoints) and setpoints[sent].apply_tick <= horizon + 4:
            client.send(setpoints[sent])
            sent += 1
            if pacing.random() < 0.05:
                time.sleep(pacing.uniform(0, 0.004))  # the host stalls mid-batch
        if pacing.random() < 0.2:
            client.send(p.Heartbeat(pacing.getrandbits(32), 0))  # grants nothing
        client.poll(pacing.uniform(0, 0.002))
    end_tick = setpoints[-1].apply_tick + TICKS_PER_SAMPLE
    client.send(p.Heartbeat(0, end_tick + 1))
    client.wait_for(
        lambda m: isinstance(m, p.Telemetry) and m.tick >= end_tick, timeout_s=20, heartbeat=False
    )
    client.command(p.Disarm())
    frames = [m for m in client.received if isinstance(m, p.Telemetry) and m.tick <= end_tick]
    client.close()
    obc.stop()
    return frames


def test_lockstep_telemetry_is_the_same_whatever_the_host_pacing(sim_obc, obc_client):
    reference = run_once(sim_obc, obc_client, random.Random(0), lead_ticks=40)
    assert len(reference) > 600
    assert {m.tick for m in reference} >= set(range(480, 2480, TICKS_PER_SAMPLE))
    assert all(m.state == p.ObcState.ARMED for m in reference if m.tick >= 480)
    reference_bytes = b"".join(m.payload() for m in reference)  # the wire payloads
    for trial, lead_ticks in enumerate((150, 80, 190, 40, 120, 60, 170)):
        other = run_once(sim_obc, obc_client, random.Random(trial + 1), lead_ticks)
        assert len(other) == len(reference), (trial, lead_ticks)
        different = [(a, b) for a, b in zip(reference, other, strict=True) if a != b]
        assert not different, (lead_ticks, different[:3])
        assert b"".join(m.payload() for m in other) == reference_bytes  # byte for byte
