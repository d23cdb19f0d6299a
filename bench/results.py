"""The results model: what a campaign measured, typed from the analysis to ``results.json`` and
back (the report, the terminal UI, JUnit XML and CI jobs all read it through this module).

A results document (``ResultsDocument``) holds the OBC's identity, the campaign, and one
``TestResult`` per test run (per controller and repetition): the run's summary (``RunRecord``),
the metrics of the fin (potentiometer) and of the motor side (encoder), the limit checks
(``LimitCheck``) and the verdict. Every value keeps its type until it is written:
``to_json()`` is the one conversion to JSON (non-finite floats become ``null``), ``from_json``
the one way back (``null`` floats become ``nan``), with errors naming the path of the value at
fault. The JSON Schema of the document is generated from these classes
(``results_schema()``) and published as ``bench/results.schema.json``.

Versions: ``RESULTS_VERSION`` is written in every document. Documents without one were written
before this model (version 1, the same layout without the newer optional fields) and are read;
a newer version is refused with a message naming it.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, fields, is_dataclass
from pathlib import Path
from typing import Any, Literal, TypeVar, Union, get_args, get_origin

import numpy as np

from bench.analysis import (
    AnalysisSettings,
    MetricStats,
    SineResponse,
    StepMetrics,
    SweepSummary,
)
from bench.errors import ResultsFormatError
from bench.inputs import MAX_RESULTS_BYTES, InputTooLarge, read_capped

RESULTS_VERSION = 2
SCHEMA_PATH = Path(__file__).with_name("results.schema.json")
SIGNALS = ("fin", "motor_side")
STEP_FIELDS = (
    "rise_time_s",
    "settling_time_s",
    "overshoot_pct",
    "peak_time_s",
    "steady_state_error_deg",
    "peak_rate_deg_s",
)

T = TypeVar("T")


# ---------------------------------------------------------------------------- the codec


def to_json(value: Any) -> Any:
    """``value`` as JSON types: dataclasses by their field names (a field that is None and
    whose default is None left out), tuples as lists, numpy scalars as numbers, nan and
    infinities as None."""
    if is_dataclass(value) and not isinstance(value, type):
        out = {}
        for f in fields(value):
            item = getattr(value, f.name)
            if item is None and f.default is None:  # left out: reading it back gives None
                continue
            out[f.name] = to_json(item)
        extra = getattr(value, "json_extra", None)
        if callable(extra):
            out.update(extra())
        return out
    if isinstance(value, bool | np.bool_):
        return bool(value)
    if isinstance(value, int | np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        number = float(value)
        return number if math.isfinite(number) else None
    if isinstance(value, tuple | list | np.ndarray):
        return [to_json(v) for v in value]
    if isinstance(value, Mapping):
        return {str(k): to_json(v) for k, v in value.items()}
    return value


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def from_json(kind: Any, data: Any, where: str = "") -> Any:
    """``data`` (JSON types) as a value of type ``kind``; ResultsFormatError naming ``where``."""
    origin = get_origin(kind)
    if kind is Any:
        return data
    if origin in (Union, types.UnionType):
        options = get_args(kind)
        if data is None and type(None) in options:
            return None
        errors = []
        for option in options:
            if option is type(None):
                continue
            try:
                return from_json(option, data, where)
            except ResultsFormatError as error:
                errors.append(str(error))
        raise ResultsFormatError(
            errors[0] if len(errors) == 1 else f"{where}: {data!r} fits none of {kind}"
        )
    if origin is Literal:
        if data not in get_args(kind):
            raise _wrong(where, f"one of {', '.join(map(repr, get_args(kind)))}", data)
        return data
    if kind is float:
        if data is None:
            return math.nan
        if isinstance(data, bool) or not isinstance(data, int | float):
            raise _wrong(where, "a number", data)
        return float(data)
    if kind is bool:
        if not isinstance(data, bool):
            raise _wrong(where, "true or false", data)
        return data
    if kind is int:
        if isinstance(data, bool) or not isinstance(data, int):
            if isinstance(data, float) and data.is_integer():
                return int(data)
            raise _wrong(where, "an integer", data)
        return data
    if kind is str:
        if not isinstance(data, str):
            raise _wrong(where, "a string", data)
        return data
    if origin in (tuple, list):
        if not isinstance(data, list):
            raise _wrong(where, "a list", data)
        args = get_args(kind)
        if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
            return tuple(from_json(args[0], v, f"{where}[{i}]") for i, v in enumerate(data))
        if origin is tuple:
            if len(data) != len(args):
                raise _wrong(where, f"a list of {len(args)}", data)
            return tuple(
                from_json(a, v, f"{where}[{i}]")
                for i, (a, v) in enumerate(zip(args, data, strict=True))
            )
        return [from_json(args[0], v, f"{where}[{i}]") for i, v in enumerate(data)]
    if origin is dict:
        if not isinstance(data, dict):
            raise _wrong(where, "an object", data)
        value_kind = get_args(kind)[1]
        return {str(k): from_json(value_kind, v, f"{where}.{k}") for k, v in data.items()}
    if isinstance(kind, type) and is_dataclass(kind):
        decode = getattr(kind, "from_json_data", None)
        if decode is not None:
            return decode(data, where)
        return _dataclass_from_json(kind, data, where)
    raise TypeError(f"from_json: no rule for {kind!r}")


def _dataclass_from_json(kind: type[T], data: Any, where: str) -> T:
    if not isinstance(data, dict):
        raise _wrong(where, f"an object ({kind.__name__})", data)
    hints = _hints(kind)
    values = {}
    for f in fields(kind):  # type: ignore[arg-type]
        if not f.init:
            continue
        path = f"{where}.{f.name}" if where else f.name
        if f.name in data:
            values[f.name] = from_json(hints[f.name], data[f.name], path)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            if _optional(hints[f.name]):
                values[f.name] = None
            else:
                raise ResultsFormatError(f"{path}: missing")
    return kind(**values)


def _optional(kind: Any) -> bool:
    return get_origin(kind) in (Union, types.UnionType) and type(None) in get_args(kind)


def _wrong(where: str, expected: str, got: Any) -> ResultsFormatError:
    shown = repr(got)
    if len(shown) > 60:
        shown = shown[:57] + "..."
    return ResultsFormatError(f"{where or 'document'}: expected {expected}, got {shown}")


# ---------------------------------------------------------------------------- runs


@dataclass(frozen=True)
class Gains:
    kp_v_per_deg: float
    ki_v_per_deg_s: float
    kd_v_s_per_deg: float


@dataclass(frozen=True)
class FaultRecord:
    """An OBC fault during a run (code by name, or ``unknown N`` from a newer OBC)."""

    tick: int
    code: str
    detail: int


@dataclass(frozen=True)
class RestRecord:
    """How the fin was brought back to rest after the run, before DISARM."""

    from_deg: float
    duration_s: float
    settled: bool
    fin_deg_at_disarm: float


@dataclass(frozen=True)
class RunRecord:
    """One streamed run: what was sent, what came back, and whether the run itself was valid."""

    test: str
    waveform: dict[str, Any]
    controller: str
    gains: Gains
    feedback: str
    config_hash: str
    start_tick: int
    end_tick: int
    duration_s: float
    setpoints_sent: int
    samples: int
    telemetry_frames_expected: int
    telemetry_frames_missing: int
    reference_echo_mismatches: int
    late_setpoints: int
    faults: tuple[FaultRecord, ...] = ()
    max_setpoint_lead_ms: float = math.nan
    return_to_rest: RestRecord | None = None
    telemetry_profile: str = "standard"  # or "full-rate": the rate the analysis had

    def validity(self) -> tuple[LimitCheck, ...]:
        """Checks every run must pass: no OBC fault, every setpoint applied at its stamped
        tick, no telemetry lost, the echoed reference equal to what was sent."""
        checks = (
            ("no OBC fault", len(self.faults)),
            ("no late setpoint", self.late_setpoints),
            ("no telemetry frame missing", self.telemetry_frames_missing),
            ("echoed reference = setpoints sent", self.reference_echo_mismatches),
        )
        return tuple(
            LimitCheck(name, float(count), count == 0, "run validity") for name, count in checks
        )


@dataclass(frozen=True)
class LimitCheck:
    """One pass/fail check: a campaign limit (``PATH OP VALUE``) or a run-validity rule."""

    limit: str
    value: float | None  # the worst value checked (None: undefined, which fails)
    passed: bool
    note: str = ""
    controller: str | None = None


# ---------------------------------------------------------------------------- metrics


@dataclass(frozen=True)
class DirectionStats:
    """Per-metric statistics over the edges of one direction."""

    rise_time_s: MetricStats
    settling_time_s: MetricStats
    overshoot_pct: MetricStats
    peak_time_s: MetricStats
    steady_state_error_deg: MetricStats
    peak_rate_deg_s: MetricStats


@dataclass(frozen=True)
class DirectionResult:
    """The rising or the falling edges of a square-wave test: each metric's mean over the edges
    where it is defined, the statistics, and every edge."""

    n_edges: int
    rise_time_s: float
    settling_time_s: float
    overshoot_pct: float
    peak_time_s: float
    steady_state_error_deg: float
    peak_rate_deg_s: float
    stats: DirectionStats
    edges: tuple[StepMetrics, ...]

    @classmethod
    def of(cls, summary: Any) -> DirectionResult:
        """From an ``analysis.DirectionSummary``."""
        stats = {name: getattr(summary, name) for name in STEP_FIELDS}
        return cls(
            n_edges=summary.n_edges,
            **{name: value.mean for name, value in stats.items()},
            stats=DirectionStats(**stats),
            edges=tuple(summary.edges),
        )


@dataclass(frozen=True)
class SquareResult:
    """A square-wave test, per edge direction (``analysis.square_wave_metrics``)."""

    n_edges: int
    rising: DirectionResult
    falling: DirectionResult

    @classmethod
    def of(cls, metrics: Any) -> SquareResult:
        """From an ``analysis.SquareWaveMetrics``."""
        return cls(
            len(metrics.edges),
            DirectionResult.of(metrics.rising),
            DirectionResult.of(metrics.falling),
        )


@dataclass(frozen=True)
class Tracking:
    """|reference - fin| over the run (any waveform)."""

    rms_error_deg: float
    max_abs_error_deg: float


SignalResult = SquareResult | StepMetrics | SineResponse
SIGNAL_KINDS: dict[str, type] = {"square": SquareResult, "step": StepMetrics, "sine": SineResponse}


# ---------------------------------------------------------------------------- sweeps


@dataclass(frozen=True)
class SweepSpec:
    freqs_hz: tuple[float, ...]
    amplitude_deg: float
    offset_deg: float
    cycles: int
    method: str = "stepped"  # stepped (one sine per frequency), chirp or multisine
    amplitudes_deg: tuple[float, ...] = ()  # an amplitude map: the sweep at each (else empty)


@dataclass(frozen=True)
class SweepResult:
    """One controller's frequency response (``analysis.summarise_sweep``) and its runs."""

    controller: str
    config_hash: str
    gains: Gains
    bandwidth_hz: float
    bandwidth_is_lower_bound: bool
    phase_90_hz: float
    peak_mag_db: float
    first_rate_limited_hz: float
    fin: SweepSummary
    motor_side: SweepSummary
    runs: tuple[RunRecord, ...]
    method: str = "stepped"  # stepped, chirp or multisine
    obc_time_s: float = math.nan  # OBC time the sweep took (rests and arming included)
    amplitude_deg: float = math.nan
    fin_peak_rate_deg_s: float = math.nan  # the fin's fastest over the analysed windows


