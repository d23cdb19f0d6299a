"""Position controllers: PID (eq. 16) and modified PID (eqs. 17-18), run at the control rate.

Gains are continuous-time on the error in fin degrees, output in volts:
``u = Kp e_c + Ki integral(e_c) + Kd d(e_c)/dt`` with ``e_c = e`` (PID) or
``e_c = sign(e) sqrt(|e|)`` (modified PID, all three terms, exactly as eq. 18; e in deg).

Discretisation at period ``T`` (see MODEL.md):

* integral: backward Euler, ``I_k = I_{k-1} + Ki T e_c[k]``;
* derivative: backward difference on the (modified) error, ``Kd (e_c[k] - e_c[k-1]) / T``;
  zero on the first update after a reset (no kick on arming); optionally first-order
  filtered (backward Euler, cut-off ``derivative_filter_hz``; 0 = off, the default);
* output clipped to +-output_limit_v; ``saturated`` when the unclipped sum lies beyond it;
* anti-windup "conditional": the integrator does not integrate on a tick where the output
  would saturate in the direction of the error, and is clamped to +-output_limit_v.
"""

from __future__ import annotations

import math

__all__ = ["CONTROLLER_KINDS", "PositionController", "modified_error"]

CONTROLLER_KINDS = ("pid", "mpid")
ANTI_WINDUP_MODES = ("conditional", "none")

_sqrt = math.sqrt


def modified_error(error_deg: float) -> float:
    """Eq. (17): ``sign(e) * sqrt(|e|)``, e in deg (result in sqrt(deg)); 0 at 0."""
    return math.copysign(_sqrt(abs(error_deg)), error_deg)


def _check_gain(name: str, value: float, unit: str, *, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{name} must be a number in {unit}, got {value!r}")
    value = float(value)
    if not math.isfinite(value) or value < 0.0 or (positive and value == 0.0):
        rel = "> 0" if positive else ">= 0"
        raise ValueError(f"{name} must be finite and {rel} {unit}, got {value!r}")
    return value


class PositionController:
    """One PID or modified-PID position controller.

    Attributes (read after :meth:`update`):
        saturated: the unclipped output exceeded +-output_limit_v on the last update.
        integral_v: integrator state (the Ki term), V.
        derivative_v: derivative term of the last update, V.
    """

    def __init__(
        self,
        *,
        kind: str,
        kp_v_per_deg: float,
        ki_v_per_deg_s: float,
        kd_v_s_per_deg: float,
        output_limit_v: float,
        period_s: float,
        anti_windup: str = "conditional",
        derivative_filter_hz: float = 0.0,
    ) -> None:
        """Configure the controller (state starts reset).

        Raises:
            ValueError: unknown kind or anti-windup mode, negative or non-finite gains.
        """
        if kind not in CONTROLLER_KINDS:
            raise ValueError(f"controller kind must be one of {CONTROLLER_KINDS}, got {kind!r}")
        if anti_windup not in ANTI_WINDUP_MODES:
            raise ValueError(f"anti_windup must be one of {ANTI_WINDUP_MODES}, got {anti_windup!r}")
        self.kind = kind
        self.kp = _check_gain("kp", kp_v_per_deg, "V/deg")
        self.ki = _check_gain("ki", ki_v_per_deg_s, "V/(deg s)")
        self.kd = _check_gain("kd", kd_v_s_per_deg, "V s/deg")
        self.output_limit_v = _check_gain("output_limit_v", output_limit_v, "V", positive=True)
        self.period_s = _check_gain("period_s", period_s, "s", positive=True)
        fc = _check_gain("derivative_filter_hz", derivative_filter_hz, "Hz")
        self.derivative_filter_hz = fc
        self.anti_windup = anti_windup
        self._modified = kind == "mpid"
        self._conditional = anti_windup == "conditional"
        self._ki_t = self.ki * self.period_s
        self._kd_over_t = self.kd / self.period_s
        # Backward-Euler first-order filter: y += beta (x - y), beta = T / (T + 1/(2 pi fc)).
        self._beta = (
            self.period_s / (self.period_s + 1.0 / (2.0 * math.pi * fc)) if fc > 0.0 else 1.0
        )
        self.saturated = False
        self.integral_v = 0.0
        self.derivative_v = 0.0
        self._prev_ec: float | None = None
        self.reset()

    def reset(self) -> None:
        """Clear the integrator, the derivative memory and the saturation flag (on arm)."""
        self.saturated = False
        self.integral_v = 0.0
        self.derivative_v = 0.0
        self._prev_ec = None

    def update(self, error_deg: float) -> float:
        """One control period: error (reference - feedback, deg) -> clipped output, V."""
        if self._modified:
            ec = math.copysign(_sqrt(abs(error_deg)), error_deg)
        else:
            ec = error_deg
        prev = self._prev_ec
        self._prev_ec = ec
        if prev is None:
            d = 0.0
        else:
            d = self._kd_over_t * (ec - prev)
            if self._beta != 1.0:
                d = self.derivative_v + self._beta * (d - self.derivative_v)
        self.derivative_v = d
        lim = self.output_limit_v
        pd = self.kp * ec + d
        i_old = self.integral_v
        i_new = i_old + self._ki_t * ec
        if self._conditional:
            v = pd + i_new
            if (v > lim and ec > 0.0) or (v < -lim and ec < 0.0):
                i_new = i_old  # saturated in the direction of the error: hold the integrator
            if i_new > lim:
                i_new = lim
            elif i_new < -lim:
                i_new = -lim
        self.integral_v = i_new
        v = pd + i_new
        if v > lim:
            self.saturated = True
            return lim
        if v < -lim:
            self.saturated = True
            return -lim
        self.saturated = False
        return v
