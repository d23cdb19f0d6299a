"""Setpoint waveforms the bench streams to the OBC (at 500 Hz), and their limit check.

Each waveform is a frozen dataclass with ``duration_s`` and a vectorised
``sample(t_s) -> ref_deg`` defined for ``0 <= t_s <= duration_s`` (fin angle in degrees),
``sample_times_s(rate)`` (the stream's instants, covering ``[0, duration_s)``), ``final_deg()``,
``to_dict()`` for the session metadata (``parse_waveform(**w.to_dict())`` rebuilds ``w``),
``peak_abs_deg()`` and ``max_rate_deg_s()``. :func:`check_limits` is meant to run before
anything is sent; :func:`parse_waveform` builds a waveform from a name and keyword parameters
(CLI, campaign files).

Segment boundaries (square-wave edges, staircase steps) belong to the segment that starts
there; they are located with a 1e-9 tolerance (in periods or dwells) so that a sample time
such as ``k / 500`` that lands on a boundary up to float rounding is not put a sample early.

Invalid parameters raise :class:`bench.errors.UsageError` (a ValueError) naming the waveform,
the parameter and its unit, e.g. "sine: freq_hz must be positive (in Hz), got -1.0".
"""

from __future__ import annotations

import csv
import math
import os
from abc import ABC, abstractmethod
from collections.abc import Iterable, Mapping
from dataclasses import MISSING, dataclass, field, fields
from typing import Any, ClassVar, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

import protocol as p
from bench.errors import ProfileFormatError, SetpointLimitError, UsageError
from bench.inputs import MAX_PROFILE_BYTES, too_large
from protocol.messages import MDEG_PER_DEG, deg_to_mdeg

__all__ = [
    "Chirp",
    "CustomProfile",
    "Multisine",
    "PeriodicChirp",
    "ProfileFormatError",
    "Ramp",
    "SetpointLimitError",
    "Sine",
    "Square",
    "Staircase",
    "Step",
    "Waveform",
    "check_limits",
    "parse_waveform",
]

FloatArray = NDArray[np.float64]

#: Slack on every limit comparison (deg, deg/s), so that float rounding of a waveform that
#: touches the limit exactly (offset 3.3 + amplitude 6.7) does not trip it.
LIMIT_TOL = 1e-9

#: The setpoint's resolution on the wire (SETPOINT ``ref_mdeg``), deg.
SETPOINT_RESOLUTION_DEG = 1.0 / MDEG_PER_DEG


def amplitude_problem(amplitude_deg: float) -> str | None:
    """Why a test of this amplitude (deg, nonzero) could not move the fin, or None: one whose
    peak rounds to 0 on the wire's millidegree grid streams a constant."""
    if deg_to_mdeg(abs(amplitude_deg)) == 0:
        return (
            f"{amplitude_deg:g} deg rounds to 0 on the wire, whose setpoints are whole "
            f"millidegrees ({SETPOINT_RESOLUTION_DEG:g} deg): the fin would not move"
        )
    return None


#: Times up to this far outside ``[0, duration_s]`` are clamped instead of refused (s).
TIME_TOL_S = 1e-9

_BOUNDARY_TOL = 1e-9

#: The longest waveform one test streams, s: the link engine keeps a test's telemetry in memory
#: (about 0.1 GB an hour at 500 Hz) and a longer one is a typing mistake far more often than an
#: endurance test (which is a ``bench record`` or repetitions of a shorter test).
MAX_DURATION_S = 3600.0


# --------------------------------------------------------------------------------------------
# Parameter validation
# --------------------------------------------------------------------------------------------


