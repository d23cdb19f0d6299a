"""Response metrics for the aerofin actuator bench: step edges, square waves and sine sweeps.

Pure numpy. Every function takes plain arrays on one time base (the OBC clock, ``t_s`` in
seconds), the reference the OBC actually applied (``ref_deg``) and one measured angle
(``out_deg``), and returns a frozen dataclass whose fields carry their unit in their name.
The functions are signal-agnostic: ``out_deg`` may be the potentiometer (fin side) or the
encoder converted to a fin-equivalent angle (``bench.telemetry.TelemetryArrays.encoder_fin_deg``,
from ``protocol.scaling``); the difference
between the two shows the backlash of the gear train.

A metric that is undefined for the data given (the output never entered the settling band,
the step is zero, ...) is ``nan``, never an exception; malformed input (different lengths,
time not strictly increasing, non-finite samples) raises :class:`ValueError` naming the
argument. ``to_dict()`` on every result gives a JSON-ready dict keyed exactly by the dataclass
field names, with ``nan`` and infinities as ``None``.

Conventions
-----------
* Time origin of every step metric is the edge: the first sample that carries the new
  reference (the OBC echoes the setpoint it applied at that tick).
* Phase is that of the output relative to the applied reference at the driving frequency,
  in degrees, negative for a lag, wrapped to (-180, 180] for one point and unwrapped from the
  lowest frequency across a sweep (:func:`unwrap_phase_deg`).
* Rates are in deg/s, from central differences of the samples (see :func:`step_metrics`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields, is_dataclass, replace
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "AnalysisSettings",
    "BroadbandResponse",
    "DirectionSummary",
    "MetricStats",
    "SineResponse",
    "SquareWaveMetrics",
    "StepMetrics",
    "SweepComparison",
    "SweepPoint",
    "SweepSummary",
    "broadband_response",
    "compare_sweeps",
    "peak_rate_deg_s",
    "sine_response",
    "square_wave_metrics",
    "step_metrics",
    "summarise_points",
    "summarise_sweep",
    "unwrap_phase_deg",
    "wrap_phase_deg",
]

FloatArray = NDArray[np.float64]

#: A reference sample differing from the final reference by more than this is "before the edge".
REF_TOL_DEG = 1e-6

#: A fitted reference whose residual exceeds this fraction of its amplitude is not a sine at
#: the given frequency (wrong ``freq_hz``, or not a sine at all): :func:`sine_response` refuses it.
MAX_REF_RESIDUAL_FRAC = 0.1

_NAN = math.nan


# --------------------------------------------------------------------------------------------
# JSON export
# --------------------------------------------------------------------------------------------


def _jsonable(value: Any) -> Any:
    """Convert a result value to JSON types: non-finite floats become ``None``."""
    if is_dataclass(value) and not isinstance(value, type):
        return {f.name: _jsonable(getattr(value, f.name)) for f in fields(value)}
    if isinstance(value, bool | np.bool_):
        return bool(value)
    if isinstance(value, int | np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        v = float(value)
        return v if math.isfinite(v) else None
    if isinstance(value, tuple | list | np.ndarray):
        return [_jsonable(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    return value


class _ToDict:
    """Mixin giving frozen result dataclasses a JSON-ready ``to_dict()``."""

    def to_dict(self) -> dict[str, Any]:
        """Fields by their dataclass names, nested results as dicts, ``nan``/``inf`` as ``None``."""
        out = _jsonable(self)
        assert isinstance(out, dict)
        return out


# --------------------------------------------------------------------------------------------
# The settings of an analysis, and its definitions in words
# --------------------------------------------------------------------------------------------

SIGNALS = {"fin": "pot_deg", "motor_side": "encoder_fin_deg"}
SIGNAL_DESCRIPTIONS = {
    "fin": "fin angle from the potentiometer (output shaft, after the backlash)",
    "motor_side": "fin-equivalent angle of the gear output from the motor encoder "
    "(before the backlash)",
}


@dataclass(frozen=True)
class AnalysisSettings:
    """The definitions used; recorded in results.json beside the metrics."""

    rise_limits: tuple[float, float] = (0.1, 0.9)
    # a fraction of the step by default; give settling_band_deg for an absolute band (e.g. one
    # that accounts for the 0.2 deg backlash, the droop and the sensor noise)
    settling_band_deg: float | None = None
    settling_band_frac: float | None = 0.05
    discard_edges: int = 0
    steady_state_frac: float = 0.1
    settle_cycles: float = 1.0
    thd_harmonics: int = 10
    rate_limit_deg_s: float | None = None  # None: use the OBC's RATE_LIMITED telemetry flag

    def __post_init__(self) -> None:
        """Every setting checked when it is made (before any test runs): InvalidSetting names
        the setting and what it must be."""
        from bench.errors import InvalidSetting

        def number(key: str, value: Any) -> float:
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise InvalidSetting(key, f"must be a number; got {value!r}")
            if not math.isfinite(value):
                raise InvalidSetting(key, f"must be finite; got {value!r}")
            return float(value)

        def whole(key: str, value: Any, minimum: int) -> None:
            if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
                raise InvalidSetting(key, f"must be a whole number >= {minimum}; got {value!r}")

        limits = self.rise_limits
        if not isinstance(limits, tuple | list) or len(limits) != 2:
            raise InvalidSetting(
                "rise_limits", f"must be two fractions [low, high]; got {limits!r}"
            )
        low, high = (number("rise_limits", v) for v in limits)
        if not 0 < low < high < 1:
            raise InvalidSetting("rise_limits", f"must satisfy 0 < low < high < 1; got {limits!r}")
        if (
            self.settling_band_deg is not None
            and not number("settling_band_deg", self.settling_band_deg) > 0
        ):
            raise InvalidSetting(
                "settling_band_deg", f"must be > 0 deg; got {self.settling_band_deg!r}"
            )
        if (
            self.settling_band_frac is not None
            and not 0 < number("settling_band_frac", self.settling_band_frac) < 1
        ):
            raise InvalidSetting(
                "settling_band_frac", f"must be within (0, 1); got {self.settling_band_frac!r}"
            )
        if self.settling_band_deg is None and self.settling_band_frac is None:
            raise InvalidSetting(
                "settling_band_deg", "give settling_band_deg or settling_band_frac"
            )
        whole("discard_edges", self.discard_edges, 0)
        if not 0 < number("steady_state_frac", self.steady_state_frac) <= 1:
            raise InvalidSetting(
                "steady_state_frac", f"must be within (0, 1]; got {self.steady_state_frac!r}"
            )
        if number("settle_cycles", self.settle_cycles) < 0:
            raise InvalidSetting("settle_cycles", f"must be >= 0; got {self.settle_cycles!r}")
        whole("thd_harmonics", self.thd_harmonics, 2)
        if (
            self.rate_limit_deg_s is not None
            and not number("rate_limit_deg_s", self.rate_limit_deg_s) > 0
        ):
            raise InvalidSetting(
                "rate_limit_deg_s", f"must be > 0 deg/s; got {self.rate_limit_deg_s!r}"
            )
        object.__setattr__(self, "rise_limits", (low, high))

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["rise_limits"] = list(self.rise_limits)
        out.update(self.json_extra())
        return out

    def json_extra(self) -> dict[str, Any]:
        """The definitions of the metrics in words, written beside the settings."""
        return {"definitions": self.definitions}

    @property
    def definitions(self) -> dict[str, Any]:
        """The definitions of the metrics in words."""
        return {
            "rise_time_s": f"first crossing of {self.rise_limits[0]:.0%} to first crossing of "
            f"{self.rise_limits[1]:.0%} of the step, interpolated",
            "settling_time_s": "from the edge until the output enters and stays within "
            + (
                f"+-{self.settling_band_deg} deg"
                if self.settling_band_deg is not None
                else f"+-{self.settling_band_frac:.0%} of the step"
            )
            + " of the final reference",
            "overshoot_pct": "peak beyond the final reference in the step's direction, % of step",
            "steady_state_error_deg": "final reference minus the mean output over the last "
            f"{self.steady_state_frac:.0%} of the edge's segment",
            "mag_db, phase_deg": "least-squares fit of a sine at the driving frequency (with "
            f"harmonics up to {self.thd_harmonics}) to the applied (echoed) reference and to "
            f"the output over whole cycles after {self.settle_cycles:g} settle cycle(s)",
            "thd_pct": "harmonics 2.. of the output relative to its fundamental",
            "bandwidth_hz": "lowest frequency where mag_db falls to -3 dB (absolute)",
            "signals": SIGNAL_DESCRIPTIONS,
        }


# --------------------------------------------------------------------------------------------
# Input validation and small numerics
# --------------------------------------------------------------------------------------------


def _series(name: str, values: ArrayLike) -> FloatArray:
    try:
        arr = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name}: not convertible to an array of floats ({error})") from error
    if arr.ndim != 1:
        raise ValueError(f"{name}: expected a 1-D array, got shape {arr.shape}")
    bad = np.flatnonzero(~np.isfinite(arr))
    if bad.size:
        i = int(bad[0])
        raise ValueError(f"{name}: non-finite value {arr[i]} at index {i}")
    return arr


def _signals(
    t_s: ArrayLike, min_samples: int, **signals: ArrayLike | None
) -> tuple[FloatArray, dict[str, FloatArray]]:
    """Validate a time base and signals sampled on it; ``None`` signals are skipped."""
    t = _series("t_s", t_s)
    if t.size < min_samples:
        raise ValueError(f"t_s: need at least {min_samples} samples, got {t.size}")
    steps = np.diff(t)
    bad = np.flatnonzero(steps <= 0.0)
    if bad.size:
        i = int(bad[0]) + 1
        raise ValueError(
            f"t_s: not strictly increasing at index {i} (t_s[{i - 1}]={t[i - 1]!r}, "
            f"t_s[{i}]={t[i]!r})"
        )
    out: dict[str, FloatArray] = {}
    for name, values in signals.items():
        if values is None:
            continue
        arr = _series(name, values)
        if arr.size != t.size:
            raise ValueError(f"{name}: length {arr.size} differs from the length {t.size} of t_s")
        out[name] = arr
    return t, out


def _positive(name: str, value: float, unit: str) -> float:
    v = float(value)
    if not (math.isfinite(v) and v > 0.0):
        raise ValueError(f"{name}: must be a positive finite number in {unit}, got {value!r}")
    return v


def _fraction(name: str, value: float, *, open_low: bool = True) -> float:
    v = float(value)
    ok = math.isfinite(v) and (v > 0.0 if open_low else v >= 0.0) and v <= 1.0
    if not ok:
        interval = "(0, 1]" if open_low else "[0, 1]"
        raise ValueError(f"{name}: must be a fraction in {interval}, got {value!r}")
    return v


def _window(name: str, value: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ValueError(f"{name}: must be an odd integer number of samples, got {value!r}")
    w = int(value)
    if w < 1 or w % 2 == 0:
        raise ValueError(f"{name}: must be an odd integer number of samples >= 1, got {value!r}")
    return w


def _rate_deg_s(t: FloatArray, y: FloatArray, window_samples: int) -> tuple[FloatArray, int]:
    """Smoothed derivative and the index of the sample its first value is centred on.

    ``np.gradient`` gives second-order central differences (uneven spacing allowed) and
    one-sided differences at the two ends; the result is then averaged over a centred
    ``window_samples`` moving window, keeping only fully covered samples.
    """
    if y.size < 2:
        return np.zeros(0), 0
    rate = np.gradient(y, t)
    if window_samples <= 1 or rate.size < window_samples:
        return rate, 0
    kernel = np.full(window_samples, 1.0 / window_samples)
    return np.convolve(rate, kernel, mode="valid"), (window_samples - 1) // 2


def peak_rate_deg_s(t_s: ArrayLike, y_deg: ArrayLike, window_samples: int = 11) -> float:
    """The largest ``|dy/dt|`` (deg/s) of ``y_deg``, smoothed over ``window_samples`` as in
    :func:`step_metrics`; ``nan`` with fewer samples than the window."""
    t, sig = _signals(t_s, 2, y_deg=y_deg)
    window = _window("window_samples", window_samples)
    if t.size < window:
        return _NAN
    rate, _ = _rate_deg_s(t, sig["y_deg"], window)
    return float(np.max(np.abs(rate))) if rate.size else _NAN


def wrap_phase_deg(phase_deg: ArrayLike) -> Any:
    """Wrap angles in degrees to (-180, 180]; a float for a scalar, an array otherwise."""
    wrapped = 180.0 - np.mod(180.0 - np.asarray(phase_deg, dtype=np.float64), 360.0)
    return float(wrapped) if wrapped.ndim == 0 else wrapped


def _stats_summary(values: Sequence[float]) -> MetricStats:
    arr = np.asarray([v for v in values if math.isfinite(v)], dtype=np.float64)
    if arr.size == 0:
        return MetricStats(n=0, mean=_NAN, median=_NAN, min=_NAN, max=_NAN, std=_NAN)
    return MetricStats(
        n=int(arr.size),
        mean=float(np.mean(arr)),
        median=float(np.median(arr)),
        min=float(np.min(arr)),
        max=float(np.max(arr)),
        std=float(np.std(arr, ddof=1)) if arr.size > 1 else _NAN,
    )


# --------------------------------------------------------------------------------------------
# Step edges
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StepMetrics(_ToDict):
    """Metrics of one edge of the reference; definitions in :func:`step_metrics`.

    Times other than ``t_edge_s`` are measured from the edge. ``nan`` marks a metric that is
    undefined for this edge.
    """

    t_edge_s: float
    """Time of the first sample carrying the new (final) reference, s."""
    direction: int
    """+1 for a rising step, -1 for a falling one, 0 for a zero step."""
    initial_ref_deg: float
    """Reference on the sample before the edge; ``nan`` if the segment starts at the edge."""
    final_ref_deg: float
    """Reference after the edge (constant to the end of the segment), deg."""
    initial_deg: float
    """Output on the edge sample, deg: where the output starts from."""
    step_deg: float
    """``final_ref_deg - initial_deg``: the travel the output has to make, deg (signed)."""
    rise_time_s: float
    settling_time_s: float
    settling_band_deg: float
    """Half-width of the settling band actually used, deg."""
    overshoot_pct: float
    peak_deg: float
    """Output extreme in the direction of the step, deg."""
    peak_time_s: float
    steady_state_error_deg: float
    peak_rate_deg_s: float
    duration_s: float
    """From the edge to the last sample of the segment, s."""
    n_samples: int
    """Samples from the edge to the end of the segment."""


def step_metrics(
    t_s: ArrayLike,
    ref_deg: ArrayLike,
    out_deg: ArrayLike,
    *,
    rise_limits: tuple[float, float] = (0.1, 0.9),
    settling_band_frac: float | None = 0.02,
    settling_band_deg: float | None = None,
    steady_state_frac: float = 0.1,
    rate_window_samples: int = 11,
    min_step_deg: float = 1e-6,
) -> StepMetrics:
    """Step-response metrics of one edge of the reference.

    The segment is the data from (at most a few samples before) one step of the reference up
    to the end of that step's hold, e.g. up to the sample before the next edge of a square
    wave. The reference is expected piecewise constant (the setpoint the OBC applied): its
    last value is the final reference, and the edge is the first sample after the last one
    that differs from it by more than ``REF_TOL_DEG``. Samples before the edge are ignored;
    if none differs, the segment is taken to start at the edge.

    Definitions (``y`` the output, ``y0`` its value on the edge sample, ``r`` the final
    reference, ``step = r - y0``, ``s = sign(step)``, times from the edge):

    * ``rise_time_s``: from the first time ``y`` reaches ``y0 + lo*step`` to the first time
      it reaches ``y0 + hi*step`` (``(lo, hi) = rise_limits``, by default 10 % and 90 %),
      each crossing instant interpolated linearly between the two samples that bracket it.
      ``nan`` if the ``hi`` level is never reached.
    * ``settling_time_s``: time at which ``y`` enters, for the last time, the band
      ``|y - r| <= band`` and stays in it to the end of the segment, interpolated linearly
      between the last sample outside and the first inside. ``band`` is ``settling_band_deg``
      if given (an absolute band, e.g. one that allows for the 0.2 deg gear backlash), else
      ``settling_band_frac * |step|``. 0 if the output is inside the band from the edge on,
      ``nan`` if the last sample is outside the band (never settled within the segment).
      The segment must extend long enough after the response for this to be meaningful.
    * ``overshoot_pct``: ``100 * max(s*(y - r)) / |step|``, 0 if the output never passes the
      reference in the direction of the step. Sensor noise beyond the reference counts: with
      0.02 deg noise on a 20 deg step a non-overshooting response shows about 0.2-0.3 %.
    * ``peak_deg``/``peak_time_s``: value and time of the output's extreme in the direction of
      the step; ``peak_time_s`` is ``nan`` when there is no overshoot (a monotonic response
      has no peak, only its noisy tail).
    * ``steady_state_error_deg``: ``r`` minus the mean output over the last
      ``steady_state_frac`` of the segment's samples after the edge (at least one sample).
      Signed, not normalised by direction: positive when the output ends below the reference.
    * ``peak_rate_deg_s``: ``max |dy/dt|`` from the edge on, from second-order central
      differences averaged over a centred ``rate_window_samples`` window (odd; 1 = raw). White
      noise of standard deviation ``sigma`` on samples ``dt`` apart gives a raw derivative noise
      of about ``sigma / (sqrt(2) dt)`` (7 deg/s for 0.02 deg at 500 Hz; its maximum over a
      second of data is three to four times that), and ``sigma / (w dt)`` after a ``w``-sample
      window: 0.9 deg/s for the default 11 samples (22 ms at 500 Hz), so the maximum of a few
      thousand samples is inflated by 3-4 deg/s, under 3 % of the fin's 144 deg/s speed limit.
      The window flattens a rate peak by its curvature (a sine at 3 Hz by 0.7 %) but leaves a
      plateau, such as the motor at its speed limit, as it is.

    For a step smaller than ``min_step_deg`` (a zero step) the rise, settling, overshoot and
    peak metrics are ``nan``; the steady-state error and peak rate are still given.

    Raises:
        ValueError: naming the argument, for arrays of different lengths, non-finite samples,
            time not strictly increasing, fewer than two samples from the edge on, or
            parameters out of range.
    """
    t, sig = _signals(t_s, 2, ref_deg=ref_deg, out_deg=out_deg)
    ref, out = sig["ref_deg"], sig["out_deg"]
    lo, hi = _rise_limits(rise_limits)
    ss_frac = _fraction("steady_state_frac", steady_state_frac)
    window = _window("rate_window_samples", rate_window_samples)
    if settling_band_deg is not None:
        band_abs: float | None = _positive("settling_band_deg", settling_band_deg, "deg")
        band_frac = _NAN
    elif settling_band_frac is not None:
        band_abs = None
        band_frac = _fraction("settling_band_frac", settling_band_frac)
    else:
        raise ValueError("settling_band_frac, settling_band_deg: give one of them")
    min_step = float(min_step_deg)
    if not (math.isfinite(min_step) and min_step >= 0.0):
        raise ValueError(f"min_step_deg: must be a finite number >= 0 in deg, got {min_step_deg!r}")

    final_ref = float(ref[-1])
    before = np.flatnonzero(np.abs(ref - final_ref) > REF_TOL_DEG)
    k = int(before[-1]) + 1 if before.size else 0
    if t.size - k < 2:
        raise ValueError(
            "ref_deg: the reference reaches its final value only on the last sample; "
            "a segment needs at least two samples from the edge on"
        )
    tt = t[k:] - t[k]
    y = out[k:]
    initial = float(y[0])
    step = final_ref - initial
    zero_step = abs(step) < min_step or step == 0.0
    direction = 0 if zero_step else (1 if step > 0 else -1)
    band = band_abs if band_abs is not None else band_frac * abs(step)

    rate, first_centre = _rate_deg_s(t, out, window)
    from_edge = rate[max(k - first_centre, 0) :]
    peak_rate = float(np.max(np.abs(from_edge))) if from_edge.size else _NAN

    n_ss = max(1, math.ceil(ss_frac * y.size))
    ss_error = final_ref - float(np.mean(y[-n_ss:]))

    if zero_step:
        rise = settling = overshoot = peak_time = _NAN
        peak = _NAN
    else:
        t_lo = _first_crossing_s(tt, y, initial + lo * step, direction)
        t_hi = _first_crossing_s(tt, y, initial + hi * step, direction)
        rise = t_hi - t_lo
        settling = _settling_time_s(tt, y - final_ref, band)
        excess = direction * (y - final_ref)
        m = int(np.argmax(excess))
        peak = float(y[m])
        overshoot = 100.0 * max(float(excess[m]), 0.0) / abs(step)
        peak_time = float(tt[m]) if excess[m] > 0.0 else _NAN

    return StepMetrics(
        t_edge_s=float(t[k]),
        direction=direction,
        initial_ref_deg=float(ref[k - 1]) if k > 0 else _NAN,
        final_ref_deg=final_ref,
        initial_deg=initial,
        step_deg=step,
        rise_time_s=float(rise),
        settling_time_s=float(settling),
        settling_band_deg=float(band),
        overshoot_pct=float(overshoot),
        peak_deg=peak,
        peak_time_s=peak_time,
        steady_state_error_deg=ss_error,
        peak_rate_deg_s=peak_rate,
        duration_s=float(tt[-1]),
        n_samples=int(y.size),
    )


def _rise_limits(rise_limits: tuple[float, float]) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in rise_limits)
    except (TypeError, ValueError) as error:
        raise ValueError(
            f"rise_limits: expected two fractions (lo, hi), got {rise_limits!r}"
        ) from error
    if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 <= lo < hi <= 1.0):
        raise ValueError(f"rise_limits: need 0 <= lo < hi <= 1, got {rise_limits!r}")
    return lo, hi


def _first_crossing_s(tt: FloatArray, y: FloatArray, level: float, direction: int) -> float:
    """First time ``y`` reaches ``level`` going in ``direction``, interpolated; nan if never."""
    reached = np.flatnonzero(direction * (y - level) >= 0.0)
    if reached.size == 0:
        return _NAN
    i = int(reached[0])
    if i == 0:
        return float(tt[0])
    y0, y1 = float(y[i - 1]), float(y[i])
    return float(tt[i - 1] + (level - y0) / (y1 - y0) * (tt[i] - tt[i - 1]))


def _settling_time_s(tt: FloatArray, error: FloatArray, band: float) -> float:
    """Last entry into ``|error| <= band`` for good, interpolated; nan if outside at the end."""
    if not (math.isfinite(band) and band > 0.0):
        return _NAN
    outside = np.flatnonzero(np.abs(error) > band)
    if outside.size == 0:
        return 0.0
    j = int(outside[-1])
    if j == error.size - 1:
        return _NAN
    e0, e1 = float(error[j]), float(error[j + 1])
    edge = band if e0 > 0 else -band
    return float(tt[j] + (e0 - edge) / (e0 - e1) * (tt[j + 1] - tt[j]))


# --------------------------------------------------------------------------------------------
# Square waves
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MetricStats(_ToDict):
    """Statistics of one metric over the edges where it is defined (``nan`` ones left out)."""

    n: int
    """Edges where the metric is defined; compare with the summary's ``n_edges``."""
    mean: float
    median: float
    min: float
    max: float
    std: float
    """Sample standard deviation (ddof=1); ``nan`` for fewer than two values."""


