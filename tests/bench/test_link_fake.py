"""The link (bench/link.py) in process, against the fake OBC of tests/fakes: the handshake,
commands and their replies, timeouts, reconnection, OBC restarts, a failing sink, unknown
messages and values, and the lockstep free-run grants. No pty, no emulator, no fixed sleeps:
the fake answers in the writing thread, sends telemetry when a test asks, and every wait is
bounded."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import pytest
from fakes.fake_port import FakeObc
from fakes.fake_sink import RecordingSink, carries_telemetry

import bench.link as link_module
import protocol as p
from bench.errors import (
    CommandRefusedError,
    LinkError,
    LinkTimeoutError,
    ObcRestartedError,
    ProtocolVersionError,
)
from bench.link import Link

PORT = "fake://obc"
WAIT_S = 2.0


class LinkEvents:
    """The link's ``on_event`` callback: keeps the events, waits (bounded) for one."""

    def __init__(self) -> None:
        self.seen: list[tuple[str, str]] = []
        self._cond = threading.Condition()

    def __call__(self, kind: str, text: str) -> None:
        with self._cond:
            self.seen.append((kind, text))
            self._cond.notify_all()

    def of(self, kind: str) -> list[str]:
        with self._cond:
            return [text for k, text in self.seen if k == kind]

    def wait(self, kind: str, timeout_s: float = WAIT_S, *, count: int = 1) -> str:
        with self._cond:
            if not self._cond.wait_for(lambda: len(self.of(kind)) >= count, timeout_s):
                raise AssertionError(f"no {kind!r} event (x{count}) in {timeout_s} s: {self.seen}")
            return self.of(kind)[count - 1]


@pytest.fixture
def connect(monkeypatch) -> Iterator[Callable[..., Link]]:
    """``connect(obc, **link_options)``: a Link opened on the fake OBC (its events in
    ``link.on_event``), closed at the end of the test. Reconnect attempts every 10 ms."""
    monkeypatch.setattr(link_module, "RECONNECT_PERIOD_S", 0.01)
    links: list[Link] = []

    def make(obc: FakeObc, **options: Any) -> Link:
        link = Link(PORT, port_opener=obc.open, on_event=LinkEvents(), **options)
        links.append(link)
        return link.open()

    yield make
    for link in links:
        link.close()


@pytest.fixture
def pool() -> Iterator[ThreadPoolExecutor]:
    with ThreadPoolExecutor(2) as executor:
        yield executor


