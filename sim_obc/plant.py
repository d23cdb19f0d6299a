"""Nonlinear EMA-AFC plant: motor, gear train with backlash, torsion-bar load, friction, stops.

Equations (1)-(15) of the seed paper, integrated at a fixed substep (see MODEL.md):

* motor torque ``T_m = K_M I`` (1, 15); optional current lag ``tau_e = L_A / R_A`` (4);
* one rigid rotating body at the motor with inertia ``J = J_m + J_L`` (5, 7);
* Coulomb friction with Karnopp stiction (9-11), optional viscous friction B;
* torsion-bar load proportional to the FIN angle (12, 13), reflected through ``N(alpha)``;
* screw-lever ratio ``N(alpha) = N0 / cos(alpha)`` (14) or constant ``N0``;
* motor speed limit ``|omega_m| <= omega_max`` (the paper's rate limiter);
* backlash between gear output and fin; quasi-static (massless) output side with its own
  share of the friction, so the fin is held by friction or pressed against the gear by the
  torsion bar; mechanical end stops.

State is SI: rad, rad/s, N m, A, s. Angles at the fin side are "fin-equivalent" radians.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from sim_obc.kernel import GD_SERIES_MAX_X, cosine, gd_series, gudermannian
from sim_obc.params import Params

__all__ = [
    "GD_SERIES_MAX_X",
    "Plant",
    "PlantState",
    "cosine",
    "gd_series",
    "gear_angle_rad",
    "gear_ratio",
    "gudermannian",
    "motor_angle_for_gear_rad",
]

_exp = math.exp
_DEG = 180.0 / math.pi


def gear_angle_rad(motor_angle_rad: float, n0: float, model: str) -> float:
    """Gear-output (fin-equivalent) angle for a motor angle, rad.

    "cos": integrating ``d(alpha)/dt = omega_m cos(alpha) / N0`` (ratio N0 / cos(alpha), eq. 14)
    from zero gives ``alpha = gd(theta_m / N0) = atan(sinh(theta_m / N0))`` (the Gudermannian
    function), i.e. ``sin(alpha) = tanh(theta_m / N0)``. "constant": ``alpha = theta_m / N0``.
    """
    x = motor_angle_rad / n0
    if model == "cos":
        return gudermannian(x)
    return x


def motor_angle_for_gear_rad(gear_angle: float, n0: float, model: str) -> float:
    """Inverse of :func:`gear_angle_rad`: motor angle for a gear-output angle, rad.

    "cos": ``theta_m = N0 atanh(sin(alpha))``; "constant": ``theta_m = N0 alpha``.
    """
    if model == "cos":
        return n0 * math.atanh(math.sin(gear_angle))
    return n0 * gear_angle


def gear_ratio(gear_angle: float, n0: float, model: str) -> float:
    """Motor-to-fin speed ratio N(alpha) = d(theta_m)/d(alpha) (eq. 14), dimensionless."""
    if model == "cos":
        return n0 / math.cos(gear_angle)
    return n0


class PlantState(NamedTuple):
    """Snapshot of the true plant state (SI units, angles in fin-equivalent rad at the fin).

    Fields:
        motor_angle_rad: motor shaft angle theta_m from the zero-deflection position, rad.
        motor_speed_rad_s: motor speed omega_m, rad/s.
        gear_rad: gear (lever) output angle, fin-equivalent, rad.
        fin_rad: true fin angle, rad.
        motor_current_a: current in the motor at the end of the last tick, A.
        torsion_torque_nm: torsion-bar torque at the fin, N m (positive for a positive fin).
        contact: +1 if the gear pushes the fin towards positive angles (fin at gear - b/2),
            -1 if towards negative (fin at gear + b/2), 0 if the fin is free in the backlash
            (or the backlash is zero, when both walls touch the fin).
    """

    motor_angle_rad: float
    motor_speed_rad_s: float
    gear_rad: float
    fin_rad: float
    motor_current_a: float
    torsion_torque_nm: float
    contact: int


class Plant:
    """The mechanical plant, advanced one control tick at a time.

    The public state attributes ``motor_angle_rad``, ``motor_speed_rad_s``, ``gear_rad``,
    ``fin_rad`` and ``motor_current_a`` are read-only by convention (plain attributes for speed);
    change the state with :meth:`set_state`.
    """

    def __init__(self, params: Params) -> None:
        m = params.mechanics
        self.params = params
        self.gear_model = m.gear_model
        self._n0 = m.gear_ratio_n0
        self._inv_n0 = 1.0 / m.gear_ratio_n0
        self._cos_model = m.gear_model == "cos"
        self._inv_j = 1.0 / params.j_total_kg_m2
        self._km = params.motor.torque_constant_nm_per_a
        self._k_fin = m.torsion_stiffness_nm_per_rad
        self._tf_fin = m.fin_friction_share * m.friction_tf_nm
        # The motor-side share of Tf sits before the lever (gearhead, roller screw), where the
        # ratio to the motor is constant: reflected with N0. The fin share goes through N(alpha).
        self._c_motor = (1.0 - m.fin_friction_share) * m.friction_tf_nm / m.gear_ratio_n0
        self._static = m.static_friction_ratio
        self._b = m.viscous_b_nm_s_per_rad
        self._hb = 0.5 * math.radians(m.backlash_deg)
        # Fin angle beyond which the torsion bar overcomes the fin-side friction.
        self._hold = self._tf_fin / self._k_fin if self._k_fin > 0.0 else math.inf
        self._w_max = params.motor.omega_max_rad_s
        self._fin_stop = math.radians(m.end_stop_deg)
        # The fin stops at +-end_stop; the gear then stops after taking up half the backlash.
        self._theta_max = motor_angle_for_gear_rad(
            self._fin_stop + self._hb, self._n0, self.gear_model
        )
        fw = params.firmware
        self.tick_s = fw.control_period_s
        self.substep_s = fw.substep_s
        self._nsub = fw.substeps
        self._elec = params.motor.electrical_dynamics and params.motor.armature_inductance_h > 0
        self._tau = params.motor.electrical_time_constant_s
        self.motor_angle_rad = 0.0
        self.motor_speed_rad_s = 0.0
        self.gear_rad = 0.0
        self.fin_rad = 0.0
        self.motor_current_a = 0.0
        self._lower = False
        self._upper = False
        self.reset()

    # --- state ------------------------------------------------------------------------------

    def reset(self) -> None:
        """At rest at zero deflection, fin centred in the backlash, no current."""
        self.set_state(motor_angle_rad=0.0)

    def set_state(
        self,
        *,
        motor_angle_rad: float,
        motor_speed_rad_s: float = 0.0,
        fin_deg: float | None = None,
        motor_current_a: float = 0.0,
    ) -> None:
        """Place the plant in a state (for tests, fault injection and initial conditions).

        Args:
            motor_angle_rad: motor angle, rad; must be within the end stops.
            motor_speed_rad_s: motor speed, rad/s; must be within the speed limit.
            fin_deg: fin angle, deg; must lie within the backlash around the gear angle.
                ``None``: centred on the gear. The torsion bar then presses the fin against
                the gear if it overcomes the fin-side friction.
            motor_current_a: motor current, A (matters only with electrical dynamics).

        Raises:
            ValueError: a value outside its physical range.
        """
        if not abs(motor_angle_rad) <= self._theta_max:
            raise ValueError(f"motor_angle_rad {motor_angle_rad!r} is beyond the end stops")
        if not abs(motor_speed_rad_s) <= self._w_max:
            raise ValueError(
                f"motor_speed_rad_s {motor_speed_rad_s!r} exceeds the limit {self._w_max:g} rad/s"
            )
        if not math.isfinite(motor_current_a):
            raise ValueError(f"motor_current_a must be finite, got {motor_current_a!r}")
        g = gear_angle_rad(motor_angle_rad, self._n0, self.gear_model)
        fin = g if fin_deg is None else math.radians(fin_deg)
        if not g - self._hb - 1e-12 <= fin <= g + self._hb + 1e-12:
            raise ValueError(
                f"fin_deg {fin_deg!r} is outside the backlash around the gear angle "
                f"{math.degrees(g):.6f} deg"
            )
        if abs(fin) > self._fin_stop + 1e-12:
            raise ValueError(f"fin_deg {fin_deg!r} is beyond the end stops")
        self.motor_angle_rad = float(motor_angle_rad)
        self.motor_speed_rad_s = float(motor_speed_rad_s)
        self.motor_current_a = float(motor_current_a)
        self.gear_rad = g
        self._place_fin(fin)

    def _place_fin(self, fin: float) -> None:
        """Apply the backlash and torsion-bar projection to ``fin`` and set the contact flags."""
        g, hb, hold = self.gear_rad, self._hb, self._hold
        lo, hi = g - hb, g + hb
        fin = min(max(fin, lo), hi)
        if fin > hold:
            fin = max(lo, hold)
        elif fin < -hold:
            fin = min(hi, -hold)
        self.fin_rad = fin
        self._lower = fin <= lo
        self._upper = fin >= hi

    @property
    def fin_deg(self) -> float:
        """True fin angle, deg."""
        return self.fin_rad * _DEG

    @property
    def gear_deg(self) -> float:
        """Gear-output angle, fin-equivalent, deg."""
        return self.gear_rad * _DEG

    @property
    def motor_deg(self) -> float:
        """Motor shaft angle, deg."""
        return self.motor_angle_rad * _DEG

    @property
    def torsion_torque_nm(self) -> float:
        """Torsion-bar torque at the fin (what the load cell measures), N m."""
        return self._k_fin * self.fin_rad

    @property
    def contact(self) -> int:
        """+1: fin on the wall that pushes it positive, -1: negative, 0: free (see PlantState)."""
        return int(self._lower) - int(self._upper)

    @property
    def motor_angle_limit_rad(self) -> float:
        """Motor angle at which the gear is blocked by the end stops, rad."""
        return self._theta_max

    def state(self) -> PlantState:
        """The true state as a :class:`PlantState`."""
        return PlantState(
            self.motor_angle_rad,
            self.motor_speed_rad_s,
            self.gear_rad,
            self.fin_rad,
            self.motor_current_a,
            self.torsion_torque_nm,
            self.contact,
        )

    # --- integration ------------------------------------------------------------------------

    def advance(self, duration_s: float, current_a: float) -> None:
        """Advance whole ticks covering ``duration_s`` with a constant driver current (tests)."""
        n = round(duration_s / self.tick_s)
        step = self.advance_tick
        t = self.tick_s
        for _ in range(n):
            step(current_a, current_a, t)

    def advance_tick(
        self, i_first_a: float, i_second_a: float, t_switch_s: float
    ) -> tuple[bool, bool]:
        """Integrate one control tick with a two-level driver current.

        The driver commands ``i_first_a`` on ``[0, t_switch_s)`` and ``i_second_a`` on
        ``[t_switch_s, tick_s)``; pass ``t_switch_s = tick_s`` for a current held all tick.
        The fixed substep containing the switching instant is split there.

        Returns:
            ``(rate_limited, at_end_stop)``: the speed limit was active during the tick; the
            gear hit or sits against an end stop.
        """
        # Locals for speed: this is the hot path (pure scalar math, no allocation).
        th = self.motor_angle_rad
        w = self.motor_speed_rad_s
        fin = self.fin_rad
        g = self.gear_rad
        lower = self._lower
        upper = self._upper
        i_act = self.motor_current_a
        inv_n0 = self._inv_n0
        cos_model = self._cos_model
        # Fin-to-motor torque factor 1/N(alpha), frozen for the tick (alpha moves < 0.08 deg).
        r = cosine(g) * inv_n0 if cos_model else inv_n0
        kfin = self._k_fin
        tff = self._tf_fin
        cm = self._c_motor
        cmf = cm + tff * r
        scm = self._static * cm
        scmf = self._static * cmf
        b = self._b
        inv_j = self._inv_j
        km = self._km
        wmax = self._w_max
        thmax = self._theta_max
        hb = self._hb
        hold = self._hold
        h = self.substep_s
        elec = self._elec
        tau = self._tau
        kf = kfin * fin
        spring = kf * r
        rate_limited = False
        hit = False
        cur = i_first_a
        for j in range(self._nsub):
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
                    # Exact first-order lag; torque from the mean current over the piece.
                    e = _exp(-dt / tau)
                    tm = km * (cur + (i_act - cur) * (1.0 - e) * tau / dt)
                    i_act = cur + (i_act - cur) * e
                else:
                    tm = km * cur
                # Net torque. Engaged in direction d iff the wall in contact can supply the
                # force the massless fin needs: T_wall = k*fin + d*Tf_fin, >= 0 on the lower
                # wall, <= 0 on the upper. Engaged: spring and all friction; else motor share.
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
                    # At rest (Karnopp): move only if the applied torque exceeds breakaway.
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
                            # Stuck: exactly zero speed, nothing moves for this piece.
                            t0 += dt
                            rem -= dt
                            continue
                a = net * inv_j
                w1 = w + a * dt
                if (w > 0.0 and w1 <= 0.0) or (w < 0.0 and w1 >= 0.0):
                    # Speed reaches zero inside the piece: stop there (exact for constant
                    # acceleration); the rest of the piece goes through the stick check.
                    tc = -w / a
                    th += 0.5 * w * tc
                    w = 0.0
                    dt = tc
                    if elec:
                        i_act = cur + (i_prev - cur) * _exp(-dt / tau)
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
                    # Constant acceleration over the piece: trapezoid is exact.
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
                # Gear output, then the fin: pushed by a wall, or moved by the torsion bar
                # towards zero (until a wall or the friction-hold angle) if it wins over friction.
                g = gudermannian(th * inv_n0) if cos_model else th * inv_n0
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
        self.motor_angle_rad = th
        self.motor_speed_rad_s = w
        self.fin_rad = fin
        self.gear_rad = g
        self._lower = lower
        self._upper = upper
        self.motor_current_a = i_act if elec else cur
        if th >= thmax or th <= -thmax:
            hit = True
        return rate_limited, hit
