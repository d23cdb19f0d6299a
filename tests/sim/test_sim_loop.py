"""ActuatorLoop: tick order and timing, configuration, feedback sources, sensor agreement."""

from __future__ import annotations

import math

import pytest

from sim_obc.loop import ActuatorLoop, TickSample
from sim_obc.params import Params, load_params

P = Params()

REQUIRED = (
    "ref_deg fin_deg gear_deg motor_deg motor_speed_rad_s encoder_count pot_raw pot_deg "
    "load_raw load_nm u_v current_a saturated rate_limited at_end_stop"
).split()


def test_tick_sample_fields_and_types() -> None:
    loop = ActuatorLoop(P)
    s = loop.tick(1.0, True)
    assert isinstance(s, TickSample)
    assert set(REQUIRED) <= set(TickSample._fields)
    for name in ("encoder_count", "pot_raw", "load_raw", "tick"):
        assert type(getattr(s, name)) is int
    for name in ("saturated", "rate_limited", "at_end_stop", "enabled"):
        assert type(getattr(s, name)) is bool
    assert s.pot_deg == s.pot_raw * P.sensors.pot_deg_per_lsb
    assert s.load_nm == s.load_raw * P.sensors.load_nm_per_lsb


def test_tick_reads_the_state_at_the_start_then_advances() -> None:
    loop = ActuatorLoop(P)
    first = loop.tick(5.0, True)
    assert (first.tick, first.t_s) == (0, 0.0)
    assert first.fin_deg == 0.0 and first.encoder_count == 0 and first.motor_speed_rad_s == 0.0
    assert first.u_v == 2.5 and first.saturated and first.current_a == 6.5
    after = loop.true_state()
    assert after.motor_speed_rad_s > 0.0  # the tick drove the plant
    second = loop.tick(5.0, True)
    assert (second.tick, second.t_s) == (1, P.firmware.control_period_s)
    assert second.motor_speed_rad_s == after.motor_speed_rad_s
    assert second.motor_deg == pytest.approx(math.degrees(after.motor_angle_rad))
    assert loop.tick_count == 2


def test_reference_beyond_the_command_limit_is_refused() -> None:
    loop = ActuatorLoop(P)
    for bad in (10.5, -11.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="command limit"):
            loop.tick(bad, True)
    loop.tick(10.0, True)


def test_configure_validates_and_resets() -> None:
    loop = ActuatorLoop(P)
    for _ in range(10):
        loop.tick(3.0, True)
    loop.configure(controller="mpid", kp=1.0, ki=0.0, kd=0.0, output_limit_v=2.0, feedback="pot")
    assert loop.controller.kind == "mpid" and loop.controller.integral_v == 0.0
    assert loop.feedback == "pot"
    with pytest.raises(ValueError, match="controller"):
        loop.configure(controller="lqr", kp=1, ki=0, kd=0, output_limit_v=2.5, feedback="pot")
    with pytest.raises(ValueError, match="feedback"):
        loop.configure(controller="pid", kp=1, ki=0, kd=0, output_limit_v=2.5, feedback="lvdt")
    with pytest.raises(ValueError, match="kp"):
        loop.configure(controller="pid", kp=-1, ki=0, kd=0, output_limit_v=2.5, feedback="pot")
    s = loop.tick(4.0, True)
    assert s.u_v == pytest.approx(2.0) and not s.saturated  # 1.0 * sqrt(4 - 0) = 2.0
    s = loop.tick(9.0, True)
    assert s.u_v == 2.0 and s.saturated  # 1.0 * sqrt(9 - pot) ~ 3 V, clipped at 2.0 V
    loop.reset()
    assert loop.controller.integral_v == 0.0


def test_feedback_sources() -> None:
    loop = ActuatorLoop(P)
    for _ in range(400):
        s = loop.tick(3.0, True)
    assert s.feedback_deg == loop.encoder_fin_deg(s.encoder_count)
    assert s.feedback_deg == pytest.approx(s.gear_deg, abs=0.002)  # encoder sees the gear
    loop.configure(controller="pid", kp=1.5, ki=0.1, kd=0.1, output_limit_v=2.5, feedback="pot")
    s = loop.tick(3.0, True)
    assert s.feedback_deg == s.pot_deg
    const = ActuatorLoop(load_params(overrides={"mechanics.gear_model": "constant"}))
    counts = 112_360
    assert const.encoder_fin_deg(counts) == pytest.approx(
        math.degrees(counts * 2 * math.pi / 1024 / 395.0)
    )
    assert loop.encoder_fin_deg(counts) == pytest.approx(
        math.degrees(math.atan(math.sinh(counts * 2 * math.pi / 1024 / 395.0)))
    )


def test_sensor_disagreement_is_bounded_by_backlash_and_noise() -> None:
    loop = ActuatorLoop(P)
    worst = 0.0
    for k in range(6000):
        ref = 8.0 if (k // 1000) % 2 == 0 else -8.0
        worst = max(worst, abs(loop.sensor_disagreement_deg(loop.tick(ref, True))))
    bound = (
        P.mechanics.backlash_deg / 2 + 5 * P.sensors.pot_noise_sigma_deg + P.sensors.pot_deg_per_lsb
    )
    assert 0.05 < worst < bound


def test_disarm_and_rearm() -> None:
    loop = ActuatorLoop(P)
    for _ in range(200):
        loop.tick(2.0, True)
    s = loop.tick(2.0, False)
    assert s.u_v == 0.0 and s.current_a == 0.0 and not s.enabled
    loop.reset()
    s = loop.tick(2.0, True)
    assert s.enabled and loop.controller.derivative_v == 0.0  # no derivative kick on re-arm


def test_firmware_side_conversion_agrees_with_the_plant_kinematics():
    """protocol.scaling (what the OBC publishes) and the plant's gear model are one relation."""
    import math

    from protocol import GearModel
    from protocol.scaling import encoder_fin_deg
    from sim_obc.plant import gear_angle_rad

    for motor_rad in (-70.0, -3.0, 0.0, 0.5, 12.0, 68.9):
        count = motor_rad * 1024 / (2 * math.pi)
        for model, gear_model in (("cos", GearModel.COS), ("constant", GearModel.CONSTANT)):
            assert encoder_fin_deg(count, 1024, 395.0, gear_model) == pytest.approx(
                math.degrees(gear_angle_rad(motor_rad, 395.0, model)), abs=1e-9
            )
