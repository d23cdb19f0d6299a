"""Format 3 keeps the raw link bytes of both directions byte-exactly without storing twice what
the telemetry and setpoint records re-create: property-style checks on random streams split into
random reads, split by the recorder's own code (``bench.sessionfile.encode.split_read``) as the
link hands them over (``Recorder.write_rx``: each read with the frames decoded from it)."""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer
from synthetic_bench import emulator_ident

import protocol as p
from bench.sessionfile.encode import ReadSplit, split_read
from bench.sessionfile.reader import read_session
from bench.sessionfile.writer import Recorder

IDENT = emulator_ident()
HOST0 = 1_760_000_000_000_000_123


def _i16(rng: random.Random) -> int:
    return rng.randint(-(1 << 15), (1 << 15) - 1)


def _sample(rng: random.Random) -> p.TelemetrySample:
    return p.TelemetrySample(
        _i16(rng),
        rng.randint(-100_000, 100_000),  # beyond, the gear model overflows (no matter)
        _i16(rng),
        _i16(rng),
        _i16(rng),
        _i16(rng),
        rng.randint(0, 255),
    )


class _Stream:
    """A random OBC -> PC byte stream: telemetry of both profiles, frames of a newer minor
    version (longer payloads), corrupted frames, line noise, other and unknown message types."""

    def __init__(self, rng: random.Random) -> None:
        self.rng = rng
        self.seq = rng.randint(0, 0xFFFF)
        self.tick = rng.randint(0, 1 << 32)
        self.data = bytearray()

    def _frame(self, msg_type: int, payload: bytes) -> bytes:
        frame = p.encode_frame(msg_type, self.seq, payload)
        self.seq = (self.seq + 1) & 0xFFFF
        return frame

    def telemetry(self) -> p.Telemetry | p.TelemetryFull:
        rng = self.rng
        self.tick = (self.tick + 4) & 0xFFFFFFFF
        if rng.random() < 0.5:
            s = _sample(rng)
            return p.Telemetry(self.tick, s[0], *s[1:6], rng.randint(0, 255), s[6])
        return p.TelemetryFull(
            self.tick, rng.randint(0, 255), tuple(_sample(rng) for _ in range(4))
        )

    def add(self) -> None:
        rng = self.rng
        kind = rng.random()
        if kind < 0.55:
            msg = self.telemetry()
            self.data += self._frame(msg.TYPE, msg.payload())
        elif kind < 0.62:  # a newer minor version: a longer payload, kept raw
            msg = self.telemetry()
            extra = bytes(rng.randrange(256) for _ in range(rng.randint(1, 20)))
            self.data += self._frame(msg.TYPE, msg.payload() + extra)
        elif kind < 0.68:  # too short for its layout: malformed
            self.data += self._frame(p.MsgType.TELEMETRY, b"\x01\x02\x03")
        elif kind < 0.76:  # a corrupted telemetry frame
            msg = self.telemetry()
            frame = bytearray(self._frame(msg.TYPE, msg.payload()))
            frame[rng.randrange(2, len(frame))] ^= 1 << rng.randrange(8)
            self.data += frame
        elif kind < 0.84:  # other messages, known and unknown
            msg = rng.choice(
                [
                    p.Status(self.tick, 1, 0, 0),
                    p.LinkCounters(self.tick, *range(11)),
                    p.Ack(p.MsgType.ARM, 0, 3),
                ]
            )
            self.data += self._frame(msg.TYPE, msg.payload())
            if rng.random() < 0.3:
                self.data += self._frame(0x7E, bytes(rng.randint(0, 30)))
        elif kind < 0.92:  # line noise, with false syncs
            noise = bytearray(rng.randrange(256) for _ in range(rng.randint(1, 40)))
            if rng.random() < 0.5 and len(noise) > 2:
                at = rng.randrange(len(noise) - 1)
                noise[at : at + 2] = p.SYNC
            self.data += noise
        else:  # a cut frame (the OBC restarted mid-frame)
            msg = self.telemetry()
            frame = self._frame(msg.TYPE, msg.payload())
            self.data += frame[: rng.randrange(1, len(frame))]


