"""The main screens as they look, at 80x24 and 160x48 (pytest-textual-snapshot; regenerate
with ``pytest tests/tui/test_tui_snapshots.py --snapshot-update`` and look at the SVGs).

The console runs on a fake session with fixed telemetry, health and configuration, and a
frozen clock, so that a snapshot changes only when the layout does; the workflows against the
real emulator are in test_tui_workflows.py. The lost-rows count (what benchmarks/tui_load.py
reports) is checked on the same fake session."""

from __future__ import annotations

import asyncio
import math
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

import protocol as p
from bench.runner import SessionOptions
from bench.telemetry import Scaling, TelemetryArrays
from bench.tui import app as app_module
from bench.tui.app import BenchApp
from bench.tui.operations import parse_sweep
from bench.tui.replay import RecordedRun, ReplayData
from bench.tui.screens import connect as connect_module
from bench.tui.widgets import panels

SIZES = {"80x24": (80, 24), "160x48": (160, 48)}
SCALING = Scaling(2000, 1024, 100.0, p.GearModel.CONSTANT, 0.01, 0.001, 6.0)
SESSION_PATH = Path("out/bench-20260101-120000/session.mcap")
HEALTH = {
    "rx_frames_per_s": 500.0,
    "tx_frames_per_s": 520.0,
    "rx_crc_failures": 0,
    "obc_crc_failures": 0,
    "rx_frames_lost": 0,
    "obc_frames_lost": 0,
    "rx_latency_p99_ms": 1.2,
    "rx_latency_p50_ms": 0.4,
    "clock_drift_ppm": 3.0,
    "obc_late_setpoints": 0,
    "host_stall_worst_ms": 4.0,
    "host_stall_max_ms": 1.0,
    "setpoint_lead_ms": 40.0,
}


def square_rows(seconds: float = 8.0) -> np.ndarray:
    """Ring rows (ROW_COLUMNS) of a +-10 deg, 0.5 Hz square and the fin following it."""
    n = int(seconds * 500)
    t = np.arange(n) / 500.0
    ref = np.where((t % 2.0) < 1.0, 10.0, -10.0)
    fin = np.empty(n)
    value = 0.0
    for k in range(n):  # a first-order lag, 60 ms, with a little overshoot-free droop
        value += (ref[k] * 0.97 - value) * (1 - math.exp(-0.002 / 0.06))
        fin[k] = value
    counts = np.rint((fin + 0.1) / 360.0 * 1024 * 100.0)
    u = np.clip((ref - fin) * 1.5, -2.5, 2.5)
    rows = np.zeros((n, 10), dtype=np.int64)
    rows[:, 0] = np.arange(n) * 4 + 20_000
    rows[:, 1] = np.rint(ref * 1000)
    rows[:, 2] = counts
    rows[:, 3] = np.rint(fin / 0.01)
    rows[:, 4] = np.rint(-0.2 * fin / 0.001)
    rows[:, 5] = np.rint(u * 1000)
    rows[:, 6] = np.rint(u / 2.5 * 6000)
    rows[:, 7] = int(p.ObcState.DISARMED)
    rows[:, 8] = 0x10
    rows[:, 9] = 1_700_000_000_000_000_000 + np.arange(n) * 2_000_000
    return rows


class FakeLink:
    """What the console reads of a RemoteLink, fixed."""

    def __init__(self) -> None:
        self.ident = SimpleNamespace(firmware_name="SIM-OBC", firmware_version="0.1.0")
        self.lockstep, self.emulated = False, True
        self.config_report = p.ConfigReport.of(p.Config())
        self.health = SimpleNamespace(last=HEALTH)
        self.state, self.connected, self.disconnects = p.ObcState.DISARMED, True, 0
        self.estop_latched, self.running = False, ""
        self.recording_messages, self.recording_error = 123_456, ""
        self.faults: list[Any] = []
        self.nak_log: list[Any] = []
        self._rows = square_rows()

    def telemetry_since(self, cursor: int) -> tuple[int, np.ndarray]:
        return len(self._rows), self._rows[cursor:]

    def set_free_run(self, mode: str | None) -> None:
        pass


class FakeSession:
    def __init__(self) -> None:
        self.options = SessionOptions(out_dir=SESSION_PATH.parent)
        self.link = FakeLink()
        self.client = SimpleNamespace(alive=True, ended="")  # the link engine, running
        self.session_path = SESSION_PATH
        self.emulator_device = "/dev/pts/7"
        self.scaling = SCALING
        self.on_event = None


