"""Golden vectors of protocol/vectors.json, both ways, plus a frame built from SPEC.md alone."""

from __future__ import annotations

import json
import struct
from binascii import crc_hqx
from pathlib import Path

import pytest

import protocol as p
from protocol import can
from protocol.framing import encode_frame
from protocol.messages import MESSAGE_CLASSES, decode_payload

VECTORS = json.loads((Path(p.__file__).parent / "vectors.json").read_text())


def build(cls, fields):
    values = []
    for name in cls._fields:
        value = fields[name]
        if isinstance(value, dict):
            value = bytes.fromhex(value["hex"])
        elif isinstance(value, list):
            value = tuple(p.TelemetrySample(**sample) for sample in value)
        values.append(value)
    return cls(*values)


def test_crc_check_value():
    assert VECTORS["crc"]["check_ascii_123456789"] == "0x29B1"
    assert p.crc16(b"123456789") == p.CRC_CHECK_VALUE == 0x29B1


def test_every_message_type_has_a_vector():
    assert {v["type"] for v in VECTORS["frames"]} == set(MESSAGE_CLASSES)


@pytest.mark.parametrize("vector", VECTORS["frames"], ids=lambda v: f"{v['message']}")
def test_decode_golden_frame(vector):
    decoder = p.StreamDecoder()
    (msg,) = decoder.feed(bytes.fromhex(vector["frame_hex"]))
    assert type(msg).__name__ == vector["message"]
    assert msg == build(type(msg), vector["fields"])
    assert decoder.last_seq == vector["seq"]
    assert decoder.counters.frames_accepted == 1


@pytest.mark.parametrize("vector", VECTORS["frames"], ids=lambda v: f"{v['message']}")
def test_encode_golden_frame(vector):
    cls = MESSAGE_CLASSES[vector["type"]]
    msg = build(cls, vector["fields"])
    assert encode_frame(cls.TYPE, vector["seq"], msg.payload()).hex() == vector["frame_hex"]


@pytest.mark.parametrize("case", VECTORS["corrupted_streams"], ids=lambda c: c["name"])
def test_corrupted_stream_counts(case):
    decoder = p.StreamDecoder()
    messages = decoder.feed(bytes.fromhex(case["hex"]))
    assert [int(m.TYPE) for m in messages] == case["message_types"]
    assert decoder.counters.as_dict() == case["counters"]


@pytest.mark.parametrize("case", VECTORS["corrupted_streams"], ids=lambda c: c["name"])
def test_corrupted_stream_counts_byte_by_byte(case):
    decoder = p.StreamDecoder()
    messages = []
    for byte in bytes.fromhex(case["hex"]):
        messages += decoder.feed(bytes((byte,)))
    assert [int(m.TYPE) for m in messages] == case["message_types"]
    assert decoder.counters.as_dict() == case["counters"]


def test_telemetry_frame_from_spec_alone():
    """Build a TELEMETRY frame from the byte offsets in SPEC.md, without the encoder."""
    payload = struct.pack("<IhihhhhBB", 1234, 10000, -5, 100, -200, 2500, 6500, 1, 0x11)
    header = bytes([0xA5, 0x5A, len(payload), 0x85]) + struct.pack("<H", 4)
    header += bytes([crc_hqx(header[2:6], 0xFFFF) & 0xFF])
    frame = header + payload
    frame += struct.pack("<H", crc_hqx(frame[2:], 0xFFFF))
    assert len(frame) == 29
    assert frame == encode_frame(
        p.MsgType.TELEMETRY,
        4,
        p.Telemetry(1234, 10000, -5, 100, -200, 2500, 6500, 1, 0x11).payload(),
    )
    assert decode_payload(0x85, payload).ref_deg == 10.0


def test_longer_payload_from_newer_minor_is_accepted():
    """A newer minor version appends fields: the known prefix decodes, the rest is ignored."""
    payload = p.Telemetry(8, 500, 1, 2, 3, 4, 5, 1, 0).payload() + b"\x01\x02\x03\x04"
    (msg,) = p.StreamDecoder().feed(encode_frame(p.MsgType.TELEMETRY, 0, payload))
    assert msg == p.Telemetry(8, 500, 1, 2, 3, 4, 5, 1, 0)


@pytest.mark.parametrize("vector", VECTORS["first_version_payloads"], ids=lambda v: v["message"])
def test_a_payload_of_the_first_version_decodes_with_the_newer_fields_at_their_defaults(vector):
    """SPEC 4: a message that grew in a minor version still decodes from an older OBC's
    shorter payload (a 1.1 bench talks to a 1.0 OBC)."""
    decoder = p.StreamDecoder()
    (msg,) = decoder.feed(bytes.fromhex(vector["frame_hex"]))
    assert msg == build(type(msg), vector["fields"])
    assert decoder.counters.malformed == 0


