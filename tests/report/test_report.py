"""bench.report: figures and the HTML report from synthetic results and telemetry.

The results are made the way bench/campaign.py makes them (bench.experiments.analyse_square on
the telemetry of each run, bench.analysis.summarise_sweep / compare_sweeps for the sweep), from
a rate-limited first-order response (square waves) and analytic first-order sweeps, so the
expected conclusions are known: the faster time constant settles sooner, the higher corner
frequency has the wider bandwidth. No OBC and no session file are needed: the session loader
is replaced by one returning the synthetic telemetry.
"""

from __future__ import annotations

import html
import json
import math
import os
import re
import shutil
import subprocess
import xml.etree.ElementTree as ET
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace
from typing import Any, cast

import numpy as np
import pytest
from matplotlib import image

import bench.report as report
import bench.report.build
import protocol as p
from bench import analysis
from bench.campaign import Limit, evaluate_limits
from bench.errors import UsageError
from bench.experiments import AnalysisSettings, analyse_square
from bench.report import SessionData, build_report, compare_with_paper, format_value
from bench.report.contents import sweeps
from bench.report.html import SECTIONS
from bench.results import (
    CampaignInfo,
    Gains,
    ObcInfo,
    ResultsDocument,
    RunRecord,
    SquareResult,
    SweepComparisonResult,
    SweepResult,
    SweepSpec,
    TestResult,
)
from bench.runner import WaveformRun
from bench.sessionfile.writer import Recorder
from bench.telemetry import TelemetryArrays
from protocol.scaling import fin_deg_to_encoder_count

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
TICK_HZ = 2000
TICKS_PER_SAMPLE = 4  # 500 Hz telemetry
RATE_LIMIT_DEG_S = 144.0
#: A low synthetic limit, so that the analytic sweeps have rate-limited points to mark
SWEEP_RATE_LIMIT_DEG_S = 80.0
AMPLITUDE_DEG = 10.0
SQUARE_HZ = 0.5
CYCLES = 2
FIRMWARE = "simobc"
START_HASH, END_HASH = "1a2b3c4d", "5e6f7a8b"


# ---------------------------------------------------------------------------- synthetic data


def square_run(tau_s: float, start_tick: int, backlash_deg: float = 0.1) -> TelemetryArrays:
    """A +-10 deg square wave (0.5 s at rest first) and a rate-limited first-order response."""
    n_rest = 250
    n = n_rest + round(CYCLES / SQUARE_HZ * TICK_HZ / TICKS_PER_SAMPLE)
    tick = start_tick + TICKS_PER_SAMPLE * np.arange(n, dtype=np.int64)
    t = tick / TICK_HZ
    phase = np.mod((t - t[n_rest]) * SQUARE_HZ, 1.0)
    ref = np.where(phase < 0.5, AMPLITUDE_DEG, -AMPLITUDE_DEG)
    ref[:n_rest] = 0.0
    dt = TICKS_PER_SAMPLE / TICK_HZ
    y = np.zeros(n)
    for k in range(1, n):
        rate = np.clip((ref[k - 1] - y[k - 1]) / tau_s, -RATE_LIMIT_DEG_S, RATE_LIMIT_DEG_S)
        y[k] = y[k - 1] + rate * dt
    motor = y + backlash_deg * np.sign(ref - y)
    zeros = np.zeros(n)
    return TelemetryArrays(
        tick=tick,
        t_s=t,
        ref_deg=ref,
        encoder_count=np.zeros(n, dtype=np.int64),
        motor_deg=motor * 395.0,
        encoder_fin_deg=motor,
        pot_deg=y,
        load_nm=zeros,
        u_v=zeros,
        current_a=zeros,
        state=np.full(n, 2, dtype=np.int64),
        flags=np.zeros(n, dtype=np.int64),
    )


def concatenate(parts: list[TelemetryArrays]) -> TelemetryArrays:
    return TelemetryArrays(
        **{
            name: np.concatenate([getattr(part, name) for part in parts])
            for name in TelemetryArrays.__dataclass_fields__
            if name != "host_time_ns"
        }
    )


def analyse(tel: TelemetryArrays, settings: AnalysisSettings) -> dict[str, Any]:
    """bench.experiments.analyse_square, which reads only ``run.telemetry``."""
    run = cast(WaveformRun, SimpleNamespace(telemetry=tel))
    return analyse_square(run, settings)


def run_record(controller: str, tel: TelemetryArrays) -> RunRecord:
    start, end = int(tel.tick[0]), int(tel.tick[-1]) + TICKS_PER_SAMPLE
    waveform = {"kind": "square", "amplitude_deg": AMPLITUDE_DEG, "freq_hz": SQUARE_HZ}
    return RunRecord(
        test=f"square {controller}",
        waveform={**waveform, "offset_deg": 0.0, "duty": 0.5, "cycles": CYCLES},
        controller=controller,
        gains=Gains(1.5, 0.1, 0.1),
        feedback="encoder",
        config_hash="0badc0de" if controller == "pid" else "feedf00d",
        start_tick=start,
        end_tick=end,
        duration_s=(end - start) / TICK_HZ,
        setpoints_sent=len(tel),
        samples=len(tel),
        telemetry_frames_expected=len(tel),
        telemetry_frames_missing=0,
        reference_echo_mismatches=0,
        late_setpoints=0,
    )


