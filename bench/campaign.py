"""Campaign files (TOML): a named sequence of tests with pass/fail limits, and running them.

```toml
name = "paper"
description = "..."

[defaults]                   # applied to every test unless it sets the key itself
amplitude_deg = 10.0

[[test]]
name = "square"              # unique
kind = "square"              # square, sine, step, sweep, staircase, chirp, ramp, custom
controllers = ["pid", "mpid"]  # or controller = "pid"
freq_hz = 0.5
cycles = 3
repetitions = 1
limits = ["rising.settling_time_s < 0.6", "falling.overshoot_pct <= 5"]
```

Gains: ``kp``, ``ki``, ``kd`` (V/deg, V/(deg s), V s/deg), ``feedback`` (encoder, pot),
``output_limit_v``. Sweep tests: ``freqs = "0.1:3.0:0.1"``, ``amplitude_deg``, ``cycles``,
``settle_cycles``, ``method`` (``stepped``, the default: one sine per frequency; ``chirp`` or
``multisine``: one broadband record, see ``bench.experiments.broadband_waveform``),
``amplitudes_deg = [1, 2, 5, 10]`` (an amplitude map: the sweep at each amplitude instead of
``amplitude_deg``; limits must hold at every amplitude).
Analysis: ``settling_band_deg`` (or ``settling_band_frac``), ``rise_limits``,
``discard_edges``, ``settle_cycles``. Every other key is a waveform parameter (see
``bench.setpoints.parse_waveform``).

Limits are ``PATH OP VALUE`` with OP one of ``< <= > >= ==``; PATH is a metric of the test's
results, looked up in the fin (potentiometer) results unless it starts with ``motor_side.``.
For square waves, ``rising.X`` / ``falling.X`` must hold on **every** edge of that direction
(the worst edge is reported). For sweeps, ``bandwidth_hz``, ``phase_90_hz``, ... of the sweep;
a bandwidth above the highest frequency swept counts as that frequency (a lower bound).
"""

from __future__ import annotations

import dataclasses
import math
import operator
import re
import tomllib
import typing
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

import protocol as p
from bench.analysis import StepMetrics, SweepSummary
from bench.errors import (
    CampaignAborted,
    CampaignError,
    CommandRefusedError,
    InvalidSetting,
    LinkError,
    ObcFaultError,
    ProfileFormatError,
    SetpointLimitError,
    UsageError,
)
from bench.experiments import (
    SWEEP_METHODS,
    AnalysisSettings,
    SweepRun,
    amplitude_map,
    analyse_sine,
    analyse_square,
    analyse_step,
    broadband_waveform,
    check_amplitudes,
    compare_results,
    frequency_response_rows,
    parse_freqs,
    run_sweep,
    sweep_duration_s,
    sweep_results,
    sweep_waveforms,
)
from bench.inputs import MAX_CAMPAIGN_BYTES, InputTooLarge, read_capped
from bench.results import (
    SIGNAL_KINDS,
    SIGNALS,
    AmplitudeSweep,
    CampaignInfo,
    DirectionResult,
    LimitCheck,
    ObcInfo,
    ResultsDocument,
    SweepResult,
    SweepSpec,
    TestResult,
    Tracking,
)
from bench.runner import BenchSession, run_waveform
from bench.setpoints import (
    MAX_DURATION_S,
    Waveform,
    amplitude_problem,
    check_limits,
    parse_waveform,
)
from bench.streaming import MAX_SETPOINT_RATE_DEG_S

TEST_KINDS = ("square", "sine", "step", "sweep", "staircase", "chirp", "ramp", "custom")
#: The tests whose analysis needs the fin to move by ``amplitude_deg`` (0 is refused when
#: the campaign is read, not after the test has streamed).
MOVING_KINDS = ("square", "sine", "step")
CONTROL_KEYS = {
    "kp",
    "ki",
    "kd",
    "feedback",
    "output_limit_v",
    "profile",
    "controller",
    "controllers",
}
PROFILES = {"standard": p.TelemetryProfile.STANDARD, "full-rate": p.TelemetryProfile.FULL_RATE}
ANALYSIS_KEYS = {
    "settling_band_deg",
    "settling_band_frac",
    "rise_limits",
    "discard_edges",
    "settle_cycles",
    "rate_limit_deg_s",
}
TEST_KEYS = {"name", "kind", "repetitions", "limits", "description"}
SWEEP_KEYS = {"freqs", "amplitude_deg", "amplitudes_deg", "offset_deg", "cycles", "method"}
CAMPAIGN_KEYS = {"name", "description", "defaults", "test"}
_OPS: dict[str, Callable[[float, float], bool]] = {
    "<=": operator.le,
    ">=": operator.ge,
    "==": operator.eq,
    "<": operator.lt,
    ">": operator.gt,
}
_LIMIT_RE = re.compile(r"^\s*([A-Za-z_][\w.]*)\s*(<=|>=|==|<|>)\s*([-+0-9.eE]+|nan|inf)\s*$")