@dataclass(frozen=True)
class DirectionSummary(_ToDict):
    """Rising or falling edges of a square wave: per-metric statistics and the edges."""

    direction: Literal["rising", "falling"]
    n_edges: int
    rise_time_s: MetricStats
    settling_time_s: MetricStats
    overshoot_pct: MetricStats
    peak_time_s: MetricStats
    steady_state_error_deg: MetricStats
    peak_rate_deg_s: MetricStats
    edges: tuple[StepMetrics, ...]


@dataclass(frozen=True)
class SquareWaveMetrics(_ToDict):
    """Square-wave response split by edge direction; see :func:`square_wave_metrics`."""

    rising: DirectionSummary
    falling: DirectionSummary
    edges: tuple[StepMetrics, ...]
    """The analysed edges in time order (after discarding and dropping)."""
    n_edges_detected: int
    n_edges_discarded: int
    """Leading edges discarded on request (``discard_edges``)."""
    last_edge_dropped: bool
    """True if the last edge was left out because its segment was truncated."""
    edge_threshold_deg: float
    """Reference jump above which a sample pair counts as an edge, deg."""


def square_wave_metrics(
    t_s: ArrayLike,
    ref_deg: ArrayLike,
    out_deg: ArrayLike,
    *,
    discard_edges: int = 0,
    edge_threshold_deg: float | None = None,
    drop_truncated_last: bool = True,
    rise_limits: tuple[float, float] = (0.1, 0.9),
    settling_band_frac: float | None = 0.02,
    settling_band_deg: float | None = None,
    steady_state_frac: float = 0.1,
    rate_window_samples: int = 11,
    min_step_deg: float = 1e-6,
) -> SquareWaveMetrics:
    """Step metrics of every edge of a square-wave response, summarised per direction.

    Edges are the samples ``i`` where ``|ref[i] - ref[i-1]| > edge_threshold_deg`` (default:
    half the reference's peak-to-peak range); rising if the jump is positive. Each edge's
    segment runs from the sample before the edge to the sample before the next edge (the last
    to the end of the data) and is analysed by :func:`step_metrics` with the same parameters.
    A level already applied on the first sample is not an edge: the data before the first
    detected edge are not analysed.

    ``discard_edges`` leaves out the first N detected edges (the start-up transient). With
    ``drop_truncated_last``, the last edge is left out when its segment is shorter, by more
    than 1.5 sample periods, than the shortest earlier segment of the same direction (the
    recording stopped during that half-period, so its settling and steady state would be
    wrong); with no earlier edge of that direction it is kept.

    The per-direction statistics (:class:`MetricStats`) are over the edges where a metric is
    defined; ``MetricStats.n`` below ``n_edges`` says some edges left it undefined (e.g.
    never settled). Raises ValueError if no edge remains to analyse.
    """
    t, sig = _signals(t_s, 3, ref_deg=ref_deg, out_deg=out_deg)
    ref, out = sig["ref_deg"], sig["out_deg"]
    if isinstance(discard_edges, bool) or not isinstance(discard_edges, int | np.integer):
        raise ValueError(f"discard_edges: must be an integer >= 0, got {discard_edges!r}")
    if discard_edges < 0:
        raise ValueError(f"discard_edges: must be an integer >= 0, got {discard_edges!r}")
    span = float(np.max(ref) - np.min(ref))
    if edge_threshold_deg is None:
        threshold = 0.5 * span
    else:
        threshold = _positive("edge_threshold_deg", edge_threshold_deg, "deg")
    jumps = np.diff(ref)
    if span == 0.0:
        edges_idx = np.zeros(0, dtype=np.int64)
    else:
        edges_idx = np.flatnonzero(np.abs(jumps) > threshold) + 1
    n_detected = int(edges_idx.size)
    if n_detected == 0:
        raise ValueError(
            f"ref_deg: no edge found (no jump larger than {threshold!r} deg between samples)"
        )

    bounds = [*edges_idx.tolist(), t.size]
    segments = [(bounds[j] - 1, bounds[j + 1]) for j in range(n_detected)]
    dt_med = float(np.median(np.diff(t)))
    rising_flags = [jumps[e - 1] > 0 for e in edges_idx.tolist()]

    last_dropped = False
    if drop_truncated_last and n_detected > 1:
        last_dir = rising_flags[-1]
        same = [
            t[stop - 1] - t[start + 1]
            for (start, stop), rising in zip(segments[:-1], rising_flags[:-1], strict=True)
            if rising == last_dir
        ]
        start, stop = segments[-1]
        if same and t[stop - 1] - t[start + 1] < min(same) - 1.5 * dt_med:
            last_dropped = True
    keep = list(range(n_detected - 1 if last_dropped else n_detected))[int(discard_edges) :]
    if not keep:
        raise ValueError(
            f"discard_edges: {discard_edges} of {n_detected} detected edges discarded"
            + (" (and the truncated last one dropped)" if last_dropped else "")
            + "; no edge left to analyse"
        )

    params: dict[str, Any] = {
        "rise_limits": rise_limits,
        "settling_band_frac": settling_band_frac,
        "settling_band_deg": settling_band_deg,
        "steady_state_frac": steady_state_frac,
        "rate_window_samples": rate_window_samples,
        "min_step_deg": min_step_deg,
    }
    analysed: list[tuple[bool, StepMetrics]] = []
    for j in keep:
        start, stop = segments[j]
        metrics = step_metrics(t[start:stop], ref[start:stop], out[start:stop], **params)
        analysed.append((rising_flags[j], metrics))

    def summary(rising: bool) -> DirectionSummary:
        edges = tuple(m for r, m in analysed if r == rising)
        return DirectionSummary(
            direction="rising" if rising else "falling",
            n_edges=len(edges),
            rise_time_s=_stats_summary([e.rise_time_s for e in edges]),
            settling_time_s=_stats_summary([e.settling_time_s for e in edges]),
            overshoot_pct=_stats_summary([e.overshoot_pct for e in edges]),
            peak_time_s=_stats_summary([e.peak_time_s for e in edges]),
            steady_state_error_deg=_stats_summary([e.steady_state_error_deg for e in edges]),
            peak_rate_deg_s=_stats_summary([e.peak_rate_deg_s for e in edges]),
            edges=edges,
        )

    return SquareWaveMetrics(
        rising=summary(True),
        falling=summary(False),
        edges=tuple(m for _, m in analysed),
        n_edges_detected=n_detected,
        n_edges_discarded=min(int(discard_edges), n_detected),
        last_edge_dropped=last_dropped,
        edge_threshold_deg=float(threshold),
    )


