"""Messages the workers and widgets post to the app (dataclasses, as Textual allows).

High-rate ones (progress) replace a pending one of their kind (``can_replace``), so that a
slow redraw never builds a queue.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from textual.message import Message

from bench.runner import BenchSession, SessionOptions
from bench.tui.operations import CampaignOutcome, TestOutcome


@dataclass
class ConnectRequested(Message):
    """The connect screen asks for a session with these options."""

    options: SessionOptions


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
    """A form asks to start its work (``what``: test, sweep, campaign) with these (unchecked)
    field values."""

    what: str
    values: dict[str, str] = field(default_factory=dict)


@dataclass
class RunStarted(Message):
    request: Any  # TestRequest, SweepRequest or Campaign


@dataclass
class RunProgress(Message):
    """Fraction of the current test streamed; a newer one replaces a pending one."""

    fraction: float
    label: str = ""
    detail: str = ""

    def can_replace(self, message: Message) -> bool:
        return isinstance(message, RunProgress)


@dataclass
class RunDone(Message):
    outcome: TestOutcome


@dataclass
class SweepPoint(Message):
    """One frequency of a sweep analysed (``responses`` by signal, ``analyse_sine``'s)."""

    controller: str
    freq_hz: float
    responses: dict[str, Any]


@dataclass
class CampaignEntries(Message):
    """A campaign's entries so far (after each of its tests)."""

    entries: list[Any]


@dataclass
class CampaignDone(Message):
    outcome: CampaignOutcome


@dataclass
class LoadCampaignRequested(Message):
    path: str


@dataclass
class CampaignLoaded(Message):
    """A campaign file read (``campaign``), or why not (``error``)."""

    path: str
    campaign: Any = None
    error: str = ""


@dataclass
class ApplyRequested(Message):
    """The controller form asks for this configuration (unchecked field values)."""

    values: dict[str, str]


@dataclass
class ConfigApplied(Message):
    """CONFIG answered: the OBC's report (ACK), or the NAK's text and the field at fault."""

    report: Any = None
    error: str = ""
    field: str = ""
    elapsed_ms: float = 0.0


@dataclass
class ResultsTables(Message):
    """The session's results tables, built in a worker (``summary.results_tables``)."""

    tables: tuple[Any, ...]


@dataclass
class NoteAdded(Message):
    """The operator's note, to record in the session."""

    text: str


@dataclass
class NoteRecorded(Message):
    """The note is in the session recording (or ``error`` says why not)."""

    text: str
    error: str = ""


@dataclass
class ReplayLoaded(Message):
    """A recorded session read for replay (``data``: ``replay.ReplayData``), or why not."""

    path: str
    data: Any = None
    error: str = ""


@dataclass
class ReplayAnalysed(Message):
    """The analysis of a replayed span: text lines to show, or why it could not be done."""

    lines: list[str]
    entry: Any = None  # the TestResult of the span
    error: str = ""