# the campaign key a limit error points at (the first of these the test sets)
_LIMIT_KEYS = {
    "fin": ("amplitude_deg", "offset_deg", "levels_deg", "end_deg", "path"),
    "rate": ("freq_hz", "f1_hz", "rate_deg_s", "duration_s", "amplitude_deg", "path"),
    "sample_rate": ("freq_hz", "f1_hz", "hold_s", "dwell_s", "path"),
    "duration": ("cycles", "freq_hz", "hold_s", "delay_s", "duration_s", "dwell_s", "path"),
}


@dataclass(frozen=True)
class Limit:
    text: str
    path: str
    op: str
    value: float

    @classmethod
    def parse(cls, text: str) -> Limit:
        match = _LIMIT_RE.match(text)
        if match is None:
            raise ValueError(
                f"limit {text!r}: expected 'METRIC OP VALUE' with OP one of < <= > >= =="
            )
        return cls(text, match.group(1), match.group(2), float(match.group(3)))

    def check(self, value: float | None) -> bool:
        return value is not None and not math.isnan(value) and _OPS[self.op](value, self.value)


@dataclass(frozen=True)
class TestSpec:
    name: str
    kind: str
    controllers: tuple[str, ...]
    gains: dict[str, Any]
    waveform_params: dict[str, Any]
    settings: AnalysisSettings
    repetitions: int
    limits: tuple[Limit, ...]
    line: int
    sweep: dict[str, Any] = field(default_factory=dict)

    def waveform(self) -> Waveform:
        return parse_waveform(self.kind, **self.waveform_params)


@dataclass(frozen=True)
class Campaign:
    name: str
    description: str
    path: Path
    tests: tuple[TestSpec, ...]


def _key_line(text: str, test_index: int | None, key: str, table: str = "[[test]]") -> int:
    """Line (1-based) of ``key =`` in the n-th ``table`` (``[[test]]``; ``[defaults]``
    with index 0), or at top level (``test_index`` None)."""
    lines = text.splitlines()
    block, start = -1, 0
    for number, line in enumerate(lines):
        if line.strip().startswith(table):
            block += 1
            if block == test_index:
                start = number
                break
    if test_index is None:
        start = 0
    for number in range(start, len(lines)):
        stripped = lines[number].strip()
        if number > start and stripped.startswith("[") and test_index is not None:
            break
        if re.match(rf"^{re.escape(key)}\s*=", stripped):
            return number + 1
    return start + 1


def load_campaign(path: Path) -> Campaign:
    """Parse and validate a campaign file; CampaignError names the file, line and key."""
    try:
        raw = read_capped(path, MAX_CAMPAIGN_BYTES, "campaign file")
    except InputTooLarge as error:
        raise CampaignError(f"{path}: {error}") from None
    except OSError as error:
        raise CampaignError(f"{path}: cannot read campaign file: {error}") from error
    try:  # TOML is UTF-8 whatever the locale says
        text = raw.decode("utf-8")
    except UnicodeDecodeError as error:
        line = raw.count(b"\n", 0, error.start) + 1
        raise CampaignError(
            f"{path}:{line}: not valid TOML: not UTF-8 (byte 0x{raw[error.start]:02x})"
        ) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise CampaignError(f"{path}: not valid TOML: {error}") from error
    except RecursionError:  # tomllib recurses once per nested array or inline table
        raise CampaignError(f"{path}: not valid TOML: values nested too deeply") from None

    def fail(test_index: int | None, key: str, message: str) -> CampaignError:
        line = _key_line(text, test_index, key)
        return CampaignError(f"{path}:{line}: {key}: {message}")

    def fail_in_test(index: int, raw: Mapping[str, Any], key: str, message: str) -> CampaignError:
        """A test's problem, at the key's line: in its [[test]] table, or in [defaults]
        when the test takes the key from there."""
        if key not in raw and key in defaults:
            line = _key_line(text, 0, key, "[defaults]")
            return CampaignError(f"{path}:{line}: {key} (in [defaults]): {message}")
        return fail(index, key, message)

    for key in data:
        if key not in CAMPAIGN_KEYS:
            raise fail(None, key, f"unknown key (expected {', '.join(sorted(CAMPAIGN_KEYS))})")
    name = data.get("name")
    if not isinstance(name, str) or not name.strip():
        raise fail(None, "name", "the campaign needs a name (a non-empty string)")
    defaults = data.get("defaults", {})
    if not isinstance(defaults, dict):
        raise fail(None, "defaults", "must be a table")
    tests_data = data.get("test")
    if not isinstance(tests_data, list) or not tests_data:
        raise fail(None, "test", "the campaign needs at least one [[test]] table")
    tests: list[TestSpec] = []
    seen: set[str] = set()
    for index, raw in enumerate(tests_data):
        if not isinstance(raw, dict):
            raise fail(None, "test", f"must be [[test]] tables; entry {index + 1} is {raw!r}")
        merged = {**defaults, **raw}
        profile = merged.get("path")
        if merged.get("kind") == "custom" and isinstance(profile, str) and profile:
            # a profile beside the campaign file, wherever the bench is run from
            merged["path"] = str(Path(path).parent / Path(profile).expanduser())
        line = _key_line(text, index, "kind")
        try:
            spec = _parse_test(merged, index, line)
        except _KeyProblem as problem:
            raise fail_in_test(index, raw, problem.key, problem.message) from None
        if spec.name in seen:
            raise fail(index, "name", f"duplicate test name {spec.name!r}")
        seen.add(spec.name)
        tests.append(spec)
    return Campaign(name, str(data.get("description", "")), Path(path), tuple(tests))


