"""The OBC control loop, one 2 kHz tick at a time: sensors -> controller -> driver -> plant.

This is the numeric core the emulated firmware calls. No I/O, no protocol.

Timing convention of a :class:`TickSample` for tick ``k`` (``t_s = k / control_rate``): the
true state and the sensor readings are those at ``t_s`` (the start of the tick, when the OBC
samples); ``u_v`` and ``current_a`` are computed from those readings and applied over
``[t_s, t_s + T)``; ``rate_limited`` and ``at_end_stop`` report what happened during that
interval. The state after the tick is the next sample's.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from sim_obc.controllers import CONTROLLER_KINDS, PositionController
from sim_obc.driver import Driver
from sim_obc.params import Params
from sim_obc.plant import Plant, PlantState, gudermannian
from sim_obc.sensors import Sensors

__all__ = ["FEEDBACK_SOURCES", "ActuatorLoop", "TickSample"]

FEEDBACK_SOURCES = ("encoder", "pot")
_DEG = 180.0 / math.pi


class TickSample(NamedTuple):
    """One control tick (see the module docstring for the timing of each field).

    Fields:
        tick: OBC tick index (0 for the first tick after construction).
        t_s: tick time, s (tick / control_rate_hz).
        ref_deg: reference fin angle applied this tick, deg.
        fin_deg: true fin angle, deg.
        gear_deg: true gear-output angle (fin-equivalent, before the backlash), deg.
        motor_deg: true motor shaft angle, deg.
        motor_speed_rad_s: true motor speed, rad/s.
        torsion_torque_nm: true torsion-bar torque at the fin, N m.
        encoder_count: encoder count, signed (counts_per_rev per motor revolution).
        pot_raw: potentiometer ADC count, signed (0 = 0 deg).
        pot_deg: pot_raw * pot_deg_per_lsb, deg.
        load_raw: load-cell ADC count, signed.
        load_nm: load_raw * load_nm_per_lsb, N m.
        feedback_deg: the angle the controller used (encoder- or pot-derived), deg.
        u_v: controller output, V (0 when disabled).
        current_a: commanded driver current averaged over the tick, A.
        enabled: driver enabled (armed) this tick.
        saturated: controller output clipped at +-output_limit_v.
        rate_limited: the motor speed limit was active during the tick.
        at_end_stop: the gear hit or rests against a mechanical end stop.
    """

    tick: int
    t_s: float
    ref_deg: float
    fin_deg: float
    gear_deg: float
    motor_deg: float
    motor_speed_rad_s: float
    torsion_torque_nm: float
    encoder_count: int
    pot_raw: int
    pot_deg: float
    load_raw: int
    load_nm: float
    feedback_deg: float
    u_v: float
    current_a: float
    enabled: bool
    saturated: bool
    rate_limited: bool
    at_end_stop: bool


_new_sample = tuple.__new__  # builds a TickSample without the generated __new__'s arg binding


class ActuatorLoop:
    """Plant, driver, sensors and controller advanced together at the control rate.

    Attributes:
        params: the configuration.
        plant, driver, sensors, controller: the parts (the controller is replaced by
            :meth:`configure`).
        tick_count: ticks run so far (the OBC master clock).
        feedback: "encoder" or "pot".
    """

    def __init__(self, params: Params) -> None:
        self.params = params
        self.plant = Plant(params)
        self.driver = Driver(params)
        self.sensors = Sensors(params)
        self.tick_count = 0
        self.period_s = params.firmware.control_period_s
        self.ref_limit_deg = params.mechanics.delta_max_deg
        self._n0 = params.mechanics.gear_ratio_n0
        self._gear_model = params.mechanics.gear_model
        self._cos_model = self._gear_model == "cos"
        self._enc_x_per_count = self.sensors.encoder_rad_per_count / self._n0
        self._pot_lsb = self.sensors.pot_deg_per_lsb
        self._load_lsb = self.sensors.load_nm_per_lsb
        self._k_fin = params.mechanics.torsion_stiffness_nm_per_rad
        c = params.controller
        self.feedback = c.feedback
        self._fb_encoder = c.feedback == "encoder"
        self.controller = PositionController(
            kind=c.kind,
            kp_v_per_deg=c.kp_v_per_deg,
            ki_v_per_deg_s=c.ki_v_per_deg_s,
            kd_v_s_per_deg=c.kd_v_s_per_deg,
            output_limit_v=c.output_limit_v,
            period_s=self.period_s,
            anti_windup=c.anti_windup,
            derivative_filter_hz=c.derivative_filter_hz,
        )

    def configure(
        self,
        *,
        controller: str,
        kp: float,
        ki: float,
        kd: float,
        output_limit_v: float,
        feedback: str,
        derivative_filter_hz: float | None = None,
        anti_windup: str | None = None,
    ) -> None:
        """Select and tune the controller; its state is reset.

        Args:
            controller: "pid" or "mpid".
            kp: V/deg; ki: V/(deg s); kd: V s/deg (continuous-time, error in fin degrees).
            output_limit_v: output clip, V (the driver maps full_scale_v to I_max).
            feedback: "encoder" (motor side, via the gear model) or "pot" (fin side).
            derivative_filter_hz: derivative filter cut-off, Hz (0 = none); None keeps the
                current setting.
            anti_windup: "conditional" or "none"; None keeps the current setting.

        Raises:
            ValueError: unknown controller or feedback, invalid gains.
        """
        if controller not in CONTROLLER_KINDS:
            raise ValueError(f"controller must be one of {CONTROLLER_KINDS}, got {controller!r}")
        if feedback not in FEEDBACK_SOURCES:
            raise ValueError(f"feedback must be one of {FEEDBACK_SOURCES}, got {feedback!r}")
        old = self.controller
        self.controller = PositionController(
            kind=controller,
            kp_v_per_deg=kp,
            ki_v_per_deg_s=ki,
            kd_v_s_per_deg=kd,
            output_limit_v=output_limit_v,
            period_s=self.period_s,
            anti_windup=old.anti_windup if anti_windup is None else anti_windup,
            derivative_filter_hz=(
                old.derivative_filter_hz if derivative_filter_hz is None else derivative_filter_hz
            ),
        )
        self.feedback = feedback
        self._fb_encoder = feedback == "encoder"

    def reset(self) -> None:
        """Reset the controller state (integrator, derivative memory): call on arm."""
        self.controller.reset()

    def encoder_fin_deg(self, encoder_count: int) -> float:
        """Fin-equivalent angle from an encoder count through the gear model, deg.

        Sees the gear output, not the fin: it does not include the backlash.
        """
        x = encoder_count * self._enc_x_per_count
        return (gudermannian(x) if self._cos_model else x) * _DEG

    def sensor_disagreement_deg(self, sample: TickSample) -> float:
        """Encoder-derived fin angle minus the pot angle, deg.

        In a healthy actuator this stays within half the backlash plus pot noise and
        quantisation (about 0.1 + 3 * 0.02 + 0.01 deg with the defaults); the firmware's fault
        check compares its magnitude with a threshold.
        """
        return self.encoder_fin_deg(sample.encoder_count) - sample.pot_deg

    def true_state(self) -> PlantState:
        """The plant's true state now (after the last tick)."""
        return self.plant.state()

    def tick(self, ref_deg: float, enabled: bool) -> TickSample:
        """Run one control period.

        Order: read the sensors (state at the start of the tick), compute the controller
        (if enabled; zero output and current otherwise), drive the plant through the tick.

        Args:
            ref_deg: reference fin angle, deg, within +-delta_max_deg.
            enabled: driver enabled (armed).

        Raises:
            ValueError: ``ref_deg`` non-finite or beyond the command limit.
        """
        lim = self.ref_limit_deg
        if not -lim <= ref_deg <= lim:
            raise ValueError(f"ref_deg {ref_deg!r} is outside the +-{lim:g} deg command limit")
        plant = self.plant
        th = plant.motor_angle_rad
        fin = plant.fin_rad
        g = plant.gear_rad
        w = plant.motor_speed_rad_s
        torque = self._k_fin * fin
        enc, pot_raw, load_raw = self.sensors.read(th, fin, torque)
        pot_deg = pot_raw * self._pot_lsb
        if self._fb_encoder:
            x = enc * self._enc_x_per_count
            fb = (gudermannian(x) if self._cos_model else x) * _DEG
        else:
            fb = pot_deg
        if enabled:
            ctrl = self.controller
            u = ctrl.update(ref_deg - fb)
            sat = ctrl.saturated
        else:
            u = 0.0
            sat = False
        i1, i2, t_sw, i_mean = self.driver.command(u, enabled)
        rate_limited, at_stop = plant.advance_tick(i1, i2, t_sw)
        k = self.tick_count
        self.tick_count = k + 1
        return _new_sample(
            TickSample,
            (
                k,
                k * self.period_s,
                ref_deg,
                fin * _DEG,
                g * _DEG,
                th * _DEG,
                w,
                torque,
                enc,
                pot_raw,
                pot_deg,
                load_raw,
                load_raw * self._load_lsb,
                fb,
                u,
                i_mean,
                enabled,
                sat,
                rate_limited,
                at_stop,
            ),
        )