@pytest.mark.parametrize("case", VECTORS["timed_streams"], ids=lambda c: c["name"])
@pytest.mark.parametrize("byte_by_byte", [False, True])
def test_a_frame_incomplete_after_the_timeout_is_dropped(case, byte_by_byte):
    decoder = p.StreamDecoder()
    messages = []
    for chunk in case["chunks"]:
        data = bytes.fromhex(chunk["hex"])
        pieces = [bytes((b,)) for b in data] if byte_by_byte else [data]
        for piece in pieces:
            messages += decoder.feed(piece, chunk["at_s"])
    messages += decoder.expire(case["expire_at_s"], detailed=0)
    assert [int(m.TYPE) for m in messages] == case["message_types"]
    assert decoder.counters.as_dict() == case["counters"]


def test_the_frame_timeout_needs_times_from_the_feeder():
    """Without arrival times (a file replayed, say) nothing is ever dropped for slowness."""
    case = VECTORS["timed_streams"][0]
    decoder = p.StreamDecoder()
    for chunk in case["chunks"]:
        decoder.feed(bytes.fromhex(chunk["hex"]))
    assert decoder.expire(1e9) == [] and decoder.counters.frame_timeouts == 0


# ---------------------------------------------------------------------------- CAN (SPEC 11)


def _can_frames(rows):
    return [can.CanFrame(int(row["id"], 16), bytes.fromhex(row["data_hex"])) for row in rows]


def test_every_message_type_has_a_can_vector():
    assert {v["type"] for v in VECTORS["can_frames"]} >= set(MESSAGE_CLASSES)


@pytest.mark.parametrize("vector", VECTORS["can_frames"], ids=lambda v: v["message"])
def test_can_frames_of_a_message_both_ways(vector):
    serial = bytes.fromhex(vector["frame_hex"])
    payload = serial[7:-2]
    frames = _can_frames(vector["can"])
    assert can.encode_transfer(vector["type"], vector["seq"], payload) == frames
    assert can.serial_frame_to_can(serial) == frames
    receiver = can.CanReassembler(can.direction_of(vector["type"]))
    done = [m for frame in frames for m in receiver.feed(frame.arbitration_id, frame.data, 0.0)]
    assert done == [(vector["seq"], vector["type"], payload)]
    assert can.transfer_to_serial(*done[0]) == serial


@pytest.mark.parametrize("case", VECTORS["can_streams"], ids=lambda c: c["name"])
def test_can_stream_counts(case):
    receiver = can.CanReassembler(case["receives"])
    types = []
    for row in case["frames"]:
        done = receiver.feed(
            int(row["id"], 16),
            bytes.fromhex(row["data_hex"]),
            row["at_s"],
            is_extended_id=row.get("extended", False),
            is_remote_frame=row.get("remote", False),
            is_fd=row.get("fd", False),
        )
        types += [msg_type for _seq, msg_type, _payload in done]
    receiver.expire(case["expire_at_s"])
    assert types == case["message_types"]
    counters = receiver.counters.as_dict()
    assert {name: counters[name] for name in case["counters"]} == case["counters"]
    # what the file leaves out is the interface's to count (error frames, bus-off, tx errors)
    assert set(counters) - set(case["counters"]) == {"error_frames", "bus_off", "tx_errors"}


def test_can_frames_from_spec_alone():
    """A SETPOINT and a TELEMETRY in CAN frames from SPEC 11 alone, without the encoder:
    identifier code << 5 | last << 4 | index; seq (u16 LE) then the payload; a payload over 6
    bytes followed by the serial frame's CRC-16 and cut into 8-byte segments."""
    setpoint = struct.pack("<Ih", 2000, 10000)  # apply_tick, ref_mdeg (SPEC 5)
    assert can.encode_transfer(p.MsgType.SETPOINT, 1, setpoint) == [
        (2 << 5 | 0x10, struct.pack("<H", 1) + setpoint)
    ]
    telemetry = struct.pack("<IhihhhhBB", 1234, 10000, -5, 100, -200, 2500, 6500, 1, 0x11)
    header = bytes([len(telemetry), 0x85]) + struct.pack("<H", 4)
    header += bytes([crc_hqx(header, 0xFFFF) & 0xFF])
    crc = crc_hqx(header + telemetry, 0xFFFF)
    data = struct.pack("<H", 4) + telemetry + struct.pack("<H", crc)
    expected = [(9 << 5 | 0, data[:8]), (9 << 5 | 1, data[8:16]), (9 << 5 | 0x10 | 2, data[16:])]
    assert can.encode_transfer(p.MsgType.TELEMETRY, 4, telemetry) == expected