def parse_test(raw: Mapping[str, Any]) -> TestSpec:
    """A test from a dict (the command line's): UsageError naming the key on a problem."""
    try:
        return _parse_test(raw, 0, 0)
    except _KeyProblem as problem:
        raise UsageError(f"{problem.key}: {problem.message}") from None


class _KeyProblem(Exception):
    def __init__(self, key: str, message: str) -> None:
        super().__init__(message)
        self.key = key
        self.message = message


class TestKeyError(ValueError):
    """A ``[[test]]`` table's problem: ``key`` is the offending key, ``message`` what is wrong."""

    __test__ = False  # not a pytest test class

    def __init__(self, key: str, message: str) -> None:
        super().__init__(f"{key}: {message}")
        self.key = key
        self.message = message


def parse_test_table(raw: Mapping[str, Any], index: int = 0, line: int = 0) -> TestSpec:
    """A ``[[test]]`` table (with the defaults merged in) checked exactly as a campaign's is,
    for other files that hold campaign tests (``sim-obc study``); TestKeyError names the key."""
    try:
        return _parse_test(raw, index, line)
    except _KeyProblem as problem:
        raise TestKeyError(problem.key, problem.message) from None


def _parse_test(raw: Mapping[str, Any], index: int, line: int) -> TestSpec:
    name = raw.get("name", f"test{index + 1}")
    if not isinstance(name, str) or not name:
        raise _KeyProblem("name", "must be a non-empty string")
    kind = raw.get("kind")
    if kind not in TEST_KINDS:
        raise _KeyProblem("kind", f"must be one of {', '.join(TEST_KINDS)}; got {kind!r}")
    if "controller" in raw and "controllers" in raw:
        raise _KeyProblem("controllers", "give controller or controllers, not both")
    key = "controllers" if "controllers" in raw else "controller"
    controllers = raw.get("controllers", [raw.get("controller", "pid")])
    if isinstance(controllers, str):
        controllers = [controllers]
    if not isinstance(controllers, list) or not controllers:
        raise _KeyProblem(key, f"must be pid, mpid or a list of them; got {controllers!r}")
    for controller in controllers:
        if controller not in ("pid", "mpid"):
            raise _KeyProblem(key, f"must be pid or mpid; got {controller!r}")
    if len(set(controllers)) != len(controllers):
        raise _KeyProblem(key, f"names a controller twice: {controllers!r}")
    try:
        gains = validate_gains(raw)
    except InvalidSetting as error:
        raise _KeyProblem(error.key, error.problem) from None
    repetitions = raw.get("repetitions", 1)
    if isinstance(repetitions, bool) or not isinstance(repetitions, int) or repetitions < 1:
        raise _KeyProblem("repetitions", f"must be an integer >= 1; got {repetitions!r}")
    limits_raw = raw.get("limits", [])
    if not isinstance(limits_raw, list) or not all(isinstance(x, str) for x in limits_raw):
        raise _KeyProblem("limits", "must be a list of strings like 'settling_time_s < 0.4'")
    try:
        limits = tuple(Limit.parse(str(item)) for item in limits_raw)
    except ValueError as error:
        raise _KeyProblem("limits", str(error)) from None
    for limit in limits:
        problem = limit_path_problem(kind, limit.path)
        if problem is not None:
            raise _KeyProblem("limits", f"limit {limit.text!r}: {problem}")
        scope = limit.path.partition(".")[0]
        if scope in ("pid", "mpid") and scope not in controllers:
            raise _KeyProblem(
                "limits", f"limit {limit.text!r} is for {scope}, which this test does not run"
            )
    settings_kwargs = {key: raw[key] for key in ANALYSIS_KEYS if key in raw}
    if "settling_band_deg" in settings_kwargs and "settling_band_frac" not in settings_kwargs:
        settings_kwargs["settling_band_frac"] = None  # an absolute band replaces the default
    try:
        settings = AnalysisSettings(**settings_kwargs)  # every setting checked (InvalidSetting)
    except InvalidSetting as error:
        raise _KeyProblem(error.key, error.problem) from None
    waveform_params = {
        k: v for k, v in raw.items() if k not in TEST_KEYS | CONTROL_KEYS | ANALYSIS_KEYS
    }
    sweep: dict[str, Any] = {}
    if kind == "sweep":
        for key in waveform_params:
            if key not in SWEEP_KEYS:
                raise _KeyProblem(key, f"unknown key for a sweep ({', '.join(sorted(SWEEP_KEYS))})")
        try:
            sweep["freqs_hz"] = parse_freqs(str(waveform_params.get("freqs", "0.1:3.0:0.1")))
        except UsageError as error:
            raise _KeyProblem("freqs", str(error)) from None
        for key, default, number_type in (
            ("amplitude_deg", 10.0, float),
            ("offset_deg", 0.0, float),
            ("cycles", 2, int),
        ):
            value = waveform_params.get(key, default)
            if (
                isinstance(value, bool)
                or not isinstance(value, int | float)
                or not math.isfinite(value)
                or (number_type is int and not float(value).is_integer())
            ):
                what = "an integer" if number_type is int else "a number"
                raise _KeyProblem(key, f"must be {what}; got {value!r}")
            sweep[key] = number_type(value)
        if not sweep["amplitude_deg"] > 0:
            raise _KeyProblem("amplitude_deg", f"must be > 0 deg; got {sweep['amplitude_deg']!r}")
        if problem := amplitude_problem(sweep["amplitude_deg"]):
            raise _KeyProblem("amplitude_deg", problem)
        if sweep["cycles"] < 1:
            raise _KeyProblem("cycles", f"must be >= 1; got {sweep['cycles']}")
        amplitudes = waveform_params.get("amplitudes_deg")
        if amplitudes is not None:
            if not isinstance(amplitudes, list):
                raise _KeyProblem(
                    "amplitudes_deg", f"must be a list of amplitudes in deg; got {amplitudes!r}"
                )
            try:
                sweep["amplitudes_deg"] = tuple(check_amplitudes(amplitudes))
            except UsageError as error:
                raise _KeyProblem("amplitudes_deg", str(error)) from None
        else:
            sweep["amplitudes_deg"] = ()
        method = waveform_params.get("method", "stepped")
        if method not in SWEEP_METHODS:
            raise _KeyProblem(
                "method", f"must be one of {', '.join(SWEEP_METHODS)}; got {method!r}"
            )
        sweep["method"] = method
        levels = sweep["amplitudes_deg"] or (sweep["amplitude_deg"],)
        amplitude_key = "amplitudes_deg" if sweep["amplitudes_deg"] else "amplitude_deg"
        peak = max(abs(a) for a in levels) + abs(sweep["offset_deg"])
        if peak > p.FIN_LIMIT_DEG:
            raise _KeyProblem(
                amplitude_key,
                f"sweep peak {peak:g} deg exceeds the fin limit +-{p.FIN_LIMIT_DEG:g} deg by "
                f"{peak - p.FIN_LIMIT_DEG:g} deg",
            )
        cycles_per_point = math.ceil(settings.settle_cycles) + sweep["cycles"]
        slowest = min(sweep["freqs_hz"])
        if cycles_per_point / slowest > MAX_DURATION_S:
            raise _KeyProblem(
                "freqs",
                f"the {slowest:g} Hz point lasts {cycles_per_point / slowest:.6g} s, more than "
                f"the {MAX_DURATION_S:g} s a test may stream",
            )
        for level in levels:
            try:
                if method == "stepped":
                    sweep_waveforms(
                        sweep["freqs_hz"],
                        amplitude_deg=level,
                        offset_deg=sweep["offset_deg"],
                        cycles=cycles_per_point,
                    )
                else:
                    broadband_waveform(
                        method,
                        sweep["freqs_hz"],
                        amplitude_deg=level,
                        offset_deg=sweep["offset_deg"],
                    )
            except (SetpointLimitError, UsageError) as error:
                at = f" (at {level:g} deg)" if sweep["amplitudes_deg"] else ""
                raise _KeyProblem("freqs", f"{error}{at}") from None
        waveform_params = {}
    spec = TestSpec(
        name=name,
        kind=kind,
        controllers=tuple(controllers),
        gains=gains,
        waveform_params=waveform_params,
        settings=settings,
        repetitions=repetitions,
        limits=limits,
        line=line,
        sweep=sweep,
    )
    if kind in MOVING_KINDS:
        amplitude = waveform_params.get("amplitude_deg")
        if amplitude == 0:
            raise _KeyProblem(
                "amplitude_deg",
                f"must not be 0: a {kind} test measures the fin's response to a move",
            )
        if isinstance(amplitude, int | float) and (problem := amplitude_problem(amplitude)):
            raise _KeyProblem("amplitude_deg", problem)
    if kind == "sine" and isinstance(cycles := waveform_params.get("cycles"), int | float):
        # the analysis measures whole cycles after the settle cycles it discards
        needed = math.ceil(settings.settle_cycles) + 1
        if cycles < needed:
            raise _KeyProblem(
                "cycles",
                f"{cycles:g} cycle(s) leave no whole cycle to measure after the "
                f"{settings.settle_cycles:g} settle cycle(s) the analysis discards "
                f"(settle_cycles); give at least {needed}",
            )
    if kind != "sweep":
        try:
            # the same limits the streamer applies, checked when the file is read
            check_limits(
                spec.waveform(),
                fin_limit_deg=p.FIN_LIMIT_DEG,
                rate_limit_deg_s=MAX_SETPOINT_RATE_DEG_S,
            )
        except SetpointLimitError as error:
            keys = _LIMIT_KEYS.get(error.limit, ())
            key = next((k for k in keys if k in waveform_params), "kind")
            raise _KeyProblem(key, str(error)) from None
        except ValueError as error:
            key = _waveform_error_key(error, kind, waveform_params)
            raise _KeyProblem(key, str(error)) from None
    return spec


