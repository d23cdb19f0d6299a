"""The serial link's end-to-end tests over CAN: the OBC served by ``sim-obc --can-slcan-pty``
behind an emulated slcan adapter, the bench on python-can's slcan interface (``--can
slcan:PTY@1000000``), as with a USB-CAN adapter: the handshake, a recorded square-wave run
exported (CSV, ASC, BLF), an e-stop, a reconnect after the adapter is unplugged, a short
lockstep sweep."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
import time

import can
import cantools
import pytest
from estop_run import estop_during_a_sine_is_acknowledged_and_latched

import protocol as p
from bench.runner import BenchSession, SessionOptions
from bench.sessionfile.reader import read_session
from protocol import can as pcan

pytestmark = pytest.mark.e2e

BENCH = [sys.executable, "-m", "bench.cli"]
DBC = pcan.__file__.replace("can.py", "afc.dbc")


def bench(*args: str, timeout: float = 180) -> subprocess.CompletedProcess:
    return subprocess.run([*BENCH, *args], capture_output=True, text=True, timeout=timeout)


def can_spec(obc) -> str:
    return f"slcan:{obc.port}@1000000"


def test_handshake_over_slcan(sim_obc, tmp_path):
    obc = sim_obc("--can-slcan-pty", "--seed", "2")
    spec = can_spec(obc)
    with BenchSession(SessionOptions(port=f"can:{spec}", out_dir=tmp_path)) as session:
        link = session.link
        assert link.ident.firmware_name == "SIM-OBC"
        assert link.ident.proto_major == p.PROTOCOL_MAJOR
        assert link.config_report.config_hash == link.config_report.config().config_hash()
        status = session.client.wait_for_status(
            lambda s: bool(s.health) and "can_frames_rx" in s.health, 5
        )
        health = status.health
        assert health["can_transfers_accepted"] > 0 and health["can_segment_errors"] == 0
    recorded = read_session(tmp_path / "session.mcap")
    assert recorded.metadata["session"]["port"] == f"can:{spec}"
    assert recorded.metadata["session"]["can_bitrate"] == "1000000"
    frames = recorded.can_frames
    ids = set(frames.arbitration_id[(frames.flags & 1) == 0].tolist())
    # what the bench sent while it recorded, on the bus: heartbeats (2 segments), GET_CONFIG
    assert {0x0C0, 0x0D1, pcan.single_frame_id(p.MsgType.GET_CONFIG)} <= ids


def test_square_recorded_over_can_exported_as_csv_asc_and_blf(sim_obc, tmp_path):
    obc = sim_obc("--can-slcan-pty", "--lockstep", "--seed", "3")
    out = tmp_path / "square"
    done = bench(
        "square", "--amplitude-deg", "10", "--freq-hz", "1", "--cycles", "2",
        "--controller", "mpid", "--can", can_spec(obc), "--out", str(out),
    )  # fmt: skip
    assert done.returncode == 0, done.stdout + done.stderr
    (test,) = json.loads((out / "results.json").read_text())["tests"]
    run = test["run"]
    assert run["late_setpoints"] == 0 and run["telemetry_frames_missing"] == 0
    assert run["reference_echo_mismatches"] == 0 and run["setpoints_sent"] == 1000
    assert test["passed"] is True and test["fin"]["rising"]["n_edges"] >= 1

    session = read_session(out / "session.mcap")
    frames = session.can_frames
    assert len(frames) > 3 * len(list(session.telemetry_frames()))
    # the link's byte streams are the serial frames of the messages on the bus
    rx = p.StreamDecoder()
    received = [m for m in rx.feed(session.raw_bytes("rx")) if isinstance(m, p.Telemetry)]
    assert received == [frame for frame, _host, _seq in session.telemetry_frames()]
    assert rx.counters.seq_gaps == 0 and rx.counters.crc_failures == 0

    csv_dir = tmp_path / "csv"
    assert bench("export", str(out / "session.mcap"), "--format", "csv",
                 "--out", str(csv_dir)).returncode == 0  # fmt: skip
    with (csv_dir / "bench_setpoints.csv").open() as handle:
        setpoints = [(int(r["apply_tick"]), int(r["ref_mdeg"])) for r in csv.DictReader(handle)]
    with (csv_dir / "link_can.csv").open() as handle:
        assert sum(1 for _row in csv.DictReader(handle)) == len(frames)

    db = cantools.database.load_file(DBC)
    setpoint_id = pcan.single_frame_id(p.MsgType.SETPOINT)
    for fmt, reader in (("asc", can.ASCReader), ("blf", can.BLFReader)):
        trace = tmp_path / f"square.{fmt}"
        done = bench("export", str(out / "session.mcap"), "--format", fmt, "--out", str(trace))
        assert done.returncode == 0, done.stdout + done.stderr
        messages = list(reader(trace))
        assert [m.arbitration_id for m in messages] == frames.arbitration_id.tolist()
        assert [bytes(m.data) for m in messages] == [
            frames.frame_data(i) for i in range(len(frames))
        ]
        # the setpoints on the bus, decoded with the DBC, are those the session recorded
        on_bus = [
            db.decode_message(m.arbitration_id, m.data)
            for m in messages
            if m.arbitration_id == setpoint_id and not m.is_rx
        ]
        assert [(s["apply_tick"], s["ref_mdeg"]) for s in on_bus] == setpoints


def test_a_real_time_square_wave_over_can_has_no_late_setpoint(sim_obc, tmp_path):
    obc = sim_obc("--can-slcan-pty")
    out = tmp_path / "square"
    done = bench(
        "square", "--amplitude-deg", "10", "--freq-hz", "1", "--cycles", "2",
        "--can", can_spec(obc), "--out", str(out),
    )  # fmt: skip
    assert done.returncode == 0, done.stdout + done.stderr
    (test,) = json.loads((out / "results.json").read_text())["tests"]
    run = test["run"]
    assert run["late_setpoints"] == 0 and run["telemetry_frames_missing"] == 0
    assert run["reference_echo_mismatches"] == 0 and test["passed"] is True


def test_an_estop_over_can_is_acknowledged_and_latched(sim_obc, tmp_path):
    obc = sim_obc("--can-slcan-pty")
    with BenchSession(SessionOptions(port=f"can:{can_spec(obc)}", out_dir=tmp_path)) as session:
        estop_during_a_sine_is_acknowledged_and_latched(session)
    frames = read_session(tmp_path / "session.mcap").can_frames
    estop_id = pcan.single_frame_id(p.MsgType.ESTOP)
    assert estop_id in frames.arbitration_id[(frames.flags & 1) == 0].tolist()


def test_the_link_reconnects_when_the_adapter_is_unplugged(sim_obc, tmp_path):
    link_path = tmp_path / "obc-can"
    first = sim_obc("--can-slcan-pty", link=link_path)
    out = tmp_path / "rec"
    recording = subprocess.Popen(
        [*BENCH, "record", "--duration-s", "5", "--can", can_spec(first), "--out", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    deadline = time.monotonic() + 60
    session_path = out / "session.mcap"
    while not (session_path.exists() and session_path.stat().st_size > 20_000):
        assert time.monotonic() < deadline and recording.poll() is None, "no recording"
        time.sleep(0.05)
    time.sleep(1.0)
    first.stop()  # the adapter unplugged: its device is gone ...
    time.sleep(0.5)
    second = sim_obc("--can-slcan-pty", link=link_path)  # ... and back, with an OBC behind it
    _stdout, stderr = recording.communicate(timeout=90)
    assert recording.returncode == 0, stderr
    assert "lost" in stderr and "back" in stderr and "the OBC restarted" in stderr
    session = read_session(session_path)
    kinds = [event.kind for event in session.events()]
    assert "link_lost" in kinds and "link_back" in kinds and "obc_restart" in kinds
    assert session.gaps() and not session.truncated
    health = [m.data for m in session.messages("/link/health")]
    assert health[-1]["disconnects"] >= 1
    # the CAN layer's counters carry on across the new port
    assert health[-1]["can_transfers_accepted"] > health[0]["can_transfers_accepted"] > 0
    assert second.process.poll() is None


def test_a_short_lockstep_sweep_over_can_gives_what_the_serial_link_gives(sim_obc, tmp_path):
    """The same lockstep sweep over CAN and over the serial framing measures the same response,
    within the measurement's own uncertainty (the bench's heartbeats and grants between the
    points go by host time, so the two command streams are not frame for frame the same)."""
    results = {}
    for name, serving, where in (
        ("can", "--can-slcan-pty", "--can"),
        ("serial", "--pty", "--port"),
    ):
        obc = sim_obc(serving, "--lockstep", "--seed", "5")
        out = tmp_path / name
        done = bench(
            "sweep", "--freqs", "1.0,2.5", "--amplitude-deg", "10", "--cycles", "2",
            "--settle-cycles", "1", where, can_spec(obc) if name == "can" else obc.port,
            "--out", str(out), timeout=300,
        )  # fmt: skip
        assert done.returncode == 0, done.stdout + done.stderr
        with (out / "frequency_response.csv").open() as handle:
            results[name] = list(csv.DictReader(handle))
        obc.stop()
    assert [r["freq_hz"] for r in results["can"]] == ["1", "2.5"]
    for can_row, serial_row in zip(results["can"], results["serial"], strict=True):
        assert can_row["freq_hz"] == serial_row["freq_hz"]
        for name in ("mag_db", "phase_deg"):
            allowed = 3 * max(float(can_row[f"{name}_uncertainty"]), 1e-3)
            assert abs(float(can_row[name]) - float(serial_row[name])) <= allowed, name
