"""The paper's units investigation (issue 13): which reading of Kp = 1.5, Ki = 0.1, Kd = 0.1
fits the paper's Figs 6-11?

The emulator runs its closed loop in-process (``sim_obc.simulate``, paper parameters, encoder
feedback, 2 kHz) for each reading, as the effective continuous gains in V/deg, V/(deg s) and
V s/deg its controllers take (``e_c = e`` for the PID, ``sign(e) sqrt|e|`` for the modified PID,
so a change of the error's unit by a factor s scales the PID's gains by s and the modified
PID's by sqrt(s)):

* ``V/deg`` (today's): the gains as written, on the error in fin degrees;
* ``V/rad``: on the error in radians (s = pi / 180);
* ``V/count``: on the error in motor-encoder counts (s = 1024 N0 / 360 = 1124 counts per fin
  degree);
* ``per-sample I``: V/deg, but the integral a per-sample sum (Ki / T = 2000 Ki);
* ``per-sample I, D``: V/deg, the integral a sum and the derivative a difference per sample
  (Ki / T and Kd T).

Measured against the paper's text (the figures are not in the text we have; their claims are):
Figs 6-7, "when the error is large both controllers have the same behavior" and no overshoot
(section 4.1: "fast, non-overshooting"); Figs 8-9, the steady-state error "eliminated, taking
into account gear backlash" (|error| within the 0.2 deg backlash, half of it on either side)
and the modified PID settling "approximately 100 ms" sooner; Figs 10-11 at 10 deg, 0.1-3 Hz,
the modified PID's bandwidth broader, the response limited by the motor's speed saturation.

    .venv/bin/python scripts/paper_units.py        # prints a table (markdown) and a verdict
"""

from __future__ import annotations

import math

import numpy as np

from bench.analysis import sine_response, square_wave_metrics
from sim_obc.params import Params
from sim_obc.simulate import simulate_waveform

FS_HZ = 2000.0
COUNTS_PER_FIN_DEG = 1024 * 395 / 360
READINGS = {
    "V/deg (today)": (1.0, 1.0, 1.0, 1.0),
    "V/rad": (math.pi / 180, math.pi / 180, math.pi / 180, 1.0),
    "V/count": (COUNTS_PER_FIN_DEG, COUNTS_PER_FIN_DEG, COUNTS_PER_FIN_DEG, 1.0),
    "per-sample I": (1.0, FS_HZ, 1.0, 1.0),
    "per-sample I, D": (1.0, FS_HZ, 1.0 / FS_HZ, 1.0),
}
KP, KI, KD = 1.5, 0.1, 0.1
SINE_FREQS_HZ = (0.5, 1.0, 1.5, 2.0, 2.5, 3.0)


def gains(reading: str, controller: str) -> tuple[float, float, float]:
    s_p, s_i, s_d, _ = READINGS[reading]
    if controller == "mpid" and reading in ("V/rad", "V/count"):
        s_p, s_i, s_d = (math.sqrt(v) for v in (s_p, s_i, s_d))
    return KP * s_p, KI * s_i, KD * s_d


def square(reading: str, controller: str) -> dict[str, float]:
    kp, ki, kd = gains(reading, controller)
    data = simulate_waveform(
        Params(), "square", 10.0, 0.5, 8.0, controller=controller, kp=kp, ki=ki, kd=kd
    )
    bands = {}
    for band in (1.0, 0.2):
        bands[band] = square_wave_metrics(
            data["t_s"],
            data["ref_deg"],
            data["fin_deg"],
            discard_edges=1,
            settling_band_deg=band,
            settling_band_frac=None,
        )
    edges = bands[1.0].edges
    # the error at the end of each half period, and its worst
    end_error = max(abs(e.steady_state_error_deg) for e in edges)
    settle = [e.settling_time_s for e in edges]
    fine = [e.settling_time_s for e in bands[0.2].edges]
    overshoot = max(e.overshoot_pct for e in edges)
    u = np.abs(data["u_v"])
    # oscillation at rest: the fin's peak-to-peak over the last 0.2 s of each half period
    t = data["t_s"]
    ripple = []
    for k in range(2, 16):
        sel = (t >= 0.5 * k - 0.2) & (t < 0.5 * k)
        if np.any(sel):
            ripple.append(float(np.ptp(data["fin_deg"][sel])))
    return {
        "settling_s": float(np.mean(settle)) if all(map(math.isfinite, settle)) else math.nan,
        "settling_fine_s": float(np.mean(fine)) if all(map(math.isfinite, fine)) else math.nan,
        "end_error_deg": end_error,
        "overshoot_pct": overshoot,
        "ripple_deg": max(ripple),
        "u_peak_v": float(u.max()),
    }


def sweep(reading: str, controller: str) -> dict[float, float]:
    kp, ki, kd = gains(reading, controller)
    out = {}
    for f in SINE_FREQS_HZ:
        data = simulate_waveform(
            Params(), "sine", 10.0, f, 4.0 / f, controller=controller, kp=kp, ki=ki, kd=kd
        )
        r = sine_response(data["t_s"], data["ref_deg"], data["fin_deg"], f, settle_cycles=2)
        out[f] = r.mag_db
    return out


def main() -> None:
    print(
        "| reading | controller | Kp, Ki, Kd (effective, V/deg) | settling to 1 deg (s) | "
        "to 0.2 deg (s) | worst end-of-half-period error (deg) | overshoot (%) | fin p-p over "
        "the last 0.2 s of a half period (deg) | "
        "mag at " + ", ".join(f"{f:g}" for f in SINE_FREQS_HZ) + " Hz (dB) |"
    )
    print("|" + "---|" * 9)
    results = {}
    for reading in READINGS:
        for controller in ("pid", "mpid"):
            sq = square(reading, controller)
            sw = sweep(reading, controller)
            results[reading, controller] = (sq, sw)
            kp, ki, kd = gains(reading, controller)
            print(
                f"| {reading} | {controller} | {kp:.4g}, {ki:.4g}, {kd:.4g} | "
                f"{sq['settling_s']:.3f} | {sq['settling_fine_s']:.3f} | "
                f"{sq['end_error_deg']:.3f} | {sq['overshoot_pct']:.1f} | "
                f"{sq['ripple_deg']:.3f} | "
                + ", ".join(f"{sw[f]:+.2f}" for f in SINE_FREQS_HZ)
                + " |"
            )
    print()
    for reading in READINGS:
        (pid_sq, pid_sw), (mpid_sq, mpid_sw) = results[reading, "pid"], results[reading, "mpid"]
        advantage = pid_sq["settling_s"] - mpid_sq["settling_s"]
        within = max(pid_sq["end_error_deg"], mpid_sq["end_error_deg"]) <= 0.2
        broader = mpid_sw[3.0] > pid_sw[3.0]
        print(
            f"{reading}: end-of-half-period error within the 0.2 deg backlash: {within}; "
            f"modified PID settles (1 deg) {advantage * 1e3:.0f} ms sooner (paper ~100); "
            f"overshoot PID {pid_sq['overshoot_pct']:.1f} %, mPID {mpid_sq['overshoot_pct']:.1f} % "
            f"(paper: none); at 3 Hz mPID {'above' if broader else 'not above'} PID "
            f"({mpid_sw[3.0]:+.2f} against {pid_sw[3.0]:+.2f} dB)"
        )


if __name__ == "__main__":
    main()
