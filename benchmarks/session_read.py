"""Reading a recorded session: ``bench info``, the telemetry as arrays, CSV and .mat export.

Builds a synthetic session of ``--seconds`` (one hour by default) of 500 Hz bench traffic in a
temporary directory: 500 Hz telemetry, the 500 Hz setpoint stream, 20 Hz heartbeats, 1 Hz
LINK_COUNTERS and link health, and the raw bytes of both directions, written by the real
Recorder the way the link feeds it (``tests/recording/synthetic_bench.py``; building an hour
takes one to two minutes, mostly the recorder's zstd level 19). ``--session PATH`` times an
existing file instead, ``--keep PATH`` keeps the one built.

Figures, in wall seconds, each from a fresh start (nothing cached between them; the best of
``--repeat`` runs): ``info_s`` is :func:`session_info` (what ``bench info`` prints);
``arrays_s`` is :func:`read_session` and all the telemetry into arrays
(``Session.telemetry()``: every sample in engineering units); ``table_s`` (not on the last
line) the same with ``Session.telemetry_table()`` (recorded and raw protocol fields) too;
``export_csv_s`` and ``export_mat_s`` are :func:`export_session` to a directory of CSV files
and to a .mat file.
Last line: ``info_s=<x> arrays_s=<x> export_csv_s=<x> export_mat_s=<x>``.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests" / "recording"))

from synthetic_bench import SyntheticSession, drive  # noqa: E402

from bench.export import export_session  # noqa: E402
from bench.sessionfile.reader import read_session, session_info  # noqa: E402
from bench.sessionfile.writer import Recorder  # noqa: E402


def build(path: Path, seconds: float) -> float:
    """Record ``seconds`` of synthetic traffic into ``path``; returns the wall time taken."""
    synthetic = SyntheticSession(seconds)
    start = time.perf_counter()
    with Recorder(path, {"session": {"benchmark": "session_read"}}, ident=synthetic.ident) as rec:

        def keep_up(_frame: object) -> None:  # faster than real time: let the writer follow
            while rec.backlog > 100_000:
                time.sleep(0.05)

        drive(rec, synthetic, on_frame=keep_up)
    return time.perf_counter() - start


def best_of(repeat: int, action: Callable[[], object]) -> float:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        action()
        times.append(time.perf_counter() - start)
    return min(times)


def arrays(path: Path) -> int:
    return len(read_session(path).telemetry())


def table(path: Path) -> int:
    session = read_session(path)
    return len(session.telemetry()) + len(session.telemetry_table())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=3600.0, help="traffic to build, s")
    parser.add_argument("--session", type=Path, help="time this session file (no build)")
    parser.add_argument("--keep", type=Path, help="keep the session built at this path")
    parser.add_argument("--repeat", type=int, default=1, help="runs per figure (the best)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        if args.session is not None:
            path = args.session
            print(f"session {path}")
        else:
            path = tmp / "session.mcap"
            built_s = build(path, args.seconds)
            print(f"built {args.seconds:g} s of 500 Hz traffic in {built_s:.1f} s")
            if args.keep is not None:
                shutil.copyfile(path, args.keep)
        size = path.stat().st_size
        info = session_info(path)
        samples = info["telemetry"]["samples"] if info["telemetry"] else 0
        print(f"file {size / 1e6:.1f} MB, {info['duration_s']:.0f} s, {samples} samples")
        info_s = best_of(args.repeat, lambda: session_info(path))
        print(f"info: {info_s:.3f} s")
        arrays_s = best_of(args.repeat, lambda: arrays(path))
        print(f"telemetry into arrays: {arrays_s:.3f} s ({samples / arrays_s / 1e6:.2f} M/s)")
        table_s = best_of(args.repeat, lambda: table(path))
        print(f"telemetry into arrays and the table: {table_s:.3f} s")
        csv_s = best_of(args.repeat, lambda: export_session(path, "csv", tmp / "csv"))
        csv_mb = sum(f.stat().st_size for f in (tmp / "csv").iterdir()) / 1e6
        print(f"export to CSV: {csv_s:.3f} s ({csv_mb:.0f} MB)")
        mat_s = best_of(args.repeat, lambda: export_session(path, "mat", tmp / "session.mat"))
        mat_mb = (tmp / "session.mat").stat().st_size / 1e6
        print(f"export to .mat: {mat_s:.3f} s ({mat_mb:.0f} MB)")
        print(
            f"info_s={info_s:.3f} arrays_s={arrays_s:.3f} export_csv_s={csv_s:.3f} "
            f"export_mat_s={mat_s:.3f}"
        )


if __name__ == "__main__":
    main()
