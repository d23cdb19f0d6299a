"""The emulated OBC's firmware behaviour over a real pty, with a bare client on protocol/."""

from __future__ import annotations

import itertools
import math
import signal
import time

import pytest

import protocol as p

pytestmark = pytest.mark.e2e


def test_handshake_ident_and_config_report(sim_obc, obc_client):
    obc = sim_obc("--seed", "3")
    client = obc_client(obc.port)
    ident = client.hello()
    assert (ident.proto_major, ident.proto_minor) == (p.PROTOCOL_MAJOR, p.PROTOCOL_MINOR)
    assert ident.emulated == 1
    assert (ident.tick_rate_hz, ident.telemetry_rate_hz) == (2000, 500)
    assert ident.encoder_counts_per_rev == 1024
    assert ident.gear_ratio == pytest.approx(395.0)
    assert ident.max_current_ma == 6500
    client.send(p.GetConfig())
    report = client.wait_for(lambda m: isinstance(m, p.ConfigReport))
    assert report.config_hash == report.config().config_hash()
    assert report.kp_v_per_deg == 1.5


def test_version_mismatch_is_refused(sim_obc, obc_client):
    client = obc_client(sim_obc().port)
    seq = client.send(p.Hello(proto_major=2))
    nak = client.wait_for(lambda m: isinstance(m, p.Nak) and m.cmd_seq == seq)
    assert nak.code == p.NakCode.VERSION and nak.detail == 1


def test_config_validation_and_report(sim_obc, obc_client):
    client = obc_client(sim_obc().port)
    client.hello()
    bad = p.Config(output_limit_v=-1.0)
    nak = client.command(bad)
    assert isinstance(nak, p.Nak) and nak.code == p.NakCode.BAD_CONFIG
    assert nak.detail == p.Config._fields.index("output_limit_v")
    good = p.Config(controller=p.ControllerKind.MPID, kp_v_per_deg=1.2)
    assert isinstance(client.command(good), p.Ack)
    report = client.wait_for(lambda m: isinstance(m, p.ConfigReport))
    assert report.config_hash == good.config_hash()


