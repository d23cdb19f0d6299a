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
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from sim_obc.controllers import PositionController
from sim_obc.driver import Driver
from sim_obc.loop import ActuatorLoop
from sim_obc.params import Params
from sim_obc.plant import Plant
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
) -> None:
    """Advance every plant over ``enabled.size`` ticks; record every ``record_every``-th.

    A tick ``k`` (absolute index ``k_first + k``) is recorded when ``(k_first + k) %
    record_every == 0``, at row ``(k_first + k) // record_every - rec_first``. The body is the
    scalar emulator's code (see the module docstring): keep it in step with
    ``sim_obc.loop``, ``sim_obc.sensors``, ``sim_obc.controllers``, ``sim_obc.driver`` and
    ``sim_obc.plant``.

    ``first_stop[p]`` is set to the first armed tick of plant ``p`` whose sample reports the
    end stop (if still -1), and ``max_disagree[p]`` raised to the largest ``|encoder-side fin
    angle - pot angle|`` of its other armed ticks: the firmware's LIMIT and
    SENSOR_DISAGREEMENT fault checks, made on every tick, recorded or not.
    """
    n_plants = cf.shape[0]
    n_ticks = enabled.size
    deg = 180.0 / math.pi
    for p in range(n_plants):
        # --- constants
        inv_n0 = cf[p, 0]
        kfin = cf[p, 1]
        tff = cf[p, 2]
        cm = cf[p, 3]
        static = cf[p, 4]
        b = cf[p, 5]
        inv_j = cf[p, 6]
        km = cf[p, 7]
        wmax = cf[p, 8]
        thmax = cf[p, 9]
        hb = cf[p, 10]
        hold = cf[p, 11]
        h = cf[p, 12]
        tau = cf[p, 13]
        tick_s = cf[p, 14]
        inv_fs = cf[p, 15]
        i_max = cf[p, 16]
        cnt_per_rad = cf[p, 17]
        pot_per_rad = cf[p, 18]
        pot_per_sigma = cf[p, 19]
        load_per_nm = cf[p, 20]
        load_per_sigma = cf[p, 21]
        pot_min = cf[p, 22]
        pot_max = cf[p, 23]
        load_min = cf[p, 24]
        load_max = cf[p, 25]
        enc_x = cf[p, 26]
        pot_lsb = cf[p, 27]
        load_lsb = cf[p, 28]
        kfin_loop = cf[p, 29]
        kp = cf[p, 30]
        ki_t = cf[p, 31]
        kd_t = cf[p, 32]
        beta = cf[p, 33]
        lim = cf[p, 34]
        cos_model = ci[p, 0] != 0
        nsub = ci[p, 1]
        elec = ci[p, 2] != 0
        switching = ci[p, 3] != 0
        fb_encoder = ci[p, 4] != 0
        modified = ci[p, 5] != 0
        conditional = ci[p, 6] != 0
        # --- state
        th = sf[p, 0]
        w = sf[p, 1]
        fin = sf[p, 2]
        g = sf[p, 3]
        i_act = sf[p, 4]
        integ = sf[p, 5]
        deriv = sf[p, 6]
        prev_ec = sf[p, 7]
        lower = si[p, 0] != 0
        upper = si[p, 1] != 0
        has_prev = si[p, 2] != 0
        for k in range(n_ticks):
            ref_deg = ref[p, k] if ref_per_plant else ref[0, k]
            armed = enabled[k] != 0
            # --- ActuatorLoop.tick: sensors at the start of the tick
            torque = kfin_loop * fin
            n_pot = noise[p, 2 * k]
            n_load = noise[p, 2 * k + 1]
            pot_f = math.floor(fin * pot_per_rad + n_pot * pot_per_sigma + 0.5)
            if pot_f > pot_max:
                pot_f = pot_max
            elif pot_f < pot_min:
                pot_f = pot_min
            load_f = math.floor(torque * load_per_nm + n_load * load_per_sigma + 0.5)
            if load_f > load_max:
                load_f = load_max
            elif load_f < load_min:
                load_f = load_min
            enc_f = math.floor(th * cnt_per_rad)
            pot_raw = int(pot_f)
            load_raw = int(load_f)
            enc = int(enc_f)
            pot_deg = pot_raw * pot_lsb
            if fb_encoder:
                x = enc * enc_x
                fb = (math.atan(math.sinh(x)) if cos_model else x) * deg
            else:
                fb = pot_deg
            # --- PositionController.update
            sat = False
            if armed:
                error_deg = ref_deg - fb
                if modified:
                    ec = math.copysign(math.sqrt(abs(error_deg)), error_deg)
                else:
                    ec = error_deg
                prev = prev_ec
                had_prev = has_prev
                prev_ec = ec
                has_prev = True
                if not had_prev:
                    d = 0.0
                else:
                    d = kd_t * (ec - prev)
                    if beta != 1.0:
                        d = deriv + beta * (d - deriv)
                deriv = d
                pd = kp * ec + d
                i_old = integ
                i_new = i_old + ki_t * ec
                if conditional:
                    v = pd + i_new
                    if (v > lim and ec > 0.0) or (v < -lim and ec < 0.0):
                        i_new = i_old
                    if i_new > lim:
                        i_new = lim
                    elif i_new < -lim:
                        i_new = -lim
                integ = i_new
                v = pd + i_new
                if v > lim:
                    sat = True
                    u = lim
                elif v < -lim:
                    sat = True
                    u = -lim
                else:
                    u = v
            else:
                u = 0.0
            # --- Driver.command
            if not armed:
                i_first_a = 0.0
                i_second_a = 0.0
                t_switch_s = tick_s
                i_mean = 0.0
            else:
                xd = u * inv_fs
                if xd > 1.0:
                    xd = 1.0
                elif xd < -1.0:
                    xd = -1.0
                if switching:
                    i_first_a = i_max
                    i_second_a = -i_max
                    t_switch_s = (0.5 + 0.5 * xd) * tick_s
                    i_mean = xd * i_max
                else:
                    i_c = xd * i_max
                    i_first_a = i_c
                    i_second_a = i_c
                    t_switch_s = tick_s
                    i_mean = i_c
            # --- Plant.advance_tick
            fin0 = fin
            g0 = g
            th0 = th
            w0 = w
            r = math.cos(g) * inv_n0 if cos_model else inv_n0
            cmf = cm + tff * r
            scm = static * cm
            scmf = static * cmf
            kf = kfin * fin
            spring = kf * r
            rate_limited = False
            hit = False
            cur = i_first_a
            for j in range(nsub):
                t0 = j * h
                rem = h
                while rem > 1e-15:
                    if t0 < t_switch_s:
                        cur = i_first_a
                        dt = t_switch_s - t0
                        if dt > rem:
                            dt = rem
                    else:
                        cur = i_second_a
                        dt = rem
                    i_prev = i_act
                    if elec:
                        e = math.exp(-dt / tau)
                        tm = km * (cur + (i_act - cur) * (1.0 - e) * tau / dt)
                        i_act = cur + (i_act - cur) * e
                    else:
                        tm = km * cur
                    if w > 0.0:
                        tw = kf + tff
                        if (lower and tw >= 0.0) or (upper and tw <= 0.0):
                            net = tm - spring - cmf - b * w
                        else:
                            net = tm - cm - b * w
                    elif w < 0.0:
                        tw = kf - tff
                        if (lower and tw >= 0.0) or (upper and tw <= 0.0):
                            net = tm - spring + cmf - b * w
                        else:
                            net = tm + cm - b * w
                    else:
                        tw = kf + tff
                        if (lower and tw >= 0.0) or (upper and tw <= 0.0):
                            net = tm - spring
                            moving = net > scmf
                            net -= cmf
                        else:
                            moving = tm > scm
                            net = tm - cm
                        if not moving:
                            tw = kf - tff
                            if (lower and tw >= 0.0) or (upper and tw <= 0.0):
                                net = tm - spring
                                moving = net < -scmf
                                net += cmf
                            else:
                                moving = tm < -scm
                                net = tm + cm
                            if not moving:
                                t0 += dt
                                rem -= dt
                                continue
                    a = net * inv_j
                    w1 = w + a * dt
                    if (w > 0.0 and w1 <= 0.0) or (w < 0.0 and w1 >= 0.0):
                        tc = -w / a
                        th += 0.5 * w * tc
                        w = 0.0
                        dt = tc
                        if elec:
                            i_act = cur + (i_prev - cur) * math.exp(-dt / tau)
                    elif w1 > wmax:
                        if w < wmax:
                            tr = (wmax - w) / a
                            th += 0.5 * (w + wmax) * tr + wmax * (dt - tr)
                        else:
                            th += wmax * dt
                        w = wmax
                        rate_limited = True
                    elif w1 < -wmax:
                        if w > -wmax:
                            tr = (-wmax - w) / a
                            th += 0.5 * (w - wmax) * tr - wmax * (dt - tr)
                        else:
                            th -= wmax * dt
                        w = -wmax
                        rate_limited = True
                    else:
                        th += 0.5 * (w + w1) * dt
                        w = w1
                    if th > thmax:
                        th = thmax
                        if w > 0.0:
                            w = 0.0
                        hit = True
                    elif th < -thmax:
                        th = -thmax
                        if w < 0.0:
                            w = 0.0
                        hit = True
                    g = math.atan(math.sinh(th * inv_n0)) if cos_model else th * inv_n0
                    lo = g - hb
                    hi = g + hb
                    if fin < lo:
                        fin = lo
                    elif fin > hi:
                        fin = hi
                    if fin > hold:
                        fin = lo if lo > hold else hold
                    elif fin < -hold:
                        fin = hi if hi < -hold else -hold
                    lower = fin <= lo
                    upper = fin >= hi
                    kf = kfin * fin
                    spring = kf * r
                    t0 += dt
                    rem -= dt
            if not elec:
                i_act = cur
            if th >= thmax or th <= -thmax:
                hit = True
            kk = k_first + k
            # --- the firmware's fault checks on this sample
            if armed:
                if hit:
                    if first_stop[p] < 0:
                        first_stop[p] = kk
                else:
                    if fb_encoder:
                        enc_fin = fb
                    else:
                        xe = enc * enc_x
                        enc_fin = (math.atan(math.sinh(xe)) if cos_model else xe) * deg
                    diff = abs(enc_fin - pot_deg)
                    if diff > max_disagree[p]:
                        max_disagree[p] = diff
            # --- the TickSample of this tick (state at its start, what it applied)
            if kk % record_every == 0:
                row = kk // record_every - rec_first
                out_f[0, p, row] = fin0 * deg
                out_f[1, p, row] = g0 * deg
                out_f[2, p, row] = th0 * deg
                out_f[3, p, row] = w0
                out_f[4, p, row] = torque
                out_f[5, p, row] = pot_deg
                out_f[6, p, row] = load_raw * load_lsb
                out_f[7, p, row] = fb
                out_f[8, p, row] = u
                out_f[9, p, row] = i_mean
                out_i[0, p, row] = enc
                out_i[1, p, row] = pot_raw
                out_i[2, p, row] = load_raw
                out_b[0, p, row] = sat
                out_b[1, p, row] = rate_limited
                out_b[2, p, row] = hit
        sf[p, 0] = th
        sf[p, 1] = w
        sf[p, 2] = fin
        sf[p, 3] = g
        sf[p, 4] = i_act
        sf[p, 5] = integ
        sf[p, 6] = deriv
        sf[p, 7] = prev_ec
        si[p, 0] = 1 if lower else 0
        si[p, 1] = 1 if upper else 0
        si[p, 2] = 1 if has_prev else 0


