"""The terminal UI driven by Textual's Pilot against the real embedded emulator in lockstep.

Each test opens its own session (a sim-obc on a pty) through the app, as ``run_tui`` does, and
waits for conditions with a bounded polling loop on ``pilot.pause()``, never a fixed sleep.
"""

from __future__ import annotations

import asyncio
import json
import os
import re
import signal
import threading
import time
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import pytest
from textual import events
from textual.css.query import NoMatches
from textual.geometry import Region
from textual.pilot import Pilot
from textual.widgets import Input

import protocol as p
from bench.runner import SessionOptions
from bench.sessionfile.reader import read_session
from bench.tui.app import BenchApp
from bench.tui.screens.note import NoteScreen

pytestmark = pytest.mark.e2e

WIDE, NARROW = (120, 35), (80, 24)


async def wait_until(
    pilot: Pilot[Any], condition: Callable[[], bool], what: str, timeout_s: float = 30.0
) -> None:
    deadline = time.monotonic() + timeout_s
    while not _holds(condition):
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")
        await pilot.pause(0.05)


async def click(pilot: Pilot[Any], selector: str, timeout_s: float = 20.0) -> None:
    """Click ``selector`` as a person does: once it is on screen and under the pointer (not
    covered by a toast, laid out where it will stay), so that a click on a busy machine, made
    before the screen has settled, is retried rather than lost."""
    deadline = time.monotonic() + timeout_s
    while not await pilot.click(selector):
        if time.monotonic() > deadline:
            raise AssertionError(f"{selector} was never under the pointer in {timeout_s:g} s")
        await pilot.pause(0.1)


def _holds(condition: Callable[[], bool]) -> bool:
    try:
        return condition()
    except NoMatches:  # a screen shown before its widgets are mounted: not yet
        return False


def text_of(app: BenchApp, selector: str) -> str:
    """The text a widget shows on screen now, its lines joined by newlines (for the footer:
    the keys it shows)."""
    if selector == "Footer":
        return "  ".join(text_of_widget(key) for key in app.screen.query("FooterKey"))
    return text_of_widget(app.screen.query_one(selector))


def text_of_widget(widget: Any) -> str:
    width, height = widget.outer_size
    return "\n".join(strip.text for strip in widget.render_lines(Region(0, 0, width, height)))


def run_app(
    tmp_path: Path,
    scenario: Callable[[BenchApp, Pilot[Any]], Awaitable[None]],
    size: tuple[int, int] = WIDE,
) -> BenchApp:
    """Run ``scenario`` on an app with its own lockstep session; always close the session."""
    app = BenchApp(SessionOptions(lockstep=True, seed=1, out_dir=tmp_path))

    async def main() -> None:
        async with app.run_test(size=size) as pilot:
            await wait_until(
                pilot, lambda: app.trace is not None or bool(app.open_error), "the session"
            )
            assert not app.open_error, app.open_error
            await scenario(app, pilot)

    try:
        asyncio.run(main())
    finally:
        app.close_session()
    return app


async def settled_status(app: BenchApp, pilot: Pilot[Any]) -> None:
    """Wait for a status from the engine newer than now (the engine sends one every 50 ms)."""
    client = app.session.client
    first = client.status
    await wait_until(pilot, lambda: client.status is not first, "a fresh status")
    second = client.status
    await wait_until(pilot, lambda: client.status is not second, "another fresh status")


def commands_sent(app: BenchApp) -> Callable[[], int]:
    """Frames other than heartbeats and setpoints the engine sends from now on (the count the
    engine itself keeps, as of its latest status)."""
    link = app.link
    before = link.tx_commands
    return lambda: link.tx_commands - before