# --------------------------------------------------------------------------------------------
# Sine response
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SineResponse(_ToDict):
    """Closed-loop response at one driving frequency; definitions in :func:`sine_response`."""

    freq_hz: float
    mag_ratio: float
    """Output amplitude over reference amplitude at ``freq_hz``."""
    mag_db: float
    """``20 log10(mag_ratio)``, dB."""
    phase_deg: float
    """Output phase minus reference phase at ``freq_hz``, wrapped to (-180, 180], deg."""
    ref_amplitude_deg: float
    out_amplitude_deg: float
    ref_offset_deg: float
    out_offset_deg: float
    thd_pct: float
    """Harmonics 2..``thd_harmonics`` of the output relative to its fundamental, %."""
    thd_harmonics: int
    """Highest harmonic included in the fit and in ``thd_pct`` (capped below Nyquist)."""
    residual_rms_deg: float
    """RMS of the output minus its fitted offset and fundamental (harmonics + noise), deg."""
    ref_residual_rms_deg: float
    """Same for the reference, deg: near 0 for a clean sine setpoint."""
    saturated_pct: float
    """Samples with the current at its limit, %; ``nan`` if no current was given."""
    peak_rate_deg_s: float
    rate_limited: bool
    """Peak output rate reached ``rate_limit_frac`` of ``rate_limit_deg_s``; False if none given."""
    mag_db_uncertainty: float
    """Standard error of ``mag_db`` from the spread of per-cycle estimates, dB."""
    phase_deg_uncertainty: float
    """Standard error of ``phase_deg`` from the spread of per-cycle estimates, deg."""
    cycles_used: int
    settle_s: float
    """Time discarded at the start: ``max(settle_cycles / freq_hz, settle_s)``, s."""
    t_start_s: float
    """Start of the analysis window (first sample at or after it is used), s."""
    t_stop_s: float
    """End of the analysis window, exclusive: ``t_start_s + cycles_used / freq_hz``, s."""
    n_samples: int


