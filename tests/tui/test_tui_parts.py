"""The terminal UI's parts that need no terminal: the form check, the trace buffer, the braille
plot, the metrics table, message merging and the import boundary."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from rich.console import Console

import protocol as p
from bench.analysis import AnalysisSettings, MetricStats, SineResponse, StepMetrics
from bench.errors import FormError
from bench.results import DirectionResult, DirectionStats, LimitCheck, SquareResult, TestResult
from bench.telemetry import Scaling
from bench.tui.live import TraceBuffer
from bench.tui.messages import RunDone, RunProgress
from bench.tui.operations import field_problem, parse_request, verdict_of
from bench.tui.plotting import BRAILLE_BITS, DotColumns, blanks_joined, braille_channels
from bench.tui.screens.pick_file import listed, picker_root
from bench.tui.widgets import braille_cells, metrics_table, nice_limit

SQUARE = {"waveform": "square", "controller": "pid", "amplitude": "10", "freq": "1", "cycles": "2"}
SCALING = Scaling(
    tick_rate_hz=2000,
    encoder_counts_per_rev=1024,
    gear_ratio=100.0,
    gear_model=p.GearModel.CONSTANT,
    pot_deg_per_lsb=0.01,
    load_nm_per_lsb=0.001,
    max_current_a=6.0,
)


def frames(start_tick: int, count: int, ref_mdeg: int = 1000) -> np.ndarray:
    """Telemetry rows as the link engine's ring holds them (ROW_COLUMNS)."""
    return np.array(
        [
            (start_tick + 4 * k, ref_mdeg, 0, 50, 0, 0, 0, p.ObcState.ARMED, 0x10, 0)
            for k in range(count)
        ],
        dtype=np.int64,
    )


def test_a_valid_form_gives_the_test_the_cli_would_run():
    request = parse_request(SQUARE)
    assert (request.kind, request.controller, request.amplitude_deg) == ("square", "pid", 10.0)
    assert (request.freq_hz, request.cycles, request.duration_s) == (1.0, 2, 2.0)
    assert request.raw_test("square-1")["freq_hz"] == 1.0
    step = parse_request({**SQUARE, "waveform": "step", "amplitude": "-5", "hold": "0.5"})
    assert step.amplitude_deg == -5.0 and step.hold_s == 0.5 and step.duration_s == 0.7


@pytest.mark.parametrize(
    ("changes", "field", "message"),
    [
        ({"amplitude": "10.5"}, "amplitude", "10.5 deg is beyond the fin limit +-10 deg"),
        ({"amplitude": "10.0000001"}, "amplitude", "amplitude 10.0000001 deg is beyond"),
        ({"amplitude": "9" * 20_000 + "x"}, "amplitude", "'" + "9" * 37 + "...' is not a"),
        ({"amplitude": "-12", "waveform": "step", "hold": "1"}, "amplitude", "beyond"),
        ({"amplitude": "abc"}, "amplitude", "'abc' is not a number"),
        ({"amplitude": ""}, "amplitude", "enter a number"),
        ({"amplitude": "nan"}, "amplitude", "must be finite"),
        ({"amplitude": "-3"}, "amplitude", "give it > 0 deg"),
        ({"freq": "0"}, "freq", "must be > 0 Hz"),
        ({"freq": "300", "waveform": "sine", "amplitude": "0.2"}, "freq", "Nyquist"),
        ({"freq": "20", "waveform": "sine"}, "freq", "rate limit 500.0 deg/s"),
        ({"cycles": "2.5"}, "cycles", "not a whole number"),
        ({"cycles": "0"}, "cycles", "must be >= 1"),
        ({"freq": "0.001", "cycles": "10"}, "cycles", "more than 3600 s"),
        ({"waveform": "step", "hold": "0"}, "hold", "must be > 0 s"),
        ({"waveform": "triangle"}, "waveform", "pick one of"),
        ({"amplitude": "1e-300"}, "amplitude", "1e-300 deg rounds to 0 on the wire"),
        ({"waveform": "sine", "cycles": "1"}, "cycles", "give at least 2"),
    ],
)
def test_invalid_entries_name_the_field_and_why(changes, field, message):
    with pytest.raises(FormError, match=re.escape(message)) as caught:
        parse_request({**SQUARE, **changes})
    assert caught.value.field == field