def square_entry(controller: str, tel: TelemetryArrays, settings: AnalysisSettings) -> TestResult:
    """A results.json square entry as bench.campaign.run_campaign writes it."""
    entry = TestResult(
        name="square",
        kind="square",
        repetition=1,
        settings=settings,
        passed=False,
        controller=controller,
        run=run_record(controller, tel),
        **analyse(tel, settings),
    )
    limits = (
        Limit.parse("rising.settling_time_s < 0.2"),
        Limit.parse("falling.overshoot_pct <= 5"),
    )
    checks = tuple(evaluate_limits(limits, entry))
    return replace(entry, limits=checks, passed=all(c.passed for c in checks))


def first_order_sweep(corner_hz: float, freqs: np.ndarray) -> analysis.SweepSummary:
    """Analytic closed loop 1/(1 + j f/fc) at 10 deg, flagged rate-limited where the peak
    output rate 2 pi f A |H| reaches SWEEP_RATE_LIMIT_DEG_S."""
    responses = []
    for f in freqs:
        h = 1.0 / complex(1.0, f / corner_hz)
        ratio = abs(h)
        peak_rate = 2 * math.pi * f * AMPLITUDE_DEG * ratio
        responses.append(
            analysis.SineResponse(
                freq_hz=float(f),
                mag_ratio=ratio,
                mag_db=20 * math.log10(ratio),
                phase_deg=math.degrees(math.atan2(h.imag, h.real)),
                ref_amplitude_deg=AMPLITUDE_DEG,
                out_amplitude_deg=AMPLITUDE_DEG * ratio,
                ref_offset_deg=0.0,
                out_offset_deg=0.0,
                thd_pct=0.5,
                thd_harmonics=10,
                residual_rms_deg=0.01,
                ref_residual_rms_deg=0.0,
                saturated_pct=0.0,
                peak_rate_deg_s=peak_rate,
                rate_limited=peak_rate >= SWEEP_RATE_LIMIT_DEG_S,
                mag_db_uncertainty=0.01,
                phase_deg_uncertainty=0.1,
                cycles_used=2,
                settle_s=1 / f,
                t_start_s=1 / f,
                t_stop_s=3 / f,
                n_samples=int(1000 / f),
            )
        )
    return analysis.summarise_sweep(responses)


def sweep_controller(controller: str, summary: analysis.SweepSummary) -> SweepResult:
    """As bench.experiments.sweep_results (one run summary: no telemetry is needed for a sweep
    report)."""
    return SweepResult(
        controller=controller,
        config_hash="0badc0de" if controller == "pid" else "feedf00d",
        gains=Gains(1.5, 0.1, 0.1),
        bandwidth_hz=summary.bandwidth_hz,
        bandwidth_is_lower_bound=summary.bandwidth_is_lower_bound,
        phase_90_hz=summary.phase_90_hz,
        peak_mag_db=summary.peak_mag_db,
        first_rate_limited_hz=summary.first_rate_limited_hz,
        fin=summary,
        motor_side=summary,
        runs=(
            RunRecord(
                test=f"sweep {controller} 1 Hz",
                waveform={"kind": "sine", "amplitude_deg": AMPLITUDE_DEG, "freq_hz": 1.0},
                controller=controller,
                gains=Gains(1.5, 0.1, 0.1),
                feedback="encoder",
                config_hash="0badc0de" if controller == "pid" else "feedf00d",
                start_tick=0,
                end_tick=6000,
                duration_s=3.0,
                setpoints_sent=1500,
                samples=1500,
                telemetry_frames_expected=1500,
                telemetry_frames_missing=0,
                reference_echo_mismatches=0,
                late_setpoints=0,
            ),
        ),
    )


def sweep_entry(pid_corner_hz: float, mpid_corner_hz: float) -> TestResult:
    freqs = np.round(np.arange(1, 31) * 0.1, 9)
    pid = first_order_sweep(pid_corner_hz, freqs)
    mpid = first_order_sweep(mpid_corner_hz, freqs)
    controllers = {"pid": sweep_controller("pid", pid), "mpid": sweep_controller("mpid", mpid)}
    limits = tuple(
        replace(item, controller=name)
        for name, results in controllers.items()
        for item in evaluate_limits((Limit.parse("bandwidth_hz > 1.5"),), results)
    )
    entry = TestResult(
        name="sweep",
        kind="sweep",
        repetition=1,
        settings=AnalysisSettings(),
        passed=all(item.passed for item in limits),
        limits=limits,
        sweep=SweepSpec(tuple(freqs.tolist()), AMPLITUDE_DEG, 0.0, 2),
        controllers=controllers,
        comparison=SweepComparisonResult.of("pid", "mpid", analysis.compare_sweeps(pid, mpid)),
    )
    return entry


