"""Child process for the crash and disk-full tests (run as a script, not collected by pytest).

``crash_child.py record PATH SECONDS``: records synthetic 500 Hz traffic in real time and prints
the tick of every telemetry frame as soon as the recorder accepted it (one line per frame,
flushed), until killed.

``crash_child.py fill PATH LIMIT_BYTES``: the same as fast as possible into a file that may not
grow beyond LIMIT_BYTES (RLIMIT_FSIZE, as on a full disk); prints one JSON line saying where the
RecordingError surfaced.
"""

from __future__ import annotations

import json
import resource
import signal
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from synthetic_bench import SyntheticSession, drive

from bench.errors import RecordingError
from bench.sessionfile.writer import Recorder


def record(path: str, seconds: float) -> None:
    synthetic = SyntheticSession(seconds)
    frames = list(synthetic.frames())
    out = sys.stdout
    with Recorder(path, {"session": {"test": "crash"}}, ident=synthetic.ident) as rec:
        drive(
            rec,
            synthetic,
            frames=frames,
            realtime=True,
            on_frame=lambda frame: (out.write(f"{frame.telemetry.tick}\n"), out.flush()),
        )


def fill(path: str, limit: int) -> None:
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # get EFBIG instead of being killed
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    synthetic = SyntheticSession(60.0)
    where, error = "none", ""
    rec = Recorder(path, {"session": {"test": "disk full"}}, ident=synthetic.ident)
    try:
        for frame in synthetic.frames():
            rec.write_telemetry(frame.telemetry, frame.host_rx_ns)
            for read in frame.rx_reads:
                rec.write_raw("rx", read, frame.setpoint_log_ns, frame.host_rx_ns)
    except RecordingError as exc:
        where, error = "write", f"{exc} (errno {exc.errno})"
    try:
        rec.close()
    except RecordingError as exc:
        if where == "none":
            where, error = "close", f"{exc} (errno {exc.errno})"
        else:
            where += "+close"
    print(json.dumps({"where": where, "error": error}), flush=True)


if __name__ == "__main__":
    mode, target, value = sys.argv[1:4]
    if mode == "record":
        record(target, float(value))
    elif mode == "fill":
        fill(target, int(value))
    else:
        raise SystemExit(f"unknown mode {mode!r}")
