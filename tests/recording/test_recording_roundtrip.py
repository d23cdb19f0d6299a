"""What the Recorder writes comes back exactly: raw fields, engineering units, times, metadata."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from conftest import CONFIG, Written, write_session
from mcap.decoder import DecoderFactory as McapDecoderFactory
from mcap.reader import make_reader
from mcap.writer import Writer
from mcap_ros2.decoder import DecoderFactory
from synthetic_bench import NS_PER_TICK, SyntheticSession

import protocol as p
from bench.errors import RecordingError
from bench.sessionfile.format import (
    TELEMETRY_DTYPE,
    TOPICS,
    decode_raw_batch,
    decode_setpoint_batch,
)
from bench.sessionfile.reader import read_session
from bench.sessionfile.writer import Recorder, close_chunk
from bench.telemetry import Scaling, TelemetryArrays


def test_telemetry_frames_come_back_exactly(standard_session: Written) -> None:
    session = read_session(standard_session.path)
    assert session.complete and not session.truncated and session.damage is None
    frames = session.telemetry_frames()
    expected = [(f.telemetry, f.host_rx_ns, f.rx_seq) for f in standard_session.frames]
    assert frames == expected


def test_telemetry_in_engineering_units_uses_bench_telemetry(standard_session: Written) -> None:
    session = read_session(standard_session.path)
    scaling = Scaling.from_ident(standard_session.synthetic.ident)
    assert session.scaling == scaling
    got = session.telemetry()
    want = TelemetryArrays.from_messages(
        [f.telemetry for f in standard_session.frames],
        scaling,
        [f.host_rx_ns for f in standard_session.frames],
    )
    for name in TelemetryArrays.__dataclass_fields__:
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)
    # and the float32 fields Foxglove plots agree with them
    table = session.telemetry_table()
    for name in ("ref_deg", "pot_deg", "load_nm"):
        np.testing.assert_allclose(table[name], getattr(got, name), rtol=1e-6, atol=1e-6)
    # the encoder-side angle is a display value on a 1/4096 deg grid (the count is exact)
    np.testing.assert_allclose(table["encoder_fin_deg"], got.encoder_fin_deg, atol=0.5 / 4096)
    np.testing.assert_array_equal(table["u_mv"], np.rint(got.u_v * 1000))
    np.testing.assert_array_equal(table["current_ma"], np.rint(got.current_a * 1000))
    assert got.t_s[0] == standard_session.synthetic.tick0 / 2000


def test_full_rate_frames_give_four_rows_at_2_khz(full_session: Written) -> None:
    session = read_session(full_session.path)
    frames = session.telemetry_frames()
    assert frames == [(f.telemetry, f.host_rx_ns, f.rx_seq) for f in full_session.frames]
    tel = session.telemetry()
    assert len(tel) == 4 * len(full_session.frames)
    assert np.all(np.diff(tel.tick) == 1)
    assert tel.tick[-1] == full_session.frames[-1].telemetry.tick
    table = session.telemetry_table()
    assert set(table["profile"].tolist()) == {1}
    assert table["sample_index"][:8].tolist() == [0, 1, 2, 3, 0, 1, 2, 3]


def test_log_time_is_obc_clock_and_publish_time_is_host(standard_session: Written) -> None:
    session = read_session(standard_session.path)
    messages = list(session.messages("/obc/telemetry"))
    for message, frame in zip(messages, standard_session.frames, strict=True):
        assert message.log_time_ns == frame.telemetry.tick * NS_PER_TICK
        assert message.publish_time_ns == frame.host_rx_ns
        assert message.sequence == frame.rx_seq
    # the record carries tick, host time and seq: the payload does not repeat them
    assert set(messages[0].data) == set(TELEMETRY_DTYPE.names)
    assert not {"tick", "host_time_ns", "seq", "motor_deg"} & set(TELEMETRY_DTYPE.names)
    table = session.telemetry_table()
    assert table["host_time_ns"].tolist() == [f.host_rx_ns for f in standard_session.frames]
    assert table["seq"].tolist() == [f.rx_seq for f in standard_session.frames]


def test_setpoints_come_back_exactly(standard_session: Written) -> None:
    sp = read_session(standard_session.path).setpoints()
    frames = standard_session.frames
    assert sp.apply_tick.tolist() == [f.setpoint.apply_tick for f in frames]
    assert sp.ref_mdeg.tolist() == [f.setpoint.ref_mdeg for f in frames]
    assert np.array_equal(sp.ref_deg, sp.ref_mdeg / 1000.0)
    assert sp.seq.tolist() == [f.tx_seq for f in frames]
    assert sp.log_time_ns.tolist() == [f.setpoint_log_ns for f in frames]  # whole us: exact
    host_error = sp.host_time_ns - np.array([f.host_tx_ns for f in frames])
    assert np.abs(host_error).max() < 1000 and np.abs(host_error).max() > 0  # to 1 us
    assert host_error[0] == 0 and (np.diff(sp.host_time_ns) > 0).all()


def test_raw_bytes_of_both_directions_come_back_exactly(standard_session: Written) -> None:
    session = read_session(standard_session.path)
    frames = standard_session.frames
    rx = session.raw("rx")
    assert [s.data for s in rx] == [r for f in frames for r in f.rx_reads]
    assert rx[0].host_time_ns == frames[0].host_rx_ns - 40_000 * (len(frames[0].rx_reads) - 1)
    assert [s.log_time_ns for s in rx] == [f.rx_log_ns for f in frames for _ in f.rx_reads]
    host = [
        f.host_rx_ns - 40_000 * (len(f.rx_reads) - 1 - j)
        for f in frames
        for j in range(len(f.rx_reads))
    ]
    assert np.abs(np.array([s.host_time_ns for s in rx]) - host).max() < 1000
    tx = session.raw_bytes("tx")
    assert tx == b"".join(w for f in frames for w in f.tx_writes)
    decoder = p.StreamDecoder()
    decoded = decoder.feed(session.raw_bytes("rx"))
    assert [m for m in decoded if isinstance(m, p.Telemetry)] == [f.telemetry for f in frames]
    assert decoder.counters.crc_failures == 0 and decoder.counters.bytes_discarded == 0
    info = session.topics["/link/raw_rx"]
    assert info.item_count == len(rx) and info.byte_count == sum(len(s.data) for s in rx)


def test_events_faults_gaps_and_replies(standard_session: Written) -> None:
    session = read_session(standard_session.path)
    events = session.events()
    assert [(e.kind, e.text) for e in events] == [
        ("note", "operator says hello"),
        ("gap", "link lost"),
    ]
    assert events[0].fields == {"step": 1}
    end_tick = standard_session.synthetic.frame_tick(len(standard_session.frames) - 1)
    (fault,) = session.faults()
    assert (fault.tick, fault.code_name, fault.detail) == (end_tick, "WATCHDOG", 120)
    assert fault.log_time_ns == end_tick * NS_PER_TICK
    (gap,) = session.gaps()
    assert (gap.source, gap.reason) == ("recorded", "link lost")
    assert gap.duration_s == pytest.approx(0.1)
    replies = [m.data for m in session.messages("/obc/replies")]
    assert [(r["type"], r["cmd_name"]) for r in replies] == [("ACK", "ARM"), ("NAK", "SETPOINT")]
    assert replies[1]["code_name"] == "BUSY" and replies[0]["seq"] == 40
    (config,) = [m.data for m in session.messages("config")]
    assert p.ConfigReport(*(config[f] for f in p.ConfigReport._fields)) == CONFIG
    (ident,) = [m.data for m in session.messages("ident")]
    assert ident["firmware"] == "SYNTH 1.2.3"
    (command,) = [m.data for m in session.messages("commands")]
    assert command == {
        "name": "ARM",
        "seq": 3,
        "host_time_ns": command["host_time_ns"],
        "fields": {},
    }


def test_metadata_at_start_and_end(standard_session: Written) -> None:
    meta = read_session(standard_session.path).metadata
    assert meta["session"] == {
        "operator_note": "round trip",
        "emulated": "true",
        "campaign": "test",
    }
    assert meta["config_start"]["config_hash"] == f"{CONFIG.config_hash:08x}"
    assert meta["config_end"]["config_hash"] == f"{CONFIG.config_hash:08x}"
    assert meta["obc_ident"]["firmware_name"] == "SYNTH"
    assert meta["scaling"]["pot_deg_per_lsb"] == repr(60.0 / 4096.0)
    assert meta["recording"]["format"] == "afc-bench-session"
    assert meta["counters_end"] == {"frames": str(len(standard_session.frames))}
    messages = json.loads(meta["recording_end"]["messages"])
    assert messages["telemetry"] == len(standard_session.frames)


class JsonDecoderFactory(McapDecoderFactory):
    def decoder_for(self, message_encoding, schema):
        return json.loads if message_encoding == "json" else None


def test_file_is_indexed_and_foxglove_schemas_decode(standard_session: Written) -> None:
    """The mcap indexed reader opens it, and the ros2msg schemas decode the hand-made CDR."""
    with open(standard_session.path, "rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory(), JsonDecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes
        counts = summary.statistics.channel_message_counts
        topics = {c.id: c.topic for c in summary.channels.values()}
        assert counts[next(i for i, t in topics.items() if t == "/obc/telemetry")] == 2000
        decoded = {}
        for schema, channel, message, ros in reader.iter_decoded_messages():
            if schema.encoding == "ros2msg":
                decoded.setdefault(channel.topic, (message, ros))
            else:
                assert isinstance(ros, dict) and "host_time_ns" in ros
    # about 0.75 s per chunk (closed by telemetry time when written faster than real time)
    assert 5 <= len(summary.chunk_indexes) <= 7
    message, ros = decoded["/obc/telemetry"]
    row = np.frombuffer(message.data, dtype=TELEMETRY_DTYPE, offset=4)[0]
    for name in TELEMETRY_DTYPE.names:
        assert getattr(ros, name) == pytest.approx(row[name].item()), name
    message, ros = decoded["/bench/setpoints"]
    batch = decode_setpoint_batch(message.data)
    for name in ("apply_tick", "ref_mdeg", "seq", "log_time_delta_us", "host_time_delta_us"):
        assert list(getattr(ros, name)) == batch[name].tolist(), name
    message, ros = decoded["/link/raw_tx"]
    batch = decode_raw_batch(message.data)
    assert bytes(ros.data) == batch["data"] and list(ros.length) == batch["length"].tolist()
    assert list(ros.host_time_delta_us) == batch["host_time_delta_us"].tolist()


def test_every_topic_has_a_schema_and_json_schemas_are_json() -> None:
    assert len({t.topic for t in TOPICS.values()}) == len(TOPICS)
    for topic in TOPICS.values():
        if topic.schema_encoding == "jsonschema":
            assert json.loads(topic.schema)["type"] == "object"
        else:
            assert topic.schema_encoding == "ros2msg" and topic.message_encoding == "cdr"


def test_tick_wrap_is_unwrapped(tmp_path) -> None:
    synthetic = SyntheticSession(1.0, tick0=(1 << 32) - 1000)
    written = write_session(tmp_path / "wrap.mcap", synthetic, extras=False)
    session = read_session(written.path)
    tel = session.telemetry()
    assert np.all(np.diff(tel.tick) == 4) and tel.tick[-1] > 1 << 32
    log_times = [m.log_time_ns for m in session.messages("telemetry")]
    assert log_times == sorted(log_times) and log_times[-1] == int(tel.tick[-1]) * NS_PER_TICK
    assert session.gaps() == []


def test_missing_telemetry_shows_as_a_gap(tmp_path) -> None:
    synthetic = SyntheticSession(1.0)
    with Recorder(tmp_path / "gap.mcap", {}, ident=synthetic.ident) as rec:
        for k, frame in enumerate(synthetic.frames()):
            if not 100 <= k < 110:
                rec.write_telemetry(frame.telemetry, frame.host_rx_ns)
    (gap,) = read_session(tmp_path / "gap.mcap").gaps()
    assert gap.source == "telemetry" and gap.reason == "10 telemetry sample(s) missing"
    assert gap.start_log_time_ns == synthetic.frame_tick(99) * NS_PER_TICK
    assert gap.duration_s == pytest.approx(0.022)


def test_a_recorded_gap_is_widened_to_the_missing_ticks(tmp_path) -> None:
    synthetic = SyntheticSession(1.0)
    with Recorder(tmp_path / "gap.mcap", {}, ident=synthetic.ident) as rec:
        for k, frame in enumerate(synthetic.frames()):
            if k == 200:  # the link marks the loss when it notices it, with no duration
                lost_at = synthetic.frame_tick(199) * NS_PER_TICK
                rec.mark_gap(lost_at, lost_at, "link lost: port vanished", 1)
            if not 200 <= k < 300:
                rec.write_telemetry(frame.telemetry, frame.host_rx_ns)
        restart = p.Telemetry(8, 0, 0, 0, 0, 0, 0, p.ObcState.DISARMED, 0)
        rec.write_telemetry(restart, frame.host_rx_ns + 1)
    second, first = read_session(tmp_path / "gap.mcap").gaps()  # sorted by start: 8 first
    assert (first.source, first.reason) == ("recorded", "link lost: port vanished")
    assert first.start_log_time_ns == synthetic.frame_tick(199) * NS_PER_TICK
    assert first.end_log_time_ns == synthetic.frame_tick(300) * NS_PER_TICK
    assert second.source == "telemetry" and "went back" in second.reason
    assert second.start_log_time_ns == second.end_log_time_ns == 8 * NS_PER_TICK


def test_an_unclosed_recorder_is_finished_at_exit(tmp_path) -> None:
    path = tmp_path / "unclosed.mcap"
    code = (
        "import sys; sys.path.insert(0, sys.argv[2])\n"
        "from synthetic_bench import SyntheticSession\n"
        "from bench.sessionfile.writer import Recorder\n"
        "s = SyntheticSession(0.5)\n"
        "rec = Recorder(sys.argv[1], {}, ident=s.ident)\n"
        "for f in s.frames(): rec.write_telemetry(f.telemetry, f.host_rx_ns)\n"
    )
    here = Path(__file__).resolve().parent
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(here.parents[1]), os.environ.get("PYTHONPATH", "")]),
    }
    subprocess.run(
        [sys.executable, "-c", code, str(path), str(here)], check=True, env=env, timeout=60
    )
    session = read_session(path)
    assert session.complete and len(session.telemetry()) == 250


def test_writes_only_enqueue(tmp_path, monkeypatch) -> None:
    """The write_* calls never wait for the disk: with the writer thread held at its first chunk,
    ten seconds of telemetry are still taken (queued), and all of it reaches the file once the
    writer goes on. (Their speed is benchmarks/recorder.py's, not a timed test's.)"""
    synthetic = SyntheticSession(10.0)
    frames = list(synthetic.frames())
    held, release = threading.Event(), threading.Event()
    write_chunk = Recorder._write_chunk

    def held_write_chunk(self: Recorder) -> None:
        held.set()
        release.wait(30)
        write_chunk(self)

    monkeypatch.setattr(Recorder, "_write_chunk", held_write_chunk)
    with Recorder(tmp_path / "held.mcap", {}, ident=synthetic.ident) as rec:
        rec.write_telemetry(frames[0].telemetry, frames[0].host_rx_ns)
        assert held.wait(30), "the writer never wrote its first chunk"
        for frame in frames[1:]:  # the writer thread is held: these can only be queued
            rec.write_telemetry(frame.telemetry, frame.host_rx_ns)
        assert rec.backlog == len(frames) - 1
        release.set()
    assert len(read_session(tmp_path / "held.mcap").telemetry()) == len(frames)


def test_scaling_is_required(tmp_path) -> None:
    with pytest.raises(ValueError, match="scaling"):
        Recorder(tmp_path / "x.mcap", {"session": {}})
    assert not (tmp_path / "x.mcap").exists()


def test_scaling_from_ident_metadata(tmp_path) -> None:
    synthetic = SyntheticSession(0.2)
    ident = {
        name: str(getattr(synthetic.ident, name))
        for name in ("tick_rate_hz", "encoder_counts_per_rev", "gear_model", "max_current_ma")
    } | {
        name: repr(getattr(synthetic.ident, name))
        for name in ("gear_ratio", "pot_deg_per_lsb", "load_nm_per_lsb")
    }
    with Recorder(tmp_path / "s.mcap", {"obc_ident": ident}) as rec:
        assert rec.scaling == Scaling.from_ident(synthetic.ident)


def test_existing_file_and_missing_directory_are_recording_errors(tmp_path) -> None:
    synthetic = SyntheticSession(0.1)
    existing = tmp_path / "exists.mcap"
    existing.write_bytes(b"keep me")
    with pytest.raises(RecordingError, match="exists") as info:
        Recorder(existing, {}, ident=synthetic.ident)
    assert info.value.errno is not None and existing.read_bytes() == b"keep me"
    with pytest.raises(RecordingError, match="cannot create"):
        Recorder(tmp_path / "no" / "such" / "dir.mcap", {}, ident=synthetic.ident)


def test_close_is_idempotent_and_writing_after_close_raises(tmp_path) -> None:
    synthetic = SyntheticSession(0.1)
    rec = Recorder(tmp_path / "c.mcap", {}, ident=synthetic.ident)
    rec.close()
    rec.close()
    assert rec.closed
    with pytest.raises(RecordingError, match="closed"):
        rec.write_event("note", "late", 0, 0)
    assert read_session(tmp_path / "c.mcap").complete


def test_bad_arguments_raise_in_the_callers_thread(tmp_path) -> None:
    synthetic = SyntheticSession(0.1)
    with Recorder(tmp_path / "b.mcap", {}, ident=synthetic.ident) as rec:
        with pytest.raises(ValueError, match="direction"):
            rec.write_raw("up", b"x", 0, 0)
        with pytest.raises(ValueError, match=">= 0"):
            rec.write_event("note", "x", -1, 0)
        with pytest.raises(TypeError):
            rec.write_telemetry(p.Status(0, 0, 0, 0), 0)
        with pytest.raises(ValueError, match="before it starts"):
            rec.mark_gap(10, 5, "backwards")
        rec.write_health({"latency_ms": float("nan"), "clock": np.float64(1.5)}, 0, 1)
    (health,) = [m.data for m in read_session(tmp_path / "b.mcap").messages("health")]
    assert health == {"latency_ms": None, "clock": 1.5, "host_time_ns": 1}


def test_close_chunk_writes_the_open_chunk(tmp_path) -> None:
    path = tmp_path / "chunk.mcap"
    with open(path, "wb") as stream:
        writer = Writer(stream, chunk_size=1 << 30)
        writer.start()
        channel = writer.register_channel("/x", "json", 0)
        writer.add_message(channel, 1, b"{}", 1)
        before = path.stat().st_size
        close_chunk(writer)
        assert path.stat().st_size > before
        session = read_session(path)  # the file on disk so far: header + one chunk
        assert session.truncated and session.message_counts == {"/x": 1}
        writer.finish()


def test_a_session_that_starts_at_tick_0_spans_from_0(tmp_path) -> None:
    """A log time of 0 (the OBC's first tick) is a time: ``bench info`` once reported such a
    session a second short, its start taken from the next topic."""
    synthetic = SyntheticSession(1.0, tick0=0)
    with Recorder(tmp_path / "zero.mcap", {}, ident=synthetic.ident) as rec:
        for frame in synthetic.frames():
            rec.write_telemetry(frame.telemetry, frame.host_rx_ns)
    session = read_session(tmp_path / "zero.mcap")
    first, last = session.time_range
    assert first == 0
    assert last == synthetic.frame_tick(len(list(synthetic.frames())) - 1) * NS_PER_TICK