@dataclass(frozen=True)
class SweepComparisonResult:
    """Controller ``b`` against controller ``a`` (``analysis.compare_sweeps``): deltas b - a."""

    a: str
    b: str
    freq_hz: tuple[float, ...]
    mag_db_a: tuple[float, ...]
    mag_db_b: tuple[float, ...]
    delta_mag_db: tuple[float, ...]
    phase_deg_a: tuple[float, ...]
    phase_deg_b: tuple[float, ...]
    delta_phase_deg: tuple[float, ...]
    delta_bandwidth_hz: float
    delta_phase_90_hz: float
    delta_peak_mag_db: float
    freq_only_in_a_hz: tuple[float, ...]
    freq_only_in_b_hz: tuple[float, ...]

    @classmethod
    def of(cls, a: str, b: str, comparison: Any) -> SweepComparisonResult:
        """From an ``analysis.SweepComparison`` of sweep ``b`` against ``a``."""
        names = [f.name for f in fields(cls) if f.name not in ("a", "b")]
        return cls(a=a, b=b, **{name: getattr(comparison, name) for name in names})


@dataclass(frozen=True)
class AmplitudeSweep:
    """The sweep of every controller at one amplitude of an amplitude map."""

    amplitude_deg: float
    controllers: dict[str, SweepResult]
    comparison: SweepComparisonResult | None = None