def test_shows_identity_state_and_live_telemetry(tmp_path):
    async def scenario(app: BenchApp, pilot: Pilot[Any]) -> None:
        ident = text_of(app, "#ident")
        assert "SIM-OBC" in ident and "emulated" in ident and "lockstep" in ident
        logged = "".join(app.view.events)  # the event log (a tab at this size)
        assert str(tmp_path / "session.mcap") in logged  # the top bar may cut the path
        await wait_until(pilot, lambda: "DISARMED" in text_of(app, "#state"), "the state")
        assert app.query_one("#state").has_class("state-disarmed")
        await wait_until(pilot, lambda: "fin (pot)" in text_of(app, "#live"), "live numbers")
        assert app.trace is not None
        first = app.trace.samples
        # the OBC keeps streaming while idle (lockstep free-run): the view keeps moving
        await wait_until(pilot, lambda: app.trace.samples > first + 100, "more telemetry")
        assert len(app.trace.t_s) > 100
        await wait_until(pilot, lambda: "frames/s" in text_of(app, "#health"), "link health")
        assert "controller   pid" in text_of(app, "#config")
        # the footer recomposes its keys when the bindings change: read it once it has them
        await wait_until(pilot, lambda: "E-STOP" in text_of(app, "Footer"), "the footer's keys")
        footer = text_of(app, "Footer")
        assert "E-STOP" in footer and "Start" in footer and "Quit" in footer
        assert "Reset" not in footer  # only while an e-stop or a fault is latched

    run_app(tmp_path, scenario)


def test_out_of_range_and_non_numeric_inputs_are_refused_and_nothing_is_sent(tmp_path):
    async def scenario(app: BenchApp, pilot: Pilot[Any]) -> None:
        assert app.screen.has_class("-narrow")  # the 80x24 layout
        await settled_status(app, pilot)
        sent = commands_sent(app)
        amplitude = app.query_one("#amplitude", Input)
        amplitude.value = "12"
        await click(pilot, "#start")
        await wait_until(pilot, lambda: "refused" in text_of(app, "#form-message"), "refusal")
        message = text_of(app, "#form-message")
        assert "12 deg is beyond the fin limit +-10 deg" in message
        assert amplitude.has_class("error")
        amplitude.value = "-"
        await pilot.press("f5")
        await wait_until(pilot, lambda: "not a number" in text_of(app, "#form-message"), "NaN")
        amplitude.value = "5"
        app.query_one("#cycles", Input).value = "0"
        await pilot.press("f5")
        await wait_until(pilot, lambda: "cycles: must be >= 1" in text_of(app, "#form-message"), "")
        await settled_status(app, pilot)
        assert sent() == 0  # no CONFIG, ARM or SETPOINT went out
        assert app.running is None and not (tmp_path / "results.json").exists()

    run_app(tmp_path, scenario, size=NARROW)


def test_square_test_shows_metrics_writes_results_and_quit_completes_the_session(tmp_path):
    async def scenario(app: BenchApp, pilot: Pilot[Any]) -> None:
        app.query_one("#amplitude", Input).value = "10"
        app.query_one("#freq", Input).value = "1"
        app.query_one("#cycles", Input).value = "2"
        await click(pilot, "#start")
        await wait_until(
            pilot, lambda: bool(app.book.entries) and app.running is None, "the test", 40.0
        )
        metrics = text_of(app, "#metrics")
        assert "square-1 pid: pass" in metrics, metrics
        assert "↑ mean" in metrics and "↓ mean" in metrics
        results = json.loads((tmp_path / "results.json").read_text())
        (entry,) = results["tests"]
        assert entry["name"] == "square-1" and entry["controller"] == "pid"
        assert entry["run"]["waveform"]["freq_hz"] == 1.0
        assert entry["fin"]["rising"]["n_edges"] >= 1 and entry["fin"]["falling"]["n_edges"] >= 1
        assert 0.05 < entry["fin"]["rising"]["rise_time_s"] < 0.5
        assert results["obc"]["emulated"] is True and results["passed"] is True
        assert f"{entry['fin']['rising']['rise_time_s']:.3f}" in metrics
        await pilot.press("ctrl+q")
        await wait_until(pilot, lambda: app.return_code is not None, "the app to exit")

    app = run_app(tmp_path, scenario)
    assert app.return_code == 0 and app.session is None
    session = read_session(tmp_path / "session.mcap")
    assert session.truncated is False
    kinds = [event.kind for event in session.events()]
    assert "test_start" in kinds and "test_end" in kinds


