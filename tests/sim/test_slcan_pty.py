"""``sim-obc --can-slcan-pty``: the OBC behind an emulated slcan adapter, reached from this
process with python-can's own slcan interface, as a USB-CAN adapter would be."""

from __future__ import annotations

import time

import can as pycan
import pytest
import serial

import protocol as p
from protocol import can

pytestmark = pytest.mark.e2e


class CanClient:
    """python-can's slcan bus and the CAN mapping, nothing of the bench."""

    def __init__(self, channel: str, bitrate: int = 1_000_000) -> None:
        self.bus = pycan.Bus(
            interface="slcan", channel=channel, bitrate=bitrate, sleep_after_open=0
        )
        self.encoder = p.FrameEncoder()
        self.reassembler = can.CanReassembler("obc_to_pc")
        self.decoder = p.StreamDecoder()

    def send(self, msg) -> int:
        for frame in can.serial_frame_to_can(self.encoder.encode(msg)):
            self.send_frame(frame)
        return self.encoder.last_seq

    def send_frame(self, frame: can.CanFrame) -> None:
        self.bus.send(
            pycan.Message(
                arbitration_id=frame.arbitration_id, data=frame.data, is_extended_id=False
            )
        )

    def wait_for(self, predicate, timeout_s: float = 2.0):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            message = self.bus.recv(0.05)
            if message is None:
                continue
            for seq, msg_type, payload in self.reassembler.feed(
                message.arbitration_id, message.data, time.monotonic()
            ):
                for msg in self.decoder.feed(can.transfer_to_serial(seq, msg_type, payload)):
                    if predicate(msg):
                        return msg
        raise AssertionError(f"no matching message within {timeout_s} s")

    def close(self) -> None:
        self.bus.shutdown()


@pytest.fixture
def can_client():
    clients = []

    def connect(channel: str, bitrate: int = 1_000_000) -> CanClient:
        client = CanClient(channel, bitrate)
        clients.append(client)
        return client

    yield connect
    for client in clients:
        client.close()


def test_python_can_slcan_reaches_the_obc_handshake_and_telemetry(sim_obc, can_client):
    obc = sim_obc("--can-slcan-pty", "--seed", "3")
    client = can_client(obc.port)
    assert client.bus.get_version(1.0) == (10, 13)
    client.send(p.Hello())
    ident = client.wait_for(lambda m: isinstance(m, p.Ident))
    assert (ident.proto_major, ident.tick_rate_hz) == (p.PROTOCOL_MAJOR, 2000)
    seq = client.send(p.GetConfig())
    report = client.wait_for(lambda m: isinstance(m, p.ConfigReport))
    assert report.config_hash == report.config().config_hash()
    first = client.wait_for(lambda m: isinstance(m, p.Telemetry))
    later = client.wait_for(lambda m: isinstance(m, p.Telemetry) and m.tick >= first.tick + 40)
    assert later.tick % 4 == 0
    seq = client.send(p.Arm())
    ack = client.wait_for(lambda m: isinstance(m, p.Ack) and m.cmd_seq == seq)
    assert ack.cmd_type == p.MsgType.ARM
    assert client.decoder.counters.seq_gaps == 0
    assert client.reassembler.counters.segment_errors == 0


def test_a_corrupted_transfer_is_counted_in_link_counters(sim_obc, can_client):
    client = can_client(sim_obc("--can-slcan-pty").port)
    client.send(p.Hello())
    client.wait_for(lambda m: isinstance(m, p.Ident))
    client.send(p.Heartbeat())  # the frame after HELLO sets the OBC's expectation
    frames = can.serial_frame_to_can(client.encoder.encode(p.Config()))
    frames[1] = frames[1]._replace(data=bytes([frames[1].data[0] ^ 0x40]) + frames[1].data[1:])
    for frame in frames:
        client.send_frame(frame)
    for frame in can.serial_frame_to_can(client.encoder.encode(p.Config())):
        if frame.arbitration_id & 0x0F != 2:  # a missing segment
            client.send_frame(frame)
    client.send(p.GetCounters())
    counters = client.wait_for(lambda m: isinstance(m, p.LinkCounters))
    assert counters.crc_failures == 1
    assert counters.header_failures == 1  # the segment out of its place
    assert (counters.seq_gaps, counters.frames_lost) == (1, 2)  # neither CONFIG came whole
    assert counters.bytes_discarded == 8 * 4 + 8 * 3


def test_a_channel_at_another_bit_rate_reaches_nothing(sim_obc, can_client):
    client = can_client(sim_obc("--can-slcan-pty").port, bitrate=500_000)
    client.send(p.Hello())
    with pytest.raises(AssertionError, match="no matching message"):
        client.wait_for(lambda m: True, timeout_s=0.5)


def test_the_adapter_answers_lawicel_commands(sim_obc):
    obc = sim_obc("--can-slcan-pty", "--can-bitrate", "500000")
    port = serial.Serial(obc.port, 115200, timeout=0.5)
    try:

        def ask(line: bytes) -> bytes:
            """The adapter's answer: BEL, or a line other than a received frame's."""
            port.write(line + b"\r")
            answer = b""
            while True:
                byte = port.read(1)
                assert byte, f"no answer to {line!r}"
                if byte == b"\a" and not answer:
                    return byte
                answer += byte
                if byte == b"\r":
                    if not answer.startswith(b"t"):  # telemetry flows once the channel is open
                        return answer
                    answer = b""

        assert ask(b"t05020000") == b"\a"  # the channel is closed
        assert ask(b"S6") == b"\r"
        assert ask(b"V") == b"V1013\r"
        assert ask(b"O") == b"\r"
        assert ask(b"S8") == b"\a"  # not while open
        assert ask(b"F") == b"F00\r"
        assert ask(b"d0500") == b"\a"  # CAN FD: a classic adapter
        assert ask(b"t0508") == b"\a"  # DLC 8 with no data
        assert ask(b"t05020000") == b"z\r"
        assert ask(b"C") == b"\r"
    finally:
        port.close()


def test_bit_errors_are_refused_on_can():
    from sim_obc.cli import main

    with pytest.raises(SystemExit) as exit_info:
        main(["--can-slcan-pty", "--bit-error-rate", "1e-4"])
    assert exit_info.value.code == 2
