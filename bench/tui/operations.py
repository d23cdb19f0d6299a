"""What the operator's buttons do, without any widget: the test form checked, and one test
run on the session (configure, arm, stream, return to rest, disarm in the link engine; analyse
here) with results.json rewritten after it.

Imports no textual: the app calls these from its workers.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import protocol as p
from bench.campaign import (
    Campaign,
    CampaignAborted,
    TestSpec,
    parse_test,
    results_document,
    run_campaign,
)
from bench.errors import BenchError, FormError, TestStopped
from bench.results import ResultsDocument, TestResult
from bench.runner import BenchSession
from bench.setpoints import MAX_DURATION_S

WAVEFORMS = ("square", "sine", "step")
CONTROLLERS = ("pid", "mpid")
STEP_DELAY_S = 0.2  # as `bench step`: hold the initial level this long before the step
STOPPED = "stopped by the operator"
_FORM_FIELDS = {
    "amplitude_deg": "amplitude",
    "freq_hz": "freq",
    "cycles": "cycles",
    "hold_s": "hold",
}


@dataclass(frozen=True)
class TestRequest:
    """One test as the operator entered it (validated)."""

    kind: str
    controller: str
    amplitude_deg: float
    freq_hz: float | None = None  # square, sine
    cycles: int | None = None  # square, sine
    hold_s: float | None = None  # step

    @property
    def duration_s(self) -> float:
        if self.kind == "step":
            assert self.hold_s is not None
            return STEP_DELAY_S + self.hold_s
        assert self.freq_hz is not None and self.cycles is not None
        return self.cycles / self.freq_hz

    def describe(self) -> str:
        if self.kind == "step":
            return f"step {self.amplitude_deg:+g} deg, hold {self.hold_s:g} s, {self.controller}"
        return (
            f"{self.kind} {self.amplitude_deg:g} deg, {self.freq_hz:g} Hz x {self.cycles}, "
            f"{self.controller}"
        )

    def raw_test(self, name: str) -> dict[str, Any]:
        """The test as ``bench.campaign.parse_test`` takes it (as `bench square|sine|step`)."""
        raw: dict[str, Any] = {
            "name": name,
            "kind": self.kind,
            "controller": self.controller,
            "amplitude_deg": self.amplitude_deg,
            "offset_deg": 0.0,
        }
        if self.kind == "step":
            raw.update(hold_s=self.hold_s, delay_s=STEP_DELAY_S)
        else:
            raw.update(freq_hz=self.freq_hz, cycles=self.cycles)
        return raw


def _number(values: Mapping[str, str], name: str, label: str, unit: str) -> float:
    text = values.get(name, "").strip()
    if not text:
        raise FormError(name, f"{label}: enter a number ({unit})")
    try:
        value = float(text)
    except ValueError:
        raise FormError(name, f"{label}: {text!r} is not a number ({unit})") from None
    if not math.isfinite(value):
        raise FormError(name, f"{label}: must be finite, got {text!r}")
    return value


def field_problem(name: str, text: str) -> str | None:
    """What is wrong with one field's text as typed (None: it is what the field takes); the
    limits that depend on the other fields are checked by :func:`parse_request`."""
    label, unit = {
        "amplitude": ("amplitude", "deg"),
        "freq": ("frequency", "Hz"),
        "cycles": ("cycles", ""),
        "hold": ("hold", "s"),
    }[name]
    try:
        if name == "cycles":
            text = text.strip()
            try:
                cycles = int(text)
            except ValueError:
                raise FormError(name, f"cycles: {text!r} is not a whole number") from None
            if cycles < 1:
                raise FormError(name, f"cycles: must be >= 1, got {cycles}")
            return None
        value = _number({name: text}, name, label, unit)
        if name in ("freq", "hold") and not value > 0:
            raise FormError(name, f"{label}: must be > 0 {unit}, got {value:g}")
    except FormError as error:
        return str(error)
    return None


def parse_request(values: Mapping[str, str], fin_limit_deg: float = p.FIN_LIMIT_DEG) -> TestRequest:
    """Check the form's text fields; FormError names the first bad field and why."""
    kind = values.get("waveform", "")
    if kind not in WAVEFORMS:
        raise FormError("waveform", f"waveform: pick one of {', '.join(WAVEFORMS)}")
    controller = values.get("controller", "")
    if controller not in CONTROLLERS:
        raise FormError("controller", f"controller: pick one of {', '.join(CONTROLLERS)}")
    amplitude = _number(values, "amplitude", "amplitude", "deg")
    if abs(amplitude) > fin_limit_deg + 1e-9:
        raise FormError(
            "amplitude",
            f"amplitude {amplitude:g} deg is beyond the fin limit +-{fin_limit_deg:g} deg",
        )
    if kind == "step":
        hold = _number(values, "hold", "hold", "s")
        if not hold > 0:
            raise FormError("hold", f"hold: must be > 0 s, got {hold:g}")
        request = TestRequest(kind, controller, amplitude, hold_s=hold)
    else:
        if amplitude < 0:
            raise FormError(
                "amplitude", f"amplitude: the {kind} swings +-amplitude, give it >= 0 deg"
            )
        freq = _number(values, "freq", "frequency", "Hz")
        if not freq > 0:
            raise FormError("freq", f"frequency: must be > 0 Hz, got {freq:g}")
        cycles_text = values.get("cycles", "").strip()
        try:
            cycles = int(cycles_text)
        except ValueError:
            raise FormError("cycles", f"cycles: {cycles_text!r} is not a whole number") from None
        if cycles < 1:
            raise FormError("cycles", f"cycles: must be >= 1, got {cycles}")
        request = TestRequest(kind, controller, amplitude, freq_hz=freq, cycles=cycles)
    if request.duration_s > MAX_DURATION_S:
        raise FormError(
            "cycles" if kind != "step" else "hold",
            f"the test would last {request.duration_s:.0f} s (more than {MAX_DURATION_S:.0f} s)",
        )
    try:
        parse_test(request.raw_test(kind))  # the core's own checks (sample rate, ...)
    except ValueError as error:  # "KEY: message"; KEY is "kind" for a stream-rate problem
        key, _, message = str(error).partition(": ")
        default = "hold" if kind == "step" else "freq"
        raise FormError(_FORM_FIELDS.get(key, default), message or str(error)) from None
    return request


