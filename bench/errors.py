"""One exception tree for the bench. Each error also inherits the matching built-in, so callers
may catch either (as python-can's ``CanTimeoutError(CanError, TimeoutError)``)."""

from __future__ import annotations

import os
from pathlib import Path


class BenchError(Exception):
    """Base of every error the bench raises on purpose."""


class UsageError(BenchError, ValueError):
    """Bad arguments or input files (CLI exit code 2)."""


class LinkError(BenchError, ConnectionError):
    """The OBC link failed: port, handshake, timeouts (CLI exit code 3)."""


class LinkTimeoutError(LinkError, TimeoutError):
    """The OBC did not answer in time."""


class PortBusyError(LinkError):
    """Another program (or bench) holds the port."""


class ProtocolVersionError(LinkError):
    """The OBC speaks an incompatible protocol major version."""


class CommandRefusedError(BenchError):
    """The OBC answered a command with NAK."""

    def __init__(self, message: str, code: int, detail: int) -> None:
        super().__init__(message)
        self.code = code
        self.detail = detail


class TestLimitError(BenchError):
    """A test ran but failed its pass/fail limits (CLI exit code 1)."""


class ObcFaultError(BenchError):
    """The OBC faulted, was e-stopped or disarmed while a test ran (CLI exit code 1)."""


class EStopError(ObcFaultError):
    """The operator pressed E-STOP during the test: the fin is held where it stands."""


class ObcRestartedError(ObcFaultError):
    """The OBC restarted during the test (its tick counter began again, a new IDENT)."""


class TestStopped(BenchError):
    """The operator stopped the test (Stop, quit, or the client went away); the fin was
    brought back to rest before DISARM."""


class RecordingError(BenchError, OSError):
    """A session file cannot be written (disk full, permission, I/O error, writer stalled). A
    BenchError and an OSError (``errno`` set when the cause had one)."""

    @classmethod
    def wrap(cls, message: str, cause: BaseException | None = None) -> RecordingError:
        """A RecordingError carrying the errno of ``cause`` when it has one."""
        errno = getattr(cause, "errno", None)
        return cls(errno, message) if errno is not None else cls(message)


class SessionFileError(UsageError):
    """A file that is not a readable session: not MCAP, empty, unreadable, cut inside the header,
    or lacking what was asked for (no telemetry, no scaling). ``path`` and ``problem`` say which
    file and what is wrong. A UsageError (so a ValueError): the CLI exits with code 2."""

    def __init__(self, path: str | os.PathLike[str], problem: str) -> None:
        super().__init__(f"{os.fspath(path)}: {problem}")
        self.path = Path(path)
        self.problem = problem
