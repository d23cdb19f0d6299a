"""The results model: the one codec to and from results.json, its versions, the published
schema, limits checked on attributes, and JUnit XML."""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET
from dataclasses import replace

import pytest

from bench import analysis
from bench.analysis import AnalysisSettings
from bench.campaign import Limit, evaluate_limits
from bench.junit import junit_tree
from bench.results import (
    SCHEMA_PATH,
    CampaignInfo,
    DirectionResult,
    DirectionStats,
    Gains,
    LimitCheck,
    ObcInfo,
    ResultsDocument,
    ResultsFormatError,
    RunRecord,
    SquareResult,
    TestResult,
    results_schema,
    to_json,
)

NAN = math.nan


def stats(mean: float) -> analysis.MetricStats:
    return analysis.MetricStats(1, mean, mean, mean, mean, NAN)


def edge(t_s: float, settling_s: float) -> analysis.StepMetrics:
    return analysis.StepMetrics(
        t_edge_s=t_s,
        direction=1,
        initial_ref_deg=-10.0,
        final_ref_deg=10.0,
        initial_deg=-10.0,
        step_deg=20.0,
        rise_time_s=0.15,
        settling_time_s=settling_s,
        settling_band_deg=1.0,
        overshoot_pct=0.0,
        peak_deg=10.0,
        peak_time_s=NAN,
        steady_state_error_deg=0.3,
        peak_rate_deg_s=140.0,
        duration_s=1.0,
        n_samples=500,
    )


def direction(*settling_s: float) -> DirectionResult:
    edges = tuple(edge(float(k), s) for k, s in enumerate(settling_s))
    mean = sum(settling_s) / len(settling_s)
    by_metric = {name: stats(mean) for name in DirectionStats.__dataclass_fields__}
    return DirectionResult(
        n_edges=len(edges),
        rise_time_s=0.15,
        settling_time_s=mean,
        overshoot_pct=0.0,
        peak_time_s=NAN,
        steady_state_error_deg=0.3,
        peak_rate_deg_s=140.0,
        stats=DirectionStats(**by_metric),
        edges=edges,
    )


def run(faults: tuple = (), late: int = 0) -> RunRecord:
    return RunRecord(
        test="square pid",
        waveform={"kind": "square", "amplitude_deg": 10.0, "freq_hz": 0.5, "cycles": 2},
        controller="pid",
        gains=Gains(1.5, 0.1, 0.1),
        feedback="encoder",
        config_hash="0badc0de",
        start_tick=0,
        end_tick=8000,
        duration_s=4.0,
        setpoints_sent=2000,
        samples=2000,
        telemetry_frames_expected=2000,
        telemetry_frames_missing=0,
        reference_echo_mismatches=0,
        late_setpoints=late,
        faults=faults,
    )


def square_test(*settling_s: float) -> TestResult:
    return TestResult(
        name="square",
        kind="square",
        repetition=1,
        settings=AnalysisSettings(settling_band_deg=1.0, settling_band_frac=None),
        passed=True,
        controller="pid",
        run=run(),
        fin=SquareResult(len(settling_s) * 2, direction(*settling_s), direction(*settling_s)),
    )


def document(*tests: TestResult) -> ResultsDocument:
    return ResultsDocument(
        software_version="0.1.0",
        campaign=CampaignInfo("ci", "", "ci.toml"),
        session="session.mcap",
        obc=ObcInfo("SIM-OBC", "0.1.0", "1.0", True, True),
        config_hash_end="bb16cb35",
        tests=tests,
        passed=all(t.passed for t in tests),
    )


def test_the_published_schema_is_the_one_the_model_gives():
    assert json.loads(SCHEMA_PATH.read_text()) == results_schema(), (
        "bench/results.schema.json is stale: run python -m bench.results"
    )


def test_undefined_numbers_are_null_in_json_and_nan_again_when_read():
    doc = document(square_test(0.25, NAN))
    data = doc.to_json()
    assert data["tests"][0]["fin"]["rising"]["edges"][1]["settling_time_s"] is None
    assert data["tests"][0]["fin"]["rising"]["peak_time_s"] is None
    text = json.dumps(data, allow_nan=False)  # strict JSON
    again = ResultsDocument.from_json(json.loads(text))
    assert math.isnan(again.tests[0].fin.rising.edges[1].settling_time_s)
    assert again.to_json() == data
    assert "error" not in data["tests"][0]  # None fields are left out


