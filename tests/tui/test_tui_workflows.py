"""The operator console's workflows driven by Textual's Pilot against the real embedded
emulator (lockstep), typing into fields key by key as a person does: connect, gains, a sweep
that fills the Bode view, a campaign (and stopping one), replay of a session this test recorded,
help, the command palette, the trace's pause / window / channels, notes, a full-rate chirp,
and resizing."""

from __future__ import annotations

import asyncio
import json
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import pytest
from textual.pilot import Pilot
from textual.widgets import DataTable, Input
from tui.test_tui_app import click, commands_sent, settled_status, text_of, wait_until

import protocol as p
from bench.runner import SessionOptions
from bench.sessionfile.reader import read_session
from bench.tui.app import BenchApp
from bench.tui.plotting import BodePoint
from bench.tui.screens.connect import ConnectScreen
from bench.tui.screens.help import HelpScreen
from bench.tui.screens.pick_file import CampaignTree, PickFileScreen
from bench.tui.screens.replay import ReplayScreen
from bench.tui.widgets.choice import Tick
from bench.tui.widgets.plot import BodePlot

pytestmark = pytest.mark.e2e

WIDE, NARROW, BIG = (120, 35), (80, 24), (160, 48)


def run(
    tmp_path: Path,
    scenario: Callable[[BenchApp, Pilot[Any]], Awaitable[None]],
    size: tuple[int, int] = WIDE,
    *,
    connect: bool = False,
) -> BenchApp:
    """``scenario`` on an app of its own (lockstep emulator); the session always closed."""
    app = BenchApp(SessionOptions(lockstep=True, seed=1, out_dir=tmp_path), connect=connect)

    async def main() -> None:
        async with app.run_test(size=size) as pilot:
            if not connect:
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


async def type_into(pilot: Pilot[Any], app: BenchApp, selector: str, text: str) -> None:
    """Focus a field, clear it and type ``text`` key by key."""
    field = app.screen.query_one(selector, Input)
    field.focus()
    await pilot.pause()
    await pilot.press("ctrl+a", "ctrl+k")  # home, delete to the end (the field's own keys)
    await pilot.press(*["space" if c == " " else c for c in text])
    assert field.value == text, (selector, field.value)


def flat(app: BenchApp, selector: str) -> str:
    """A widget's text with its lines joined (a message may wrap to two lines)."""
    return " ".join(text_of(app, selector).split())


def shown(app: BenchApp, selector: str) -> str:
    """What the screen shows over a widget's region (a container's children included)."""
    region = app.screen.query_one(selector).region
    strips = app.screen._compositor.render_strips()
    return "\n".join(
        strip.text[region.x : region.right] for strip in strips[region.y : region.bottom]
    )


def test_connect_screen_failure_stays_with_the_reason_then_the_emulator_connects(tmp_path):
    async def scenario(app: BenchApp, pilot: Pilot[Any]) -> None:
        screen = app.screen
        assert isinstance(screen, ConnectScreen)
        assert screen.source == "emulator"  # preselected: one Enter from a running emulator
        assert shown(app, "#source").count("●") == 1  # the choice shows without colour
        await click(pilot, "#source-url")
        await type_into(pilot, app, "#url", "socket://127.0.0.1:9")  # nothing listens there
        await pilot.press("enter")
        await wait_until(
            pilot,
            lambda: "not connected" in text_of(app, "#connect-status") and bool(app.open_error),
            "the failure",
            60.0,
        )
        assert app.screen is screen and app.return_code is None  # still here, never exits
        await type_into(pilot, app, "#url", "ftp://nowhere")
        await pilot.press("enter")
        await wait_until(pilot, lambda: "not a pyserial URL" in text_of(app, "#connect-status"), "")
        await click(pilot, "#source-emulator")
        lockstep = app.screen.query_one("#lockstep", Tick)
        was_lockstep = lockstep.value
        lockstep.value = False  # in real time, a speed the link cannot keep fed ...
        await type_into(pilot, app, "#speed", "1e9")  # ... is refused at once, by its field
        await pilot.press("enter")
        await wait_until(pilot, lambda: "use at most 10" in flat(app, "#connect-status"), "")
        assert app.screen is screen
        await type_into(pilot, app, "#speed", "1e-9")  # ... as is one it cannot wait for
        await pilot.press("enter")
        await wait_until(pilot, lambda: "use at least 0.1" in flat(app, "#connect-status"), "")
        assert app.screen is screen
        lockstep.value = was_lockstep
        await type_into(pilot, app, "#speed", "1")
        app.screen.query_one("#connect").focus()
        await pilot.press("enter")
        await wait_until(pilot, lambda: app.screen is app.view, "the console", 60.0)
        await wait_until(pilot, lambda: "SIM-OBC" in text_of(app, "#ident"), "the identity")
        await wait_until(pilot, lambda: "REC" in text_of(app, "#rec"), "the recording badge")
        assert "session.mcap" in text_of(app, "#rec")

    run(tmp_path, scenario, NARROW, connect=True)
    assert read_session(tmp_path / "session.mcap").truncated is False