def eventually(condition: Callable[[], bool], timeout_s: float = WAIT_S) -> None:
    """Poll ``condition`` (on state that no single event tells) for at most ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "condition not met in time"
        time.sleep(0.005)


def events(link: Link) -> LinkEvents:
    assert isinstance(link.on_event, LinkEvents)
    return link.on_event


# ---------------------------------------------------------------------------- handshake


def test_the_handshake_reads_the_ident_and_the_configuration_then_heartbeats_flow(connect):
    obc = FakeObc(
        config=p.Config(controller=p.ControllerKind.MPID, kp_v_per_deg=1.25),
        tick_rate_hz=1000,
        telemetry_rate_hz=250,
    )
    link = connect(obc)
    assert link.connected and link.ident == obc.ident and link.ident.firmware_name == "FAKE-OBC"
    assert link.config_report.config().payload() == obc.config.payload()  # float32 on the wire
    assert link.config_report.config_hash == obc.config.config_hash()
    assert link.tick_ns == 1_000_000  # the tick rate IDENT gives
    assert [type(r.msg) for r in obc.received[:2]] == [p.Hello, p.GetConfig]
    assert obc.wait_for(p.Heartbeat).connection == 0
    assert not link.lockstep and link.disconnects == 0 and link.reader_error is None


def test_an_obc_of_another_major_version_is_refused_and_the_port_released(connect):
    obc = FakeObc(proto_major=2)  # answers HELLO 1.0 with NAK VERSION, detail 2
    with pytest.raises(
        ProtocolVersionError, match=rf"speaks protocol 2\.x, this bench 1\.{p.PROTOCOL_MINOR}"
    ):
        connect(obc)
    assert len(obc.received_of(p.Hello)) == 1  # a refusal is not retried
    assert obc.ports[0].closed


def test_an_ident_of_another_major_version_is_refused(connect):
    obc = FakeObc()
    obc.script(p.MsgType.HELLO, lambda _m, _seq: [obc.ident._replace(proto_major=3)])
    with pytest.raises(ProtocolVersionError, match=r"speaks protocol 3\."):
        connect(obc)
    assert obc.ports[0].closed


@pytest.mark.parametrize(("code", "name"), [(p.NakCode.BUSY, "BUSY"), (99, "unknown NakCode 99")])
def test_a_hello_refused_for_another_reason_is_a_link_error_naming_it(connect, code, name):
    obc = FakeObc()
    obc.nak(p.MsgType.HELLO, code)
    with pytest.raises(LinkError, match=f"the OBC refused HELLO: {name}$"):
        connect(obc)  # an unknown code was a ValueError from NakCode(99)
    assert obc.ports[0].closed


def test_the_handshake_retries_through_a_lost_and_a_corrupted_ident(connect, monkeypatch):
    monkeypatch.setattr(link_module, "HANDSHAKE_TIMEOUT_S", 0.3)
    obc = FakeObc()
    obc.drop_replies(1)
    obc.corrupt_replies(1)
    link = connect(obc)
    assert len(obc.received_of(p.Hello)) == 3 and link.ident == obc.ident
    counters = link.decoder.counters
    assert counters.crc_failures == 1 and counters.bytes_discarded > 0


def test_a_port_that_answers_noise_times_out_naming_what_it_received(connect, monkeypatch):
    monkeypatch.setattr(link_module, "HANDSHAKE_TIMEOUT_S", 0.05)
    obc = FakeObc()  # at the wrong baud rate: every HELLO is answered with 7 bytes of noise
    obc.script(p.MsgType.HELLO, lambda _m, _seq: [b"\x55" * 7])
    with pytest.raises(LinkTimeoutError) as timeout:
        connect(obc)
    assert f"no IDENT from {PORT} within 3 x" in str(timeout.value)
    assert "(0 valid frames, 21 bytes of noise received)" in str(timeout.value)
    assert len(obc.received_of(p.Hello)) == 3 and obc.ports[0].closed


# ---------------------------------------------------------------------------- commands


def test_a_command_returns_its_ack_and_a_nak_raises_with_its_code_and_detail(connect):
    obc = FakeObc()
    link = connect(obc)
    ack = link.command(p.Arm())
    assert ack.cmd_type == p.MsgType.ARM and ack.cmd_seq == obc.received_of(p.Arm)[0].seq
    assert link.state == p.ObcState.ARMED
    obc.nak(p.MsgType.WAVEFORM, p.NakCode.OUT_OF_RANGE, detail=12_000)
    wave = p.Waveform(p.WaveformKind.SINE, 0, 12_000, 0, 1, 1000, 0)
    with pytest.raises(CommandRefusedError, match=r"refused Waveform: out_of_range \(detail 12000"):
        link.command(wave)
    refused = link.nak_log[-1]
    assert (refused.code, refused.detail) == (p.NakCode.OUT_OF_RANGE, 12_000)
    assert refused.cmd_seq == obc.received_of(p.Waveform)[0].seq
    assert events(link).of("nak") == ["WAVEFORM"]
    assert link.command(wave).cmd_type == p.MsgType.WAVEFORM  # the NAK was for one frame


def test_an_unanswered_command_times_out_and_its_late_ack_answers_no_other(connect, pool):
    obc = FakeObc()
    link = connect(obc)
    obc.hold_replies()  # a slow OBC
    wave = p.Waveform(p.WaveformKind.SINE, 0, 1000, 1000, 1)  # not repeatable: sent once
    unanswered = r"no answer from the OBC to Waveform within 0\.1 s$"
    with pytest.raises(LinkTimeoutError, match=unanswered):
        link.command(wave, timeout_s=0.1)
    assert len(obc.received_of(p.Waveform)) == 1
    disarm = pool.submit(link.command, p.Disarm(), timeout_s=WAIT_S)
    obc.wait_for(p.Disarm)
    assert obc.release_replies() == 2  # the late ACK of WAVEFORM arrives first, then DISARM's
    ack = disarm.result(WAIT_S)
    assert ack.cmd_type == p.MsgType.DISARM
    assert ack.cmd_seq == obc.received_of(p.Disarm)[0].seq


def test_a_command_whose_reply_was_lost_is_sent_again_and_answered(connect):
    obc = FakeObc()
    link = connect(obc)
    obc.drop_replies(2)  # the ACKs of the first two DISARM frames are lost on the line
    ack = link.command(p.Disarm(), timeout_s=1.0)
    sent = obc.received_of(p.Disarm)
    assert len(sent) == 3 and ack.cmd_seq == sent[2].seq
    assert link.command_repeats == 2
    assert events(link).of("repeat") == ["Disarm sent again: no answer yet"] * 2
    assert link.publish_health()["command_repeats"] == 2


def test_a_late_reply_to_the_first_frame_answers_the_repeated_command(connect):
    obc = FakeObc()
    link = connect(obc)
    obc.hold_replies(release_at=2)  # both frames' ACKs come together, the first one's first
    ack = link.command(p.Config(), timeout_s=1.0)
    first, second = obc.received_of(p.Config)
    assert ack.cmd_seq == first.seq != second.seq


def test_a_command_unanswered_after_every_repeat_times_out_saying_how_often_it_went(connect):
    obc = FakeObc()
    link = connect(obc)
    obc.hold_replies()
    with pytest.raises(
        LinkTimeoutError, match=r"no answer from the OBC to GetCounters within 0\.4 s, sent 4 "
    ):
        link.request(p.GetCounters(), lambda m, _seq: isinstance(m, p.LinkCounters), timeout_s=0.4)
    assert len(obc.received_of(p.GetCounters)) == link_module.COMMAND_ATTEMPTS


@pytest.mark.parametrize(("minor", "sent"), [(1, 2), (0, 1)])
def test_arm_is_repeated_for_a_lost_status_only_to_an_obc_that_allows_it(connect, minor, sent):
    """SPEC 1.1: ARM while armed changes nothing and answers ACK and STATUS, so a PC whose
    STATUS was lost may ARM again; a 1.0 OBC may re-arm (a new reference), so it is not."""
    obc = FakeObc(proto_minor=minor)
    link = connect(obc)
    statuses = {"dropped": 0}

    def lose_the_first_status(_msg: Any, seq: int) -> list[Any]:
        if statuses["dropped"]:
            return [p.Ack(p.MsgType.ARM, 0, seq), p.Status(0, 1, 1, 0)]
        statuses["dropped"] = 1
        obc.state = p.ObcState.ARMED
        return [p.Ack(p.MsgType.ARM, 0, seq)]  # its STATUS lost on the line

    obc.script(p.MsgType.ARM, lose_the_first_status)
    if sent == 2:
        link.arm()
        assert link.command_repeats == 1
    else:
        with pytest.raises(LinkTimeoutError, match=r"ARM \(its STATUS\) within 1\.0 s"):
            link.arm()
    assert len(obc.received_of(p.Arm)) == sent


def test_a_repeat_that_its_caller_stops_ends_the_repeats(connect):
    obc = FakeObc()
    link = connect(obc)
    obc.hold_replies()
    pending = link.send_request(p.Disarm(), lambda m, seq: False)
    calls = []
    with pytest.raises(LinkTimeoutError, match=r"Disarm within 0\.2 s$"):
        link.await_reply(pending, timeout_s=0.2, resend=lambda: calls.append(1) and False)
    assert calls == [1] and len(obc.received_of(p.Disarm)) == 1
    link.forget(pending)


def test_replies_are_matched_by_sequence_number_under_concurrent_requests(connect, pool):
    obc = FakeObc()
    link = connect(obc)
    # ARM is refused, with the refused frame's sequence number as its detail
    obc.script(p.MsgType.ARM, lambda _m, seq: [p.Nak(p.MsgType.ARM, p.NakCode.LATCHED, seq, seq)])
    obc.hold_replies(release_at=2, reverse=True)  # both threads' replies, the later one first
    rounds = 25

    def acked() -> list[int]:
        return [link.command(p.Waveform(), timeout_s=5.0).cmd_seq for _ in range(rounds)]

    def refused() -> list[int]:
        seqs = []
        for _ in range(rounds):
            with pytest.raises(CommandRefusedError, match="latched") as error:
                link.command(p.Arm(), timeout_s=5.0)
            seqs.append(error.value.detail)
        return seqs

    waveforms, arms = pool.submit(acked), pool.submit(refused)
    assert waveforms.result(10) == [r.seq for r in obc.received_of(p.Waveform)]
    assert arms.result(10) == [r.seq for r in obc.received_of(p.Arm)]
    assert len(set(waveforms.result()) | set(arms.result())) == 2 * rounds


def test_configure_returns_the_obc_report_and_refuses_one_that_differs(connect):
    obc = FakeObc()
    link = connect(obc)
    config = p.Config(
        controller=p.ControllerKind.MPID,
        kp_v_per_deg=2.0,
        telemetry_profile=p.TelemetryProfile.FULL_RATE,
    )
    report = link.configure(config)
    assert report.config().payload() == config.payload() == obc.config.payload()  # float32
    assert link.config_report == report
    assert link.profile == p.TelemetryProfile.FULL_RATE
    # an OBC that acknowledges a configuration and applies another
    other = p.ConfigReport.of(p.Config())
    obc.script(p.MsgType.CONFIG, lambda _m, seq: [p.Ack(p.MsgType.CONFIG, 0, seq), other])
    obc.script(p.MsgType.GET_CONFIG, lambda _m, _seq: [other])
    with pytest.raises(LinkError, match="reports a configuration other than the one sent"):
        link.configure(config._replace(kp_v_per_deg=3.0))
    assert link.profile == p.TelemetryProfile.FULL_RATE  # unchanged


@pytest.mark.parametrize("max_read", [1, 3])
def test_reads_split_into_tiny_pieces_lose_nothing(connect, max_read):
    obc = FakeObc()
    obc.max_read = max_read
    link = connect(obc)
    capture = link.start_capture()
    last = obc.emit_telemetry(40)
    link.wait_for_tick(last, WAIT_S)
    raw, _hosts = link.stop_capture(capture).rows.columns()
    assert raw["tick"].tolist() == list(range(0, last + 1, 4))
    assert link.command(p.Arm()).cmd_type == p.MsgType.ARM
    counters = link.decoder.counters
    assert (counters.crc_failures, counters.header_failures, counters.bytes_discarded) == (0, 0, 0)


# ---------------------------------------------------------------------------- reconnection


def test_a_cable_pull_is_marked_counted_and_reconnected_with_a_new_hello(connect):
    obc = FakeObc()
    sink = RecordingSink()
    link = connect(obc, sink=sink)
    last = obc.emit_telemetry(10)
    link.wait_for_tick(last, WAIT_S)
    obc.pull_cable()
    assert "link to fake://obc lost" in events(link).wait("disconnected")
    assert not link.connected and link.disconnects == 1
    obc.wait_until(lambda: obc.refused_opens >= 1)  # retried while unplugged
    obc.refuse_opens(2)  # plugged in again, the device is not there at once
    obc.plug_in()
    events(link).wait("reconnected")
    assert obc.refused_opens >= 3 and len(obc.ports) == 2 and obc.ports[0].closed
    assert obc.wait_for(p.Hello, after=2).connection == 1  # HELLO again, on the new port
    gap = sink.wait_for(lambda call: call.method == "mark_gap")
    assert gap.args[0] == gap.args[1] == last * link.tick_ns  # marked where the link went
    assert "link lost for" in gap.args[2]
    (lost,) = sink.events("link_lost")
    (back,) = sink.events("link_back")
    assert lost.kwargs == {"port": PORT} and back.kwargs["outage_s"] > 0
    assert link.connected and link.disconnects == 1 and link.epoch == 0
    assert link.command(p.Arm()).cmd_type == p.MsgType.ARM
    obc.wait_for(lambda r: isinstance(r.msg, p.Heartbeat) and r.connection == 1)
    obc.advance(1000)  # a real-time OBC ran on meanwhile: the same OBC, no restart
    last = obc.emit_telemetry(1)
    assert link.wait_for_tick(last, WAIT_S) == last and link.epoch == 0


def test_a_frame_torn_by_a_cable_pull_does_not_swallow_the_frames_after_the_reconnect(connect):
    obc = FakeObc()
    link = connect(obc)
    frame = obc.encoder.encode(obc.telemetry(0))
    obc.emit_bytes(frame[:10])  # header and 3 bytes of the payload, then the cable goes
    eventually(lambda: link.decoder.buffered == 10)
    obc.pull_cable()
    events(link).wait("disconnected")
    obc.plug_in()
    events(link).wait("reconnected")
    last = obc.emit_telemetry(3)
    assert link.wait_for_tick(last, WAIT_S) == last
    assert link.command(p.Arm()).cmd_type == p.MsgType.ARM
    assert link.decoder.counters.crc_failures == 1  # the torn frame, and nothing else


def test_a_reader_that_dies_stops_the_heartbeats_so_the_obc_watchdog_disarms(connect):
    obc = FakeObc()
    link = connect(obc)
    reader, heartbeat = link._threads
    obc.fail_reads(1, ValueError("a bug"))  # not a port error: nothing to reconnect
    assert events(link).wait("reader") == "link reader stopped: ValueError('a bug')"
    assert isinstance(link.reader_error, ValueError)
    heartbeat.join(WAIT_S)
    assert not reader.is_alive() and not heartbeat.is_alive()


def test_a_read_error_reconnects_at_once(connect):
    obc = FakeObc()
    link = connect(obc)
    obc.fail_reads(1)
    assert "Input/output error" in events(link).wait("disconnected")
    events(link).wait("reconnected")
    assert link.disconnects == 1 and obc.ports[0].closed and len(obc.ports) == 2
    assert link.command(p.Arm()).cmd_type == p.MsgType.ARM


def test_a_failed_write_to_a_reopened_port_closes_it_before_the_next_attempt(connect):
    obc = FakeObc()
    link = connect(obc)
    obc.fail_writes(1, msg_type=p.MsgType.HELLO)  # the HELLO after reopening fails
    obc.fail_reads(1)
    events(link).wait("reconnected")  # the port it could not write to held it busy before
    assert [port.closed for port in obc.ports] == [True, True, False]
    assert obc.wait_for(p.Hello, after=2).connection == 2
    assert link.command(p.Arm()).cmd_type == p.MsgType.ARM


def test_a_sink_failing_on_the_link_lost_event_does_not_stop_the_reader(connect):
    obc = FakeObc()
    sink = RecordingSink(fail_on="write_event")
    link = connect(obc, sink=sink)
    obc.fail_reads(1)
    events(link).wait("reconnected")  # the error escaped the reader thread before
    assert link.reader_error is None
    assert link.sink_error is sink.error and link.sink is None
    last = obc.emit_telemetry(3)
    assert link.wait_for_tick(last, WAIT_S) == last


class ContendedLock:
    """The link's write lock, telling which threads had to wait for it."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._cond = threading.Condition()
        self.waiters: set[str] = set()

    def __enter__(self) -> ContendedLock:
        if not self._lock.acquire(blocking=False):
            with self._cond:
                self.waiters.add(threading.current_thread().name)
                self._cond.notify_all()
            self._lock.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self._lock.release()

    def wait_for_waiter(self, name: str) -> None:
        with self._cond:
            assert self._cond.wait_for(lambda: name in self.waiters, WAIT_S)


