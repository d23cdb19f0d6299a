"""The amplitude map (``bench sweep --amplitudes``): the bandwidth per amplitude, the
rate-limit boundary and the statement of where the modified PID's bandwidth is wider; unit
tests on made results, and one run end to end on the emulator."""

from __future__ import annotations

import csv
import json
import math
import re
import subprocess
import sys
from pathlib import Path

import jsonschema
import pytest

from bench.analysis import SweepPoint, summarise_points
from bench.errors import UsageError
from bench.experiments import amplitude_map, parse_amplitudes
from bench.results import SCHEMA_PATH, AmplitudeSweep, Gains, ResultsDocument, SweepResult

FREQS = (0.5, 1.0, 2.0, 3.0)


def result(controller: str, mags_db, peak_rate: float = 100.0) -> SweepResult:
    points = [
        SweepPoint(f, 10 ** (m / 20), m, -10.0 * f, math.nan, math.nan, math.nan, 0.0, False)
        for f, m in zip(FREQS, mags_db, strict=True)
    ]
    fin = summarise_points(points)
    return SweepResult(
        controller=controller,
        config_hash="00000000",
        gains=Gains(1.5, 0.1, 0.1),
        bandwidth_hz=fin.bandwidth_hz,
        bandwidth_is_lower_bound=fin.bandwidth_is_lower_bound,
        phase_90_hz=fin.phase_90_hz,
        peak_mag_db=fin.peak_mag_db,
        first_rate_limited_hz=fin.first_rate_limited_hz,
        fin=fin,
        motor_side=fin,
        runs=(),
        fin_peak_rate_deg_s=peak_rate,
    )


def test_where_the_modified_pid_is_wider_said_per_amplitude() -> None:
    flat, falling, early = (0, 0, -1, -2), (0, -1, -4, -8), (-1, -2, -5, -9)
    sweeps = [
        # 1 deg: the PID is under -3 dB from the lowest frequency, the modified PID never
        AmplitudeSweep(1.0, {"pid": result("pid", (-4, -4, -5, -6)), "mpid": result("mpid", flat)}),
        # 2 deg: both above -3 dB over the whole sweep: cannot tell
        AmplitudeSweep(2.0, {"pid": result("pid", flat), "mpid": result("mpid", flat)}),
        # 5 deg: the modified PID falls later
        AmplitudeSweep(5.0, {"pid": result("pid", early), "mpid": result("mpid", falling)}),
        # 10 deg: the modified PID falls earlier
        AmplitudeSweep(10.0, {"pid": result("pid", falling, 144.0), "mpid": result("mpid", early)}),
    ]
    mapped = amplitude_map(list(reversed(sweeps)))  # any order in, by amplitude out
    assert mapped.amplitudes_deg == (1.0, 2.0, 5.0, 10.0)
    assert mapped.mpid_wider_at_deg == (1.0, 5.0)
    assert mapped.undecided_at_deg == (2.0,)
    assert (
        math.isnan(mapped.bandwidth_hz["pid"][0]) and not mapped.bandwidth_is_lower_bound["pid"][0]
    )
    assert mapped.bandwidth_is_lower_bound["mpid"][:2] == (True, True)
    assert 1.0 < mapped.bandwidth_hz["pid"][2] < mapped.bandwidth_hz["mpid"][2] < 2.0
    assert mapped.fin_peak_rate_deg_s == 144.0  # the fastest measured anywhere
    assert mapped.rate_limit_boundary_hz == pytest.approx(
        [144.0 / (2 * math.pi * a) for a in (1, 2, 5, 10)]
    )
    text = mapped.bandwidth_statement
    assert text.startswith("The modified PID's -3 dB bandwidth is wider at 1, 5 deg")
    assert "narrower at 10 deg" in text and "cannot tell at 2 deg" in text
    assert "PID below 0.5 Hz (already under -3 dB at the lowest frequency)" in text


def test_a_map_in_progress_has_no_bandwidth_where_a_controller_is_not_swept_yet() -> None:
    """The partial map written to results.json after each frequency: at the second
    amplitude only the PID has been swept so far (this was a KeyError that ended the run)."""
    falling, early = (0, -1, -4, -8), (-1, -2, -5, -9)
    mapped = amplitude_map(
        [
            AmplitudeSweep(2.0, {"pid": result("pid", early), "mpid": result("mpid", falling)}),
            AmplitudeSweep(5.0, {"pid": result("pid", early)}),
        ]
    )
    assert mapped.amplitudes_deg == (2.0, 5.0)
    assert math.isnan(mapped.bandwidth_hz["mpid"][1]) and math.isfinite(
        mapped.bandwidth_hz["pid"][1]
    )
    assert mapped.mpid_wider_at_deg == (2.0,)  # said only where both were swept
    assert "5 deg" not in mapped.bandwidth_statement


def test_one_controller_gives_no_comparison() -> None:
    mapped = amplitude_map([AmplitudeSweep(5.0, {"pid": result("pid", (0, -1, -4, -8))})])
    assert mapped.mpid_wider_at_deg == () and "no comparison" in mapped.bandwidth_statement


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("1,x", "comma list of amplitudes in deg"),
        ("", "at least one amplitude"),
        ("1,-2", "finite and > 0 deg"),
        ("2,2", "given twice"),
    ],
)
def test_bad_amplitudes_are_named(text, message) -> None:
    with pytest.raises(UsageError, match=message):
        parse_amplitudes(text)
    assert parse_amplitudes("10, 1,5") == [1.0, 5.0, 10.0]