@pytest.mark.parametrize(
    ("name", "text", "problem"),
    [
        ("cycles", "2.5", "cycles: '2.5' is not a whole number"),  # never silently 25
        ("cycles", "2x", "cycles: '2x' is not a whole number"),  # letters are not dropped
        ("cycles", "0", "cycles: must be >= 1, got 0"),
        ("cycles", "", "cycles: enter a whole number"),  # as an empty number field says
        ("amplitude", "1e", "amplitude: '1e' is not a number (deg)"),
        ("amplitude", "1_0", "amplitude: '1_0' is not a number (deg)"),  # not 10
        ("freq", "-1", "frequency: must be > 0 Hz, got -1"),
        ("hold", "", "hold: enter a number (s)"),
    ],
)
def test_a_field_is_checked_as_typed(name, text, problem):
    assert field_problem(name, text) == problem


@pytest.mark.parametrize(
    ("name", "text"), [("cycles", "3"), ("amplitude", "-2.5"), ("freq", "1e-1"), ("hold", ".5")]
)
def test_a_corrected_field_has_no_problem(name, text):
    assert field_problem(name, text) is None


def test_a_smaller_obc_fin_limit_is_honoured():
    with pytest.raises(FormError, match=re.escape("beyond the fin limit +-8 deg")):
        parse_request({**SQUARE, "amplitude": "9"}, fin_limit_deg=8.0)


def test_trace_buffer_keeps_the_window_and_the_latest_sample():
    trace = TraceBuffer(SCALING, window_s=1.0, history_s=1.0)
    trace.add(frames(0, 1000))  # 2 s of 500 Hz telemetry
    assert trace.samples == 1000
    assert trace.t_s[-1] == pytest.approx(3996 / 2000)
    assert trace.t_s[-1] - trace.t_s[0] <= 1.0 + 1e-9 and len(trace.t_s) == 501
    assert trace.latest is not None
    assert trace.latest.ref_deg == 1.0 and trace.latest.pot_deg == pytest.approx(0.5)
    assert trace.latest.state == p.ObcState.ARMED
    assert trace.latest.flag_names == ["driver_enabled"]
    trace.add(frames(0, 10, ref_mdeg=-2000))  # the OBC restarted: its clock began again
    assert len(trace.t_s) == 10 and trace.ref_deg[-1] == -2.0


def test_braille_plot_draws_a_square_edge_as_a_vertical_line():
    t = np.arange(200) / 100.0  # 2 s
    y = np.where(t < 1.0, -10.0, 10.0)
    cells = braille_cells(t, y, t_end=t[-1], window_s=2.0, ylim=12.0, rows=6, cols=20)
    assert cells.shape == (6, 20)
    edge_column = cells[:, 9:11]
    assert np.count_nonzero(edge_column.any(axis=1)) == 6  # the edge spans every row
    assert cells[0, 15] != 0 and cells[-1, 15] == 0  # high level drawn at the top only
    assert np.all((cells >= 0) & (cells <= 0xFF))
    assert not braille_cells(t, y, t_end=100.0, window_s=2.0, ylim=12, rows=3, cols=5).any()


def _braille_by_dots(t, y, t_end, window_s, ylim, rows, cols):
    """braille_cells the long way: every dot of every cell lit from each dot column's
    min/max row, joined to the sample before, then summed to its braille bits."""
    low_y, high_y = (-ylim, ylim) if isinstance(ylim, float) else ylim
    dot_rows, dot_cols = rows * 4, cols * 2
    t0 = t_end - window_s
    first = max(int(np.searchsorted(t, t0)) - 1, 0)
    last = int(np.searchsorted(t, t_end, side="right"))
    dots = np.zeros((dot_rows, dot_cols), dtype=bool)
    if last - first < 1 or (last - first == 1 and t[first] < t0):
        return np.zeros((rows, cols), dtype=np.int64)
    scaled = np.nan_to_num((high_y - y) / ((high_y - low_y) or 1.0) * (dot_rows - 1), nan=-1.0)
    dot_row = np.clip(np.rint(scaled).astype(np.int64), 0, dot_rows - 1)
    for k in range(first, last):
        c = min(max(int((t[k] - t0) / window_s * dot_cols), 0), dot_cols - 1)
        before = dot_row[k - 1] if k > first else dot_row[k]
        lo, hi = sorted((before, dot_row[k]))
        dots[lo : hi + 1, c] = True
    cells = np.zeros((rows, cols), dtype=np.int64)
    for r, a, s, b in np.argwhere(dots.reshape(rows, 4, cols, 2)):
        cells[r, s] |= BRAILLE_BITS[a, b]
    return cells


