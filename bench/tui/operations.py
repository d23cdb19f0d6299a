"""What the operator's forms do, without any widget: each form's text checked (as typed, and
whole before anything is sent), and the work run on the session (a test, a sweep, a campaign,
a configuration) with results.json rewritten after each test.

Imports no textual: the app calls these from its thread workers.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import protocol as p
from bench.campaign import (
    PROFILES,
    Campaign,
    CampaignAborted,
    TestSpec,
    apply_gains,
    campaign_duration_s,
    parse_test,
    results_document,
    run_campaign,
    validate_gains,
)
from bench.errors import BenchError, CommandRefusedError, FormError, InvalidSetting, TestStopped
from bench.experiments import SWEEP_METHODS, parse_freqs
from bench.results import ResultsDocument, TestResult
from bench.runner import BenchSession
from bench.setpoints import MAX_DURATION_S
from bench.streaming import StopRequest

WAVEFORMS = ("square", "sine", "step", "chirp", "csv")
CONTROLLERS = ("pid", "mpid")
SWEEP_CONTROLLERS = ("pid", "mpid", "both")
PROFILE_NAMES = tuple(PROFILES)  # standard (500 Hz), full-rate (2 kHz)
FEEDBACKS = ("encoder", "pot")
STEP_DELAY_S = 0.2  # as `bench step`: hold the initial level this long before the step
STOPPED = "stopped by the operator"

#: the text fields of each waveform, in form order
WAVEFORM_FIELDS: dict[str, tuple[str, ...]] = {
    "square": ("amplitude", "freq", "cycles"),
    "sine": ("amplitude", "freq", "cycles"),
    "step": ("amplitude", "hold"),
    "chirp": ("amplitude", "f0", "f1", "duration"),
    "csv": ("path",),
}
#: field -> (label, unit) as the messages name them
FIELD_LABELS: dict[str, tuple[str, str]] = {
    "amplitude": ("amplitude", "deg"),
    "freq": ("frequency", "Hz"),
    "cycles": ("cycles", ""),
    "hold": ("hold", "s"),
    "f0": ("start frequency", "Hz"),
    "f1": ("end frequency", "Hz"),
    "duration": ("duration", "s"),
    "path": ("CSV file", ""),
    "sweep-freqs": ("frequencies", "Hz"),
    "sweep-amplitude": ("amplitude", "deg"),
    "sweep-cycles": ("cycles", ""),
    "sweep-settle": ("settle cycles", ""),
    "kp": ("Kp", "V/deg"),
    "ki": ("Ki", "V/(deg s)"),
    "kd": ("Kd", "V s/deg"),
    "output-limit": ("output limit", "V"),
}
POSITIVE_FIELDS = {"freq", "hold", "f0", "f1", "duration"}
WHOLE_FIELDS = {"cycles": 1, "sweep-cycles": 1, "sweep-settle": 0}
GAIN_FIELDS = {"kp": "kp", "ki": "ki", "kd": "kd", "output-limit": "output_limit_v"}
# the campaign key (parse_test's message) -> the form field it comes from
_FORM_KEYS = {
    "amplitude_deg": "amplitude",
    "freq_hz": "freq",
    "cycles": "cycles",
    "hold_s": "hold",
    "f0_hz": "f0",
    "f1_hz": "f1",
    "duration_s": "duration",
    "path": "path",
}
_SWEEP_KEYS = {
    "freqs": "sweep-freqs",
    "amplitude_deg": "sweep-amplitude",
    "cycles": "sweep-cycles",
    "settle_cycles": "sweep-settle",
    "method": "sweep-method",
}
# CONFIG's fields (a NAK BAD_CONFIG's detail is the index) -> the controller form's field
_CONFIG_FIELDS = {
    "kp_v_per_deg": "kp",
    "ki_v_per_deg_s": "ki",
    "kd_v_s_per_deg": "kd",
    "output_limit_v": "output-limit",
    "controller": "ctrl-kind",
    "feedback": "feedback",
}


# ---------------------------------------------------------------------------- field checks


def _shown(text: str, most: int = 40) -> str:
    """A typed value for a message: quoted, and cut if long (a paste of 20 000 characters
    went whole into the log)."""
    return repr(text) if len(text) <= most else repr(text[: most - 3] + "...")


def _number(values: Mapping[str, str], name: str) -> float:
    label, unit = FIELD_LABELS[name]
    text = values.get(name, "").strip()
    units = f" ({unit})" if unit else ""
    if not text:
        raise FormError(name, f"{label}: enter a number{units}")
    try:
        if "_" in text:  # Python's digit grouping ("1_0" is 10): a slip, not a number typed
            raise ValueError
        value = float(text)
    except ValueError:
        raise FormError(name, f"{label}: {_shown(text)} is not a number{units}") from None
    if not math.isfinite(value):
        raise FormError(name, f"{label}: must be finite, got {_shown(text)}")
    if name in POSITIVE_FIELDS and not value > 0:
        raise FormError(name, f"{label}: must be > 0 {unit}, got {value:g}")
    return value


def _whole(values: Mapping[str, str], name: str) -> int:
    label, _unit = FIELD_LABELS[name]
    text = values.get(name, "").strip()
    if not text:
        raise FormError(name, f"{label}: enter a whole number")
    try:
        number = int(text)
    except ValueError:
        raise FormError(name, f"{label}: {_shown(text)} is not a whole number") from None
    minimum = WHOLE_FIELDS[name]
    if number < minimum:
        raise FormError(name, f"{label}: must be >= {minimum}, got {number}")
    return number


def field_problem(name: str, text: str) -> str | None:
    """What is wrong with one field's text as typed (None: it is what the field takes); the
    limits that depend on the other fields are checked when the whole form is."""
    try:
        if name in WHOLE_FIELDS:
            _whole({name: text}, name)
        elif name == "path":
            if not text.strip():
                raise FormError(name, "CSV file: give the path of a file with t_s and ref_deg")
        elif name == "sweep-freqs":
            try:
                parse_freqs(text.strip())
            except ValueError as error:
                raise FormError(name, f"frequencies: {error}") from None
        elif name in FIELD_LABELS:
            value = _number({name: text}, name)
            if name in GAIN_FIELDS:
                _gains_check({GAIN_FIELDS[name]: value}, name)
    except FormError as error:
        return str(error)
    return None


def _choice(values: Mapping[str, str], name: str, choices: tuple[str, ...]) -> str:
    value = values.get(name, "")
    if value not in choices:
        raise FormError(name, f"{name}: pick one of {', '.join(choices)}")
    return value


# ---------------------------------------------------------------------------- tests


@dataclass(frozen=True)
class TestRequest:
    """One test as the operator entered it (validated)."""

    __test__ = False  # not a pytest test class

    kind: str  # one of WAVEFORMS
    controller: str
    amplitude_deg: float = 0.0
    freq_hz: float | None = None  # square, sine
    cycles: int | None = None  # square, sine
    hold_s: float | None = None  # step
    f0_hz: float | None = None  # chirp
    f1_hz: float | None = None
    chirp_s: float | None = None
    path: str = ""  # csv
    profile: str = "standard"

    @property
    def duration_s(self) -> float:
        if self.kind == "step":
            assert self.hold_s is not None
            return STEP_DELAY_S + self.hold_s
        if self.kind == "chirp":
            assert self.chirp_s is not None
            return self.chirp_s
        if self.kind == "csv":
            return parse_test(self.raw_test("csv")).waveform().duration_s
        assert self.freq_hz is not None and self.cycles is not None
        return self.cycles / self.freq_hz

    def describe(self) -> str:
        rate = "" if self.profile == "standard" else f", {self.profile}"
        if self.kind == "step":
            text = f"step {self.amplitude_deg:+g} deg, hold {self.hold_s:g} s"
        elif self.kind == "chirp":
            text = (
                f"chirp {self.amplitude_deg:g} deg, {self.f0_hz:g} to {self.f1_hz:g} Hz in "
                f"{self.chirp_s:g} s"
            )
        elif self.kind == "csv":
            text = f"csv {Path(self.path).name}"
        else:
            text = f"{self.kind} {self.amplitude_deg:g} deg, {self.freq_hz:g} Hz x {self.cycles}"
        return f"{text}, {self.controller}{rate}"

    def raw_test(self, name: str) -> dict[str, Any]:
        """The test as ``bench.campaign.parse_test`` takes it (as `bench square|sine|step`)."""
        raw: dict[str, Any] = {
            "name": name,
            "kind": "custom" if self.kind == "csv" else self.kind,
            "controller": self.controller,
            "profile": self.profile,
        }
        if self.kind == "csv":
            raw["path"] = self.path
            return raw
        raw.update(amplitude_deg=self.amplitude_deg, offset_deg=0.0)
        if self.kind == "step":
            raw.update(hold_s=self.hold_s, delay_s=STEP_DELAY_S)
        elif self.kind == "chirp":
            raw.update(f0_hz=self.f0_hz, f1_hz=self.f1_hz, duration_s=self.chirp_s)
        else:
            raw.update(freq_hz=self.freq_hz, cycles=self.cycles)
        return raw


def parse_request(values: Mapping[str, str], fin_limit_deg: float = p.FIN_LIMIT_DEG) -> TestRequest:
    """Check the test form's text fields; FormError names the first bad field and why."""
    kind = _choice(values, "waveform", WAVEFORMS)
    controller = _choice(values, "controller", CONTROLLERS)
    profile = values.get("profile", "standard") or "standard"
    if profile not in PROFILE_NAMES:
        raise FormError("profile", f"profile: pick one of {', '.join(PROFILE_NAMES)}")
    amplitude = 0.0
    if kind != "csv":
        amplitude = _number(values, "amplitude")
        if abs(amplitude) > fin_limit_deg + 1e-9:
            typed = values.get("amplitude", "").strip()  # as typed: 10.0000001 is not "10"
            raise FormError(
                "amplitude",
                f"amplitude {typed} deg is beyond the fin limit +-{fin_limit_deg:g} deg",
            )
        if amplitude < 0 and kind != "step":
            raise FormError(
                "amplitude", f"amplitude: the {kind} swings +-amplitude, give it > 0 deg"
            )
    base = TestRequest(kind, controller, amplitude, profile=profile)
    if kind == "step":
        request = replace(base, hold_s=_number(values, "hold"))
    elif kind == "chirp":
        f0, f1 = _number(values, "f0"), _number(values, "f1")
        request = replace(base, f0_hz=f0, f1_hz=f1, chirp_s=_number(values, "duration"))
    elif kind == "csv":
        path = values.get("path", "").strip()
        if not path:
            raise FormError("path", "CSV file: give the path of a file with t_s and ref_deg")
        request = replace(base, path=path)
    else:
        freq = _number(values, "freq")
        request = replace(base, freq_hz=freq, cycles=_whole(values, "cycles"))
    if kind != "csv" and request.duration_s > MAX_DURATION_S:
        raise FormError(
            {"step": "hold", "chirp": "duration"}.get(kind, "cycles"),
            f"the test would last {request.duration_s:.0f} s (more than {MAX_DURATION_S:.0f} s)",
        )
    try:
        spec = parse_test(request.raw_test(kind))  # the core's own checks (limits, rates, ...)
        if kind == "csv":
            wave = spec.waveform()
            if wave.peak_abs_deg() > fin_limit_deg + 1e-9:
                raise FormError(
                    "path",
                    f"the profile reaches {wave.peak_abs_deg():g} deg, beyond the fin limit "
                    f"+-{fin_limit_deg:g} deg",
                )
    except ValueError as error:  # "KEY: message"; KEY is "kind" for a stream-rate problem
        if isinstance(error, FormError):
            raise
        key, _, message = str(error).partition(": ")
        default = WAVEFORM_FIELDS[kind][-1]
        raise FormError(_FORM_KEYS.get(key, default), message or str(error)) from None
    return request