def sine_response(
    t_s: ArrayLike,
    ref_deg: ArrayLike,
    out_deg: ArrayLike,
    freq_hz: float,
    *,
    settle_cycles: float = 1.0,
    settle_s: float = 0.0,
    cycles: int | None = None,
    thd_harmonics: int = 10,
    current_a: ArrayLike | None = None,
    current_limit_a: float | None = None,
    saturation_frac: float = 0.99,
    rate_limit_deg_s: float | None = None,
    rate_limit_frac: float = 0.95,
    rate_window_samples: int = 11,
) -> SineResponse:
    """Magnitude, phase and distortion of the response to a sine reference at ``freq_hz``.

    Window: the first ``max(settle_cycles / freq_hz, settle_s)`` seconds after ``t_s[0]`` are
    discarded (the transient: whole periods at low frequency, and at high frequency at least
    the closed loop's settling time, which does not shrink with the period); then ``cycles``
    whole periods are analysed (default: as many as the data hold). A sample
    belongs to the window if ``t_start_s <= t < t_start_s + cycles / freq_hz`` (half-open,
    1e-9 period tolerance for float rounding), so on a uniform grid the window holds
    ``cycles * fs / freq_hz`` samples, rounded up or down by at most one when that is not an
    integer; a period counts as available when the data reach within one sample period of
    its end.

    Estimator: least-squares fit, separately to the reference and to the output, of an offset
    plus harmonics 1..H of ``freq_hz`` (``H = thd_harmonics``, capped below the Nyquist
    frequency of the median sample rate). The fit is exact (to rounding) for a signal that is
    such a sum, whatever the number of samples; on whole periods the harmonics and the offset
    are orthogonal to the fundamental, so distortion does not bias it. With ``Y`` the
    fundamental phasor of the output and ``R`` that of the reference:

    * ``mag_ratio = |Y| / |R|``, ``mag_db = 20 log10(mag_ratio)``;
    * ``phase_deg = angle(Y / R)`` in degrees wrapped to (-180, 180] (negative = lag);
    * ``thd_pct = 100 * sqrt(sum_{h=2..H} |Y_h|^2) / |Y|`` (harmonics, not the residual;
      the residual, which includes noise, is ``residual_rms_deg``);
    * uncertainties: the same fit on each whole period separately gives per-cycle ``mag_db``
      and phase; the reported uncertainty is their standard deviation over ``sqrt(cycles)``
      (standard error of the mean), ``nan`` for a single cycle;
    * ``saturated_pct``: percentage of window samples with ``|current_a| >= saturation_frac *
      current_limit_a`` (both must be given, or neither);
    * ``peak_rate_deg_s``: peak ``|d out/dt|`` in the window, as in :func:`step_metrics`
      (``rate_window_samples`` moving window); ``rate_limited`` is True when it reaches
      ``rate_limit_frac * rate_limit_deg_s`` (default within 5 % of the fin rate limit), False
      when no limit is given.

    Raises:
        ValueError: naming the argument, for malformed arrays or parameters, too little data
            for the settling time plus one period (or the ``cycles`` asked for), a frequency at
            or above Nyquist, or a reference with no sine at ``freq_hz`` (fitted amplitude zero
            or residual above ``MAX_REF_RESIDUAL_FRAC`` of it).
    """
    t, sig = _signals(t_s, 4, ref_deg=ref_deg, out_deg=out_deg, current_a=current_a)
    ref, out = sig["ref_deg"], sig["out_deg"]
    f = _positive("freq_hz", freq_hz, "Hz")
    settle = float(settle_cycles)
    if not (math.isfinite(settle) and settle >= 0.0):
        raise ValueError(f"settle_cycles: must be a finite number >= 0, got {settle_cycles!r}")
    if isinstance(thd_harmonics, bool) or not isinstance(thd_harmonics, int | np.integer):
        raise ValueError(f"thd_harmonics: must be an integer >= 1, got {thd_harmonics!r}")
    if thd_harmonics < 1:
        raise ValueError(f"thd_harmonics: must be an integer >= 1, got {thd_harmonics!r}")
    window = _window("rate_window_samples", rate_window_samples)
    if (current_a is None) != (current_limit_a is None):
        raise ValueError("current_a, current_limit_a: give both or neither")
    sat_frac = _fraction("saturation_frac", saturation_frac)
    rate_frac = _fraction("rate_limit_frac", rate_limit_frac)
    rate_limit = (
        None
        if rate_limit_deg_s is None
        else _positive("rate_limit_deg_s", rate_limit_deg_s, "deg/s")
    )

    dt_med = float(np.median(np.diff(t)))
    nyquist_hz = 0.5 / dt_med
    if f >= nyquist_hz:
        raise ValueError(
            f"freq_hz: {f!r} Hz is not below the Nyquist frequency {nyquist_hz:g} Hz of the data"
        )
    n_harm = max(1, min(int(thd_harmonics), math.ceil(nyquist_hz / f) - 1))

    tol = 1e-9
    settle_time = float(settle_s)
    if not (math.isfinite(settle_time) and settle_time >= 0.0):
        raise ValueError(f"settle_s: must be a finite number >= 0 in s, got {settle_s!r}")
    t_start = float(t[0]) + max(settle / f, settle_time)
    available = math.floor((float(t[-1]) + dt_med - t_start) * f + tol)
    if available < 1:
        raise ValueError(
            f"t_s: {t[-1] - t[0]:.6g} s of data hold no whole period of {freq_hz!r} Hz after "
            f"the {t_start - t[0]:.6g} s settling time"
        )
    if cycles is None:
        n_cycles = available
    else:
        if isinstance(cycles, bool) or not isinstance(cycles, int | np.integer) or cycles < 1:
            raise ValueError(f"cycles: must be an integer >= 1 or None, got {cycles!r}")
        if cycles > available:
            raise ValueError(
                f"cycles: {cycles} asked for but the data hold only {available} whole periods "
                f"after the {t_start - t[0]:.6g} s settling time"
            )
        n_cycles = int(cycles)

    phase_cycles = (t - t_start) * f  # position in periods from the window start
    in_window = (phase_cycles >= -tol) & (phase_cycles < n_cycles - tol)
    tw = t[in_window] - t_start
    refw, outw = ref[in_window], out[in_window]
    omega = 2.0 * math.pi * f
    basis = _harmonic_basis(tw, omega, n_harm)
    ref_coef = _lstsq(basis, refw)
    out_coef = _lstsq(basis, outw)
    r1 = complex(ref_coef[1], -ref_coef[2])
    y1 = complex(out_coef[1], -out_coef[2])

    ref_amp = abs(r1)
    ref_resid = refw - ref_coef[0] - basis[:, 1:3] @ ref_coef[1:3]
    ref_resid_rms = float(np.sqrt(np.mean(ref_resid**2)))
    if ref_amp <= 1e-12 * max(1.0, float(np.max(np.abs(refw)))):
        raise ValueError(f"ref_deg: no component at {f!r} Hz in the analysis window")
    if ref_resid_rms > MAX_REF_RESIDUAL_FRAC * ref_amp:
        raise ValueError(
            f"ref_deg: not a sine at {f!r} Hz in the analysis window (residual rms "
            f"{ref_resid_rms:.3g} deg against an amplitude of {ref_amp:.3g} deg); "
            "check freq_hz"
        )
    h = y1 / r1
    mag_ratio = abs(h)
    mag_db = 20.0 * math.log10(mag_ratio) if mag_ratio > 0.0 else -math.inf
    phase = wrap_phase_deg(math.degrees(math.atan2(h.imag, h.real)))

    out_amp = abs(y1)
    harm = np.hypot(out_coef[3::2], out_coef[4::2])
    thd = 100.0 * float(np.sqrt(np.sum(harm**2))) / out_amp if out_amp > 0.0 else _NAN
    out_resid = outw - out_coef[0] - basis[:, 1:3] @ out_coef[1:3]

    # Per-cycle estimates for the uncertainty.
    cycle_idx = np.floor(phase_cycles[in_window] + tol).astype(np.int64)
    mags_db: list[float] = []
    phases: list[float] = []
    for c in range(n_cycles):
        sel = cycle_idx == c
        if np.count_nonzero(sel) <= basis.shape[1]:
            mags_db, phases = [], []
            break
        rc = _lstsq(basis[sel], refw[sel])
        oc = _lstsq(basis[sel], outw[sel])
        hc = complex(oc[1], -oc[2]) / complex(rc[1], -rc[2])
        mags_db.append(20.0 * math.log10(abs(hc)) if abs(hc) > 0.0 else -math.inf)
        phases.append(math.degrees(math.atan2(hc.imag, hc.real)))
    if len(mags_db) >= 2 and all(math.isfinite(m) for m in mags_db):
        root_n = math.sqrt(len(mags_db))
        mag_unc = float(np.std(mags_db, ddof=1)) / root_n
        phase_dev = wrap_phase_deg(np.asarray(phases) - phase)
        phase_unc = float(np.std(phase_dev, ddof=1)) / root_n
    else:
        mag_unc = phase_unc = _NAN

    if "current_a" in sig and current_limit_a is not None:
        limit_a = _positive("current_limit_a", current_limit_a, "A")
        cur = sig["current_a"][in_window]
        saturated = 100.0 * float(np.mean(np.abs(cur) >= sat_frac * limit_a))
    else:
        saturated = _NAN

    rate, first_centre = _rate_deg_s(t, out, window)
    idx = np.flatnonzero(in_window) - first_centre
    idx = idx[(idx >= 0) & (idx < rate.size)]
    peak_rate = float(np.max(np.abs(rate[idx]))) if idx.size else _NAN
    rate_limited = bool(
        rate_limit is not None and math.isfinite(peak_rate) and peak_rate >= rate_frac * rate_limit
    )

    return SineResponse(
        freq_hz=f,
        mag_ratio=float(mag_ratio),
        mag_db=float(mag_db),
        phase_deg=float(phase),
        ref_amplitude_deg=float(ref_amp),
        out_amplitude_deg=float(out_amp),
        ref_offset_deg=float(ref_coef[0]),
        out_offset_deg=float(out_coef[0]),
        thd_pct=float(thd),
        thd_harmonics=n_harm,
        residual_rms_deg=float(np.sqrt(np.mean(out_resid**2))),
        ref_residual_rms_deg=ref_resid_rms,
        saturated_pct=saturated,
        peak_rate_deg_s=peak_rate,
        rate_limited=rate_limited,
        mag_db_uncertainty=mag_unc,
        phase_deg_uncertainty=phase_unc,
        cycles_used=n_cycles,
        settle_s=t_start - float(t[0]),
        t_start_s=t_start,
        t_stop_s=t_start + n_cycles / f,
        n_samples=int(tw.size),
    )