def test_estop_latches_until_reset_even_during_a_test_and_stop_disarms(tmp_path):
    async def scenario(app: BenchApp, pilot: Pilot[Any]) -> None:
        link = app.link
        await pilot.press("f12")  # idle: the OBC goes to ESTOP and stays there
        assert app.estop_latched  # shown as sent at once, before any answer
        await wait_until(pilot, lambda: link.state == p.ObcState.ESTOP, "ESTOP from the OBC")
        await wait_until(
            pilot, lambda: text_of(app, "#state").strip() == "ESTOP", "the ESTOP badge"
        )
        assert app.query_one("#state").has_class("state-estop")
        await wait_until(pilot, lambda: "acknowledged" in logged(app), "the ACK shown")
        await wait_until(pilot, lambda: "Reset" in text_of(app, "Footer"), "Reset in the footer")
        await settled_status(app, pilot)
        sent = commands_sent(app)
        await pilot.press("f5")
        await wait_until(pilot, lambda: "latched" in text_of(app, "#form-message"), "refusal")
        await settled_status(app, pilot)
        assert sent() == 0 and app.running is None
        await pilot.press("f9")
        await wait_until(pilot, lambda: link.state == p.ObcState.DISARMED, "the reset")
        await wait_until(pilot, lambda: not app.estop_latched, "the latch released")

        # a long sine: E-STOP while it streams ends it at once
        await click(pilot, "#wave-sine")
        app.query_one("#freq", Input).value = "0.2"
        app.query_one("#cycles", Input).value = "40"  # 200 s of OBC time
        # what F5 does; pilot.press() would wait for the CPU to idle, i.e. for the test to end
        app.action_start()
        await wait_until(pilot, lambda: link.state == p.ObcState.ARMED, "the fin to arm")
        reference = re.compile(r"ref(erence)?\s+(?P<value>\S+)")
        await wait_until(
            pilot,
            lambda: reference.search(text_of(app, "#live"))["value"][0] in "+-",
            "the applied reference shown while armed",
        )
        await pilot.press("f12")
        await wait_until(pilot, lambda: app.running is None, "the test to end")
        assert "stopped" in text_of(app, "#form-message") or "E-STOP" in text_of(
            app, "#form-message"
        )
        assert any(f.code == p.FaultCode.ESTOP for f in link.faults)
        # latched in the engine and on the OBC: no DISARM followed the ESTOP
        await settled_status(app, pilot)
        assert app.estop_latched and link.estop_latched
        assert link.state == p.ObcState.ESTOP
        await wait_until(pilot, lambda: app.query_one("#state").has_class("state-estop"), "badge")
        # the OBC still reports its last reference, but the fin is free: none is shown
        await wait_until(
            pilot,
            lambda: reference.search(text_of(app, "#live"))["value"] in ("\N{EN DASH}", "not"),
            "no reference shown after the E-STOP",
        )
        entry = json.loads((tmp_path / "results.json").read_text())["tests"][-1]
        assert entry["kind"] == "sine" and entry["passed"] is False and "error" in entry

        # Stop (Esc) brings the fin back to rest and disarms, without latching anything
        await pilot.press("f9")
        await wait_until(pilot, lambda: not app.estop_latched, "the reset")
        app.action_start()
        await wait_until(pilot, lambda: link.state == p.ObcState.ARMED, "the fin to arm")
        await pilot.press("escape")
        await wait_until(pilot, lambda: app.running is None, "the test to stop")
        assert "stopped by the operator" in text_of(app, "#form-message")
        await wait_until(pilot, lambda: link.state == p.ObcState.DISARMED, "DISARM")
        assert not app.estop_latched
        tests = json.loads((tmp_path / "results.json").read_text())["tests"]
        assert [t["name"] for t in tests] == ["sine-1", "sine-2"]

    run_app(tmp_path, scenario)
    session = read_session(tmp_path / "session.mcap")
    operator = [e.text for e in session.events() if e.kind == "operator"]
    assert operator == [
        "E-STOP pressed",
        "Reset pressed",
        "E-STOP pressed",
        "Reset pressed",
        "Stop pressed",
    ]
    ends = [e for e in session.events() if e.kind == "test_end"]
    starts = [e for e in session.events() if e.kind == "test_start"]
    assert len(starts) == len(ends) == 2  # every test_start has its test_end, with the reason
    assert [e.fields["status"] for e in ends] == ["estop", "stopped"]
    assert "stopped by the operator" in ends[1].fields["reason"]