def bench(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "bench.cli", *args], capture_output=True, text=True, timeout=300
    )


@pytest.mark.e2e
def test_amplitude_beyond_the_fin_limit_is_refused_before_anything_moves(tmp_path) -> None:
    done = bench("sweep", "--amplitudes", "5,12", "--lockstep", "--out", str(tmp_path))
    assert done.returncode == 2
    assert "amplitudes_deg: sweep peak 12 deg exceeds the fin limit +-10 deg" in done.stderr
    assert not (tmp_path / "session.mcap").exists()


@pytest.fixture(scope="module")
def mapped_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("map")
    done = bench(
        "sweep",
        "--freqs",
        "0.2:5.0:0.2",
        "--amplitudes",
        "1,2,5,10",
        "--method",
        "chirp",
        "--compare",
        "--lockstep",
        "--seed",
        "1",
        "--out",
        str(out),
    )
    assert done.returncode == 0, done.stdout + done.stderr
    (out / "stdout.txt").write_text(done.stdout)
    return out


@pytest.mark.e2e
def test_amplitude_map_end_to_end(mapped_run, tmp_path) -> None:
    # the summary table names the controllers swept (its column was empty for a map)
    assert re.search(r"│ sweep\s+│ pid, mpid\s+│ pass", (mapped_run / "stdout.txt").read_text())
    data = json.loads((mapped_run / "results.json").read_text())
    jsonschema.validate(data, json.loads(SCHEMA_PATH.read_text()))
    ResultsDocument.from_json(data)  # and it reads back
    (test,) = data["tests"]
    assert test["sweep"]["amplitudes_deg"] == [1.0, 2.0, 5.0, 10.0]
    mapped = test["amplitude_map"]
    assert [s["amplitude_deg"] for s in mapped["sweeps"]] == [1.0, 2.0, 5.0, 10.0]
    # the fin's rate limit (144 deg/s at 9500 rpm) is reached at 10 deg
    assert 135.0 < mapped["fin_peak_rate_deg_s"] < 155.0
    ten = mapped["sweeps"][3]["controllers"]["pid"]["fin"]["points"]
    limited = [p["freq_hz"] for p in ten if p["rate_limited"]]
    assert limited and min(limited) < 2.6  # from about 144 / (2 pi 10) = 2.3 Hz
    # the bandwidth falls with the amplitude once the rate limit bites
    for controller in ("pid", "mpid"):
        bw = mapped["bandwidth_hz"][controller]
        assert bw[2] is not None and bw[3] is not None and bw[3] < bw[2] - 0.5
    assert "bandwidth is wider at" in mapped["bandwidth_statement"]
    with (mapped_run / "frequency_response.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == 4 * 2 * 25
    assert {float(r["amplitude_deg"]) for r in rows} == {1.0, 2.0, 5.0, 10.0}
    done = bench("report", str(mapped_run), "--out", str(tmp_path))
    assert done.returncode == 0, done.stdout + done.stderr
    html = (tmp_path / "report.html").read_text()
    assert "against frequency and amplitude" in html and "rate-limit boundary" in html
    assert "Over the amplitude map" in html
    for stem in ("pid_magnitude_map", "mpid_phase_map", "bandwidth", "at_10_deg_bode"):
        assert list(tmp_path.glob(f"*{stem}.png")), stem


@pytest.mark.parametrize(
    ("raw", "message"),
    [
        ({"method": "swept"}, "method: must be one of stepped, chirp, multisine; got 'swept'"),
        ({"amplitudes_deg": "1,2"}, "amplitudes_deg: must be a list of amplitudes in deg"),
        ({"amplitudes_deg": [1, 0]}, "finite and > 0 deg"),
        ({"method": "chirp", "freqs": "0.2,0.2001"}, "common spacing"),
        ({"method": "chirp", "amplitudes_deg": [5, 10], "freqs": "0.2:6.0:0.2"}, "(at 10 deg)"),
    ],
)
def test_sweep_keys_are_checked_when_the_test_is_read(raw, message) -> None:
    from bench.campaign import parse_test

    with pytest.raises(UsageError, match=re.escape(message)):
        parse_test({"name": "s", "kind": "sweep", **raw})


def test_a_sweep_spec_keeps_its_method_and_amplitudes() -> None:
    from bench.campaign import Campaign, campaign_duration_s, parse_test

    spec = parse_test(
        {
            "name": "s",
            "kind": "sweep",
            "method": "chirp",
            "amplitudes_deg": [10, 1],
            "freqs": "0.2:3.0:0.1",
            "controllers": ["pid", "mpid"],
        }
    )
    assert spec.sweep["method"] == "chirp" and spec.sweep["amplitudes_deg"] == (1.0, 10.0)
    # 2 controllers x 2 amplitudes x (2 s + 1.5 x 10 s)
    assert campaign_duration_s(Campaign("c", "", Path("c.toml"), (spec,))) == pytest.approx(68.0)
