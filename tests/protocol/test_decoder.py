"""The stream decoder on hostile input: split points, bit flips, garbage, arbitrary bytes."""

from __future__ import annotations

import random

from hypothesis import given, settings
from hypothesis import strategies as st

import protocol as p
from protocol.framing import MAX_PAYLOAD, encode_frame


def telemetry_frames(count: int, first_seq: int = 0) -> list[bytes]:
    encoder = p.FrameEncoder(first_seq)
    return [encoder.encode(p.Telemetry(4 * k, k, -k, k, -k, k, -k, 1, 0)) for k in range(count)]


def test_stream_split_at_every_byte_boundary():
    frames = [
        *telemetry_frames(3),
        p.FrameEncoder(3).encode(
            p.Ident(
                1,
                0,
                1,
                1,
                b"SIM-OBC\x00",
                0,
                1,
                0,
                0,
                2000,
                500,
                1024,
                6500,
                395.0,
                0.01,
                0.001,
                10000,
                2500,
                63,
            )
        ),
    ]
    stream = b"".join(frames)
    expected = p.StreamDecoder().feed(stream)
    assert len(expected) == 4
    for cut_a in range(len(stream) + 1):
        for cut_b in range(cut_a, len(stream) + 1, 7):
            decoder = p.StreamDecoder()
            got = decoder.feed(stream[:cut_a]) + decoder.feed(stream[cut_a:cut_b])
            got += decoder.feed(stream[cut_b:])
            assert got == expected, (cut_a, cut_b)
            assert decoder.counters.bytes_discarded == 0


def test_every_single_bit_flip_loses_at_most_that_frame():
    frames = telemetry_frames(3)
    stream = b"".join(frames)
    middle = range(len(frames[0]), 2 * len(frames[0]))
    for byte_index in middle:
        for bit in range(8):
            corrupted = bytearray(stream)
            corrupted[byte_index] ^= 1 << bit
            decoder = p.StreamDecoder()
            got = decoder.feed(bytes(corrupted))
            ticks = [m.tick for m in got]
            # the first and last frames always survive; the middle one is rejected
            assert ticks == [0, 8], (byte_index, bit, ticks)
            c = decoder.counters
            failures = c.crc_failures + c.header_failures + c.oversize_frames
            # a flipped sync byte hides the frame (its bytes are garbage); any other flip is
            # caught by exactly one check
            assert failures == (0 if byte_index - middle.start < 2 else 1), (byte_index, bit)
            assert c.bytes_discarded == len(frames[1])
            assert c.frames_lost == 1 and c.seq_gaps == 1


def test_garbage_between_frames_counts_every_byte():
    rng = random.Random(7)
    frames = telemetry_frames(50)
    stream, garbage_total = bytearray(), 0
    for frame in frames:
        junk = bytes(rng.choice(b"\x00\x11\x5a\xff\x42") for _ in range(rng.randint(0, 9)))
        stream += junk + frame
        garbage_total += len(junk)
    decoder = p.StreamDecoder()
    got = decoder.feed(bytes(stream))
    assert [m.tick for m in got] == [4 * k for k in range(50)]
    assert decoder.counters.bytes_discarded == garbage_total
    assert decoder.counters.frames_accepted == 50


def test_false_sync_does_not_swallow_following_frames():
    frames = telemetry_frames(5)
    # a header-looking run claiming MAX_PAYLOAD bytes, right before real frames
    false_sync = b"\xa5\x5a" + bytes([MAX_PAYLOAD, 0x85, 0, 0, 0])
    decoder = p.StreamDecoder()
    got = decoder.feed(frames[0] + false_sync + b"".join(frames[1:]))
    assert len(got) == 5
    assert decoder.counters.header_failures == 1


def test_encode_refuses_oversize_payload():
    try:
        encode_frame(0x85, 0, bytes(MAX_PAYLOAD + 1))
    except ValueError as error:
        assert "MAX_PAYLOAD" in str(error)
    else:
        raise AssertionError("oversize payload accepted")