def test_a_send_that_waited_for_the_write_lock_while_the_link_went_down_raises_link_error(
    connect,
):
    obc = FakeObc()
    link = connect(obc)
    lock = link._write_lock = ContendedLock()  # type: ignore[assignment]
    outcome: list[BaseException | int] = []

    def send() -> None:
        try:
            outcome.append(link.send(p.Arm()))
        except BaseException as error:
            outcome.append(error)

    sender = threading.Thread(target=send, name="sender")
    with lock:  # another thread's write in progress
        sender.start()
        lock.wait_for_waiter("sender")  # past the "link is up" check, waiting for the lock
        obc.pull_cable()
        # the reader drops the port, without the lock (the bug: the sender then found None) or
        # waiting for it (the port is dropped between two writes, not during one)
        eventually(lambda: obc.open_attempts >= 2 or "obc-link-reader" in lock.waiters)
    sender.join(WAIT_S)
    assert len(outcome) == 1 and isinstance(outcome[0], LinkError), outcome  # AttributeError
    assert "is down" in str(outcome[0]) or "write to fake://obc failed" in str(outcome[0])
    obc.plug_in()
    events(link).wait("reconnected")
    # the heartbeat thread, which may have waited for the lock too, still beats
    obc.wait_for(lambda r: isinstance(r.msg, p.Heartbeat) and r.connection == 1)