def test_the_connect_screen_reaches_an_obc_on_a_can_bus(sim_obc, tmp_path):
    """Issue 12: the CAN bus as a source beside the emulator, serial ports and URLs (what
    ``bench --can`` gives), its spec checked as typed in."""
    obc = sim_obc("--can-slcan-pty", "--seed", "2")

    async def scenario(app: BenchApp, pilot: Pilot[Any]) -> None:
        await click(pilot, "#source-can")
        assert not app.screen.query_one("#baud-row").display  # the bit rate is in the spec
        await type_into(pilot, app, "#can", "nonsense")
        await pilot.press("enter")
        await wait_until(
            pilot, lambda: "expected INTERFACE:CHANNEL" in text_of(app, "#connect-status"), ""
        )
        await type_into(pilot, app, "#can", f"slcan:{obc.port}@1000000")
        await pilot.press("enter")
        await wait_until(pilot, lambda: app.screen is app.view, "the console", 60.0)
        await wait_until(pilot, lambda: "SIM-OBC" in text_of(app, "#ident"), "the identity")

    run(tmp_path, scenario, NARROW, connect=True)
    session = read_session(tmp_path / "session.mcap")
    assert session.metadata["session"]["port"] == f"can:slcan:{obc.port}@1000000"
    assert len(session.can_frames.arbitration_id) > 0  # the bus's frames recorded


def test_apply_gains_shows_the_ack_and_the_new_hash_and_a_bad_gain_is_refused(tmp_path):
    async def scenario(app: BenchApp, pilot: Pilot[Any]) -> None:
        await pilot.press("f6")
        link = app.link
        old_hash = link.config_report.config_hash
        await settled_status(app, pilot)
        sent = commands_sent(app)
        await type_into(pilot, app, "#kp", "-1")
        await wait_until(pilot, lambda: "Kp" in text_of(app, "#ctrl-message"), "as typed")
        await pilot.press("enter")
        await wait_until(pilot, lambda: "refused" in text_of(app, "#ctrl-message"), "refusal")
        assert "Kp: must be within [0, 1e+06] V/deg" in flat(app, "#ctrl-message")
        assert app.screen.query_one("#kp").has_class("error")
        await settled_status(app, pilot)
        assert sent() == 0
        await type_into(pilot, app, "#kp", "2.5")
        await type_into(pilot, app, "#kd", "0.05")
        await click(pilot, "#ctrl-kind-mpid")
        await click(pilot, "#apply")
        await wait_until(pilot, lambda: "ACK" in text_of(app, "#ctrl-message"), "the ACK")
        report = link.config_report
        assert report.kp_v_per_deg == pytest.approx(2.5)
        assert report.kd_v_s_per_deg == pytest.approx(0.05)
        assert report.controller == p.ControllerKind.MPID
        assert report.config_hash != old_hash
        assert f"{report.config_hash:08x}" in flat(app, "#ctrl-message")
        assert "mpid" in text_of(app, "#ctrl-config")
        assert f"{report.config_hash:08x}" in text_of(app, "#ctrl-config")

    run(tmp_path, scenario, NARROW)


def test_a_nak_of_config_names_the_field_at_fault():
    from bench.errors import CommandRefusedError
    from bench.tui.operations import nak_field, nak_text

    index = p.Config._fields.index("ki_v_per_deg_s")
    nak = CommandRefusedError("refused", int(p.NakCode.BAD_CONFIG), index)
    assert nak_field(nak) == "ki"
    assert nak_text(nak) == "NAK bad_config: the OBC refused ki_v_per_deg_s"
    busy = CommandRefusedError("refused", int(p.NakCode.BUSY), 0)
    assert nak_field(busy) == "" and nak_text(busy) == "NAK busy (detail 0)"


