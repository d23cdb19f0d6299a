"""The paper's campaign and sweeps end to end against the emulator in lockstep."""

from __future__ import annotations

import csv
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.e2e

ROOT = Path(__file__).resolve().parents[2]
BENCH = [sys.executable, "-m", "bench.cli"]


def bench(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([*BENCH, *args], capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def paper_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("paper")
    done = bench(
        "run",
        str(ROOT / "campaigns" / "paper.toml"),
        "--lockstep",
        "--seed",
        "1",
        "--out",
        str(out),
        "--junit",
        str(out / "junit.xml"),
    )
    assert done.returncode == 0, done.stdout + done.stderr
    return out


def rows_of(path: Path) -> list[dict[str, str]]:
    with path.open() as handle:
        return list(csv.DictReader(handle))


def test_paper_campaign_writes_session_results_and_frequency_response(paper_run):
    assert (paper_run / "session.mcap").stat().st_size > 100_000
    results = json.loads((paper_run / "results.json").read_text())
    assert results["passed"] is True
    assert results["obc"]["emulated"] is True and results["software_version"]
    kinds = sorted({(t["kind"], t.get("controller", "")) for t in results["tests"]})
    assert kinds == [("square", "mpid"), ("square", "pid"), ("sweep", "")]
    for test in results["tests"]:
        definitions = test["settings"]["definitions"]
        assert "settling_time_s" in definitions and "rise_time_s" in definitions
    rows = rows_of(paper_run / "frequency_response.csv")
    for column in (
        "controller",
        "freq_hz",
        "mag_db",
        "phase_deg",
        "thd_pct",
        "saturated_pct",
        "rate_limited",
    ):
        assert column in rows[0]
    assert len(rows) == 60  # 30 frequencies x 2 controllers
    assert {r["controller"] for r in rows} == {"pid", "mpid"}


def test_modified_pid_settles_the_square_wave_sooner(paper_run):
    results = json.loads((paper_run / "results.json").read_text())
    square = {t["controller"]: t for t in results["tests"] if t["kind"] == "square"}
    for edge in ("rising", "falling"):
        pid = square["pid"]["fin"][edge]["settling_time_s"]
        mpid = square["mpid"]["fin"][edge]["settling_time_s"]
        assert mpid < pid - 0.05, (edge, pid, mpid)
        # the per-edge metrics are there, under the documented field names
        for field in (
            "rise_time_s",
            "settling_time_s",
            "overshoot_pct",
            "peak_time_s",
            "steady_state_error_deg",
        ):
            assert field in square["pid"]["fin"][edge]["edges"][0]
    assert "motor_side" in square["pid"]  # encoder side too, so the backlash shows


def test_magnitude_rolls_off_where_the_fin_rate_saturates(paper_run):
    rows = rows_of(paper_run / "frequency_response.csv")
    for controller in ("pid", "mpid"):
        mine = {round(float(r["freq_hz"]), 1): r for r in rows if r["controller"] == controller}
        first_limited = min(f for f, r in mine.items() if r["rate_limited"] == "True")
        assert 2.1 <= first_limited <= 2.6, (controller, first_limited)
        assert all(mine[f]["rate_limited"] == "False" for f in mine if f <= 2.0)
        low = max(float(mine[f]["mag_db"]) for f in (1.0, 1.5, 2.0))
        assert float(mine[3.0]["mag_db"]) < low - 0.8, controller  # the roll-off


def test_report_from_the_campaign(paper_run, tmp_path):
    done = bench("report", str(paper_run), "--out", str(tmp_path / "report"))
    assert done.returncode == 0, done.stdout + done.stderr
    html = (tmp_path / "report" / "report.html").read_text()
    assert "Comparison with the paper" in html
    assert len(list((tmp_path / "report").glob("*.png"))) >= 5
    assert len(list((tmp_path / "report").glob("*.svg"))) >= 5


def test_sweep_command_compare(tmp_path):
    out = tmp_path / "sweep"
    done = bench(
        "sweep",
        "--freqs",
        "1.0,2.5",
        "--amplitude-deg",
        "10",
        "--cycles",
        "2",
        "--settle-cycles",
        "1",
        "--compare",
        "--lockstep",
        "--out",
        str(out),
    )
    assert done.returncode == 0, done.stdout + done.stderr
    rows = rows_of(out / "frequency_response.csv")
    assert [(r["controller"], r["freq_hz"]) for r in rows] == [
        ("pid", "1"),
        ("pid", "2.5"),
        ("mpid", "1"),
        ("mpid", "2.5"),
    ]
    results = json.loads((out / "results.json").read_text())
    (sweep,) = results["tests"]
    assert set(sweep["controllers"]) == {"pid", "mpid"}
    assert "comparison" in sweep


def test_failed_limit_exits_1(tmp_path):
    campaign = tmp_path / "strict.toml"
    campaign.write_text(
        'name = "strict"\n[[test]]\nname = "sq"\nkind = "square"\namplitude_deg = 10\n'
        'freq_hz = 1\ncycles = 2\nlimits = ["rising.settling_time_s < 0.01"]\n'
    )
    done = bench("run", str(campaign), "--lockstep", "--out", str(tmp_path / "out"))
    assert done.returncode == 1, done.stderr
    results = json.loads((tmp_path / "out" / "results.json").read_text())
    assert results["passed"] is False
    check, *validity = results["tests"][0]["limits"]
    assert check["limit"] == "rising.settling_time_s < 0.01"
    assert check["passed"] is False and check["value"] > 0.01
    # the run itself was valid: the failure is the limit's alone
    assert {v["limit"] for v in validity} >= {"no OBC fault", "no late setpoint"}
    assert all(v["passed"] for v in validity)


def test_a_fault_in_one_test_is_recorded_and_the_campaign_goes_on(tmp_path):
    """With 5 deg of backlash the encoder and the pot disagree beyond the OBC's 1 deg limit:
    every test faults, each is recorded with its error, and the results file is written."""
    params = tmp_path / "sloppy.toml"
    params.write_text("[mechanics]\nbacklash_deg = 5.0\n")
    campaign = tmp_path / "two.toml"
    campaign.write_text(
        'name = "two"\n[[test]]\nname = "sq"\nkind = "square"\ncontrollers = ["pid", "mpid"]\n'
        "amplitude_deg = 10\nfreq_hz = 1\ncycles = 2\n"
    )
    out = tmp_path / "out"
    done = bench(
        "run", str(campaign), "--lockstep", "--emulator-params", str(params), "--out", str(out)
    )
    assert done.returncode == 1, done.stderr
    results = json.loads((out / "results.json").read_text())
    assert [t["controller"] for t in results["tests"]] == ["pid", "mpid"]
    for test in results["tests"]:
        assert test["passed"] is False
        assert "sensor_disagreement" in test["error"]


def test_bad_emulator_parameter_file_is_a_usage_error(tmp_path):
    params = tmp_path / "params.toml"
    params.write_text("[mechanics]\nbackwards = 1\n")
    done = bench(
        "square",
        "--amplitude-deg",
        "5",
        "--freq-hz",
        "1",
        "--lockstep",
        "--emulator-params",
        str(params),
        "--out",
        str(tmp_path / "bad"),
    )
    assert done.returncode == 2  # a bad parameter file is a usage error, named
    assert "mechanics.backwards" in done.stderr


def test_results_validate_against_the_published_schema_and_read_back(paper_run):
    import jsonschema

    from bench.results import SCHEMA_PATH, ResultsDocument

    data = json.loads((paper_run / "results.json").read_text())
    schema = json.loads(SCHEMA_PATH.read_text())
    jsonschema.Draft202012Validator.check_schema(schema)
    jsonschema.Draft202012Validator(schema).validate(data)
    assert data["results_version"] == 2
    document = ResultsDocument.load(paper_run / "results.json")
    assert document.to_json() == data  # the model reads back exactly what it wrote
    sweep = next(test for test in document.tests if test.kind == "sweep")
    assert sweep.controllers is not None and sweep.controllers["pid"].fin.points[0].freq_hz == 0.1
    square = next(test for test in document.tests if test.kind == "square")
    assert square.fin.rising.edges[0].rise_time_s > 0  # typed: attributes, not dict lookups


def test_junit_has_one_case_per_limit_check(paper_run):
    import xml.etree.ElementTree as ET

    results = json.loads((paper_run / "results.json").read_text())
    checks = [(test, check) for test in results["tests"] for check in test["limits"]]
    root = ET.parse(paper_run / "junit.xml").getroot()
    assert root.tag == "testsuites"
    (suite,) = root.findall("testsuite")
    cases = suite.findall("testcase")
    assert len(cases) == len(checks) == int(suite.get("tests"))
    assert int(suite.get("failures")) == sum(not c["passed"] for _t, c in checks) == 0
    names = {case.get("name") for case in cases}
    assert "no late setpoint" in names
    classnames = {case.get("classname") for case in cases}
    assert {"paper.square_10deg_0_5hz.pid", "paper.square_10deg_0_5hz.mpid"} <= classnames
    props = {p.get("name"): p.get("value") for p in suite.find("properties")}
    assert props["emulated"] == "true" and props["obc"].startswith("SIM-OBC")


def kill_9_when(args: list[str], ready, timeout_s: float) -> None:
    """Start the CLI with ``args``, and `kill -9` it once ``ready()`` (it must still be
    running then)."""
    running = subprocess.Popen(
        [*BENCH, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        deadline = time.monotonic() + timeout_s
        while not ready():
            assert running.poll() is None, running.communicate()
            assert time.monotonic() < deadline, f"not ready after {timeout_s} s"
            time.sleep(0.05)
        running.send_signal(signal.SIGKILL)
        running.communicate(timeout=30)
    finally:
        if running.poll() is None:
            running.kill()
            running.communicate(timeout=10)


def test_a_campaign_killed_after_its_first_test_keeps_that_test_in_results_json(tmp_path):
    """Results are written as each test ends: `kill -9` of the CLI during the second test
    leaves a results.json with the first, saying the campaign was interrupted."""
    campaign = tmp_path / "two.toml"
    campaign.write_text(
        'name = "two"\n'
        '[[test]]\nname = "first"\nkind = "square"\ncontrollers = "pid"\namplitude_deg = 5\n'
        "freq_hz = 1\ncycles = 2\n"
        '[[test]]\nname = "long"\nkind = "sine"\ncontrollers = "pid"\namplitude_deg = 5\n'
        "freq_hz = 0.1\ncycles = 300\n"
    )
    out = tmp_path / "out"
    results = out / "results.json"
    kill_9_when(["run", str(campaign), "--lockstep", "--out", str(out)], results.exists, 120)
    document = json.loads(results.read_text())
    (first,) = document["tests"]
    assert first["name"] == "first" and "error" not in first, first.get("error")
    assert first["run"]["samples"] > 0 and first["fin"]["rising"]["edges"]  # measured
    assert document["aborted"] == "interrupted after 1 of the campaign's tests"


def test_a_sweep_killed_mid_run_keeps_the_frequencies_it_measured(tmp_path):
    """Issue 10, cause 9: a sweep killed mid-run left no results. results.json is rewritten
    after every frequency: `kill -9` during the second controller's sweep leaves the first
    controller's points and the second's so far, failed, saying how far it got; the file is
    valid against the published schema and `bench report` reads it."""
    import jsonschema

    from bench.results import SCHEMA_PATH

    out = tmp_path / "sweep"
    results = out / "results.json"

    def points() -> dict[str, int]:
        try:
            (test,) = json.loads(results.read_text())["tests"]
        except (OSError, ValueError):
            return {}
        return {name: len(c["fin"]["points"]) for name, c in (test["controllers"] or {}).items()}

    kill_9_when(
        ["sweep", "--freqs", "0.1:1.0:0.1", "--amplitude-deg", "5", "--cycles", "2", "--compare",
         "--lockstep", "--out", str(out)],
        lambda: points().get("mpid", 0) >= 2,
        240,
    )  # fmt: skip
    document = json.loads(results.read_text())
    jsonschema.Draft202012Validator(json.loads(SCHEMA_PATH.read_text())).validate(document)
    (test,) = document["tests"]
    measured = points()
    assert measured["pid"] == 10 and 2 <= measured["mpid"] < 10, measured
    assert not test["passed"] and "frequencies of mpid measured" in test["error"], test["error"]
    assert "interrupted during" in document["aborted"]
    report = subprocess.run(
        [*BENCH, "report", str(out)], capture_output=True, text=True, timeout=300
    )
    assert report.returncode == 0, report.stdout + report.stderr