@dataclass(frozen=True)
class AmplitudeMap:
    """A sweep repeated at several amplitudes: the response against frequency and amplitude,
    the fin's rate-limit boundary and the -3 dB bandwidth per amplitude."""

    amplitudes_deg: tuple[float, ...]
    sweeps: tuple[AmplitudeSweep, ...]
    """One per amplitude, in the order of ``amplitudes_deg``."""
    bandwidth_hz: dict[str, tuple[float, ...]]
    """Per controller, per amplitude (``nan``: above the sweep, see the flags, or already
    below -3 dB at the lowest frequency)."""
    bandwidth_is_lower_bound: dict[str, tuple[bool, ...]]
    fin_peak_rate_deg_s: float
    """The fin's fastest measured over the whole map (its rate limit where a point is
    rate-limited; else a lower bound of it), deg/s."""
    rate_limit_boundary_hz: tuple[float, ...]
    """Per amplitude, where ``amplitude x 2 pi f`` reaches ``fin_peak_rate_deg_s``, Hz."""
    mpid_wider_at_deg: tuple[float, ...]
    """The amplitudes at which the modified PID's bandwidth is wider than the PID's."""
    undecided_at_deg: tuple[float, ...]
    """The amplitudes at which the sweep cannot tell (both bandwidths above it, or one it
    cannot place)."""
    bandwidth_statement: str
    """The comparison in words (what the report says)."""