def _reads(data: bytes, rng: random.Random) -> list[bytes]:
    out, pos = [], 0
    while pos < len(data):
        size = rng.choice([1, 2, 5, 11, 29, 40, 74, 100, 300, rng.randint(1, 4096)])
        out.append(data[pos : pos + size])
        pos += size
    return out


def _split(decoder: p.StreamDecoder, data: bytes) -> ReadSplit:
    offset = decoder.bytes_fed
    return split_read(data, offset, decoder.feed_frames_at(data))


def _record(path: Path, reads: list[bytes], *, chunk_interval_s: float = 0.75) -> list[int]:
    """Record ``reads`` as ``Link._read_loop`` does; returns each read's host time."""
    decoder = p.StreamDecoder()
    hosts = []
    with Recorder(path, {}, ident=IDENT, chunk_interval_s=chunk_interval_s) as rec:
        for k, data in enumerate(reads):
            host = HOST0 + 137_777 * k + (k * 7919) % 1000  # not on a whole us
            log = 20_000_000 + 1_000_000 * k
            offset = decoder.bytes_fed
            frames = decoder.feed_frames_at(data)
            rec.write_rx(data, log, host, stream_offset=offset, frames=frames)
            hosts.append(host)
    return hosts


@pytest.mark.parametrize("seed", range(12))
def test_random_rx_stream_comes_back_byte_exactly(tmp_path: Path, seed: int) -> None:
    rng = random.Random(seed)
    stream = _Stream(rng)
    for _ in range(400):
        stream.add()
    data = bytes(stream.data)
    reads = _reads(data, rng)
    path = tmp_path / "rx.mcap"
    hosts = _record(path, reads, chunk_interval_s=rng.choice([0.001, 0.75]))
    session = read_session(path)
    rx = session.raw("rx")
    assert session.raw_incomplete == 0
    assert [s.data for s in rx] == reads
    assert session.raw_bytes("rx") == data
    got = np.array([s.host_time_ns for s in rx])
    assert np.abs(got - np.array(hosts)).max() < 1000
    stored = sum(info.byte_count for t, info in session.topics.items() if t == "/link/raw_rx")
    assert stored == len(data)
    # the telemetry frames that ended in a read give its host time exactly
    decoder = p.StreamDecoder()
    exact = [bool(_split(decoder, r).rebuilt) for r in reads]
    assert any(exact)
    assert all(g == h for g, h, e in zip(got.tolist(), hosts, exact, strict=True) if e)


def test_a_frame_split_at_every_boundary_comes_back(tmp_path: Path) -> None:
    stream = _Stream(random.Random(99))
    stream.data += b"\xa5noise\xa5"
    first = stream.telemetry()
    stream.data += stream._frame(first.TYPE, first.payload())
    start = len(stream.data)
    msg = p.TelemetryFull(77, 1, tuple(_sample(stream.rng) for _ in range(4)))
    stream.data += stream._frame(msg.TYPE, msg.payload())
    end = len(stream.data)
    follow = stream.telemetry()
    stream.data += stream._frame(follow.TYPE, follow.payload())
    data = bytes(stream.data)
    for cut in range(start, end + 1):
        for second in sorted({cut, min(cut + 3, end)}):
            reads = [data[:cut], data[cut:second], data[second:]]
            reads = [r for r in reads if r]
            path = tmp_path / f"split_{cut}_{second}.mcap"
            _record(path, reads)
            session = read_session(path)
            assert [s.data for s in session.raw("rx")] == reads, (cut, second)
            stored = session.topics["/link/raw_rx"]
            assert stored.byte_count == len(data)


def test_reads_leave_out_the_rebuilt_frames(tmp_path: Path) -> None:
    """What is stored: of a clean telemetry stream, nothing but the per-read lengths."""
    stream = _Stream(random.Random(5))
    frames = []
    for _ in range(50):
        msg = stream.telemetry()
        frames.append(stream._frame(msg.TYPE, msg.payload()))
    _record(tmp_path / "clean.mcap", frames)
    session = read_session(tmp_path / "clean.mcap")
    (message,) = session.messages("raw_rx")
    assert message.data["data"] == b"" and message.data["stored"].tolist() == [0] * 50
    assert [s.data for s in session.raw("rx")] == frames