def make_case(
    pid_tau_s: float, mpid_tau_s: float, pid_corner_hz: float, mpid_corner_hz: float
) -> tuple[ResultsDocument, TelemetryArrays]:
    settings = AnalysisSettings()
    pid_tel = square_run(pid_tau_s, start_tick=100_000)
    mpid_tel = square_run(mpid_tau_s, start_tick=int(pid_tel.tick[-1]) + 4000)
    tests = (
        square_entry("pid", pid_tel, settings),
        square_entry("mpid", mpid_tel, settings),
        sweep_entry(pid_corner_hz, mpid_corner_hz),
    )
    results = ResultsDocument(
        software_version="0.1.0",
        campaign=CampaignInfo("paper", "", "campaigns/paper.toml"),
        session="session.mcap",
        obc=ObcInfo(FIRMWARE, "1.2.3", "1.0", emulated=True, lockstep=True),
        config_hash_end=END_HASH,
        tests=tests,
        passed=all(test.passed for test in tests),
    )
    # some idle telemetry between the runs, as in a real session
    return results, concatenate([pid_tel, mpid_tel])


def edited(document: ResultsDocument, edit: Callable[[dict[str, Any]], None]) -> ResultsDocument:
    """``document`` with ``edit`` applied to its results.json, read back through the model."""
    data = document.to_json()
    edit(data)
    return ResultsDocument.from_json(data)


METADATA = {
    "session": {"software_version": "0.1.0", "emulated": "true", "campaign": "paper"},
    "obc_ident": {"firmware_name": FIRMWARE, "fw_major": "1", "fw_minor": "2", "fw_patch": "3"},
    "config_start": {"config_hash": START_HASH},
    "config_end": {"config_hash": END_HASH},
}


def write_source(directory: Path, results: ResultsDocument | dict[str, Any]) -> Path:
    """``results.json`` (a document, or raw JSON as an older writer left it) and an empty
    session file in ``directory``."""
    directory.mkdir(parents=True, exist_ok=True)
    text = results.dumps() if isinstance(results, ResultsDocument) else json.dumps(results)
    (directory / "results.json").write_text(text)
    (directory / "session.mcap").write_bytes(b"")  # read by the fake loader only
    return directory


def fake_loader(
    monkeypatch: pytest.MonkeyPatch, telemetry: TelemetryArrays, calls: list[Path] | None = None
) -> None:
    def load(path: Path) -> SessionData:
        if calls is not None:
            calls.append(Path(path))
        return SessionData(telemetry=telemetry, metadata=METADATA, path=Path(path))

    monkeypatch.setattr(bench.report.build, "load_session", load)


def fin(results: ResultsDocument, controller: str) -> SquareResult:
    test = next(t for t in results.tests if t.controller == controller)
    assert isinstance(test.fin, SquareResult)
    return test.fin


def settling(results: ResultsDocument, controller: str, direction: str) -> float:
    side = getattr(fin(results, controller), direction)
    return side.settling_time_s


def sweep_results(results: ResultsDocument) -> dict[str, SweepResult]:
    controllers = results.tests[2].controllers
    assert controllers is not None
    return controllers


def section(text: str, anchor: str) -> str:
    """The HTML of the page's section ``anchor``."""
    found = re.search(rf'<section id="{anchor}">(.*?)</section>', text, re.S)
    assert found, anchor
    return found.group(1)


# ---------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def faster_case() -> tuple[ResultsDocument, TelemetryArrays]:
    """The paper's outcome: the modified PID settles sooner and has the wider bandwidth."""
    return make_case(pid_tau_s=0.08, mpid_tau_s=0.05, pid_corner_hz=1.6, mpid_corner_hz=2.2)


@pytest.fixture(scope="module")
def built(
    tmp_path_factory: pytest.TempPathFactory, faster_case: tuple[ResultsDocument, TelemetryArrays]
) -> tuple[report.ReportResult, ResultsDocument, str]:
    results, telemetry = faster_case
    source = write_source(tmp_path_factory.mktemp("results"), results)
    with pytest.MonkeyPatch.context() as monkeypatch:
        fake_loader(monkeypatch, telemetry)
        result = build_report(source, source / "report")
    return result, results, result.html.read_text()


# ---------------------------------------------------------------------------- tests

#: Every figure of the synthetic case, in the order of the page: Figs 6 and 8, 7 and 9, 10, 11,
#: and the Bode view.
FIGURE_STEMS = (
    "square_rising",
    "square_rising_zoom",
    "square_falling",
    "square_falling_zoom",
    "sweep_magnitude",
    "sweep_phase",
    "sweep_bode",
)
SWEEP_FIGURES = {f"{stem}.{suffix}" for stem in FIGURE_STEMS[4:] for suffix in ("png", "svg")}


