"""The link engine's parts that need no OBC: the telemetry ring, errors across the process
boundary, the host stall monitor and the setpoint lead it drives, the GC policy, and the rule
that no DISARM is ever written after an ESTOP."""

from __future__ import annotations

import gc
import random
import sys
import threading
import time
from pathlib import Path

import pytest

import protocol as p
from bench.engine import realtime
from bench.engine.ipc import RemoteError
from bench.engine.realtime import RealtimePolicy
from bench.engine.ring import ROW_COLUMNS, TelemetryRing, create_ring_file
from bench.engine.server import Engine, EngineOptions
from bench.errors import (
    CommandRefusedError,
    EngineError,
    LinkTimeoutError,
    ObcRestartedError,
    SetpointLimitError,
)
from bench.health import ClockEstimator, HostStallMonitor
from bench.streaming import MAX_LEAD_TICKS, LeadPolicy, StopRequest


def telemetry(tick: int, ref_mdeg: int = 0) -> p.Telemetry:
    return p.Telemetry(tick, ref_mdeg, 5, 6, 7, 8, 9, p.ObcState.ARMED, 0x10)


@pytest.fixture
def ring(tmp_path: Path):
    path = create_ring_file(capacity=100)
    writer, reader = TelemetryRing(path), TelemetryRing(path)
    path.unlink()  # both have it mapped: nothing is left behind
    yield writer, reader
    writer.close()
    reader.close()


def test_the_ring_hands_over_every_sample_in_order(ring):
    writer, reader = ring
    cursor, rows = reader.read_since(0)
    assert cursor == 0 and rows.shape == (0, len(ROW_COLUMNS)) and reader.last_tick == -1
    for k in range(10):
        writer.write_frame(telemetry(4 * k, k), host_ns=1000 + k)
    cursor, rows = reader.read_since(0)
    columns = TelemetryRing.columns(rows)
    assert cursor == 10 and reader.last_tick == 36 and reader.frames_written == 10
    assert columns["tick"].tolist() == [4 * k for k in range(10)]
    assert columns["ref_mdeg"].tolist() == list(range(10))
    assert columns["host_time_ns"].tolist() == [1000 + k for k in range(10)]
    assert rows[0].tolist()[:9] == list(telemetry(0))
    cursor, rows = reader.read_since(cursor)
    assert cursor == 10 and len(rows) == 0


def test_a_full_rate_frame_gives_its_four_samples(ring):
    writer, reader = ring
    samples = tuple(p.TelemetrySample(100 * k, k, 0, 0, 0, 0, 0) for k in range(4))
    writer.write_frame(p.TelemetryFull(7, int(p.ObcState.DISARMED), samples), host_ns=5)
    _cursor, rows = reader.read_since(0)
    columns = TelemetryRing.columns(rows)
    assert columns["tick"].tolist() == [4, 5, 6, 7]
    assert columns["ref_mdeg"].tolist() == [0, 100, 200, 300]


def test_a_reader_lapped_by_the_writer_keeps_the_newest_rows_only(ring):
    writer, reader = ring
    for k in range(250):
        writer.write_frame(telemetry(4 * k), host_ns=k)
    cursor, rows = reader.read_since(0)
    assert cursor == 250 and len(rows) == 100  # the capacity
    assert TelemetryRing.columns(rows)["host_time_ns"].tolist() == list(range(150, 250))


def test_the_ring_carries_the_obc_epoch_and_the_time_elapsed(ring):
    writer, reader = ring
    writer.set_counters(epoch=2, obc_ticks_elapsed=12_345)
    assert (reader.epoch, reader.obc_ticks_elapsed) == (2, 12_345)


def test_a_file_that_is_not_a_ring_is_refused(tmp_path):
    path = tmp_path / "other"
    path.write_bytes(b"\0" * 4096)
    with pytest.raises(ValueError, match="not a telemetry ring"):
        TelemetryRing(path)


