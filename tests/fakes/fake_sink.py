"""A sink for the link (``bench.link.Sink``) that keeps every call, and can be told to fail."""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any, NamedTuple

WAIT_S = 2.0


class Call(NamedTuple):
    method: str  # write_telemetry, write_event, mark_gap, ...
    args: tuple[Any, ...]
    kwargs: dict[str, Any]


class RecordingSink:
    """Keeps ``(method, args, kwargs)`` of every sink call, from any thread. Any ``write_*``
    method and ``mark_gap`` are accepted, whatever their signature: the link calls its sink by
    attribute, and this double need not follow every change of the Sink protocol.

    ``fail_on``: the name of a method that raises ``error`` (once it raised, the link must call
    the sink no more); ``fail_if``: raise only on the calls of it that this says yes to."""

    def __init__(
        self,
        fail_on: str | None = None,
        error: Exception | None = None,
        fail_if: Callable[[Call], bool] | None = None,
    ) -> None:
        self.calls: list[Call] = []
        self.fail_on = fail_on
        self.fail_if = fail_if
        self.error = error or OSError(28, "No space left on device")
        self._cond = threading.Condition()

    def __getattr__(self, name: str) -> Callable[..., None]:
        if not (name.startswith("write_") or name == "mark_gap"):
            raise AttributeError(name)

        def method(*args: Any, **kwargs: Any) -> None:
            call = Call(name, args, kwargs)
            with self._cond:
                self.calls.append(call)
                self._cond.notify_all()
            if name == self.fail_on and (self.fail_if is None or self.fail_if(call)):
                raise self.error

        return method

    def of(self, method: str) -> list[Call]:
        with self._cond:
            return [call for call in self.calls if call.method == method]

    def events(self, kind: str) -> list[Call]:
        """The ``write_event`` calls of one kind (``link_lost``, ``obc_restart``, ...)."""
        return [call for call in self.of("write_event") if call.args[0] == kind]

    def wait_for(
        self, predicate: Callable[[Call], bool], timeout_s: float = WAIT_S, *, after: int = 0
    ) -> Call:
        with self._cond:
            found: list[Call] = []

            def seen() -> bool:
                found[:] = [call for call in self.calls[after:] if predicate(call)]
                return bool(found)

            if not self._cond.wait_for(seen, timeout_s):
                raise AssertionError(f"no such sink call within {timeout_s} s")
            return found[0]


def carries_telemetry(call: Call) -> bool:
    """Whether a ``write_rx`` call hands over a TELEMETRY or TELEMETRY_FULL frame."""
    import protocol as p

    frames = call.kwargs.get("frames", ())
    return any(isinstance(frame[2], (p.Telemetry, p.TelemetryFull)) for frame in frames)
