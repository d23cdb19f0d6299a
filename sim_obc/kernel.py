"""The code numba compiles: the gear series and the batched simulator's kernel.

One file, because numba's cache of a compiled function is keyed on the file that defines it
and not on the files of the functions it inlines: the kernel inlines :func:`gd_series` and
:func:`cos_series`, so they live here together, and a change to any rebuilds the cached
kernel. The scalar plant (:mod:`sim_obc.plant`) takes both from here.

Nothing here imports numba: :func:`jit_compile` (called by :mod:`sim_obc.batch`) compiles the
functions in place when numba is installed, so the real-time emulator never loads it.

Layout, for the vector units: plants are taken in blocks of :data:`LANES`, and every
per-plant quantity (constants, state, the values one loop hands the next) is a row of
``LANES`` consecutive floats in one buffer, ``buf[(block * N_FIELDS + field) * LANES +
lane]``. Each step of the model is a loop over the lanes of a block with no call and no
branch (both sides of every ``if`` computed, one selected), and the rows lie a constant
distance apart in one buffer, so the compiler proves the lanes independent and makes each
loop vector code, one plant per SIMD lane (eight doubles on AVX-512). The loops over lanes
run to a count the compiler does not know (``n_lanes``): a loop of a known 16 iterations is
unrolled whole, and then not vectorised. What would stop it runs in small scalar loops of its
own: the noise and reference copied in, the driver's current of each piece of a substep when a
driver switches (a load from one of two rows), the sample's stores. The outer loop is over
blocks, then ticks, so a block's rows stay in the L1 cache. Batches that need the C library
inside a step (electrical dynamics' ``exp``; a gear angle beyond the series' range) compile a
variant with those calls, scalar but equal.

Whether a loop is vector code is the compiler's decision, and nothing fails when it is not: a
call, or a value loaded from one of two rows, put into a loop over lanes makes it scalar again
(the same results, about half the speed). ``benchmarks/study.py`` shows it; LLVM says which
loop and why when asked before the kernel compiles (with ``NUMBA_CACHE_DIR`` set to an empty
directory, so that it does), by ``llvmlite.binding.set_option("", "--pass-remarks=loop-vectorize")``
and the same with ``--pass-remarks-analysis=loop-vectorize`` (``njit(debug=True)`` adds line
numbers).
"""

from __future__ import annotations

import math
from fractions import Fraction
from typing import Any

import numpy as np

__all__ = [
    "GD_SERIES_MAX_X",
    "LANES",
    "N_FIELDS",
    "OUT_BOOL_FIELDS",
    "OUT_FLOAT_FIELDS",
    "OUT_INT_FIELDS",
    "cos_series",
    "cosine",
    "gd_series",
    "gudermannian",
    "jit_compile",
    "kernel_for",
]

#: Plants per block: the length of every loop the compiler vectorises (two AVX-512 vectors).
LANES = 16

#: The sample's fields the kernel writes, in the order of its output rows (float, int, bool).
OUT_FLOAT_FIELDS = (
    "fin_deg",
    "gear_deg",
    "motor_deg",
    "motor_speed_rad_s",
    "torsion_torque_nm",
    "pot_deg",
    "load_nm",
    "feedback_deg",
    "u_v",
    "current_a",
)
OUT_INT_FIELDS = ("encoder_count", "pot_raw", "load_raw")
OUT_BOOL_FIELDS = ("saturated", "rate_limited", "at_end_stop")


def _gd_taylor_coefficients(n_terms: int) -> tuple[float, ...]:
    """``c_k`` of ``gd(x) = sum_k c_k x^(2k+1)``: ``E_2k / (2k+1)!``, ``E_2k`` the Euler numbers.

    The Euler numbers come from the secant series' recurrence ``sum_k C(2m, 2k) E_2k = 0``; each
    coefficient is the exact fraction rounded once to a float.
    """
    euler = [1]
    for m in range(1, n_terms):
        euler.append(-sum(math.comb(2 * m, 2 * k) * euler[k] for k in range(m)))
    return tuple(float(Fraction(e, math.factorial(2 * k + 1))) for k, e in enumerate(euler))