def test_without_reconnection_a_lost_link_leaves_the_reader_idle(connect):
    obc = FakeObc()
    link = connect(obc, reconnect=False)
    obc.pull_cable()
    events(link).wait("disconnected")
    reader = link._threads[0]
    clock = time.pthread_getcpuclockid(reader.ident)
    cpu_s = time.clock_gettime(clock)
    time.sleep(0.2)  # the window the reader's CPU time is measured over (no synchronisation)
    assert time.clock_gettime(clock) - cpu_s < 0.02  # it spun on a closed port before
    assert reader.is_alive() and link.disconnects == 1 and obc.open_attempts == 1
    with pytest.raises(LinkError, match="is down"):
        link.send(p.Arm())


# ---------------------------------------------------------------------------- OBC restarts


def test_an_obc_restart_is_detected_recorded_and_ends_a_wait_for_an_earlier_tick(connect, pool):
    obc = FakeObc()
    sink = RecordingSink()
    link = connect(obc, sink=sink)
    before = obc.emit_telemetry(50)
    link.wait_for_tick(before, WAIT_S)
    waiting = pool.submit(link.wait_for_tick, 10_000, 5.0, epoch=link.epoch)
    mark = obc.mark()
    obc.restart()
    after = obc.emit_telemetry(3)
    with pytest.raises(ObcRestartedError, match="while the bench waited for tick 10000"):
        waiting.result(WAIT_S)
    assert link.epoch == 1
    assert link.wait_for_tick(after, WAIT_S) == after  # a wait in the new epoch
    assert events(link).wait("restart") == (
        f"the OBC restarted: its clock went from tick {before} back to 0"
    )
    restart = sink.wait_for(lambda call: call.args[:1] == ("obc_restart",))
    assert restart.kwargs == {"from_tick": before}
    assert sink.of("mark_gap")[0].args[:2] == (before * link.tick_ns, before * link.tick_ns)
    obc.wait_for(p.GetConfig, after=mark)  # the new OBC's configuration is read again
    assert link.obc_ticks_elapsed == before + after


