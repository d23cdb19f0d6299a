"""The emulator's line-fault injection (sim_obc/serve.py): bit errors drawn per frame each way,
every corrupted or dropped frame logged by its sequence number, and nothing corrupted that the
log does not name."""

from __future__ import annotations

import pytest

import protocol as p
from sim_obc.serve import FaultInjection, LineFaults, _FaultyInput, _FaultyOutput


def _frames(count: int) -> list[bytes]:
    encoder = p.FrameEncoder()
    return [encoder.encode(p.Setpoint(tick, tick % 10_000)) for tick in range(count)]


def test_outgoing_bit_errors_are_logged_per_frame_and_only_those_frames_differ():
    log = LineFaults()
    output = _FaultyOutput(FaultInjection(bit_error_rate=2e-3, seed=5), 2000, log)
    clean = _frames(2000)
    sent = output.apply(list(clean), tick=0)
    assert len(sent) == len(clean) and log.tx_frames == 2000
    changed = [_seq(a) for a, b in zip(clean, sent, strict=True) if a != b]
    assert changed == log.tx_corrupted and 300 < len(changed) < 550  # 15 B frames: 21 %
    decoder = p.StreamDecoder()
    accepted = [seq for seq, _type, _msg in decoder.feed_frames(b"".join(sent))]
    assert not set(accepted) & set(log.tx_corrupted)
    assert len(accepted) + len(log.tx_corrupted) == 2000


def test_incoming_bit_errors_keep_frame_boundaries_across_reads_and_log_each_frame():
    log = LineFaults()
    line_in = _FaultyInput(FaultInjection(rx_bit_error_rate=2e-3, seed=9), log)
    clean = _frames(1000)
    stream = b"".join(clean)
    received = bytearray()
    for start in range(0, len(stream), 7):  # reads that cut frames anywhere
        received += line_in.apply(stream[start : start + 7])
    assert len(received) == len(stream) and log.rx_frames == 1000
    sizes = [len(frame) for frame in clean]
    offsets = [sum(sizes[:i]) for i in range(len(sizes))]
    changed = [
        _seq(frame)
        for frame, offset in zip(clean, offsets, strict=True)
        if received[offset : offset + len(frame)] != frame
    ]
    assert changed == log.rx_corrupted and len(changed) > 50


def test_without_incoming_faults_the_bytes_pass_untouched_even_when_not_frames():
    line_in = _FaultyInput(FaultInjection(), LineFaults())
    assert line_in.apply(b"\x00\xa5noise") == b"\x00\xa5noise"


def test_a_stall_and_dropped_frames_are_logged_as_dropped():
    log = LineFaults()
    output = _FaultyOutput(FaultInjection(stall_ms=10, stall_at_s=0.0, drop_rate=0.5), 2000, log)
    assert output.apply(_frames(3), tick=5) == []
    kept = output.apply(_frames(100), tick=100)
    assert len(log.tx_dropped) == 3 + 100 - len(kept) and 20 < len(kept) < 80
    assert "OBC->PC 0 of 103 frames corrupted, " in log.summary()


def _seq(frame: bytes) -> int:
    return int.from_bytes(frame[4:6], "little")


@pytest.mark.parametrize(
    ("settings", "named"),
    [
        ({"drop_rate": 1.5}, "--drop-rate"),
        ({"stall_ms": -1}, "--stall-ms"),
        ({"disconnect_after_s": 0.0}, "--disconnect-after"),
        ({"disconnect_after_s": 5.0, "outage_s": 0.0}, "--outage-s"),
        ({"disconnect_after_s": 5.0, "outage_s": 1e9}, "--outage-s"),
        ({"reset_after_s": -2.0}, "--reset-after"),
    ],
)
def test_a_fault_setting_out_of_range_is_refused_naming_its_option(settings, named):
    with pytest.raises(ValueError, match=named):
        FaultInjection(**settings)