def test_a_read_whose_telemetry_is_lost_is_left_out(tmp_path: Path) -> None:
    stream = _Stream(random.Random(6))
    msg = stream.telemetry()
    frame = stream._frame(msg.TYPE, msg.payload())
    decoder = p.StreamDecoder()
    with Recorder(tmp_path / "whole.mcap", {}, ident=IDENT) as rec:
        data = b"xy" + frame
        rec.write_rx(data, 0, HOST0, stream_offset=0, frames=decoder.feed_frames_at(data))
        rec.write_raw("rx", b"tail", 0, HOST0 + 1000)  # a whole read, after the first
    # the same file without its telemetry message (as if its chunk had been lost)
    with open(tmp_path / "whole.mcap", "rb") as source, open(tmp_path / "lost.mcap", "wb") as out:
        writer = Writer(out)
        writer.start()
        channels: dict[int, int] = {}
        for schema, channel, message in make_reader(source).iter_messages():
            if channel.topic == "/obc/telemetry":
                continue
            if channel.id not in channels:
                schema_id = writer.register_schema(schema.name, schema.encoding, schema.data)
                channels[channel.id] = writer.register_channel(
                    channel.topic, channel.message_encoding, schema_id, channel.metadata
                )
            writer.add_message(
                channels[channel.id], message.log_time, message.data, message.publish_time
            )
        writer.finish()
    assert [s.data for s in read_session(tmp_path / "whole.mcap").raw("rx")] == [data, b"tail"]
    session = read_session(tmp_path / "lost.mcap")
    assert [s.data for s in session.raw("rx")] == [b"tail"]
    assert session.raw_incomplete == 1


def test_tx_stream_is_rebuilt_from_setpoints_and_the_other_frames(tmp_path: Path) -> None:
    """``Link.send`` records SETPOINT frames only as setpoints: the stream comes back with the
    stored frames merged in by host time, ties (the same microsecond) by sequence number, also
    across the wrap of the sequence counter."""
    rng = random.Random(3)
    encoder = p.FrameEncoder(first_seq=65_500)
    writes: list[tuple[bytes, int]] = []
    host = HOST0
    with Recorder(tmp_path / "tx.mcap", {}, ident=IDENT) as rec:
        for k in range(400):
            host += rng.choice([0, 0, 1, 500, 999, 1000, 20_000])
            if rng.random() < 0.7:
                msg: object = p.Setpoint(k * 4, rng.randint(-10_000, 10_000))
            elif rng.random() < 0.5:
                msg = p.Heartbeat(k, 0)
            else:
                msg = p.Arm()
            frame = encoder.encode(msg)
            seq = encoder.last_seq
            if isinstance(msg, p.Setpoint):
                rec.write_setpoint(msg, seq, 1000 * k, host)
            else:
                rec.write_raw("tx", frame, 1000 * k, host)
            writes.append((frame, host))
    session = read_session(tmp_path / "tx.mcap")
    tx = session.raw("tx")
    assert [s.data for s in tx] == [w for w, _ in writes]
    assert session.raw_bytes("tx") == b"".join(w for w, _ in writes)
    assert np.abs(np.array([s.host_time_ns for s in tx]) - [h for _, h in writes]).max() < 1000


def test_decoder_reports_stream_offsets_and_payload_lengths() -> None:
    encoder = p.FrameEncoder()
    tel = p.Telemetry(1, 2, 3, 4, 5, 6, 7, 1, 0)
    a = encoder.encode(tel)
    b = p.encode_frame(p.MsgType.TELEMETRY, 9, tel.payload() + b"new")
    data = b"\x00\xa5" + a + b"zz" + b
    decoder = p.StreamDecoder()
    out = []
    for k in range(0, len(data), 3):
        assert decoder.bytes_fed == k
        out += decoder.feed_frames_at(data[k : k + 3])
    assert [(o[0], o[3], o[4]) for o in out] == [(0, 2, 20), (9, 2 + len(a) + 2, 23)]
    assert out[1][2] == tel