class SnapshotApp(BenchApp):
    """The console on a fake session (no engine, no emulator)."""

    def __init__(self) -> None:
        super().__init__(SessionOptions(out_dir=SESSION_PATH.parent))
        self.session = FakeSession()  # type: ignore[assignment]
        self.owns_session = False


@pytest.fixture
def frozen(monkeypatch, tmp_path):
    """A fixed clock for the event log and the recording badge, a recording of a fixed size,
    a fixed serial port list, and a working directory of its own."""
    monkeypatch.chdir(tmp_path)
    SESSION_PATH.parent.mkdir(parents=True)
    SESSION_PATH.write_bytes(b"\0" * 4_321_000)
    clock = SimpleNamespace(strftime=lambda _fmt: "12:00:00 ", monotonic=lambda: 1000.0)
    monkeypatch.setattr(panels, "time", clock)
    monkeypatch.setattr(app_module, "time", clock)
    monkeypatch.setattr(
        connect_module,
        "list_serial_ports",
        lambda: [("/dev/ttyUSB0", "FT232R USB UART [USB VID:PID=0403:6001]")],
    )


async def settle(pilot: Any) -> None:
    await pilot.pause(0.3)
    await pilot.pause(0.3)


@pytest.mark.parametrize("size", SIZES)
def test_connect_screen(snap_compare, frozen, size):
    app = BenchApp(SessionOptions(out_dir=SESSION_PATH.parent), connect=True)
    assert snap_compare(app, terminal_size=SIZES[size], run_before=settle)


@pytest.mark.parametrize("size", SIZES)
def test_console(snap_compare, frozen, size):
    async def run_before(pilot: Any) -> None:
        await settle(pilot)
        badge = pilot.app.view.rec_badge
        badge.started = 1000.0 - 83.0  # 0:01:23 recorded, shown now (not at the next 2 Hz tick)
        badge.show(messages=123_456, error="", compact=False)
        await settle(pilot)

    assert snap_compare(SnapshotApp(), terminal_size=SIZES[size], run_before=run_before)


@pytest.mark.parametrize("size", SIZES)
def test_console_sweep_with_the_bode_view(snap_compare, frozen, size):
    async def run_before(pilot: Any) -> None:
        app = pilot.app
        await settle(pilot)
        await pilot.press("f3")
        request = parse_sweep(
            {
                "sweep-freqs": "0.5:3.0:0.5",
                "sweep-amplitude": "10",
                "sweep-cycles": "2",
                "sweep-settle": "1",
                "sweep-controllers": "both",
                "sweep-profile": "standard",
            }
        )
        app.view.show_started(request)
        for controller, lag in (("pid", 1.0), ("mpid", 0.8)):
            for freq in request.freqs_hz:
                mag = -20 * math.log10(math.hypot(1, freq * lag / 1.5))
                fin = SimpleNamespace(
                    mag_db=mag,
                    phase_deg=-math.degrees(math.atan(freq * lag / 1.5)) * 1.6,
                    rate_limited=freq >= 2.5,
                )
                app.view.show_point(controller, freq, {"fin": fin})
        app.view.sweep_form.set_progress(0.5, "sweep pid 1.5 Hz")
        await settle(pilot)

    assert snap_compare(SnapshotApp(), terminal_size=SIZES[size], run_before=run_before)


@pytest.mark.parametrize("size", SIZES)
def test_replay_screen(snap_compare, frozen, size):
    rows = square_rows()
    columns = {name: rows[:, i] for i, name in enumerate(p_columns())}
    tel = TelemetryArrays.from_raw(columns, SCALING, columns["host_time_ns"])
    data = ReplayData(
        SESSION_PATH,
        tel,
        [RecordedRun("square-1 pid", "square", {"freq_hz": 0.5}, 10.5, 17.5)],
        message_count=48_210,
    )

    async def run_before(pilot: Any) -> None:
        from bench.tui.messages import ReplayLoaded
        from bench.tui.screens.replay import ReplayScreen

        await settle(pilot)
        screen = ReplayScreen("")
        await pilot.app.push_screen(screen)
        await settle(pilot)
        screen.post_message(ReplayLoaded(str(SESSION_PATH), data))
        await settle(pilot)
        pilot.app.screen.set_focus(None)
        await settle(pilot)

    assert snap_compare(SnapshotApp(), terminal_size=SIZES[size], run_before=run_before)


