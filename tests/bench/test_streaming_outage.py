"""A setpoint stream whose link is lost mid-run (a cable pulled): it waits for the link to come
back and ends on what the OBC says then (the watchdog's FAULT), whether the loss is seen in a
wait for telemetry or by a setpoint that cannot be written; it never ends on a timeout of its
own while the link is being reconnected, and a Stop is still seen meanwhile.

The link is scripted (the calls ``SetpointStream`` makes, with the reader's bookkeeping), so the
moment of the loss is exact; the end-to-end case is ``tests/faults`` (the emulator's cable pull).
"""

from __future__ import annotations

import threading
import time

import pytest

import protocol as p
from bench.errors import (
    LinkError,
    LinkOutageError,
    LinkTimeoutError,
    ObcFaultError,
    TestStopped,
)
from bench.streaming import LeadPolicy, SetpointStream, StopRequest

TICKS_PER_SAMPLE = 4
LOST_IN_CABLE = 10  # setpoints written just before a loss that never reach the OBC


class ScriptedLink:
    """An OBC at 2 kHz whose telemetry moves on a sample per wait; after ``lose_after_sends``
    setpoints the link goes down (the next send raises, as Link.send does) and comes back
    ``outage_s`` later with the OBC in ``state_after``; in real time its clock ran on meanwhile,
    in lockstep it did not. The last ``LOST_IN_CABLE`` setpoints written before the loss never
    reach the OBC. ``loss`` says how the bench meets it:

    * ``"write"``: the next setpoint's write fails, the link seen down at once;
    * ``"in_wait"``: the reader sees the port vanish just after the telemetry a wait returns on;
    * ``"late_write"``: the write fails while the reader still has the link up, with telemetry
      newer than the stream's last look; the reader sees the loss 0.1 s later;
    * ``"blip"``: lost and back between two looks at the link, nothing failing meanwhile.
    """

    port = "/dev/fake"
    reconnect_enabled = True

    def __init__(
        self,
        *,
        lose_after_sends: int,
        outage_s: float,
        state_after: int,
        lockstep: bool = False,
        loss: str = "write",
    ) -> None:
        self.lockstep = lockstep
        self._loss = loss
        self._port_gone = False
        self.ident = p.Ident(*[0] * len(p.Ident._fields))._replace(
            tick_rate_hz=2000, telemetry_rate_hz=500
        )
        self.epoch = 0
        self.nak_log: list = []
        self.faults: list = []
        self.state = p.ObcState.ARMED
        self.config_report = None
        self.connected = True
        self.disconnects = 0
        self.last_tick = 0
        self.latest_obc_tick = 0
        self.obc_ref_mdeg = 0  # the reference the OBC holds (its latest telemetry)
        self.sent: list[p.Setpoint] = []
        self._cond = threading.Condition()
        self._lose_after = lose_after_sends
        self._outage_s = outage_s
        self._state_after = state_after

    def reached_tick(self) -> int:
        if self._loss == "blip" and len(self.sent) >= self._lose_after and not self.disconnects:
            with self._cond:  # lost, and back with the clock run on, since the last wait
                self.connected = False
                self.disconnects += 1
                self.connected = True
                self.state = self._state_after
                self.last_tick += int(self._outage_s * 2000)
        return self.last_tick

    def telemetry_since_loss(self) -> bool:
        return self.connected  # the OBC's telemetry flows again once the link is back

    def send(self, msg) -> int:
        if not self.connected:
            raise LinkError("link to /dev/fake is down")
        due = len(self.sent) == self._lose_after and not self.disconnects
        if due and self._loss in ("write", "late_write"):
            if self._loss == "write":
                self._lose()
            else:
                self.last_tick += 2 * TICKS_PER_SAMPLE  # telemetry came meanwhile
                self._port_gone = True  # no more of it; the reader notices in 0.1 s
                threading.Timer(0.1, self._lose).start()
            raise LinkError("write to /dev/fake failed: [Errno 5] Input/output error")
        self.sent.append(msg)
        if not self.disconnects:  # applied at once, for this script
            self.obc_ref_mdeg = msg.ref_mdeg
        return len(self.sent)

    def _lose(self) -> None:
        self.connected = False
        self.disconnects += 1
        if len(self.sent) > LOST_IN_CABLE:  # the OBC holds the last that reached it
            self.obc_ref_mdeg = self.sent[-LOST_IN_CABLE - 1].ref_mdeg

        def back() -> None:
            time.sleep(self._outage_s)
            with self._cond:
                self.connected, self._port_gone = True, False
                self.state = self._state_after
                if not self.lockstep:
                    self.last_tick += int(self._outage_s * 2000)
                self._cond.notify_all()

        threading.Thread(target=back, daemon=True).start()

    def wait_for_telemetry(self, after_tick, timeout_s, *, epoch=None, grant_tick=None) -> int:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                if self.connected and not self._port_gone:  # telemetry flows while it is up
                    self.last_tick = max(self.last_tick, after_tick + TICKS_PER_SAMPLE)
                if self.last_tick > after_tick:
                    reached = self.last_tick
                    due = len(self.sent) >= self._lose_after and not self.disconnects
                    if due and self._loss == "in_wait":
                        self._lose()  # the reader sees the port vanish just after
                    return reached
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise LinkTimeoutError(
                        f"telemetry stopped at tick {self.last_tick} (waiting for {after_tick + 1})"
                    )
                self._cond.wait(min(remaining, 0.05))