def test_a_sweep_fills_the_bode_view_point_by_point_for_both_controllers(tmp_path):
    async def scenario(app: BenchApp, pilot: Pilot[Any]) -> None:
        await pilot.press("f3")
        await type_into(pilot, app, "#sweep-freqs", "0.5,1,2")
        await type_into(pilot, app, "#sweep-amplitude", "5")
        await type_into(pilot, app, "#sweep-cycles", "1")
        await type_into(pilot, app, "#sweep-settle", "0")
        await click(pilot, "#sweep-controllers-both")
        bode = app.screen.query_one("#bode", BodePlot)
        # each point as it reaches the view: was the sweep still running? (seen from the view,
        # not by polling, which a loaded machine can leave until every point is in)
        running_at_point: list[bool] = []
        add_point = bode.add_point

        def add_point_seen(point: BodePoint) -> None:
            running_at_point.append(app.running is not None)
            add_point(point)

        bode.add_point = add_point_seen  # type: ignore[method-assign]
        app.action_start()  # F5, without waiting for the CPU to idle
        await wait_until(
            pilot, lambda: app.running is None and bool(app.book.entries), "the sweep", 120.0
        )
        assert len(bode.points) == 6
        assert running_at_point[:5] == [True] * 5, running_at_point  # filled in as it ran
        assert {pt.controller for pt in bode.points} == {"pid", "mpid"}
        shown = text_of(app, "#bode")
        assert "●" in shown and "◆" in shown and "-3" in shown and "-90" in shown
        entry = app.book.entries[-1]
        assert entry.kind == "sweep" and set(entry.controllers) == {"pid", "mpid"}
        await wait_until(
            pilot, lambda: app.screen.query_one("#results-sweeps", DataTable).row_count == 2, ""
        )
        results = json.loads((tmp_path / "results.json").read_text())
        assert results["tests"][-1]["sweep"]["freqs_hz"] == [0.5, 1.0, 2.0]

    run(tmp_path, scenario, BIG)


def test_a_broadband_sweep_from_the_console(tmp_path):
    """The sweep form's method: a multisine, one record per controller (bench sweep
    --method multisine), its lines drawn in the Bode view once each record is analysed."""

    async def scenario(app: BenchApp, pilot: Pilot[Any]) -> None:
        await pilot.press("f3")
        await type_into(pilot, app, "#sweep-freqs", "1,2")
        await type_into(pilot, app, "#sweep-amplitude", "3")
        await click(pilot, "#sweep-controllers-both")
        await click(pilot, "#sweep-method-multisine")
        app.action_start()
        await wait_until(
            pilot, lambda: app.running is None and bool(app.book.entries), "the sweep", 120.0
        )
        bode = app.screen.query_one("#bode", BodePlot)
        assert sorted((pt.controller, pt.freq_hz) for pt in bode.points) == [
            ("mpid", 1.0), ("mpid", 2.0), ("pid", 1.0), ("pid", 2.0)
        ]  # fmt: skip
        assert "pass" in text_of(app, "#sweep-message"), text_of(app, "#sweep-message")
        await wait_until(  # listed in the Results tab, a row per controller
            pilot, lambda: app.screen.query_one("#results-sweeps", DataTable).row_count == 2, ""
        )
        (test,) = json.loads((tmp_path / "results.json").read_text())["tests"]
        assert test["sweep"]["method"] == "multisine"
        for controller in ("pid", "mpid"):
            points = test["controllers"][controller]["fin"]["points"]
            assert [pt["freq_hz"] for pt in points] == [1.0, 2.0]
            assert all(pt["coherence"] > 0.9 for pt in points)

    run(tmp_path, scenario, BIG)


CAMPAIGN = """
name = "ui"
description = "a short campaign for the UI test"

[[test]]
name = "square_short"
kind = "square"
controller = "pid"
amplitude_deg = 5.0
freq_hz = 1.0
cycles = 2
limits = ["rising.rise_time_s < 1.0", "falling.rise_time_s < 0.001"]

[[test]]
name = "step_short"
kind = "step"
controller = "mpid"
amplitude_deg = 3.0
hold_s = 0.5
"""

