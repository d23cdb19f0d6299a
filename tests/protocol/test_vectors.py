"""Golden vectors of protocol/vectors.json, both ways, plus a frame built from SPEC.md alone."""

from __future__ import annotations

import json
import struct
from binascii import crc_hqx
from pathlib import Path

import pytest

import protocol as p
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