def logged(app: BenchApp) -> str:
    return "\n".join(app.view.events)


def test_estop_read_by_the_input_thread_goes_out_while_the_app_is_busy(tmp_path):
    """F12 as the terminal's input thread reads it: the ESTOP reaches the OBC while the app's
    loop is blocked (keys queued before it, a slow redraw), once, and the key's action then
    shows it and its ACK."""

    async def scenario(app: BenchApp, pilot: Pilot[Any]) -> None:
        link = app.link
        key = threading.Timer(0.1, app._driver.process_message, [events.Key("f12", None)])
        key.start()
        deadline = time.monotonic() + 10
        while link.state != p.ObcState.ESTOP and time.monotonic() < deadline:
            time.sleep(0.01)  # the app's loop is held here: no key can reach an action
        assert link.state == p.ObcState.ESTOP
        await wait_until(pilot, lambda: "acknowledged" in logged(app), "the ACK shown")
        assert logged(app).count("E-STOP sent") == 1

    run_app(tmp_path, scenario)
    operator = [e.text for e in read_session(tmp_path / "session.mcap").events()]
    assert operator.count("E-STOP pressed") == 1, operator


FOCUS_TARGETS = ("#amplitude", "#freq", "#cycles", "#waveform", "#controller", "#start", "#stop")


def test_safety_keys_work_whatever_has_the_focus_even_while_typing(tmp_path):
    """E-STOP (F12), Reset (F9), Stop (Esc) and Quit (Ctrl+Q) from every focus position, with
    a value half typed into the focused field: no field swallows them, and typing never loses
    or changes a character."""

    async def scenario(app: BenchApp, pilot: Pilot[Any]) -> None:
        link = app.link
        for target in FOCUS_TARGETS:
            widget = app.query_one(target)
            widget.focus()
            await pilot.pause()
            assert app.focused is widget, target
            if isinstance(widget, Input):
                widget.value = ""
                await pilot.press(*"2.5")
                assert widget.value == "2.5"  # typed as is, never "25"
            await pilot.press("f12")
            await wait_until(pilot, lambda: link.state == p.ObcState.ESTOP, f"ESTOP at {target}")
            assert app.focused is widget  # the key did not move the focus either
            await pilot.press("f9")
            await wait_until(pilot, lambda: not app.estop_latched, f"reset at {target}")
            await wait_until(pilot, lambda: link.state == p.ObcState.DISARMED, "DISARMED")
        # typed values are checked as typed, and a corrected field clears its error
        cycles = app.query_one("#cycles", Input)
        cycles.focus()
        cycles.value = ""
        await pilot.press(*"2.5")
        await wait_until(
            pilot, lambda: "not a whole number" in text_of(app, "#form-message"), "the error"
        )
        assert cycles.has_class("error")
        await pilot.press("backspace", "backspace")
        await wait_until(pilot, lambda: not cycles.has_class("error"), "the error cleared")
        assert "not a whole number" not in text_of(app, "#form-message")
        # Stop from inside a field while a test runs
        app.query_one("#freq", Input).value = "0.2"
        app.query_one("#amplitude", Input).value = "5"
        cycles.value = "40"
        app.action_start()
        await wait_until(pilot, lambda: link.state == p.ObcState.ARMED, "the fin to arm")
        cycles.focus()
        await pilot.press("escape")
        await wait_until(pilot, lambda: app.running is None, "the test to stop")
        await wait_until(pilot, lambda: link.state == p.ObcState.DISARMED, "DISARM")
        # and Quit from inside a field
        await pilot.press("ctrl+q")
        await wait_until(pilot, lambda: app.return_code is not None, "the app to exit")

    app = run_app(tmp_path, scenario)
    assert app.return_code == 0
    session = read_session(tmp_path / "session.mcap")
    assert not session.truncated
    operator = [e.text for e in session.events() if e.kind == "operator"]
    assert operator.count("E-STOP pressed") == len(FOCUS_TARGETS)
    assert operator.count("Reset pressed") == len(FOCUS_TARGETS)


