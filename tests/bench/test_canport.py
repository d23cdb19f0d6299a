"""The CAN transport of the link (bench.canport) on python-can's in-process virtual bus, and the
``--can`` spec."""

from __future__ import annotations

import time

import can
import pytest
import serial

import protocol as p
from bench.canport import CAN_ERR_BUSOFF, CanPort, CanSpec, CanSpecError, parse_can_spec
from bench.link import Link, open_port
from protocol import can as pcan


@pytest.mark.parametrize(
    ("text", "spec"),
    [
        ("socketcan:can0", CanSpec("socketcan", "can0", None)),
        ("slcan:/dev/ttyACM0@1000000", CanSpec("slcan", "/dev/ttyACM0", 1_000_000)),
        ("slcan:/dev/ttyACM0@115200@500k", CanSpec("slcan", "/dev/ttyACM0@115200", 500_000)),
        ("PCAN:PCAN_USBBUS1@1M", CanSpec("pcan", "PCAN_USBBUS1", 1_000_000)),
        ("virtual:bench", CanSpec("virtual", "bench", None)),
    ],
)
def test_can_specs(text, spec):
    assert parse_can_spec(text) == spec
    assert parse_can_spec(str(spec)) == spec


@pytest.mark.parametrize(
    ("text", "problem"),
    [
        ("can0", "expected INTERFACE:CHANNEL"),
        ("socketcn:can0", "unknown python-can interface 'socketcn'"),
        ("socketcan:", "no channel"),
        ("socketcan:@500000", "no channel"),
        ("slcan:/dev/ttyACM0@fast", "the bit rate 'fast'"),
        ("socketcan:can0@2000000", "outside classic CAN"),
    ],
)
def test_bad_can_specs_name_what_is_wrong(text, problem):
    with pytest.raises(CanSpecError, match=problem):
        parse_can_spec(text)


def test_the_budget_is_the_bus_bit_rate_before_anything_opens():
    with pytest.raises(pcan.CanBusLoadError, match="500000 bit/s"):
        Link("can:virtual:none@500000", profile=p.TelemetryProfile.FULL_RATE)
    Link("can:virtual:none@1000000", profile=p.TelemetryProfile.FULL_RATE)
    Link("can:virtual:none", profile=p.TelemetryProfile.FULL_RATE)  # assumed 1 Mbit/s


@pytest.fixture
def bus_pair():
    channel = f"test-{time.monotonic_ns()}"
    port = open_port(f"can:virtual:{channel}", 0)
    obc = can.Bus(interface="virtual", channel=channel)
    yield port, obc
    port.close()
    obc.shutdown()


def _read_all(port: CanPort, want: int, timeout_s: float = 2.0) -> bytes:
    data = b""
    deadline = time.monotonic() + timeout_s
    while len(data) < want and time.monotonic() < deadline:
        data += port.read(4096)
    return data


def test_messages_cross_both_ways_as_serial_frames(bus_pair):
    port, obc = bus_pair
    assert isinstance(port, CanPort)
    hello = p.FrameEncoder(41).encode(p.Hello())
    port.write(hello)
    sent = obc.recv(1.0)
    assert (sent.arbitration_id, bytes(sent.data)) == (0x210, b"\x29\x00" + p.Hello().payload())
    ident = p.Ident(1, 1, 1, 1, b"SIM-OBC\0", 0, 1, 0, 0, 2000, 500, 1024, 6500, 395.0,
                    0.0146484375, 0.001220703125, 10000, 2500, 0x3F)  # fmt: skip
    serial_frame = p.FrameEncoder(7).encode(ident)
    for frame in pcan.serial_frame_to_can(serial_frame):
        obc.send(can.Message(arbitration_id=frame.arbitration_id, data=frame.data,
                             is_extended_id=False))  # fmt: skip
    assert _read_all(port, len(serial_frame)) == serial_frame
    trace = port.take_frames()
    assert [received for received, _m in trace] == [False] + [True] * 6
    assert port.health()["can_transfers_accepted"] == 1
    assert port.health()["can_frames_tx"] == 1