def outage(link: Link, obc: FakeObc, during: Callable[[], None] = lambda: None) -> None:
    """Pull the cable for 20 refused reopenings (10 ms apart: 0.2 s at least), run ``during``,
    plug it in again and wait for the reconnection."""
    refused = obc.refused_opens
    obc.pull_cable()
    obc.wait_until(lambda: obc.refused_opens >= refused + 20)
    during()
    obc.plug_in()
    events(link).wait("reconnected", count=link.disconnects)


def test_after_an_outage_a_realtime_obc_behind_its_clock_restarted_one_on_time_did_not(
    connect,
):
    obc = FakeObc()
    link = connect(obc, time_scale=10.0)  # an outage of 0.2 s host time: 2 s of OBC time
    previous = obc.emit_telemetry(26)
    link.wait_for_tick(previous, WAIT_S)
    # restarted meanwhile: its clock is ahead of where it was, but by less than the outage
    outage(link, obc, lambda: (obc.restart(), obc.advance(400)))
    last = obc.emit_telemetry(1)
    events(link).wait("restart")
    assert last > previous and link.epoch == 1 and link.last_tick == last
    # ran on meanwhile: its clock is where the outage took it
    started = time.monotonic()
    outage(link, obc)
    obc.advance(round((time.monotonic() - started + 0.05) * 2000 * 10))
    last = obc.emit_telemetry(1)
    assert link.wait_for_tick(last, WAIT_S) == last and link.epoch == 1


