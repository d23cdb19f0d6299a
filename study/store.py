"""A study's results on disk: one row per sample, written as samples finish, resumable.

``OUT/study.json`` names the study (its file's digest), the format and the columns;
``OUT/results.parquet/part-NNNNNN.parquet`` (Parquet: one file per finished batch, each
written to a temporary name and renamed, so a part is whole or absent) or ``OUT/results.csv``
(CSV: rows appended and flushed per batch; a line cut short by a kill is dropped on reopening)
hold the rows. Reopening the same ``OUT`` for the same study resumes it: the samples already
there are not run again (``retry_failed`` runs the ``failed`` ones again; the newest row of a
sample wins). Another study's ``OUT`` is refused.
"""

from __future__ import annotations

import csv
import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from study.run import columns
from study.spec import Study, StudyError

__all__ = ["FORMATS", "ResultStore"]

FORMATS = ("parquet", "csv")


class ResultStore:
    """The rows of one study in ``out_dir`` (see the module docstring)."""

    def __init__(self, out_dir: Path, study: Study, fmt: str = "parquet") -> None:
        if fmt not in FORMATS:
            raise StudyError(f"--format: must be parquet or csv; got {fmt!r}")
        self.out_dir = Path(out_dir)
        self.study = study
        self.columns = columns(study)
        self.types = dict(self.columns)
        meta_path = self.out_dir / "study.json"
        meta = {
            "name": study.name,
            "study_file": str(study.path),
            "digest": study.digest,
            "samples": study.samples,
            "format": fmt,
            "columns": [name for name, _ in self.columns],
        }
        if meta_path.exists():
            try:
                old = json.loads(meta_path.read_text())
            except (OSError, ValueError) as error:
                raise StudyError(f"{meta_path}: unreadable ({error})") from error
            if old.get("digest") != meta["digest"]:
                raise StudyError(
                    f"{self.out_dir}: holds the results of another study file "
                    f"({old.get('study_file')}, or this one since changed); give a new --out"
                )
            if old.get("format") != fmt:
                raise StudyError(
                    f"{self.out_dir}: holds {old.get('format')} results; give --format "
                    f"{old.get('format')} to resume it"
                )
        else:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            tmp = meta_path.with_suffix(".json.tmp")
            tmp.write_text(json.dumps(meta, indent=2) + "\n")
            os.replace(tmp, meta_path)
        self.fmt = fmt
        if fmt == "parquet":
            self.path = self.out_dir / "results.parquet"
            self.path.mkdir(exist_ok=True)
            for stale in self.path.glob("*.tmp"):
                stale.unlink()
        else:
            self.path = self.out_dir / "results.csv"
            self._repair_csv()

    # --- writing ---------------------------------------------------------------------------

    def write(self, rows: list[dict[str, Any]]) -> None:
        """Append finished samples' rows (durably: a part file or a flushed CSV block)."""
        if not rows:
            return
        if self.fmt == "parquet":
            self._write_parquet(rows)
        else:
            self._write_csv(rows)

    def _arrow_schema(self) -> Any:
        import pyarrow as pa

        kinds = {"int": pa.int64(), "float": pa.float64(), "bool": pa.bool_(), "str": pa.string()}
        return pa.schema([(name, kinds[kind]) for name, kind in self.columns])

    def _write_parquet(self, rows: list[dict[str, Any]]) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        schema = self._arrow_schema()
        data = {name: [row[name] for row in rows] for name, _ in self.columns}
        table = pa.table(data, schema=schema)
        number = len(list(self.path.glob("part-*.parquet")))
        while (self.path / f"part-{number:06d}.parquet").exists():
            number += 1
        final = self.path / f"part-{number:06d}.parquet"
        tmp = final.with_suffix(".tmp")
        pq.write_table(table, tmp)
        with tmp.open("rb") as handle:
            os.fsync(handle.fileno())
        os.replace(tmp, final)

    def _repair_csv(self) -> None:
        if not self.path.exists():
            return
        data = self.path.read_bytes()
        if data and not data.endswith(b"\n"):
            cut = data.rfind(b"\n") + 1
            with self.path.open("r+b") as handle:
                handle.truncate(cut)

    def _write_csv(self, rows: list[dict[str, Any]]) -> None:
        new = not self.path.exists() or self.path.stat().st_size == 0
        with self.path.open("a", newline="", encoding="utf-8") as handle:
            writer = csv.writer(handle)
            if new:
                writer.writerow([name for name, _ in self.columns])
            for row in rows:
                writer.writerow([_csv_text(row[name]) for name, _ in self.columns])
            handle.flush()
            os.fsync(handle.fileno())

    # --- reading ---------------------------------------------------------------------------

    def rows(self) -> list[dict[str, Any]]:
        """Every sample's newest row, by sample number."""
        latest: dict[int, dict[str, Any]] = {}
        if self.fmt == "parquet":
            import pyarrow.parquet as pq

            for part in sorted(self.path.glob("part-*.parquet")):
                table = pq.read_table(part)
                for row in table.to_pylist():
                    latest[int(row["sample"])] = row
        elif self.path.exists():
            with self.path.open(newline="", encoding="utf-8") as handle:
                reader = csv.reader(handle)
                header = next(reader, None)
                if header is not None:
                    if header != [name for name, _ in self.columns]:
                        raise StudyError(f"{self.path}: its columns are not this study's")
                    for record in reader:
                        if len(record) != len(header):
                            continue  # a row cut short
                        row = {
                            name: _from_csv(text, self.types[name])
                            for name, text in zip(header, record, strict=True)
                        }
                        latest[int(row["sample"])] = row
        return [latest[k] for k in sorted(latest)]

    def done(self, *, retry_failed: bool = False) -> set[int]:
        """Samples that need not run again."""
        return {
            int(row["sample"])
            for row in self.rows()
            if not (retry_failed and row["status"] != "ok")
        }

    def table(self) -> dict[str, np.ndarray]:
        """The newest rows as columns (numpy arrays; strings as object arrays)."""
        rows = self.rows()
        out: dict[str, np.ndarray] = {}
        for name, kind in self.columns:
            values = [row.get(name) for row in rows]
            if kind == "float":
                out[name] = np.array([math.nan if v is None else v for v in values], float)
            elif kind == "int":
                out[name] = np.array([0 if v is None else v for v in values], np.int64)
            elif kind == "bool":
                out[name] = np.array([bool(v) for v in values], bool)
            else:
                out[name] = np.array(["" if v is None else v for v in values], object)
        return out


def _csv_text(value: Any) -> str:
    if isinstance(value, bool | np.bool_):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)  # round-trips exactly (nan as 'nan')
    return str(value)


def _from_csv(text: str, kind: str) -> Any:
    if kind == "int":
        return int(text)
    if kind == "float":
        return float(text) if text else math.nan
    if kind == "bool":
        return text == "true"
    return text