def stream_of(link: ScriptedLink, stop: StopRequest | None = None) -> SetpointStream:
    return SetpointStream(link, LeadPolicy(200), stop)  # type: ignore[arg-type]


def setpoints(count: int) -> tuple[list[int], list[int]]:
    return [200 + TICKS_PER_SAMPLE * i for i in range(count)], [1000] * count


def test_a_setpoint_that_cannot_be_written_waits_for_the_link_and_ends_on_the_obc_fault():
    """Longer than the 2 s telemetry timeout: the run ends on the FAULT seen once the link is
    back, not as a link error."""
    link = ScriptedLink(lose_after_sends=120, outage_s=2.6, state_after=p.ObcState.FAULT)
    started = time.monotonic()
    with pytest.raises(ObcFaultError, match="FAULT"):
        stream_of(link).send(*setpoints(500))
    assert time.monotonic() - started >= 2.5
    assert len(link.sent) == 120


def test_a_loss_seen_just_after_the_telemetry_a_wait_returned_on_waits_for_the_obc():
    """The wait returns on telemetry from before the loss and the reader sees the port vanish
    just after: the state then known is the one before the loss. In real time the stream waits
    for what the OBC says once the link is back (here its watchdog FAULT), not a stale ARMED."""
    link = ScriptedLink(
        lose_after_sends=120, outage_s=0.3, state_after=p.ObcState.FAULT, loss="in_wait"
    )
    with pytest.raises(ObcFaultError, match="FAULT"):
        stream_of(link).send(*setpoints(500))
    assert link.disconnects == 1


def test_after_a_blip_too_short_for_the_watchdog_the_missed_setpoints_are_not_replayed():
    """Real time, the OBC still armed when the link is back: it ran on without setpoints, and
    those it missed would reach it as a burst of steps; the run stops instead (LinkOutageError)
    with nothing sent after the loss. The return to rest that follows starts from the OBC's
    present: a lead ahead of its clock, from the reference it holds."""
    link = ScriptedLink(lose_after_sends=120, outage_s=0.5, state_after=p.ObcState.ARMED)
    ticks, _refs = setpoints(300)
    refs = [1000 + 25 * i for i in range(300)]  # a ramp: the held reference is the 120th
    stream = stream_of(link)
    with pytest.raises(
        LinkOutageError, match="stayed armed; the setpoints it missed are not replayed"
    ):
        stream.send(ticks, refs)
    assert len(link.sent) == 120
    clock_on_return = link.last_tick
    assert clock_on_return > ticks[119] + 500  # its clock ran on past what was sent
    # return_to_rest (the end-to-end cable-pull test runs it) ramps from the OBC's present
    assert stream.next_start_tick() >= clock_on_return + 200  # a lead ahead of its clock
    held = refs[119 - LOST_IN_CABLE]  # the last that reached it, not the last written
    assert stream.last_ref_mdeg == held


@pytest.mark.parametrize("loss", ["late_write", "blip"])
def test_a_loss_the_stream_meets_between_its_looks_is_judged_on_what_the_obc_says_after(loss):
    """A write that fails before the reader has seen the port vanish, and an outage over and
    done between two looks at the link: the run ends on the OBC's FAULT once it is back (not as
    a plain link error, which would disarm the fin where it stands), and nothing is sent after
    the loss (no burst of the setpoints the OBC missed)."""
    link = ScriptedLink(lose_after_sends=120, outage_s=0.5, state_after=p.ObcState.FAULT, loss=loss)
    with pytest.raises(ObcFaultError, match="FAULT"):
        stream_of(link).send(*setpoints(500))
    assert len(link.sent) == 120 and link.disconnects == 1


def test_in_lockstep_the_stream_goes_on_after_a_blip_and_sends_every_setpoint():
    """A lockstep OBC does not run while the link is down: nothing was missed."""
    link = ScriptedLink(
        lose_after_sends=120, outage_s=0.05, state_after=p.ObcState.ARMED, lockstep=True
    )
    ticks, refs = setpoints(300)
    stream_of(link).send(ticks, refs)
    assert [s.apply_tick for s in link.sent] == ticks  # the one that failed sent again, in order


def test_a_link_that_stays_down_ends_the_run_as_a_link_error_after_the_outage_wait(monkeypatch):
    monkeypatch.setattr("bench.streaming.LINK_OUTAGE_WAIT_S", 1.0)
    link = ScriptedLink(lose_after_sends=120, outage_s=3600.0, state_after=p.ObcState.FAULT)
    started = time.monotonic()
    with pytest.raises(LinkTimeoutError, match="not back within 1 s"):
        stream_of(link).send(*setpoints(500))
    assert 0.9 <= time.monotonic() - started < 3.0


def test_a_stop_is_seen_while_the_stream_waits_for_a_lost_link():
    stop = StopRequest()
    link = ScriptedLink(lose_after_sends=120, outage_s=3600.0, state_after=p.ObcState.FAULT)
    threading.Timer(0.3, stop.stop, args=("Stop pressed",)).start()
    started = time.monotonic()
    with pytest.raises(TestStopped, match="Stop pressed"):
        stream_of(link, stop).send(*setpoints(500))
    assert time.monotonic() - started < 1.5  # within a wait slice of the Stop