def test_synthetic_case_is_what_the_comparison_expects(faster_case):
    results, _ = faster_case
    for direction in ("rising", "falling"):
        assert settling(results, "mpid", direction) < settling(results, "pid", direction) - 0.05
    controllers = sweep_results(results)
    assert controllers["mpid"].bandwidth_hz > controllers["pid"].bandwidth_hz
    for values in controllers.values():
        assert math.isfinite(values.first_rate_limited_hz)


def test_figures_are_valid_png_and_svg(built):
    result, _, _ = built
    assert [path.name for path in result.figures] == [
        f"{stem}.{suffix}" for stem in FIGURE_STEMS for suffix in ("png", "svg")
    ]
    for path in result.figures:
        assert path.parent == result.out_dir and path.stat().st_size > 1000
        if path.suffix == ".png":
            assert path.read_bytes().startswith(PNG_SIGNATURE)
        else:
            root = ET.parse(path).getroot()
            assert root.tag.endswith("svg")


def test_html_is_self_contained(built):
    result, _, text = built
    assert result.html == result.out_dir / "report.html"
    assert text.startswith("<!DOCTYPE html>")
    assert "<style>" in text
    assert text.count('src="data:image/png;base64,') == len(FIGURE_STEMS)
    # no external assets: every src is a data URI, every link a file beside the page or an
    # anchor in it
    assert 'src="http' not in text and "<link" not in text and "<script" not in text
    ids = set(re.findall(r' id="([^"]+)"', text))
    for href in text.split('href="')[1:]:
        target = href.split('"')[0]
        if target.startswith("#"):
            assert target[1:] in ids, target
        else:
            assert (result.out_dir / target).is_file()


def test_sections_in_reading_order(built):
    """The verdict, the paper and the figures first; the tables next; identity and definitions
    last."""
    _, _, text = built
    order = re.findall(r'<section id="([^"]+)">', text)
    assert order == [
        "verdict",
        "paper",
        "figures",
        "steps",
        "sweeps",
        "session",
        "obc",
        "definitions",
    ]
    assert order == [anchor for anchor, _ in SECTIONS]
    positions = [
        text.index(marker)
        for marker in (
            "checks passed",
            "[agrees]",
            'src="data:image/png',
            "<small>settling_time_s</small>",
            "<small>bandwidth_hz</small>",
            "configuration hash at start",
            "<td>firmware_name</td>",
            "<td>rise_time_s</td>",
        )
    ]
    assert positions == sorted(positions)
    # the headline figures are Figs 6-9 then 10-11 and the Bode view
    figures = section(text, "figures")
    stems = re.findall(r'<figure id="fig-([^"]+)">', figures)
    assert stems == list(FIGURE_STEMS)
    assert figures.index('id="figures-time"') < figures.index('id="figures-frequency"')
    assert figures.index('id="figures-frequency"') < figures.index('id="fig-sweep_magnitude"')


def test_table_of_contents(built):
    _, _, text = built
    nav = re.search(r'<nav class="toc".*?</nav>', text, re.S)
    assert nav is not None
    assert nav.start() < text.index("<section")  # at the top
    links = re.findall(r'<a href="#([^"]+)">([^<]+)</a>', nav.group(0))
    sections = [anchor for anchor, _ in links if anchor in dict(SECTIONS)]
    assert sections == [anchor for anchor, _ in SECTIONS]
    for anchor, heading in links:
        assert f'id="{anchor}"' in text, anchor
        if anchor in dict(SECTIONS):
            assert f'<section id="{anchor}"><h2>{heading}</h2>' in text
    assert {"figures-time", "figures-frequency"} <= {anchor for anchor, _ in links}
    assert "#notes" not in nav.group(0)  # nothing was left out: no notes
    assert "Comparison with the paper" in dict(links).values()


def test_notes_come_first(tmp_path, faster_case):
    """What the report left out is said above the verdict, and listed in the contents."""
    results, _ = faster_case
    text = report.render_report(results, None, tmp_path).html.read_text()
    head = text.split('<section id="verdict">')[0]
    assert '<div class="note" id="notes">' in head and '<a href="#notes">Notes</a>' in head
    assert "Time-response figures omitted: no session telemetry was read." in head