@pytest.mark.parametrize(
    "error",
    [
        CommandRefusedError("the OBC refused CONFIG: bad_config (detail 4)", 3, 4),
        SetpointLimitError("too far", limit="fin", value=12.0, limit_value=10.0, excess=2.0),
        LinkTimeoutError("no answer"),
        ObcRestartedError("the OBC restarted"),
        ValueError("plain"),
    ],
)
def test_errors_cross_the_process_boundary_as_their_own_class(error):
    again = RemoteError.of(error).exception()
    assert type(again) is type(error) and str(again) == str(error)
    assert vars(again) == vars(error)  # code, detail, limit, ... come along


def test_an_error_of_a_class_the_client_cannot_import_stays_readable():
    again = RemoteError("elsewhere.module", "Oops", "it broke", {}).exception()
    assert isinstance(again, EngineError) and "Oops: it broke" in str(again)


def test_the_stall_monitor_keeps_the_recent_worst_and_the_worst_ever():
    monitor = HostStallMonitor(window_s=10.0)
    now = time.monotonic()
    monitor.record(0.030, now - 20)  # outside the window
    monitor.record(0.012, now - 1)
    assert monitor.recent_worst_s() == pytest.approx(0.012)
    assert monitor.worst_s == pytest.approx(0.030)
    assert monitor.take_period_worst_s() == pytest.approx(0.030)
    assert monitor.take_period_worst_s() == 0.0  # reset by each take


def test_the_stall_monitor_measures_a_thread_that_holds_the_gil():
    monitor = HostStallMonitor(period_s=0.002).start()
    try:
        time.sleep(0.05)
        old = sys.getswitchinterval()
        sys.setswitchinterval(0.2)  # the busy loop below keeps the GIL for up to 200 ms
        try:
            end = time.monotonic() + 0.3
            while time.monotonic() < end:
                pass
        finally:
            sys.setswitchinterval(old)
        time.sleep(0.05)
    finally:
        monitor.stop()
    assert monitor.worst_s > 0.05


def test_the_setpoint_lead_grows_with_host_stalls_within_the_queue_depth():
    monitor = HostStallMonitor()
    policy = LeadPolicy(base_ticks=200, stalls=monitor, ticks_per_s=2000.0)
    assert policy.ticks() == 200  # a quiet host: the base lead (100 ms)
    monitor.record(0.060)  # a 60 ms stall: 1.5 x 60 + 10 = 100 ms, the base still
    assert policy.ticks() == 200
    monitor.record(0.070)  # 1.5 x 70 + 10 = 115 ms
    assert policy.ticks() == 230
    monitor.record(0.5)  # a frozen process: as much as the OBC's queue holds
    assert policy.ticks() == MAX_LEAD_TICKS
    assert LeadPolicy(base_ticks=160).ticks() == 160  # lockstep: fixed


def test_a_stop_request_keeps_its_first_reason_and_an_estop_overrides():
    request = StopRequest()
    assert not request.requested
    request.stop("stopped by the operator")
    request.stop("the terminal UI quit")
    assert request.requested and request.reason == "stopped by the operator"
    assert not request.estop
    request.emergency()
    assert request.estop and request.reason == "E-STOP pressed"


def test_realtime_policy_freezes_and_restores(monkeypatch):
    trims: list[int] = []
    if sys.platform.startswith("linux"):  # glibc's malloc_trim is found there
        assert realtime._MALLOC_TRIM is not None
    monkeypatch.setattr(realtime, "_MALLOC_TRIM", trims.append)
    before = (gc.get_threshold(), sys.getswitchinterval(), gc.get_freeze_count())
    policy = RealtimePolicy(period_s=0.0)
    policy.start()
    try:
        assert gc.get_threshold()[2] > 1_000_000 and gc.get_freeze_count() > 0
        assert sys.getswitchinterval() == pytest.approx(0.001)
        policy.idle()
        assert policy.full_collections == 1
        assert trims == [0]  # the C heap's free pages given back with the full collection
    finally:
        policy.stop()
    assert (gc.get_threshold(), sys.getswitchinterval()) == before[:2]
    assert gc.get_freeze_count() == 0


# ---------------------------------------------------------------------------- E-STOP vs DISARM