LONG_CAMPAIGN = """
name = "long"
[[test]]
name = "sine_long"
kind = "sine"
amplitude_deg = 5.0
freq_hz = 0.2
cycles = 40
[[test]]
name = "never_run"
kind = "step"
amplitude_deg = 3.0
hold_s = 0.5
"""


def test_a_campaign_runs_with_progress_per_test_and_its_limit_checks_pass_or_fail(tmp_path):
    path = tmp_path / "ui.toml"
    path.write_text(CAMPAIGN)
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "bad"\n[[test]]\nkind = "square"\nfreq_hz = -1\n')

    async def scenario(app: BenchApp, pilot: Pilot[Any]) -> None:
        await pilot.press("f4")
        await type_into(pilot, app, "#campaign-path", str(bad))
        await pilot.press("enter")
        await wait_until(
            pilot, lambda: "freq_hz: square: missing" in flat(app, "#campaign-message"), ""
        )  # the file's line and key, then the problem
        await type_into(pilot, app, "#campaign-path", str(path))
        await pilot.press("enter")
        await wait_until(pilot, lambda: "2 tests" in flat(app, "#campaign-message"), "load")
        tests = app.screen.query_one("#campaign-tests", DataTable)
        assert tests.row_count == 2
        app.action_start()
        await wait_until(pilot, lambda: app.running is not None, "the campaign to start")
        await wait_until(pilot, lambda: app.running is None, "the campaign", 120.0)
        # FAIL (the 1 ms rise time is meant to fail), and why, on screen: how many failed, the
        # first and its failed check (on two lines, once the message is laid out again)
        why = "campaign finished: FAIL: 1 of 2 failed; first square_short pid: falling.rise_time_s"
        await wait_until(pilot, lambda: why in flat(app, "#campaign-message"), why)
        statuses = [str(tests.get_row_at(i)[0]) for i in range(2)]
        assert statuses == ["FAIL", "pass"]
        assert "FAIL" in shown(app, "#campaign-tests")  # the verdict in sight, first
        limits = app.screen.query_one("#campaign-limits", DataTable)
        rows = [[str(c) for c in limits.get_row_at(i)] for i in range(limits.row_count)]
        assert ["pass", "square_short", "pid", "rising.rise_time_s < 1.0"] == rows[0][:4]
        assert any(r[3] == "falling.rise_time_s < 0.001" and r[0] == "FAIL" for r in rows)
        assert "FAIL" in shown(app, "#campaign-limits")
        results = json.loads((tmp_path / "results.json").read_text())
        assert [t["name"] for t in results["tests"]] == ["square_short", "step_short"]

        # a campaign stopped safely: the fin returns to rest and is disarmed, the rest not run
        path.write_text(LONG_CAMPAIGN)
        app.screen.query_one("#campaign-load").press()
        await wait_until(pilot, lambda: "long: 2 tests" in flat(app, "#campaign-message"), "")
        app.action_start()
        link = app.link
        await wait_until(pilot, lambda: link.state == p.ObcState.ARMED, "the fin to arm", 60.0)
        await pilot.press("escape")
        await wait_until(pilot, lambda: app.running is None, "the campaign to stop", 60.0)
        await wait_until(pilot, lambda: link.state == p.ObcState.DISARMED, "DISARM")
        assert "campaign stopped" in flat(app, "#campaign-message")
        assert not app.estop_latched
        statuses = [str(tests.get_row_at(i)[0]) for i in range(2)]
        assert statuses == ["FAIL", "not run"]

    run(tmp_path, scenario, BIG)
    names = [t["name"] for t in json.loads((tmp_path / "results.json").read_text())["tests"]]
    assert names == ["square_short", "step_short", "sine_long"]
    events = read_session(tmp_path / "session.mcap").events()
    assert [e.text for e in events if e.kind == "campaign"][-1].startswith("campaign long stopped")