#: Largest ``|x|`` for which :func:`~sim_obc.plant.gudermannian` (and ``|alpha|`` for which
#: :func:`~sim_obc.plant.cosine`) uses its Taylor series: within 0.6 ULP of the exact value
#: there (``tests/sim/test_sim_plant.py`` checks against exact rational arithmetic), where
#: the C library's ``atan(sinh(x))`` is within 2.1 ULP. 0.56 rad covers gear angles up to
#: 30.5 deg; the paper's end stops are at 12 deg.
GD_SERIES_MAX_X = 0.56
(_GD1, _GD2, _GD3, _GD4, _GD5, _GD6, _GD7, _GD8, _GD9, _GD10, _GD11, _GD12, _GD13, _GD14, _GD15,
 _GD16) = _gd_taylor_coefficients(17)[1:]  # fmt: skip


def gd_series(x: float) -> float:
    """The Gudermannian ``gd(x) = atan(sinh(x))`` by its Taylor series, for ``|x| <= 0.56``.

    Pure arithmetic, so the batched simulator's compiled kernel evaluates it operation for
    operation as Python does, and vectorised across plants, where a C-library call would stop
    both. The polynomial in ``y = x^2`` is evaluated by Estrin's scheme (pairs of terms, then
    pairs of pairs): as accurate as Horner's here, with a chain of 9 dependent operations
    instead of 32, which the vector units overlap.
    """
    y = x * x
    y2 = y * y
    y4 = y2 * y2
    b0 = (_GD1 + _GD2 * y) + (_GD3 + _GD4 * y) * y2
    b1 = (_GD5 + _GD6 * y) + (_GD7 + _GD8 * y) * y2
    b2 = (_GD9 + _GD10 * y) + (_GD11 + _GD12 * y) * y2
    b3 = (_GD13 + _GD14 * y) + (_GD15 + _GD16 * y) * y2
    p = (b0 + b1 * y4) + (b2 + b3 * y4) * (y4 * y4)
    return x + x * (y * p)


#: The cos series' coefficients ``(-1)^k / (2k)!``, k = 1..9 (each the exact fraction rounded
#: once to a float).
_COS1, _COS2, _COS3, _COS4, _COS5, _COS6, _COS7, _COS8, _COS9 = (
    float(Fraction((-1) ** k, math.factorial(2 * k))) for k in range(1, 10)
)


def cos_series(alpha: float) -> float:
    """``cos(alpha)`` by its Taylor series (to ``alpha^18``, Estrin's scheme), ``|alpha| <= 0.56``.

    For the kernel as :func:`gd_series` is: within 0.78 ULP of the exact value over the range
    (the C library's ``cos`` is within 0.5), where the tick's frozen ``cos(alpha)`` (MODEL.md)
    is itself a 3e-4 approximation.
    """
    y = alpha * alpha
    y2 = y * y
    y4 = y2 * y2
    b0 = (_COS1 + _COS2 * y) + (_COS3 + _COS4 * y) * y2
    b1 = (_COS5 + _COS6 * y) + (_COS7 + _COS8 * y) * y2
    p = b0 + b1 * y4 + _COS9 * (y4 * y4)
    return 1.0 + y * p


# Offsets of the rows of a block in the buffer (field index x LANES): per-plant constants,
# flags (0.0 / 1.0) and the substep count, state, then what one loop hands the next.
(
    # constants, read from the scalar emulator's objects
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
    _COS,
    _NSUB,
    _ELEC,
    _SWITCHING,
    _FB_ENC,
    _MODIFIED,
    _CONDITIONAL,
    # state: plant, controller
    _TH,
    _W,
    _FIN,
    _G,
    _IACT,
    _LOWER,
    _UPPER,
    _INTEG,
    _DERIV,
    _PREV_EC,
    _HAS_PREV,
    # the firmware's fault checks over a run
    _FIRST_STOP,
    _MAX_DISAGREE,
    # a tick's sensors, controller and driver, for the plant's substeps and the sample
    _REF,
    _NOISE_POT,
    _NOISE_LOAD,
    _ENC_DEG,
    _POT_DEG,
    _I_FIRST,
    _I_SECOND,
    _T_SWITCH,
    _CUR_PIECE,
    _R,
    _CMF,
    _KF,
    _SPRING,
    _T0,
    _REM,
    _RATE_LIMITED,
    _HIT,
    _TORQUE,
    _LOAD_NM,
    _FB,
    _U,
    _I_MEAN,
    _ENC,
    _POT_RAW,
    _LOAD_RAW,
    _SAT,
    _BLOCK,  # the size of a block
) = (field * LANES for field in range(82))
#: Fields of a block (rows of LANES floats).
N_FIELDS = _BLOCK // LANES