def test_setpoint_applied_at_its_stamped_tick(sim_obc, obc_client):
    client = obc_client(sim_obc("--seed", "1").port)
    client.hello()
    assert isinstance(client.command(p.Arm()), p.Ack)
    client.poll(0.05)
    apply_tick = (client.last_tick // 4 + 20) * 4  # 40 ms ahead, on a telemetry tick
    client.send(p.Setpoint(apply_tick, 1234))
    client.wait_for(lambda m: isinstance(m, p.Telemetry) and m.tick >= apply_tick + 8)
    telemetry = {m.tick: m for m in client.received if isinstance(m, p.Telemetry)}
    assert telemetry[apply_tick].ref_mdeg == 1234
    assert telemetry[apply_tick - 4].ref_mdeg != 1234
    assert not telemetry[apply_tick].flags & p.TelemetryFlag.LATE_SETPOINT


def test_late_setpoint_applied_at_once_and_flagged(sim_obc, obc_client):
    client = obc_client(sim_obc().port)
    client.hello()
    client.command(p.Arm())
    client.poll(0.05)
    client.send(p.Setpoint(0, 500))  # long past
    late = client.wait_for(
        lambda m: isinstance(m, p.Telemetry) and m.flags & p.TelemetryFlag.LATE_SETPOINT
    )
    assert late.ref_mdeg == 500
    client.send(p.GetCounters())
    counters = client.wait_for(lambda m: isinstance(m, p.LinkCounters))
    assert counters.late_setpoints == 1


def test_out_of_range_setpoint_is_refused_never_clamped(sim_obc, obc_client):
    client = obc_client(sim_obc().port)
    client.hello()
    client.command(p.Arm())
    client.poll(0.05)
    tick = client.last_tick + 40
    seq = client.send(p.Setpoint(tick, 10_001))
    nak = client.wait_for(lambda m: isinstance(m, p.Nak) and m.cmd_seq == seq)
    assert nak.code == p.NakCode.OUT_OF_RANGE and nak.detail == 10_001
    client.wait_for(lambda m: isinstance(m, p.Telemetry) and m.tick > tick + 8)
    assert all(abs(m.ref_mdeg) <= 10_000 for m in client.received if isinstance(m, p.Telemetry))


def test_setpoint_while_disarmed_is_refused(sim_obc, obc_client):
    client = obc_client(sim_obc().port)
    client.hello()
    seq = client.send(p.Setpoint(10**6, 1000))
    nak = client.wait_for(lambda m: isinstance(m, p.Nak) and m.cmd_seq == seq)
    assert nak.code == p.NakCode.NOT_ARMED


def test_watchdog_trips_within_100_ms_plus_one_telemetry_period(sim_obc, obc_client):
    client = obc_client(sim_obc().port)
    client.hello()
    client.command(p.Arm())
    client.poll(0.05)
    client.send(p.Heartbeat())
    sent_at = time.monotonic()
    tick_before, tick_read_at = client.last_tick, client.last_tick_read_at
    fault = client.wait_for(lambda m: isinstance(m, p.Fault), timeout_s=1.0, heartbeat=False)
    received_at = time.monotonic()
    assert fault.code == p.FaultCode.WATCHDOG
    # the OBC's own measure: ms since the last valid frame when it tripped
    assert 100 <= fault.detail <= 102
    # on the OBC clock, measured from the last telemetry seen before the heartbeat (which the
    # OBC received a little later: the exact figure is the lockstep test's), allowing one
    # telemetry period and the time this process took between reading that telemetry and
    # sending (a busy host can deschedule it there for tens of ms)
    lag_ticks = math.ceil((sent_at - tick_read_at) * 2000)
    assert 200 <= fault.tick - tick_before <= 200 + 50 + lag_ticks, lag_ticks
    assert 0.09 <= received_at - sent_at <= 0.5
    telemetry_after = [
        m for m in client.poll(0.05) if isinstance(m, p.Telemetry) and m.tick > fault.tick
    ]
    assert telemetry_after and all(m.current_ma == 0 for m in telemetry_after)
    assert all(m.state == p.ObcState.FAULT for m in telemetry_after)


def test_watchdog_exact_in_lockstep(sim_obc, obc_client):
    client = obc_client(sim_obc("--lockstep").port)
    client.hello()
    client.command(p.Arm())
    # let OBC time run 1000 ticks with no further frames: trips 201 ticks after the last one
    client.send(p.Heartbeat(0, 1000))
    fault = client.wait_for(lambda m: isinstance(m, p.Fault), heartbeat=False)
    assert fault.code == p.FaultCode.WATCHDOG
    assert fault.tick == 201 and fault.detail == 100


def test_estop_latches_until_disarm_then_arm(sim_obc, obc_client):
    client = obc_client(sim_obc().port)
    client.hello()
    client.command(p.Arm())
    assert isinstance(client.command(p.EStop()), p.Ack)
    fault = client.wait_for(lambda m: isinstance(m, p.Fault))
    assert fault.code == p.FaultCode.ESTOP
    client.poll(0.02)
    nak = client.command(p.Arm())
    assert isinstance(nak, p.Nak) and nak.code == p.NakCode.LATCHED
    telemetry = [m for m in client.poll(0.05) if isinstance(m, p.Telemetry)]
    assert telemetry and all(m.state == p.ObcState.ESTOP and m.current_ma == 0 for m in telemetry)
    assert isinstance(client.command(p.Disarm()), p.Ack)
    assert isinstance(client.command(p.Arm()), p.Ack)
    armed = client.wait_for(lambda m: isinstance(m, p.Telemetry) and m.state == p.ObcState.ARMED)
    assert armed.flags & p.TelemetryFlag.DRIVER_ENABLED


def test_client_reconnect_keeps_the_obc_serving(sim_obc, obc_client):
    obc = sim_obc()
    first = obc_client(obc.port)
    first.hello()
    first.close()
    time.sleep(0.3)
    second = obc_client(obc.port)
    ident = second.hello()
    assert ident.tick_rate_hz == 2000
    assert obc.process.poll() is None


def test_link_symlink_and_clean_exit_on_sigterm(sim_obc, obc_client, tmp_path):
    link = tmp_path / "obc"
    obc = sim_obc(link=link)
    assert link.is_symlink() and str(link.resolve()) == obc.device
    obc_client(str(link)).hello()
    obc.process.send_signal(signal.SIGINT)
    assert obc.process.wait(5) == 0
    assert not link.exists()


def test_lockstep_same_seed_same_commands_identical_telemetry(sim_obc, obc_client):
    def run() -> list[tuple]:
        obc = sim_obc("--lockstep", "--seed", "11")
        client = obc_client(obc.port)
        client.hello()
        client.command(p.Arm())
        for k in range(100):
            client.send(p.Setpoint(40 + 4 * k, 5000 if k < 50 else -5000))
            if k % 10 == 0:
                client.poll(0.002)
        client.wait_for(lambda m: isinstance(m, p.Telemetry) and m.tick >= 436, heartbeat=False)
        rows = [tuple(m) for m in client.received if isinstance(m, p.Telemetry) and m.tick <= 436]
        client.close()
        obc.stop()
        return rows

    first, second = run(), run()
    assert len(first) == 110
    assert first == second
    assert any(row[3] != 0 for row in first)  # the fin moved (pot_raw)


def test_speed_runs_the_obc_clock_faster(sim_obc, obc_client):
    client = obc_client(sim_obc("--speed", "5").port)
    client.hello()
    client.poll(0.1)
    tick0, t0 = client.last_tick, time.monotonic()
    client.poll(1.0)
    rate = (client.last_tick - tick0) / (time.monotonic() - t0)
    assert 5 * 2000 * 0.8 < rate < 5 * 2000 * 1.2


def test_drop_rate_shows_as_sequence_gaps(sim_obc, obc_client):
    client = obc_client(sim_obc("--drop-rate", "0.05", "--seed", "2").port)
    client.hello()
    client.poll(1.0)
    c = client.decoder.counters
    assert c.frames_accepted > 400
    assert c.seq_gaps > 5 and c.frames_lost >= c.seq_gaps
    assert c.crc_failures == 0


def test_bit_errors_are_caught_by_the_checks(sim_obc, obc_client):
    client = obc_client(sim_obc("--bit-error-rate", "0.001", "--seed", "2").port)
    client.send(p.Hello())
    client.poll(1.0)
    c = client.decoder.counters
    assert c.frames_accepted > 300
    assert c.crc_failures + c.header_failures > 10
    assert c.bytes_discarded > 0
    # nothing corrupted got through: every telemetry frame is plausible
    for m in client.received:
        if isinstance(m, p.Telemetry):
            assert m.state in (0, 1, 2, 3) and m.tick % 4 == 0


def test_stall_goes_silent_once(sim_obc, obc_client):
    client = obc_client(sim_obc("--stall-ms", "300", "--stall-at-s", "0.5").port)
    client.hello()
    client.poll(1.5)
    ticks = [m.tick for m in client.received if isinstance(m, p.Telemetry)]
    steps = [b - a for a, b in itertools.pairwise(ticks)]
    assert max(steps) >= 600  # 300 ms of OBC time without a frame
    assert sum(1 for s in steps if s > 4) == 1  # once


def test_disconnect_after_reopens_the_pty_and_the_link_follows(sim_obc, obc_client, tmp_path):
    link = tmp_path / "obc"
    obc = sim_obc("--disconnect-after", "0.5", link=link)
    first_device = obc.device
    client = obc_client(str(link))
    client.hello()
    time.sleep(1.5)
    assert str(link.resolve()) != first_device  # a new device behind the same link
    second = obc_client(str(link))
    assert second.hello().tick_rate_hz == 2000
