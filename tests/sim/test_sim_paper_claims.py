"""The paper's claims, from the physics, with its gains (Kp 1.5, Ki 0.1, Kd 0.1).

* Square wave +-10 deg, 0.5 Hz: the modified PID settles faster than the PID (paper: about
  100 ms).
* Sine 10 deg: closed-loop magnitude near 0 dB well below 2 Hz, rolling off above ~2.3 Hz
  where the motor speed limit (144 deg/s at the fin) caps the fin rate.

Settling band. With these gains the loop cannot settle within 0.3 deg in a half period: moving
up against the torsion bar, the motor needs (Ta + Tf)/N = 0.073 N m, i.e. 1.09 V of the 2.5 V
range, which the P term only gives at 0.72 deg of error (mPID: 0.52 deg); Ki = 0.1 V/(deg s)
removes that in ~15 s, not 1 s. The band used here, 1.0 deg (5 % of the 20 deg edge), holds
the PID's droop plus half the backlash (0.82 deg); `test_settling_band_holds_the_droop` checks
that arithmetic from the parameters.
"""

from __future__ import annotations

import numpy as np

from sim_obc.params import Params
from sim_obc.simulate import simulate_waveform

P = Params()
GAINS = {"kp": 1.5, "ki": 0.1, "kd": 0.1}
BAND_DEG = 1.0


def settling_times_s(data: dict[str, np.ndarray], freq_hz: float, band_deg: float) -> list[float]:
    """Per edge after the first: time from the edge until |fin - ref| stays within the band
    for the rest of the half period (the half period if it never does)."""
    t, err = data["t_s"], np.abs(data["fin_deg"] - data["ref_deg"])
    half = 0.5 / freq_hz
    dt = t[1] - t[0]
    out = []
    for k in range(1, round(t[-1] / half + 0.5)):
        idx = np.nonzero((t >= k * half - dt / 2) & (t < (k + 1) * half - dt / 2))[0]
        outside = idx[err[idx] > band_deg]
        out.append(0.0 if outside.size == 0 else float(t[outside[-1]] - k * half + dt))
    return out


def final_error_deg(data: dict[str, np.ndarray], freq_hz: float) -> float:
    """Mean |fin - ref| over the last 50 ms of each half period after the first."""
    t, err = data["t_s"], np.abs(data["fin_deg"] - data["ref_deg"])
    half = 0.5 / freq_hz
    vals = [
        err[(t > k * half - 0.05) & (t < k * half)].mean()
        for k in range(2, round(t[-1] / half) + 1)
    ]
    return float(np.mean(vals))


def magnitude_db(data: dict[str, np.ndarray], freq_hz: float, settle_cycles: int) -> float:
    """Fin over reference at the driving frequency, least-squares fit on whole cycles."""
    t = data["t_s"]
    n_cycles = int(t[-1] * freq_hz + 1e-9) - settle_cycles
    m = (t >= settle_cycles / freq_hz) & (t < (settle_cycles + n_cycles) / freq_hz)
    ph = 2 * np.pi * freq_hz * t[m]
    basis = np.column_stack([np.sin(ph), np.cos(ph), np.ones_like(ph)])
    fy = np.linalg.lstsq(basis, data["fin_deg"][m], rcond=None)[0]
    fr = np.linalg.lstsq(basis, data["ref_deg"][m], rcond=None)[0]
    return float(20 * np.log10(np.hypot(fy[0], fy[1]) / np.hypot(fr[0], fr[1])))


def test_settling_band_holds_the_droop() -> None:
    m, c = P.mechanics, P.controller
    volts_per_nm_at_fin = P.driver.full_scale_v / (P.peak_motor_torque_nm * m.gear_ratio_n0)
    u_needed_v = (m.ta_max_nm + m.friction_tf_nm) * volts_per_nm_at_fin
    droop_pid_deg = u_needed_v / c.kp_v_per_deg
    assert 0.7 < droop_pid_deg < 0.75
    assert droop_pid_deg + m.backlash_deg / 2 < BAND_DEG


def test_modified_pid_settles_a_square_wave_faster() -> None:
    runs = {
        kind: simulate_waveform(P, "square", 10.0, 0.5, 5.0, controller=kind, **GAINS)
        for kind in ("pid", "mpid")
    }
    ts = {kind: settling_times_s(d, 0.5, BAND_DEG) for kind, d in runs.items()}
    fe = {kind: final_error_deg(d, 0.5) for kind, d in runs.items()}
    msg = (
        f"settling to {BAND_DEG} deg per edge: PID {np.round(ts['pid'], 3)} s, "
        f"mPID {np.round(ts['mpid'], 3)} s; final |error| PID {fe['pid']:.3f} deg, "
        f"mPID {fe['mpid']:.3f} deg"
    )
    print(msg)
    half = 1.0
    assert max(ts["pid"]) < half and max(ts["mpid"]) < half, msg  # both do settle in the band
    assert np.mean(ts["pid"]) - np.mean(ts["mpid"]) > 0.05, msg
    assert all(m < p for m, p in zip(ts["mpid"], ts["pid"], strict=True)), msg
    assert fe["mpid"] < fe["pid"], msg  # and is more accurate at the end of the half period
    # Both controllers slew at the rate limit on the 20 deg edges.
    for d in runs.values():
        assert d["rate_limited"].any()


def test_sine_magnitude_flat_then_rate_limited() -> None:
    mags: dict[str, dict[float, float]] = {"pid": {}, "mpid": {}}
    peak_rate: dict[float, float] = {}
    for f in (0.5, 1.5, 2.0, 3.0):
        settle = 1 if f < 1.0 else 2
        duration = (settle + 3) / f
        for kind in mags:
            d = simulate_waveform(P, "sine", 10.0, f, duration, controller=kind, **GAINS)
            mags[kind][f] = magnitude_db(d, f, settle)
            if kind == "pid":
                peak_rate[f] = float(np.max(np.abs(np.diff(d["fin_deg"]))) / (d["t_s"][1]))
    msg = f"magnitudes dB {mags}; PID peak fin rate deg/s {peak_rate}"
    print(msg)
    for kind in mags:
        for f in (0.5, 1.5, 2.0):
            assert abs(mags[kind][f]) < 1.0, msg  # near 0 dB well below the rate limit
        assert mags[kind][3.0] < mags[kind][1.5] - 0.8, msg  # roll-off above ~2.3 Hz
    limit = P.fin_rate_max_deg_s
    assert peak_rate[1.5] < 0.8 * limit, msg  # 94 deg/s needed: not rate limited
    assert abs(peak_rate[3.0] - limit) < 0.02 * limit, msg  # 188 deg/s needed: capped at 144
