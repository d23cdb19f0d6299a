"""Every advertised transport end to end: the OBC served on TCP, raw (``socket://``) and over
RFC 2217 (``rfc2217://``), as the pty tests do it: the handshake, a real-time square-wave run
with no late setpoint, an e-stop, and a reconnect after the connection drops."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from estop_run import estop_during_a_sine_is_acknowledged_and_latched

from bench.runner import BenchSession, SessionOptions
from bench.sessionfile.reader import read_session

pytestmark = pytest.mark.e2e

TRANSPORTS = {"socket": [], "rfc2217": ["--rfc2217"]}
BENCH = [sys.executable, "-m", "bench.cli"]


@pytest.fixture(params=sorted(TRANSPORTS))
def served(request, sim_obc):
    """A sim-obc on a TCP port of its choosing; the OBC object with its URL as ``port``."""

    def start(*args: str):
        return sim_obc("--tcp", "127.0.0.1:0", *TRANSPORTS[request.param], *args)

    start.scheme = request.param
    return start


def test_a_real_time_square_wave_over_tcp_has_no_late_setpoint(served, tmp_path):
    obc = served()
    assert obc.port.startswith(f"{served.scheme}://")
    out = tmp_path / "square"
    done = subprocess.run(
        [*BENCH, "square", "--amplitude-deg", "10", "--freq-hz", "1", "--cycles", "2",
         "--port", obc.port, "--out", str(out)],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout + done.stderr
    (test,) = json.loads((out / "results.json").read_text())["tests"]
    run = test["run"]
    assert run["late_setpoints"] == 0 and run["telemetry_frames_missing"] == 0
    assert run["reference_echo_mismatches"] == 0 and test["passed"] is True
    session = read_session(out / "session.mcap")
    assert session.metadata["session"]["port"] == obc.port


def test_an_estop_over_tcp_is_acknowledged_and_latched(served, tmp_path):
    obc = served()
    with BenchSession(SessionOptions(port=obc.port, out_dir=tmp_path)) as session:
        link = session.link
        assert link.ident.firmware_name == "SIM-OBC"
        estop_during_a_sine_is_acknowledged_and_latched(session)


def test_the_link_reconnects_when_the_tcp_connection_drops(served, tmp_path):
    obc = served("--disconnect-after", "5")  # after the bench has opened, under load too
    out = tmp_path / "rec"
    done = subprocess.run(
        [*BENCH, "record", "--duration-s", "8", "--port", obc.port, "--out", str(out)],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout + done.stderr
    assert "lost" in done.stderr and "back" in done.stderr
    session = read_session(out / "session.mcap")
    kinds = [event.kind for event in session.events()]
    assert "link_lost" in kinds and "link_back" in kinds
    assert session.gaps() and not session.truncated
