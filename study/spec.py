"""Study files (TOML): parameter distributions, a sample count and seed, and campaign tests.

```toml
name = "tolerances"              # required
description = "unit-to-unit spread, paper tests"
samples = 1000                   # required, >= 1
seed = 1                         # the draws and each sample's sensor-noise seed (default 0)
params_file = "base.toml"        # optional sim-obc --params file, relative to this file
batch_size = 50                  # samples simulated together in one task (default 50)

[params]                         # any sim_obc parameter (sim_obc/params.py), dotted
"mechanics.j_fin_kg_m2" = { dist = "normal", mean = 1.5e-2, std = 1.5e-3 }
"mechanics.backlash_deg" = { dist = "uniform", low = 0.1, high = 0.4 }
"mechanics.friction_tf_nm" = { dist = "corners", values = [8.0, 12.0] }
"motor.torque_constant_nm_per_a" = { dist = "list", values = [0.024, 0.026, 0.028] }
"controller.ki_v_per_deg_s" = { dist = "uniform", low = 0.05, high = 0.2 }
"sensors.encoder_pulses_per_rev" = 500   # a fixed value for every sample

[defaults]                       # as in a campaign file
settling_band_deg = 1.0

[[test]]                         # campaign tests: square, step, sine or sweep
name = "square"
kind = "square"
controllers = ["pid", "mpid"]
amplitude_deg = 10.0
freq_hz = 0.5
cycles = 3
limits = ["rising.settling_time_s < 0.6", "falling.overshoot_pct < 10"]
```

Distributions (``dist``):

* ``normal``: ``mean``, ``std`` (>= 0); optional ``low`` / ``high`` truncate it (a draw
  outside is drawn again).
* ``uniform``: ``low`` <= ``high``.
* ``corners``: ``values`` (two or more): the corner parameters form a full factorial; sample
  ``i`` takes combination ``i mod C`` (``C`` the product of their value counts), so
  ``samples = C`` with no random parameter is a pure corner study, and a multiple of ``C``
  crosses every corner with random draws of the others.
* ``list``: ``values``: sample ``i`` takes ``values[i mod len(values)]`` (a list as long as
  ``samples`` gives each sample its own value).
* a plain value: the same for every sample.

``normal`` and ``uniform`` apply to float parameters; integer, choice (``"cos"``) and flag
parameters take ``list``, ``corners`` or a plain value. The controller gains are the
``controller.*`` parameters; a test that sets ``kp``/``ki``/``kd``/``output_limit_v``/
``feedback`` fixes that gain for its runs, so the study may not also vary it. The tests choose
the controller (``controller.kind`` is not a study parameter), the study the sensor-noise
``seed``, and all samples share ``firmware.control_rate_hz`` and ``telemetry_rate_hz``.

Draws are reproducible per sample: sample ``i`` uses its own generator seeded from
``(seed, i)``, so its parameters do not depend on ``samples`` or on the order samples run in.
Each error names ``file:line: key``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bench.campaign import TestKeyError, TestSpec, parse_test_table
from sim_obc.params import _SECTIONS, Params, ParamsError, load_params

__all__ = [
    "DISTRIBUTIONS",
    "STUDY_TEST_KINDS",
    "Distribution",
    "Study",
    "StudyError",
    "load_study",
]

DISTRIBUTIONS = ("normal", "uniform", "corners", "list", "fixed")
STUDY_TEST_KINDS = ("square", "step", "sine", "sweep")
STUDY_KEYS = {
    "name",
    "description",
    "samples",
    "seed",
    "params_file",
    "batch_size",
    "params",
    "defaults",
    "test",
}
MAX_SAMPLES = 10_000_000
MAX_BATCH = 10_000
#: Parameters every sample of a study shares (one control tick and telemetry rate per batch).
SHARED_PARAMS = ("firmware.control_rate_hz", "firmware.telemetry_rate_hz")
#: Test keys that fix a controller parameter, and the parameter.
TEST_GAIN_PARAMS = {
    "kp": "controller.kp_v_per_deg",
    "ki": "controller.ki_v_per_deg_s",
    "kd": "controller.kd_v_s_per_deg",
    "output_limit_v": "controller.output_limit_v",
    "feedback": "controller.feedback",
}


class StudyError(ValueError):
    """A study file's problem; the message reads ``FILE:LINE: KEY: what is wrong``."""


@dataclass(frozen=True)
class Distribution:
    """How one parameter varies over the samples.

    Attributes:
        key: the dotted sim_obc parameter (``mechanics.backlash_deg``).
        dist: one of :data:`DISTRIBUTIONS`.
        args: ``mean``/``std``/``low``/``high`` for ``normal``, ``low``/``high`` for
            ``uniform``.
        values: the values of ``corners``, ``list`` and ``fixed`` (one value).
        kind: the parameter's kind (``float``, ``int``, ``choice``, ``bool``).
        unit: the parameter's unit ('' if none).
    """

    key: str
    dist: str
    args: dict[str, float]
    values: tuple[Any, ...]
    kind: str
    unit: str