@pytest.mark.parametrize("size", [NARROW, BIG], ids=["80x24", "160x48"])
def test_a_campaign_file_picked_in_the_file_picker_is_loaded_and_esc_changes_nothing(
    tmp_path, size
):
    picked = tmp_path / "ui.toml"
    picked.write_text(CAMPAIGN)
    (tmp_path / "more").mkdir()
    (tmp_path / ".hidden").mkdir()
    (tmp_path / "notes.txt").write_text("not a campaign")

    async def open_picker(app: BenchApp, pilot: Pilot[Any]) -> PickFileScreen:
        await click(pilot, "#campaign-browse")
        await wait_until(pilot, lambda: isinstance(app.screen, PickFileScreen), "the picker")
        screen = app.screen
        assert isinstance(screen, PickFileScreen)
        tree = screen.query_one(CampaignTree)
        await wait_until(pilot, lambda: len(tree.root.children) == 2, "the tree's entries")
        return screen

    async def scenario(app: BenchApp, pilot: Pilot[Any]) -> None:
        await pilot.press("f4")
        field = app.screen.query_one("#campaign-path", Input)
        await type_into(pilot, app, "#campaign-path", str(tmp_path / "x.toml"))
        screen = await open_picker(app, pilot)
        tree = screen.query_one(CampaignTree)
        assert [child.label.plain for child in tree.root.children] == ["more", "ui.toml"]
        # the whole dialog on screen, above the footer, at 80x24 too
        box = screen.query_one("#pick-box").region
        assert screen.region.contains_region(box)
        assert box.bottom <= screen.query_one("Footer").region.y
        assert str(tmp_path) in shown(app, "#pick-root") or size == NARROW
        assert "Backspace" in shown(app, "#pick-hint")
        # the safety keys work with the picker open: E-STOP, then Reset
        link = app.link
        await pilot.press("f12")
        assert app.estop_latched and app.screen is screen
        await wait_until(pilot, lambda: link.state == p.ObcState.ESTOP, "ESTOP from the OBC")
        await pilot.press("f9")
        await wait_until(pilot, lambda: not app.estop_latched, "the latch released")
        assert app.screen is screen
        # Esc: nothing picked, nothing loaded
        await pilot.press("escape")
        await wait_until(pilot, lambda: app.screen is app.view, "the picker to close")
        assert field.value == str(tmp_path / "x.toml")
        assert app.campaign is None and "tests" not in flat(app, "#campaign-message")
        # the file chosen with the keyboard: down to it, Enter
        screen = await open_picker(app, pilot)
        tree = screen.query_one(CampaignTree)
        for _ in range(5):
            node = tree.cursor_node
            if node is not None and node.data is not None and node.data.path == picked:
                break
            await pilot.press("down")
        assert "ui.toml" in shown(app, "#pick-file")
        await pilot.press("enter")
        await wait_until(pilot, lambda: app.screen is app.view, "the picker to close")
        assert field.value == str(picked)
        await wait_until(pilot, lambda: "2 tests" in flat(app, "#campaign-message"), "load")
        tests = app.screen.query_one("#campaign-tests", DataTable)
        assert [str(tests.get_row_at(i)[1]) for i in range(tests.row_count)] == [
            "square_short",
            "step_short",
        ]

    run(tmp_path, scenario, size)


def test_replay_of_the_session_this_test_recorded_and_analysis_of_a_span(tmp_path):
    async def scenario(app: BenchApp, pilot: Pilot[Any]) -> None:
        await type_into(pilot, app, "#amplitude", "8")
        await type_into(pilot, app, "#cycles", "2")
        app.action_start()
        await wait_until(pilot, lambda: bool(app.book.entries) and app.running is None, "", 60.0)
        live_metrics = text_of(app, "#metrics")
        assert "square-1 pid: pass" in live_metrics
        app.view.focus()  # no field focused: the arrows scrub
        await pilot.press("ctrl+o")
        screen = app.screen
        assert isinstance(screen, ReplayScreen)
        assert screen.query_one("#replay-path", Input).value == str(tmp_path / "session.mcap")

        async def reopened_with_the_test() -> None:  # the recorder closes chunks on time
            for _attempt in range(20):
                await wait_until(pilot, lambda: screen.data is not None, "the file read", 30)
                if screen.data.runs:
                    return
                screen.data = None
                screen.open(str(tmp_path / "session.mcap"))
                await pilot.pause(0.5)
            raise AssertionError("the replay never listed the test")

        await reopened_with_the_test()
        (run_,) = screen.data.runs
        assert run_.name == "square-1 pid" and run_.kind == "square"
        await wait_until(pilot, lambda: "1 test(s)" in text_of(app, "#replay-info"), "")
        # the file this bench is writing is not called damaged
        assert screen.data.recording_now and "being recorded now" in flat(app, "#replay-info")
        position = screen.view.paused_at_s
        screen.query_one("#replay-runs").focus()
        await pilot.pause()
        await pilot.press("enter")  # analyse the highlighted test
        await wait_until(pilot, lambda: "↑ mean" in text_of(app, "#replay-metrics"), "", 30)
        assert "replay" in text_of(app, "#replay-metrics")
        app.screen.set_focus(None)
        await pilot.press("pageup")  # scrub back a window
        assert screen.view.paused_at_s < position
        await pilot.press("end")
        assert screen.view.paused_at_s == pytest.approx(screen.data.t_last_s)
        # a span typed by hand, analysed as a step: a bad span is named, not a crash
        await type_into(pilot, app, "#span-from", "5")
        await type_into(pilot, app, "#span-to", "1")
        await pilot.press("enter")
        await wait_until(pilot, lambda: "must be after" in text_of(app, "#span-message"), "")
        await pilot.press("ctrl+o")  # back to the console, the session still live
        assert app.screen is app.view
        await wait_until(pilot, lambda: "DISARMED" in text_of(app, "#state"), "")

    run(tmp_path, scenario, BIG)