def test_two_outages_with_no_telemetry_between_are_one_for_the_restart_rule(connect):
    obc = FakeObc()
    link = connect(obc, time_scale=10.0)
    previous = obc.emit_telemetry(26)
    link.wait_for_tick(previous, WAIT_S)
    outage(link, obc, obc.restart)  # restarted meanwhile, silent when the link is back ...
    obc.fail_reads(1)  # ... which goes again at once, for a moment
    events(link).wait("reconnected", count=2)
    obc.advance(400)
    last = obc.emit_telemetry(1)  # ahead of the tick before the outages, far short of their time
    events(link).wait("restart")  # the second outage's start had replaced the first's
    assert last > previous and link.epoch == 1


def test_a_restart_after_the_recording_failed_is_reported_not_raised_in_a_thread(
    connect, monkeypatch
):
    unhandled: list[Any] = []
    monkeypatch.setattr(threading, "excepthook", unhandled.append)
    obc = FakeObc()
    sink = RecordingSink(fail_on="write_rx", fail_if=carries_telemetry)
    link = connect(obc, sink=sink)
    last = obc.emit_telemetry(5)
    link.wait_for_tick(last, WAIT_S)
    assert link.sink_error is sink.error
    obc.restart()
    obc.emit_telemetry(1)
    events(link).wait("restart")
    # the configuration is not read again (a recording that failed stops the commands) ...
    text = events(link).wait("reader")
    assert text.startswith("configuration after the restart not read: ")
    assert unhandled == []  # ... said as an event, not a traceback from a dying thread


# ---------------------------------------------------------------------------- a failing sink


def test_a_sink_that_raises_stops_the_recording_not_the_link(connect):
    obc = FakeObc()
    sink = RecordingSink(fail_on="write_rx", fail_if=carries_telemetry)
    link = connect(obc, sink=sink)
    assert link.command(p.Arm()).cmd_type == p.MsgType.ARM  # recorded fine so far
    obc.emit_telemetry(1)
    assert "No space left on device" in events(link).wait("recording")
    assert link.sink_error is sink.error and link.sink is None
    calls = len(sink.calls)
    last = obc.emit_telemetry(20)
    assert link.wait_for_tick(last, WAIT_S) == last  # the reader reads on
    mark = obc.mark()
    obc.wait_for(p.Heartbeat, after=mark, count=2)  # the OBC's watchdog stays fed
    with pytest.raises(OSError, match="No space left") as raised:
        link.command(p.Waveform())  # the test stops at its next send ...
    assert raised.value is sink.error and not obc.received_of(p.Waveform)
    assert link.disarm() is None and link.estop() is None  # ... the fin can still be made safe
    assert len(sink.calls) == calls and link.reader_error is None