@dataclass(frozen=True)
class Study:
    """A parsed, validated study file."""

    name: str
    description: str
    path: Path
    text: str
    samples: int
    seed: int
    batch_size: int
    params_file: Path | None
    distributions: tuple[Distribution, ...]
    tests: tuple[TestSpec, ...]
    test_tables: tuple[dict[str, Any], ...]
    """Each test's table with the defaults merged in (for the reproduction campaign)."""

    @property
    def digest(self) -> str:
        """SHA-256 of the study file's text (and of the base parameter file's, if any)."""
        h = hashlib.sha256(self.text.encode())
        if self.params_file is not None:
            h.update(self.params_file.read_bytes())
        return h.hexdigest()

    @property
    def corner_count(self) -> int:
        """Combinations of the corner parameters (1 if none)."""
        return math.prod(len(d.values) for d in self.distributions if d.dist == "corners")

    def sample_values(self, index: int) -> dict[str, Any]:
        """The parameter values of sample ``index`` (dotted keys), and its noise ``seed``."""
        if not 0 <= index < self.samples:
            raise IndexError(f"sample {index} is not in 0..{self.samples - 1}")
        rng = np.random.Generator(
            np.random.PCG64(np.random.SeedSequence(self.seed, spawn_key=(index,)))
        )
        values: dict[str, Any] = {}
        corner = index
        for d in self.distributions:  # file order; corners as mixed-radix digits of i
            if d.dist == "fixed":
                values[d.key] = d.values[0]
            elif d.dist == "list":
                values[d.key] = d.values[index % len(d.values)]
            elif d.dist == "corners":
                corner, digit = divmod(corner, len(d.values))
                values[d.key] = d.values[digit]
            elif d.dist == "uniform":
                values[d.key] = float(rng.uniform(d.args["low"], d.args["high"]))
            else:  # normal, optionally truncated
                lo = d.args.get("low", -math.inf)
                hi = d.args.get("high", math.inf)
                for _ in range(10_000):
                    draw = float(rng.normal(d.args["mean"], d.args["std"]))
                    if lo <= draw <= hi:
                        break
                values[d.key] = draw
        values["seed"] = int(
            np.random.SeedSequence(self.seed, spawn_key=(index, 1)).generate_state(1)[0]
        )
        return values

    def sample_params(self, index: int, overrides: dict[str, Any] | None = None) -> Params:
        """Sample ``index``'s :class:`Params` (base file, draws, seed, then ``overrides``).

        Raises:
            ParamsError: a drawn value outside its parameter's range (the sample fails).
        """
        return load_params(self.params_file, {**self.sample_values(index), **(overrides or {})})


def _param_meta(key: str) -> tuple[str, str] | None:
    """(kind, unit) of a dotted sim_obc parameter, or None if there is no such parameter."""
    section, _, name = key.partition(".")
    cls = _SECTIONS.get(section)
    if cls is None:
        return None
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        if f.name == name:
            return str(f.metadata["kind"]), str(f.metadata["unit"])
    return None


def _flatten_params(data: dict[str, Any], prefix: str, out: dict[str, Any]) -> None:
    for key, value in data.items():
        dotted = f"{prefix}{key}"
        if isinstance(value, dict) and "dist" not in value:
            _flatten_params(value, dotted + ".", out)
        else:
            out[dotted] = value


def _line_of(text: str, section: str | None, key: str, index: int | None = None) -> int:
    """1-based line of ``key =`` in ``[section]`` (and its ``[section.sub]`` tables), in the
    ``index``-th ``[[section]]`` with ``index``, at top level for ``section=None``; the
    section's first line if the key is not found there."""
    header_re = re.compile(r"^\s*\[\[?\s*([^\]]+?)\s*\]\]?")
    leaf = key.rpartition(".")[2]
    key_re = re.compile(
        rf"^\s*(?:{re.escape(key)}|\"{re.escape(key)}\"|'{re.escape(key)}'|{re.escape(leaf)})\s*="
    )
    current: str | None = None
    array_seen = -1
    first_in_scope = 0
    for number, line in enumerate(text.splitlines(), start=1):
        header = header_re.match(line)
        if header:
            current = header.group(1)
            if line.lstrip().startswith("[[") and current == section:
                array_seen += 1
            in_scope = False
        if section is None:
            in_scope = current is None
        elif index is not None:
            in_scope = current == section and array_seen == index
        else:
            in_scope = current is not None and (
                current == section or current.startswith(section + ".")
            )
        if in_scope:
            if not first_in_scope:
                first_in_scope = number
            if key_re.match(line):
                return number
    return first_in_scope or 1