# ---------------------------------------------------------------------------- sweeps


@dataclass(frozen=True)
class SweepRequest:
    """A frequency sweep as the operator entered it (validated: ``spec`` is the test)."""

    freqs_text: str
    freqs_hz: tuple[float, ...]
    amplitude_deg: float
    cycles: int
    settle_cycles: int
    controllers: tuple[str, ...]
    profile: str
    spec: TestSpec
    method: str = "stepped"  # or chirp, multisine: one broadband record per controller

    @property
    def kind(self) -> str:
        return "sweep"

    @property
    def duration_s(self) -> float:
        campaign = Campaign("sweep", "", Path("<terminal UI>"), (self.spec,))
        return campaign_duration_s(campaign)

    def describe(self) -> str:
        rate = "" if self.profile == "standard" else f", {self.profile}"
        how = (
            f"{self.cycles}+{self.settle_cycles} cycles"
            if self.method == "stepped"
            else f"by {self.method}"
        )
        return (
            f"sweep {self.freqs_text} Hz ({len(self.freqs_hz)} points), {self.amplitude_deg:g} "
            f"deg, {how}, {'+'.join(self.controllers)}{rate}"
        )

    def named(self, name: str) -> TestSpec:
        return replace(self.spec, name=name)


def parse_sweep(values: Mapping[str, str], fin_limit_deg: float = p.FIN_LIMIT_DEG) -> SweepRequest:
    """Check the sweep form; FormError names the first bad field."""
    freqs_text = values.get("sweep-freqs", "").strip()
    problem = field_problem("sweep-freqs", freqs_text)
    if problem:
        raise FormError("sweep-freqs", problem)
    amplitude = _number(values, "sweep-amplitude")
    if not 0 < amplitude <= fin_limit_deg + 1e-9:
        raise FormError(
            "sweep-amplitude",
            f"amplitude: must be within (0, {fin_limit_deg:g}] deg (the fin limit), "
            f"got {amplitude:g}",
        )
    cycles = _whole(values, "sweep-cycles")
    settle = _whole(values, "sweep-settle")
    which = _choice(values, "sweep-controllers", SWEEP_CONTROLLERS)
    controllers = CONTROLLERS if which == "both" else (which,)
    profile = values.get("sweep-profile", "standard") or "standard"
    if profile not in PROFILE_NAMES:
        raise FormError("sweep-profile", f"profile: pick one of {', '.join(PROFILE_NAMES)}")
    method = values.get("sweep-method") or "stepped"
    if method not in SWEEP_METHODS:
        raise FormError("sweep-method", f"method: pick one of {', '.join(SWEEP_METHODS)}")
    raw = {
        "name": "sweep",
        "kind": "sweep",
        "freqs": freqs_text,
        "amplitude_deg": amplitude,
        "cycles": cycles,
        "settle_cycles": settle,
        "controllers": list(controllers),
        "profile": profile,
        "method": method,
    }
    try:
        spec = parse_test(raw)
    except ValueError as error:
        key, _, message = str(error).partition(": ")
        raise FormError(_SWEEP_KEYS.get(key, "sweep-freqs"), message or str(error)) from None
    return SweepRequest(
        freqs_text,
        tuple(spec.sweep["freqs_hz"]),
        amplitude,
        cycles,
        settle,
        controllers,
        profile,
        spec,
        method,
    )


