"""Messages the workers and widgets post to the app (dataclasses, as Textual allows)."""

from __future__ import annotations

from dataclasses import dataclass

from textual.message import Message

from bench.runner import BenchSession
from bench.tui.operations import TestOutcome, TestRequest


@dataclass
class SessionOpened(Message):
    """The session (emulator, link, recorder) is open."""

    session: BenchSession


@dataclass
class SessionFailed(Message):
    """The session could not be opened; ``return_code`` as the CLI's exit codes."""

    error: str
    return_code: int


@dataclass
class SessionClosed(Message):
    """The session is closed (recording complete): the app may exit."""

    error: str = ""


@dataclass
class EStopDone(Message):
    """The OBC acknowledged E-STOP (``latency_ms`` from the key), or ``error`` says why not."""

    latency_ms: float = 0.0
    error: str = ""


@dataclass
class CommandDone(Message):
    """A command sent from a worker (Stop, Reset, ...) was answered (or ``failed``)."""

    name: str
    text: str
    failed: bool = False


@dataclass
class LinkEvent(Message):
    """An event from the link's reader thread (disconnected, reconnected, recording)."""

    kind: str
    text: str


@dataclass
class StartRequested(Message):
    """The form asks for a test with these (unchecked) field values."""

    values: dict[str, str]


@dataclass
class RunStarted(Message):
    request: TestRequest


@dataclass
class RunProgress(Message):
    """Fraction of the waveform streamed; a newer one replaces a pending one."""

    fraction: float

    def can_replace(self, message: Message) -> bool:
        return isinstance(message, RunProgress)


@dataclass
class RunDone(Message):
    outcome: TestOutcome