def test_bode_figure(built):
    """Magnitude over phase on one logarithmic frequency axis, both controllers, the
    rate-limited points ringed as in Figs 10-11."""
    result, results, _ = built
    for suffix in ("png", "svg"):
        path = result.out_dir / f"sweep_bode.{suffix}"
        assert path in result.figures and path.stat().st_size > 1000
    assert (result.out_dir / "sweep_bode.png").read_bytes().startswith(PNG_SIGNATURE)
    svg = ET.parse(result.out_dir / "sweep_bode.svg").getroot()
    assert svg.tag.endswith("svg")
    axes_groups = [
        element
        for element in svg.iter()
        if element.tag.endswith("}g") and re.fullmatch(r"axes_\d+", element.get("id", ""))
    ]
    assert len(axes_groups) == 2  # two stacked axes in the saved file

    figure = report.bode_figure(sweeps(results.tests)[0])
    magnitude, phase = figure.axes
    assert magnitude.get_xscale() == phase.get_xscale() == "log"
    assert magnitude.get_shared_x_axes().joined(magnitude, phase)
    assert magnitude.get_position().y0 > phase.get_position().y0  # magnitude on top
    assert magnitude.get_ylabel() == "magnitude (dB)" and phase.get_ylabel() == "phase (deg)"
    low, high = phase.get_xlim()
    assert low < 0.1 and high > 3.0
    controllers = sweep_results(results)
    for ax, quantity in ((magnitude, "mag_db"), (phase, "phase_deg")):
        labels = [line.get_label() for line in ax.get_lines()]
        for controller, name in (("pid", "PID"), ("mpid", "modified PID")):
            assert name in labels and f"{name}: rate-limited" in labels
            ringed = next(
                line for line in ax.get_lines() if line.get_label() == f"{name}: rate-limited"
            )
            points = controllers[controller].fin.points
            expected = [getattr(point, quantity) for point in points if point.rate_limited]
            assert list(ringed.get_ydata()) == pytest.approx(expected)
            assert ringed.get_marker() == "o" and ringed.get_markerfacecolor() == "none"


def test_html_has_session_metadata_and_definitions(built):
    _, results, text = built
    assert "0.1.0" in text
    assert f"{FIRMWARE} 1.2.3" in text
    assert "emulated OBC" in text
    assert START_HASH in text and END_HASH in text
    for definition in results.tests[0].settings.json_extra()["definitions"].values():
        if isinstance(definition, str):
            assert html.escape(definition) in section(text, "definitions")


def test_html_step_table_has_the_results_numbers(built):
    _, results, text = built
    steps = section(text, "steps")
    for controller in ("pid", "mpid"):
        for direction in ("rising", "falling"):
            side = getattr(fin(results, controller), direction)
            row = [format_value(getattr(side, key)) for key, _, _ in report.STEP_METRICS]
            cells = "".join(f'<td class="num">{html.escape(cell)}</td>' for cell in row)
            assert cells in steps, (controller, direction)
    for key, _, _ in report.STEP_METRICS:
        assert f"<small>{key}</small>" in steps


def test_step_table_says_when_an_edge_left_a_metric_undefined(tmp_path, faster_case):
    results, _ = faster_case
    falling = fin(results, "pid").falling
    assert falling.n_edges == 2 and falling.stats.settling_time_s.n == 2

    def one_never_settled(data: dict[str, Any]) -> None:
        data["tests"][0]["fin"]["falling"]["stats"]["settling_time_s"]["n"] = 1

    partial = edited(results, one_never_settled)
    text = report.render_report(partial, None, tmp_path).html.read_text()
    expected = f"{format_value(falling.settling_time_s)} (1 of 2 edges)"
    assert f'<td class="num">{expected}</td>' in text


def test_html_sweep_table_and_comparison(built):
    _, results, text = built
    table = section(text, "sweeps")
    for values in sweep_results(results).values():
        for key, _, _ in report.SWEEP_METRICS:
            assert f'<td class="num">{format_value(getattr(values, key))}</td>' in table
    comparison = results.tests[2].comparison
    assert comparison is not None
    assert format_value(comparison.delta_bandwidth_hz) in table


def test_html_limit_checks(built):
    _, results, text = built
    verdict = section(text, "verdict")
    checks = [item for entry in results.tests for item in entry.limits]
    assert any(not item.passed for item in checks)  # pid's 0.2 s settling limit fails
    assert "rising.settling_time_s &lt; 0.2" in verdict
    assert "PASS" in verdict and "FAIL" in verdict
    n_faults = 3  # one "no OBC fault" check per square entry and one for the sweep
    passed = sum(item.passed for item in checks) + n_faults
    assert f"{passed} of {len(checks) + n_faults} checks passed" in verdict


def test_verdict_counts_a_test_stopped_by_an_error(tmp_path, faster_case):
    """A test the OBC stopped (no run, no limits) and an aborted campaign fail the verdict."""
    results, _ = faster_case
    stopped = replace(
        results.tests[1],
        run=None,
        fin=None,
        motor_side=None,
        limits=(),
        passed=False,
        error="OBC fault: OVERCURRENT",
    )
    document = replace(
        results, tests=(results.tests[0], stopped), passed=False, aborted="link lost"
    )
    verdict = section(report.render_report(document, None, tmp_path).html.read_text(), "verdict")
    assert "the test ran to its end" in verdict and "OBC fault: OVERCURRENT" in verdict
    assert "2 of 4 checks passed" in verdict  # pid: 2 limits (1 fails), no fault; mpid: error
    assert "The campaign was aborted: link lost" in verdict