def _harmonic_basis(t: FloatArray, omega: float, n_harm: int) -> FloatArray:
    """Columns: 1, cos(w t), sin(w t), cos(2 w t), sin(2 w t), ..."""
    cols = [np.ones_like(t)]
    for h in range(1, n_harm + 1):
        cols.append(np.cos(h * omega * t))
        cols.append(np.sin(h * omega * t))
    return np.column_stack(cols)


def _lstsq(basis: FloatArray, y: FloatArray) -> FloatArray:
    coef, *_ = np.linalg.lstsq(basis, y, rcond=None)
    return np.asarray(coef, dtype=np.float64)


def unwrap_phase_deg(phases_deg: ArrayLike) -> FloatArray:
    """Unwrap phases (deg) ordered by increasing frequency, keeping the first as it is.

    Each later point is shifted by a multiple of 360 deg so that it is within 180 deg of the
    previous one; a lag growing past -180 deg thus continues to -200, -270, ... instead of
    jumping to +160. Valid if adjacent frequencies differ in phase by less than 180 deg.
    """
    arr = _series("phases_deg", phases_deg)
    if arr.size == 0:
        return arr
    return np.unwrap(arr, period=360.0)


# --------------------------------------------------------------------------------------------
# Broadband response (chirp, multisine)
# --------------------------------------------------------------------------------------------

