"""The link hands its sink each read with the frames decoded from it, and a failing sink stops
the recording, never the reader (no OBC: a fake port under the reader thread)."""

from __future__ import annotations

import collections
import itertools
import sys
import threading
import time
from pathlib import Path
from typing import Any

import serial

import protocol as p
from bench.link import Link

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recording"))
from synthetic_bench import emulator_ident

from bench.sessionfile.reader import read_session
from bench.sessionfile.writer import Recorder


class FakePort:
    """Hands out the given reads, then nothing; raises on read once ``fail`` is set."""

    def __init__(self, reads: list[bytes]) -> None:
        self.reads = collections.deque(reads)
        self.fail = False

    @property
    def in_waiting(self) -> int:
        return len(self.reads[0]) if self.reads else 0

    def read(self, size: int) -> bytes:
        if self.fail:
            raise serial.SerialException("device reports readiness to read but returned no data")
        if not self.reads:
            time.sleep(0.005)
            return b""
        return self.reads.popleft()

    def write(self, data: bytes) -> int:
        return len(data)

    def close(self) -> None:
        pass


class Sink:
    """Keeps what the link hands over; ``fail_on`` names a method that raises."""

    def __init__(self, fail_on: str = "") -> None:
        self.calls: list[tuple[str, tuple[Any, ...], dict[str, Any]]] = []
        self.fail_on = fail_on

    def __getattr__(self, name: str) -> Any:
        def call(*args: Any, **kwargs: Any) -> None:
            self.calls.append((name, args, kwargs))
            if name == self.fail_on:
                raise OSError(f"{name} failed")

        return call


def _reading(
    port: FakePort, sink: Any, *, reconnect: bool = False
) -> tuple[Link, threading.Thread]:
    link = Link("fake", sink=sink, reconnect=reconnect)
    link._serial = port  # type: ignore[assignment]
    link.connected = True
    reader = threading.Thread(target=link._reader, daemon=True)
    reader.start()
    return link, reader


def _wait(condition: Any, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.005)


def _stream() -> tuple[list[bytes], list[p.Telemetry]]:
    encoder = p.FrameEncoder(first_seq=500)
    telemetry = [p.Telemetry(1000 + 4 * k, k, 3 * k, -k, 2, 5, 7, 1, 0) for k in range(20)]
    data = b"\x00noise" + b"".join(encoder.encode(m) for m in telemetry)
    data += encoder.encode(p.Status(1100, 1, 0, 0))
    cuts = [0, 3, 20, 45, 100, 102, 250, len(data)]  # no read of one byte (the link reads on)
    return [data[a:b] for a, b in itertools.pairwise(cuts)], telemetry


def test_the_sink_gets_each_read_with_its_frames() -> None:
    reads, telemetry = _stream()
    sink = Sink()
    link, reader = _reading(FakePort(reads), sink)
    try:
        _wait(lambda: sum(1 for c in sink.calls if c[0] == "write_rx") == len(reads))
        _wait(lambda: any(c[0] == "write_status" for c in sink.calls))
    finally:
        link.close()
        reader.join(2.0)
    rx = [c for c in sink.calls if c[0] == "write_rx"]
    assert [c[1][0] for c in rx] == reads
    offsets = [c[2]["stream_offset"] for c in rx]
    assert offsets == [sum(len(r) for r in reads[:k]) for k in range(len(reads))]
    frames = [f for c in rx for f in c[2]["frames"]]
    assert [f[2] for f in frames if f[1] == p.MsgType.TELEMETRY] == telemetry
    assert all(f[3] < offsets[k] + len(reads[k]) for k, c in enumerate(rx) for f in c[2]["frames"])
    assert not any(c[0] == "write_telemetry" for c in sink.calls)  # in the reads
    assert link.last_tick == telemetry[-1].tick and not reader.is_alive()


def test_the_recorder_keeps_the_reads_and_the_telemetry_the_link_hands_it(tmp_path: Path) -> None:
    reads, telemetry = _stream()
    path = tmp_path / "link.mcap"
    with Recorder(path, {}, ident=emulator_ident()) as recorder:
        link, _ = _reading(FakePort(reads), recorder)
        try:
            _wait(lambda: recorder.items_written["raw_rx"] + recorder.backlog >= len(reads))
            _wait(lambda: link.last_tick == telemetry[-1].tick)
        finally:
            link.close()
    session = read_session(path)
    assert [s.data for s in session.raw("rx")] == reads
    assert [f for f, _host, _seq in session.telemetry_frames()] == telemetry
    assert [seq for _f, _host, seq in session.telemetry_frames()] == list(range(500, 520))


def test_a_failing_sink_stops_the_recording_never_the_reader() -> None:
    """Also the sink call made when the port vanishes (it was unguarded)."""
    reads, _ = _stream()
    port = FakePort(reads)
    sink = Sink(fail_on="write_event")
    link, reader = _reading(port, sink)
    try:
        _wait(lambda: not port.reads)
        port.fail = True
        _wait(lambda: link.sink is None)
        assert isinstance(link.sink_error, OSError) and "write_event failed" in str(link.sink_error)
        time.sleep(0.05)
        assert reader.is_alive() and link.reader_error is None
        assert link.disconnects == 1
    finally:
        link.close()
    assert [c[1][0] for c in sink.calls if c[0] == "write_event"] == ["link_lost"]