# ---------------------------------------------------------------------------- tests and documents


@dataclass(frozen=True)
class TestResult:
    """One test entry of results.json: a test, for one controller (a sweep: both) and one
    repetition."""

    __test__ = False  # not a pytest test class

    name: str
    kind: str
    repetition: int
    settings: AnalysisSettings
    passed: bool
    limits: tuple[LimitCheck, ...] = ()
    controller: str | None = None
    run: RunRecord | None = None
    fin: SignalResult | None = None
    motor_side: SignalResult | None = None
    tracking: Tracking | None = None
    sweep: SweepSpec | None = None
    controllers: dict[str, SweepResult] | None = None
    comparison: SweepComparisonResult | None = None
    error: str | None = None
    amplitude_map: AmplitudeMap | None = None

    @classmethod
    def from_json_data(cls, data: Any, where: str) -> TestResult:
        if not isinstance(data, dict):
            raise _wrong(where, "an object (a test)", data)
        data = _upgrade_v1_test(data)
        signal_kind = SIGNAL_KINDS.get(str(data.get("kind")))
        plain = {k: v for k, v in data.items() if k not in SIGNALS}
        test = _dataclass_from_json(cls, plain, where)
        signals = {}
        for name in SIGNALS:
            if data.get(name) is not None and signal_kind is not None:
                signals[name] = from_json(signal_kind, data[name], f"{where}.{name}")
        return dataclasses.replace(test, **signals)

    def signal(self, name: str = "fin") -> SignalResult | None:
        return self.fin if name == "fin" else self.motor_side


@dataclass(frozen=True)
class CampaignInfo:
    name: str
    description: str
    path: str


@dataclass(frozen=True)
class ObcInfo:
    firmware: str
    firmware_version: str
    protocol: str
    emulated: bool | None  # None: not recorded (a version-1 document from an early writer)
    lockstep: bool