def test_replay_from_the_connect_screen_without_a_session(tmp_path):
    from bench.tui.replay import load_replay

    async def record(app: BenchApp, pilot: Pilot[Any]) -> None:
        await pilot.press("f5")
        await wait_until(pilot, lambda: bool(app.book.entries) and app.running is None, "", 60.0)

    first = tmp_path / "first"
    run(first, record)
    assert load_replay(first / "session.mcap").runs  # complete after quit

    async def scenario(app: BenchApp, pilot: Pilot[Any]) -> None:
        assert isinstance(app.screen, ConnectScreen)
        await pilot.press("ctrl+o")
        screen = app.screen
        assert isinstance(screen, ReplayScreen)
        await type_into(pilot, app, "#replay-path", str(first / "session.mcap"))
        await pilot.press("enter")
        await wait_until(pilot, lambda: screen.data is not None, "the file", 30)
        assert text_of(app, "#replay-runs").count("square-1") == 1
        await type_into(pilot, app, "#replay-path", str(tmp_path / "missing.mcap"))
        await pilot.press("enter")
        await wait_until(pilot, lambda: "cannot replay" in text_of(app, "#replay-info"), "")
        await pilot.press("escape")  # nothing to stop: Esc leaves the replay
        assert isinstance(app.screen, ConnectScreen)

    run(tmp_path / "second", scenario, NARROW, connect=True)


