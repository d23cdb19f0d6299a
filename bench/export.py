"""Export a recorded session to CSV files or a MATLAB .mat file.

Times are in seconds: ``t_s`` on the OBC clock (the session's log time), ``host_time_s`` on the
host clock (Unix time). Telemetry is one row per control-loop sample (a full-rate frame gives four
rows, 2 kHz), in engineering units from :class:`bench.telemetry.TelemetryArrays`.

CSV (``out`` is a directory, created if needed): ``telemetry.csv``, the wide table
``t_s, tick, ref_deg, pot_deg, encoder_count, motor_deg, encoder_fin_deg, load_nm, u_v,
current_a, state, flags, host_time_s``; one file per other recorded topic, named after it
(``obc_status.csv`` for ``/obc/status``; ``obc_telemetry.csv`` holds the raw protocol fields);
and ``metadata.json`` with the session metadata and the unit of every column.

MAT (``out`` is a ``.mat`` file): one struct per topic (``telemetry``, ``obc_status``, ...) whose
fields are column arrays (text columns are cell arrays), a ``units`` struct of structs
(``units.telemetry.pot_deg = 'deg'``) and a ``metadata`` struct (``metadata.session.operator``).

Both are written in bulk, from the arrays: the CSV files byte for byte as ``csv.writer`` writes
them (:mod:`bench.csvtext`), the .mat file as ``scipy.io.savemat`` would (:mod:`bench.matfile`;
the same variables, compressed faster).
"""

from __future__ import annotations

import csv
import functools
import io
import json
import os
import re
from collections.abc import Callable, Iterable
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any, Final

import numpy as np

from bench.csvtext import HexColumn, write_csv
from bench.errors import UsageError
from bench.inputs import output_refusal
from bench.sessionfile.format import TOPICS
from bench.sessionfile.reader import Session, read_session

__all__ = [
    "EXPORT_FORMATS",
    "TELEMETRY_COLUMNS",
    "ExportError",
    "export_session",
    "session_tables",
    "unit_of",
]

CAN_TRACE_FORMATS = ("asc", "blf")
EXPORT_FORMATS = ("csv", "mat", *CAN_TRACE_FORMATS)

TELEMETRY_COLUMNS = (
    "t_s",
    "tick",
    "ref_deg",
    "pot_deg",
    "encoder_count",
    "motor_deg",
    "encoder_fin_deg",
    "load_nm",
    "u_v",
    "current_a",
    "state",
    "flags",
    "host_time_s",
)

_UNIT_SUFFIXES = (
    ("_mdeg", "mdeg"),
    ("_deg_s", "deg/s"),
    ("_deg", "deg"),
    ("_ns", "ns"),
    ("_us", "us"),
    ("_ms", "ms"),
    ("_s", "s"),
    ("_nm", "N m"),
    ("_mv", "mV"),
    ("_v", "V"),
    ("_ma", "mA"),
    ("_a", "A"),
    ("_hz", "Hz"),
    ("_ppm", "ppm"),
    ("_raw", "LSB"),
    ("_per_deg", "V/deg"),
    ("_per_deg_s", "V/(deg s)"),
    ("_s_per_deg", "V s/deg"),
)
_EXACT_UNITS = {
    "tick": "tick",
    "apply_tick": "tick",
    "encoder_count": "count",
    "kp_v_per_deg": "V/deg",
    "ki_v_per_deg_s": "V/(deg s)",
    "kd_v_s_per_deg": "V s/deg",
    "output_limit_v": "V",
    "length": "byte",
    "arbitration_id": "",
    "data_hex": "hex",
}


class ExportError(UsageError):
    """The export cannot be done: unknown format, or a destination that cannot be written. A
    :class:`bench.errors.UsageError` (so a ValueError): the CLI exits with code 2. ``path`` is
    the destination, ``problem`` what is wrong with it (``None`` for an unknown format)."""

    def __init__(self, problem: str, path: str | os.PathLike[str] | None = None) -> None:
        super().__init__(problem)
        self.path = None if path is None else Path(path)
        self.problem = problem