def test_a_sink_that_raises_on_a_command_fails_the_next_send(connect):
    obc = FakeObc()
    link = connect(obc)
    link.sink = sink = RecordingSink(fail_on="write_command")  # attached after the handshake
    assert link.command(p.Waveform()).cmd_type == p.MsgType.WAVEFORM  # sent, not recorded
    assert link.sink_error is sink.error and link.sink is None
    with pytest.raises(OSError, match="No space left"):
        link.command(p.Arm())
    assert not obc.received_of(p.Arm) and link.command(p.Disarm()).cmd_type == p.MsgType.DISARM


# ---------------------------------------------------------------------------- health


def test_health_carries_the_counters_of_both_ends_disconnects_and_restarts(connect, monkeypatch):
    monkeypatch.setattr(link_module, "HEALTH_PERIOD_S", 0.02)
    obc = FakeObc()
    sink = RecordingSink()
    link = connect(obc, sink=sink)
    counters = link.request(p.GetCounters(), lambda m, _seq: isinstance(m, p.LinkCounters))
    assert link.obc_counters == counters and counters.frames_rx >= 3  # HELLO, GET_CONFIG, ..
    obc.fail_reads(1)
    events(link).wait("reconnected")
    obc.emit_telemetry(5)
    obc.restart()
    obc.emit_telemetry(1)
    events(link).wait("restart")
    mark = len(sink.calls)
    accepted_before = link.decoder.counters.frames_accepted  # the frames emitted above
    health = sink.wait_for(lambda call: call.method == "write_health", after=mark).args[0]
    assert (health["connected"], health["disconnects"], health["obc_restarts"]) == (True, 1, 1)
    assert health["obc_rx_frames"] == counters.frames_rx
    # the decoder's count as of the health record (a reply may be accepted after it is taken)
    assert accepted_before <= health["rx_frames_accepted"] <= link.decoder.counters.frames_accepted
    assert link.health.last["disconnects"] == 1


def test_a_failing_telemetry_listener_or_health_source_is_reported_and_the_reader_reads_on(
    connect, monkeypatch
):
    monkeypatch.setattr(link_module, "HEALTH_PERIOD_S", 0.02)
    obc = FakeObc()
    link = connect(obc)

    def listener(_msg: Any, _host_ns: int) -> None:
        raise RuntimeError("listener")

    def source() -> dict[str, Any]:
        raise RuntimeError("source")

    link.telemetry_listeners.append(listener)
    link.health_sources.append(source)
    last = obc.emit_telemetry(5)
    assert link.wait_for_tick(last, WAIT_S) == last
    events(link).wait("reader", count=6)  # five frames, one health record at least
    texts = set(events(link).of("reader"))
    assert "telemetry listener failed: RuntimeError('listener')" in texts
    assert "health source failed: RuntimeError('source')" in texts
    assert link.reader_error is None and link.command(p.Arm()).cmd_type == p.MsgType.ARM


# ---------------------------------------------------------------------------- unknown values


def test_unknown_types_and_enum_values_are_tolerated_counted_and_the_reader_reads_on(connect):
    obc = FakeObc()
    sink = RecordingSink()
    link = connect(obc, sink=sink)
    obc.emit_frame(0x9F, b"\x01\x02\x03")  # a type of a newer minor version
    obc.emit(p.Status(8, 9, 0, 7))  # a state and a reason this bench does not know
    obc.emit(p.Fault(8, 77, p.ObcState.FAULT, 0, -5))  # a fault code it does not know
    obc.emit(p.Nak(0x7E, 42, 999, 0))  # a NAK of an unknown command, with an unknown code
    obc.emit_frame(p.MsgType.STATUS, b"\x01")  # a known type too short for its layout
    longer = obc.telemetry(12, state=6, flags=0xC0).payload() + b"\xaa\xbb"  # newer minor
    obc.emit_frame(p.MsgType.TELEMETRY, longer)
    obc.advance(13)  # the fake's clock past the frame it was handed
    counters = link.decoder.counters
    link.wait_for_tick(12, WAIT_S)
    assert link.state == 6 and "unknown ObcState 6" in events(link).of("state")
    assert "unknown ObcState 9" in events(link).of("state")
    assert events(link).of("fault") == ["OBC fault unknown FaultCode 77 at tick 8"]
    assert events(link).of("nak") == ["unknown MsgType 126"]
    assert (counters.unknown_types, counters.malformed, counters.crc_failures) == (1, 1, 0)
    assert link.faults[-1].code == 77 and len(sink.of("write_status")) == 2
    obc.nak(p.MsgType.ARM, 99, detail=3)
    with pytest.raises(CommandRefusedError, match=r"unknown nakcode 99 \(detail 3\)") as refused:
        link.command(p.Arm())
    assert refused.value.code == 99
    last = obc.emit_telemetry(2, state=p.ObcState.DISARMED)
    assert link.wait_for_tick(last, WAIT_S) == last and link.state == p.ObcState.DISARMED
    assert link.reader_error is None and link.command(p.Arm()).cmd_type == p.MsgType.ARM