def test_error_frames_bus_off_and_foreign_frames_are_counted(bus_pair):
    port, obc = bus_pair
    obc.send(can.Message(is_error_frame=True, arbitration_id=0x004))
    obc.send(can.Message(is_error_frame=True, arbitration_id=CAN_ERR_BUSOFF))
    obc.send(can.Message(arbitration_id=0x18FF0001, is_extended_id=True, data=b"\x01"))
    obc.send(can.Message(arbitration_id=0x050, is_extended_id=False, data=bytes(8)))  # a PC's
    first = pcan.encode_transfer(p.MsgType.TELEMETRY, 1, bytes(20))[0]
    obc.send(can.Message(arbitration_id=first.arbitration_id, data=first.data,
                         is_extended_id=False))  # fmt: skip
    deadline = time.monotonic() + 1.0
    while port.health()["can_frames_rx"] < 1 and time.monotonic() < deadline:
        port.read(4096)
    port.read(4096)
    health = port.health()
    assert (health["can_error_frames"], health["can_bus_off"]) == (2, 1)
    assert health["can_foreign_frames"] == 2
    time.sleep(pcan.TRANSFER_TIMEOUT_S + 0.05)
    port.read(4096)  # nothing more comes: the incomplete transfer times out
    assert port.health()["can_transfer_timeouts"] == 1
    assert len(port.take_frames()) == 5


def test_a_bus_that_goes_away_is_a_lost_port(bus_pair):
    port, _obc = bus_pair
    port.bus.shutdown()
    with pytest.raises(serial.SerialException):
        for _ in range(3):
            port.read(10)
            port.write(p.encode_frame(p.MsgType.HEARTBEAT, 0, bytes(8)))


def test_bench_ports_lists_the_can_interfaces_python_can_detects(monkeypatch, capsys):
    from bench import cli

    detected = [{"interface": "socketcan", "channel": "can0"},
                {"interface": "pcan", "channel": "PCAN_USBBUS1", "supports_fd": True}]  # fmt: skip
    monkeypatch.setattr(can, "detect_available_configs", lambda *a, **k: detected)
    monkeypatch.setattr(cli.out, "width", 200)
    assert cli.main(["ports"]) == 0
    text = capsys.readouterr().out
    assert "socketcan:can0" in text and "pcan:PCAN_USBBUS1" in text and "supports_fd=True" in text


def test_reset_input_buffer_drops_what_the_interface_holds(bus_pair):
    port, obc = bus_pair
    (ack,) = pcan.encode_transfer(p.MsgType.ACK, 3, p.Ack(p.MsgType.ARM, 0, 1).payload())
    obc.send(can.Message(arbitration_id=ack.arbitration_id, data=ack.data, is_extended_id=False))
    port.reset_input_buffer()
    assert port.read(4096) == b""
    obc.send(can.Message(arbitration_id=ack.arbitration_id, data=ack.data, is_extended_id=False))
    assert _read_all(port, 13) == p.encode_frame(p.MsgType.ACK, 3, ack.data[2:])


def test_the_readahead_port_serves_small_reads_from_one_bulk_read():
    import os
    import tty

    from bench.canport import SLCAN_READAHEAD, _register_serial_handlers
    from bench.serialurl.protocol_readahead import Serial as ReadaheadSerial

    master, slave = os.openpty()
    tty.setraw(slave)
    try:
        _register_serial_handlers()
        port = serial.serial_for_url(SLCAN_READAHEAD + os.ttyname(slave), timeout=0.05)
        assert isinstance(port, ReadaheadSerial)
        os.write(master, b"t0502ABCD\rz\r")
        time.sleep(0.05)
        assert port.in_waiting == 12
        assert port.read(1) == b"t"
        assert port.in_waiting == 11  # the rest is in the buffer now
        assert b"".join(port.read(1) for _ in range(11)) == b"0502ABCD\rz\r"
        assert port.read(1) == b""  # nothing more: the port's timeout
        port.close()
    finally:
        os.close(master)
        os.close(slave)
