"""The compact layout gives everything back: raw fields from the floats, batch times to 1 us,
batches split where a time jumps, long reads, the samples of a full-rate frame at boot."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import mcap.writer
import numpy as np
import pytest
import zstandard
from mcap.records import Chunk
from mcap.stream_reader import StreamReader
from synthetic_bench import NS_PER_TICK, SyntheticSession, emulator_ident

import protocol as p
from bench.sessionfile.format import (
    TELEMETRY_DTYPE,
    check_scaling,
    decode_raw_batch,
    encode_sequences,
    telemetry_raw_fields,
)
from bench.sessionfile.mcapwriter import ZSTD_LEVEL
from bench.sessionfile.reader import read_session
from bench.sessionfile.writer import Recorder
from bench.telemetry import RAW_COLUMNS, Scaling, TelemetryArrays

I16 = np.arange(-(1 << 15), 1 << 15, dtype=np.int64)
SCALING = Scaling.from_ident(emulator_ident())


def test_float32_fields_give_every_int16_raw_value_back() -> None:
    """The floats the recorder writes (TelemetryArrays, then float32) scale back to exactly the
    int16 they came from, for every int16 and every scaled field."""
    raw = {name: np.zeros(len(I16), dtype=np.int64) for name in RAW_COLUMNS}
    for name in ("ref_mdeg", "pot_raw", "load_raw", "u_mv", "current_ma"):
        raw[name] = I16
    eng = TelemetryArrays.from_raw(raw, SCALING)
    rows = np.zeros(len(I16), dtype=TELEMETRY_DTYPE)
    for name in ("ref_deg", "pot_deg", "load_nm"):
        rows[name] = getattr(eng, name)
    rows["u_mv"] = I16  # kept as the protocol's integers
    rows["current_ma"] = I16
    back = telemetry_raw_fields(rows, SCALING)
    for name, values in back.items():
        np.testing.assert_array_equal(values, I16, err_msg=name)


@pytest.mark.parametrize("per_lsb", [0.0, float("inf"), float("nan"), 1e-45, 1e38])
def test_a_scaling_float32_cannot_carry_is_refused(tmp_path: Path, per_lsb: float) -> None:
    bad = dataclasses.replace(SCALING, load_nm_per_lsb=per_lsb)
    with pytest.raises(ValueError, match="load_nm_per_lsb"):
        check_scaling(bad)
    with pytest.raises(ValueError, match="float32 cannot carry"):
        Recorder(tmp_path / "bad.mcap", {}, scaling=bad)
    assert not (tmp_path / "bad.mcap").exists()
    check_scaling(dataclasses.replace(SCALING, pot_deg_per_lsb=0.0147))  # not a power of 2: fine


def test_batch_times_to_1_us_and_split_where_they_jump(tmp_path: Path) -> None:
    """Item times come back within 1 us (the first of each batch exactly), in order; a jump too
    big for an int32 of us (an OBC restart after 40 days) starts a new batch message."""
    rng = np.random.default_rng(7)
    n = 300
    host = 1_760_000_000_123_456_789 + np.cumsum(rng.integers(1, 3_000_000, n))
    log = 40_000 * NS_PER_TICK + np.cumsum(rng.integers(0, 2_000_000, n))
    log[200:] += 7_000_000 * 1_000_000_000  # about 81 days later
    log[250:] -= 6_000 * 1_000_000_000  # and back by 100 min
    reads = [bytes(rng.integers(0, 256, int(k), dtype=np.uint8)) for k in rng.integers(0, 60, n)]
    path = tmp_path / "times.mcap"
    with Recorder(path, {}, scaling=SCALING) as rec:
        for k in range(n):
            rec.write_raw("rx", reads[k], int(log[k]), int(host[k]))
            rec.write_setpoint(p.Setpoint(k, k), k, int(log[k]), int(host[k]))
    session = read_session(path)
    assert session.message_counts["/link/raw_rx"] == 3  # one chunk, split at the two jumps
    rx = session.raw("rx")
    assert [s.data for s in rx] == reads
    for got, want in (
        (np.array([s.log_time_ns for s in rx]), log),
        (np.array([s.host_time_ns for s in rx]), host),
        (session.setpoints().log_time_ns, log),
        (session.setpoints().host_time_ns, host),
    ):
        error = got - want
        assert np.abs(error).max() < 1000
        assert error[0] == error[200] == error[250] == 0  # first item of each batch: exact
    assert session.topics["/link/raw_rx"].item_count == n
    assert session.setpoints().apply_tick.tolist() == list(range(n))


def test_a_read_longer_than_uint16_is_split_into_items(tmp_path: Path) -> None:
    data = bytes(range(256)) * 1000  # 256000 bytes
    with Recorder(tmp_path / "long.mcap", {}, scaling=SCALING) as rec:
        rec.write_raw("tx", data, 5_000, 1_000_000)
        rec.write_raw("tx", b"", 6_000, 1_002_000)
    session = read_session(tmp_path / "long.mcap")
    tx = session.raw("tx")
    assert session.raw_bytes("tx") == data
    assert [len(s.data) for s in tx] == [65535, 65535, 65535, 59395, 0]
    assert {s.log_time_ns for s in tx[:4]} == {5_000} and tx[4].host_time_ns == 1_002_000
    (message,) = session.messages("raw_tx")
    assert message.data["length"].dtype == np.dtype("<u2")


def test_a_malformed_raw_batch_is_refused() -> None:
    good = [
        np.array([2, 1], dtype="<u2"),
        np.zeros(2, dtype="<i4"),
        np.zeros(2, dtype="<i4"),
        np.frombuffer(b"abc", dtype="u1"),
    ]
    assert decode_raw_batch(encode_sequences(good))["data"] == b"abc"
    with pytest.raises(ValueError, match="add up to 4 bytes"):
        decode_raw_batch(encode_sequences([np.array([2, 2], "<u2"), *good[1:]]))
    with pytest.raises(ValueError, match="different lengths"):
        decode_raw_batch(encode_sequences([good[0], np.zeros(1, "<i4"), *good[2:]]))


def test_full_rate_frame_at_boot_keeps_its_early_samples(tmp_path: Path) -> None:
    """At tick 0 a full-rate frame's first samples are at ticks -3..-1: their log time is
    clamped to 0 (MCAP times are unsigned), and the reader counts their ticks back."""
    synthetic = SyntheticSession(0.1, profile="full", tick0=0)
    frames = list(synthetic.frames())
    with Recorder(tmp_path / "boot.mcap", {}, ident=synthetic.ident) as rec:
        for frame in frames:
            rec.write_telemetry(frame.telemetry, frame.host_rx_ns, seq=frame.rx_seq)
    session = read_session(tmp_path / "boot.mcap")
    tel = session.telemetry()
    assert tel.tick[:6].tolist() == [-3, -2, -1, 0, 1, 2]
    assert [m.log_time_ns for m in session.messages("telemetry")][:5] == [0, 0, 0, 0, NS_PER_TICK]
    assert session.telemetry_frames() == [(f.telemetry, f.host_rx_ns, f.rx_seq) for f in frames]
    assert session.gaps() == []


def _chunks(path: Path) -> list[Chunk]:
    with open(path, "rb") as stream:
        return [r for r in StreamReader(stream, emit_chunks=True).records if isinstance(r, Chunk)]


def test_only_the_recorders_chunks_are_compressed_at_level_19(
    tmp_path: Path, standard_session
) -> None:
    """The recorder's Writer compresses at ZSTD_LEVEL; mcap.writer's module and every other
    Writer in the process (here, after the recorder has run) keep mcap's own level."""
    assert mcap.writer.zstandard is zstandard  # left as it is
    chunk = _chunks(standard_session.path)[1]
    content = zstandard.decompress(chunk.data, max_output_size=chunk.uncompressed_size)
    leveled = zstandard.ZstdCompressor(level=ZSTD_LEVEL).compress(content)
    assert chunk.data == leveled
    with open(tmp_path / "plain.mcap", "wb") as stream:
        writer = mcap.writer.Writer(stream)
        writer.start()
        writer.add_message(writer.register_channel("/x", "", 0), 1, content, 1)
        writer.finish()
    (plain,) = _chunks(tmp_path / "plain.mcap")
    inner = zstandard.decompress(plain.data, max_output_size=plain.uncompressed_size)
    assert (
        plain.data
        == zstandard.compress(inner)
        != zstandard.ZstdCompressor(level=19).compress(inner)
    )


def test_a_read_longer_than_uint16_keeps_its_frames(tmp_path: Path) -> None:
    """Its items are pieces of the read itself: its telemetry is recorded, not cut out."""
    encoder = p.FrameEncoder()
    data = b"".join(encoder.encode(p.Telemetry(4 * k, 1, 2, 3, 4, 5, 6, 1, 0)) for k in range(3000))
    with Recorder(tmp_path / "big.mcap", {}, scaling=SCALING) as rec:
        frames = p.StreamDecoder().feed_frames_at(data)
        rec.write_rx(data, 0, 1_000_000, stream_offset=0, frames=frames)
    session = read_session(tmp_path / "big.mcap")
    assert session.raw_bytes("rx") == data and len(session.raw("rx")) == 2
    assert [f for f, _host, _seq in session.telemetry_frames()] == [f[2] for f in frames]