def _waveform_error_key(error: ValueError, kind: str, params: Mapping[str, Any]) -> str:
    """The parameter a waveform's error is about (its messages read "KIND: NAME ..." or
    "KIND: unknown parameter(s) NAME, ..."; a profile file's problem is its ``path``'s),
    else ``kind``."""
    if isinstance(error, ProfileFormatError) and "path" in params:
        return "path"
    head = str(error).removeprefix(f"{kind}: ")
    unknown = re.match(r"unknown parameter\(s\) (\w+)", head)
    if unknown:
        return unknown.group(1)
    first = re.match(r"\w+", head)
    if first and first.group(0) in params:
        return first.group(0)
    return next((k for k in params if re.search(rf"\b{re.escape(k)}\b", head)), "kind")


MAX_GAIN = 1e6  # far beyond any sane gain, and well inside float32
_GAIN_FIELDS = (
    ("kp", "kp_v_per_deg", "V/deg"),
    ("ki", "ki_v_per_deg_s", "V/(deg s)"),
    ("kd", "kd_v_s_per_deg", "V s/deg"),
)


def validate_gains(raw: Mapping[str, Any]) -> dict[str, Any]:
    """The controller settings present in ``raw`` (kp, ki, kd, output_limit_v, feedback, and
    the telemetry profile), checked before anything is sent; UsageError names the key."""
    gains: dict[str, Any] = {}
    for key, _field, unit in (*_GAIN_FIELDS, ("output_limit_v", "", "V")):
        if raw.get(key) is None:
            continue
        value = raw[key]
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise InvalidSetting(key, f"must be a number in {unit}; got {value!r}")
        if key == "output_limit_v":
            if not 0 < value <= p.MAX_OUTPUT_LIMIT_V:
                raise InvalidSetting(
                    key, f"must be within (0, {p.MAX_OUTPUT_LIMIT_V:g}] V; got {value!r}"
                )
        elif not (math.isfinite(value) and 0 <= value <= MAX_GAIN):
            raise InvalidSetting(key, f"must be within [0, {MAX_GAIN:g}] {unit}; got {value!r}")
        gains[key] = float(value)
    if raw.get("feedback") is not None:
        if raw["feedback"] not in ("encoder", "pot"):
            raise InvalidSetting("feedback", f"must be encoder or pot; got {raw['feedback']!r}")
        gains["feedback"] = raw["feedback"]
    if raw.get("profile") is not None:
        if raw["profile"] not in PROFILES:
            raise InvalidSetting(
                "profile", f"must be standard (500 Hz) or full-rate (2 kHz); got {raw['profile']!r}"
            )
        gains["profile"] = raw["profile"]
    return gains


