"""step_metrics and square_wave_metrics against analytic first- and second-order responses.

References are computed independently of the code under test: closed forms where they exist
(first order: 10-90 % rise = tau ln 9, 2 % settling = tau ln 50; second order: overshoot,
peak time, peak rate) and root finding on the analytic response on a fine grid otherwise.
Tolerances are one sample period (2 ms) for noise-free data; with sensor noise they add the
time the noise can shift a crossing, 4 sigma / |slope at the crossing|.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, fields

import numpy as np
import pytest
import scipy.signal
from scipy.optimize import brentq

from bench.analysis import StepMetrics, square_wave_metrics, step_metrics

FS_HZ = 500.0
DT_S = 1.0 / FS_HZ
STEP_DEG = 20.0


@dataclass(frozen=True)
class SecondOrder:
    """Unit-gain underdamped second order, step of ``step_deg`` at t = 0."""

    zeta: float
    fn_hz: float
    step_deg: float = STEP_DEG

    @property
    def wn(self) -> float:
        return 2.0 * math.pi * self.fn_hz

    @property
    def wd(self) -> float:
        return self.wn * math.sqrt(1.0 - self.zeta**2)

    def y(self, t: np.ndarray | float) -> np.ndarray:
        tc = np.clip(t, 0.0, None)
        k = 1.0 / math.sqrt(1.0 - self.zeta**2)
        decay = np.exp(-self.zeta * self.wn * tc)
        resp = 1.0 - k * decay * np.sin(self.wd * tc + math.acos(self.zeta))
        return np.where(np.asarray(t) >= 0.0, self.step_deg * resp, 0.0)

    def dy(self, t: float) -> float:
        k = self.wn / math.sqrt(1.0 - self.zeta**2)
        return self.step_deg * k * math.exp(-self.zeta * self.wn * t) * math.sin(self.wd * t)

    def d2y_abs_max(self) -> float:
        return self.step_deg * self.wn**2

    @property
    def peak_time_s(self) -> float:
        return math.pi / self.wd

    @property
    def overshoot_pct(self) -> float:
        return 100.0 * math.exp(-math.pi * self.zeta / math.sqrt(1.0 - self.zeta**2))

    @property
    def peak_rate_deg_s(self) -> float:
        return abs(self.dy(math.acos(self.zeta) / self.wd))

    def crossing_s(self, frac: float) -> float:
        """First time the response reaches ``frac`` of the step (monotonic before the peak)."""
        level = frac * self.step_deg
        return brentq(lambda t: float(self.y(t)) - level, 0.0, self.peak_time_s, xtol=1e-12)

    def settling_s(self, band_deg: float) -> float:
        """Last entry into the band, on a 10 us grid refined by root finding."""
        grid = np.arange(0.0, 5.0, 1e-5)
        outside = np.flatnonzero(np.abs(self.y(grid) - self.step_deg) > band_deg)
        j = int(outside[-1])
        return brentq(
            lambda t: abs(float(self.y(t)) - self.step_deg) - band_deg,
            grid[j],
            grid[j + 1],
            xtol=1e-12,
        )


def sampled_edge(duration_s: float = 2.0, pre_s: float = 0.1) -> np.ndarray:
    """500 Hz sample times with the edge exactly on a sample, t = 0."""
    n_pre = round(pre_s * FS_HZ)
    return (np.arange(round(duration_s * FS_HZ)) - n_pre) * DT_S


def reference(t: np.ndarray, before: float, after: float) -> np.ndarray:
    return np.where(t >= 0.0, after, before)


# --------------------------------------------------------------------------------------------
# First order, closed forms
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("tau_s", [0.02, 0.05, 0.1])
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_first_order_noise_free_matches_closed_forms(tau_s: float, sign: float) -> None:
    t = sampled_edge(duration_s=20 * tau_s + 0.2)
    y = sign * STEP_DEG * np.where(t >= 0.0, 1.0 - np.exp(-np.clip(t, 0, None) / tau_s), 0.0)
    m = step_metrics(t, reference(t, 0.0, sign * STEP_DEG), y, rate_window_samples=1)
    assert m.direction == int(sign)
    assert m.t_edge_s == pytest.approx(0.0, abs=1e-12)
    assert m.step_deg == pytest.approx(sign * STEP_DEG)
    assert m.rise_time_s == pytest.approx(tau_s * math.log(9.0), abs=DT_S)
    assert m.settling_time_s == pytest.approx(tau_s * math.log(50.0), abs=DT_S)
    assert m.overshoot_pct == 0.0
    assert math.isnan(m.peak_time_s)
    assert m.steady_state_error_deg == pytest.approx(0.0, abs=1e-3)
    # The true peak rate step/tau is at t = 0+; the first central difference after the edge,
    # (y[2] - y[0]) / (2 dt), sees it through a secant of two samples.
    secant = STEP_DEG * (1.0 - math.exp(-2 * DT_S / tau_s)) / (2 * DT_S)
    assert m.peak_rate_deg_s == pytest.approx(secant, rel=1e-9)


def test_first_order_with_sensor_noise(sensor) -> None:
    tau_s = 0.05
    t = sampled_edge(duration_s=1.5)
    for _ in range(10):
        y = sensor(STEP_DEG * np.where(t >= 0.0, 1.0 - np.exp(-np.clip(t, 0, None) / tau_s), 0.0))
        m = step_metrics(t, reference(t, 0.0, STEP_DEG), y)
        slope_90 = 0.1 * STEP_DEG / tau_s
        slope_10 = 0.9 * STEP_DEG / tau_s
        tol = DT_S + 4 * sensor.sigma_total_deg * (1 / slope_90 + 1 / slope_10)
        assert m.rise_time_s == pytest.approx(tau_s * math.log(9.0), abs=tol)
        band = 0.02 * STEP_DEG
        slope_settle = band / tau_s
        assert m.settling_time_s == pytest.approx(
            tau_s * math.log(50.0), abs=DT_S + 4 * sensor.sigma_total_deg / slope_settle
        )
        # Noise beyond the reference shows as overshoot of a few sigma.
        assert 0.0 <= m.overshoot_pct < 100 * 5 * sensor.sigma_total_deg / STEP_DEG
        assert m.steady_state_error_deg == pytest.approx(0.0, abs=4 * sensor.sigma_total_deg)


# --------------------------------------------------------------------------------------------
# Second order, fine-grid references
# --------------------------------------------------------------------------------------------

SYSTEMS = [SecondOrder(0.5, 2.5), SecondOrder(0.6, 3.0), SecondOrder(0.3, 1.5)]


@pytest.mark.parametrize("plant", SYSTEMS, ids=lambda p: f"zeta{p.zeta}-fn{p.fn_hz}")
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_second_order_noise_free_matches_definitions(plant: SecondOrder, sign: float) -> None:
    t = sampled_edge(duration_s=4.0)
    offset = 5.0  # the step need not start at zero
    y = offset + sign * plant.y(t)
    ref = reference(t, offset, offset + sign * STEP_DEG)
    m = step_metrics(t, ref, y, rate_window_samples=1)
    assert m.initial_ref_deg == offset
    assert m.final_ref_deg == offset + sign * STEP_DEG
    assert m.rise_time_s == pytest.approx(plant.crossing_s(0.9) - plant.crossing_s(0.1), abs=DT_S)
    assert m.settling_time_s == pytest.approx(plant.settling_s(0.02 * STEP_DEG), abs=DT_S)
    assert m.peak_time_s == pytest.approx(plant.peak_time_s, abs=DT_S)
    # The sampled peak misses the true one by at most y'' (dt/2)^2 / 2.
    peak_miss_pct = 100 * plant.d2y_abs_max() * (DT_S / 2) ** 2 / 2 / STEP_DEG
    assert m.overshoot_pct == pytest.approx(plant.overshoot_pct, abs=peak_miss_pct)
    assert m.peak_deg == pytest.approx(
        offset + sign * STEP_DEG * (1 + plant.overshoot_pct / 100),
        abs=STEP_DEG * peak_miss_pct / 100,
    )
    assert m.steady_state_error_deg == pytest.approx(0.0, abs=1e-3)
    # Central difference error: y''' dt^2 / 6, and the samples straddle the true maximum.
    assert m.peak_rate_deg_s == pytest.approx(plant.peak_rate_deg_s, rel=2e-3)


def test_absolute_band_for_backlash() -> None:
    plant = SecondOrder(0.5, 2.5)
    t = sampled_edge(duration_s=4.0)
    m = step_metrics(
        t, reference(t, 0.0, STEP_DEG), plant.y(t), settling_band_deg=0.2, settling_band_frac=0.5
    )
    assert m.settling_band_deg == 0.2  # absolute wins over the fraction
    assert m.settling_time_s == pytest.approx(plant.settling_s(0.2), abs=DT_S)


def test_second_order_with_sensor_noise(sensor) -> None:
    plant = SecondOrder(0.6, 2.5)
    t = sampled_edge(duration_s=3.0)
    sigma = sensor.sigma_total_deg
    rise_ref = plant.crossing_s(0.9) - plant.crossing_s(0.1)
    t_settle = plant.settling_s(0.02 * STEP_DEG)
    settle_tol = DT_S + 4 * sigma / abs(plant.dy(t_settle))
    # Peak-time uncertainty on a flat peak: the noise can move the maximum anywhere the response
    # is within 4 sigma of its peak, |t - tp| < sqrt(2 * 4 sigma / |y''(tp)|), with
    # |y''(tp)| = step * wn^2 * overshoot.
    d2y_peak = plant.step_deg * plant.wn**2 * plant.overshoot_pct / 100
    peak_tol = DT_S + math.sqrt(2 * 4 * sigma / d2y_peak)
    window = 11  # the default
    for _ in range(10):
        m = step_metrics(t, reference(t, 0.0, STEP_DEG), sensor(plant.y(t)))
        assert m.rise_time_s == pytest.approx(rise_ref, abs=DT_S)
        assert m.settling_time_s == pytest.approx(t_settle, abs=settle_tol)
        assert m.overshoot_pct == pytest.approx(plant.overshoot_pct, abs=100 * 4 * sigma / STEP_DEG)
        assert m.peak_time_s == pytest.approx(plant.peak_time_s, abs=peak_tol)
        # Documented: noise on the windowed rate is about sigma / (w dt).
        assert m.peak_rate_deg_s == pytest.approx(
            plant.peak_rate_deg_s, abs=0.005 * plant.peak_rate_deg_s + 4 * sigma / (window * DT_S)
        )


def test_rate_window_reduces_noise_inflation(sensor) -> None:
    """The raw central difference inflates the peak rate; the window brings it back."""
    t = sampled_edge(duration_s=2.0)
    y = sensor(np.full(t.shape, 3.0))
    ref = reference(t, 3.0, 3.0 + 1e-3)  # tiny step: a flat output, only noise moves
    raw = step_metrics(t, ref, y, rate_window_samples=1, min_step_deg=0.0).peak_rate_deg_s
    smooth = step_metrics(t, ref, y, rate_window_samples=11, min_step_deg=0.0).peak_rate_deg_s
    sigma = sensor.sigma_total_deg
    assert raw > 2 * sigma / (math.sqrt(2) * DT_S)  # several deg/s from noise alone
    assert smooth < 5 * sigma / (11 * DT_S)
    assert smooth < raw / 3


# --------------------------------------------------------------------------------------------
# Undefined metrics and input validation
# --------------------------------------------------------------------------------------------


def test_zero_step_gives_nan_edge_metrics() -> None:
    t = sampled_edge(duration_s=1.0)
    ref = np.full(t.shape, 4.0)
    out = np.full(t.shape, 4.0)
    m = step_metrics(t, ref, out)
    assert m.direction == 0
    for name in ("rise_time_s", "settling_time_s", "overshoot_pct", "peak_time_s", "peak_deg"):
        assert math.isnan(getattr(m, name)), name
    assert m.steady_state_error_deg == 0.0
    assert m.peak_rate_deg_s == pytest.approx(0.0, abs=1e-9)
    assert math.isnan(m.initial_ref_deg)  # the reference never changed: segment starts at edge


def test_never_reaching_the_band_or_the_rise_level() -> None:
    t = sampled_edge(duration_s=2.0)
    tau_s = 0.05
    y = 0.8 * STEP_DEG * np.where(t >= 0.0, 1.0 - np.exp(-np.clip(t, 0, None) / tau_s), 0.0)
    m = step_metrics(t, reference(t, 0.0, STEP_DEG), y)
    assert math.isnan(m.rise_time_s)  # 90 % of the step never reached
    assert math.isnan(m.settling_time_s)
    assert m.overshoot_pct == 0.0
    assert math.isnan(m.peak_time_s)
    assert m.steady_state_error_deg == pytest.approx(0.2 * STEP_DEG, abs=1e-6)


def test_undamped_oscillation_never_settles() -> None:
    t = sampled_edge(duration_s=3.0)
    y = np.where(t >= 0.0, STEP_DEG * (1.0 - np.cos(2 * math.pi * 2.0 * t)), 0.0)
    m = step_metrics(t, reference(t, 0.0, STEP_DEG), y)
    assert math.isnan(m.settling_time_s)
    assert m.overshoot_pct == pytest.approx(100.0, abs=0.1)
    # y = step (1 - cos(w t)) reaches 10 % where cos = 0.9 and 90 % where cos = 0.1.
    assert m.rise_time_s == pytest.approx(
        (math.acos(0.1) - math.acos(0.9)) / (2 * math.pi * 2.0), abs=DT_S
    )


def test_inside_band_from_the_edge_settles_at_zero() -> None:
    t = sampled_edge(duration_s=1.0)
    ref = reference(t, 0.0, 1.0)
    out = np.where(t >= 0.0, 1.0 + 0.001 * np.sin(t), 0.0)
    out[t == 0.0] = 0.995  # the output is already 5 mdeg from the new reference at the edge
    m = step_metrics(t, ref, out, settling_band_deg=0.01)
    assert m.step_deg == pytest.approx(0.005)
    assert m.settling_time_s == 0.0


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"out_deg": np.zeros(9)}, "out_deg"),
        ({"ref_deg": np.r_[np.zeros(9), np.nan]}, "ref_deg"),
        ({"t_s": np.r_[np.arange(5), np.arange(5)] * DT_S}, "t_s"),
        ({"t_s": np.zeros((2, 5))}, "t_s"),
        ({"rise_limits": (0.9, 0.1)}, "rise_limits"),
        ({"settling_band_frac": None}, "settling_band"),
        ({"settling_band_frac": 1.5}, "settling_band_frac"),
        ({"settling_band_deg": -0.2}, "settling_band_deg"),
        ({"steady_state_frac": 0.0}, "steady_state_frac"),
        ({"rate_window_samples": 4}, "rate_window_samples"),
    ],
)
def test_invalid_inputs_name_the_argument(kwargs: dict, name: str) -> None:
    args = {
        "t_s": np.arange(10) * DT_S,
        "ref_deg": np.r_[0.0, np.ones(9)],
        "out_deg": np.linspace(0.0, 1.0, 10),
    }
    args.update(kwargs)
    with pytest.raises(ValueError, match=name):
        step_metrics(**args)


def test_edge_on_the_last_sample_is_refused() -> None:
    t = np.arange(10) * DT_S
    with pytest.raises(ValueError, match="ref_deg"):
        step_metrics(t, np.r_[np.zeros(9), 1.0], np.zeros(10))


def test_to_dict_is_json_with_field_names_and_none_for_nan() -> None:
    t = sampled_edge(duration_s=1.0)
    m = step_metrics(t, np.full(t.shape, 1.0), np.full(t.shape, 1.0))
    d = m.to_dict()
    assert list(d) == [f.name for f in fields(StepMetrics)]
    assert d["rise_time_s"] is None
    assert d["direction"] == 0
    json.dumps(d, allow_nan=False)


# --------------------------------------------------------------------------------------------
# Square waves
# --------------------------------------------------------------------------------------------


def square_response(plant: SecondOrder, freq_hz: float, cycles: int, stop_s: float | None = None):
    """+-10 deg square starting high at t = 0 from rest at -10 deg, simulated with a ZOH."""
    stop = cycles / freq_hz if stop_s is None else stop_s
    t = np.arange(round(stop * FS_HZ)) * DT_S
    ref = np.where(np.mod(t * freq_hz + 1e-9, 1.0) < 0.5, 10.0, -10.0)
    num = [plant.wn**2]
    den = [1.0, 2 * plant.zeta * plant.wn, plant.wn**2]
    ss = scipy.signal.StateSpace(*scipy.signal.tf2ss(num, den))
    # Start settled at -10 deg: x such that y = -10 and no velocity.
    x0 = np.linalg.lstsq(np.vstack([ss.C, ss.C @ ss.A]), np.array([-10.0, 0.0]), rcond=None)[0]
    _, y, _ = scipy.signal.lsim(ss, ref, t, X0=x0, interp=False)
    return t, ref, y


def test_square_wave_split_counts_and_per_edge_accuracy() -> None:
    plant = SecondOrder(0.5, 2.5)
    t, ref, y = square_response(plant, freq_hz=0.5, cycles=4)
    sq = square_wave_metrics(t, ref, y)
    # Starts high at t = 0 (not an edge); edges at 1 (fall), 2 (rise), ..., 7 (fall).
    assert sq.n_edges_detected == 7
    assert sq.falling.n_edges == 4
    assert sq.rising.n_edges == 3
    assert not sq.last_edge_dropped
    assert [round(e.t_edge_s, 6) for e in sq.edges] == [1, 2, 3, 4, 5, 6, 7]
    assert [e.direction for e in sq.edges] == [-1, 1, -1, 1, -1, 1, -1]
    rise_ref = plant.crossing_s(0.9) - plant.crossing_s(0.1)
    settle_ref = plant.settling_s(0.02 * STEP_DEG)
    # Each half-period starts from the previous one's response, settled to within its decay.
    residual_deg = STEP_DEG * math.exp(-plant.zeta * plant.wn * 1.0) / math.sqrt(1 - plant.zeta**2)
    for summary in (sq.rising, sq.falling):
        assert summary.rise_time_s.n == summary.n_edges
        assert summary.rise_time_s.mean == pytest.approx(rise_ref, abs=DT_S)
        assert summary.rise_time_s.min <= summary.rise_time_s.median <= summary.rise_time_s.max
        assert summary.settling_time_s.mean == pytest.approx(settle_ref, abs=DT_S)
        assert summary.overshoot_pct.mean == pytest.approx(plant.overshoot_pct, abs=0.05)
        assert summary.peak_time_s.mean == pytest.approx(plant.peak_time_s, abs=DT_S)
        for edge in summary.edges:
            assert abs(edge.step_deg) == pytest.approx(STEP_DEG, abs=residual_deg)


def test_square_wave_discard_and_truncated_last_edge() -> None:
    plant = SecondOrder(0.5, 2.5)
    t, ref, y = square_response(plant, freq_hz=0.5, cycles=4, stop_s=7.4)
    sq = square_wave_metrics(t, ref, y, discard_edges=1)
    assert sq.n_edges_detected == 7
    assert sq.last_edge_dropped  # the fall at 7 s has only 0.4 s of its 1 s half-period
    assert sq.n_edges_discarded == 1
    assert [round(e.t_edge_s, 6) for e in sq.edges] == [2, 3, 4, 5, 6]
    assert (sq.rising.n_edges, sq.falling.n_edges) == (3, 2)
    kept = square_wave_metrics(t, ref, y, drop_truncated_last=False)
    assert len(kept.edges) == 7
    json.dumps(sq.to_dict(), allow_nan=False)


def test_square_wave_never_settled_edges_are_counted_out() -> None:
    plant = SecondOrder(0.1, 1.0)  # lightly damped: does not settle within a 0.5 s half-period
    t, ref, y = square_response(plant, freq_hz=1.0, cycles=3)
    sq = square_wave_metrics(t, ref, y)
    assert sq.rising.settling_time_s.n == 0
    assert math.isnan(sq.rising.settling_time_s.mean)
    assert sq.rising.rise_time_s.n == sq.rising.n_edges


def test_square_wave_without_edges_is_refused() -> None:
    t = np.arange(100) * DT_S
    with pytest.raises(ValueError, match="no edge"):
        square_wave_metrics(t, np.full(100, 10.0), np.zeros(100))
    t, ref, y = square_response(SecondOrder(0.5, 2.5), freq_hz=0.5, cycles=1)
    with pytest.raises(ValueError, match="discard_edges"):
        square_wave_metrics(t, ref, y, discard_edges=5)
