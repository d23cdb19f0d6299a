"""Running studies: rows as campaigns measure them, resume after an interrupt, Dask, the answer."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from sim_obc.params import load_params
from study.answer import compute_answer, spearman, write_answer
from study.distributed import dask_client, run_study
from study.run import columns, run_batch
from study.spec import load_study
from study.store import ResultStore

STUDY = """\
name = "small"
samples = 6
seed = 3
batch_size = 2

[params]
"mechanics.backlash_deg" = { dist = "uniform", low = 0.05, high = 0.5 }
"mechanics.friction_tf_nm" = { dist = "corners", values = [6.0, 14.0] }
"controller.ki_v_per_deg_s" = { dist = "normal", mean = 0.1, std = 0.02, low = 0.0 }
"mechanics.delta_max_deg" = { dist = "list", values = [10.0, 10.0, 10.0, 10.0, 10.0, 4.0] }

[defaults]
kp = 1.5
kd = 0.1
settling_band_deg = 1.0

[[test]]
name = "square"
kind = "square"
controllers = ["pid", "mpid"]
amplitude_deg = 4.0
freq_hz = 1.0
cycles = 2
limits = ["rising.settling_time_s < 0.3", "falling.overshoot_pct < 10"]

[[test]]
name = "sweep"
kind = "sweep"
controllers = ["pid"]
freqs = "2.0,3.0"
amplitude_deg = 5.0
cycles = 1
settle_cycles = 1
limits = ["bandwidth_hz > 2.0"]
"""


@pytest.fixture
def study_file(tmp_path: Path) -> Path:
    path = tmp_path / "small.toml"
    path.write_text(STUDY)
    return path


def _strip(rows):
    return [{k: v for k, v in row.items() if k != "wall_s"} for row in rows]


def _same(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert x.keys() == y.keys()
        for key in x:
            if isinstance(x[key], float) and math.isnan(x[key]):
                assert isinstance(y[key], float) and math.isnan(y[key]), key
            else:
                assert x[key] == y[key], (key, x[key], y[key])


def test_rows_are_what_a_campaign_measures(study_file):
    study = load_study(study_file)
    rows = run_batch(study, [0, 5])
    ok, refused = rows
    assert ok["status"] == "ok" and ok["error"] == ""
    assert ok["param:mechanics.friction_tf_nm"] == 6.0
    assert 0.0 < ok["square.pid.rising.settling_time_s"] < 0.6
    assert ok["square.pid.limit:rising.settling_time_s < 0.3"] == (
        ok["square.pid.worst:rising.settling_time_s < 0.3"] < 0.3
    )
    assert ok["sweep.pid.bandwidth_hz"] > 0 or ok["sweep.pid.bandwidth_is_lower_bound"] == 1.0
    # sample 5's command limit is 4 deg: the 5 deg sweep is refused as the bench refuses it,
    # the square wave (4 deg) runs
    assert refused["status"] == "ok"
    assert refused["square.pid.error"] == ""
    assert "beyond this sample's +-4 deg command limit" in refused["sweep.pid.error"]
    assert refused["sweep.pid.passed"] is False and refused["passed"] is False
    # the same sample alone gives the same row: batches do not interact
    _same(_strip(run_batch(study, [5])), _strip([refused]))


def test_a_failed_sample_is_recorded_with_its_error(tmp_path):
    # an untruncated normal around 0 draws negative backlashes: those samples cannot run
    text = STUDY.replace(
        '"mechanics.backlash_deg" = { dist = "uniform", low = 0.05, high = 0.5 }',
        '"mechanics.backlash_deg" = { dist = "normal", mean = 0.0, std = 0.1 }',
    )
    path = tmp_path / "bad.toml"
    path.write_text(text)
    study = load_study(path)
    rows = run_batch(study, list(range(6)))
    negative = [r for r in rows if r["param:mechanics.backlash_deg"] < 0]
    assert negative and len(negative) < 6
    for row in rows:
        if row["param:mechanics.backlash_deg"] < 0:
            assert row["status"] == "failed" and row["passed"] is False
            assert row["error"].startswith("parameters: mechanics.backlash_deg:")
        else:
            assert row["status"] == "ok"


@pytest.mark.parametrize("fmt", ["parquet", "csv"])
def test_resume_after_an_interrupt(study_file, tmp_path, fmt):
    study = load_study(study_file)
    out = tmp_path / f"out-{fmt}"
    seen = []

    def interrupt(rows):
        seen.append(rows)
        raise KeyboardInterrupt

    with dask_client(workers=1, processes=False) as client:
        with pytest.raises(KeyboardInterrupt):
            run_study(study, ResultStore(out, study, fmt), client=client, on_batch=interrupt)
        store = ResultStore(out, study, fmt)
        first = store.done()
        assert first == {row["sample"] for row in seen[0]} and len(first) == 2
        if fmt == "csv":  # a kill in the middle of a row: the cut row is dropped on reopening
            with store.path.open("a") as handle:
                handle.write("4,123,ok,,tr")
            store = ResultStore(out, study, fmt)
        done_again = []
        run = run_study(study, store, client=client, on_batch=done_again.append)
    assert run.already_done == 2 and run.ran == 4
    assert not {row["sample"] for rows in done_again for row in rows} & first
    rows = ResultStore(out, study, fmt).rows()
    assert [row["sample"] for row in rows] == list(range(6))
    # the resumed study holds exactly the rows of an uninterrupted one
    _same(_strip(rows), _strip(run_batch(study, list(range(6)))))


def test_another_study_in_the_same_directory_is_refused(study_file, tmp_path):
    study = load_study(study_file)
    ResultStore(tmp_path / "o", study, "csv")
    study_file.write_text(STUDY.replace("seed = 3", "seed = 4"))
    with pytest.raises(ValueError, match="another study file"):
        ResultStore(tmp_path / "o", load_study(study_file), "csv")


@pytest.mark.timeout(400)
def test_a_small_study_on_a_two_worker_local_cluster(study_file, tmp_path):
    study = load_study(study_file)
    store = ResultStore(tmp_path / "out", study)
    with dask_client(workers=2) as client:
        assert len(client.scheduler_info(n_workers=-1)["workers"]) == 2
        run = run_study(study, store, client=client)
    assert run.ran == 6 and run.workers == 2 and run.failed == 0
    rows = store.rows()
    _same(_strip(rows), _strip(run_batch(study, list(range(6)))))
    _answer, report = write_answer(study, store)
    data = json.loads((tmp_path / "out" / "answer.json").read_text())
    assert data["samples_ok"] == 6
    sweep = next(r for r in data["limits"] if r["test"] == "sweep")
    assert sweep["checked"] == 6 and sweep["passed"] <= 5  # sample 5 cannot run the sweep
    assert 5 in sweep["worst_samples"]
    assert set(data["percentiles"]["square.pid.rising.settling_time_s"]) >= {"p5", "p50", "p95"}
    rho = data["sensitivity_spearman"]["square.pid.rising.settling_time_s"]
    assert set(rho) == {
        "mechanics.backlash_deg",
        "mechanics.friction_tf_nm",
        "controller.ki_v_per_deg_s",
        "mechanics.delta_max_deg",
    }
    assert report.exists() and list(report.parent.glob("hist_*.png"))
    assert list(report.parent.glob("scatter_*.png"))
    # each worst sample is a complete sim-obc parameter file that loads to the sample's params
    worst = sorted((tmp_path / "out" / "worst").glob("*-sample*.toml"))
    assert worst
    sample = int(worst[0].stem.rpartition("sample")[2])
    assert load_params(worst[0]) == study.sample_params(sample)
    campaign = tomllib.loads((tmp_path / "out" / "worst" / "campaign.toml").read_text())
    assert [t["name"] for t in campaign["test"]] == ["square", "sweep"]


def test_answer_figures_and_spearman():
    x = np.arange(10.0)
    assert spearman(x, x**3) == pytest.approx(1.0)
    assert spearman(x, -x) == pytest.approx(-1.0)
    assert math.isnan(spearman(x, np.ones(10)))
    assert math.isnan(spearman(x[:2], x[:2]))


def test_answer_counts_limits_over_simulated_samples(study_file):
    study = load_study(study_file)
    rows = run_batch(study, list(range(6)))
    rows[2]["status"] = "failed"  # as a sample whose task died
    table = {
        name: np.array([row[name] for row in rows], dtype=object if kind == "str" else None)
        for name, kind in columns(study)
    }
    answer = compute_answer(study, table)
    assert answer.samples_ok == 5 and answer.samples_failed == 1
    assert all(rate.checked == 5 for rate in answer.limits)


def test_sim_obc_study_command(study_file, tmp_path):
    out = tmp_path / "cli"
    text = STUDY.replace("samples = 6", "samples = 2")
    study_file.write_text(text)
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "sim_obc.cli",
            "study",
            str(study_file),
            "--out",
            str(out),
            "--format",
            "csv",
            "--workers",
            "1",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    assert "study: 2/2 samples (100.0 %)" in result.stderr
    assert "answer:" in result.stdout
    assert (out / "results.csv").exists() and (out / "report" / "index.html").exists()
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace("samples = 2", "samples = -1"))
    result = subprocess.run(
        [sys.executable, "-m", "sim_obc.cli", "study", str(bad)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 2
    assert f"{bad}:2: samples:" in result.stderr


def test_a_streamed_sine_is_interpolated_as_the_firmware_does():
    # the OBC's LINEAR reference mode turns the 500 Hz setpoints into a 2 kHz ramp between
    # them: the response is the one to the continuous sine (a 500 Hz staircase would kick the
    # derivative every fourth tick and lag ~9 deg more at 0.5 Hz)
    from bench.analysis import AnalysisSettings, sine_response
    from bench.experiments import analyse_sine
    from bench.setpoints import Sine
    from sim_obc.simulate import simulate_waveform
    from study import run as study_run

    params = load_params(overrides={"seed": 5})
    wave = Sine(amplitude_deg=10.0, freq_hz=1.0, cycles=3)
    ref = study_run._reference(wave, 4, 2000.0)
    steps = np.diff(np.rint(ref * 1000.0))
    assert np.all(np.abs(steps) <= 40)  # mdeg per tick: a ramp, not 126 mdeg stairs
    out, errors = study_run._simulate([params], ref, 4)
    assert errors == [None]
    run = study_run._Run(params, out, 0, 2000.0)
    fin = analyse_sine(run, 1.0, AnalysisSettings(), params.driver.i_max_a)["fin"]  # type: ignore[arg-type]
    data = simulate_waveform(params, "sine", 10.0, 1.0, 3.0)
    direct = sine_response(data["t_s"], data["ref_deg"], data["pot_deg"], 1.0, settle_cycles=1)
    assert fin.mag_db == pytest.approx(direct.mag_db, abs=0.05)
    assert fin.phase_deg == pytest.approx(direct.phase_deg, abs=0.5)