# ---------------------------------------------------------------------------- controller


def _gains_check(raw: Mapping[str, Any], form_field: str) -> dict[str, Any]:
    try:
        return validate_gains(raw)
    except InvalidSetting as error:
        label, _unit = FIELD_LABELS.get(form_field, (error.key, ""))
        raise FormError(form_field, f"{label}: {error.problem}") from None


def parse_controller(values: Mapping[str, str], base: p.Config) -> p.Config:
    """The controller form as a CONFIG (``base`` with the form's controller, gains, feedback
    and output limit), checked as ``bench config`` checks it; FormError names the field."""
    kind = _choice(values, "ctrl-kind", CONTROLLERS)
    feedback = _choice(values, "feedback", FEEDBACKS)
    gains: dict[str, Any] = {"feedback": feedback}
    for form_field, key in GAIN_FIELDS.items():
        value = _number(values, form_field)
        gains.update(_gains_check({key: value}, form_field))
    return apply_gains(base, gains, kind)


def nak_field(error: CommandRefusedError) -> str:
    """The controller form's field a NAK of CONFIG is about ("" if none)."""
    if error.code == p.NakCode.BAD_CONFIG and 0 <= error.detail < len(p.Config._fields):
        return _CONFIG_FIELDS.get(p.Config._fields[error.detail], "")
    return ""


