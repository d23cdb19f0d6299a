"""The ``simulate`` command and its library function."""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np
import pytest

from sim_obc.params import Params
from sim_obc.simulate import (
    CSV_COLUMNS,
    add_simulate_parser,
    main,
    reference_deg,
    run_simulate,
    simulate_waveform,
)

NEEDED = "t_s ref_deg fin_deg motor_deg encoder_count pot_deg load_nm u_v current_a".split()


def test_writes_the_csv_at_the_control_rate(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run.csv"
    rc = main(
        [
            "--waveform",
            "square",
            "--amplitude-deg",
            "5",
            "--freq-hz",
            "2",
            "--duration-s",
            "0.5",
            "--controller",
            "mpid",
            "--driver",
            "switching",
            "--seed",
            "3",
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    assert "wrote 1000 rows" in capsys.readouterr().out
    with out.open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 1000
    assert {*NEEDED, "saturated", "rate_limited"} <= set(rows[0])
    assert list(rows[0]) == list(CSV_COLUMNS)
    assert float(rows[1]["t_s"]) == pytest.approx(5e-4)
    assert float(rows[0]["ref_deg"]) == 5.0 and float(rows[-1]["ref_deg"]) == -5.0
    int(rows[-1]["encoder_count"])
    assert rows[0]["saturated"] in ("0", "1")


def test_mounts_as_a_subcommand(tmp_path: Path) -> None:
    parser = argparse.ArgumentParser(prog="sim-obc")
    add_simulate_parser(parser.add_subparsers(dest="command"))
    out = tmp_path / "s.csv"
    args = parser.parse_args(
        [
            "simulate",
            "--waveform",
            "step",
            "--amplitude-deg",
            "2",
            "--duration-s",
            "0.1",
            "--feedback",
            "pot",
            "--out",
            str(out),
        ]
    )
    assert args.func is run_simulate
    assert args.func(args) == 0 and out.exists()


@pytest.mark.parametrize(
    "argv",
    [
        ["--amplitude-deg", "12"],
        ["--amplitude-deg", "8", "--offset-deg", "3"],
        ["--waveform", "step", "--amplitude-deg", "-11"],
    ],
)
def test_reference_beyond_the_limit_exits_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str]
) -> None:
    out = tmp_path / "x.csv"
    assert main([*argv, "--duration-s", "0.1", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "10 deg" in err and "limit" in err and "Traceback" not in err
    assert not out.exists()


def test_bad_params_file_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "p.toml"
    f.write_text("[mechanics]\nbacklash_deg = -1\n")
    assert main(["--params", str(f), "--out", str(tmp_path / "x.csv")]) == 2
    assert "mechanics.backlash_deg" in capsys.readouterr().err


def test_reference_waveforms() -> None:
    assert reference_deg("square", 10, 0.5, 0, 0.0) == 10
    assert reference_deg("square", 10, 0.5, 0, 0.999) == 10
    assert reference_deg("square", 10, 0.5, 0, 1.0) == -10
    assert reference_deg("square", 4, 0.5, 1, 1.5) == -3
    assert reference_deg("sine", 10, 1.0, 0, 0.25) == pytest.approx(10)
    assert reference_deg("step", 3, 0.0, 1, 7.0) == 4


def test_simulate_waveform_returns_arrays() -> None:
    d = simulate_waveform(Params(), "sine", 5.0, 1.0, 0.25)
    assert len(d["t_s"]) == 500 and d["encoder_count"].dtype == np.int64
    assert d["saturated"].dtype == bool
    with pytest.raises(ValueError, match="limit"):
        simulate_waveform(Params(), "sine", 10.5, 1.0, 0.25)
    with pytest.raises(ValueError, match="duration"):
        simulate_waveform(Params(), "sine", 5.0, 1.0, 0.0)


def test_an_existing_out_is_kept_unless_forced_and_an_input_never_replaced(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    recording = tmp_path / "session.mcap"
    recording.write_bytes(b"a recording")
    argv = ["--waveform", "step", "--amplitude-deg", "2", "--duration-s", "0.05"]
    assert main([*argv, "--out", str(recording)]) == 2
    assert "exists" in capsys.readouterr().err and recording.read_bytes() == b"a recording"
    assert main([*argv, "--out", str(recording), "--force"]) == 0
    assert recording.read_text().startswith("t_s,")
    params = tmp_path / "p.toml"
    params.write_text("seed = 3\n")
    assert main([*argv, "--params", str(params), "--out", str(params), "--force"]) == 2
    assert "is an input" in capsys.readouterr().err and params.read_text() == "seed = 3\n"
