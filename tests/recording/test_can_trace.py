"""CAN frames in the session file (/link/can) and ``bench export --format asc|blf``, read back
with python-can's own readers frame for frame."""

from __future__ import annotations

import can
import numpy as np
import pytest
from synthetic_bench import emulator_ident

import protocol as p
from bench.export import ExportError, export_session
from bench.sessionfile.reader import read_session
from bench.sessionfile.writer import Recorder
from protocol import can as pcan
from protocol.messages import decode_payload

IDENT = emulator_ident()
START_S = 1_797_000_000.123456


def _traffic() -> list[tuple[bool, can.Message]]:
    """Two seconds of a 500 Hz test's frames, both ways, and the odd ones a bus has."""
    obc, pc = p.FrameEncoder(), p.FrameEncoder()
    frames: list[tuple[bool, can.Message]] = []

    def add(received: bool, t_s: float, frame: pcan.CanFrame) -> None:
        message = can.Message(
            timestamp=START_S + t_s,
            arbitration_id=frame.arbitration_id,
            is_extended_id=False,
            data=frame.data,
            is_rx=received,
        )
        frames.append((received, message))

    for i in range(1000):
        t_s = i * 0.002
        tel = p.Telemetry(4 * i, i, -i, 3 * i, -2 * i, i % 2500, -(i % 6500), 1, 0x10)
        for k, frame in enumerate(pcan.serial_frame_to_can(obc.encode(tel))):
            add(True, t_s + k * 135e-6, frame)
        (setpoint,) = pcan.serial_frame_to_can(pc.encode(p.Setpoint(4 * i + 200, i)))
        add(False, t_s + 0.0007, setpoint)
    odd = [
        can.Message(timestamp=START_S + 2.0, is_error_frame=True, is_rx=True),
        can.Message(timestamp=START_S + 2.001, arbitration_id=0x18FF0001, is_extended_id=True,
                    data=b"\x01\x02\x03", is_rx=True),
        can.Message(timestamp=START_S + 2.002, arbitration_id=0x050, is_remote_frame=True,
                    is_extended_id=False, dlc=0, is_rx=True),
    ]  # fmt: skip
    frames += [(True, message) for message in odd]
    return frames


@pytest.fixture(scope="module")
def can_session(tmp_path_factory):
    path = tmp_path_factory.mktemp("can") / "session.mcap"
    frames = _traffic()
    with Recorder(path, {"session": {"port": "can:virtual:test"}}, ident=IDENT) as rec:
        for start in range(0, len(frames), 37):  # as the link drains the port, a read at a time
            batch = frames[start : start + 37]
            rec.write_can(batch, int((batch[-1][1].timestamp - START_S) * 1e9))
    return path, frames


def _same_frame(got: can.Message, want: can.Message, t0_got: float, t0_want: float) -> None:
    assert got.arbitration_id == want.arbitration_id
    assert bytes(got.data) == bytes(want.data)
    assert got.is_extended_id == want.is_extended_id
    assert got.is_remote_frame == want.is_remote_frame
    assert got.is_error_frame == want.is_error_frame
    if not want.is_error_frame:
        assert got.is_rx == want.is_rx
    assert (got.timestamp - t0_got) == pytest.approx(want.timestamp - t0_want, abs=2e-6)


def test_the_session_keeps_every_frame_with_its_time(can_session):
    path, frames = can_session
    recorded = read_session(path).can_frames
    assert len(recorded) == len(frames)
    for i, (received, message) in enumerate(frames):
        assert recorded.arbitration_id[i] == message.arbitration_id
        assert recorded.frame_data(i) == bytes(message.data)
        assert bool(recorded.flags[i] & 1) == received
        assert abs(recorded.host_time_ns[i] - message.timestamp * 1e9) < 2_000  # 1 us, float s
    assert (np.diff(recorded.log_time_ns) >= -1_000).all()


@pytest.mark.parametrize(("fmt", "reader"), [("asc", can.ASCReader), ("blf", can.BLFReader)])
def test_asc_and_blf_read_back_frame_for_frame(can_session, tmp_path, fmt, reader):
    path, frames = can_session
    out = tmp_path / f"trace.{fmt}"
    assert export_session(path, fmt, out) == [out]
    back = list(reader(out))
    assert len(back) == len(frames)
    for got, (_received, want) in zip(back, frames, strict=True):
        _same_frame(got, want, back[0].timestamp, frames[0][1].timestamp)
    # the trace decodes: the setpoints with the DBC, the telemetry with the reassembler
    reassembler = pcan.CanReassembler("obc_to_pc")
    ticks = [
        decode_payload(msg_type, payload).tick
        for m in back if m.is_rx and not m.is_error_frame
        for _seq, msg_type, payload in reassembler.feed(
            m.arbitration_id, bytes(m.data), is_extended_id=m.is_extended_id,
            is_remote_frame=m.is_remote_frame)
        if msg_type == p.MsgType.TELEMETRY
    ]  # fmt: skip
    assert ticks == [4 * i for i in range(1000)]


def test_csv_export_has_the_can_frames(can_session, tmp_path):
    path, frames = can_session
    written = export_session(path, "csv", tmp_path / "csv")
    table = (tmp_path / "csv" / "link_can.csv").read_text().splitlines()
    assert tmp_path / "csv" / "link_can.csv" in written
    assert table[0] == "t_s,host_time_s,arbitration_id,flags,length,data_hex"
    assert len(table) == 1 + len(frames)


def test_a_serial_session_has_no_can_trace(tmp_path):
    path = tmp_path / "serial.mcap"
    with Recorder(path, {}, ident=IDENT) as rec:
        rec.write_raw("tx", p.encode_frame(p.MsgType.ARM, 0, b""), 0, 1)
    with pytest.raises(ExportError, match=r"no CAN frames.*recorded with --can"):
        export_session(path, "asc", tmp_path / "trace.asc")
    with pytest.raises(ExportError, match=r"needs a \.blf file"):
        export_session(path, "blf", tmp_path / "trace.asc")