class _Pending:
    reply_monotonic_ns = 0

    def __init__(self, name: str) -> None:
        self.name = name


class _WireLog:
    """A link that logs the frames it is asked to write, slowly and in a random order of
    threads, so that a missing lock would show; every request goes out twice more (its
    replies lost on the line), so that a repeated DISARM is checked against the latch too."""

    def __init__(self) -> None:
        self.frames: list[str] = []
        self.lock = threading.Lock()

    def _write(self, name: str) -> None:
        time.sleep(random.uniform(0, 0.0005))
        with self.lock:
            self.frames.append(name)

    def send_request(self, msg: object, _matches: object) -> _Pending:
        self._write(type(msg).__name__)
        return _Pending(type(msg).__name__)

    def await_reply(self, pending: _Pending, *, resend=None, **_options: object) -> None:
        for _repeat in range(2):
            if resend is None:
                self.resend(pending)
            elif not resend():
                break

    def resend(self, pending: _Pending) -> bool:
        self._write(pending.name)
        return True

    def forget(self, _pending: object) -> None:
        pass


class _NoChannel:
    def send(self, _message: object) -> None:
        pass


def test_no_disarm_is_ever_written_after_an_estop():
    """The closing DISARM of a test races the operator's E-STOP: whichever thread runs first,
    the OBC's latch must stay (only the operator's Reset releases it)."""
    from bench.engine.ipc import Request

    for trial in range(200):
        engine = Engine(_NoChannel(), EngineOptions())  # type: ignore[arg-type]
        wire = _WireLog()
        engine.link = wire  # type: ignore[assignment]
        closing = threading.Thread(target=engine._guarded_disarm)
        pressing = threading.Thread(target=engine._estop, args=(Request(trial, "estop"),))
        threads = [closing, pressing] if trial % 2 else [pressing, closing]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
        assert "EStop" in wire.frames
        assert "Disarm" not in wire.frames[wire.frames.index("EStop") :], wire.frames
        assert engine.estop_latched


def test_the_clock_estimate_is_taken_whole_while_the_reader_adds_frames():
    """The link's reader adds (tick, host time) pairs while the health timer (or the final
    summary at Ctrl-C) asks for an estimate: it was once a ValueError ("operands could not be
    broadcast together") when a pair was half added between the two copies."""
    clock = ClockEstimator(tick_rate_hz=2000)
    stop = threading.Event()
    added = threading.Event()  # enough pairs for an estimate (a starved reader may be slow)

    def reader() -> None:
        tick, host_ns = 0, 1_700_000_000_000_000_000
        while not stop.is_set():
            clock.add(tick, host_ns)
            tick, host_ns = tick + 4, host_ns + 2_000_000
            if tick == 4 * 100:
                added.set()

    thread = threading.Thread(target=reader)
    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # the threads interleave as finely as CPython lets them
    thread.start()
    try:
        assert added.wait(30.0), "the reader added no pairs"
        estimates = [clock.estimate() for _ in range(100)]
    finally:
        stop.set()
        thread.join()
        sys.setswitchinterval(interval)
    drifts = [e["clock_drift_ppm"] for e in estimates if e["clock_drift_ppm"] is not None]
    assert drifts and all(abs(d) < 1.0 for d in drifts)  # host and OBC at the same rate


def test_no_room_for_the_telemetry_ring_is_named_and_leaves_no_file(monkeypatch, tmp_path):
    """A full /dev/shm (or a file size limit) was `error: [Errno 27] File too large`, exit 2,
    with the ring file left behind."""
    import errno
    import os

    from bench.engine import ring
    from bench.errors import EngineError

    monkeypatch.setattr(ring.os, "access", lambda *_: False)  # the ring in the temp folder
    monkeypatch.setattr(ring.tempfile, "gettempdir", lambda: str(tmp_path))

    def no_space(fd: int, offset: int, size: int) -> None:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(ring.os, "posix_fallocate", no_space)
    with pytest.raises(EngineError, match=r"telemetry ring \(9\.6 MB\) in .*No space left"):
        ring.create_ring_file()
    assert list(tmp_path.iterdir()) == []