def test_help_palette_pause_window_channels_note_and_resize(tmp_path):
    async def scenario(app: BenchApp, pilot: Pilot[Any]) -> None:
        await pilot.press("f1")
        assert isinstance(app.screen, HelpScreen)
        assert "E-STOP" in shown(app, "#help") and "Ctrl+P" in shown(app, "#help")
        await pilot.press("f1")
        assert app.screen is app.view
        # "?" opens help only when no field takes it; typed into a field it is a character
        amplitude = app.screen.query_one("#amplitude", Input)
        amplitude.focus()
        await pilot.press("question_mark")
        assert amplitude.value.endswith("?") and app.screen is app.view
        app.screen.set_focus(None)
        await pilot.press("question_mark")
        assert isinstance(app.screen, HelpScreen)
        await pilot.press("escape")  # nothing to stop: closes the help
        assert app.screen is app.view
        amplitude.value = "10"
        # the command palette has every action
        await pilot.press("ctrl+p")
        await pilot.pause(0.3)
        await pilot.press(*"Sweep tab")
        await pilot.pause(0.5)
        await pilot.press("enter")
        await wait_until(pilot, lambda: app.view.active_tab == "sweep", "the palette's command")
        await pilot.press("f2")
        assert app.view.active_tab == "test"
        # pause: the view stops, the buffer does not
        trace = app.trace
        await pilot.press("f7")
        assert app.view.trace_view.paused
        assert "PAUSED" in text_of(app, "#view-state")
        frozen = app.view.trace_view.t_end(0.0)
        before = trace.samples
        await wait_until(pilot, lambda: trace.samples > before + 500, "more telemetry")
        assert app.view.trace_view.t_end(float(trace.t_s[-1])) == frozen
        app.screen.set_focus(None)  # a focused radio set or tab row would take the arrows
        await pilot.press("left")  # back in time while paused
        assert app.view.trace_view.offset_s > 0
        await pilot.press("f7")
        assert not app.view.trace_view.paused
        assert trace.t_s[-1] - trace.t_s[0] > 2.0  # nothing was lost while paused
        # window 10 -> 60 -> 2 s, and a channel switched off and on
        assert app.view.trace_view.window_s == 10.0
        await pilot.press("f8")
        assert app.view.trace_view.window_s == 60.0
        await pilot.press("f8")
        assert app.view.trace_view.window_s == 2.0
        await click(pilot, "#chan-enc")
        assert "enc" not in app.view.trace_view.channels
        assert "[ ]" in text_of(app, "#chan-enc").replace("▐ ▌", "[ ]")  # no colour needed
        await click(pilot, "#chan-enc")
        assert "enc" in app.view.trace_view.channels
        # zoom: the trace over the whole body, then the tabs, then back
        await pilot.press("f10")
        assert app.view.has_class("-zoom-plots")
        await pilot.press("f10", "f10")
        assert not app.view.has_class("-zoom-plots") and not app.view.has_class("-zoom-panel")
        # an operator note, typed
        await pilot.press("ctrl+n")
        await pilot.pause(0.2)
        assert app.screen.query_one("#note", Input).size.width >= 60  # the note in sight
        await pilot.press(*"fin", "space", *"2", "space", *"fitted", "enter")
        await wait_until(pilot, lambda: any("note: fin 2 fitted" in e for e in app.view.events), "")
        # resizing never crashes, at any size
        for size in ((80, 24), (40, 12), (160, 48), (100, 30), (80, 24)):
            await pilot.resize_terminal(*size)
            await pilot.pause(0.2)
        assert app.screen is app.view and app.view.has_class("-narrow")
        await wait_until(pilot, lambda: "ref" in text_of(app, "#live"), "the live numbers")

    run(tmp_path, scenario, BIG)
    notes = [e.text for e in read_session(tmp_path / "session.mcap").events() if e.kind == "note"]
    assert notes == ["fin 2 fitted"]


def test_a_full_rate_chirp_records_the_profile_and_a_csv_profile_runs(tmp_path):
    profile = tmp_path / "profile.csv"
    profile.write_text("t_s,ref_deg\n0,0\n0.5,4\n1.0,0\n")

    async def scenario(app: BenchApp, pilot: Pilot[Any]) -> None:
        await click(pilot, "#wave-chirp")
        await wait_until(  # only the chirp's fields are shown (once the choice has arrived)
            pilot, lambda: not app.screen.query_one("#freq").display, "the chirp's fields", 20.0
        )
        assert app.screen.query_one("#f0").display
        await type_into(pilot, app, "#amplitude", "4")
        await type_into(pilot, app, "#f0", "0.5")
        await type_into(pilot, app, "#f1", "2")
        await type_into(pilot, app, "#duration", "2")
        await click(pilot, "#profile-full-rate")
        app.action_start()
        await wait_until(pilot, lambda: len(app.book.entries) == 1 and not app.running, "", 60)
        await click(pilot, "#wave-csv")
        await click(pilot, "#profile-standard")
        await type_into(pilot, app, "#path", str(tmp_path / "nope.csv"))
        await pilot.press("enter")
        await wait_until(pilot, lambda: "refused" in text_of(app, "#form-message"), "refusal")
        await type_into(pilot, app, "#path", str(profile))
        await pilot.press("enter")
        await wait_until(pilot, lambda: len(app.book.entries) == 2 and not app.running, "", 60)

    run(tmp_path, scenario, WIDE)
    tests = json.loads((tmp_path / "results.json").read_text())["tests"]
    assert [t["kind"] for t in tests] == ["chirp", "custom"]
    assert tests[0]["run"]["telemetry_profile"] == "full-rate"
    assert tests[0]["run"]["samples"] >= 2 * 2000 * 0.95  # the 2 kHz samples, 4 per frame
    assert tests[1]["run"]["telemetry_profile"] == "standard"
    assert tests[0]["passed"] and tests[1]["passed"]