def nak_text(error: CommandRefusedError) -> str:
    """The NAK in words, with the CONFIG field at fault when the OBC named one."""
    code = p.enum_name(p.NakCode, error.code).lower()
    if error.code == p.NakCode.BAD_CONFIG and 0 <= error.detail < len(p.Config._fields):
        return f"NAK {code}: the OBC refused {p.Config._fields[error.detail]}"
    return f"NAK {code} (detail {error.detail})"


# ---------------------------------------------------------------------------- running


@dataclass
class TestOutcome:
    """How a test (or a sweep) ended: ``status`` is finished, stopped or failed."""

    __test__ = False  # not a pytest test class

    status: str
    name: str
    text: str
    entry: TestResult | None = None  # the results.json entry
    results_path: Path | None = None


@dataclass
class TestBook:
    """The tests of one UI session and their results.json (rewritten after each test)."""

    __test__ = False  # not a pytest test class

    out_dir: Path
    specs: list[TestSpec] = field(default_factory=list)
    entries: list[TestResult] = field(default_factory=list)
    counter: int = 0

    @property
    def results_path(self) -> Path:
        return self.out_dir / "results.json"

    def next_name(self, kind: str) -> str:
        self.counter += 1
        return f"{kind}-{self.counter}"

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


Progress = Callable[[str, float, str], None]  # (label, fraction, detail)
OnPoint = Callable[[str, float, dict[str, Any]], None]  # (controller, freq_hz, responses)


