"""One exception tree for the bench. Each error also inherits the matching built-in, so callers
may catch either (as python-can's ``CanTimeoutError(CanError, TimeoutError)``)."""

from __future__ import annotations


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