#: The kernel's arguments, one tuple (``buf, n_blocks, n_sub_max, any_switching, ref,
#: ref_per_plant, enabled, noise, k_first, record_every, rec_first, out_f, out_i, out_b``;
#: see :func:`_kernel`).
KernelArgs = tuple[Any, ...]


def _kernel(args: KernelArgs, wide: bool, elec: bool) -> None:
    """Advance every plant over ``enabled.size`` ticks; record every ``record_every``-th.

    ``args`` is :data:`KernelArgs`. ``buf`` is the blocks' buffer (see the module docstring).
    The other arrays are flat, over ``n_pad = n_blocks * LANES`` plants:
    ``noise[plant * stride + 2 * tick + i]`` (each plant's stream in order),
    ``ref[tick * n_pad + plant]`` (or ``ref[tick]`` when not ``ref_per_plant``),
    ``out_*[(field * n_pad + plant) * n_rows + row]`` (each plant's series consecutive, as
    :meth:`~sim_obc.batch.BatchLoop.run` returns them). A tick ``k`` (absolute index
    ``k_first + k``) is recorded when ``(k_first + k) % record_every == 0``,
    at row ``(k_first + k) // record_every - rec_first``.

    ``wide`` (a gear angle can leave the series' range) and ``elec`` (a plant has electrical
    dynamics) are compile-time constants (each entry point of :func:`kernel_for` passes
    literals): with both false no step calls the C library, and each loop over lanes
    compiles to vector code.

    ``n_sub_max`` is the largest substep count of the batch (a lane with fewer sits the last
    ones out). ``any_switching``: some driver switches within the tick; otherwise a driver's
    two currents are the same float and the piece's current is set once a tick.
    ``ref_per_plant``: ``ref`` holds a reference per plant, else one for all.

    The firmware's fault checks, made on every armed tick, recorded or not: a plant's
    ``_FIRST_STOP`` row (-1 until then) is set to the first tick whose sample reports the end
    stop (the LIMIT fault), its ``_MAX_DISAGREE`` row raised to the largest ``|encoder-side fin
    angle - pot angle|`` of its other ticks (the SENSOR_DISAGREEMENT check).
    """
    _literally(wide)
    _literally(elec)
    (
        buf,
        n_blocks,
        n_sub_max,
        any_switching,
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
    ) = args
    n_ticks = enabled.size
    # LANES, but not a constant to the compiler (see the module docstring)
    n_lanes = buf.size // (n_blocks * N_FIELDS)
    n_pad = n_blocks * LANES
    noise_stride = noise.size // n_pad
    n_rows = out_f.size // (len(OUT_FLOAT_FIELDS) * n_pad)
    deg = 180.0 / math.pi
    for block in range(n_blocks):
        base = block * _BLOCK
        first_plant = block * LANES
        for k in range(n_ticks):
            armed = enabled[k] != 0
            kk = k_first + k
            if ref_per_plant:
                for lane in range(n_lanes):
                    buf[base + _REF + lane] = ref[k * n_pad + first_plant + lane]
            else:
                for lane in range(n_lanes):
                    buf[base + _REF + lane] = ref[k]
            for lane in range(n_lanes):
                at = (first_plant + lane) * noise_stride + 2 * k
                buf[base + _NOISE_POT + lane] = noise[at]
                buf[base + _NOISE_LOAD + lane] = noise[at + 1]
            # --- ActuatorLoop.tick: sensors at the start of the tick, controller, driver
            for lane in range(n_lanes):
                q = base + lane
                fin0 = buf[q + _FIN]
                torque = buf[q + _KFIN_LOOP] * fin0
                pot_f = np.floor(
                    fin0 * buf[q + _POT_PER_RAD]
                    + buf[q + _NOISE_POT] * buf[q + _POT_PER_SIGMA]
                    + 0.5
                )
                pot_max = buf[q + _POT_MAX]
                pot_min = buf[q + _POT_MIN]
                pot_f = pot_max if pot_f > pot_max else pot_min if pot_f < pot_min else pot_f
                load_f = np.floor(
                    torque * buf[q + _LOAD_PER_NM]
                    + buf[q + _NOISE_LOAD] * buf[q + _LOAD_PER_SIGMA]
                    + 0.5
                )
                load_max = buf[q + _LOAD_MAX]
                load_min = buf[q + _LOAD_MIN]
                load_f = (
                    load_max if load_f > load_max else load_min if load_f < load_min else load_f
                )
                enc = np.floor(buf[q + _TH] * buf[q + _CNT_PER_RAD])
                # the counts are whole floats here (exact), ints in the sample
                pot = pot_f * buf[q + _POT_LSB]
                x_enc = enc * buf[q + _ENC_X]
                if wide:
                    g_enc = gudermannian(x_enc)
                else:
                    g_enc = gd_series(x_enc)
                enc_deg = (g_enc if buf[q + _COS] != 0.0 else x_enc) * deg
                fb = enc_deg if buf[q + _FB_ENC] != 0.0 else pot
                # PositionController.update: its state moves only when armed
                error_deg = buf[q + _REF] - fb
                if buf[q + _MODIFIED] != 0.0:
                    ec = math.copysign(math.sqrt(abs(error_deg)), error_deg)
                else:
                    ec = error_deg
                deriv = buf[q + _DERIV]
                dd = buf[q + _KD_T] * (ec - buf[q + _PREV_EC])
                beta = buf[q + _BETA]
                dd = deriv + beta * (dd - deriv) if beta != 1.0 else dd
                d = dd if buf[q + _HAS_PREV] != 0.0 else 0.0
                lim = buf[q + _LIM]
                pd = buf[q + _KP] * ec + d
                i_old = buf[q + _INTEG]
                i_new = i_old + buf[q + _KI_T] * ec
                v = pd + i_new
                i_cond = i_old if (v > lim and ec > 0.0) or (v < -lim and ec < 0.0) else i_new
                i_cond = lim if i_cond > lim else -lim if i_cond < -lim else i_cond
                i_new = i_cond if buf[q + _CONDITIONAL] != 0.0 else i_new
                v = pd + i_new
                u = (lim if v > lim else -lim if v < -lim else v) if armed else 0.0
                buf[q + _PREV_EC] = ec if armed else buf[q + _PREV_EC]
                buf[q + _HAS_PREV] = 1.0 if armed else buf[q + _HAS_PREV]
                buf[q + _DERIV] = d if armed else deriv
                buf[q + _INTEG] = i_new if armed else i_old
                # Driver.command
                xd = u * buf[q + _INV_FS]
                xd = 1.0 if xd > 1.0 else -1.0 if xd < -1.0 else xd
                i_max = buf[q + _IMAX]
                i_c = xd * i_max
                switching = buf[q + _SWITCHING] != 0.0
                tick_s = buf[q + _TICK_S]
                i_first = (i_max if switching else i_c) if armed else 0.0
                buf[q + _I_FIRST] = i_first
                buf[q + _CUR_PIECE] = i_first
                buf[q + _I_SECOND] = (-i_max if switching else i_c) if armed else 0.0
                buf[q + _T_SWITCH] = (0.5 + 0.5 * xd) * tick_s if armed and switching else tick_s
                # Plant.advance_tick: the tick's frozen ratio and torques
                inv_n0 = buf[q + _INV_N0]
                if wide:
                    cos_g = cosine(buf[q + _G])
                else:
                    cos_g = cos_series(buf[q + _G])
                r = cos_g * inv_n0 if buf[q + _COS] != 0.0 else inv_n0
                kf0 = buf[q + _KFIN] * fin0
                buf[q + _R] = r
                buf[q + _CMF] = buf[q + _CM] + buf[q + _TFF] * r
                buf[q + _KF] = kf0
                buf[q + _SPRING] = kf0 * r
                buf[q + _RATE_LIMITED] = 0.0
                buf[q + _HIT] = 0.0
                # what the tick's sample reports beside the state at its start
                buf[q + _ENC_DEG] = enc_deg
                buf[q + _POT_DEG] = pot
                buf[q + _TORQUE] = torque
                buf[q + _LOAD_NM] = load_f * buf[q + _LOAD_LSB]
                buf[q + _FB] = fb
                buf[q + _U] = u
                buf[q + _I_MEAN] = i_c if armed else 0.0
                buf[q + _ENC] = enc
                buf[q + _POT_RAW] = pot_f
                buf[q + _LOAD_RAW] = load_f
                buf[q + _SAT] = 1.0 if armed and (v > lim or v < -lim) else 0.0
            # the sample of this tick: the state at its start, what it applied
            if kk % record_every == 0:
                row = kk // record_every - rec_first
                for lane in range(n_lanes):
                    q = base + lane
                    at = (first_plant + lane) * n_rows + row
                    step = n_pad * n_rows
                    # rows in the order of OUT_FLOAT_FIELDS, OUT_INT_FIELDS, OUT_BOOL_FIELDS
                    out_f[at] = buf[q + _FIN] * deg
                    out_f[step + at] = buf[q + _G] * deg
                    out_f[2 * step + at] = buf[q + _TH] * deg
                    out_f[3 * step + at] = buf[q + _W]
                    out_f[4 * step + at] = buf[q + _TORQUE]
                    out_f[5 * step + at] = buf[q + _POT_DEG]
                    out_f[6 * step + at] = buf[q + _LOAD_NM]
                    out_f[7 * step + at] = buf[q + _FB]
                    out_f[8 * step + at] = buf[q + _U]
                    out_f[9 * step + at] = buf[q + _I_MEAN]
                    out_i[at] = int(buf[q + _ENC])
                    out_i[step + at] = int(buf[q + _POT_RAW])
                    out_i[2 * step + at] = int(buf[q + _LOAD_RAW])
                    out_b[at] = buf[q + _SAT] != 0.0
            # --- Plant.advance_tick: fixed substeps, each cut at the switching instant and
            # where the motor stops; a pass advances every lane by one such piece
            for j in range(n_sub_max):
                for lane in range(n_lanes):
                    q = base + lane
                    h = buf[q + _H]
                    buf[q + _T0] = j * h
                    buf[q + _REM] = h if j < buf[q + _NSUB] else 0.0
                while True:
                    # the driver's current in each lane's piece, if a driver switches within
                    # the tick (a loop of its own: a load from one of two rows is not vector
                    # code); otherwise both currents are the same float, set once a tick
                    if any_switching:
                        for lane in range(n_lanes):
                            q = base + lane
                            first = buf[q + _T0] < buf[q + _T_SWITCH]
                            i_piece = buf[q + _I_FIRST] if first else buf[q + _I_SECOND]
                            buf[q + _CUR_PIECE] = i_piece
                    n_active = 0
                    for lane in range(n_lanes):
                        q = base + lane
                        # one piece of the substep (Plant.advance_tick's inner loop, one
                        # pass): it ends at the substep's end, at the driver's switching
                        # instant or where the motor speed crosses zero
                        rem = buf[q + _REM]
                        t0 = buf[q + _T0]
                        active = rem > 1e-15
                        t_switch = buf[q + _T_SWITCH]
                        first = t0 < t_switch
                        dt_first = t_switch - t0
                        dt_first = rem if dt_first > rem else dt_first
                        dt = dt_first if first else rem
                        cur = buf[q + _CUR_PIECE]
                        i_prev = buf[q + _IACT]
                        # without electrical dynamics the current is the driver's (the scalar
                        # code sets it at the end of the tick: the same, the last piece's)
                        i_next = cur if active and buf[q + _ELEC] == 0.0 else i_prev
                        km = buf[q + _KM]
                        if elec and buf[q + _ELEC] != 0.0 and active:
                            tau = buf[q + _TAU]
                            e = math.exp(-dt / tau)
                            tm = km * (cur + (i_prev - cur) * (1.0 - e) * tau / dt)
                            i_next = cur + (i_prev - cur) * e
                        else:
                            tm = km * cur
                        w = buf[q + _W]
                        kf = buf[q + _KF]
                        spring = buf[q + _SPRING]
                        cmf = buf[q + _CMF]
                        cm = buf[q + _CM]
                        tff = buf[q + _TFF]
                        bw = buf[q + _B] * w
                        lower = buf[q + _LOWER] != 0.0
                        upper = buf[q + _UPPER] != 0.0
                        tw_pos = kf + tff
                        tw_neg = kf - tff
                        # the fin pressed on the gear (the torsion bar beats its friction)
                        press_pos = (lower and tw_pos >= 0.0) or (upper and tw_pos <= 0.0)
                        press_neg = (lower and tw_neg >= 0.0) or (upper and tw_neg <= 0.0)
                        net_pos = tm - spring - cmf - bw if press_pos else tm - cm - bw
                        net_neg = tm - spring + cmf - bw if press_neg else tm + cm - bw
                        # at rest: breakaway forwards, else backwards (Karnopp stiction)
                        loaded = tm - spring
                        static = buf[q + _STATIC]
                        fwd = loaded > static * cmf if press_pos else tm > static * cm
                        bwd = loaded < -(static * cmf) if press_neg else tm < -(static * cm)
                        net_fwd = loaded - cmf if press_pos else tm - cm
                        net_bwd = loaded + cmf if press_neg else tm + cm
                        w_pos = w > 0.0
                        w_neg = w < 0.0
                        net = (
                            net_pos if w_pos else net_neg if w_neg else net_fwd if fwd else net_bwd
                        )
                        moves = active and (w_pos or w_neg or fwd or bwd)
                        # integration, cut where the speed crosses zero, limited to +-omega_max
                        a = net * buf[q + _INV_J]
                        w1 = w + a * dt
                        wmax = buf[q + _WMAX]
                        cross = (w_pos and w1 <= 0.0) or (w_neg and w1 >= 0.0)
                        over = not cross and w1 > wmax
                        under = not cross and not over and w1 < -wmax
                        # one division for the three cases (the same quotient as each's own):
                        # the time to the stop, or to reach +-omega_max
                        num = -w if cross else wmax - w if over else -wmax - w
                        divide = cross or (over and w < wmax) or (under and w > -wmax)
                        quot = num / a if divide else 0.0
                        th = buf[q + _TH]
                        if cross:
                            th_n = th + 0.5 * w * quot
                        elif over:
                            if w < wmax:
                                th_n = th + (0.5 * (w + wmax) * quot + wmax * (dt - quot))
                            else:
                                th_n = th + wmax * dt
                        elif under:
                            if w > -wmax:
                                th_n = th + (0.5 * (w - wmax) * quot - wmax * (dt - quot))
                            else:
                                th_n = th - wmax * dt
                        else:
                            th_n = th + 0.5 * (w + w1) * dt
                        w_n = 0.0 if cross else wmax if over else -wmax if under else w1
                        dt = quot if cross else dt
                        if elec and buf[q + _ELEC] != 0.0 and moves and cross:
                            i_next = cur + (i_prev - cur) * math.exp(-dt / buf[q + _TAU])
                        # end stops
                        thmax = buf[q + _THMAX]
                        stop_hi = th_n > thmax
                        stop_lo = th_n < -thmax
                        th_n = thmax if stop_hi else -thmax if stop_lo else th_n
                        w_n = 0.0 if (stop_hi and w_n > 0.0) or (stop_lo and w_n < 0.0) else w_n
                        # the gear output; the fin in the backlash (held, or pressed)
                        x = th_n * buf[q + _INV_N0]
                        if wide:
                            gx = gudermannian(x)
                        else:
                            gx = gd_series(x)
                        g_n = gx if buf[q + _COS] != 0.0 else x
                        hb = buf[q + _HB]
                        lo = g_n - hb
                        hi = g_n + hb
                        fin = buf[q + _FIN]
                        fin_n = lo if fin < lo else hi if fin > hi else fin
                        hold = buf[q + _HOLD]
                        if fin_n > hold:
                            fin_n = lo if lo > hold else hold
                        elif fin_n < -hold:
                            fin_n = hi if hi < -hold else -hold
                        kf_n = buf[q + _KFIN] * fin_n
                        # commit: a plant held by stiction keeps its state, one with no time
                        # left all of it
                        buf[q + _TH] = th_n if moves else th
                        buf[q + _W] = w_n if moves else w
                        buf[q + _G] = g_n if moves else buf[q + _G]
                        buf[q + _FIN] = fin_n if moves else fin
                        buf[q + _LOWER] = (
                            (1.0 if fin_n <= lo else 0.0) if moves else buf[q + _LOWER]
                        )
                        buf[q + _UPPER] = (
                            (1.0 if fin_n >= hi else 0.0) if moves else buf[q + _UPPER]
                        )
                        buf[q + _KF] = kf_n if moves else kf
                        buf[q + _SPRING] = kf_n * buf[q + _R] if moves else spring
                        buf[q + _RATE_LIMITED] = (
                            1.0 if moves and (over or under) else buf[q + _RATE_LIMITED]
                        )
                        buf[q + _HIT] = 1.0 if moves and (stop_hi or stop_lo) else buf[q + _HIT]
                        buf[q + _IACT] = i_next
                        buf[q + _T0] = t0 + dt if active else t0
                        rem = rem - dt if active else rem
                        buf[q + _REM] = rem
                        n_active += 1 if rem > 1e-15 else 0
                    if n_active == 0:
                        break
            # --- the end of the tick: its flags, the firmware's fault checks on its sample
            for lane in range(n_lanes):
                q = base + lane
                th_end = buf[q + _TH]
                thmax_end = buf[q + _THMAX]
                at_stop = buf[q + _HIT] != 0.0 or th_end >= thmax_end or th_end <= -thmax_end
                buf[q + _HIT] = 1.0 if at_stop else 0.0
                stop_tick = buf[q + _FIRST_STOP]
                buf[q + _FIRST_STOP] = kk if armed and at_stop and stop_tick < 0.0 else stop_tick
                diff = abs(buf[q + _ENC_DEG] - buf[q + _POT_DEG])
                worst = buf[q + _MAX_DISAGREE]
                buf[q + _MAX_DISAGREE] = diff if armed and not at_stop and diff > worst else worst
            if kk % record_every == 0:
                row = kk // record_every - rec_first
                for lane in range(n_lanes):
                    q = base + lane
                    at = (n_pad + first_plant + lane) * n_rows + row
                    out_b[at] = buf[q + _RATE_LIMITED] != 0.0
                    out_b[n_pad * n_rows + at] = buf[q + _HIT] != 0.0


