"""The CAN mapping (SPEC 11): identifiers, segmentation, the reassembler's counters, the load."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

import protocol as p
from protocol import can
from protocol.messages import MESSAGE_CLASSES
from tests.protocol.test_roundtrip import any_message

SPEC = (Path(__file__).resolve().parents[2] / "protocol" / "SPEC.md").read_text()


def _reassemble(frames, receives, now_s=None):
    r = can.CanReassembler(receives)
    out = []
    for f in frames:
        out += r.feed(f.arbitration_id, f.data, now_s)
    return r, out


def _receives(msg_type):
    return can.direction_of(msg_type)


def test_every_message_type_has_a_code_and_estop_and_setpoint_come_first():
    assert set(can.CAN_CODES) == set(MESSAGE_CLASSES)
    by_priority = sorted(can.CAN_CODES, key=can.CAN_CODES.__getitem__)
    assert by_priority[:2] == [p.MsgType.ESTOP, p.MsgType.SETPOINT]
    ids = [
        can.can_id(code, index, last)
        for code in range(1, 64)
        for index in range(16)
        for last in (False, True)
    ]
    assert len(set(ids)) == len(ids) and max(ids) < 0x800


def test_the_spec_table_gives_the_implemented_identifiers():
    section = SPEC.split("### 11.1")[1].split("### 11.2")[0]
    rows = [
        [cell.strip().rstrip(".") for cell in line.strip("|").split("|")]
        for line in section.splitlines()
        if re.match(r"^\| \d+ \| [A-Z_]+ \|", line)
    ]
    assert len(rows) == len(can.CAN_CODES)
    for code, name, direction, single, first, size, frames in rows:
        msg_type = p.MsgType[name]
        assert can.CAN_CODES[msg_type] == int(code)
        assert can.direction_of(msg_type) == direction.lower().replace(" -> ", "_to_")
        encoded = can.encode_transfer(msg_type, 7, bytes(int(size)))
        assert MESSAGE_CLASSES[msg_type].LAYOUT.size == int(size)
        assert len(encoded) == int(frames)
        if single:
            assert encoded[0].arbitration_id == int(single, 16) == can.single_frame_id(msg_type)
        else:
            assert encoded[0].arbitration_id == int(first, 16)


def test_setpoint_is_one_frame_of_seq_and_payload():
    sp = p.Setpoint(123456, -4321)
    (frame,) = can.encode_transfer(p.MsgType.SETPOINT, 0xBEEF, sp.payload())
    assert frame.arbitration_id == 0x050
    assert frame.data == b"\xef\xbe" + sp.payload()


def test_telemetry_is_three_full_segments_ending_with_the_serial_crc():
    tel = p.Telemetry(4000, 100, -2000, 5, -6, 700, -800, 1, 0x11)
    frames = can.encode_transfer(p.MsgType.TELEMETRY, 42, tel.payload())
    assert [f.arbitration_id for f in frames] == [0x120, 0x121, 0x132]
    assert [len(f.data) for f in frames] == [8, 8, 8]
    serial = p.encode_frame(p.MsgType.TELEMETRY, 42, tel.payload())
    assert b"".join(fr.data for fr in frames) == b"\x2a\x00" + tel.payload() + serial[-2:]


@given(st.lists(any_message, min_size=1, max_size=6), st.integers(0, 0xFFFF))
def test_roundtrip_through_can_and_back_to_the_serial_stream(messages, first_seq):
    encoder = p.FrameEncoder(first_seq)
    serial = [encoder.encode(m) for m in messages]
    pc = can.CanReassembler("obc_to_pc")
    obc = can.CanReassembler("pc_to_obc")
    rebuilt = []
    for frame in serial:
        for f in can.serial_frame_to_can(frame):
            for seq, msg_type, payload in pc.feed(*f) + obc.feed(*f):
                rebuilt.append(can.transfer_to_serial(seq, msg_type, payload))
    assert rebuilt == serial
    decoder = p.StreamDecoder()
    assert decoder.feed(b"".join(rebuilt)) == messages
    total = pc.counters.transfers_accepted + obc.counters.transfers_accepted
    assert total == len(messages)
    assert pc.counters.foreign_frames + obc.counters.foreign_frames == sum(
        len(can.serial_frame_to_can(f)) for f in serial
    )


def test_a_type_without_a_code_travels_on_the_escape_code():
    frames = can.encode_transfer(0x8A, 5, b"from a later minor")
    assert {f.arbitration_id >> 5 for f in frames} == {can.ESCAPE_CODE}
    _r, out = _reassemble(frames, "obc_to_pc")
    assert out == [(5, 0x8A, b"from a later minor")]
    (single,) = can.encode_transfer(0x0B, 6, b"")
    assert single.arbitration_id == 0x7F0 and single.data == b"\x06\x00\x0b"


def test_a_missing_segment_drops_the_transfer_and_the_next_one_is_whole():
    tel = [p.Telemetry(4 * i, i, i, i, i, i, i, 1, 0).payload() for i in range(3)]
    frames = [can.encode_transfer(p.MsgType.TELEMETRY, i, t) for i, t in enumerate(tel)]
    stream = frames[0][:1] + frames[0][2:] + frames[1] + frames[2]
    r, out = _reassemble(stream, "obc_to_pc")
    assert [seq for seq, _t, _p in out] == [1, 2]
    assert r.counters.segment_errors == 1
    assert r.counters.bytes_discarded == 16  # the first segment and the orphan last one
    assert r.counters.frames_rx == 8


def test_a_new_first_segment_before_the_last_drops_the_transfer():
    a = can.encode_transfer(p.MsgType.IDENT, 1, bytes(44))
    b = can.encode_transfer(p.MsgType.IDENT, 2, bytes(44))
    r, out = _reassemble(a[:3] + b, "obc_to_pc")
    assert [seq for seq, _t, _p in out] == [2]
    assert r.counters.segment_errors == 1 and r.counters.bytes_discarded == 24


def test_segments_of_other_codes_may_interleave():
    tel = can.encode_transfer(p.MsgType.TELEMETRY, 1, bytes(20))
    status = can.encode_transfer(p.MsgType.STATUS, 2, bytes(8))
    r, out = _reassemble([tel[0], status[0], tel[1], status[1], tel[2]], "obc_to_pc")
    assert [(seq, t) for seq, t, _p in out] == [(2, p.MsgType.STATUS), (1, p.MsgType.TELEMETRY)]
    assert r.counters.segment_errors == 0


def test_a_corrupted_segment_fails_the_crc():
    frames = can.encode_transfer(p.MsgType.CONFIG_REPORT, 9, bytes(range(32)))
    bad = frames[2]._replace(data=bytes([frames[2].data[0] ^ 1]) + frames[2].data[1:])
    r, out = _reassemble([*frames[:2], bad, *frames[3:]], "obc_to_pc")
    assert out == [] and r.counters.crc_failures == 1
    assert r.counters.bytes_discarded == 36


def test_an_incomplete_transfer_times_out():
    frames = can.encode_transfer(p.MsgType.TELEMETRY, 3, bytes(20))
    r = can.CanReassembler("obc_to_pc")
    assert r.feed(*frames[0], 1.0) == []
    assert r.feed(*frames[1], 1.04) == []
    r.expire(1.0 + can.TRANSFER_TIMEOUT_S + 0.001)
    assert r.counters.transfer_timeouts == 1 and r.counters.bytes_discarded == 16
    assert r.feed(*frames[2], 1.06) == []  # its last segment alone: out of place
    assert r.counters.segment_errors == 1


def test_short_and_remote_and_foreign_frames_are_counted():
    r = can.CanReassembler("pc_to_obc")
    assert r.feed(0x050, b"\x01") == []  # a single frame without room for its seq
    assert r.feed(0x050, b"", is_remote_frame=True) == []
    assert r.feed(0x050, bytes(8), is_extended_id=True) == []
    assert r.feed(0x0F0, b"\0\0\0\0\0\0") == []  # an ACK: the other direction's
    assert r.feed(0x150 >> 0, bytes(8)) == []  # TELEMETRY_FULL single id: the other direction
    assert r.feed(0x5F0, b"\0\0") == []  # code 47: a later minor's, counted unknown
    c = r.counters
    assert (c.malformed_frames, c.foreign_frames, c.unknown_codes) == (2, 3, 1)
    assert c.frames_rx == 3


def test_a_payload_beyond_the_mapping_is_refused():
    can.encode_transfer(p.MsgType.IDENT, 0, bytes(can.CAN_MAX_PAYLOAD))
    with pytest.raises(ValueError, match="exceeds the CAN mapping"):
        can.encode_transfer(p.MsgType.IDENT, 0, bytes(can.CAN_MAX_PAYLOAD + 1))


def test_serial_frame_to_can_refuses_what_is_not_one_frame():
    frame = p.encode_frame(p.MsgType.ARM, 1, b"")
    with pytest.raises(ValueError, match="not a serial frame"):
        can.serial_frame_to_can(b"\x00" + frame[1:])
    with pytest.raises(ValueError, match="fails its CRC"):
        can.serial_frame_to_can(frame[:-1] + bytes([frame[-1] ^ 1]))
    with pytest.raises(ValueError, match="its header says"):
        can.serial_frame_to_can(frame + b"\0")


# ---------------------------------------------------------------------------- bus load


def test_worst_case_bits_bound_the_exact_bits_of_every_frame():
    assert can.worst_case_frame_bits(8) == 135
    assert can.worst_case_frame_bits(0) == 55
    # all-zero data stuffs the most
    frame = can.CanFrame(0x000, bytes(8))
    assert can.exact_frame_bits(frame) <= can.worst_case_frame_bits(8)
    assert can.exact_frame_bits(frame) == 47 + 64 + 16  # runs of zeros: a stuff bit per 5
    # alternating bits stuff nothing but what the CRC's own runs need
    assert can.exact_frame_bits(can.CanFrame(0x555, b"\x55" * 8)) <= 47 + 64 + 2


@given(st.integers(0, 0x7FF), st.binary(max_size=8))
def test_exact_bits_never_exceed_the_worst_case(arbitration_id, data):
    frame = can.CanFrame(arbitration_id, data)
    assert 47 + 8 * len(data) <= can.exact_frame_bits(frame) <= can.worst_case_frame_bits(len(data))


def _one_second(profile):
    """The CAN frames of one second of a 500 Hz test: telemetry, setpoints, heartbeats and
    LINK_COUNTERS, as the two ends encode them."""
    obc, pc = p.FrameEncoder(), p.FrameEncoder(60000)  # the PC's seq wraps meanwhile
    frames = []
    for i in range(500):
        tick = 4 * i
        if profile == p.TelemetryProfile.STANDARD:
            tel = p.Telemetry(tick, -1000, -40000, -300, -2000, -2500, -6500, 1, 0x10)
        else:
            sample = p.TelemetrySample(-1000, -40000, -300, -2000, -2500, -6500, 0x10)
            tel = p.TelemetryFull(tick, 1, (sample,) * 4)
        frames += can.serial_frame_to_can(obc.encode(tel))
        frames += can.serial_frame_to_can(pc.encode(p.Setpoint(tick + 200, -1000)))
    for i in range(20):
        frames += can.serial_frame_to_can(pc.encode(p.Heartbeat(50_000 * i, 0)))
    frames += can.serial_frame_to_can(obc.encode(p.LinkCounters(2000, *range(12))))
    return frames


def _spec_figure(label):
    row = re.search(rf"^\| {label} \| (.+?) \| (.+?) \|$", SPEC, re.M)
    assert row, label
    return row.groups()


@pytest.mark.parametrize("profile", list(p.TelemetryProfile))
def test_one_second_of_traffic_counts_to_the_spec_figures(profile):
    frames = _one_second(profile)
    worst = sum(can.frame_bits(f) for f in frames)
    exact = sum(can.frame_bits(f, worst_case=False) for f in frames)
    assert exact <= worst
    load = can.can_bus_load(profile, 1_000_000)
    assert worst == load.bits_per_s
    standard = profile == p.TelemetryProfile.STANDARD
    header = SPEC.split("### 11.4")[1]
    stated = re.search(
        r"standard \(([\d ]+) bit/s\) \| full-rate \(([\d ]+) bit/s\)", header
    ).groups()
    assert int(stated[0 if standard else 1].replace(" ", "")) == worst
    for bitrate, label in (
        (250_000, "250 kbit/s"),
        (500_000, "500 kbit/s"),
        (1_000_000, "1 Mbit/s"),
    ):
        cell = _spec_figure(label)[0 if standard else 1]
        utilisation = worst / bitrate
        assert cell.startswith(f"{utilisation * 100:.0f}%"), (label, cell)
        fits = utilisation <= 1 - can.MIN_CAN_HEADROOM
        assert cell.endswith("- fits") == fits
        if fits:
            assert f"({(1 - utilisation) * 100:.0f}% headroom)" in cell


def test_the_spec_stream_table_matches_the_encoding():
    load = can.can_bus_load(p.TelemetryProfile.STANDARD, 1_000_000)
    full = can.can_bus_load(p.TelemetryProfile.FULL_RATE, 1_000_000)
    section = SPEC.split("### 11.4")[1]

    def figure(name):
        return int(
            re.search(rf"^\| {name} \| \d+ Hz \| ([\d ]+) \|$", section, re.M)
            .group(1)
            .replace(" ", "")
        )

    assert figure(r"TELEMETRY \(standard\)") == load.telemetry_bits_per_s
    assert figure(r"TELEMETRY_FULL \(full-rate\)") == full.telemetry_bits_per_s
    assert figure("SETPOINT") == load.setpoint_bits_per_s
    assert figure("HEARTBEAT") + figure("LINK_COUNTERS") == load.other_bits_per_s


def test_standard_fits_1_mbit_with_30_percent_headroom_and_full_rate_is_refused_at_500k():
    assert can.check_can_profile_fits(p.TelemetryProfile.STANDARD, 1_000_000).headroom >= 0.3
    assert can.check_can_profile_fits(p.TelemetryProfile.STANDARD, 500_000).fits
    assert can.check_can_profile_fits(p.TelemetryProfile.FULL_RATE, 1_000_000).headroom >= 0.3
    with pytest.raises(can.CanBusLoadError, match=r"500000 bit/s.*use 1000000 bit/s"):
        can.check_can_profile_fits(p.TelemetryProfile.FULL_RATE, 500_000)