def test_braille_cells_light_the_dots_each_column_spans():
    rng = np.random.default_rng(7)
    for case in range(300):
        n = int(rng.integers(1, 400))
        t = np.sort(rng.uniform(0.0, 12.0, n))
        y = rng.normal(0.0, 6.0, n) if case % 2 else np.where(np.sin(3 * t) > 0, 9.0, -9.0)
        y[rng.integers(0, n, 2)] = np.nan if case % 5 == 0 else y[0]
        rows, cols = int(rng.integers(1, 12)), int(rng.integers(1, 60))
        ylim = float(rng.uniform(1, 20)) if case % 3 else (-float(rng.uniform(0, 20)), 8.0)
        args = (t, y, float(rng.uniform(0, 14)), float(rng.choice([2.0, 10.0])), ylim, rows, cols)
        expected = _braille_by_dots(*args)
        assert np.array_equal(braille_cells(*args), expected), case
        columns = DotColumns.of(t, args[2], args[3], cols)  # as a plot shares them
        assert np.array_equal(braille_cells(*args, columns=columns), expected), case


def test_a_plots_channels_drawn_at_once_are_each_drawn_as_alone():
    rng = np.random.default_rng(11)
    for case in range(100):
        n = int(rng.integers(1, 400))
        t = np.sort(rng.uniform(0.0, 12.0, n))
        ys = rng.normal(0.0, 6.0, (int(rng.integers(1, 5)), n))
        ys[0, rng.integers(0, n, 2)] = np.nan
        rows, cols = int(rng.integers(1, 12)), int(rng.integers(1, 60))
        t_end, window_s = float(rng.uniform(0, 14)), float(rng.choice([2.0, 10.0]))
        columns = DotColumns.of(t, t_end, window_s, cols)
        if columns is None:
            continue
        cells = braille_channels(columns, columns.window(ys), 9.0, rows, cols)
        alone = [_braille_by_dots(t, y, t_end, window_s, 9.0, rows, cols) for y in ys]
        assert np.array_equal(cells, np.stack(alone)), case


def test_blank_cells_join_the_channel_drawn_beside_them():
    owner = np.array([[0, 2, 0, 0, 1, 0], [0, 0, 0, 0, 0, 0], [0, 0, 0, 3, 0, 0]])
    drawn = np.array([[0, 1, 0, 0, 1, 0], [0, 0, 0, 0, 0, 0], [0, 0, 0, 1, 0, 0]], dtype=bool)
    joined = blanks_joined(owner, drawn)
    # a drawn cell keeps its channel; a blank takes the one on its left, leading ones the right
    assert joined.tolist() == [[2, 2, 2, 2, 1, 1], [0, 0, 0, 0, 0, 0], [3, 3, 3, 3, 3, 3]]


def test_nice_axis_limits():
    assert [nice_limit(v) for v in (0.01, 0.9, 4.0, 9.7, 10.0, 11.5, 60)] == [
        1.0,
        1.0,
        5.0,
        10.0,
        12.0,
        12.0,
        90.0,
    ]


def render(table) -> str:
    console = Console(width=60, record=True)
    console.print(table)
    return console.export_text()


def _edge(t_s: float, rise_s: float, settling_s: float, overshoot_pct: float) -> StepMetrics:
    nan = float("nan")
    return StepMetrics(t_s, 1, -10.0, 10.0, -10.0, 20.0, rise_s, settling_s, 1.0, overshoot_pct,
                       10.0, nan, 0.1, 140.0, 1.0, 500)  # fmt: skip


def _direction(edges: tuple[StepMetrics, ...]) -> DirectionResult:
    stat = MetricStats(len(edges), 0.0, 0.0, 0.0, 0.0, float("nan"))
    first = edges[0]
    return DirectionResult(
        n_edges=len(edges),
        rise_time_s=first.rise_time_s,
        settling_time_s=first.settling_time_s,
        overshoot_pct=first.overshoot_pct,
        peak_time_s=first.peak_time_s,
        steady_state_error_deg=first.steady_state_error_deg,
        peak_rate_deg_s=first.peak_rate_deg_s,
        stats=DirectionStats(*(stat,) * 6),
        edges=edges,
    )