@settings(max_examples=300)
@given(st.lists(st.binary(max_size=64), max_size=20))
def test_never_raises_on_arbitrary_chunks(chunks):
    decoder = p.StreamDecoder()
    total = 0
    for chunk in chunks:
        decoder.feed(chunk)
        total += len(chunk)
    assert decoder.buffered <= total
    assert decoder.counters.bytes_discarded <= total


@settings(max_examples=200)
@given(st.binary(max_size=300), st.binary(max_size=300), st.integers(1, 50))
def test_frames_survive_arbitrary_garbage_around_them(before, after, chunk_size):
    frames = telemetry_frames(4, first_seq=100)
    stream = before + b"".join(frames) + after + b"".join(telemetry_frames(1, first_seq=104))
    decoder = p.StreamDecoder()
    got = []
    for i in range(0, len(stream), chunk_size):
        got += decoder.feed(stream[i : i + chunk_size])
    real = [*telemetry_frames(4, first_seq=100), *telemetry_frames(1, first_seq=104)]
    expected = [p.StreamDecoder().feed(frame)[0] for frame in real]
    # every real frame comes out, in order; garbage can only add frames if it happens to hold
    # a complete frame with valid header check and CRC
    remaining = iter(got)
    assert all(any(msg == want for msg in remaining) for want in expected), got


def test_frame_ending_in_first_sync_byte_is_not_counted_as_discarded():
    """Regression (found by Hypothesis): a CRC whose last byte is 0xA5 ends the buffer."""
    frame = next(
        f
        for f in (p.FrameEncoder(seq).encode(p.Heartbeat(seq, 0)) for seq in range(65536))
        if f[-1] == 0xA5
    )
    decoder = p.StreamDecoder()
    assert len(decoder.feed(frame)) == 1
    assert decoder.counters.bytes_discarded == 0
    assert decoder.buffered == 0


def false_header(length: int, msg_type: int = 0x85, seq: int = 0) -> bytes:
    """A header whose check byte passes, for a frame that never comes."""
    head = bytes([length, msg_type, seq & 0xFF, seq >> 8])
    return p.SYNC + head + bytes([p.crc16(head) & 0xFF])


def test_frame_behind_a_timed_out_header_times_out_from_its_own_arrival():
    """Regression (found by fuzz/fuzz_decoder.py): after a false header timed out, the frame
    found behind it was timed out from the false header's arrival, not its own, and lost."""
    frame = telemetry_frames(1)[0]
    decoder = p.StreamDecoder()
    assert decoder.feed(false_header(p.MAX_PAYLOAD), 0.0) == []
    assert decoder.feed(frame[:10], 0.04) == []  # its header arrives 40 ms after the false one
    assert decoder.expire(0.06, detailed=0) == []  # the false header's 50 ms are over, not its
    assert decoder.counters.frame_timeouts == 1
    assert [m.tick for m in decoder.feed(frame[10:], 0.07)] == [0]
    assert decoder.counters.bytes_discarded == 7 and decoder.buffered == 0


def test_header_seen_late_times_out_from_its_arrival():
    """Regression (found by fuzz/fuzz_decoder.py): a header that arrived while the decoder was
    waiting for an earlier (false) frame around it had its timeout start only when that frame
    was rejected, and held up the frames behind it for longer than FRAME_TIMEOUT_S."""
    frame = telemetry_frames(1)[0]
    first = false_header(20) + b"\x11" * 5 + false_header(p.MAX_PAYLOAD)  # 19 of its 29 bytes
    decoder = p.StreamDecoder()
    assert decoder.feed(first, 0.0) == []
    # the first false frame is complete and fails its CRC; the second header, inside it, has
    # waited since 0.0
    assert decoder.feed(b"\x22" * 10 + frame, 0.03) == []
    assert decoder.counters.crc_failures == 1
    assert [m.tick for m in decoder.expire(0.051, detailed=0)] == [0]
    assert decoder.counters.frame_timeouts == 1