def unit_of(name: str) -> str:
    """The unit a column name carries (``pot_deg`` -> ``deg``; ``""`` when it has none)."""
    base = name.rsplit(".", 1)[-1]
    if base in _EXACT_UNITS:
        return _EXACT_UNITS[base]
    for suffix, unit in sorted(_UNIT_SUFFIXES, key=lambda item: -len(item[0])):
        if base.endswith(suffix):
            return unit
    return ""


# --------------------------------------------------------------------------------------------
# Tables


def session_tables(session: Session) -> dict[str, dict[str, np.ndarray]]:
    """Every recorded topic as columns (name -> array), keyed by a file/variable-safe name:
    ``telemetry`` (the wide engineering table), ``obc_telemetry``, ``bench_setpoints``,
    ``link_raw_rx``, ``obc_status``, ... Topics without messages (and JSON topics without an
    object message) are left out. The ``data_hex`` column of the raw topics is a
    :class:`bench.csvtext.HexColumn` (``np.asarray`` of it is the array of hex strings): the
    writers take the hex of the whole stream at once."""
    tables = {name: make() for name, make in _table_makers(session).items()}
    return {name: table for name, table in tables.items() if table}


def _table_makers(session: Session) -> dict[str, Callable[[], dict[str, Any]]]:
    """What :func:`session_tables` gives, each table made when called (an empty one for a JSON
    topic without an object message)."""
    makers: dict[str, Callable[[], dict[str, Any]]] = {}
    counts = session.message_counts
    for topic in sorted(counts):
        if not counts[topic]:
            continue
        name = _safe_name(topic)
        key = next((k for k, t in TOPICS.items() if t.topic == topic), None)
        if key == "telemetry":
            makers["telemetry"] = functools.partial(_telemetry_table, session)
            makers[name] = functools.partial(_raw_telemetry_table, session)
        elif key == "setpoints":
            makers[name] = functools.partial(_setpoint_table, session)
        elif key in ("raw_rx", "raw_tx"):
            makers[name] = functools.partial(_raw_table, session, key[4:])
        elif key == "can":
            makers[name] = functools.partial(_can_table, session)
        else:
            makers[name] = functools.partial(_json_table, session, topic)
    return makers


def _telemetry_table(session: Session) -> dict[str, np.ndarray]:
    tel = session.telemetry()
    hosts = tel.host_time_ns if tel.host_time_ns is not None else np.zeros(len(tel), np.int64)
    columns = {name: getattr(tel, name) for name in TELEMETRY_COLUMNS[:-1]}
    columns["host_time_s"] = hosts / 1e9
    return columns


def _raw_telemetry_table(session: Session) -> dict[str, np.ndarray]:
    table = session.telemetry_table()
    out = {"t_s": table["log_time_ns"] / 1e9}
    for name in table.dtype.names or ():
        if name in ("host_time_ns", "log_time_ns") or table.dtype[name].kind == "f":
            continue
        out[name] = table[name].astype(np.int64)
    out["host_time_s"] = table["host_time_ns"] / 1e9
    return out


def _setpoint_table(session: Session) -> dict[str, np.ndarray]:
    sp = session.setpoints()
    rate = session.scaling.tick_rate_hz if session.scaling is not None else 2000
    return {
        "t_s": sp.log_time_ns / 1e9,
        "apply_tick": sp.apply_tick,
        "apply_t_s": sp.apply_tick / float(rate),
        "ref_mdeg": sp.ref_mdeg,
        "ref_deg": sp.ref_deg,
        "seq": sp.seq,
        "host_time_s": sp.host_time_ns / 1e9,
    }


def _raw_table(session: Session, direction: str) -> dict[str, Any]:
    stream = session.raw_stream(direction)
    return {
        "t_s": stream.log_time_ns / 1e9,
        "host_time_s": stream.host_time_ns / 1e9,
        "length": stream.length.astype(np.int64),
        "data_hex": HexColumn(stream.data, stream.start, stream.length),
    }


def _can_table(session: Session) -> dict[str, Any]:
    frames = session.can_frames
    return {
        "t_s": frames.log_time_ns / 1e9,
        "host_time_s": frames.host_time_ns / 1e9,
        "arbitration_id": frames.arbitration_id,
        "flags": frames.flags,
        "length": frames.length,
        "data_hex": HexColumn(frames.data, frames.start, frames.length),
    }