# The kernel's variants, one compiled entry point each (compiled on first use only: a function
# calling all four would compile all four, 16 s instead of 4).


def _run(args: KernelArgs) -> None:
    """Every plant within the series, none with electrical dynamics (vector code)."""
    _kernel(args, False, False)


def _run_elec(args: KernelArgs) -> None:
    """Some plant with electrical dynamics (``exp``: scalar code)."""
    _kernel(args, False, True)


def _run_wide(args: KernelArgs) -> None:
    """Some gear angle beyond the series (the C library: scalar code)."""
    _kernel(args, True, False)


def _run_wide_elec(args: KernelArgs) -> None:
    """Both."""
    _kernel(args, True, True)


def _literally(value: bool) -> bool:
    """Without numba: nothing to specialise (numba's ``literally`` once compiled)."""
    return value


def gudermannian(x: float) -> float:
    """``gd(x) = atan(sinh(x))``: :func:`gd_series` up to ``GD_SERIES_MAX_X``, libm beyond."""
    if -GD_SERIES_MAX_X <= x <= GD_SERIES_MAX_X:
        return gd_series(x)
    return math.atan(math.sinh(x))


def cosine(alpha: float) -> float:
    """``cos(alpha)`` for the tick's torque factor: :func:`cos_series` up to
    ``GD_SERIES_MAX_X``, the C library beyond."""
    if -GD_SERIES_MAX_X <= alpha <= GD_SERIES_MAX_X:
        return cos_series(alpha)
    return math.cos(alpha)