def test_comparison_when_mpid_is_faster(built):
    _, results, text = built
    paper = html.unescape(section(text, "paper"))
    for direction in ("rising", "falling"):
        gain_ms = (settling(results, "pid", direction) - settling(results, "mpid", direction)) * 1e3
        assert (
            f"On the {direction} edge (square) the modified PID settled {gain_ms:.0f} ms faster"
            in paper
        )
    controllers = sweep_results(results)
    wider = controllers["mpid"].bandwidth_hz - controllers["pid"].bandwidth_hz
    assert f"bandwidth is wider by {wider:.2f} Hz" in paper
    assert "[disagrees]" not in paper and paper.count("[agrees]") == 4


def test_comparison_when_mpid_is_slower(tmp_path):
    results, _ = make_case(pid_tau_s=0.05, mpid_tau_s=0.08, pid_corner_hz=2.2, mpid_corner_hz=1.6)
    statements = compare_with_paper(results, emulated=True)
    # settling on each edge, steady-state error (within the backlash: agrees), bandwidth
    assert [s.agrees for s in statements] == [False, False, True, False]
    for direction, statement in zip(("rising", "falling"), statements, strict=False):
        loss_ms = (settling(results, "mpid", direction) - settling(results, "pid", direction)) * 1e3
        assert loss_ms > 50
        assert f"modified PID settled {loss_ms:.0f} ms slower" in statement.text
        assert "the emulator's data disagree with the paper" in statement.text
    assert "narrower" in statements[3].text and "disagree with the paper" in statements[3].text
    # and the page says so (no session: the time figures are left out, the verdict is not)
    result = report.render_report(results, None, tmp_path / "out")
    assert "[disagrees]" in section(result.html.read_text(), "paper")
    assert {p.name for p in result.figures} == SWEEP_FIGURES


def test_steady_state_error_beyond_the_backlash(faster_case):
    results, _ = faster_case
    statement = compare_with_paper(results, emulated=True)[2]
    assert statement.agrees is True and "within the 0.2 deg gear backlash" in statement.text

    def beyond(data: dict[str, Any]) -> None:
        data["tests"][0]["fin"]["rising"]["steady_state_error_deg"] = 0.72

    statement = compare_with_paper(edited(results, beyond), emulated=True)[2]
    assert statement.agrees is False
    assert "exceeds the 0.2 deg gear backlash for the PID on the rising edge" in statement.text
    assert "PID rising +0.720 deg" in statement.text


def test_bandwidth_above_the_sweep_is_a_lower_bound(tmp_path):
    results, _ = make_case(pid_tau_s=0.08, mpid_tau_s=0.05, pid_corner_hz=1.6, mpid_corner_hz=40.0)
    mpid = sweep_results(results)["mpid"]
    assert math.isnan(mpid.bandwidth_hz) and mpid.bandwidth_is_lower_bound
    statement = compare_with_paper(results, emulated=False)[3]
    assert statement.agrees is True and "above 3 Hz (not reached)" in statement.text
    text = report.render_report(results, None, tmp_path).html.read_text()
    assert "&gt; 3 (lower bound)" in section(text, "sweeps")
    # both above the sweep: no verdict, but the magnitudes at the top frequency are given
    both, _ = make_case(0.08, 0.05, pid_corner_hz=30.0, mpid_corner_hz=40.0)
    statement = compare_with_paper(both, emulated=True)[3]
    pid_top = sweep_results(both)["pid"].fin.points[-1].mag_db
    assert statement.agrees is None and "cannot show which bandwidth is wider" in statement.text
    assert f"{pid_top:.2f} dB with the PID" in statement.text


def test_session_file_as_source_and_cut_by_ticks(tmp_path, monkeypatch, faster_case):
    results, telemetry = faster_case
    source = write_source(tmp_path / "run", results)
    calls: list[Path] = []
    fake_loader(monkeypatch, telemetry, calls)
    result = build_report(source / "session.mcap", tmp_path / "out")
    assert calls == [source / "session.mcap"]
    assert (tmp_path / "out" / "report.html").is_file()
    assert len(result.figures) == 2 * len(FIGURE_STEMS)
    # each controller's trace comes from its own run's ticks
    for entry in results.tests[:2]:
        trace = report.edge_trace(telemetry, entry, "rising")
        assert trace is not None and trace.controller == entry.controller
        assert trace.t_rel_s[0] == pytest.approx(-report.PRE_EDGE_S, abs=0.002)
        assert np.all(trace.ref_deg[trace.t_rel_s >= 0] == AMPLITUDE_DEG)
        assert np.all(trace.ref_deg[trace.t_rel_s < 0] == -AMPLITUDE_DEG)
        assert entry.run is not None
        own = telemetry.between_ticks(entry.run.start_tick, entry.run.end_tick)
        assert np.isin(trace.pot_deg, own.pot_deg).all()


