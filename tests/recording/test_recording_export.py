"""CSV and MAT exports, and the file size budget."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import scipy.io
from conftest import Written
from synthetic_bench import SyntheticSession, drive

from bench.errors import SessionFileError
from bench.export import TELEMETRY_COLUMNS, ExportError, export_session, unit_of
from bench.sessionfile.reader import read_session
from bench.sessionfile.writer import Recorder

SIZE_BUDGET_BYTES_PER_HOUR = 100e6


def _read_csv(path: Path) -> tuple[list[str], list[list[str]]]:
    with open(path, newline="") as stream:
        rows = list(csv.reader(stream))
    return rows[0], rows[1:]


def test_csv_export(tmp_path: Path, standard_session: Written) -> None:
    out = tmp_path / "csv"
    files = export_session(standard_session.path, "csv", out)
    names = {f.name for f in files}
    assert {
        "telemetry.csv",
        "obc_telemetry.csv",
        "bench_setpoints.csv",
        "link_raw_rx.csv",
        "link_raw_tx.csv",
        "obc_status.csv",
        "obc_faults.csv",
        "bench_events.csv",
        "metadata.json",
    } <= names
    header, rows = _read_csv(out / "telemetry.csv")
    assert tuple(header) == TELEMETRY_COLUMNS
    assert len(rows) == len(standard_session.frames)
    tel = read_session(standard_session.path).telemetry()
    first = dict(zip(header, rows[10], strict=True))
    assert float(first["t_s"]) == tel.t_s[10] == standard_session.frames[10].telemetry.tick / 2000
    assert float(first["pot_deg"]) == tel.pot_deg[10]
    assert float(first["encoder_fin_deg"]) == tel.encoder_fin_deg[10]
    assert int(first["encoder_count"]) == standard_session.frames[10].telemetry.encoder_count
    assert float(first["host_time_s"]) == pytest.approx(
        standard_session.frames[10].host_rx_ns / 1e9
    )
    meta = json.loads((out / "metadata.json").read_text())
    units = meta["units"]["telemetry"]
    assert units["t_s"] == "s" and units["pot_deg"] == "deg" and units["load_nm"] == "N m"
    assert units["u_v"] == "V" and units["current_a"] == "A" and units["host_time_s"] == "s"
    assert meta["metadata"]["session"]["campaign"] == "test"
    header, rows = _read_csv(out / "bench_setpoints.csv")
    assert header[:3] == ["t_s", "apply_tick", "apply_t_s"] and len(rows) == 2000
    assert int(rows[0][1]) == standard_session.frames[0].setpoint.apply_tick
    header, rows = _read_csv(out / "obc_faults.csv")
    assert dict(zip(header, rows[0], strict=True))["code_name"] == "WATCHDOG"
    header, rows = _read_csv(out / "link_raw_tx.csv")
    assert (
        bytes.fromhex(rows[0][header.index("data_hex")]) == standard_session.frames[0].tx_writes[0]
    )


def test_mat_export(tmp_path: Path, standard_session: Written) -> None:
    out = tmp_path / "session.mat"
    assert export_session(standard_session.path, "mat", out) == [out]
    mat = scipy.io.loadmat(out, simplify_cells=True)
    tel = read_session(standard_session.path).telemetry()
    for name in TELEMETRY_COLUMNS[:-1]:
        np.testing.assert_array_equal(mat["telemetry"][name], getattr(tel, name), err_msg=name)
    np.testing.assert_allclose(mat["telemetry"]["host_time_s"], tel.host_time_ns / 1e9)
    assert mat["units"]["telemetry"]["ref_deg"] == "deg"
    assert mat["units"]["bench_setpoints"]["apply_t_s"] == "s"
    assert mat["metadata"]["session"]["operator_note"] == "round trip"
    assert mat["metadata"]["scaling"]["tick_rate_hz"] == "2000"
    assert len(mat["bench_setpoints"]["ref_deg"]) == 2000
    assert mat["bench_events"]["kind"].tolist() == ["note", "gap"]


def test_full_rate_export_has_one_row_per_2khz_sample(
    tmp_path: Path, full_session: Written
) -> None:
    export_session(full_session.path, "csv", tmp_path / "full")
    header, rows = _read_csv(tmp_path / "full" / "telemetry.csv")
    ticks = [int(r[header.index("tick")]) for r in rows]
    assert len(ticks) == 4 * len(full_session.frames) and ticks == list(
        range(ticks[0], ticks[-1] + 1)
    )


def test_export_errors(tmp_path: Path, standard_session: Written) -> None:
    with pytest.raises(ExportError, match="unknown export format 'xlsx'"):
        export_session(standard_session.path, "xlsx", tmp_path / "x")
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    with pytest.raises(ExportError, match="cannot write"):
        export_session(standard_session.path, "csv", blocker / "csv")
    with pytest.raises(ExportError, match="not a directory"):
        export_session(standard_session.path, "csv", blocker)
    with pytest.raises(ExportError, match=r"\.mat file path"):
        export_session(standard_session.path, "mat", tmp_path / "session.csv")
    with pytest.raises(ExportError, match="does not exist"):
        export_session(standard_session.path, "mat", tmp_path / "missing" / "s.mat")
    bad = tmp_path / "bad.mcap"
    bad.write_text("hello")
    with pytest.raises(SessionFileError):
        export_session(bad, "csv", tmp_path / "out")


def test_units_from_names() -> None:
    assert [unit_of(n) for n in ("t_s", "fin_limit_mdeg", "watchdog_ms", "kp_v_per_deg")] == [
        "s",
        "mdeg",
        "ms",
        "V/deg",
    ]
    assert unit_of("state") == "" and unit_of("fields.kd_v_s_per_deg") == "V s/deg"


def _bytes_per_hour(tmp_path: Path) -> float:
    seconds = 60.0
    synthetic = SyntheticSession(seconds)
    path = tmp_path / "size.mcap"
    with Recorder(path, {"session": {"test": "size"}}, ident=synthetic.ident) as rec:
        drive(rec, synthetic)
    per_hour = path.stat().st_size * 3600.0 / seconds
    print(f"{per_hour / 1e6:.1f} MB per hour of 500 Hz telemetry, setpoints and raw bytes")
    return per_hour


def test_file_size_per_hour_within_budget(tmp_path: Path) -> None:
    """500 Hz telemetry, 500 Hz setpoints and the raw bytes of both directions: 97 MB/h measured
    in format 3 (benchmarks/recorder.py: telemetry 76, 29 of them the message index; setpoints
    14, raw rx 3, raw tx 1), from 165 MB/h in format 2: the raw link bytes that the telemetry
    and setpoint records re-create exactly are not stored twice, and chunks are compressed at
    zstd level 19."""
    assert _bytes_per_hour(tmp_path) <= SIZE_BUDGET_BYTES_PER_HOUR