@dataclass(frozen=True)
class ResultsDocument:
    """The whole of results.json."""

    software_version: str
    campaign: CampaignInfo
    session: str | None
    obc: ObcInfo
    config_hash_end: str | None
    tests: tuple[TestResult, ...]
    passed: bool
    aborted: str | None = None
    results_version: int = RESULTS_VERSION

    def to_json(self) -> dict[str, Any]:
        out = to_json(self)
        out["results_version"] = self.results_version
        out.setdefault("session", None)
        out.setdefault("config_hash_end", None)
        return out

    def dumps(self) -> str:
        return json.dumps(self.to_json(), indent=2, allow_nan=False) + "\n"

    def write(self, path: Path) -> None:
        """Write atomically (a reader never sees half a file)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        temporary.write_text(self.dumps(), encoding="utf-8")
        os.replace(temporary, path)

    @classmethod
    def from_json(cls, data: Any, source: str = "results.json") -> ResultsDocument:
        if not isinstance(data, dict):
            raise ResultsFormatError(f"{source}: expected a JSON object at the top level")
        version = data.get("results_version", 1)
        if isinstance(version, bool) or not isinstance(version, int) or version < 1:
            raise ResultsFormatError(f"{source}: results_version {version!r} is not a version")
        if version > RESULTS_VERSION:
            raise ResultsFormatError(
                f"{source}: results_version {version} was written by a newer afc-bench; this "
                f"one reads versions 1 to {RESULTS_VERSION}"
            )
        if not isinstance(data.get("tests"), list):
            raise ResultsFormatError(f"{source}: malformed results: no 'tests' list")
        if version == 1:
            data = _upgrade_v1_document(data)
        try:
            document = _dataclass_from_json(cls, {**data, "results_version": version}, "")
        except ResultsFormatError as error:
            raise ResultsFormatError(f"{source}: {error}") from None
        return document

    @classmethod
    def load(cls, path: Path) -> ResultsDocument:
        """Read results.json; UsageError naming the path and the problem."""
        try:
            text = read_capped(path, MAX_RESULTS_BYTES, "results document").decode("utf-8")
        except InputTooLarge as error:
            raise ResultsFormatError(f"{path}: {error}") from None
        except FileNotFoundError:
            raise ResultsFormatError(
                f"{path}: no results.json (a report needs the results of bench run, bench sweep "
                "or bench square)"
            ) from None
        except (OSError, UnicodeDecodeError) as error:
            raise ResultsFormatError(f"{path}: cannot read results: {error}") from error
        try:
            data = json.loads(text)
        except json.JSONDecodeError as error:
            raise ResultsFormatError(
                f"{path}: not valid JSON: {error.msg} at line {error.lineno} column {error.colno}"
            ) from None
        except RecursionError:
            raise ResultsFormatError(f"{path}: nested too deeply to be a results file") from None
        return cls.from_json(data, str(path))


def _upgrade_v1_document(data: dict[str, Any]) -> dict[str, Any]:
    """Version 1 predates the model: what an early writer left out is filled in as unknown."""
    data = dict(data)
    data.setdefault("software_version", "")
    campaign: dict[str, Any] = data["campaign"] if isinstance(data.get("campaign"), dict) else {}
    data["campaign"] = {"name": "", "description": "", "path": "", **campaign}
    obc: dict[str, Any] = data["obc"] if isinstance(data.get("obc"), dict) else {}
    if "version" in obc and "firmware_version" not in obc:
        obc = {**obc, "firmware_version": obc["version"]}
    data["obc"] = {
        "firmware": "unknown",
        "firmware_version": "",
        "protocol": "",
        "emulated": None,
        "lockstep": False,
        **{k: v for k, v in obc.items() if k != "version"},
    }
    data.setdefault("session", None)
    data.setdefault("config_hash_end", None)
    tests = [_upgrade_v1_test(t) if isinstance(t, dict) else t for t in data["tests"]]
    data["tests"] = tests
    data.setdefault("passed", all(isinstance(t, dict) and t.get("passed") is True for t in tests))
    return data


def _upgrade_v1_test(data: dict[str, Any]) -> dict[str, Any]:
    """Early version-1 entries: a single test's run summary as the entry itself, its name under
    ``test``; the defaults of the fields added since."""
    if "name" not in data and isinstance(data.get("test"), str):
        data = {**data, "name": data["test"]}
    if "run" not in data and "start_tick" in data:
        run = {k: data[k] for k in _run_keys() if k in data}
        data = {k: v for k, v in data.items() if k not in run or k in ("controller",)}
        data["run"] = run
    data.setdefault("repetition", 1)
    data.setdefault("limits", [])
    if "settings" not in data:
        data["settings"] = to_json(AnalysisSettings())
    if "passed" not in data:
        data["passed"] = "error" not in data and all(
            isinstance(item, dict) and item.get("passed") for item in data["limits"]
        )
    if "kind" not in data and isinstance(data.get("run"), dict):
        waveform = data["run"].get("waveform")
        if isinstance(waveform, dict) and isinstance(waveform.get("kind"), str):
            data["kind"] = waveform["kind"]
    return data


def _run_keys() -> tuple[str, ...]:
    return tuple(f.name for f in fields(RunRecord))


# ---------------------------------------------------------------------------- the schema


def results_schema() -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of a results document, from the classes above."""
    definitions: dict[str, Any] = {}
    root = _schema_of(ResultsDocument, definitions)
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "$id": "https://afc-bench.invalid/results.schema.json",
        "title": "afc-bench results.json",
        "description": "What an afc-bench campaign measured: the OBC's identity, the campaign, "
        "one entry per test run (per controller and repetition) with its run summary, metrics, "
        "limit checks and verdict. Numbers that are not defined (nan) are null. Generated from "
        "bench/results.py (python -m bench.results).",
        **root,
        "$defs": definitions,
    }