def test_no_square_no_sweep(tmp_path, monkeypatch, faster_case):
    _, telemetry = faster_case
    results = {"software_version": "0.1.0", "tests": [{"name": "sine", "kind": "sine"}]}
    source = write_source(tmp_path / "r", results)  # as a version-1 writer left it
    fake_loader(monkeypatch, telemetry)
    result = build_report(source, tmp_path / "out")
    text = result.html.read_text()
    assert result.figures == ()
    assert "No square-wave tests" in text and "No sweep" in text
    assert "cannot be checked" in text


def test_missing_session_is_stated(tmp_path, faster_case):
    results, _ = faster_case
    source = tmp_path / "r"
    source.mkdir()
    (source / "results.json").write_text(results.dumps())
    result = build_report(source, tmp_path / "out")
    text = result.html.read_text()
    assert "session.mcap not found" in text
    assert "Time-response figures omitted" in text
    assert {p.name for p in result.figures} == SWEEP_FIGURES  # the sweep needs no telemetry


def test_missing_results_json(tmp_path):
    with pytest.raises(UsageError, match=r"results\.json.*no results\.json"):
        build_report(tmp_path, tmp_path / "out")
    (tmp_path / "x.mcap").write_bytes(b"")
    with pytest.raises(UsageError, match=str(tmp_path / "results.json")):
        build_report(tmp_path / "x.mcap", tmp_path / "out")
    with pytest.raises(UsageError, match="no such results directory"):
        build_report(tmp_path / "absent", tmp_path / "out")


@pytest.mark.parametrize(
    ("text", "problem"),
    [
        ('{"tests": [', "not valid JSON"),
        ("[1, 2]", "JSON object"),
        ('{"software_version": "0.1.0"}', "no 'tests' list"),
        ('{"tests": [1]}', r"tests\[0\]: expected an object \(a test\), got 1"),
        ('{"results_version": 9, "tests": []}', "written by a newer afc-bench"),
    ],
)
def test_malformed_results_json(tmp_path, text, problem):
    (tmp_path / "results.json").write_text(text)
    with pytest.raises(UsageError, match=problem) as caught:
        build_report(tmp_path, tmp_path / "out")
    assert str(tmp_path / "results.json") in str(caught.value)
    assert not (tmp_path / "out" / "report.html").exists()


def test_unreadable_session_is_stated_not_fatal(tmp_path, faster_case):
    """The real loader on a file that is no MCAP: the report says why and goes on."""
    results, _ = faster_case
    source = tmp_path / "r"
    source.mkdir()
    (source / "results.json").write_text(results.dumps())
    (source / "session.mcap").write_bytes(b"not an mcap file")
    result = build_report(source, tmp_path / "out")
    assert any("session.mcap not read" in note for note in result.notes)
    assert "session.mcap not read" in result.html.read_text()
    assert {p.name for p in result.figures} == SWEEP_FIGURES


def synthetic_ident() -> p.Ident:
    """An IDENT with the emulator's scalings (SPEC section 5)."""
    return p.Ident(
        proto_major=p.PROTOCOL_MAJOR,
        proto_minor=p.PROTOCOL_MINOR,
        emulated=1,
        gear_model=p.GearModel.COS,
        firmware_id=b"SYNTH\0\0\0",
        fw_major=1,
        fw_minor=2,
        fw_patch=3,
        reserved=0,
        tick_rate_hz=TICK_HZ,
        telemetry_rate_hz=500,
        encoder_counts_per_rev=1024,
        max_current_ma=6500,
        gear_ratio=395.0,
        pot_deg_per_lsb=60.0 / 4096.0,
        load_nm_per_lsb=0.01,
        fin_limit_mdeg=10_000,
        output_limit_mv=2500,
        capabilities=0,
    )


def record_session(path: Path, telemetry: TelemetryArrays) -> None:
    """Write ``telemetry`` as 500 Hz TELEMETRY frames into a real MCAP session."""
    ident = synthetic_ident()
    metadata = {
        "session": {"software_version": "0.1.0", "emulated": "true", "campaign": "paper"},
        "config_start": {"config_hash": START_HASH},
    }
    with Recorder(path, metadata, ident=ident) as recorder:
        for k in range(len(telemetry)):
            count = fin_deg_to_encoder_count(
                float(telemetry.encoder_fin_deg[k]),
                ident.encoder_counts_per_rev,
                ident.gear_ratio,
                ident.gear_model,
            )
            frame = p.Telemetry(
                tick=int(telemetry.tick[k]),
                ref_mdeg=round(float(telemetry.ref_deg[k]) * 1000),
                encoder_count=round(count),
                pot_raw=round(float(telemetry.pot_deg[k]) / ident.pot_deg_per_lsb),
                load_raw=0,
                u_mv=0,
                current_ma=0,
                state=int(telemetry.state[k]),
                flags=0,
            )
            recorder.write_telemetry(frame, 1_700_000_000_000_000_000 + 2_000_000 * k, seq=k)
        recorder.set_end_metadata("config_end", {"config_hash": END_HASH})