#: A line whose coherence is below this is flagged (and not used for the figures of merit).
COHERENCE_MIN = 0.9


@dataclass(frozen=True)
class BroadbandResponse(_ToDict):
    """Closed-loop response at the lines of a broadband (periodic) excitation; definitions in
    :func:`broadband_response`. Per-line values are tuples in the order of ``freq_hz``."""

    freq_hz: tuple[float, ...]
    mag_ratio: tuple[float, ...]
    mag_db: tuple[float, ...]
    phase_deg: tuple[float, ...]
    """Wrapped to (-180, 180], deg (unwrapped across the sweep by :func:`summarise_points`)."""
    coherence: tuple[float, ...]
    low_coherence: tuple[bool, ...]
    mag_db_uncertainty: tuple[float, ...]
    phase_deg_uncertainty: tuple[float, ...]
    segments: int
    """Segments averaged (one period each, half overlapping)."""
    segment_s: float
    smoothing_bins: int
    """Bins summed on each side of a line (frequency smoothing), so ``2 m + 1`` bins a line."""
    averages: int
    """``segments * (2 smoothing_bins + 1)``: the spectra averaged at each line."""
    coherence_min: float
    t_start_s: float
    """Start of the analysed record (after the settling time), s."""
    t_stop_s: float
    """End of the last segment, exclusive, s."""
    n_samples: int