_compiled = False


def jit_compile() -> bool:
    """Compile the kernel with numba, in place, if numba is installed; True if compiled.

    fastmath stays off (numba's default): IEEE operations as written, no contraction into
    fused multiply-adds. ``error_model="numpy"``: no zero-division check before a division
    (a branch that would keep a loop scalar); every division is guarded by the condition its
    result is selected under, as in the scalar code. Cached on disk: compiled once per
    machine.
    """
    global _compiled, _literally, _kernel
    global _run, _run_elec, _run_wide, _run_wide_elec
    if _compiled:
        return True
    try:
        import numba
        import numba.extending
    except ImportError:  # pragma: no cover - exercised only without the `study` extra
        return False
    jit = numba.njit(cache=True, nogil=True, error_model="numpy")
    _literally = numba.literally  # type: ignore[assignment]
    # the series and their range switches stay Python functions for the scalar plant, and are
    # compiled (inlined) where the kernel calls them
    for function in (gd_series, cos_series, gudermannian, cosine):
        numba.extending.register_jitable(inline="always")(function)
    _kernel = jit(_kernel)
    _run = jit(_run)
    _run_elec = jit(_run_elec)
    _run_wide = jit(_run_wide)
    _run_wide_elec = jit(_run_wide_elec)
    _compiled = True
    return True


def kernel_for(wide: bool, elec: bool) -> Any:
    """The kernel's entry point for a batch: ``wide`` if a gear angle can leave the series'
    range, ``elec`` if a plant has electrical dynamics (compiled ones after :func:`jit_compile`).
    """
    if wide:
        return _run_wide_elec if elec else _run_wide
    return _run_elec if elec else _run
