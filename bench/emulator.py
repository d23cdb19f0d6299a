"""The embedded emulated OBC: ``sim-obc --pty`` started as its own process.

The bench talks to it over the pty exactly as to hardware; it never imports ``sim_obc``.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import signal
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

from bench.errors import LinkError, UsageError

STARTUP_TIMEOUT_S = 15.0


class EmbeddedEmulator:
    """Context manager: starts ``sim-obc --pty --link DIR/obc`` and stops it on exit.

    ``port`` is the symlink, which follows the emulator across its own reconnects.
    """

    def __init__(
        self,
        *,
        speed: float = 1.0,
        lockstep: bool = False,
        seed: int | None = None,
        params: Path | None = None,
        extra_args: list[str] | None = None,
    ) -> None:
        # the emulator makes this symlink to its pty and removes it when it exits (also when
        # its parent was killed: the lifeline ends it): no directory of ours is left behind
        name = f"afc-bench-obc-{os.getpid()}-{secrets.token_hex(4)}"
        self.port = str(Path(tempfile.gettempdir()) / name)
        # --stdin-lifeline: the emulator exits when our end of its stdin closes, so it never
        # outlives the bench, even one killed with SIGKILL
        self.args = [
            sys.executable,
            "-m",
            "sim_obc.cli",
            "--pty",
            "--link",
            self.port,
            "--stdin-lifeline",
        ]
        if lockstep:
            self.args.append("--lockstep")
        else:
            self.args += ["--speed", repr(speed)]
        if seed is not None:
            self.args += ["--seed", str(seed)]
        if params is not None:
            self.args += ["--params", str(params)]
        self.args += extra_args or []
        self.process: subprocess.Popen[str] | None = None
        self.device: str | None = None
        self.stderr_tail: list[str] = []

    def start(self) -> EmbeddedEmulator:
        self.process = subprocess.Popen(
            self.args,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,  # a Ctrl-C at the terminal reaches the bench, not the OBC
        )
        first_line: list[str] = []
        reader = threading.Thread(
            target=lambda: first_line.append(self.process.stdout.readline()),  # type: ignore[union-attr]
            daemon=True,
        )
        reader.start()
        reader.join(STARTUP_TIMEOUT_S)
        if not first_line or not first_line[0].strip():
            # its stdout closed (or nothing within the timeout): wait for the process to end
            # before deciding, so that a refusal of its options is read as one
            try:
                code = self.process.wait(STARTUP_TIMEOUT_S if first_line else 0.5)
            except subprocess.TimeoutExpired:
                code = None
            errors = ""
            if code is not None and self.process.stderr is not None:
                errors = self.process.stderr.read().strip()
            self.stop()
            if code == 2:  # sim-obc's usage error: a bad --emulator-params file, say
                raise UsageError(f"the embedded emulator refused its options: {errors}")
            raise LinkError(
                f"the embedded emulator did not start ({' '.join(self.args)}): "
                + (errors or "no output")
            )
        self.device = first_line[0].strip()
        threading.Thread(target=self._drain, daemon=True).start()
        return self

    def _drain(self) -> None:
        # keep both pipes flowing, so the emulator never blocks on a full pipe
        assert self.process is not None
        stderr = self.process.stderr

        def tail() -> None:
            for line in stderr:  # type: ignore[union-attr]
                self.stderr_tail = [*self.stderr_tail[-19:], line.rstrip()]

        threading.Thread(target=tail, daemon=True).start()
        for line in self.process.stdout:  # type: ignore[union-attr]
            if line.startswith("reconnected "):
                self.device = line.split(" ", 1)[1].strip()

    def stop(self) -> None:
        process = self.process
        if process is not None and process.stdin is not None:
            try:
                process.stdin.close()
            except OSError:
                pass
        if process is not None and process.poll() is None:
            process.send_signal(signal.SIGTERM)
            try:
                process.wait(5.0)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait(5.0)
        with contextlib.suppress(OSError):  # the emulator removes it; if it could not
            Path(self.port).unlink(missing_ok=True)

    def __enter__(self) -> EmbeddedEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