def test_report_from_a_recorded_session(tmp_path, faster_case):
    """No fake: bench.sessionfile.writer writes the session, bench.sessionfile.reader reads it
    for the report."""
    results, telemetry = faster_case
    source = tmp_path / "run"
    source.mkdir()
    (source / "results.json").write_text(results.dumps())
    record_session(source / "session.mcap", telemetry)
    result = build_report(source / "session.mcap", tmp_path / "out")
    assert result.notes == ()
    assert len(result.figures) == 2 * len(FIGURE_STEMS)
    text = result.html.read_text()
    assert "SYNTH 1.2.3" in text and "emulated OBC" in text
    assert START_HASH in text and END_HASH in text
    assert "[agrees]" in text


# ---------------------------------------------------------------------------- in a real browser

#: Written into the page by the check script once every image has loaded or failed.
BROWSER_CHECK_SCRIPT = """<script>
window.addEventListener("load", function () {
  var images = Array.prototype.slice.call(document.querySelectorAll("figure img"));
  var loaded = images.filter(function (img) { return img.complete && img.naturalWidth > 0; });
  var control = document.getElementById("broken-control");
  var anchors = Array.prototype.slice.call(document.querySelectorAll('a[href^="#"]'));
  var dangling = anchors.filter(function (a) {
    return !document.getElementById(a.getAttribute("href").slice(1));
  });
  var out = document.createElement("pre");
  out.id = "browser-check";
  out.textContent = "loaded " + loaded.length + " of " + images.length + " figures;" +
    " control " + (control.complete && control.naturalWidth > 0 ? "loaded" : "broken") + ";" +
    " dangling anchors " + dangling.length + " of " + anchors.length;
  document.body.appendChild(out);
});
</script>"""
#: An image that cannot load: shows the check above can fail.
BROKEN_CONTROL = '<img id="broken-control" src="data:image/png;base64,AAAA" alt="">'


def chromium() -> str:
    """The Chromium binary; the test fails without one (CI installs it: .ci/run)."""
    for name in ("chromium", "chromium-browser", "google-chrome"):
        found = shutil.which(name)
        if found:
            return found
    pytest.fail("no Chromium on PATH: apt-get install -y chromium (.ci/run installs it)")


def run_chromium(page: Path, profile: Path, *args: str) -> subprocess.CompletedProcess:
    """Headless Chromium on ``page``, nothing fetched from the network (every host name
    unresolvable), its profile and home in ``profile``."""
    profile.mkdir(parents=True, exist_ok=True)
    command = [
        chromium(),
        "--headless",
        "--no-sandbox",  # CI runs as root
        "--disable-gpu",
        "--disable-background-networking",
        "--no-first-run",
        "--disable-component-update",
        "--disable-sync",
        "--host-resolver-rules=MAP * ~NOTFOUND",
        f"--user-data-dir={profile / 'user-data'}",
        "--virtual-time-budget=5000",
        *args,
        page.as_uri(),
    ]
    environment = {**os.environ, "HOME": str(profile)}
    done = subprocess.run(command, capture_output=True, text=True, timeout=90, env=environment)
    assert done.returncode == 0, done.stderr[-2000:]
    return done


def test_report_in_a_real_browser(built, tmp_path):
    """Chromium loads every figure of the page (and fails on a broken image), every anchor of
    the contents has its target, and a screenshot of the page is a real, non-blank image."""
    result, _, text = built
    copy = tmp_path / "report"
    shutil.copytree(result.out_dir, copy)
    checked = copy / "checked.html"
    checked.write_text(text.replace("</body>", BROKEN_CONTROL + BROWSER_CHECK_SCRIPT + "</body>"))

    dom = run_chromium(checked, tmp_path / "profile-dom", "--dump-dom").stdout
    found = re.search(r"loaded (\d+) of (\d+) figures; control (\w+); dangling anchors (\d+)", dom)
    assert found, dom[-2000:]
    loaded, total, control, dangling = found.groups()
    assert int(total) == len(FIGURE_STEMS) and int(loaded) == int(total)
    assert control == "broken" and int(dangling) == 0

    screenshot = tmp_path / "report.png"
    run_chromium(
        copy / "report.html",
        tmp_path / "profile-shot",
        "--hide-scrollbars",
        "--window-size=1280,2400",
        f"--screenshot={screenshot}",
    )
    assert screenshot.read_bytes().startswith(PNG_SIGNATURE)
    pixels = image.imread(screenshot)[..., :3]
    assert pixels.shape == (2400, 1280, 3)
    not_white = np.any(pixels < 0.9, axis=-1).mean()
    colours = len(np.unique((pixels * 255).astype(np.uint8).reshape(-1, 3), axis=0))
    assert not_white > 0.03 and colours > 100, (not_white, colours)
    # the controllers' colours of the figures (tab:blue, tab:red) are on screen
    for rgb in ((31, 119, 180), (214, 39, 40)):
        distance = np.abs(pixels * 255 - np.array(rgb)).max(axis=-1)
        assert np.count_nonzero(distance < 12) > 200, rgb