@dataclass
class TestOutcome:
    """How a test ended: ``status`` is finished, stopped or failed."""

    status: str
    name: str
    text: str
    entry: TestResult | None = None  # the results.json entry
    results_path: Path | None = None


@dataclass
class TestBook:
    """The tests of one UI session and their results.json (rewritten after each test)."""

    out_dir: Path
    specs: list[TestSpec] = field(default_factory=list)
    entries: list[TestResult] = field(default_factory=list)
    counter: int = 0

    @property
    def results_path(self) -> Path:
        return self.out_dir / "results.json"

    def next_name(self, request: TestRequest) -> str:
        self.counter += 1
        return f"{request.kind}-{self.counter}"

    def campaign(self) -> Campaign:
        return Campaign(
            "terminal UI",
            "tests run from the terminal UI",
            Path("<terminal UI>"),
            tuple(self.specs),
        )

    def write(self, session: BenchSession) -> ResultsDocument:
        """Write results.json for every test so far (atomically); returns the document."""
        document = results_document(session, self.campaign(), self.entries)
        document.write(self.results_path)
        return document


def run_request(
    session: BenchSession,
    book: TestBook,
    request: TestRequest,
    stop: threading.Event,
    progress: Callable[[float], None] | None = None,
) -> TestOutcome:
    """Run one test (blocking: call it from a worker thread) and rewrite results.json.

    ``stop`` set (by Stop, E-STOP or quit) makes the progress callback stop the test (the fin
    returns to rest in the engine). A test that faulted, was refused or stopped is recorded as
    failed with its error, as ``bench run`` records it.
    """
    name = book.next_name(request)
    spec = parse_test(request.raw_test(name))
    campaign = Campaign(name, "terminal UI test", Path("<terminal UI>"), (spec,))

    def on_progress(_label: str, fraction: float, _detail: str) -> None:
        if stop.is_set():
            raise TestStopped(STOPPED)
        if progress is not None:
            progress(fraction)

    status = "finished"
    try:
        entries = run_campaign(session, campaign, progress=on_progress)
    except CampaignAborted as error:  # the link failed
        entries, status = error.entries, "failed"
    except (BenchError, ValueError, OSError) as error:  # TestStopped, or stopped mid-command
        status = "stopped" if stop.is_set() else "failed"
        entries = [
            TestResult(
                name=name,
                kind=spec.kind,
                repetition=1,
                settings=spec.settings,
                passed=False,
                controller=request.controller,
                error=str(error) or STOPPED,
            )
        ]
    if stop.is_set() and any(entry.error is not None for entry in entries):
        # the operator's Stop or E-STOP: whichever error reached the runner first, say so
        status = "stopped"
        entries = [
            entry
            if entry.error is None or entry.error.startswith(STOPPED)
            else replace(entry, error=f"{STOPPED} ({entry.error})")
            for entry in entries
        ]
    book.specs.append(spec)
    book.entries.extend(entries)
    try:
        document = book.write(session)
    except OSError as error:
        return TestOutcome("failed", name, f"results.json was not written: {error}")
    entry = document.tests[-1]
    if entry.error is not None:
        return TestOutcome(
            "failed" if status == "finished" else status,
            name,
            entry.error,
            entry,
            book.results_path,
        )
    verdict = "pass" if entry.passed else "FAIL"
    return TestOutcome(status, name, verdict, entry, book.results_path)
