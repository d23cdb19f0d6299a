"""Batched closed-loop simulation: many emulated actuators advanced together.

:class:`BatchLoop` holds the state of ``n`` plants, each with its own
:class:`~sim_obc.params.Params` (mechanics, motor, driver, sensors, controller, firmware,
seed), and advances all of them by the same reference, one control tick at a time, in a
compiled kernel. Every plant's telemetry is **bit-for-bit** the one
:class:`~sim_obc.loop.ActuatorLoop` gives for the same parameters and seed
(``tests/sim/test_batch.py`` compares the arrays exactly):

* the kernel is the scalar code of :class:`~sim_obc.plant.Plant.advance_tick`,
  :meth:`~sim_obc.sensors.Sensors.read`, :meth:`~sim_obc.controllers.PositionController.update`,
  :meth:`~sim_obc.driver.Driver.command` and :meth:`~sim_obc.loop.ActuatorLoop.tick`, with the
  same floating-point operations in the same order (no reassociation, no fused multiply-add);
* every derived constant (``1/J``, the friction shares, the end-stop motor angle, the sensor
  scalings, the controller's ``Ki T`` ...) is read from the scalar objects built for the same
  parameters, so it is the same float;
* the transcendental functions (``atan``, ``sinh``, ``cos``, ``exp``) are the C library's, as
  Python's ``math`` module calls them. numpy's own vectorised ``arctan``/``sinh``/``exp`` are
  *not* (they differ in the last bit for about one argument in ten on an AVX-512 machine),
  which is why the kernel is scalar code over arrays rather than numpy array expressions;
* the sensor noise is each plant's own ``PCG64(seed)`` stream, drawn in the same
  ``2 * NOISE_BLOCK`` blocks as :class:`~sim_obc.sensors.Sensors`.

The kernel is compiled with numba (``pip install afc-bench[study]``) when it is installed.
``benchmarks/study.py`` measures it against the single-plant emulator: 10 to 16 times its
speed per core here (550-820 simulated s per wall s on a loaded two-core machine), short of
the 5,000 the study issue asks for. With the default ``cos`` gear model the C library's
``atan(sinh(x))`` at every 10 kHz substep is most of the time (about 50 ns a call here; the
``constant`` model runs about 3.5 times faster), and bit equality rules out replacing it.
Without numba the same kernel runs as plain Python (same results, slower than the scalar
emulator).

Layout: the outer loop of the kernel is over plants and the inner one over the ticks of a
chunk (4096 ticks, one noise block), so each plant's state stays in registers for a whole
chunk; :meth:`BatchLoop.run` advances every plant over the whole reference.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike

from sim_obc.controllers import PositionController
from sim_obc.driver import Driver
from sim_obc.loop import ActuatorLoop
from sim_obc.params import Params
from sim_obc.plant import GD_SERIES_MAX_X, Plant, gd_series
from sim_obc.sensors import NOISE_BLOCK, Sensors

__all__ = ["BATCH_FIELDS", "CHUNK_TICKS", "HAVE_NUMBA", "BatchLoop"]

#: Ticks advanced per kernel call (one noise block: two normals per tick).
CHUNK_TICKS = NOISE_BLOCK

#: Per-plant telemetry fields :meth:`BatchLoop.run` returns (the TickSample fields that differ
#: between plants; ``tick``, ``t_s``, ``ref_deg`` and ``enabled`` are returned once).
BATCH_FIELDS = (
    "fin_deg",
    "gear_deg",
    "motor_deg",
    "motor_speed_rad_s",
    "torsion_torque_nm",
    "encoder_count",
    "pot_raw",
    "pot_deg",
    "load_raw",
    "load_nm",
    "feedback_deg",
    "u_v",
    "current_a",
    "saturated",
    "rate_limited",
    "at_end_stop",
)
_F_OUT = ("fin_deg", "gear_deg", "motor_deg", "motor_speed_rad_s", "torsion_torque_nm")
_F_OUT2 = ("pot_deg", "load_nm", "feedback_deg", "u_v", "current_a")
_I_OUT = ("encoder_count", "pot_raw", "load_raw")
_B_OUT = ("saturated", "rate_limited", "at_end_stop")

# Per-plant float constants (columns of BatchLoop._cf).
(
    _INV_N0,
    _KFIN,
    _TFF,
    _CM,
    _STATIC,
    _B,
    _INV_J,
    _KM,
    _WMAX,
    _THMAX,
    _HB,
    _HOLD,
    _H,
    _TAU,
    _TICK_S,
    _INV_FS,
    _IMAX,
    _CNT_PER_RAD,
    _POT_PER_RAD,
    _POT_PER_SIGMA,
    _LOAD_PER_NM,
    _LOAD_PER_SIGMA,
    _POT_MIN,
    _POT_MAX,
    _LOAD_MIN,
    _LOAD_MAX,
    _ENC_X,
    _POT_LSB,
    _LOAD_LSB,
    _KFIN_LOOP,
    _KP,
    _KI_T,
    _KD_T,
    _BETA,
    _LIM,
    _NF,
) = range(36)
# Per-plant integer constants (columns of BatchLoop._ci).
_COS, _NSUB, _ELEC, _SWITCHING, _FB_ENC, _MODIFIED, _CONDITIONAL, _NI = range(8)
# Float state (columns of BatchLoop._sf): plant, then controller.
_TH, _W, _FIN, _G, _IACT, _INTEG, _DERIV, _PREV_EC, _NSF = range(9)
# Integer state: contact flags, controller memory valid.
_LOWER, _UPPER, _HAS_PREV, _NSI = range(4)

_DEG = 180.0 / math.pi


def _gear(x: float, wide: bool) -> float:
    """The gear-output angle for ``x = theta_m / N0``: :func:`~sim_obc.plant.gudermannian`.

    ``wide`` is a compile-time constant of the kernel: ``False`` when every plant's motor angle
    stays within the series' range, so the C library is never called and the plant loops
    compile to vector code.
    """
    if wide and not -GD_SERIES_MAX_X <= x <= GD_SERIES_MAX_X:
        return math.atan(math.sinh(x))
    return _gd_series(x)


def _kernel(
    cf: np.ndarray,
    ci: np.ndarray,
    sf: np.ndarray,
    si: np.ndarray,
    ref: np.ndarray,
    ref_per_plant: bool,
    enabled: np.ndarray,
    noise: np.ndarray,
    k_first: int,
    record_every: int,
    rec_first: int,
    out_f: np.ndarray,
    out_i: np.ndarray,
    out_b: np.ndarray,
    first_stop: np.ndarray,
    max_disagree: np.ndarray,
    wide: bool,
    elec: bool,
) -> None:
    """Advance every plant over ``enabled.size`` ticks; record every ``record_every``-th.

    Arrays are laid out plant-last (``cf[field, plant]``, ``noise[2 * tick + i, plant]``,
    ``ref[tick, plant or 0]``, ``out_f[field, row, plant]``) so that every loop over plants
    reads and writes consecutive memory. A tick ``k`` (absolute index ``k_first + k``) is
    recorded when ``(k_first + k) % record_every == 0``, at row ``(k_first + k) //
    record_every - rec_first``.

    ``wide`` (some plant's gear angle can leave the series' range) and ``elec`` (some plant has
    electrical dynamics) are compile-time constants (:func:`_run_kernel` passes literals): with
    both false, no loop over plants calls the C library, and each compiles to vector code,
    one plant per SIMD lane. ``cos`` is called in a loop of its own, once a tick.

    ``first_stop[p]`` is set to the first armed tick of plant ``p`` whose sample reports the
    end stop (if still -1), and ``max_disagree[p]`` raised to the largest ``|encoder-side fin
    angle - pot angle|`` of its other armed ticks: the firmware's LIMIT and
    SENSOR_DISAGREEMENT fault checks, made on every tick, recorded or not.
    """
    _literally(wide)
    _literally(elec)
    n_plants = cf.shape[1]
    n_ticks = enabled.size
    deg = 180.0 / math.pi
    # --- constants, one array per field (a row of cf / ci)
    inv_n0 = cf[_INV_N0]
    kfin = cf[_KFIN]
    tff = cf[_TFF]
    cm = cf[_CM]
    static = cf[_STATIC]
    b = cf[_B]
    inv_j = cf[_INV_J]
    km = cf[_KM]
    wmax = cf[_WMAX]
    thmax = cf[_THMAX]
    hb = cf[_HB]
    hold = cf[_HOLD]
    h = cf[_H]
    tau = cf[_TAU]
    tick_s = cf[_TICK_S]
    inv_fs = cf[_INV_FS]
    i_max = cf[_IMAX]
    cnt_per_rad = cf[_CNT_PER_RAD]
    pot_per_rad = cf[_POT_PER_RAD]
    pot_per_sigma = cf[_POT_PER_SIGMA]
    load_per_nm = cf[_LOAD_PER_NM]
    load_per_sigma = cf[_LOAD_PER_SIGMA]
    pot_min = cf[_POT_MIN]
    pot_max = cf[_POT_MAX]
    load_min = cf[_LOAD_MIN]
    load_max = cf[_LOAD_MAX]
    enc_x = cf[_ENC_X]
    pot_lsb = cf[_POT_LSB]
    load_lsb = cf[_LOAD_LSB]
    kfin_loop = cf[_KFIN_LOOP]
    kp = cf[_KP]
    ki_t = cf[_KI_T]
    kd_t = cf[_KD_T]
    beta = cf[_BETA]
    lim = cf[_LIM]
    cos_model = ci[_COS]
    nsub = ci[_NSUB]
    elec_on = ci[_ELEC]
    switching = ci[_SWITCHING]
    fb_encoder = ci[_FB_ENC]
    modified = ci[_MODIFIED]
    conditional = ci[_CONDITIONAL]
    # --- state
    th = sf[_TH]
    w = sf[_W]
    fin = sf[_FIN]
    g = sf[_G]
    i_act = sf[_IACT]
    integ = sf[_INTEG]
    deriv = sf[_DERIV]
    prev_ec = sf[_PREV_EC]
    lower = si[_LOWER]
    upper = si[_UPPER]
    has_prev = si[_HAS_PREV]
    # --- per-tick quantities handed from one loop over plants to the next
    ref_k = np.empty(n_plants)
    cos_g = np.empty(n_plants)
    fb_enc = np.empty(n_plants)
    pot_deg = np.empty(n_plants)
    u_v = np.empty(n_plants)
    i_first = np.empty(n_plants)
    i_second = np.empty(n_plants)
    t_switch = np.empty(n_plants)
    cur = np.empty(n_plants)
    r_tick = np.empty(n_plants)
    cmf = np.empty(n_plants)
    kf = np.empty(n_plants)
    spring = np.empty(n_plants)
    t0 = np.empty(n_plants)
    rem = np.empty(n_plants)
    rate_limited = np.empty(n_plants, dtype=np.uint8)
    hit = np.empty(n_plants, dtype=np.uint8)
    spare_row = out_f.shape[1] - 1
    n_sub_max = 0
    for p in range(n_plants):
        n_sub_max = max(n_sub_max, nsub[p])
    for k in range(n_ticks):
        armed = enabled[k] != 0
        kk = k_first + k
        row = kk // record_every - rec_first if kk % record_every == 0 else spare_row
        if ref_per_plant:
            for p in range(n_plants):
                ref_k[p] = ref[k, p]
        else:
            for p in range(n_plants):
                ref_k[p] = ref[k, 0]
        # the fin-to-motor torque factor's cos(alpha), frozen for the tick (C library)
        for p in range(n_plants):
            cos_g[p] = math.cos(g[p]) if cos_model[p] != 0 else 1.0
        # --- ActuatorLoop.tick: sensors at the start of the tick, controller, driver
        for p in range(n_plants):
            fin0 = fin[p]
            th0 = th[p]
            torque = kfin_loop[p] * fin0
            pot_f = math.floor(fin0 * pot_per_rad[p] + noise[2 * k, p] * pot_per_sigma[p] + 0.5)
            pot_f = (
                pot_max[p] if pot_f > pot_max[p] else pot_min[p] if pot_f < pot_min[p] else pot_f
            )
            load_f = math.floor(
                torque * load_per_nm[p] + noise[2 * k + 1, p] * load_per_sigma[p] + 0.5
            )
            load_f = (
                load_max[p]
                if load_f > load_max[p]
                else load_min[p]
                if load_f < load_min[p]
                else load_f
            )
            enc = math.floor(th0 * cnt_per_rad[p])
            pot_raw = int(pot_f)
            load_raw = int(load_f)
            pot = pot_raw * pot_lsb[p]
            x = enc * enc_x[p]
            enc_deg = (_gear(x, wide) if cos_model[p] != 0 else x) * deg
            fb = enc_deg if fb_encoder[p] != 0 else pot
            fb_enc[p] = enc_deg
            pot_deg[p] = pot
            # PositionController.update (its state moves only when armed)
            error_deg = ref_k[p] - fb
            ec = (
                math.copysign(math.sqrt(abs(error_deg)), error_deg)
                if modified[p] != 0
                else error_deg
            )
            dd = kd_t[p] * (ec - prev_ec[p])
            dd = deriv[p] + beta[p] * (dd - deriv[p]) if beta[p] != 1.0 else dd
            d = dd if has_prev[p] != 0 else 0.0
            lim_p = lim[p]
            pd = kp[p] * ec + d
            i_old = integ[p]
            i_new = i_old + ki_t[p] * ec
            v = pd + i_new
            i_cond = i_old if (v > lim_p and ec > 0.0) or (v < -lim_p and ec < 0.0) else i_new
            i_cond = lim_p if i_cond > lim_p else -lim_p if i_cond < -lim_p else i_cond
            i_new = i_cond if conditional[p] != 0 else i_new
            v = pd + i_new
            sat = armed and (v > lim_p or v < -lim_p)
            u = (lim_p if v > lim_p else -lim_p if v < -lim_p else v) if armed else 0.0
            prev_ec[p] = ec if armed else prev_ec[p]
            has_prev[p] = 1 if armed else has_prev[p]
            deriv[p] = d if armed else deriv[p]
            integ[p] = i_new if armed else integ[p]
            u_v[p] = u
            # Driver.command
            xd = u * inv_fs[p]
            xd = 1.0 if xd > 1.0 else -1.0 if xd < -1.0 else xd
            i_c = xd * i_max[p]
            sw = switching[p] != 0
            i1 = (i_max[p] if sw else i_c) if armed else 0.0
            i2 = (-i_max[p] if sw else i_c) if armed else 0.0
            i_mean = i_c if armed else 0.0
            t_switch[p] = (0.5 + 0.5 * xd) * tick_s[p] if armed and sw else tick_s[p]
            i_first[p] = i1
            i_second[p] = i2
            cur[p] = i1
            # Plant.advance_tick: the tick's frozen ratio and torques
            r = cos_g[p] * inv_n0[p] if cos_model[p] != 0 else inv_n0[p]
            r_tick[p] = r
            cmf[p] = cm[p] + tff[p] * r
            kf_p = kfin[p] * fin0
            kf[p] = kf_p
            spring[p] = kf_p * r
            rate_limited[p] = 0
            hit[p] = 0
            # the TickSample of this tick: the state at its start, what it applied (a tick not
            # recorded is written to the spare last row: no branch in the loop)
            out_f[0, row, p] = fin0 * deg
            out_f[1, row, p] = g[p] * deg
            out_f[2, row, p] = th0 * deg
            out_f[3, row, p] = w[p]
            out_f[4, row, p] = torque
            out_f[5, row, p] = pot
            out_f[6, row, p] = load_raw * load_lsb[p]
            out_f[7, row, p] = fb
            out_f[8, row, p] = u
            out_f[9, row, p] = i_mean
            out_i[0, row, p] = enc
            out_i[1, row, p] = pot_raw
            out_i[2, row, p] = load_raw
            out_b[0, row, p] = sat
        # --- Plant.advance_tick: fixed substeps, each cut at the switching instant and where
        # the motor stops; a pass advances every plant by one such piece
        for j in range(n_sub_max):
            for p in range(n_plants):
                t0[p] = j * h[p]
                rem[p] = h[p] if j < nsub[p] else 0.0
            while True:
                n_active = 0
                for p in range(n_plants):
                    rem_p = rem[p]
                    t0_p = t0[p]
                    active = rem_p > 1e-15
                    first = t0_p < t_switch[p]
                    dt_first = t_switch[p] - t0_p
                    dt_first = rem_p if dt_first > rem_p else dt_first
                    dt = dt_first if first else rem_p
                    cur_p = i_first[p] if first else i_second[p]
                    i_prev = i_act[p]
                    i_next = i_prev
                    if elec and elec_on[p] != 0 and active:
                        e = math.exp(-dt / tau[p])
                        tm = km[p] * (cur_p + (i_prev - cur_p) * (1.0 - e) * tau[p] / dt)
                        i_next = cur_p + (i_prev - cur_p) * e
                    else:
                        tm = km[p] * cur_p
                    w_p = w[p]
                    kf_p = kf[p]
                    spring_p = spring[p]
                    cmf_p = cmf[p]
                    cm_p = cm[p]
                    bw = b[p] * w_p
                    lower_p = lower[p] != 0
                    upper_p = upper[p] != 0
                    tw_pos = kf_p + tff[p]
                    tw_neg = kf_p - tff[p]
                    # the fin presses on the gear (the torsion bar beats the fin's friction)
                    press_pos = (lower_p and tw_pos >= 0.0) or (upper_p and tw_pos <= 0.0)
                    press_neg = (lower_p and tw_neg >= 0.0) or (upper_p and tw_neg <= 0.0)
                    net_pos = tm - spring_p - cmf_p - bw if press_pos else tm - cm_p - bw
                    net_neg = tm - spring_p + cmf_p - bw if press_neg else tm + cm_p - bw
                    # at rest: breakaway forwards, else backwards (Karnopp stiction)
                    loaded = tm - spring_p
                    scmf = static[p] * cmf_p
                    scm = static[p] * cm_p
                    fwd = loaded > scmf if press_pos else tm > scm
                    bwd = loaded < -scmf if press_neg else tm < -scm
                    net_fwd = loaded - cmf_p if press_pos else tm - cm_p
                    net_bwd = loaded + cmf_p if press_neg else tm + cm_p
                    w_pos = w_p > 0.0
                    w_neg = w_p < 0.0
                    net = net_pos if w_pos else net_neg if w_neg else net_fwd if fwd else net_bwd
                    stuck = not w_pos and not w_neg and not fwd and not bwd
                    moves = active and not stuck
                    # integration, cut where the speed crosses zero, limited to +-omega_max
                    a = net * inv_j[p]
                    w1 = w_p + a * dt
                    wm = wmax[p]
                    cross = (w_pos and w1 <= 0.0) or (w_neg and w1 >= 0.0)
                    over = not cross and w1 > wm
                    under = not cross and not over and w1 < -wm
                    tc = -w_p / a if cross else 0.0
                    th_p = th[p]
                    if cross:
                        th_n = th_p + 0.5 * w_p * tc
                    elif over:
                        if w_p < wm:
                            tr = (wm - w_p) / a
                            th_n = th_p + (0.5 * (w_p + wm) * tr + wm * (dt - tr))
                        else:
                            th_n = th_p + wm * dt
                    elif under:
                        if w_p > -wm:
                            tr = (-wm - w_p) / a
                            th_n = th_p + (0.5 * (w_p - wm) * tr - wm * (dt - tr))
                        else:
                            th_n = th_p - wm * dt
                    else:
                        th_n = th_p + 0.5 * (w_p + w1) * dt
                    w_n = 0.0 if cross else wm if over else -wm if under else w1
                    dt = tc if cross else dt
                    if elec and elec_on[p] != 0 and moves and cross:
                        i_next = cur_p + (i_prev - cur_p) * math.exp(-dt / tau[p])
                    # end stops
                    thm = thmax[p]
                    stop_hi = th_n > thm
                    stop_lo = th_n < -thm
                    th_n = thm if stop_hi else -thm if stop_lo else th_n
                    w_n = 0.0 if (stop_hi and w_n > 0.0) or (stop_lo and w_n < 0.0) else w_n
                    # gear output and the fin in the backlash (held by friction or pressed)
                    x = th_n * inv_n0[p]
                    g_n = _gear(x, wide) if cos_model[p] != 0 else x
                    lo = g_n - hb[p]
                    hi = g_n + hb[p]
                    fin_p = fin[p]
                    fin_n = lo if fin_p < lo else hi if fin_p > hi else fin_p
                    hold_p = hold[p]
                    if fin_n > hold_p:
                        fin_n = lo if lo > hold_p else hold_p
                    elif fin_n < -hold_p:
                        fin_n = hi if hi < -hold_p else -hold_p
                    kf_n = kfin[p] * fin_n
                    # a plant stuck by friction keeps its state; one with no time left, all
                    th[p] = th_n if moves else th_p
                    w[p] = w_n if moves else w_p
                    g[p] = g_n if moves else g[p]
                    fin[p] = fin_n if moves else fin_p
                    lower[p] = (1 if fin_n <= lo else 0) if moves else lower[p]
                    upper[p] = (1 if fin_n >= hi else 0) if moves else upper[p]
                    kf[p] = kf_n if moves else kf_p
                    spring[p] = kf_n * r_tick[p] if moves else spring_p
                    rate_limited[p] = 1 if moves and (over or under) else rate_limited[p]
                    hit[p] = 1 if moves and (stop_hi or stop_lo) else hit[p]
                    cur[p] = cur_p if active else cur[p]
                    i_act[p] = i_next if active else i_prev
                    t0[p] = t0_p + dt if active else t0_p
                    rem_p = rem_p - dt if active else rem_p
                    rem[p] = rem_p
                    n_active += 1 if rem_p > 1e-15 else 0
                if n_active == 0:
                    break
        # --- the end of the tick: the firmware's fault checks on this sample, its flags
        for p in range(n_plants):
            i_act[p] = cur[p] if elec_on[p] == 0 else i_act[p]
            at_stop = hit[p] != 0 or th[p] >= thmax[p] or th[p] <= -thmax[p]
            first_stop[p] = kk if armed and at_stop and first_stop[p] < 0 else first_stop[p]
            diff = abs(fb_enc[p] - pot_deg[p])
            worse = armed and not at_stop and diff > max_disagree[p]
            max_disagree[p] = diff if worse else max_disagree[p]
            out_b[1, row, p] = rate_limited[p] != 0
            out_b[2, row, p] = at_stop


def _run_kernel(
    cf: np.ndarray,
    ci: np.ndarray,
    sf: np.ndarray,
    si: np.ndarray,
    ref: np.ndarray,
    ref_per_plant: bool,
    enabled: np.ndarray,
    noise: np.ndarray,
    k_first: int,
    record_every: int,
    rec_first: int,
    out_f: np.ndarray,
    out_i: np.ndarray,
    out_b: np.ndarray,
    first_stop: np.ndarray,
    max_disagree: np.ndarray,
    wide: bool,
    elec: bool,
) -> None:
    """:func:`_kernel` with ``wide`` and ``elec`` passed as literals (compiled once each)."""
    if wide:
        if elec:
            _kernel(
                cf,
                ci,
                sf,
                si,
                ref,
                ref_per_plant,
                enabled,
                noise,
                k_first,
                record_every,
                rec_first,
                out_f,
                out_i,
                out_b,
                first_stop,
                max_disagree,
                True,
                True,
            )
        else:
            _kernel(
                cf,
                ci,
                sf,
                si,
                ref,
                ref_per_plant,
                enabled,
                noise,
                k_first,
                record_every,
                rec_first,
                out_f,
                out_i,
                out_b,
                first_stop,
                max_disagree,
                True,
                False,
            )
    elif elec:
        _kernel(
            cf,
            ci,
            sf,
            si,
            ref,
            ref_per_plant,
            enabled,
            noise,
            k_first,
            record_every,
            rec_first,
            out_f,
            out_i,
            out_b,
            first_stop,
            max_disagree,
            False,
            True,
        )
    else:
        _kernel(
            cf,
            ci,
            sf,
            si,
            ref,
            ref_per_plant,
            enabled,
            noise,
            k_first,
            record_every,
            rec_first,
            out_f,
            out_i,
            out_b,
            first_stop,
            max_disagree,
            False,
            False,
        )


def _literally(value: bool) -> bool:
    """Without numba: nothing to specialise."""
    return value


_gd_series = gd_series

try:  # pragma: no branch - numba is optional (the `study` extra)
    import numba as _numba
except ImportError:  # pragma: no cover - exercised only without the extra
    HAVE_NUMBA = False
else:
    HAVE_NUMBA = True
    # fastmath off (the default): IEEE operations as written, no contraction into FMA.
    # error_model="numpy": a division by zero in a lane whose result is not selected gives inf
    # (as the vector code does) instead of raising; every selected division is by non-zero.
    _jit = _numba.njit(cache=True, nogil=True, error_model="numpy")
    _literally = _numba.literally  # the compile-time specialisation itself
    _gd_series = _jit(gd_series)
    _gear = _jit(_gear)
    _kernel = _jit(_kernel)
    _run_kernel = _jit(_run_kernel)


class _NoiseStream:
    """One plant's sensor-noise stream: the blocks :class:`Sensors` draws, consumed in order."""

    def __init__(self, seed: int) -> None:
        self._rng = np.random.Generator(np.random.PCG64(seed))
        self._buf = np.zeros(0)
        self._idx = 0

    def take(self, out: np.ndarray) -> None:
        """Fill ``out`` with the next ``out.size`` normals of the stream."""
        filled = 0
        need = out.size
        while filled < need:
            if self._idx >= self._buf.size:
                self._buf = self._rng.standard_normal(2 * NOISE_BLOCK)
                self._idx = 0
            count = min(need - filled, self._buf.size - self._idx)
            out[filled : filled + count] = self._buf[self._idx : self._idx + count]
            self._idx += count
            filled += count