# ---------------------------------------------------------------------------- lockstep


@pytest.mark.parametrize(("lockstep", "free_run"), [(False, "fast"), (True, None)])
def test_heartbeats_grant_no_ticks_unless_a_lockstep_obc_free_runs(connect, lockstep, free_run):
    obc = FakeObc(lockstep=lockstep)
    link = connect(obc)
    link.set_free_run(free_run)
    mark = obc.mark()
    obc.wait_for(p.Heartbeat, after=mark, count=3)
    assert {r.msg.lockstep_until_tick for r in obc.received_of(p.Heartbeat)} == {0}
    assert obc.tick == 0


def test_fast_free_run_refills_the_grant_from_the_reader_thread(connect, monkeypatch):
    monkeypatch.setattr(link_module, "HEARTBEAT_PERIOD_S", 60.0)  # only the reader grants
    obc = FakeObc(lockstep=True)  # runs as far as each grant lets it, at once
    link = connect(obc)
    assert link.lockstep
    mark = obc.mark()
    link.set_free_run("fast")
    link.wait_for_tick(2000, WAIT_S)
    link.set_free_run(None)
    grants = obc.received_of(p.Heartbeat, after=mark)
    # 190 ticks (95 ms, under the 100 ms watchdog) past the latest telemetry, refilled as soon
    # as fewer than 130 are left: at ticks 60, 120, 180, ...
    assert len(grants) >= 32
    assert [r.msg.lockstep_until_tick for r in grants] == [190 + 60 * k for k in range(len(grants))]
    assert all(r.msg.lockstep_until_tick - max(r.last_telemetry_tick, 0) <= 190 for r in grants)


def test_paced_free_run_grants_stay_within_the_watchdog_of_the_latest_telemetry(connect):
    obc = FakeObc(lockstep=True)
    link = connect(obc)
    mark = obc.mark()
    link.set_free_run("paced")  # about real time, from the heartbeat thread
    obc.wait_until(lambda: obc.tick >= 200, timeout_s=5.0)
    link.set_free_run(None)
    grants = [r for r in obc.received_of(p.Heartbeat, after=mark) if r.msg.lockstep_until_tick]
    assert grants
    assert all(r.msg.lockstep_until_tick - max(r.last_telemetry_tick, 0) <= 190 for r in grants)


def test_a_lockstep_obc_that_restarts_during_fast_free_run_is_granted_again(connect, monkeypatch):
    monkeypatch.setattr(link_module, "HEARTBEAT_PERIOD_S", 60.0)
    obc = FakeObc(lockstep=True)
    link = connect(obc)
    link.set_free_run("fast")
    link.wait_for_tick(1000, WAIT_S)
    last = obc.set_auto_run(False)  # hold it where it is ...
    link.wait_for_tick(last, WAIT_S)
    obc.restart()  # ... then it restarts: its grant is gone, it waits for a new one
    obc.set_auto_run(True)
    obc.emit_telemetry(1)  # its first frame, tick 0
    events(link).wait("restart")
    assert link.wait_for_tick(1000, WAIT_S, epoch=1) >= 1000


def test_a_lockstep_wait_ends_when_the_telemetry_at_the_grant_is_lost(connect):
    """Line faults, issue 10: the telemetry frame that showed a lockstep OBC at its grant was
    lost; the OBC sends no other until granted more, and the stream waited for it forever
    ("telemetry stopped at tick 24556 (waiting for 24557)"). The regrant asks for the OBC's
    counters too: their tick says it got there."""
    obc = FakeObc(lockstep=True, auto_run=False)
    link = connect(obc)
    obc.run_to(101)  # telemetry at 0, 4, ..., 100
    link.wait_for_tick(100, WAIT_S)
    obc.advance(4)  # ... and on to 105, its frame at 104 lost on the line
    assert link.last_tick == 100
    assert link.wait_for_tick(104, WAIT_S, grant_tick=105) == 105
    assert obc.received_of(p.GetCounters) and link.lockstep_regrants >= 1
    assert link.last_tick == 100  # no telemetry is made up: the frame stays lost