def _stopper(stop: StopRequest, progress: Progress | None) -> Progress:
    def on_progress(label: str, fraction: float, detail: str) -> None:
        if stop.requested:
            raise TestStopped(stop.reason or STOPPED)
        if progress is not None:
            progress(label, fraction, detail)

    return on_progress


def _stopped_entries(entries: list[TestResult], reason: str) -> list[TestResult]:
    """The Stop (the operator's, E-STOP, or the console closing: ``reason``): whichever error
    reached the runner first, say so."""
    return [
        entry
        if entry.error is None or entry.error.startswith((reason, "stopped"))
        else replace(entry, error=f"{reason}: {entry.error}")
        for entry in entries
    ]


def _run_specs(
    session: BenchSession,
    campaign: Campaign,
    stop: StopRequest,
    progress: Progress | None,
    on_point: OnPoint | None,
    on_entry: Callable[[list[TestResult]], None] | None = None,
) -> tuple[str, list[TestResult]]:
    """Run ``campaign``; (status, entries). A stop, fault or refusal ends the current test with
    its error recorded, as ``bench run`` records it."""
    done: list[TestResult] = []

    def entry_done(entries: list[TestResult]) -> None:
        done[:] = entries
        if on_entry is not None:
            on_entry(list(entries))

    status = "finished"
    try:
        entries = run_campaign(
            session,
            campaign,
            progress=_stopper(stop, progress),
            on_point=on_point,
            on_entry=entry_done,
        )
    except CampaignAborted as error:  # the link failed
        entries, status = error.entries, "failed"
    except (BenchError, ValueError, OSError) as error:  # TestStopped, or stopped mid-command
        status = "stopped" if stop.requested else "failed"
        entries = list(done)
        started = {(e.name, e.controller) for e in entries}
        for spec in campaign.tests:  # the test that was cut short, as failed with the error
            pending = [c for c in spec.controllers if (spec.name, c) not in started]
            if spec.kind == "sweep" and (spec.name, None) not in started:
                pending = [""]
            if pending:
                entries.append(
                    TestResult(
                        name=spec.name,
                        kind=spec.kind,
                        repetition=1,
                        settings=spec.settings,
                        passed=False,
                        controller=pending[0] or None,
                        error=str(error) or STOPPED,
                    )
                )
                break
    if stop.requested and any(entry.error is not None for entry in entries):
        status = "stopped"
        entries = _stopped_entries(entries, stop.reason or STOPPED)
    return status, entries


def _outcome(
    session: BenchSession, book: TestBook, name: str, status: str, entries: list[TestResult]
) -> TestOutcome:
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
    return TestOutcome(status, name, verdict_of(entry), entry, book.results_path)


def verdict_of(entry: TestResult) -> str:
    """ "pass", or "FAIL: " and the checks that failed (a bare FAIL sent the operator to
    results.json to learn that 946 setpoints were late)."""
    if entry.passed:
        return "pass"
    failed = failed_checks(entry)
    return f"FAIL: {failed}" if failed else "FAIL"