@pytest.mark.parametrize("size", SIZES)
def test_help_screen(snap_compare, frozen, size):
    assert snap_compare(SnapshotApp(), terminal_size=SIZES[size], press=["_", "f1", "_"])


def test_rows_the_ring_overwrote_before_the_ui_read_them_are_counted(frozen):
    rows = square_rows(2.0)  # 1000 rows

    class DroppingLink(FakeLink):
        """The ring's read_since: at most the newest rows, the cursor past all written."""

        def __init__(self) -> None:
            super().__init__()
            self.written = 0

        def telemetry_since(self, cursor: int) -> tuple[int, np.ndarray]:
            start = max(cursor, self.written - 100)  # a ring of 100 rows
            return self.written, rows[start : self.written]

    async def scenario() -> None:
        app = SnapshotApp()
        link = DroppingLink()
        app.session.link = link
        async with app.run_test(size=(160, 48)) as pilot:
            await pilot.pause(0.2)
            link.written = 300  # the first read: what came before the UI is not a loss
            app._poll()
            assert app.rows_lost == 0
            link.written = 350  # read in time
            app._poll()
            assert app.rows_lost == 0
            link.written = 600  # 250 written, the ring kept 100
            app._poll()
            assert app.rows_lost == 150
            assert app.trace is not None and app.trace.latest is not None
            await app.action_quit()

    asyncio.run(scenario())


def test_the_start_up_heap_is_out_of_the_collectors_sight_while_the_console_runs(frozen):
    import gc

    async def scenario() -> None:
        app = SnapshotApp()
        async with app.run_test(size=(80, 24)) as pilot:
            for _ in range(100):  # frozen after the first refresh once connected (later when busy)
                if app._frozen:
                    break
                await pilot.pause(0.1)
            assert gc.get_freeze_count() > 10_000  # the widget tree, styles, modules
            await app.action_quit()
        assert gc.get_freeze_count() == 0  # collectable again once the app has ended

    asyncio.run(scenario())


def test_the_trace_repaints_only_the_rows_new_data_changed(frozen):
    async def scenario() -> None:
        app = SnapshotApp()
        async with app.run_test(size=(160, 48)) as pilot:
            await pilot.pause(0.5)
            plot = app.view.trace_plot
            t, series = plot._t, [(values, "bold") for values, _style in plot._series]
            t_end = plot._t_end
            plot.set_data(t, series, t_end=t_end)
            await pilot.pause(0.2)
            builds, repaints = plot.builds, plot.repaints
            plot.set_data(t, series, t_end=t_end)  # the same picture: built, nothing repainted
            assert (plot.builds, plot.repaints) == (builds + 1, repaints)
            before = list(plot._lines)
            marked: list[Any] = []
            real_refresh = plot.refresh
            plot.refresh = lambda *regions, **kw: marked.append(regions) or real_refresh(*regions)
            plot.set_data(t, series, t_end=t_end - 0.25)  # a little earlier: some rows move
            assert plot.repaints == repaints + 1
            changed = {y for y, row in enumerate(plot._lines) if row != before[y]}
            assert 0 < len(changed) < len(before)
            assert marked and {region.y for region in marked[-1]} == changed  # those rows only
            await app.action_quit()

    asyncio.run(scenario())


def test_a_tab_key_switches_tabs_while_typing_in_a_field(frozen):
    """Found in tmux: F6 with the cursor in the amplitude field left the Test tab on (the field
    passed the focus to its neighbour, and the tabs followed the focus back)."""
    from textual.widgets import Input

    async def scenario() -> None:
        app = SnapshotApp()
        async with app.run_test(size=(80, 24)) as pilot:
            await pilot.pause(0.3)
            app.view.query_one("#amplitude", Input).focus()
            await pilot.press("9", "7")
            await pilot.press("f6")
            await pilot.pause(0.2)
            assert app.view.active_tab == "controller"
            await pilot.press("f2")
            await pilot.pause(0.2)
            assert app.view.active_tab == "test"
            assert app.view.query_one("#amplitude", Input).value == "97"  # nothing lost
            await app.action_quit()

    asyncio.run(scenario())


def p_columns() -> tuple[str, ...]:
    from bench.engine.ring import ROW_COLUMNS

    return ROW_COLUMNS
