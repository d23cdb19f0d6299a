"""One exception tree for the bench. Each error also inherits the matching built-in, so callers
may catch either (as python-can's ``CanTimeoutError(CanError, TimeoutError)``), and carries the
CLI's exit code for it (``exit_code``) and the word the CLI puts before its message
(``label``): the CLI maps every error in one place."""

from __future__ import annotations

import os
from enum import IntEnum
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from bench.results import TestResult


class ExitCode(IntEnum):
    """The CLI's exit codes (a CI job tells the outcomes apart by them)."""

    OK = 0
    TEST_FAILED = 1  # a limit failed, or the OBC faulted during a test
    USAGE = 2  # bad arguments or input files
    LINK = 3  # the OBC link failed
    INTERRUPTED = 130  # Ctrl-C or SIGTERM: the fin was brought to rest and disarmed


class BenchError(Exception):
    """Base of every error the bench raises on purpose."""

    exit_code: ExitCode = ExitCode.USAGE
    label = "error"


class UsageError(BenchError, ValueError):
    """Bad arguments or input files (CLI exit code 2)."""


class LinkError(BenchError, ConnectionError):
    """The OBC link failed: port, handshake, timeouts (CLI exit code 3)."""

    exit_code = ExitCode.LINK
    label = "link error"


class LinkTimeoutError(LinkError, TimeoutError):
    """The OBC did not answer in time."""


class LinkOutageError(LinkError):
    """The link was lost during a real-time test and came back with the OBC still armed: it
    ran on without the setpoints it missed (never replayed), so the test is stopped and the fin
    brought back to rest."""


class PortBusyError(LinkError):
    """Another program (or bench) holds the port."""


class ProtocolVersionError(LinkError):
    """The OBC speaks an incompatible protocol major version."""


class CommandRefusedError(BenchError):
    """The OBC answered a command with NAK: the input was wrong (a bad configuration, a value
    out of range, something unsupported: exit code 2), or the OBC could not (exit code 1)."""

    # protocol.NakCode BAD_CONFIG, OUT_OF_RANGE, UNSUPPORTED: the input was wrong
    INPUT_NAK_CODES = frozenset({3, 4, 5})

    def __init__(self, message: str, code: int, detail: int) -> None:
        super().__init__(message)
        self.code = code
        self.detail = detail

    @property
    def exit_code(self) -> ExitCode:  # type: ignore[override]
        return ExitCode.USAGE if self.code in self.INPUT_NAK_CODES else ExitCode.TEST_FAILED

    @property
    def label(self) -> str:  # type: ignore[override]
        return "error" if self.code in self.INPUT_NAK_CODES else "test failed"


class ObcFaultError(BenchError):
    """The OBC faulted, was e-stopped or disarmed while a test ran (CLI exit code 1)."""

    exit_code = ExitCode.TEST_FAILED
    label = "test failed"


class EStopError(ObcFaultError):
    """The operator pressed E-STOP during the test: the motor current is cut, the fin is
    free (the load drives it back until friction stops it)."""


class ObcRestartedError(ObcFaultError):
    """The OBC restarted during the test (its tick counter began again, a new IDENT)."""


class TestStopped(BenchError):
    """The operator stopped the test (Stop, quit, or the client went away); the fin was
    brought back to rest before DISARM."""

    __test__ = False  # not a pytest test class
    exit_code = ExitCode.INTERRUPTED
    label = "stopped"


class EngineError(LinkError):
    """An error in the link engine process of a class the client does not know."""


# ---------------------------------------------------------------------------- input


class SetpointLimitError(UsageError):
    """A waveform exceeds a limit; raised by ``bench.setpoints.check_limits`` before
    streaming.

    ``limit`` is ``"fin"`` (angle), ``"rate"`` (deg/s) or ``"sample_rate"`` (the waveform
    cannot be represented by the setpoint stream); ``value``, ``limit_value`` and ``excess``
    are in the limit's unit.
    """

    def __init__(
        self, message: str, *, limit: str, value: float, limit_value: float, excess: float
    ) -> None:
        super().__init__(message)
        self.limit = limit
        self.value = value
        self.limit_value = limit_value
        self.excess = excess


class ProfileFormatError(UsageError):
    """A custom profile CSV file is malformed or unreadable; the message starts with
    ``path:line:`` (``path:`` when no line applies)."""

    def __init__(self, path: str, line: int | None, message: str) -> None:
        where = f"{path}:{line}" if line is not None else path
        super().__init__(f"{where}: {message}")
        self.path = path
        self.line = line


class InvalidSetting(UsageError):
    """A bad value for a named setting; ``key`` and ``problem`` say which and why."""

    def __init__(self, key: str, problem: str) -> None:
        super().__init__(f"{key}: {problem}")
        self.key = key
        self.problem = problem


class CampaignError(UsageError):
    """A campaign file that cannot be run: names the file, the line and the key."""


class FormError(UsageError):
    """An invalid entry in the terminal UI's test form: ``field`` names the input."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(message)
        self.field = field


class ResultsFormatError(UsageError):
    """A results document that this bench cannot read: names the file, the path of the value
    at fault and what was expected."""


class CampaignAborted(LinkError):
    """The link failed during a campaign; ``entries`` holds the results up to the failure."""

    def __init__(self, message: str, entries: list[TestResult] | None = None) -> None:
        super().__init__(message)
        self.entries: list[Any] = list(entries or [])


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
