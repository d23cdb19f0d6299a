"""Constant-current motor driver: enable and direction flags, output +-I_max.

The OBC's control voltage ``u`` (clipped by the controller to +-2.5 V) is sampled once per
control tick. Two models of what the motor then receives during the tick:

* ``"averaged"`` (the paper's Simulink model, Fig. 5): ``I = clip(u / U_fs, -1, 1) * I_max``,
  held for the whole tick.
* ``"switching"``: the real two-level driver. Within each control period the direction flag is
  high for the fraction ``duty = 0.5 + 0.5 * clip(u / U_fs, -1, 1)`` of the period (+I_max),
  then low (-I_max): at zero command the motor is driven at +-I_max with 50 % duty and dithers
  around zero. The mean current equals the averaged model's.

Disabled (enable flag low): zero current.
"""

from __future__ import annotations

from typing import NamedTuple

from sim_obc.params import Params

__all__ = ["Driver", "DriverFlags"]


class DriverFlags(NamedTuple):
    """The two flags the OBC forwards to the driver, as seen over one control tick.

    Fields:
        enable: current output enabled.
        direction_positive: direction flag at the start of the tick (True: +I_max).
        duty: fraction of the tick with the direction flag high, in [0, 1]; for the averaged
            model, ``duty`` is the same ``0.5 + 0.5 u / U_fs`` so both models share a meaning.
    """

    enable: bool
    direction_positive: bool
    duty: float


class Driver:
    """Maps the control voltage to the motor current profile over one tick."""

    def __init__(self, params: Params) -> None:
        d = params.driver
        self.model = d.model
        self.i_max_a = d.i_max_a
        self.full_scale_v = d.full_scale_v
        self.tick_s = params.firmware.control_period_s
        self._switching = d.model == "switching"
        self._inv_fs = 1.0 / d.full_scale_v
        self._off = (0.0, 0.0, self.tick_s, 0.0)

    def command(self, u_v: float, enabled: bool) -> tuple[float, float, float, float]:
        """Current profile for one tick.

        Args:
            u_v: control voltage, V (values beyond +-full_scale_v command +-I_max).
            enabled: enable flag.

        Returns:
            ``(i_first_a, i_second_a, t_switch_s, i_mean_a)``: ``i_first_a`` on
            ``[0, t_switch_s)``, ``i_second_a`` on the rest of the tick, and the mean current
            over the tick (A, s). Averaged model: both currents equal, ``t_switch_s = tick_s``.
        """
        if not enabled:
            return self._off
        x = u_v * self._inv_fs
        if x > 1.0:
            x = 1.0
        elif x < -1.0:
            x = -1.0
        i_max = self.i_max_a
        if self._switching:
            return i_max, -i_max, (0.5 + 0.5 * x) * self.tick_s, x * i_max
        i = x * i_max
        return i, i, self.tick_s, i

    def flags(self, u_v: float, enabled: bool) -> DriverFlags:
        """The enable and direction flags for a tick with control voltage ``u_v``."""
        x = min(max(u_v * self._inv_fs, -1.0), 1.0)
        duty = 0.5 + 0.5 * x
        return DriverFlags(enabled, enabled and duty > 0.0, duty if enabled else 0.0)
