"""Shared fixtures: a real ``sim-obc`` on a pseudo-terminal, a minimal client on protocol/, and
the in-process fake OBC of ``tests/fakes``."""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import serial

import protocol as p

# the test doubles (``from fakes.fake_port import FakeObc``); appended, so that they shadow
# nothing (``import bench`` is the package, not tests/bench)
TESTS = str(Path(__file__).resolve().parent)
if TESTS not in sys.path:
    sys.path.append(TESTS)


class SimObc:
    """A running ``sim-obc --pty`` process."""

    def __init__(self, args: list[str], link: Path | None = None) -> None:
        serving = [] if "--tcp" in args or "--can-slcan-pty" in args else ["--pty"]
        cmd = [sys.executable, "-m", "sim_obc.cli", *serving, *args]
        if link is not None:
            cmd += ["--link", str(link)]
        self.process = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        line = self.process.stdout.readline().strip()  # type: ignore[union-attr]
        if not (line.startswith("/dev/") or "://" in line):
            self.process.kill()
            raise RuntimeError(f"sim-obc did not start: {line!r} {self.process.stderr.read()}")
        self.device = line
        self.port = str(link) if link is not None else line

    def stop(self) -> int:
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(10)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(5)
        return self.process.returncode


@pytest.fixture
def sim_obc() -> Iterator[Callable[..., SimObc]]:
    started: list[SimObc] = []

    def start(*args: str, link: Path | None = None) -> SimObc:
        obc = SimObc(list(args), link)
        started.append(obc)
        return obc

    yield start
    for obc in started:
        obc.stop()


class ObcClient:
    """A bare test client: frames out, messages in, nothing else."""

    def __init__(self, port: str) -> None:
        self.serial = serial.Serial(port, 921_600, timeout=0.005, exclusive=True)
        self.serial.reset_input_buffer()
        self.encoder = p.FrameEncoder()
        self.decoder = p.StreamDecoder()
        self.received: list[object] = []
        self.last_tick = -1
        self.last_tick_read_at = 0.0  # time.monotonic() when the last telemetry was read
        self._backlog: list[object] = []  # received but not yet offered to wait_for

    def send(self, msg: object) -> int:
        self.serial.write(self.encoder.encode(msg))
        return self.encoder.last_seq

    def poll(self, duration_s: float = 0.0) -> list[object]:
        deadline = time.monotonic() + duration_s
        new: list[object] = []
        while True:
            data = self.serial.read(4096)
            if data:
                msgs = self.decoder.feed(data)
                new += msgs
                for m in msgs:
                    if isinstance(m, (p.Telemetry, p.TelemetryFull)):
                        self.last_tick = m.tick
                        self.last_tick_read_at = time.monotonic()
            if time.monotonic() >= deadline:
                break
        self.received += new
        return new

    def wait_for(
        self, predicate: Callable[[object], bool], timeout_s: float = 2.0, heartbeat: bool = True
    ) -> object:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            batch, self._backlog = self._backlog + self.poll(0.01), []
            for index, msg in enumerate(batch):
                if predicate(msg):
                    self._backlog = batch[index + 1 :]
                    return msg
            if heartbeat:
                self.send(p.Heartbeat())
        raise AssertionError(f"no matching message within {timeout_s} s")

    def hello(self) -> p.Ident:
        self.send(p.Hello())
        return self.wait_for(lambda m: isinstance(m, p.Ident))  # type: ignore[return-value]

    def command(self, msg: object) -> object:
        seq = self.send(msg)
        return self.wait_for(lambda m: isinstance(m, (p.Ack, p.Nak)) and m.cmd_seq == seq)

    def close(self) -> None:
        self.serial.close()


@pytest.fixture
def obc_client() -> Iterator[Callable[[str], ObcClient]]:
    clients: list[ObcClient] = []

    def connect(port: str) -> ObcClient:
        client = ObcClient(port)
        clients.append(client)
        return client

    yield connect
    for client in clients:
        client.close()