def test_the_console_stays_current_under_the_note_dialog_and_ctrl_n_cancels_it(tmp_path):
    async def scenario(app: BenchApp, pilot: Pilot[Any]) -> None:
        await pilot.press("ctrl+n")
        await wait_until(pilot, lambda: isinstance(app.screen, NoteScreen), "the note dialog")
        await pilot.press(*"half")
        app.action_estop()  # F12 with the dialog open: its state shows through
        await wait_until(
            pilot,
            lambda: text_of_widget(app.view.query_one("#state")).strip() == "ESTOP",
            "ESTOP under the dialog",
        )
        assert isinstance(app.screen, NoteScreen)
        await pilot.press("ctrl+n")
        await wait_until(pilot, lambda: app.screen is app.view, "the dialog closed")

    run_app(tmp_path, scenario)
    assert not [e for e in read_session(tmp_path / "session.mcap").events() if e.kind == "note"]


def test_a_killed_link_engine_is_said_with_the_recording_to_recover_and_exits_3(tmp_path):
    async def scenario(app: BenchApp, pilot: Pilot[Any]) -> None:
        await wait_until(pilot, lambda: "ref" in text_of(app, "#live"), "the live numbers")
        app.session.client.process.kill()
        await wait_until(pilot, lambda: "link engine ended" in logged(app), "the loss said")
        assert "bench recover" in logged(app) and "session.mcap" in logged(app)
        await wait_until(pilot, lambda: "REC STOPPED" in text_of(app, "#rec"), "REC stopped")
        await wait_until(pilot, lambda: "waiting for telemetry" in text_of(app, "#live"), "")
        await pilot.press("ctrl+q")
        await wait_until(pilot, lambda: app.return_code is not None, "the exit")

    app = run_app(tmp_path, scenario)
    assert app.return_code == 3


def test_the_terminal_closing_mid_test_ends_as_quit_does_keeping_the_test(tmp_path):
    """SIGHUP (the terminal window closed): the running test is stopped and kept in
    results.json, the fin brought to rest, the recording completed."""

    async def scenario(app: BenchApp, pilot: Pilot[Any]) -> None:
        await click(pilot, "#wave-sine")
        app.query_one("#freq", Input).value = "0.2"
        app.query_one("#cycles", Input).value = "40"
        app.action_start()
        await wait_until(pilot, lambda: app.link.state == p.ObcState.ARMED, "the fin to arm")
        os.kill(os.getpid(), signal.SIGHUP)  # the app's handler, on its loop, takes it
        await wait_until(pilot, lambda: app.return_code is not None, "the exit", 60)

    app = run_app(tmp_path, scenario)
    assert app.return_code == 128 + signal.SIGHUP
    (test,) = json.loads((tmp_path / "results.json").read_text())["tests"]
    # said as what happened: nobody pressed Stop
    assert test["passed"] is False and "the terminal closed (SIGHUP)" in test["error"]
    session = read_session(tmp_path / "session.mcap")
    assert session.complete
    (end,) = [e for e in session.events() if e.kind == "test_end"]
    assert end.fields["status"] == "stopped", end.fields
    assert end.fields["reason"] == "stopped: the terminal closed (SIGHUP)", end.fields