def failed_checks(entry: TestResult, shown: int = 2) -> str:
    """The first ``shown`` failed checks of ``entry`` with their worst values (and notes),
    and how many more; "" if none failed."""
    failed = [check for check in entry.limits if not check.passed]
    parts = []
    for check in failed[:shown]:
        value = "undefined" if check.value is None else f"{check.value:.4g}"
        note = f"; {check.note}" if check.note else ""
        who = f"{check.controller} " if check.controller else ""
        parts.append(f"{who}{check.limit} ({value}{note})")
    more = f" and {len(failed) - shown} more" if len(failed) > shown else ""
    return "; ".join(parts) + more


def run_request(
    session: BenchSession,
    book: TestBook,
    request: TestRequest,
    stop: StopRequest,
    progress: Callable[[float], None] | None = None,
) -> TestOutcome:
    """Run one test (blocking: call it from a worker thread) and rewrite results.json.

    ``stop`` set (by Stop, E-STOP or quit) makes the progress callback stop the test (the fin
    returns to rest in the engine). A test that faulted, was refused or stopped is recorded as
    failed with its error, as ``bench run`` records it.
    """
    name = book.next_name(request.kind)
    spec = parse_test(request.raw_test(name))
    campaign = Campaign(name, "terminal UI test", Path("<terminal UI>"), (spec,))
    relay = None if progress is None else (lambda _label, f, _detail: progress(f))
    status, entries = _run_specs(session, campaign, stop, relay, None)
    book.specs.append(spec)
    return _outcome(session, book, name, status, entries)


def run_sweep_request(
    session: BenchSession,
    book: TestBook,
    request: SweepRequest,
    stop: StopRequest,
    progress: Progress | None = None,
    on_point: OnPoint | None = None,
) -> TestOutcome:
    """Run a sweep (every controller it names), its points reported as they are analysed."""
    name = book.next_name("sweep")
    spec = request.named(name)
    campaign = Campaign(name, "terminal UI sweep", Path("<terminal UI>"), (spec,))
    status, entries = _run_specs(session, campaign, stop, progress, on_point)
    book.specs.append(spec)
    return _outcome(session, book, name, status, entries)


@dataclass
class CampaignOutcome:
    """How a campaign run from the UI ended, with every entry it made."""

    status: str  # finished, stopped or failed
    entries: list[TestResult]
    results_path: Path | None
    text: str = ""

    @property
    def passed(self) -> bool:
        return self.status == "finished" and all(entry.passed for entry in self.entries)

    def why_failed(self) -> str:
        """The first failed test and what failed in it (its error, else its first failed
        check), with how many failed: what the operator needs without opening results.json."""
        failed = [entry for entry in self.entries if not entry.passed]
        if not failed:
            return ""
        first = failed[0]
        what = first.error or failed_checks(first, shown=1) or "failed"
        name = first.name + (f" {first.controller}" if first.controller else "")
        return f"{len(failed)} of {len(self.entries)} failed; first {name}: {what}"


def run_campaign_file(
    session: BenchSession,
    book: TestBook,
    campaign: Campaign,
    stop: StopRequest,
    progress: Progress | None = None,
    on_entry: Callable[[list[TestResult]], None] | None = None,
    on_point: OnPoint | None = None,
) -> CampaignOutcome:
    """Run a campaign file's tests in this session; their entries join results.json (written
    after each test, so that a campaign stopped or cut short keeps what it measured)."""
    session.record_event("campaign", f"campaign {campaign.name} started", path=str(campaign.path))
    kept = len(book.entries)

    def each(entries: list[TestResult]) -> None:
        del book.entries[kept:]
        book.entries.extend(entries)
        try:
            book.write(session)
        except OSError:
            pass  # written again at the end, where a failure is reported
        if on_entry is not None:
            on_entry(entries)

    book.specs.extend(campaign.tests)
    status, entries = _run_specs(session, campaign, stop, progress, on_point, each)
    del book.entries[kept:]
    book.entries.extend(entries)
    text = ""
    try:
        book.write(session)
    except OSError as error:
        status, text = "failed", f"results.json was not written: {error}"
    verdict = "pass" if all(e.passed for e in entries) and status == "finished" else "FAIL"
    session.record_event("campaign", f"campaign {campaign.name} {status}: {verdict}", status=status)
    return CampaignOutcome(status, entries, book.results_path, text or verdict)
