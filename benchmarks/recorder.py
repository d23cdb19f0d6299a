"""Session recorder throughput and file size on synthetic 500 Hz bench traffic.

Writes ``--seconds`` of synthetic traffic (telemetry, setpoints, raw link bytes in both
directions, 20 Hz heartbeats, 1 Hz LINK_COUNTERS and link health) into a Recorder as fast as the
calls go, closes it (summary and indexes written), and reads the file back. The traffic comes
from ``tests/recording/synthetic_bench.py`` (frames are built before the clock starts).

Figures: ``recorder_msgs_per_s`` is ``write_*`` calls per second of wall time from the first call
to the end of ``close()`` (so it includes the writer thread's encoding, compression and I/O);
``bytes_per_hour`` is the file size scaled to one hour of traffic (the size budget is 100 MB per
hour with the standard profile); ``realtime_factor`` is recorded seconds per wall second.
Last line: ``recorder_msgs_per_s=<n> bytes_per_hour=<n> mb_per_hour=<x> realtime_factor=<x>``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests" / "recording"))

from synthetic_bench import SyntheticSession, drive  # noqa: E402

from bench.recorder import Recorder  # noqa: E402
from bench.session import read_session  # noqa: E402


def run(seconds: float, profile: str, chunk_interval_s: float) -> dict[str, float]:
    session = SyntheticSession(seconds, profile=profile)
    frames = list(session.frames())
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mcap"
        start = time.perf_counter()
        with Recorder(
            path,
            {"session": {"benchmark": "recorder"}},
            ident=session.ident,
            chunk_interval_s=chunk_interval_s,
        ) as recorder:
            calls = drive(recorder, session, frames=frames)
            enqueued = time.perf_counter()
        elapsed = time.perf_counter() - start
        size = path.stat().st_size
        read_start = time.perf_counter()
        read_back = read_session(path)
        telemetry = read_back.telemetry()
        read_s = time.perf_counter() - read_start
        if read_back.truncated or len(telemetry) != len(frames) * (4 if profile == "full" else 1):
            raise SystemExit(f"read back {len(telemetry)} samples from {path}: {read_back}")
    return {
        "calls": calls,
        "enqueue_s": enqueued - start,
        "elapsed_s": elapsed,
        "msgs_per_s": calls / elapsed,
        "size": size,
        "bytes_per_hour": size * 3600.0 / seconds,
        "realtime_factor": seconds / elapsed,
        "read_s": read_s,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="traffic to record, s")
    parser.add_argument("--profile", choices=("standard", "full"), default="standard")
    parser.add_argument("--chunk-interval", type=float, default=0.5, help="chunk age limit, s")
    args = parser.parse_args()
    r = run(args.seconds, args.profile, args.chunk_interval)
    print(f"profile {args.profile}, {args.seconds:g} s of 500 Hz traffic, {r['calls']} calls")
    print(f"enqueue {r['enqueue_s']:.2f} s, until closed {r['elapsed_s']:.2f} s")
    print(f"file {r['size'] / 1e6:.2f} MB -> {r['bytes_per_hour'] / 1e6:.1f} MB per hour")
    print(f"read back (read_session + telemetry) {r['read_s']:.2f} s")
    print(
        f"recorder_msgs_per_s={r['msgs_per_s']:.0f} bytes_per_hour={r['bytes_per_hour']:.0f} "
        f"mb_per_hour={r['bytes_per_hour'] / 1e6:.1f} realtime_factor={r['realtime_factor']:.1f}"
    )


if __name__ == "__main__":
    main()