def _number(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return float(value) if math.isfinite(value) else None


def _check_value(key: str, value: Any, params_file: Path | None) -> Any:
    """The value as load_params would take it for ``key``; ParamsError if it would not."""
    params = load_params(params_file, {key: value})
    section, _, name = key.partition(".")
    return getattr(getattr(params, section), name)


def _parse_distribution(
    key: str, raw: Any, params_file: Path | None
) -> tuple[Distribution, str | None]:
    """(distribution, sub-key at fault or None); raises ValueError with the message."""
    meta = _param_meta(key)
    if meta is None:
        sections = ", ".join(_SECTIONS)
        raise ValueError(f"no such sim_obc parameter (sections: {sections}; see sim_obc/params.py)")
    kind, unit = meta
    unit_text = f" {unit}" if unit else ""
    if not isinstance(raw, dict):
        return Distribution(
            key, "fixed", {}, (_check_value(key, raw, params_file),), kind, unit
        ), None
    dist = raw.get("dist")
    if dist not in ("normal", "uniform", "corners", "list"):
        raise ValueError(f"dist must be normal, uniform, corners or list; got {dist!r}")
    allowed = {
        "normal": {"dist", "mean", "std", "low", "high"},
        "uniform": {"dist", "low", "high"},
        "corners": {"dist", "values"},
        "list": {"dist", "values"},
    }[dist]
    unknown = sorted(set(raw) - allowed)
    if unknown:
        raise ValueError(
            f"{dist}: unknown key(s) {', '.join(unknown)} (expected {', '.join(sorted(allowed))})"
        )
    if dist in ("normal", "uniform"):
        if kind != "float":
            raise ValueError(
                f"{dist} needs a float parameter; this one is {kind}: use list, corners or a value"
            )
        required = ("mean", "std") if dist == "normal" else ("low", "high")
        args: dict[str, float] = {}
        for name in sorted(set(raw) - {"dist"}):
            number = _number(raw[name])
            if number is None:
                raise ValueError(
                    f"{dist}: {name} must be a finite number{unit_text}; got {raw[name]!r}"
                )
            args[name] = number
        missing = [name for name in required if name not in args]
        if missing:
            raise ValueError(f"{dist}: missing {', '.join(missing)}{unit_text}")
        if dist == "normal" and args["std"] < 0:
            raise ValueError(f"normal: std must be >= 0{unit_text}; got {args['std']!r}")
        low, high = args.get("low", -math.inf), args.get("high", math.inf)
        if low > high:
            raise ValueError(f"{dist}: low {low!r} is above high {high!r}{unit_text}")
        if dist == "normal" and not low <= args["mean"] <= high:
            raise ValueError(f"normal: mean {args['mean']!r} is outside [low, high]{unit_text}")
        for name in ("low", "high", "mean"):
            if name in args:
                try:
                    _check_value(key, args[name], params_file)
                except ParamsError as error:
                    raise ValueError(f"{dist}: {name}: {error}") from None
        return Distribution(key, dist, args, (), kind, unit), None
    values = raw.get("values")
    if not isinstance(values, list) or len(values) < (2 if dist == "corners" else 1):
        least = "two" if dist == "corners" else "one"
        raise ValueError(
            f"{dist}: values must be a list of at least {least} value(s); got {values!r}"
        )
    checked = []
    for value in values:
        try:
            checked.append(_check_value(key, value, params_file))
        except ParamsError as error:
            raise ValueError(f"{dist}: values: {error}") from None
    return Distribution(key, dist, {}, tuple(checked), kind, unit), None


def load_study(path: Path) -> Study:
    """Parse and validate a study file; StudyError names ``file:line: key``."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as error:
        raise StudyError(f"{path}: cannot read study file: {error}") from error
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise StudyError(f"{path}: not valid TOML: {error}") from error

    def fail(section: str | None, key: str, message: str, index: int | None = None) -> StudyError:
        return StudyError(f"{path}:{_line_of(text, section, key, index)}: {key}: {message}")

    for key in data:
        if key not in STUDY_KEYS:
            raise fail(None, key, f"unknown key (expected {', '.join(sorted(STUDY_KEYS))})")
    name = data.get("name")
    if not isinstance(name, str) or not name.strip():
        raise fail(None, "name", "the study needs a name (a non-empty string)")
    if not re.fullmatch(r"[\w.-]+", name):
        raise fail(None, "name", f"use letters, digits, '.', '-' and '_' only; got {name!r}")
    description = data.get("description", "")
    if not isinstance(description, str):
        raise fail(None, "description", f"must be a string; got {description!r}")
    samples = data.get("samples")
    if isinstance(samples, bool) or not isinstance(samples, int) or not 1 <= samples <= MAX_SAMPLES:
        raise fail(None, "samples", f"must be an integer within 1..{MAX_SAMPLES}; got {samples!r}")
    seed = data.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise fail(None, "seed", f"must be a non-negative integer; got {seed!r}")
    batch_size = data.get("batch_size", 50)
    if (
        isinstance(batch_size, bool)
        or not isinstance(batch_size, int)
        or not 1 <= batch_size <= MAX_BATCH
    ):
        raise fail(
            None, "batch_size", f"must be an integer within 1..{MAX_BATCH}; got {batch_size!r}"
        )
    params_file: Path | None = None
    if "params_file" in data:
        raw_file = data["params_file"]
        if not isinstance(raw_file, str) or not raw_file:
            raise fail(None, "params_file", f"must be a path (a string); got {raw_file!r}")
        params_file = (path.parent / raw_file).resolve()
        try:
            load_params(params_file)
        except ParamsError as error:
            raise fail(None, "params_file", str(error)) from None

    # the tests, exactly as a campaign's
    defaults = data.get("defaults", {})
    if not isinstance(defaults, dict):
        raise fail(None, "defaults", "must be a table")
    tests_data = data.get("test")
    if not isinstance(tests_data, list) or not tests_data:
        raise fail(None, "test", "the study needs at least one [[test]] table")
    tests: list[TestSpec] = []
    tables: list[dict[str, Any]] = []
    gain_keys: dict[str, tuple[int, str]] = {}
    seen: set[str] = set()
    for index, raw in enumerate(tests_data):
        if not isinstance(raw, dict):
            raise fail(None, "test", f"must be [[test]] tables; entry {index + 1} is {raw!r}")
        merged = {**defaults, **raw}

        def test_fail(key: str, message: str, _i: int = index, _raw: dict = raw) -> StudyError:
            if key in _raw or key not in defaults:
                return fail("test", key, message, _i)
            return fail("defaults", key, message)

        if merged.get("kind") not in STUDY_TEST_KINDS:
            raise test_fail(
                "kind",
                f"a study runs {', '.join(STUDY_TEST_KINDS)} tests; got {merged.get('kind')!r}",
            )
        try:
            spec = parse_test_table(merged, index, _line_of(text, "test", "kind", index))
        except TestKeyError as problem:
            raise test_fail(problem.key, problem.message) from None
        if spec.repetitions != 1:
            raise test_fail("repetitions", "a study repeats by samples: leave repetitions at 1")
        if not re.fullmatch(r"[\w.-]+", spec.name) or "." in spec.name:
            raise test_fail("name", f"use letters, digits, '-' and '_' only; got {spec.name!r}")
        if spec.name in seen:
            raise test_fail("name", f"duplicate test name {spec.name!r}")
        seen.add(spec.name)
        for gain in spec.gains:
            if gain in TEST_GAIN_PARAMS:
                gain_keys.setdefault(TEST_GAIN_PARAMS[gain], (index, gain))
        tests.append(spec)
        tables.append(merged)

    # the distributions
    params_raw = data.get("params", {})
    if not isinstance(params_raw, dict):
        raise fail(None, "params", "must be a table of sim_obc parameters")
    flat: dict[str, Any] = {}
    _flatten_params(params_raw, "", flat)
    distributions: list[Distribution] = []
    for key, raw in flat.items():
        if key == "seed":
            raise fail("params", key, "the study sets each sample's noise seed (from seed)")
        if key == "controller.kind":
            raise fail("params", key, "the tests choose the controller (controller/controllers)")
        if key in gain_keys:
            index, gain = gain_keys[key]
            raise fail(
                "params",
                key,
                f"test {tests[index].name!r} sets {gain}, which fixes this parameter for its runs",
            )
        try:
            dist, _ = _parse_distribution(key, raw, params_file)
        except (ValueError, ParamsError) as error:
            text_error = str(error)
            if isinstance(error, ParamsError) and text_error.startswith(f"{key}: "):
                text_error = text_error[len(key) + 2 :]
            raise fail("params", key, text_error) from None
        if key in SHARED_PARAMS and dist.dist != "fixed":
            raise fail("params", key, "all samples share this rate: give one value")
        distributions.append(dist)
    study = Study(
        name=name,
        description=description,
        path=path,
        text=text,
        samples=samples,
        seed=seed,
        batch_size=batch_size,
        params_file=params_file,
        distributions=tuple(distributions),
        tests=tuple(tests),
        test_tables=tuple(tables),
    )
    # the nominal sample must be a valid configuration (e.g. end stops beyond the command limit)
    try:
        nominal = {
            d.key: d.values[0] if d.values else d.args.get("mean", d.args.get("low"))
            for d in distributions
        }
        load_params(params_file, nominal)
    except ParamsError as error:
        raise fail(
            "params", error.key, f"the first values of the study are inconsistent: {error}"
        ) from None
    return study