def _schema_of(kind: Any, definitions: dict[str, Any]) -> dict[str, Any]:
    origin = get_origin(kind)
    if kind is Any:
        return {}
    if origin in (Union, types.UnionType):
        options = [a for a in get_args(kind) if a is not type(None)]
        schemas = [_schema_of(a, definitions) for a in options]
        if type(None) in get_args(kind):
            schemas.append({"type": "null"})
        return schemas[0] if len(schemas) == 1 else {"anyOf": schemas}
    if origin is Literal:
        return {"enum": list(get_args(kind))}
    if kind is float:
        return {"type": ["number", "null"]}  # null: not defined (nan)
    if kind is bool:
        return {"type": "boolean"}
    if kind is int:
        return {"type": "integer"}
    if kind is str:
        return {"type": "string"}
    if origin in (tuple, list):
        args = get_args(kind)
        if origin is tuple and not (len(args) == 2 and args[1] is Ellipsis):
            return {
                "type": "array",
                "prefixItems": [_schema_of(a, definitions) for a in args],
                "minItems": len(args),
                "maxItems": len(args),
            }
        return {"type": "array", "items": _schema_of(args[0], definitions)}
    if origin is dict:
        return {
            "type": "object",
            "additionalProperties": _schema_of(get_args(kind)[1], definitions),
        }
    if isinstance(kind, type) and is_dataclass(kind):
        name = kind.__name__
        if name not in definitions:
            definitions[name] = {}  # placeholder against recursion
            hints = _hints(kind)
            properties = {}
            required = []
            for f in fields(kind):
                schema = _schema_of(hints[f.name], definitions)
                if kind is TestResult and f.name in SIGNALS:
                    schema = {"anyOf": [_schema_of(k, definitions) for k in SIGNAL_KINDS.values()]}
                properties[f.name] = schema
                if (
                    f.default is dataclasses.MISSING
                    and f.default_factory is dataclasses.MISSING
                    and not _optional(hints[f.name])
                ):
                    required.append(f.name)
            if kind is ResultsDocument:
                required.append("results_version")
            definition: dict[str, Any] = {"type": "object", "properties": properties}
            if required:
                definition["required"] = required
            doc = (kind.__doc__ or "").strip().split("\n\n")[0]
            if doc and not doc.startswith(f"{name}("):
                definition["description"] = " ".join(doc.split())
            definitions[name] = definition
        return {"$ref": f"#/$defs/{name}"}
    raise TypeError(f"no schema for {kind!r}")


def write_schema(path: Path = SCHEMA_PATH) -> None:
    path.write_text(json.dumps(results_schema(), indent=2) + "\n", encoding="utf-8")


if __name__ == "__main__":  # python -m bench.results: regenerate the published schema
    write_schema()
    print(SCHEMA_PATH)