def test_metrics_table_lists_every_square_edge_and_the_means():
    rising = _direction((_edge(1.0, 0.167, 0.3, 0.0),))
    falling = _direction((_edge(0.5, 0.2, float("nan"), 1.5),))
    entry = TestResult(
        "square", "square", 1, AnalysisSettings(), True, fin=SquareResult(2, rising, falling)
    )
    lines = render(metrics_table(entry)).splitlines()
    assert lines[1].split()[:2] == ["↓", "0.50"]  # edges in time order
    assert lines[2].split()[:3] == ["↑", "1.00", "0.167"]
    assert "n=1" in lines[3] and "\N{EN DASH}" in lines[4]  # an undefined metric


def test_metrics_table_for_a_sine_shows_magnitude_and_phase():
    def response(mag_db: float, phase_deg: float, rate_limited: bool) -> SineResponse:
        nan = float("nan")
        values = (1.0, 1.0, mag_db, phase_deg, 10.0, 10.0, 0.0, 0.0, 1.0, 10, 0.01, 0.0, 0.0)
        return SineResponse(*values, 50.0, rate_limited, nan, nan, 2, 1.0, 1.0, 3.0, 1000)

    entry = TestResult(
        "sine",
        "sine",
        1,
        AnalysisSettings(),
        True,
        fin=response(-0.25, -12.34, False),
        motor_side=response(0.1, -10.0, True),
    )
    text = render(metrics_table(entry))
    assert "-0.25" in text and "-12.3" in text and "yes" in text


def test_progress_messages_merge_but_results_do_not():
    assert RunProgress(0.6).can_replace(RunProgress(0.5))
    assert not RunProgress(0.6).can_replace(RunDone(None))  # type: ignore[arg-type]


def test_the_ui_helpers_import_no_textual():
    code = (
        "import json, sys, bench.tui, bench.tui.operations, bench.tui.live, bench.tui.summary; "
        "print(json.dumps('textual' in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert json.loads(out.stdout) is False


def test_the_file_picker_shows_folders_and_toml_files_only_and_no_hidden_ones(tmp_path):
    for name in ("a.toml", "B.TOML", "notes.txt", ".hidden.toml", "session.mcap"):
        (tmp_path / name).write_text("")
    for name in ("sub", ".git"):
        (tmp_path / name).mkdir()
    assert sorted(path.name for path in tmp_path.iterdir() if listed(path)) == [
        "B.TOML",
        "a.toml",
        "sub",
    ]


def test_the_file_picker_opens_at_the_fields_folder_else_campaigns_else_here(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert picker_root("") == tmp_path.resolve()
    (tmp_path / "campaigns").mkdir()
    assert picker_root("") == tmp_path.resolve() / "campaigns"
    assert picker_root("nowhere/x.toml") == tmp_path.resolve() / "campaigns"
    (tmp_path / "mine").mkdir()
    assert picker_root(str(tmp_path / "mine" / "x.toml")) == tmp_path.resolve() / "mine"


def test_a_failed_test_is_said_with_the_checks_that_failed_and_their_values():
    def entry(*checks: LimitCheck) -> TestResult:
        passed = all(c.passed for c in checks)
        return TestResult("chirp-1", "chirp", 1, AnalysisSettings(), passed, limits=checks)

    assert verdict_of(entry(LimitCheck("no late setpoint", 0.0, True))) == "pass"
    failed = entry(
        LimitCheck("no late setpoint", 946.0, False),
        LimitCheck("rms error < 1", None, False, controller="pid"),
        LimitCheck("echoed reference = setpoints sent", 945.0, False),
        LimitCheck("no fault", 0.0, True),
    )
    assert verdict_of(failed) == (
        "FAIL: no late setpoint (946); pid rms error < 1 (undefined) and 1 more"
    )


def test_a_replayed_file_with_a_damaged_stretch_skipped_is_not_called_complete():
    from bench.tui.replay import ReplayData

    class NoTelemetry:
        t_s = np.zeros(0)

        def __len__(self) -> int:
            return 0

    skipped = "7760 bytes at byte 21678 skipped (chunk at byte 21678: CRC mismatch)"
    data = ReplayData(Path("s.mcap"), NoTelemetry(), damage=skipped)  # type: ignore[arg-type]
    assert f"damaged: {skipped}" in data.describe()
    assert "complete" in ReplayData(Path("s.mcap"), NoTelemetry()).describe()  # type: ignore[arg-type]