def apply_gains(base: p.Config, gains: Mapping[str, Any], controller: str | None) -> p.Config:
    """``base`` with the controller kind and the validated ``gains`` applied."""
    changes: dict[str, Any] = {}
    if controller is not None:
        changes["controller"] = p.ControllerKind[controller.upper()]
    for key, field_name, _unit in _GAIN_FIELDS:
        if key in gains:
            changes[field_name] = gains[key]
    if "output_limit_v" in gains:
        changes["output_limit_v"] = gains["output_limit_v"]
    if "feedback" in gains:
        changes["feedback"] = p.FeedbackSource[gains["feedback"].upper()]
    if "profile" in gains:
        changes["telemetry_profile"] = PROFILES[gains["profile"]]
    return base._replace(**changes)


def config_for(base: p.Config, spec: TestSpec, controller: str) -> p.Config:
    return apply_gains(base, spec.gains, controller)


# ---------------------------------------------------------------------------- limits


def _values(node: Any, path: str) -> tuple[list[float | None], str]:
    """The value(s) a limit checks, looked up by attribute in a TestResult (or a sweep's
    SweepResult): every edge's for rising./falling. metrics, else one. A first part that the
    result does not have is looked up in its fin results."""
    parts = path.split(".")
    if not hasattr(node, parts[0]) and getattr(node, "fin", None) is not None:
        node = node.fin
    for part in parts[:-1]:
        node = getattr(node, part, None)
        if node is None:
            return [None], f"no {path!r} in the results"
    leaf = parts[-1]
    if isinstance(node, DirectionResult) and node.edges and hasattr(node.edges[0], leaf):
        values = [_number(getattr(edge, leaf)) for edge in node.edges]
        return values, f"every one of {len(values)} edges" if len(values) > 1 else "the one edge"
    if not hasattr(node, leaf):
        return [None], f"no {path!r} in the results"
    value = _number(getattr(node, leaf))
    if (
        leaf == "bandwidth_hz"
        and value is None
        and getattr(node, "bandwidth_is_lower_bound", False)
    ):
        # above the highest frequency swept: a lower bound, good for ">" limits only
        return [float(node.fin.freq_max_hz)], "lower bound: above the highest frequency"
    return [value], ""