class BatchLoop:
    """``n`` actuator loops (plant, driver, sensors, controller) stepped together.

    Each plant starts as :class:`~sim_obc.loop.ActuatorLoop` does for its parameters: at rest
    at zero deflection, controller from ``params.controller`` and reset, noise from
    ``params.seed``. All plants must share the control rate (one reference tick for all).

    Attributes:
        params: the configurations, one per plant.
        n_plants: number of plants.
        tick_count: ticks run so far (the same for every plant).
        period_s: control period, s.
    """

    def __init__(self, params: Sequence[Params]) -> None:
        self.params = tuple(params)
        if not self.params:
            raise ValueError("params: a batch needs at least one plant")
        rates = {p.firmware.control_rate_hz for p in self.params}
        if len(rates) != 1:
            raise ValueError(
                f"firmware.control_rate_hz: the plants of a batch share one control rate; "
                f"got {sorted(rates)} Hz"
            )
        n = len(self.params)
        self.n_plants = n
        self.period_s = self.params[0].firmware.control_period_s
        self.tick_count = 0
        # plant-last: a field of every plant is one row, consecutive in memory (SIMD lanes)
        self._cf = np.zeros((_NF, n))
        self._ci = np.zeros((_NI, n), dtype=np.int64)
        self._sf = np.zeros((_NSF, n))
        self._si = np.zeros((_NSI, n), dtype=np.int64)
        self.ref_limit_deg = np.zeros(n)
        self._noise = [_NoiseStream(p.seed) for p in self.params]
        for index, one in enumerate(self.params):
            self._load(index, one)
        # Kernel variants: can a gear angle leave the series' range (the encoder's one count
        # of rounding included)? Does any plant integrate its current lag (exp)?
        cf = self._cf
        reach = cf[_THMAX] * cf[_INV_N0] + 2.0 * cf[_ENC_X]
        self._wide = bool(np.any((self._ci[_COS] != 0) & (reach >= GD_SERIES_MAX_X)))
        self._elec = bool(np.any(self._ci[_ELEC] != 0))

    def _load(self, index: int, params: Params) -> None:
        """Copy one plant's constants and initial state from the scalar emulator's objects."""
        plant = Plant(params)
        driver = Driver(params)
        sensors = Sensors(params)
        loop = ActuatorLoop(params)
        ctrl: PositionController = loop.controller
        cf = self._cf[:, index]
        cf[_INV_N0] = plant._inv_n0
        cf[_KFIN] = plant._k_fin
        cf[_TFF] = plant._tf_fin
        cf[_CM] = plant._c_motor
        cf[_STATIC] = plant._static
        cf[_B] = plant._b
        cf[_INV_J] = plant._inv_j
        cf[_KM] = plant._km
        cf[_WMAX] = plant._w_max
        cf[_THMAX] = plant._theta_max
        cf[_HB] = plant._hb
        cf[_HOLD] = plant._hold
        cf[_H] = plant.substep_s
        cf[_TAU] = plant._tau
        cf[_TICK_S] = driver.tick_s
        cf[_INV_FS] = driver._inv_fs
        cf[_IMAX] = driver.i_max_a
        cf[_CNT_PER_RAD] = sensors._counts_per_rad
        cf[_POT_PER_RAD] = sensors._pot_raw_per_rad
        cf[_POT_PER_SIGMA] = sensors._pot_raw_per_sigma
        cf[_LOAD_PER_NM] = sensors._load_raw_per_nm
        cf[_LOAD_PER_SIGMA] = sensors._load_raw_per_sigma
        cf[_POT_MIN] = sensors.pot_raw_min
        cf[_POT_MAX] = sensors.pot_raw_max
        cf[_LOAD_MIN] = sensors.load_raw_min
        cf[_LOAD_MAX] = sensors.load_raw_max
        cf[_ENC_X] = loop._enc_x_per_count
        cf[_POT_LSB] = loop._pot_lsb
        cf[_LOAD_LSB] = loop._load_lsb
        cf[_KFIN_LOOP] = loop._k_fin
        cf[_KP] = ctrl.kp
        cf[_KI_T] = ctrl._ki_t
        cf[_KD_T] = ctrl._kd_over_t
        cf[_BETA] = ctrl._beta
        cf[_LIM] = ctrl.output_limit_v
        ci = self._ci[:, index]
        ci[_COS] = plant._cos_model
        ci[_NSUB] = plant._nsub
        ci[_ELEC] = plant._elec
        ci[_SWITCHING] = driver._switching
        ci[_FB_ENC] = loop._fb_encoder
        ci[_MODIFIED] = ctrl._modified
        ci[_CONDITIONAL] = ctrl._conditional
        sf = self._sf[:, index]
        sf[_TH] = plant.motor_angle_rad
        sf[_W] = plant.motor_speed_rad_s
        sf[_FIN] = plant.fin_rad
        sf[_G] = plant.gear_rad
        sf[_IACT] = plant.motor_current_a
        si = self._si[:, index]
        si[_LOWER] = plant._lower
        si[_UPPER] = plant._upper
        self.ref_limit_deg[index] = loop.ref_limit_deg
        self._reset_controller(index)

    def _reset_controller(self, index: int) -> None:
        self._sf[_INTEG, index] = 0.0
        self._sf[_DERIV, index] = 0.0
        self._sf[_PREV_EC, index] = 0.0
        self._si[_HAS_PREV, index] = 0

    def reset(self) -> None:
        """Reset every controller's state (integrator, derivative memory): call on arm."""
        for index in range(self.n_plants):
            self._reset_controller(index)

    def run(
        self, ref_deg: ArrayLike, enabled: bool | ArrayLike = True, *, record_every: int = 1
    ) -> dict[str, np.ndarray]:
        """Run ``n_ticks`` control ticks on every plant.

        Args:
            ref_deg: reference fin angle per tick, deg: shape ``(n_ticks,)`` (the same for
                every plant) or ``(n_plants, n_ticks)``; within each plant's command limit.
            enabled: driver enabled (armed): one flag for the run or one per tick.
            record_every: record the ticks whose index (counted from the loop's first tick)
                is a multiple of this, as the firmware's telemetry does (4: 500 Hz at 2 kHz).

        Returns:
            ``tick`` and ``t_s`` (recorded ticks), ``ref_deg`` and ``enabled`` (as given, at
            the recorded ticks: 1-D, or 2-D for a per-plant reference), and one
            ``(n_plants, n_recorded)`` array per :data:`BATCH_FIELDS` name, equal to the
            :class:`~sim_obc.loop.TickSample` fields of the same ticks; and, per plant, over
            every armed tick of the run (recorded or not), ``first_end_stop_tick`` (the first
            whose sample reports the end stop, -1 if none: the firmware's LIMIT fault) and
            ``max_sensor_disagreement_deg`` (the largest ``|encoder-side fin angle - pot
            angle|`` of the others: what the firmware's SENSOR_DISAGREEMENT check compares).

        Raises:
            ValueError: a reference that is not finite or beyond a plant's command limit
                (naming the plant and tick), shapes that do not fit, a bad ``record_every``.
        """
        ref = np.asarray(ref_deg, dtype=np.float64)
        per_plant = ref.ndim == 2
        if ref.ndim not in (1, 2) or (per_plant and ref.shape[0] != self.n_plants):
            raise ValueError(
                f"ref_deg: expected shape (n_ticks,) or ({self.n_plants}, n_ticks), got {ref.shape}"
            )
        ref2 = ref if per_plant else ref[np.newaxis, :]
        n_ticks = ref2.shape[1]
        if isinstance(record_every, bool) or not isinstance(record_every, int | np.integer):
            raise ValueError(f"record_every: expected an integer >= 1, got {record_every!r}")
        if record_every < 1:
            raise ValueError(f"record_every: expected an integer >= 1, got {record_every!r}")
        limits = self.ref_limit_deg[:, np.newaxis] if per_plant else self.ref_limit_deg.min()
        bad = ~(np.abs(ref2) <= limits)
        if np.any(bad):
            plant_i, tick_i = (int(v[0]) for v in np.nonzero(bad))
            plant_i = plant_i if per_plant else int(np.argmin(self.ref_limit_deg))
            raise ValueError(
                f"ref_deg {ref2[plant_i if per_plant else 0, tick_i]!r} at tick {tick_i} is "
                f"outside the +-{self.ref_limit_deg[plant_i]:g} deg command limit of plant "
                f"{plant_i}"
            )
        if isinstance(enabled, bool | np.bool_):
            en = np.full(n_ticks, 1 if enabled else 0, dtype=np.uint8)
        else:
            en = np.asarray(enabled, dtype=bool).astype(np.uint8)
            if en.shape != (n_ticks,):
                raise ValueError(f"enabled: expected a flag or shape ({n_ticks},), got {en.shape}")
        k0 = self.tick_count
        rec_first = -(-k0 // record_every)
        rec_end = -(-(k0 + n_ticks) // record_every)
        n_rec = rec_end - rec_first
        n = self.n_plants
        # one spare row, written by the ticks not recorded
        out_f = np.zeros((len(_F_OUT) + len(_F_OUT2), n_rec + 1, n))
        out_i = np.zeros((len(_I_OUT), n_rec + 1, n), dtype=np.int64)
        out_b = np.zeros((len(_B_OUT), n_rec + 1, n), dtype=np.bool_)
        noise = np.empty((n, 2 * CHUNK_TICKS))
        first_stop = np.full(n, -1, dtype=np.int64)
        max_disagree = np.zeros(n)
        for start in range(0, n_ticks, CHUNK_TICKS):
            stop = min(start + CHUNK_TICKS, n_ticks)
            count = stop - start
            for index, stream in enumerate(self._noise):
                stream.take(noise[index, : 2 * count])
            _run_kernel(
                self._cf,
                self._ci,
                self._sf,
                self._si,
                np.ascontiguousarray(ref2[:, start:stop].T),
                per_plant,
                en[start:stop],
                np.ascontiguousarray(noise[:, : 2 * count].T),
                k0 + start,
                int(record_every),
                rec_first,
                out_f,
                out_i,
                out_b,
                first_stop,
                max_disagree,
                self._wide,
                self._elec,
            )
        self.tick_count = k0 + n_ticks
        ticks = np.arange(rec_first, rec_end, dtype=np.int64) * record_every
        local = ticks - k0
        result: dict[str, np.ndarray] = {
            "tick": ticks,
            "t_s": ticks * self.period_s,
            "ref_deg": ref[..., local],
            "enabled": en[local].astype(bool),
            "first_end_stop_tick": first_stop,
            "max_sensor_disagreement_deg": max_disagree,
        }
        for out, names in ((out_f, (*_F_OUT, *_F_OUT2)), (out_i, _I_OUT), (out_b, _B_OUT)):
            for row, name in enumerate(names):
                result[name] = np.ascontiguousarray(out[row, :n_rec].T)
        return result
