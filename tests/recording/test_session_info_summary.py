"""``bench info`` from the writer's tally (``bench.sessionfile.summary``): the same answer as
reading the whole file, without decoding the telemetry; and the whole file read wherever the
tally cannot be trusted."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from conftest import Written
from mcap.reader import make_reader
from mcap.writer import Writer
from synthetic_bench import SyntheticSession, drive

from bench.sessionfile import reader
from bench.sessionfile.reader import session_info
from bench.sessionfile.writer import Recorder


def _same(path: Path) -> dict:
    fast = session_info(path)
    assert json.dumps(fast, sort_keys=True) == json.dumps(
        session_info(path, from_summary=False), sort_keys=True
    )
    return fast


def _holes_and_a_restart(path: Path) -> None:
    """Telemetry with holes inside chunks and across their ends (0.75 s chunks: 375 frames),
    then an OBC restart (its tick back near 0), with gaps, events and a fault as the link
    records them."""
    first = SyntheticSession(4.0)
    frames = [f for f in first.frames() if not (100 <= f.index < 103 or 373 <= f.index < 380)]
    again = SyntheticSession(1.0, tick0=800, seed=7)
    with Recorder(path, {"session": {"test": "holes"}}, ident=first.ident) as rec:
        drive(rec, first, frames=frames)
        rec.mark_gap(first.frame_tick(372) * 500_000, first.frame_tick(380) * 500_000, "lost", 4)
        rec.write_event("link_back", "reconnected", first.frame_tick(1999) * 500_000, 1, n=2)
        drive(rec, again, raw=False)  # the new connection: telemetry only


def test_info_of_complete_sessions_comes_from_the_tally(
    standard_session: Written,
    full_session: Written,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    holes = tmp_path / "holes.mcap"
    _holes_and_a_restart(holes)

    def refuse(*_args: object) -> None:
        raise AssertionError("the telemetry was decoded")

    # the reader's look at the telemetry ticks fails: only the tally can answer
    monkeypatch.setattr(reader, "telemetry_holes", refuse)
    monkeypatch.setattr(reader.Session, "_ticks_and_profile", property(refuse))
    standard, full, gappy = (
        session_info(p) for p in (standard_session.path, full_session.path, holes)
    )
    assert standard["faults"] and standard["gaps"] and standard["events"] > 0
    assert full["telemetry"]["profile"] == "full-rate"
    reasons = [g["reason"] for g in gappy["gaps"]]
    assert sum("missing" in r for r in reasons) == 1  # 100-102; 373-379 is the recorded gap
    assert any("went back" in r for r in reasons) and "lost" in reasons


@pytest.mark.parametrize("name", ["standard_session", "full_session"])
def test_the_tally_route_and_the_full_read_agree(name: str, request: pytest.FixtureRequest) -> None:
    written: Written = request.getfixturevalue(name)
    _same(written.path)


def test_a_session_with_holes_and_a_restart_agrees(tmp_path: Path) -> None:
    path = tmp_path / "holes.mcap"
    _holes_and_a_restart(path)
    info = _same(path)
    assert info["telemetry"]["samples"] == 2000 - 10 + 500


def test_a_truncated_session_is_read_whole(standard_session: Written, tmp_path: Path) -> None:
    cut = tmp_path / "cut.mcap"
    data = standard_session.path.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    info = session_info(cut)
    assert info["truncated"] and info["telemetry"]["samples"] > 0
    assert info == session_info(cut, from_summary=False)


def test_a_file_whose_counts_disagree_with_its_tally_is_read_whole(
    standard_session: Written, tmp_path: Path
) -> None:
    """Another tool rewrote the file without some messages but kept the metadata: MCAP's
    statistics then disagree with the tally, and the messages are counted instead."""
    rewritten = tmp_path / "filtered.mcap"
    with open(standard_session.path, "rb") as source, open(rewritten, "wb") as out:
        mcap = make_reader(source)
        writer = Writer(out)
        writer.start(profile="", library="another tool")
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        summary = mcap.get_summary()
        assert summary is not None
        for schema in summary.schemas.values():
            schemas[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
        for channel in summary.channels.values():
            channels[channel.id] = writer.register_channel(
                channel.topic, channel.message_encoding, schemas[channel.schema_id]
            )
        for record in mcap.iter_metadata():
            writer.add_metadata(record.name, record.metadata)
        for i, (_, channel, message) in enumerate(mcap.iter_messages(log_time_order=False)):
            if channel.topic == "/obc/telemetry" and i % 10 == 0:
                continue  # filtered out
            writer.add_message(
                channels[channel.id], message.log_time, message.data, message.publish_time
            )
        writer.finish()
    info = session_info(rewritten)
    full = session_info(standard_session.path)
    assert info["telemetry"]["samples"] < full["telemetry"]["samples"]
    assert info["topics"]["/obc/telemetry"]["messages"] == info["telemetry"]["samples"]
    assert info == session_info(rewritten, from_summary=False)


def test_a_damaged_chunk_is_found_by_the_tally_route(
    standard_session: Written, tmp_path: Path
) -> None:
    """Every chunk's CRC is still checked: a flipped byte inside the data makes the session
    damaged there, as a full read says."""
    damaged = tmp_path / "damaged.mcap"
    shutil.copy(standard_session.path, damaged)
    with open(damaged, "rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None and len(summary.chunk_indexes) > 2
    chunk = summary.chunk_indexes[1]
    data = bytearray(damaged.read_bytes())
    data[chunk.chunk_start_offset + chunk.chunk_length // 2] ^= 0xFF
    damaged.write_bytes(bytes(data))
    info = session_info(damaged)
    assert not info["complete"] and not info["truncated"]
    assert str(chunk.chunk_start_offset) in info["damage"]
    assert [region["start_byte"] for region in info["damaged"]] == [chunk.chunk_start_offset]
    assert info == session_info(damaged, from_summary=False)