try:  # pragma: no branch - numba is optional (the `study` extra)
    import numba as _numba
except ImportError:  # pragma: no cover - exercised only without the extra
    HAVE_NUMBA = False
    _run_kernel: Any = _kernel
else:
    HAVE_NUMBA = True
    # fastmath off (the default): IEEE operations as written, no contraction into FMA.
    _run_kernel = _numba.njit(cache=True, nogil=True)(_kernel)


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
        self._cf = np.zeros((n, _NF))
        self._ci = np.zeros((n, _NI), dtype=np.int64)
        self._sf = np.zeros((n, _NSF))
        self._si = np.zeros((n, _NSI), dtype=np.int64)
        self.ref_limit_deg = np.zeros(n)
        self._noise = [_NoiseStream(p.seed) for p in self.params]
        for index, one in enumerate(self.params):
            self._load(index, one)

    def _load(self, index: int, params: Params) -> None:
        """Copy one plant's constants and initial state from the scalar emulator's objects."""
        plant = Plant(params)
        driver = Driver(params)
        sensors = Sensors(params)
        loop = ActuatorLoop(params)
        ctrl: PositionController = loop.controller
        cf = self._cf[index]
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
        ci = self._ci[index]
        ci[_COS] = plant._cos_model
        ci[_NSUB] = plant._nsub
        ci[_ELEC] = plant._elec
        ci[_SWITCHING] = driver._switching
        ci[_FB_ENC] = loop._fb_encoder
        ci[_MODIFIED] = ctrl._modified
        ci[_CONDITIONAL] = ctrl._conditional
        sf = self._sf[index]
        sf[_TH] = plant.motor_angle_rad
        sf[_W] = plant.motor_speed_rad_s
        sf[_FIN] = plant.fin_rad
        sf[_G] = plant.gear_rad
        sf[_IACT] = plant.motor_current_a
        si = self._si[index]
        si[_LOWER] = plant._lower
        si[_UPPER] = plant._upper
        self.ref_limit_deg[index] = loop.ref_limit_deg
        self._reset_controller(index)

    def _reset_controller(self, index: int) -> None:
        self._sf[index, _INTEG] = 0.0
        self._sf[index, _DERIV] = 0.0
        self._sf[index, _PREV_EC] = 0.0
        self._si[index, _HAS_PREV] = 0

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
        out_f = np.zeros((len(_F_OUT) + len(_F_OUT2), n, n_rec))
        out_i = np.zeros((len(_I_OUT), n, n_rec), dtype=np.int64)
        out_b = np.zeros((len(_B_OUT), n, n_rec), dtype=np.bool_)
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
                np.ascontiguousarray(ref2[:, start:stop]),
                per_plant,
                en[start:stop],
                noise,
                k0 + start,
                int(record_every),
                rec_first,
                out_f,
                out_i,
                out_b,
                first_stop,
                max_disagree,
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
        for row, name in enumerate((*_F_OUT, *_F_OUT2)):
            result[name] = out_f[row]
        for row, name in enumerate(_I_OUT):
            result[name] = out_i[row]
        for row, name in enumerate(_B_OUT):
            result[name] = out_b[row]
        return result