def _number(kind: str, name: str, value: Any, unit: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise UsageError(f"{kind}: {name} must be a number in {unit}, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise UsageError(f"{kind}: {name} must be finite (in {unit}), got {value!r}")
    return v


def _positive(kind: str, name: str, value: Any, unit: str) -> float:
    v = _number(kind, name, value, unit)
    if v <= 0.0:
        raise UsageError(f"{kind}: {name} must be positive (in {unit}), got {value!r}")
    return v


def _non_negative(kind: str, name: str, value: Any, unit: str) -> float:
    v = _number(kind, name, value, unit)
    if v < 0.0:
        raise UsageError(f"{kind}: {name} must be >= 0 (in {unit}), got {value!r}")
    return v


def _count(kind: str, name: str, value: Any, minimum: int) -> int:
    ok = not isinstance(value, bool) and (
        isinstance(value, int | np.integer)
        or (isinstance(value, float | np.floating) and float(value).is_integer())
    )
    if not ok or int(value) < minimum:
        raise UsageError(f"{kind}: {name} must be a whole number >= {minimum}, got {value!r}")
    return int(value)


def _set(obj: object, name: str, value: Any) -> None:
    object.__setattr__(obj, name, value)


def _fmt(x: float) -> str:
    """Shortest of 1..3 decimals that shows ``x`` exactly, else 3 decimals (or 3 significant)."""
    for digits in (1, 2, 3):
        s = f"{x:.{digits}f}"
        if abs(float(s) - x) <= 1e-9 * max(1.0, abs(x)):
            return s
    s = f"{x:.3f}"
    return s if float(s) != 0.0 else f"{x:.3g}"


# --------------------------------------------------------------------------------------------
# The family
# --------------------------------------------------------------------------------------------


class Waveform(ABC):
    """Base of the setpoint waveforms (each a frozen dataclass)."""

    kind: ClassVar[str]
    """Name used by :func:`parse_waveform` and in ``to_dict()``."""
    rate_label: ClassVar[str] = "peak rate"
    duration_s: float
    """Length of the waveform, s; ``sample`` is defined on ``[0, duration_s]``."""

    def sample(self, t_s: ArrayLike) -> FloatArray:
        """Reference in deg at times ``t_s`` (s, from the waveform start; any shape).

        Raises ValueError for non-finite times or times outside ``[0, duration_s]`` (by more
        than ``TIME_TOL_S``, below which they are clamped).
        """
        t = np.asarray(t_s, dtype=np.float64)
        if not np.all(np.isfinite(t)):
            raise UsageError(f"t_s: non-finite time given to {self.kind}.sample")
        if t.size and (t.min() < -TIME_TOL_S or t.max() > self.duration_s + TIME_TOL_S):
            raise UsageError(
                f"t_s: {self.kind} is defined on [0, {self.duration_s:g}] s, got times from "
                f"{t.min():g} to {t.max():g} s"
            )
        return self._sample(np.clip(t, 0.0, self.duration_s))

    def sample_times_s(self, sample_rate_hz: float = 500.0) -> FloatArray:
        """Sample instants ``k / sample_rate_hz`` whose hold periods cover ``[0, duration_s)``:
        the last one is less than a period before the end, so a stream of them ends on the
        waveform's own last value (never on ``t = duration_s``, where a periodic waveform
        would begin its next cycle)."""
        fs = _positive(self.kind, "sample_rate_hz", sample_rate_hz, "Hz")
        n = max(1, math.ceil(self.duration_s * fs - 1e-9))
        return np.arange(n, dtype=np.float64) / fs

    def final_deg(self) -> float:
        """The value the waveform ends on: its limit as ``t`` approaches ``duration_s`` from
        below (deg). Where the bench brings the fin back to rest from."""
        return float(self._sample(np.array([self.duration_s]))[0])

    def to_dict(self) -> dict[str, Any]:
        """``{"kind": ..., <fields>}`` with tuples as lists, for the session metadata."""
        out: dict[str, Any] = {"kind": self.kind}
        for f in fields(self):  # type: ignore[arg-type]
            value = getattr(self, f.name)
            out[f.name] = list(value) if isinstance(value, tuple) else value
        return out

    @abstractmethod
    def _sample(self, t: FloatArray) -> FloatArray:
        """Values at times already checked to lie in ``[0, duration_s]``."""

    @abstractmethod
    def peak_abs_deg(self) -> float:
        """Largest ``|reference|`` the waveform commands (or a tight upper bound), deg."""

    @abstractmethod
    def max_rate_deg_s(self) -> float | None:
        """Largest ``|d reference/dt|`` in deg/s; ``None`` for waveforms made of steps."""

    def _stream_problem(self, sample_rate_hz: float) -> tuple[str, float, float] | None:
        """Why the setpoint stream cannot represent this waveform: (message, value, limit)."""
        return None

    @classmethod
    def _from_params(cls, params: Mapping[str, Any]) -> Waveform:
        """Build from keyword parameters, with errors naming unknown or missing ones."""
        init = {f.name: f for f in fields(cls) if f.init}  # type: ignore[arg-type]
        derived = {f.name for f in fields(cls) if not f.init}  # type: ignore[arg-type]
        unknown = sorted(set(params) - set(init) - derived)
        if unknown:
            raise UsageError(
                f"{cls.kind}: unknown parameter(s) {', '.join(unknown)}; "
                f"valid: {', '.join(_describe(cls))}"
            )
        missing = [
            name
            for name, f in init.items()
            if f.default is MISSING and f.default_factory is MISSING and name not in params
        ]
        if missing:
            raise UsageError(
                f"{cls.kind}: missing parameter(s) {', '.join(missing)}; "
                f"valid: {', '.join(_describe(cls))}"
            )
        wave = cls(**{k: v for k, v in params.items() if k in init})
        for name in derived & set(params):
            _check_derived(wave, name, params[name])
        return wave


def _describe(cls: type[Waveform]) -> list[str]:
    return [f.name for f in fields(cls) if f.init]  # type: ignore[arg-type]


def _check_derived(wave: Waveform, name: str, given: Any) -> None:
    actual = getattr(wave, name)
    value = _number(wave.kind, name, given, "s")
    if abs(value - actual) > 1e-9 * max(1.0, abs(actual)):
        raise UsageError(
            f"{wave.kind}: {name} is derived ({actual:g}) from the other parameters, "
            f"but {value:g} was given"
        )


@dataclass(frozen=True)
class Square(Waveform):
    """Square wave: ``offset_deg + amplitude_deg`` for the first ``duty`` of each period
    (starting at t = 0), ``offset_deg - amplitude_deg`` for the rest; ``cycles`` periods."""

    kind: ClassVar[str] = "square"
    amplitude_deg: float
    freq_hz: float
    offset_deg: float = 0.0
    duty: float = 0.5
    """Fraction of the period at the high level, in (0, 1)."""
    cycles: int = 1
    duration_s: float = field(init=False)

    def __post_init__(self) -> None:
        k = self.kind
        _set(self, "amplitude_deg", _non_negative(k, "amplitude_deg", self.amplitude_deg, "deg"))
        _set(self, "freq_hz", _positive(k, "freq_hz", self.freq_hz, "Hz"))
        _set(self, "offset_deg", _number(k, "offset_deg", self.offset_deg, "deg"))
        duty = _number(k, "duty", self.duty, "fraction of the period")
        if not 0.0 < duty < 1.0:
            raise UsageError(f"{k}: duty must be in (0, 1) (fraction of the period), got {duty!r}")
        _set(self, "duty", duty)
        _set(self, "cycles", _count(k, "cycles", self.cycles, 1))
        _set(self, "duration_s", self.cycles / self.freq_hz)

    def _sample(self, t: FloatArray) -> FloatArray:
        phase = np.mod(t * self.freq_hz + _BOUNDARY_TOL, 1.0)
        high = phase < self.duty
        return np.where(high, self.amplitude_deg, -self.amplitude_deg) + self.offset_deg

    def peak_abs_deg(self) -> float:
        return abs(self.offset_deg) + self.amplitude_deg

    def max_rate_deg_s(self) -> float | None:
        return None

    def final_deg(self) -> float:
        """The low level: every cycle ends there (at ``t = duration_s`` the next would begin)."""
        return self.offset_deg - self.amplitude_deg

    def _stream_problem(self, sample_rate_hz: float) -> tuple[str, float, float] | None:
        period_s = 1.0 / self.freq_hz
        shortest_s = min(self.duty, 1.0 - self.duty) * period_s
        if shortest_s < 1.0 / sample_rate_hz:
            return (
                f"square shortest level {_fmt(shortest_s * 1e3)} ms is shorter than the "
                f"setpoint period {_fmt(1e3 / sample_rate_hz)} ms at {_fmt(sample_rate_hz)} Hz",
                shortest_s,
                1.0 / sample_rate_hz,
            )
        return None


@dataclass(frozen=True)
class Sine(Waveform):
    """``offset_deg + amplitude_deg * sin(2 pi freq_hz t)`` for ``cycles`` periods (starts at
    the offset, rising, so the stream begins without a jump)."""

    kind: ClassVar[str] = "sine"
    amplitude_deg: float
    freq_hz: float
    offset_deg: float = 0.0
    cycles: int = 1
    duration_s: float = field(init=False)

    def __post_init__(self) -> None:
        k = self.kind
        _set(self, "amplitude_deg", _non_negative(k, "amplitude_deg", self.amplitude_deg, "deg"))
        _set(self, "freq_hz", _positive(k, "freq_hz", self.freq_hz, "Hz"))
        _set(self, "offset_deg", _number(k, "offset_deg", self.offset_deg, "deg"))
        _set(self, "cycles", _count(k, "cycles", self.cycles, 1))
        _set(self, "duration_s", self.cycles / self.freq_hz)

    def _sample(self, t: FloatArray) -> FloatArray:
        return self.offset_deg + self.amplitude_deg * np.sin(2.0 * math.pi * self.freq_hz * t)

    def peak_abs_deg(self) -> float:
        return abs(self.offset_deg) + self.amplitude_deg

    def max_rate_deg_s(self) -> float:
        """``2 pi freq_hz amplitude_deg``."""
        return 2.0 * math.pi * self.freq_hz * self.amplitude_deg

    def _stream_problem(self, sample_rate_hz: float) -> tuple[str, float, float] | None:
        return _nyquist_problem(self.kind, self.freq_hz, sample_rate_hz)


def _nyquist_problem(
    kind: str, freq_hz: float, sample_rate_hz: float
) -> tuple[str, float, float] | None:
    nyquist = 0.5 * sample_rate_hz
    if freq_hz >= nyquist:
        return (
            f"{kind} frequency {_fmt(freq_hz)} Hz is not below the Nyquist frequency "
            f"{_fmt(nyquist)} Hz of the {_fmt(sample_rate_hz)} Hz setpoint stream",
            freq_hz,
            nyquist,
        )
    return None


@dataclass(frozen=True)
class Step(Waveform):
    """``offset_deg`` (the initial level, where the fin is assumed to be) for ``delay_s``, then
    ``offset_deg + amplitude_deg`` for ``hold_s``. ``amplitude_deg`` is the signed step size."""

    kind: ClassVar[str] = "step"
    amplitude_deg: float
    hold_s: float
    offset_deg: float = 0.0
    delay_s: float = 0.0
    duration_s: float = field(init=False)

    def __post_init__(self) -> None:
        k = self.kind
        _set(self, "amplitude_deg", _number(k, "amplitude_deg", self.amplitude_deg, "deg"))
        _set(self, "hold_s", _positive(k, "hold_s", self.hold_s, "s"))
        _set(self, "offset_deg", _number(k, "offset_deg", self.offset_deg, "deg"))
        _set(self, "delay_s", _non_negative(k, "delay_s", self.delay_s, "s"))
        _set(self, "duration_s", self.delay_s + self.hold_s)

    def _sample(self, t: FloatArray) -> FloatArray:
        after = t >= self.delay_s - _BOUNDARY_TOL * max(1.0, self.delay_s)
        return self.offset_deg + np.where(after, self.amplitude_deg, 0.0)

    def peak_abs_deg(self) -> float:
        """Includes the initial level even with no delay (the fin is taken to start there)."""
        return max(abs(self.offset_deg), abs(self.offset_deg + self.amplitude_deg))

    def max_rate_deg_s(self) -> float | None:
        return None

    def _stream_problem(self, sample_rate_hz: float) -> tuple[str, float, float] | None:
        return _shorter_than_period("step hold", self.hold_s, sample_rate_hz)


def _shorter_than_period(
    what: str, duration_s: float, sample_rate_hz: float
) -> tuple[str, float, float] | None:
    """The stream problem of a level held for less than one setpoint period, or None."""
    period_s = 1.0 / sample_rate_hz
    if duration_s >= period_s:
        return None
    return (
        f"{what} {_fmt(duration_s * 1e3)} ms is shorter than the setpoint period "
        f"{_fmt(period_s * 1e3)} ms at {_fmt(sample_rate_hz)} Hz",
        duration_s,
        period_s,
    )


@dataclass(frozen=True)
class Staircase(Waveform):
    """``levels_deg[i]`` during ``[i dwell_s, (i + 1) dwell_s)``; the last level also at the
    end time. :meth:`uniform` builds equal steps from ``step_deg`` and ``n_steps``."""

    kind: ClassVar[str] = "staircase"
    levels_deg: tuple[float, ...]
    dwell_s: float
    duration_s: float = field(init=False)

    def __post_init__(self) -> None:
        k = self.kind
        levels = self.levels_deg
        if isinstance(levels, str | bytes) or not isinstance(levels, Iterable):
            raise UsageError(f"{k}: levels_deg must be a sequence of angles in deg, got {levels!r}")
        values = tuple(_number(k, "levels_deg", v, "deg") for v in levels)
        if not values:
            raise UsageError(f"{k}: levels_deg must hold at least one level (deg)")
        _set(self, "levels_deg", values)
        _set(self, "dwell_s", _positive(k, "dwell_s", self.dwell_s, "s"))
        _set(self, "duration_s", len(values) * self.dwell_s)

    @classmethod
    def uniform(
        cls, step_deg: float, n_steps: int, dwell_s: float, start_deg: float = 0.0
    ) -> Staircase:
        """Levels ``start_deg + i * step_deg`` for ``i = 0..n_steps`` (``n_steps`` steps)."""
        k = cls.kind
        step = _number(k, "step_deg", step_deg, "deg")
        n = _count(k, "n_steps", n_steps, 1)
        start = _number(k, "start_deg", start_deg, "deg")
        return cls(levels_deg=tuple(start + i * step for i in range(n + 1)), dwell_s=dwell_s)

    @classmethod
    def _from_params(cls, params: Mapping[str, Any]) -> Waveform:
        uniform_keys = {"step_deg", "n_steps", "start_deg"}
        if not uniform_keys & set(params):
            return super()._from_params(params)
        allowed = uniform_keys | {"dwell_s", "duration_s"}
        unknown = sorted(set(params) - allowed)
        if unknown:
            raise UsageError(
                f"{cls.kind}: unknown parameter(s) {', '.join(unknown)} with step_deg/n_steps; "
                "valid: levels_deg, dwell_s, or step_deg, n_steps, dwell_s, start_deg"
            )
        missing = [name for name in ("step_deg", "n_steps", "dwell_s") if name not in params]
        if missing:
            raise UsageError(f"{cls.kind}: missing parameter(s) {', '.join(missing)}")
        wave = cls.uniform(
            params["step_deg"], params["n_steps"], params["dwell_s"], params.get("start_deg", 0.0)
        )
        if "duration_s" in params:
            _check_derived(wave, "duration_s", params["duration_s"])
        return wave

    def _sample(self, t: FloatArray) -> FloatArray:
        index = np.floor(t / self.dwell_s + _BOUNDARY_TOL).astype(np.int64)
        index = np.clip(index, 0, len(self.levels_deg) - 1)
        return np.asarray(self.levels_deg, dtype=np.float64)[index]

    def peak_abs_deg(self) -> float:
        return max(abs(v) for v in self.levels_deg)

    def max_rate_deg_s(self) -> float | None:
        return None

    def _stream_problem(self, sample_rate_hz: float) -> tuple[str, float, float] | None:
        return _shorter_than_period("staircase dwell", self.dwell_s, sample_rate_hz)


@dataclass(frozen=True)
class Chirp(Waveform):
    """Swept sine ``offset_deg + amplitude_deg * sin(phase(t))`` from ``f0_hz`` at t = 0 to
    ``f1_hz`` at ``duration_s`` (``scipy.signal.chirp`` with ``phi=-90``, so it starts at the
    offset). Instantaneous frequency: ``f0 + (f1 - f0) t / T`` for ``"linear"``,
    ``f0 (f1 / f0) ** (t / T)`` for ``"logarithmic"``."""

    kind: ClassVar[str] = "chirp"
    amplitude_deg: float
    f0_hz: float
    f1_hz: float
    duration_s: float
    method: Literal["linear", "logarithmic"] = "linear"
    offset_deg: float = 0.0

    def __post_init__(self) -> None:
        k = self.kind
        _set(self, "amplitude_deg", _non_negative(k, "amplitude_deg", self.amplitude_deg, "deg"))
        _set(self, "f0_hz", _positive(k, "f0_hz", self.f0_hz, "Hz"))
        _set(self, "f1_hz", _positive(k, "f1_hz", self.f1_hz, "Hz"))
        _set(self, "duration_s", _positive(k, "duration_s", self.duration_s, "s"))
        if self.method not in ("linear", "logarithmic"):
            raise UsageError(f"{k}: method must be 'linear' or 'logarithmic', got {self.method!r}")
        _set(self, "offset_deg", _number(k, "offset_deg", self.offset_deg, "deg"))

    def _sample(self, t: FloatArray) -> FloatArray:
        import scipy.signal  # here: it takes ~1 s to import, which every process would pay

        wave = scipy.signal.chirp(
            t, f0=self.f0_hz, t1=self.duration_s, f1=self.f1_hz, method=self.method, phi=-90.0
        )
        return self.offset_deg + self.amplitude_deg * np.asarray(wave, dtype=np.float64)

    def instantaneous_freq_hz(self, t_s: ArrayLike) -> FloatArray:
        """Instantaneous frequency at ``t_s``, Hz."""
        t = np.asarray(t_s, dtype=np.float64) / self.duration_s
        if self.method == "linear":
            return self.f0_hz + (self.f1_hz - self.f0_hz) * t
        return self.f0_hz * (self.f1_hz / self.f0_hz) ** t

    def peak_abs_deg(self) -> float:
        return abs(self.offset_deg) + self.amplitude_deg

    def max_rate_deg_s(self) -> float:
        """Upper bound ``2 pi amplitude_deg max(f0_hz, f1_hz)`` (reached to within the chirp
        rate's small contribution near the high-frequency end)."""
        return 2.0 * math.pi * self.amplitude_deg * max(self.f0_hz, self.f1_hz)

    def _stream_problem(self, sample_rate_hz: float) -> tuple[str, float, float] | None:
        return _nyquist_problem(self.kind, max(self.f0_hz, self.f1_hz), sample_rate_hz)


#: Grid of the peak and rate bounds of a multisine: points per period of its highest line.
MULTISINE_GRID_PER_LINE_PERIOD = 256


@dataclass(frozen=True)
class PeriodicChirp(Waveform):
    """Logarithmic chirp ``offset_deg + amplitude_deg * sin(phase(t))`` from ``f0_hz`` to
    ``f1_hz`` over ``period_s``, repeated for ``duration_s`` (which need not be a whole number
    of periods). Instantaneous frequency ``f0 (f1 / f0) ** (tau / period_s)``, ``tau`` the time
    within the period. Each period holds a whole number of cycles,
    ``period_s (f1 - f0) / ln(f1 / f0)``, so it ends on the offset where the next one begins
    (no jump; the rate steps from ``2 pi A f1`` to ``2 pi A f0``) and the steady-state response
    is periodic: the frequency-response estimate over whole periods is then free of leakage at
    the multiples of ``1 / period_s``. :meth:`spanning` picks ``f1_hz`` for a band."""

    kind: ClassVar[str] = "periodic_chirp"
    amplitude_deg: float
    f0_hz: float
    f1_hz: float
    period_s: float
    duration_s: float
    offset_deg: float = 0.0

    def __post_init__(self) -> None:
        k = self.kind
        _set(self, "amplitude_deg", _non_negative(k, "amplitude_deg", self.amplitude_deg, "deg"))
        _set(self, "f0_hz", _positive(k, "f0_hz", self.f0_hz, "Hz"))
        _set(self, "f1_hz", _positive(k, "f1_hz", self.f1_hz, "Hz"))
        _set(self, "period_s", _positive(k, "period_s", self.period_s, "s"))
        _set(self, "duration_s", _positive(k, "duration_s", self.duration_s, "s"))
        _set(self, "offset_deg", _number(k, "offset_deg", self.offset_deg, "deg"))
        if not self.f1_hz > self.f0_hz * (1.0 + 1e-9):
            raise UsageError(
                f"{k}: f1_hz must be above f0_hz (a rising sweep), got f0_hz {self.f0_hz:g} Hz "
                f"and f1_hz {self.f1_hz:g} Hz"
            )
        cycles = self.cycles_per_period
        if abs(cycles - round(cycles)) > 1e-6 * max(1.0, cycles) or round(cycles) < 1:
            suggestion = _chirp_f1_hz(self.f0_hz, self.f1_hz, self.period_s)
            raise UsageError(
                f"{k}: f0_hz {self.f0_hz:g} Hz to f1_hz {self.f1_hz:g} Hz over period_s "
                f"{self.period_s:g} s gives {cycles:.6g} cycles per period; it needs a whole "
                f"number (f1_hz {suggestion:.9g} Hz gives {math.ceil(cycles - 1e-6)})"
            )

    @property
    def cycles_per_period(self) -> float:
        """Cycles in one period: ``period_s (f1 - f0) / ln(f1 / f0)``."""
        return self.period_s * (self.f1_hz - self.f0_hz) / math.log(self.f1_hz / self.f0_hz)

    @classmethod
    def spanning(
        cls,
        amplitude_deg: float,
        f_low_hz: float,
        f_high_hz: float,
        period_s: float,
        duration_s: float,
        offset_deg: float = 0.0,
    ) -> PeriodicChirp:
        """The chirp from ``f_low_hz`` whose ``f1_hz`` is the lowest at or above
        ``f_high_hz`` giving a whole number of cycles per period."""
        k = cls.kind
        low = _positive(k, "f_low_hz", f_low_hz, "Hz")
        high = _positive(k, "f_high_hz", f_high_hz, "Hz")
        if not high > low:
            raise UsageError(f"{k}: f_high_hz {high:g} Hz must be above f_low_hz {low:g} Hz")
        period = _positive(k, "period_s", period_s, "s")
        return cls(
            amplitude_deg, low, _chirp_f1_hz(low, high, period), period, duration_s, offset_deg
        )

    def _sample(self, t: FloatArray) -> FloatArray:
        log_ratio = math.log(self.f1_hz / self.f0_hz)
        tau = np.mod(t, self.period_s)
        phase = (
            2.0
            * math.pi
            * self.f0_hz
            * self.period_s
            / log_ratio
            * np.expm1(log_ratio * tau / self.period_s)
        )
        return self.offset_deg + self.amplitude_deg * np.sin(phase)

    def instantaneous_freq_hz(self, t_s: ArrayLike) -> FloatArray:
        """Instantaneous frequency at ``t_s``, Hz."""
        tau = np.mod(np.asarray(t_s, dtype=np.float64), self.period_s) / self.period_s
        return self.f0_hz * (self.f1_hz / self.f0_hz) ** tau

    def final_deg(self) -> float:
        return float(self._sample(np.array([self.duration_s * (1.0 - 1e-12)]))[0])

    def peak_abs_deg(self) -> float:
        return abs(self.offset_deg) + self.amplitude_deg

    def max_rate_deg_s(self) -> float:
        """``2 pi amplitude_deg f1_hz`` (reached at the end of each period)."""
        return 2.0 * math.pi * self.amplitude_deg * self.f1_hz

    def _stream_problem(self, sample_rate_hz: float) -> tuple[str, float, float] | None:
        return _nyquist_problem(self.kind, self.f1_hz, sample_rate_hz)


def _chirp_f1_hz(f0_hz: float, f_high_hz: float, period_s: float) -> float:
    """The lowest ``f1 >= f_high_hz`` with a whole number of log-chirp cycles per period."""
    from scipy.optimize import brentq

    def cycles(f1: float) -> float:
        return period_s * (f1 - f0_hz) / math.log(f1 / f0_hz)

    if f_high_hz <= f0_hz:
        f_high_hz = f0_hz * (1.0 + 1e-6)
    wanted = max(1, math.ceil(cycles(f_high_hz) - 1e-9))
    high = f_high_hz
    while cycles(high) < wanted:
        high *= 2.0
    return float(brentq(lambda f1: cycles(f1) - wanted, f_high_hz, high, xtol=1e-13, rtol=1e-15))


@dataclass(frozen=True)
class Multisine(Waveform):
    """Sum of sines at ``freqs_hz`` (each a whole multiple of ``1 / period_s``) with Schroeder
    phases, repeated for ``duration_s``; ``offset_deg`` added.

    * ``spectrum``: ``"flat"``, every line the same amplitude; ``"logarithmic"``, amplitudes in
      proportion to ``f ** -0.5``: the same power per octave, the line spectrum of a
      logarithmic chirp.
    * Phases: Schroeder's for a given power spectrum (Schroeder 1970, IEEE Trans. Inf. Theory
      16(1)), ``phi_k = -2 pi sum_{l<k} (k - l) p_l`` for line ``k`` by increasing frequency,
      ``p_l`` the lines' shares of the power (``-pi k (k - 1) / N`` for a flat spectrum). The
      sum is then close to a sweep through the lines that dwells on each for ``p_k`` of the
      period, with a nearly constant envelope: a low crest factor. ``sweep``: ``"rising"``
      sweeps up through the lines in each period, ``"falling"`` down (the phases negated: the
      same signal reversed in time and sign).
    * The time origin is moved to a rising zero crossing of the sum, so the stream begins at
      the offset without a jump.
    * ``amplitude_deg`` is the peak: the sum is scaled so that a bound on its peak (the largest
      of ``MULTISINE_GRID_PER_LINE_PERIOD`` samples per period of the highest line, widened by
      the Bernstein bound on what lies between samples: under 0.01 %) equals it.
      ``line_amplitudes_deg`` are the lines' amplitudes, ``sine_level_deg`` the amplitude of the
      sine with the same mean square, ``max_rate_deg_s()`` a bound of the same kind on the
      slope. :meth:`at_sine_level` builds one by its sine level instead of its peak.
    """

    kind: ClassVar[str] = "multisine"
    # derived in __post_init__, per instance (not fields: to_dict() and parse_waveform() see
    # only the parameters); ClassVar only keeps them out of the dataclass's fields
    _harmonics: ClassVar[FloatArray]
    _weights: ClassVar[FloatArray]
    _phases: ClassVar[FloatArray]
    _shift: ClassVar[float]
    _scale: ClassVar[float]
    _rate_bound: ClassVar[float]
    amplitude_deg: float
    freqs_hz: tuple[float, ...]
    period_s: float
    duration_s: float
    offset_deg: float = 0.0
    spectrum: Literal["flat", "logarithmic"] = "flat"
    sweep: Literal["rising", "falling"] = "rising"

    def __post_init__(self) -> None:
        k = self.kind
        _set(self, "amplitude_deg", _non_negative(k, "amplitude_deg", self.amplitude_deg, "deg"))
        _set(self, "period_s", _positive(k, "period_s", self.period_s, "s"))
        _set(self, "duration_s", _positive(k, "duration_s", self.duration_s, "s"))
        _set(self, "offset_deg", _number(k, "offset_deg", self.offset_deg, "deg"))
        if self.spectrum not in ("flat", "logarithmic"):
            raise UsageError(
                f"{k}: spectrum must be 'flat' or 'logarithmic', got {self.spectrum!r}"
            )
        if self.sweep not in ("rising", "falling"):
            raise UsageError(f"{k}: sweep must be 'rising' or 'falling', got {self.sweep!r}")
        lines = self.freqs_hz
        if isinstance(lines, str | bytes) or not isinstance(lines, Iterable):
            raise UsageError(
                f"{k}: freqs_hz must be a sequence of frequencies in Hz, got {lines!r}"
            )
        freqs = tuple(sorted(_positive(k, "freqs_hz", f, "Hz") for f in lines))
        if not freqs:
            raise UsageError(f"{k}: freqs_hz must hold at least one frequency (Hz)")
        if len(freqs) > 1000:
            raise UsageError(f"{k}: freqs_hz holds {len(freqs)} lines, more than 1000")
        harmonics = []
        for f in freqs:
            h = f * self.period_s
            if abs(h - round(h)) > 1e-6 * max(1.0, h) or round(h) < 1:
                raise UsageError(
                    f"{k}: freqs_hz {f:g} Hz is not a whole multiple of 1 / period_s = "
                    f"{1.0 / self.period_s:g} Hz"
                )
            harmonics.append(round(h))
        if len(set(harmonics)) != len(harmonics):
            raise UsageError(f"{k}: freqs_hz names a line twice: {list(freqs)!r}")
        _set(self, "freqs_hz", freqs)
        harmonic = np.asarray(harmonics, dtype=np.float64)
        weights = np.ones_like(harmonic) if self.spectrum == "flat" else harmonic**-0.5
        weights = weights / weights.max()
        share = weights**2 / np.sum(weights**2)
        # phi_k = -2 pi sum_{l<k} (k - l) p_l = -2 pi sum_{m<k} P_m, P the cumulative share
        phases = -2.0 * math.pi * np.concatenate(([0.0], np.cumsum(np.cumsum(share))[:-1]))
        if self.sweep == "falling":
            phases = -phases
        _set(self, "_harmonics", harmonic)
        _set(self, "_weights", weights)
        _set(self, "_phases", phases)
        top = max(harmonics)
        grid_n = MULTISINE_GRID_PER_LINE_PERIOD * top
        grid = np.arange(grid_n) / grid_n  # one period, in periods
        unit = self._unit_sum(grid, 0.0)
        # a rising zero crossing of the sum becomes t = 0
        crossing = np.flatnonzero((unit[:-1] < 0.0) & (unit[1:] >= 0.0))
        if crossing.size:
            i = int(crossing[0])
            frac = unit[i] / (unit[i] - unit[i + 1])
            shift = (i + frac) / grid_n
            shift = _refine_zero(
                lambda x: float(self._unit_sum(np.array([x]), 0.0)[0]), shift, 1.0 / grid_n
            )
        else:
            shift = 0.0
        _set(self, "_shift", shift)
        # Bernstein: a trigonometric polynomial of degree `top` whose samples on this grid stay
        # within m stays within m / (1 - (pi top / grid_n)^2 / 2)
        widen = 1.0 / (1.0 - 0.5 * (math.pi * top / grid_n) ** 2)
        peak = float(np.max(np.abs(self._unit_sum(grid, shift)))) * widen
        slope = float(np.max(np.abs(self._unit_slope(grid, shift)))) * widen
        scale = self.amplitude_deg / peak if peak > 0.0 else 0.0
        _set(self, "_scale", scale)
        _set(self, "_rate_bound", scale * slope / self.period_s)

    @classmethod
    def at_sine_level(
        cls,
        sine_level_deg: float,
        freqs_hz: Iterable[float],
        period_s: float,
        duration_s: float,
        offset_deg: float = 0.0,
        spectrum: Literal["flat", "logarithmic"] = "flat",
        sweep: Literal["rising", "falling"] = "rising",
    ) -> Multisine:
        """The multisine with the mean square of a sine of amplitude ``sine_level_deg`` (its
        peak is then that times its crest factor over sqrt 2)."""
        level = _non_negative(cls.kind, "sine_level_deg", sine_level_deg, "deg")
        lines = tuple(freqs_hz)
        unit = cls(1.0, lines, period_s, duration_s, offset_deg, spectrum, sweep)
        return cls(
            level / unit.sine_level_deg, lines, period_s, duration_s, offset_deg, spectrum, sweep
        )

    def _unit_sum(self, x_periods: FloatArray, shift: float) -> FloatArray:
        angle = 2.0 * math.pi * np.multiply.outer(x_periods + shift, self._harmonics)
        return np.asarray(np.sin(angle + self._phases) @ self._weights, dtype=np.float64)

    def _unit_slope(self, x_periods: FloatArray, shift: float) -> FloatArray:
        """d(unit sum)/d(x) per period."""
        angle = 2.0 * math.pi * np.multiply.outer(x_periods + shift, self._harmonics)
        weights = 2.0 * math.pi * self._harmonics * self._weights
        return np.asarray(np.cos(angle + self._phases) @ weights, dtype=np.float64)

    @property
    def line_amplitudes_deg(self) -> tuple[float, ...]:
        """The amplitude of each line (by increasing frequency), deg."""
        return tuple(float(v) for v in self._scale * self._weights)

    @property
    def sine_level_deg(self) -> float:
        """The amplitude of the sine with this multisine's mean square (offset aside):
        ``sqrt(sum of the lines' amplitudes squared)``, deg."""
        return float(self._scale * math.sqrt(float(np.sum(self._weights**2))))

    @property
    def phases_rad(self) -> tuple[float, ...]:
        """Schroeder phases of the lines at the original origin (before the shift), rad."""
        return tuple(float(v) for v in self._phases)

    def _sample(self, t: FloatArray) -> FloatArray:
        x = np.mod(t / self.period_s, 1.0)
        return self.offset_deg + self._scale * self._unit_sum(x, self._shift)

    def final_deg(self) -> float:
        return float(self._sample(np.array([self.duration_s * (1.0 - 1e-12)]))[0])

    def peak_abs_deg(self) -> float:
        return abs(self.offset_deg) + self.amplitude_deg

    def max_rate_deg_s(self) -> float:
        """Bound on the slope (see the class), deg/s."""
        return float(self._rate_bound)

    def _stream_problem(self, sample_rate_hz: float) -> tuple[str, float, float] | None:
        return _nyquist_problem(self.kind, max(self.freqs_hz), sample_rate_hz)


def _refine_zero(function: Any, x0: float, width: float) -> float:
    """A zero of ``function`` bracketed within ``x0 +- width`` (bisection), else ``x0``."""
    from scipy.optimize import brentq

    a, b = x0 - width, x0 + width
    try:
        if function(a) * function(b) < 0.0:
            return float(brentq(function, a, b, xtol=1e-15))
    except ValueError:
        pass
    return x0


@dataclass(frozen=True)
class Ramp(Waveform):
    """Straight line from ``start_deg`` at t = 0 to ``end_deg`` at ``duration_s``.

    Give ``rate_deg_s`` (magnitude, deg/s) or ``duration_s`` (s); the other is derived. Both
    may be given if they agree (as in ``to_dict()``).
    """

    kind: ClassVar[str] = "ramp"
    rate_label: ClassVar[str] = "rate"
    start_deg: float
    end_deg: float
    rate_deg_s: float = math.nan
    duration_s: float = math.nan

    def __post_init__(self) -> None:
        k = self.kind
        start = _number(k, "start_deg", self.start_deg, "deg")
        end = _number(k, "end_deg", self.end_deg, "deg")
        span = abs(end - start)
        rate = None if _not_given(self.rate_deg_s) else self.rate_deg_s
        duration = None if _not_given(self.duration_s) else self.duration_s
        if rate is None and duration is None:
            raise UsageError(f"{k}: give rate_deg_s (deg/s) or duration_s (s)")
        if duration is not None:
            duration = _positive(k, "duration_s", duration, "s")
            if rate is not None:
                rate = _non_negative(k, "rate_deg_s", rate, "deg/s")
                if abs(rate - span / duration) > 1e-9 * max(1.0, rate):
                    raise UsageError(
                        f"{k}: rate_deg_s {rate:g} deg/s and duration_s {duration:g} s disagree "
                        f"for a {span:g} deg ramp (that duration gives {span / duration:g} deg/s)"
                    )
            rate = span / duration
        else:
            assert rate is not None
            rate = _positive(k, "rate_deg_s", rate, "deg/s")
            if span == 0.0:
                raise UsageError(
                    f"{k}: start_deg equals end_deg, so rate_deg_s gives a zero duration; "
                    "give duration_s (s) for a constant hold"
                )
            duration = span / rate
        _set(self, "start_deg", start)
        _set(self, "end_deg", end)
        _set(self, "rate_deg_s", rate)
        _set(self, "duration_s", duration)

    def _sample(self, t: FloatArray) -> FloatArray:
        return self.start_deg + (self.end_deg - self.start_deg) * (t / self.duration_s)

    def peak_abs_deg(self) -> float:
        return max(abs(self.start_deg), abs(self.end_deg))

    def max_rate_deg_s(self) -> float:
        return abs(self.end_deg - self.start_deg) / self.duration_s


def _not_given(value: Any) -> bool:
    return value is None or (isinstance(value, float) and math.isnan(value))


@dataclass(frozen=True)
class CustomProfile(Waveform):
    """Reference interpolated linearly between points ``(t_points_s[i], ref_points_deg[i])``.

    Times must start at 0 and increase strictly; ``duration_s`` is the last time. ``source``
    records where the points came from (the CSV path for :meth:`from_csv`).
    """

    kind: ClassVar[str] = "custom"
    t_points_s: tuple[float, ...]
    ref_points_deg: tuple[float, ...]
    source: str = ""
    duration_s: float = field(init=False)

    def __post_init__(self) -> None:
        k = self.kind
        t = tuple(_number(k, "t_points_s", v, "s") for v in self.t_points_s)
        r = tuple(_number(k, "ref_points_deg", v, "deg") for v in self.ref_points_deg)
        if len(t) != len(r):
            raise UsageError(f"{k}: t_points_s has {len(t)} values but ref_points_deg has {len(r)}")
        if len(t) < 2:
            raise UsageError(f"{k}: need at least two points, got {len(t)}")
        if t[0] != 0.0:
            raise UsageError(f"{k}: t_points_s must start at 0 s, got {t[0]!r}")
        for i in range(1, len(t)):
            if t[i] <= t[i - 1]:
                raise UsageError(
                    f"{k}: t_points_s must increase strictly; t_points_s[{i}] = {t[i]!r} s "
                    f"follows {t[i - 1]!r} s"
                )
        _set(self, "t_points_s", t)
        _set(self, "ref_points_deg", r)
        _set(self, "source", str(self.source))
        _set(self, "duration_s", t[-1])

    @classmethod
    def from_csv(cls, path: str | os.PathLike[str]) -> CustomProfile:
        """Read a profile from a CSV file with a header naming ``t_s`` and ``ref_deg``.

        UTF-8, with or without a byte-order mark. Other columns are ignored; blank lines and
        lines starting with ``#`` are skipped.
        Raises :class:`ProfileFormatError` (a ValueError) with the file and line number for a
        missing header, a row with the wrong number of fields, a value that is not a finite
        number, time not strictly increasing or not starting at 0, or fewer than two rows.
        """
        name = os.fspath(path)
        problem = too_large(name, MAX_PROFILE_BYTES, "CSV profile")
        if problem is not None:
            raise ProfileFormatError(name, None, problem)
        times: list[float] = []
        refs: list[float] = []
        lines: list[int] = []
        try:
            with open(name, newline="", encoding="utf-8-sig") as fh:  # BOM of Excel exports
                reader = csv.reader(fh)
                columns: list[str] | None = None
                it = ir = 0
                for row in reader:
                    line = reader.line_num
                    if (
                        not row
                        or all(not c.strip() for c in row)
                        or row[0].lstrip().startswith("#")
                    ):
                        continue
                    if columns is None:
                        columns = [c.strip() for c in row]
                        if "t_s" not in columns or "ref_deg" not in columns:
                            raise ProfileFormatError(
                                name,
                                line,
                                "the first row must be a header naming the columns t_s and "
                                f"ref_deg, got {','.join(row)!r}",
                            )
                        it, ir = columns.index("t_s"), columns.index("ref_deg")
                        continue
                    if len(row) != len(columns):
                        raise ProfileFormatError(
                            name,
                            line,
                            f"expected {len(columns)} fields ({', '.join(columns)}), "
                            f"got {len(row)}",
                        )
                    t = _csv_number(name, line, "t_s", row[it])
                    r = _csv_number(name, line, "ref_deg", row[ir])
                    if not times and t != 0.0:
                        raise ProfileFormatError(name, line, f"t_s must start at 0, got {t!r}")
                    if times and t <= times[-1]:
                        raise ProfileFormatError(
                            name,
                            line,
                            f"t_s {t!r} is not after {times[-1]!r} (line {lines[-1]}); "
                            "time must increase strictly",
                        )
                    times.append(t)
                    refs.append(r)
                    lines.append(line)
        except (OSError, UnicodeDecodeError, csv.Error) as error:
            raise ProfileFormatError(name, None, f"cannot read the profile: {error}") from error
        if columns is None:
            raise ProfileFormatError(name, None, "empty file: no header (t_s, ref_deg)")
        if len(times) < 2:
            raise ProfileFormatError(name, None, f"need at least two data rows, got {len(times)}")
        return cls(t_points_s=tuple(times), ref_points_deg=tuple(refs), source=name)

    @classmethod
    def _from_params(cls, params: Mapping[str, Any]) -> Waveform:
        if "path" not in params:
            return super()._from_params(params)
        unknown = sorted(set(params) - {"path", "source", "duration_s"})
        if unknown:
            raise UsageError(
                f"{cls.kind}: unknown parameter(s) {', '.join(unknown)} with path; "
                "valid: path, or t_points_s, ref_points_deg, source"
            )
        wave = cls.from_csv(params["path"])
        if "duration_s" in params:
            _check_derived(wave, "duration_s", params["duration_s"])
        return wave

    def _sample(self, t: FloatArray) -> FloatArray:
        return np.interp(t, self.t_points_s, self.ref_points_deg)

    def peak_abs_deg(self) -> float:
        return max(abs(v) for v in self.ref_points_deg)

    def max_rate_deg_s(self) -> float:
        """Steepest slope between consecutive points."""
        slopes = np.diff(self.ref_points_deg) / np.diff(self.t_points_s)
        return float(np.max(np.abs(slopes)))


def _csv_number(path: str, line: int, column: str, text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ProfileFormatError(
            path, line, f"{column} value {text.strip()!r} is not a number"
        ) from None
    if not math.isfinite(value):
        raise ProfileFormatError(path, line, f"{column} value {text.strip()!r} is not finite")
    return value


_REGISTRY: dict[str, type[Waveform]] = {
    cls.kind: cls
    for cls in (
        Square,
        Sine,
        Step,
        Staircase,
        Chirp,
        PeriodicChirp,
        Multisine,
        Ramp,
        CustomProfile,
    )
}


def parse_waveform(kind: str, **kwargs: Any) -> Waveform:
    """Build a waveform from its name and parameters (CLI, campaign files, session metadata).

    ``kind`` is one of chirp, custom, multisine, periodic_chirp, ramp, sine, square,
    staircase, step (case-insensitive);
    the keyword arguments are the dataclass's constructor parameters. ``duration_s`` may also
    be given where it is derived, and must then agree. Extra forms: staircase with
    ``step_deg``, ``n_steps``, ``dwell_s`` [, ``start_deg``] (see :meth:`Staircase.uniform`);
    custom with ``path`` (a CSV file, see :meth:`CustomProfile.from_csv`). Raises ValueError
    listing the valid kinds or the valid parameters.
    """
    if not isinstance(kind, str):
        raise UsageError(f"kind: must be a string, one of {', '.join(sorted(_REGISTRY))}")
    cls = _REGISTRY.get(kind.strip().lower())
    if cls is None:
        raise UsageError(
            f"kind: unknown waveform {kind!r}; valid kinds: {', '.join(sorted(_REGISTRY))}"
        )
    return cls._from_params(kwargs)


def check_limits(
    waveform: Waveform,
    *,
    fin_limit_deg: float = p.FIN_LIMIT_DEG,
    rate_limit_deg_s: float | None = None,
    sample_rate_hz: float = 500.0,
) -> None:
    """Refuse a waveform before streaming if it would exceed a limit.

    * Fin limit: ``waveform.peak_abs_deg()`` (exact, or for a chirp the bound
      ``|offset| + amplitude``) must not exceed ``fin_limit_deg``.
    * Rate limit, only if ``rate_limit_deg_s`` is given: ``waveform.max_rate_deg_s()`` must not
      exceed it. It applies to the continuous waveforms (sine ``2 pi f A``, chirp bound
      ``2 pi A max(f0, f1)``, ramp slope, steepest custom-profile slope); square waves, steps
      and staircases are made of steps (an infinite rate by design) and are not rate-checked.
      There is no default: the fin's own rate limit (about 144 deg/s at the motor's 9500 rpm)
      is a property of the plant, and a setpoint faster than it is legitimate when the aim is
      to measure the rate-limited response (the paper's 10 deg sweep to 3 Hz asks 188 deg/s).
      The caller decides, e.g. from the campaign file.
    * Sample rate: the waveform must be representable by a stream at ``sample_rate_hz``
      (frequencies below Nyquist, levels, holds and dwells at least one sample period).

    ``LIMIT_TOL`` of slack absorbs float rounding. Raises :class:`SetpointLimitError` (a
    ValueError) saying which limit and by how much, e.g. "sine peak 12.0 deg exceeds the fin
    limit +-10.0 deg by 2.0 deg"; ValueError for invalid limits.
    """
    if not isinstance(waveform, Waveform):
        raise UsageError(f"waveform: expected a setpoint waveform, got {type(waveform).__name__}")
    fin = _positive("check_limits", "fin_limit_deg", fin_limit_deg, "deg")
    fs = _positive("check_limits", "sample_rate_hz", sample_rate_hz, "Hz")
    rate_limit = (
        None
        if rate_limit_deg_s is None
        else _positive("check_limits", "rate_limit_deg_s", rate_limit_deg_s, "deg/s")
    )
    kind = waveform.kind

    if waveform.duration_s > MAX_DURATION_S:
        raise SetpointLimitError(
            f"{kind} lasts {waveform.duration_s:.6g} s, more than the {MAX_DURATION_S:g} s a "
            "test may stream",
            limit="duration",
            value=waveform.duration_s,
            limit_value=MAX_DURATION_S,
            excess=waveform.duration_s - MAX_DURATION_S,
        )
    peak = waveform.peak_abs_deg()
    if peak - fin > LIMIT_TOL:
        raise SetpointLimitError(
            f"{kind} peak {_fmt(peak)} deg exceeds the fin limit +-{_fmt(fin)} deg "
            f"by {_fmt(peak - fin)} deg",
            limit="fin",
            value=peak,
            limit_value=fin,
            excess=peak - fin,
        )
    if rate_limit is not None:
        rate = waveform.max_rate_deg_s()
        if rate is not None and rate - rate_limit > LIMIT_TOL:
            raise SetpointLimitError(
                f"{kind} {waveform.rate_label} {_fmt(rate)} deg/s exceeds the rate limit "
                f"{_fmt(rate_limit)} deg/s by {_fmt(rate - rate_limit)} deg/s",
                limit="rate",
                value=rate,
                limit_value=rate_limit,
                excess=rate - rate_limit,
            )
    problem = waveform._stream_problem(fs)
    if problem is not None:
        message, value, limit_value = problem
        raise SetpointLimitError(
            message,
            limit="sample_rate",
            value=value,
            limit_value=limit_value,
            excess=abs(value - limit_value),
        )
