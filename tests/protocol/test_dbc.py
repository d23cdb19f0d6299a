"""protocol/afc.dbc decodes the single-frame messages as the project encodes them (cantools)."""

from __future__ import annotations

from pathlib import Path

import cantools
import pytest
from hypothesis import given
from hypothesis import strategies as st

import protocol as p
from protocol import can
from protocol.messages import MESSAGE_CLASSES, decode_payload
from tests.protocol.test_roundtrip import messages_of

DBC = Path(__file__).resolve().parents[2] / "protocol" / "afc.dbc"
SINGLE_FRAME = sorted(
    t for t, cls in MESSAGE_CLASSES.items() if cls.LAYOUT.size <= can.SINGLE_FRAME_MAX_PAYLOAD
)


@pytest.fixture(scope="module")
def db():
    return cantools.database.load_file(DBC, strict=True)


def test_the_dbc_has_every_single_frame_message_on_its_id(db):
    assert {m.frame_id for m in db.messages} == {can.single_frame_id(t) for t in SINGLE_FRAME}
    for msg_type in SINGLE_FRAME:
        message = db.get_message_by_frame_id(can.single_frame_id(msg_type))
        assert message.name == p.MsgType(msg_type).name
        assert message.length == 2 + MESSAGE_CLASSES[msg_type].LAYOUT.size
        assert message.senders == ["PC" if msg_type < 0x80 else "OBC"]
        fields = ["seq", *MESSAGE_CLASSES[msg_type]._fields]
        assert [s.name for s in message.signals] == fields


@pytest.mark.parametrize("msg_type", SINGLE_FRAME, ids=lambda t: p.MsgType(t).name)
def test_cantools_decodes_the_frames_the_project_encodes_field_for_field(db, msg_type):
    @given(messages_of(MESSAGE_CLASSES[msg_type]), st.integers(0, 0xFFFF))
    def check(msg, seq):
        (frame,) = can.serial_frame_to_can(p.FrameEncoder(seq).encode(msg))
        decoded = db.decode_message(frame.arbitration_id, frame.data, decode_choices=False)
        assert decoded == {"seq": seq, **msg._asdict()}
        # and the other way: a frame cantools encodes is the message for the reassembler
        data = db.encode_message(frame.arbitration_id, decoded)
        receiver = can.CanReassembler(can.direction_of(msg_type))
        (seq_back, type_back, payload) = receiver.feed(frame.arbitration_id, data)[0]
        assert (seq_back, type_back) == (seq, msg_type)
        assert decode_payload(msg_type, payload) == msg

    check()


def test_ack_names_the_command_it_answers(db):
    ack = p.Ack(p.MsgType.ARM, 0, 77)
    (frame,) = can.encode_transfer(p.MsgType.ACK, 5, ack.payload())
    decoded = db.decode_message(frame.arbitration_id, frame.data)
    assert str(decoded["cmd_type"]) == "ARM" and decoded["cmd_seq"] == 77