def test_a_limit_on_a_per_edge_metric_holds_on_every_edge():
    test = square_test(0.25, 0.45)
    (check,) = evaluate_limits((Limit.parse("rising.settling_time_s < 0.4"),), test)
    assert not check.passed and check.value == pytest.approx(0.45)  # the worst edge
    assert check.note == "every one of 2 edges"
    (ok,) = evaluate_limits((Limit.parse("falling.settling_time_s < 0.5"),), test)
    assert ok.passed and ok.value == pytest.approx(0.45)
    (undefined,) = evaluate_limits((Limit.parse("rising.settling_time_s < 1"),), square_test(NAN))
    assert not undefined.passed and undefined.value is None  # undefined fails
    (missing,) = evaluate_limits((Limit.parse("rising.no_such_metric < 1"),), test)
    assert not missing.passed and "no 'rising.no_such_metric'" in missing.note
    (tracking,) = evaluate_limits((Limit.parse("run.late_setpoints == 0"),), test)
    assert tracking.passed


def test_run_validity_fails_on_a_fault_or_a_late_setpoint():
    from bench.results import FaultRecord

    checks = {c.limit: c for c in run((FaultRecord(5, "watchdog", 100),), late=3).validity()}
    assert not checks["no OBC fault"].passed and checks["no OBC fault"].value == 1
    assert not checks["no late setpoint"].passed and checks["no late setpoint"].value == 3
    assert checks["no telemetry frame missing"].passed


def test_a_version_1_document_is_read_and_a_newer_one_refused():
    old = document(square_test(0.25)).to_json()
    del old["results_version"]
    old["tests"][0]["run"].pop("max_setpoint_lead_ms")  # fields added since version 1
    assert ResultsDocument.from_json(old).results_version == 1
    legacy = {"tests": [{"test": "square pid", "kind": "square", "start_tick": 0, "faults": []}]}
    with pytest.raises(ResultsFormatError, match=r"tests\[0\]\.run\.waveform: missing"):
        ResultsDocument.from_json(legacy, "old.json")  # an early entry: upgraded, then checked
    newer = {**document(square_test(0.25)).to_json(), "results_version": 3}
    with pytest.raises(ResultsFormatError, match="results_version 3 was written by a newer"):
        ResultsDocument.from_json(newer, "new.json")


@pytest.mark.parametrize(
    ("change", "problem"),
    [
        (
            lambda d: d["tests"][0].update(repetition="one"),
            r"tests\[0\]\.repetition: expected an integer",
        ),
        (lambda d: d["tests"][0]["run"].pop("end_tick"), r"tests\[0\]\.run\.end_tick: missing"),
        (lambda d: d["obc"].update(emulated="yes"), r"obc\.emulated: expected true or false"),
        (lambda d: d.update(tests={}), "no 'tests' list"),
    ],
)
def test_a_malformed_document_names_the_value_at_fault(change, problem):
    data = document(square_test(0.25)).to_json()
    change(data)
    with pytest.raises(ResultsFormatError, match=problem):
        ResultsDocument.from_json(data, "results.json")


def test_a_document_nested_too_deeply_is_refused_cleanly(tmp_path):
    path = tmp_path / "results.json"
    path.write_text('{"tests": ' + "[" * 100_000 + "]" * 100_000 + "}")
    with pytest.raises(ResultsFormatError, match=r"nested too deeply|expected an object"):
        ResultsDocument.load(path)


def test_junit_counts_failures_and_errors():
    failing = replace(
        square_test(0.25, 0.45),
        passed=False,
        limits=(
            LimitCheck("rising.settling_time_s < 0.4", 0.45, False, "every one of 2 edges"),
            LimitCheck("no late setpoint", 0.0, True, "run validity"),
        ),
    )
    broken = replace(
        square_test(0.2), name="second", passed=False, error="the OBC faulted: watchdog"
    )
    root = junit_tree(document(failing, broken)).getroot()
    suite = root.find("testsuite")
    assert (suite.get("tests"), suite.get("failures"), suite.get("errors")) == ("3", "1", "1")
    failure = suite.find("testcase/failure")
    assert failure is not None and "value 0.45" in failure.get("message")
    error = [c for c in suite.findall("testcase") if c.find("error") is not None]
    assert error[0].get("classname") == "ci.second.pid"
    ET.fromstring(ET.tostring(root))  # well-formed


def test_to_json_of_a_plain_value():
    assert to_json({"a": (1.0, math.inf), "b": None}) == {"a": [1.0, None], "b": None}