def limit_path_problem(kind: str, path: str) -> str | None:
    """Why a limit's metric ``path`` names nothing in the results of a ``kind`` test (a
    misspelt metric, found when the campaign is read rather than after the test has run),
    or None. The path is walked through the result classes' fields and properties as
    :func:`_values` walks the results: a first part the test entry does not have is looked
    up in its fin results, a rising./falling. leaf may be a per-edge metric, a sweep's
    ``pid.``/``mpid.`` scope is dropped."""
    parts = path.split(".")
    if kind == "sweep":
        if parts[0] in ("pid", "mpid"):
            parts = parts[1:]
        node: type = SweepResult
        fallback: type = SweepSummary
    else:
        node, fallback = TestResult, SIGNAL_KINDS.get(kind, object)
    if not parts or not _has_attribute(node, parts[0]):
        node = fallback
    for i, part in enumerate(parts):
        if not _has_attribute(node, part) and not (
            node is DirectionResult and i == len(parts) - 1 and _has_attribute(StepMetrics, part)
        ):
            where = ".".join(parts[:i]) or f"a {kind} test's results"
            return f"no {part!r} in {where}"
        found = _attribute_type(node, part, kind)
        if i < len(parts) - 1:
            if found is None:
                return f"{'.'.join(parts[: i + 1])!r} is a value, not a group of metrics"
            node = found
        elif found is not None:
            names = ", ".join(sorted(_field_types(found)))
            return f"{'.'.join(parts)!r} is a group of metrics ({names}), not a value"
    return None


def _has_attribute(cls: type, name: str) -> bool:
    return name in _field_types(cls) or isinstance(getattr(cls, name, None), property)


def _field_types(cls: type) -> dict[str, Any]:
    if not dataclasses.is_dataclass(cls):
        return {}
    return typing.get_type_hints(cls)


def _attribute_type(cls: type, name: str, kind: str) -> type | None:
    """The dataclass a field holds (its only one, None allowed), else None; a test entry's
    fin/motor_side results are those of its kind."""
    if cls is TestResult and name in SIGNALS:
        return SIGNAL_KINDS.get(kind)
    hint = _field_types(cls).get(name)
    options = [a for a in typing.get_args(hint) if a is not type(None)] or [hint]
    classes = [a for a in options if isinstance(a, type) and dataclasses.is_dataclass(a)]
    return classes[0] if len(classes) == 1 else None