def broadband_response(
    t_s: ArrayLike,
    ref_deg: ArrayLike,
    out_deg: ArrayLike,
    freqs_hz: ArrayLike,
    *,
    period_s: float,
    settle_s: float = 0.0,
    smoothing_bins: int = 2,
    coherence_min: float = COHERENCE_MIN,
) -> BroadbandResponse:
    """The frequency response ``H1 = Sxy / Sxx`` of ``out_deg`` to ``ref_deg`` at ``freqs_hz``,
    from a periodic excitation (period ``period_s``: a periodic chirp or a multisine), and the
    coherence of every line.

    * Record: the samples from ``t_s[0] + settle_s`` (the transient discarded); it must be
      evenly sampled (no telemetry gap) and hold at least one period.
    * Spectra: ``scipy.signal.csd`` / ``welch`` with one-period segments (``nperseg`` =
      ``period_s`` in samples, which must be whole), half overlapping, a rectangular window
      and no detrending: on a periodic steady state every segment holds whole periods of every
      line, so there is no leakage at the multiples of ``1 / period_s`` (the bins).
    * Frequency smoothing (Daniell): at a line, ``Sxy``, ``Sxx`` and ``Syy`` are summed over the
      ``2 m + 1`` bins centred on it (``m = smoothing_bins``, clipped at the ends). For a
      linear system this changes nothing beyond noise, where ``H`` is smooth over the band;
      for a nonlinear one (friction, backlash) it averages out the distortion products, which
      a chirp puts at every bin with a phase that turns from bin to bin.
    * ``H1 = sum Sxy / sum Sxx`` (the output over the reference: negative phase = lag);
      ``coherence = |sum Sxy|^2 / (sum Sxx sum Syy)``; a line below ``coherence_min`` is
      flagged ``low_coherence``.
    * Uncertainty (random error of H1, Bendat & Piersol): ``e = sqrt(1 - g) / sqrt(2 n g)``
      with ``g`` the coherence and ``n = averages``; ``mag_db_uncertainty = 20 log10(e) `` in
      the small-error form ``(20 / ln 10) e`` dB, ``phase_deg_uncertainty = degrees(e)``.
      Overlapping segments are not independent: these are indications, not bounds.

    Raises ValueError naming the argument: malformed arrays, uneven sampling, a period that is
    not a whole number of samples, too little data after ``settle_s``, a frequency that is not
    a whole multiple of ``1 / period_s`` or not below Nyquist, or no excitation at a line.
    """
    t, sig = _signals(t_s, 8, ref_deg=ref_deg, out_deg=out_deg)
    ref, out = sig["ref_deg"], sig["out_deg"]
    period = _positive("period_s", period_s, "s")
    settle = float(settle_s)
    if not (math.isfinite(settle) and settle >= 0.0):
        raise ValueError(f"settle_s: must be a finite number >= 0 in s, got {settle_s!r}")
    if isinstance(smoothing_bins, bool) or not isinstance(smoothing_bins, int | np.integer):
        raise ValueError(f"smoothing_bins: must be an integer >= 0, got {smoothing_bins!r}")
    if smoothing_bins < 0:
        raise ValueError(f"smoothing_bins: must be an integer >= 0, got {smoothing_bins!r}")
    gamma_min = _fraction("coherence_min", coherence_min)
    freqs = _series("freqs_hz", freqs_hz)
    if freqs.size == 0 or np.any(freqs <= 0.0):
        raise ValueError("freqs_hz: give at least one frequency, every one > 0 Hz")
    dt = np.diff(t)
    dt_med = float(np.median(dt))
    uneven = np.flatnonzero(np.abs(dt - dt_med) > 0.01 * dt_med)
    if uneven.size:
        i = int(uneven[0])
        raise ValueError(
            f"t_s: not evenly sampled: a step of {dt[i]:.6g} s at t = {t[i]:.6g} s where the "
            f"samples are {dt_med:.6g} s apart (a telemetry gap?); the broadband estimate "
            "needs an unbroken record"
        )
    fs = 1.0 / dt_med
    per_samples = period * fs
    nperseg = round(per_samples)
    if abs(per_samples - nperseg) > 1e-6 * per_samples or nperseg < 8:
        raise ValueError(
            f"period_s: {period!r} s is {per_samples:.6g} samples at {fs:g} Hz; it must be a "
            "whole number of samples (>= 8)"
        )
    bins = freqs * period
    index = np.rint(bins).astype(np.int64)
    off_grid = np.flatnonzero(np.abs(bins - index) > 1e-6 * np.maximum(1.0, bins))
    if off_grid.size or np.any(index < 1):
        f_bad = float(freqs[off_grid[0]] if off_grid.size else freqs[np.argmin(index)])
        raise ValueError(
            f"freqs_hz: {f_bad!r} Hz is not a whole multiple of 1 / period_s = {1 / period:g} Hz"
        )
    if np.any(index >= nperseg // 2):
        raise ValueError(
            f"freqs_hz: {float(freqs.max())!r} Hz is not below the Nyquist frequency "
            f"{fs / 2:g} Hz of the data"
        )
    start = int(np.searchsorted(t, t[0] + settle - 1e-9 * dt_med))
    available = t.size - start
    if available < nperseg:
        raise ValueError(
            f"t_s: {t[-1] - t[0] + dt_med:.6g} s of data hold no whole period of {period:g} s "
            f"after the {settle:g} s settling time"
        )
    hop = nperseg - nperseg // 2
    segments = 1 + (available - nperseg) // hop
    used = nperseg + (segments - 1) * hop
    x = ref[start : start + used]
    y = out[start : start + used]
    import scipy.signal

    common: dict[str, Any] = dict(
        fs=fs, window="boxcar", nperseg=nperseg, noverlap=nperseg // 2, detrend=False
    )
    _, pxy = scipy.signal.csd(x, y, **common)
    _, pxx = scipy.signal.welch(x, **common)
    _, pyy = scipy.signal.welch(y, **common)
    m = int(smoothing_bins)
    sxy = np.empty(index.size, dtype=np.complex128)
    sxx = np.empty(index.size)
    syy = np.empty(index.size)
    for j, k in enumerate(index):
        lo, hi = max(1, int(k) - m), min(pxx.size - 1, int(k) + m) + 1
        sxy[j] = pxy[lo:hi].sum()
        sxx[j] = pxx[lo:hi].sum()
        syy[j] = pyy[lo:hi].sum()
    floor = 1e-12 * float(np.max(pxx[1:])) if pxx.size > 1 else 0.0
    dead = np.flatnonzero(sxx <= floor)
    if dead.size:
        raise ValueError(
            f"ref_deg: no excitation at {float(freqs[dead[0]])!r} Hz in the analysed record"
        )
    h = sxy / sxx
    with np.errstate(divide="ignore", invalid="ignore"):
        gamma = np.where(syy > 0.0, np.abs(sxy) ** 2 / (sxx * syy), 0.0)
    gamma = np.clip(gamma, 0.0, 1.0)
    averages = segments * (2 * m + 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        error = np.sqrt(1.0 - gamma) / np.sqrt(2.0 * averages * gamma)
    mag = np.abs(h)
    with np.errstate(divide="ignore"):
        mag_db = 20.0 * np.log10(mag)
    return BroadbandResponse(
        freq_hz=tuple(float(f) for f in freqs),
        mag_ratio=tuple(float(v) for v in mag),
        mag_db=tuple(float(v) for v in mag_db),
        phase_deg=tuple(float(wrap_phase_deg(math.degrees(math.atan2(v.imag, v.real)))) for v in h),
        coherence=tuple(float(v) for v in gamma),
        low_coherence=tuple(bool(v < gamma_min) for v in gamma),
        mag_db_uncertainty=tuple(float(20.0 / math.log(10.0) * e) for e in error),
        phase_deg_uncertainty=tuple(float(math.degrees(e)) for e in error),
        segments=int(segments),
        segment_s=nperseg / fs,
        smoothing_bins=m,
        averages=int(averages),
        coherence_min=gamma_min,
        t_start_s=float(t[start]),
        t_stop_s=float(t[start]) + used / fs,
        n_samples=int(used),
    )


# --------------------------------------------------------------------------------------------
# Sweeps
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SweepPoint(_ToDict):
    """One frequency of a sweep, with the phase unwrapped across the sweep."""

    freq_hz: float
    mag_ratio: float
    mag_db: float
    phase_deg: float
    """Unwrapped from the lowest frequency of the sweep, deg (may be below -180)."""
    mag_db_uncertainty: float
    phase_deg_uncertainty: float
    thd_pct: float
    saturated_pct: float
    rate_limited: bool
    coherence: float = _NAN
    """Of the broadband estimate at this line (:func:`broadband_response`); ``nan`` for a
    stepped sine, which measures one frequency at a time."""
    low_coherence: bool = False
    """Coherence below the threshold: shown, but not used for the figures of merit."""


@dataclass(frozen=True)
class SweepSummary(_ToDict):
    """Closed-loop frequency response over a sweep; definitions in :func:`summarise_sweep`."""

    points: tuple[SweepPoint, ...]
    """By increasing frequency."""
    freq_min_hz: float
    freq_max_hz: float
    bandwidth_hz: float
    bandwidth_is_lower_bound: bool
    """True when the magnitude stayed above the drop over the whole sweep: ``bandwidth_hz`` is
    then ``nan`` and the bandwidth is above ``freq_max_hz``."""
    bandwidth_drop_db: float
    phase_90_hz: float
    peak_mag_db: float
    peak_freq_hz: float
    first_rate_limited_hz: float
    """Lowest frequency flagged ``rate_limited``; ``nan`` if none."""

    @property
    def freq_hz(self) -> FloatArray:
        """Frequencies of the points, Hz."""
        return np.array([p.freq_hz for p in self.points])

    @property
    def mag_db(self) -> FloatArray:
        """Magnitudes of the points, dB."""
        return np.array([p.mag_db for p in self.points])

    @property
    def phase_deg(self) -> FloatArray:
        """Unwrapped phases of the points, deg."""
        return np.array([p.phase_deg for p in self.points])


def summarise_sweep(
    points: Sequence[SineResponse], *, bandwidth_drop_db: float = -3.0
) -> SweepSummary:
    """Sort a sweep by frequency, unwrap its phase and extract the figures of merit.

    * ``bandwidth_hz``: the lowest frequency at which ``mag_db`` falls to
      ``bandwidth_drop_db`` (-3 dB, absolute: relative to a unit output/reference ratio, not
      to the low-frequency magnitude), interpolated linearly in dB against log10(frequency)
      between the last point above and the first point at or below. ``nan`` if the
      magnitude never gets there (``bandwidth_is_lower_bound`` True: the bandwidth exceeds
      the sweep) or is already there at the lowest frequency (flag False).
    * ``phase_90_hz``: likewise for the unwrapped phase reaching -90 deg; ``nan`` if never
      within the sweep or already at the lowest frequency.
    * ``peak_mag_db``/``peak_freq_hz``: the largest magnitude of the sweep (a resonance if
      above 0 dB) and its frequency, at the measured points (not interpolated).

    Raises ValueError for an empty sweep or two points at the same frequency.
    """
    if len(points) == 0:
        raise ValueError("points: the sweep is empty")
    drop = float(bandwidth_drop_db)
    sweep_points = [
        SweepPoint(
            freq_hz=p.freq_hz,
            mag_ratio=p.mag_ratio,
            mag_db=p.mag_db,
            phase_deg=p.phase_deg,
            mag_db_uncertainty=p.mag_db_uncertainty,
            phase_deg_uncertainty=p.phase_deg_uncertainty,
            thd_pct=p.thd_pct,
            saturated_pct=p.saturated_pct,
            rate_limited=p.rate_limited,
        )
        for p in points
    ]
    return summarise_points(sweep_points, bandwidth_drop_db=drop)


def summarise_points(
    points: Sequence[SweepPoint], *, bandwidth_drop_db: float = -3.0
) -> SweepSummary:
    """:func:`summarise_sweep` on points already made (a broadband estimate's lines, phases
    wrapped or not): sorted, the phase unwrapped, the figures of merit taken over the points
    **not** flagged ``low_coherence`` (a flagged line is kept in ``points``, shown, never used:
    with every line flagged the figures are ``nan``)."""
    if len(points) == 0:
        raise ValueError("points: the sweep is empty")
    drop = float(bandwidth_drop_db)
    if not (math.isfinite(drop) and drop < 0.0):
        raise ValueError(
            f"bandwidth_drop_db: must be a negative number of dB, got {bandwidth_drop_db!r}"
        )
    ordered = sorted(points, key=lambda p: p.freq_hz)
    freq_all = np.array([p.freq_hz for p in ordered])
    dup = np.flatnonzero(np.diff(freq_all) <= 0.0)
    if dup.size:
        raise ValueError(f"points: two responses at {float(freq_all[dup[0]])!r} Hz")
    phase_all = unwrap_phase_deg([p.phase_deg for p in ordered])
    sweep_points = tuple(
        replace(p, phase_deg=float(ph)) for p, ph in zip(ordered, phase_all, strict=True)
    )
    good = [p for p in sweep_points if not p.low_coherence]
    freq = np.array([p.freq_hz for p in good])
    mag = np.array([p.mag_db for p in good])
    phase = np.array([p.phase_deg for p in good])
    limited = [p.freq_hz for p in good if p.rate_limited]
    if good:
        finite_mag = np.where(np.isfinite(mag), mag, -np.inf)
        i_peak = int(np.argmax(finite_mag))
        bandwidth = _first_fall_hz(freq, mag, drop)
        # above the sweep only if the highest line is one used (else: unknown, nan and False)
        lower_bound = bool(np.all(mag > drop)) and not sweep_points[-1].low_coherence
        phase_90 = _first_fall_hz(freq, phase, -90.0)
        peak_mag, peak_freq = float(mag[i_peak]), float(freq[i_peak])
    else:
        bandwidth = phase_90 = peak_mag = peak_freq = _NAN
        lower_bound = False
    return SweepSummary(
        points=sweep_points,
        freq_min_hz=float(freq_all[0]),
        freq_max_hz=float(freq_all[-1]),
        bandwidth_hz=bandwidth,
        bandwidth_is_lower_bound=lower_bound,
        bandwidth_drop_db=drop,
        phase_90_hz=phase_90,
        peak_mag_db=peak_mag,
        peak_freq_hz=peak_freq,
        first_rate_limited_hz=float(limited[0]) if limited else _NAN,
    )


def _first_fall_hz(freq: FloatArray, values: FloatArray, level: float) -> float:
    """First frequency where ``values`` fall to ``level``, interpolated in log-frequency."""
    at_or_below = np.flatnonzero(values <= level)
    if at_or_below.size == 0 or at_or_below[0] == 0:
        return _NAN
    i = int(at_or_below[0])
    x0, x1 = math.log10(freq[i - 1]), math.log10(freq[i])
    v0, v1 = float(values[i - 1]), float(values[i])
    if not math.isfinite(v1):
        return float(freq[i])
    return float(10.0 ** (x0 + (level - v0) / (v1 - v0) * (x1 - x0)))


@dataclass(frozen=True)
class SweepComparison(_ToDict):
    """Sweep ``b`` against sweep ``a`` (e.g. modified PID against PID): all deltas are b - a."""

    freq_hz: tuple[float, ...]
    """Frequencies present in both sweeps, Hz."""
    mag_db_a: tuple[float, ...]
    mag_db_b: tuple[float, ...]
    delta_mag_db: tuple[float, ...]
    phase_deg_a: tuple[float, ...]
    phase_deg_b: tuple[float, ...]
    delta_phase_deg: tuple[float, ...]
    """Wrapped to (-180, 180], so a different unwrapping of the two sweeps cannot add 360."""
    delta_bandwidth_hz: float
    """``nan`` if either bandwidth is undefined (see the summaries' flags)."""
    delta_phase_90_hz: float
    delta_peak_mag_db: float
    freq_only_in_a_hz: tuple[float, ...]
    freq_only_in_b_hz: tuple[float, ...]
    a: SweepSummary
    b: SweepSummary


def compare_sweeps(
    a: SweepSummary | Sequence[SineResponse],
    b: SweepSummary | Sequence[SineResponse],
    *,
    freq_rtol: float = 1e-6,
) -> SweepComparison:
    """Per-frequency and summary differences ``b - a`` between two sweeps.

    Sequences of :class:`SineResponse` are summarised first with :func:`summarise_sweep`.
    Frequencies are matched when they agree within ``freq_rtol`` (relative); unmatched ones
    are listed. Raises ValueError if the sweeps share no frequency.
    """
    sa = a if isinstance(a, SweepSummary) else summarise_sweep(a)
    sb = b if isinstance(b, SweepSummary) else summarise_sweep(b)
    rtol = _positive("freq_rtol", freq_rtol, "(relative)")
    pairs: list[tuple[SweepPoint, SweepPoint]] = []
    used_b: set[int] = set()
    only_a: list[float] = []
    for pa in sa.points:
        match = next(
            (
                j
                for j, pb in enumerate(sb.points)
                if j not in used_b and abs(pb.freq_hz - pa.freq_hz) <= rtol * pa.freq_hz
            ),
            None,
        )
        if match is None:
            only_a.append(pa.freq_hz)
        else:
            used_b.add(match)
            pairs.append((pa, sb.points[match]))
    if not pairs:
        raise ValueError("a, b: the two sweeps have no frequency in common")
    only_b = [pb.freq_hz for j, pb in enumerate(sb.points) if j not in used_b]
    return SweepComparison(
        freq_hz=tuple(pa.freq_hz for pa, _ in pairs),
        mag_db_a=tuple(pa.mag_db for pa, _ in pairs),
        mag_db_b=tuple(pb.mag_db for _, pb in pairs),
        delta_mag_db=tuple(pb.mag_db - pa.mag_db for pa, pb in pairs),
        phase_deg_a=tuple(pa.phase_deg for pa, _ in pairs),
        phase_deg_b=tuple(pb.phase_deg for _, pb in pairs),
        delta_phase_deg=tuple(
            float(wrap_phase_deg(pb.phase_deg - pa.phase_deg)) for pa, pb in pairs
        ),
        delta_bandwidth_hz=sb.bandwidth_hz - sa.bandwidth_hz,
        delta_phase_90_hz=sb.phase_90_hz - sa.phase_90_hz,
        delta_peak_mag_db=sb.peak_mag_db - sa.peak_mag_db,
        freq_only_in_a_hz=tuple(only_a),
        freq_only_in_b_hz=tuple(only_b),
        a=sa,
        b=sb,
    )


# --------------------------------------------------------------------------------------------
# Motor side
# --------------------------------------------------------------------------------------------