def _json_table(session: Session, topic: str) -> dict[str, np.ndarray]:
    rows: list[dict[str, Any]] = []
    times: list[int] = []
    hosts: list[int] = []
    for message in session.messages(topic):
        if not isinstance(message.data, dict):
            continue
        flat = _flatten(message.data)
        hosts.append(int(flat.pop("host_time_ns", message.publish_time_ns)))
        times.append(message.log_time_ns)
        rows.append(flat)
    if not rows:
        return {}
    names: dict[str, None] = {}
    for row in rows:
        names.update(dict.fromkeys(row))
    out = {"t_s": np.array(times, dtype=np.int64) / 1e9}
    for name in names:
        out[name] = _column([row.get(name) for row in rows])
    out["host_time_s"] = np.array(hosts, dtype=np.int64) / 1e9
    return out


def _flatten(data: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in data.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(_flatten(value, f"{name}."))
        elif isinstance(value, list):
            out[name] = json.dumps(value)
        else:
            out[name] = value
    return out


def _column(values: list[Any]) -> np.ndarray:
    """int64 if all ints, float64 if all numbers (None as nan), else text."""
    present = [v for v in values if v is not None]
    if present and all(isinstance(v, int) and not isinstance(v, bool) for v in present):
        if len(present) == len(values):
            return np.array(values, dtype=np.int64)
    if present and all(isinstance(v, int | float) for v in present):
        return np.array([np.nan if v is None else float(v) for v in values], dtype=np.float64)
    return np.array(["" if v is None else str(v) for v in values], dtype=object)


def _safe_name(topic: str) -> str:
    name = re.sub(r"\W+", "_", topic).strip("_") or "topic"
    return name if name[0].isalpha() else f"t_{name}"


def _units(tables: dict[str, dict[str, np.ndarray]]) -> dict[str, dict[str, str]]:
    return {name: {col: unit_of(col) for col in table} for name, table in tables.items()}


# --------------------------------------------------------------------------------------------
# Writers


def export_session(
    path: str | os.PathLike[str],
    fmt: str,
    out: str | os.PathLike[str],
    *,
    overwrite: bool = False,
    on_damage: Callable[[str], None] | None = None,
) -> list[Path]:
    """Export the session at ``path`` as ``fmt`` (``"csv"``: into directory ``out``; ``"mat"``:
    to the file ``out``; ``"asc"``, ``"blf"``: its CAN frames as a CAN trace, to the file
    ``out``, :mod:`bench.cantrace`); returns the files written. A file the export would write
    that exists already is refused unless ``overwrite``, and the session itself (a link to it
    too) always. ``on_damage`` is called with the damage report of a damaged source (what is
    exported is what could be read). Raises :class:`ExportError` for an unknown format, a
    destination that cannot be written or is refused, or a CAN trace of a session without
    CAN frames, :class:`SessionFileError` for a file that is not a session."""
    fmt = str(fmt).lower()
    if fmt not in EXPORT_FORMATS:
        raise ExportError(f"unknown export format {fmt!r}: use one of {', '.join(EXPORT_FORMATS)}")
    out = Path(out)
    if fmt == "mat":
        if out.suffix.lower() != ".mat":
            raise ExportError(f"MAT export needs a .mat file path, not {out}", out)
        if out.is_dir():
            raise ExportError(f"{out} is a directory: MAT export needs a .mat file path", out)
    session = read_session(path)
    if fmt == "csv":
        targets = [out / f"{name}.csv" for name in _table_makers(session)]
        targets.append(out / "metadata.json")
    else:
        targets = [out]
    for target in targets:
        refusal = output_refusal(
            target,
            Path(path),
            overwrite=overwrite,
            what="the session being exported",
            option="--out",
        )
        if refusal is not None:
            raise ExportError(refusal, target)
    if session.damage and on_damage is not None:
        on_damage(session.damage)
    if fmt in CAN_TRACE_FORMATS:
        from bench.cantrace import export_can_trace

        return [export_can_trace(session, fmt, out)]
    try:
        if fmt == "csv":
            return _write_csv(session, out)
        return [_write_mat(session, session_tables(session), out)]
    except OSError as error:
        raise ExportError(f"cannot write {out}: {error.strerror or error}", out) from error


def _write_csv(session: Session, out: Path) -> list[Path]:
    if out.exists() and not out.is_dir():
        raise ExportError(
            f"{out} exists and is not a directory: CSV export writes a directory", out
        )
    out.mkdir(parents=True, exist_ok=True)
    written: dict[str, Path] = {}
    units: dict[str, dict[str, str]] = {}
    makers = _table_makers(session)
    # each table is made while the one before it is written (making one is mostly on one core,
    # writing on all of them): the long-made ones (the raw bytes put back together) while a
    # large one is written
    order = sorted(makers, key=lambda name: _MAKE_ORDER.get(name, len(_MAKE_ORDER)))
    with ThreadPoolExecutor(max_workers=1) as writer:
        pending: Future[None] | None = None
        try:
            for name in order:
                table = makers[name]()
                if not table:
                    continue
                if pending is not None:
                    pending.result()  # a write error is raised here, before the next write
                target = out / f"{name}.csv"
                pending = writer.submit(_write_csv_table, target, table)
                written[name] = target
                units[name] = {column: unit_of(column) for column in table}
        finally:
            if pending is not None:  # the last write's error (or, after a failed table,
                pending.result()  # its own, with that one as its context) is never lost
    units = {name: units[name] for name in makers if name in units}
    meta = out / "metadata.json"
    meta.write_text(
        json.dumps(
            {
                "source": str(session.path),
                "truncated": session.truncated,
                "damage": session.damage,
                "metadata": session.metadata,
                "units": units,
            },
            indent=2,
        )
        + "\n"
    )
    return [*(written[name] for name in makers if name in written), meta]


# the order _write_csv makes the tables in (others after)
_MAKE_ORDER: Final = {
    name: k
    for k, name in enumerate(
        ("telemetry", "link_raw_rx", "obc_telemetry", "link_raw_tx", "bench_setpoints")
    )
}


def _write_csv_table(target: Path, table: dict[str, Any]) -> None:
    names = list(table)
    values = list(table.values())
    numeric = all(isinstance(v, np.ndarray) and v.dtype.kind in "iuf" for v in values[:-1])
    if numeric and (isinstance(values[-1], HexColumn) or values[-1].dtype.kind in "iuf"):
        header = io.StringIO()
        csv.writer(header).writerow(names)
        with open(target, "wb") as stream:  # the same bytes as csv.writer, in bulk
            write_csv(stream, header.getvalue().encode(), values)
        return
    columns: list[Iterable[Any]] = [_csv_values(np.asarray(v)) for v in values]
    with open(target, "w", newline="") as stream:
        writer = csv.writer(stream)
        writer.writerow(names)
        writer.writerows(zip(*columns, strict=True))


def _csv_values(column: np.ndarray) -> list[Any]:
    values = column.tolist()
    if column.dtype.kind == "f":
        return ["" if v != v else v for v in values]  # nan as an empty cell
    return values


def _write_mat(session: Session, tables: dict[str, dict[str, np.ndarray]], out: Path) -> Path:
    from bench.matfile import write_mat

    if not out.parent.is_dir():
        raise ExportError(f"cannot write {out}: directory {out.parent} does not exist", out)
    content: dict[str, Any] = {name: dict(table) for name, table in tables.items()}
    content["units"] = _units(tables)
    content["metadata"] = {
        _mat_name(record): {_mat_name(k): v for k, v in values.items()}
        for record, values in session.metadata.items()
    }
    content["metadata"]["source"] = {
        "path": str(session.path),
        "truncated": "true" if session.truncated else "false",
        "damage": session.damage or "",
    }
    content = {_mat_name(k): _mat_struct(v) for k, v in content.items()}
    with open(out, "wb") as stream:  # what scipy.io.savemat writes, the big tables in bulk
        write_mat(stream, content)
    return out


def _mat_struct(value: Any) -> Any:
    if isinstance(value, dict):
        return {_mat_name(k): _mat_struct(v) for k, v in value.items()}
    return value


def _mat_name(name: str) -> str:
    """A valid MATLAB field name (letters, digits, underscores; starts with a letter)."""
    safe = re.sub(r"\W", "_", name)
    if not safe or not safe[0].isalpha():
        safe = f"x{safe}"
    return safe[:63]
