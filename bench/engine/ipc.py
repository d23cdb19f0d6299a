"""What crosses between a client (the UI or the CLI) and the link engine process: pickled
messages over a Unix socket pair (``multiprocessing.connection``), one per call.

Client to engine: ``Request(id, op, args)``. Engine to client: ``Reply(id, value, error)``,
``Event(kind, text)`` (link events for the operator), ``Progress(id, fraction, detail)`` and
``Status`` snapshots (the link's state, at most 20 times a second, and at once on a change).
Errors travel as ``RemoteError`` and are raised again in the client as their own class, so that
``except ObcFaultError`` works across the process boundary.
"""

from __future__ import annotations

import importlib
import threading
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from typing import Any

import protocol as p
from bench.errors import EngineError

# the modules whose exception classes a client may raise again as they are
_ERROR_MODULES = ("bench.", "protocol.", "builtins", "serial")


@dataclass(frozen=True)
class Request:
    id: int
    op: str
    args: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class RemoteError:
    """An exception raised in the engine, to be raised again in the client."""

    module: str
    qualname: str
    message: str
    state: dict[str, Any]

    @classmethod
    def of(cls, error: BaseException) -> RemoteError:
        kind = type(error)
        state = (
            {k: v for k, v in vars(error).items() if _plain(v)}
            if hasattr(error, "__dict__")
            else {}
        )
        return cls(kind.__module__, kind.__qualname__, str(error), state)

    def exception(self) -> BaseException:
        """The exception again, as its own class where that is one of ours (or a built-in)."""
        kind: Any = None
        if self.module.startswith(_ERROR_MODULES):
            try:
                kind = importlib.import_module(self.module)
                for part in self.qualname.split("."):
                    kind = getattr(kind, part)
            except (ImportError, AttributeError):
                kind = None
        if not (isinstance(kind, type) and issubclass(kind, BaseException)):
            return EngineError(f"{self.qualname}: {self.message}")
        error = kind.__new__(kind)
        BaseException.__init__(error, self.message)
        try:
            error.__dict__.update(self.state)
        except AttributeError:  # a built-in without a __dict__
            pass
        return error


def _plain(value: Any) -> bool:
    return isinstance(value, (str, int, float, bool, type(None), tuple, list, dict))


@dataclass(frozen=True)
class Reply:
    id: int
    value: Any = None
    error: RemoteError | None = None


@dataclass(frozen=True)
class Event:
    """A link event for the operator (disconnected, reconnected, restart, fault, ...)."""

    kind: str
    text: str


@dataclass(frozen=True)
class Progress:
    id: int  # the request running
    fraction: float
    detail: str = ""


@dataclass(frozen=True)
class Status:
    """The link as the engine sees it now. ``new_faults``/``new_naks`` are those since the
    previous Status (the client accumulates them); ``health`` and ``config_report`` are sent
    when they change, else None."""

    state: int
    connected: bool
    disconnects: int
    epoch: int
    last_tick: int
    estop_latched: bool
    running: str  # the test running, "" if none
    tx_commands: int  # frames sent other than HEARTBEAT and SETPOINT, since the session opened
    recording_error: str = ""  # why the recording stopped (a full disk, ...), "" while it records
    recording_messages: int = 0  # MCAP messages the recorder has written (batches count once)
    new_faults: tuple[p.Fault, ...] = ()
    new_naks: tuple[p.Nak, ...] = ()
    health: dict[str, Any] | None = None
    config_report: p.ConfigReport | None = None
    ident: p.Ident | None = None


class Channel:
    """One end of the socket pair: ``send`` from any thread, ``recv`` from one."""

    def __init__(self, connection: Connection) -> None:
        self.connection = connection
        self._lock = threading.Lock()

    def send(self, message: object) -> None:
        with self._lock:
            self.connection.send(message)

    def recv(self) -> object:
        return self.connection.recv()

    def close(self) -> None:
        try:
            self.connection.close()
        except OSError:
            pass