def _number(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return float(value) if math.isfinite(value) else None


def evaluate_limits(limits: tuple[Limit, ...], results: Any) -> list[LimitCheck]:
    """Check each limit; a metric measured per edge must pass on every edge (the worst edge
    is reported). An undefined metric (nan, missing) fails its limit."""
    out = []
    for limit in limits:
        values, note = _values(results, limit.path)
        if note.startswith("lower bound") and limit.op not in (">", ">="):
            values = [None]  # a lower bound says nothing about "<" or "=="
        failing = [v for v in values if not limit.check(v)]
        if failing:
            worst = failing[0]
        else:
            numbers = [v for v in values if v is not None]
            worst = (max if limit.op in ("<", "<=") else min)(numbers) if numbers else None
        out.append(LimitCheck(limit.text, worst, not failing, note))
    return out


def campaign_duration_s(campaign: Campaign) -> float:
    total = 0.0
    for spec in campaign.tests:
        runs = spec.repetitions * len(spec.controllers)
        if spec.kind == "sweep":
            runs *= max(1, len(spec.sweep["amplitudes_deg"]))
            per = sweep_duration_s(
                spec.sweep["method"],
                spec.sweep["freqs_hz"],
                cycles_per_point=math.ceil(spec.settings.settle_cycles) + spec.sweep["cycles"],
            )
        else:
            per = spec.waveform().duration_s
        total += runs * per
    return total


def run_campaign(
    session: BenchSession,
    campaign: Campaign,
    *,
    progress: Callable[[str, float, str], None] | None = None,
    sweep_rows: list[dict[str, Any]] | None = None,
    on_entry: Callable[[list[TestResult]], None] | None = None,
    on_point: Callable[[str, float, dict[str, Any]], None] | None = None,
    on_partial: Callable[[list[TestResult]], None] | None = None,
) -> list[TestResult]:
    """Run every test of ``campaign``; returns the results.json test entries.

    ``progress(test_label, fraction_of_that_test, detail)`` is called as each test streams;
    ``on_entry(entries_so_far)`` as each test ends (the CLI rewrites results.json then, so that
    a campaign cut short keeps what it measured); ``on_point(controller, freq_hz, responses)``
    as each frequency of a sweep is analysed (``responses``: ``analyse_sine``'s, by signal),
    and ``on_partial(entries_so_far + [the sweep so far])`` then too: the sweep's entry with
    the frequencies done, failed, its ``error`` saying how far it got.
    A test the OBC faults or refuses is recorded as failed (with the error) and the campaign
    goes on; a link failure stops it with CampaignAborted, which carries the entries so far.
    """
    link = session.link
    assert link is not None and link.config_report is not None
    base = link.config_report.config()
    entries: list[TestResult] = []
    for spec in campaign.tests:
        for repetition in range(1, spec.repetitions + 1):
            label = spec.name + (f" #{repetition}" if spec.repetitions > 1 else "")
            runs = [None] if spec.kind == "sweep" else list(spec.controllers)
            for controller in runs:
                head = TestResult(
                    name=spec.name,
                    kind=spec.kind,
                    repetition=repetition,
                    settings=spec.settings,
                    passed=False,
                    controller=controller,
                )
                text = label if controller is None else f"{label} {controller}"
                partial = _PartialSweep(list(entries), on_partial)
                try:
                    if spec.kind == "sweep":
                        entry = _run_sweep_test(
                            session, spec, base, head, text, progress, sweep_rows, on_point,
                            partial,
                        )  # fmt: skip
                    else:
                        assert controller is not None
                        entry = _run_waveform_test(
                            session, spec, base, head, controller, text, progress
                        )
                except (ObcFaultError, CommandRefusedError) as error:
                    # a sweep keeps the frequencies measured before the fault
                    entry = replace(partial.last or head, passed=False, error=str(error))
                except LinkError as error:
                    entries.append(replace(partial.last or head, passed=False, error=str(error)))
                    raise CampaignAborted(str(error), entries) from error
                entries.append(entry)
                if on_entry is not None:
                    on_entry(entries)
    return entries


class _PartialSweep:
    """A sweep's entry so far (``last``), after each frequency; handed on with the entries of
    the tests before it to ``on_partial`` (the CLI's results.json), if any."""

    def __init__(
        self,
        before: list[TestResult],
        on_partial: Callable[[list[TestResult]], None] | None,
    ) -> None:
        self.before = before
        self.on_partial = on_partial
        self.last: TestResult | None = None

    def __call__(self, entry: TestResult) -> None:
        self.last = entry
        if self.on_partial is not None:
            self.on_partial([*self.before, entry])


def _run_waveform_test(
    session: BenchSession,
    spec: TestSpec,
    base: p.Config,
    head: TestResult,
    controller: str,
    text: str,
    progress: Callable[[str, float, str], None] | None,
) -> TestResult:
    link = session.link
    assert link is not None
    run = run_waveform(
        session,
        f"{spec.name} {controller}",
        spec.waveform(),
        config_for(base, spec, controller),
        progress=(lambda f: progress(text, f, "")) if progress else None,
    )
    signals: dict[str, Any] = {}
    if spec.kind == "square":
        signals = dict(analyse_square(run, spec.settings))
    elif spec.kind == "step":
        signals = dict(analyse_step(run, spec.settings))
    elif spec.kind == "sine":
        signals = dict(
            analyse_sine(
                run,
                float(spec.waveform_params["freq_hz"]),
                spec.settings,
                link.ident.max_current_a,
            )
        )
    record = run.summary()
    entry = replace(head, run=record, tracking=tracking_error(run), **signals)
    checks = (*evaluate_limits(spec.limits, entry), *record.validity())
    return replace(entry, limits=checks, passed=all(c.passed for c in checks))


def _run_sweep_test(
    session: BenchSession,
    spec: TestSpec,
    base: p.Config,
    head: TestResult,
    text: str,
    progress: Callable[[str, float, str], None] | None,
    sweep_rows: list[dict[str, Any]] | None,
    on_point: Callable[[str, float, dict[str, Any]], None] | None = None,
    on_partial: Callable[[TestResult], None] | None = None,
) -> TestResult:
    """A sweep of every controller, or, for an amplitude map, one at each amplitude;
    ``on_partial(entry)`` with the entry of what is done so far after each frequency."""
    sweep = spec.sweep
    levels = sweep["amplitudes_deg"] or (sweep["amplitude_deg"],)
    done: list[tuple[float, list[SweepRun]]] = []
    for level in levels:
        sweeps: list[SweepRun] = []
        for controller in spec.controllers:
            label = f"{text} {controller}"
            if sweep["amplitudes_deg"]:
                label += f" {level:g} deg"
            step_progress: Callable[[float, str], None] | None = None
            if progress is not None:
                step_progress = lambda f, detail, _l=label: progress(_l, f, detail)  # noqa: E731
            point: Callable[[float, dict[str, Any]], None] | None = None
            if on_point is not None:
                point = lambda f, r, _c=controller: on_point(_c, f, r)  # noqa: E731
            partial: Callable[[SweepRun], None] | None = None
            if on_partial is not None:

                def partial(
                    run: SweepRun, _level: float = level, _sweeps: list[SweepRun] = sweeps
                ) -> None:
                    entry = _sweep_entry(head, spec, [*done, (_level, [*_sweeps, run])])
                    where = f" at {_level:g} deg" if sweep["amplitudes_deg"] else ""
                    problem = (
                        f"not finished: {len(run.responses)} of {len(sweep['freqs_hz'])} "
                        f"frequencies of {run.controller}{where} measured"
                    )
                    on_partial(replace(entry, passed=False, error=problem))

            sweeps.append(
                run_sweep(
                    session,
                    config_for(base, spec, controller),
                    sweep["freqs_hz"],
                    amplitude_deg=level,
                    offset_deg=sweep["offset_deg"],
                    cycles=sweep["cycles"],
                    settings=spec.settings,
                    progress=step_progress,
                    on_point=point,
                    on_partial=partial,
                    method=sweep["method"],
                )
            )
        if sweep_rows is not None:
            sweep_rows.extend(frequency_response_rows(sweeps))
        done.append((level, sweeps))
    return _sweep_entry(head, spec, done)


def _sweep_entry(
    head: TestResult, spec: TestSpec, levels: list[tuple[float, list[SweepRun]]]
) -> TestResult:
    """The entry of a sweep test from its sweeps at each amplitude (those done so far: a
    sweep may have fewer frequencies than asked for, and the last level fewer controllers)."""
    sweep = spec.sweep
    per_amplitude: list[AmplitudeSweep] = []
    checks: list[LimitCheck] = []
    for level, sweeps in levels:
        results = {s.controller: sweep_results(s) for s in sweeps}
        at = f" at {level:g} deg" if sweep["amplitudes_deg"] else ""
        for controller, result in results.items():
            for item in evaluate_limits(limits_for(spec.limits, controller), result):
                note = f"{item.note}{at}".strip() if at else item.note
                checks.append(replace(item, controller=controller, note=note))
            for run in result.runs:
                for item in run.validity():
                    if not item.passed:
                        checks.append(
                            replace(item, controller=controller, limit=f"{run.test}: {item.limit}")
                        )
        comparison = compare_results(sweeps[0], sweeps[1]) if len(sweeps) == 2 else None
        per_amplitude.append(AmplitudeSweep(level, results, comparison))
    spec_record = SweepSpec(
        tuple(sweep["freqs_hz"]),
        sweep["amplitude_deg"] if not sweep["amplitudes_deg"] else math.nan,
        sweep["offset_deg"],
        sweep["cycles"],
        method=sweep["method"],
        amplitudes_deg=tuple(sweep["amplitudes_deg"]),
    )
    if sweep["amplitudes_deg"]:
        return replace(
            head,
            sweep=spec_record,
            amplitude_map=amplitude_map(per_amplitude),
            limits=tuple(checks),
            passed=all(c.passed for c in checks),
        )
    (only,) = per_amplitude
    return replace(
        head,
        sweep=spec_record,
        controllers=only.controllers,
        comparison=only.comparison,
        limits=tuple(checks),
        passed=all(c.passed for c in checks),
    )


def limits_for(limits: tuple[Limit, ...], controller: str) -> tuple[Limit, ...]:
    """A sweep's limits for one controller: "pid.bandwidth_hz > 2" is pid's only,
    "bandwidth_hz > 2" every controller's."""
    out = []
    for limit in limits:
        scope, _, rest = limit.path.partition(".")
        if scope in ("pid", "mpid"):
            if scope == controller:
                out.append(Limit(limit.text, rest, limit.op, limit.value))
        else:
            out.append(limit)
    return tuple(out)


def tracking_error(run: Any) -> Tracking:
    """RMS and worst |reference - fin| over the run (any waveform)."""
    tel = run.telemetry
    error = tel.ref_deg - tel.pot_deg
    if len(error) == 0:
        return Tracking(math.nan, math.nan)
    return Tracking(float(np.sqrt(np.mean(error**2))), float(np.max(np.abs(error))))


def results_document(
    session: BenchSession,
    campaign: Campaign,
    entries: list[TestResult],
    *,
    aborted: str | None = None,
) -> ResultsDocument:
    """The whole results.json: identity, configuration hashes, tests, verdict."""
    from bench import __version__

    link = session.link
    assert link is not None
    ident = link.ident
    return ResultsDocument(
        software_version=__version__,
        campaign=CampaignInfo(campaign.name, campaign.description, str(campaign.path)),
        session=str(session.session_path) if session.session_path else None,
        obc=ObcInfo(
            firmware=ident.firmware_name,
            firmware_version=ident.firmware_version,
            protocol=f"{ident.proto_major}.{ident.proto_minor}",
            emulated=bool(ident.emulated),
            lockstep=link.lockstep,
        ),
        config_hash_end=f"{link.config_report.config_hash:08x}" if link.config_report else None,
        tests=tuple(entries),
        passed=all(entry.passed for entry in entries) and aborted is None,
        aborted=aborted,
    )
