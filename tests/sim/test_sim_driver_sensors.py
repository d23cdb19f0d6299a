"""Driver models (averaged and switching, electrical lag) and sensor quantisation and noise."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_obc.driver import Driver
from sim_obc.loop import ActuatorLoop
from sim_obc.params import Params, load_params
from sim_obc.plant import Plant
from sim_obc.sensors import Sensors

P = Params()
T = P.firmware.control_period_s


def test_averaged_driver_maps_and_clips() -> None:
    d = Driver(P)
    assert d.command(1.25, True) == (3.25, 3.25, T, 3.25)
    assert d.command(-5.0, True) == (-6.5, -6.5, T, -6.5)
    assert d.command(2.0, False) == (0.0, 0.0, T, 0.0)


def test_switching_driver_duty_cycle() -> None:
    d = Driver(load_params(overrides={"driver.model": "switching"}))
    i1, i2, t_sw, i_mean = d.command(0.0, True)
    assert (i1, i2, i_mean) == (6.5, -6.5, 0.0) and t_sw == pytest.approx(0.5 * T)
    _, _, t_sw, i_mean = d.command(1.25, True)
    assert t_sw == pytest.approx(0.75 * T) and i_mean == pytest.approx(3.25)
    assert d.command(9.0, True)[2] == pytest.approx(T)  # duty clipped at 100 %
    assert d.command(0.3, False) == (0.0, 0.0, T, 0.0)
    flags = d.flags(-1.25, True)
    assert flags.enable and flags.direction_positive and flags.duty == pytest.approx(0.25)


def test_switching_is_integrated_at_the_exact_switching_instant() -> None:
    # Frictionless, unloaded: the speed gained over a tick is K_M * I_max * (2 duty - 1) T / J
    # for any duty, also one that does not fall on the 10 kHz substep grid.
    p = load_params(overrides={"mechanics.friction_tf_nm": 0.0, "mechanics.ta_max_nm": 0.0})
    km, i_max, j = p.motor.torque_constant_nm_per_a, p.driver.i_max_a, p.j_total_kg_m2
    for duty in (0.5, 0.37, 0.8123):
        plant = Plant(p)
        plant.set_state(motor_angle_rad=0.0, motor_speed_rad_s=200.0)
        plant.advance_tick(i_max, -i_max, duty * T)
        expected = 200.0 + km * i_max * (2 * duty - 1) * T / j
        assert plant.motor_speed_rad_s == pytest.approx(expected, rel=1e-12)
        # Position is exact for piecewise-constant acceleration.
        a = km * i_max / j
        t1 = duty * T
        w1 = 200.0 + a * t1
        th = 200.0 * t1 + 0.5 * a * t1**2 + w1 * (T - t1) - 0.5 * a * (T - t1) ** 2
        assert plant.motor_angle_rad == pytest.approx(th, rel=1e-12)


def test_switching_at_zero_command_dithers_far_below_the_backlash() -> None:
    loop = ActuatorLoop(load_params(overrides={"driver.model": "switching"}))
    loop.configure(controller="pid", kp=0.0, ki=0.0, kd=0.0, output_limit_v=2.5, feedback="encoder")
    speeds, gears = [], []
    for _ in range(400):
        s = loop.tick(0.0, True)
        speeds.append(s.motor_speed_rad_s)
        gears.append(s.gear_deg)
        assert s.current_a == 0.0  # mean current
    # The motor is driven at +-I_max all the time: it moves, but the output hardly does.
    assert max(abs(w) for w in speeds) > 0.0
    assert max(abs(g) for g in gears) < 0.01 * P.mechanics.backlash_deg


def test_disabled_driver_gives_no_current() -> None:
    loop = ActuatorLoop(P)
    for _ in range(100):
        s = loop.tick(5.0, False)
        assert s.u_v == 0.0 and s.current_a == 0.0 and not s.saturated
    assert loop.plant.motor_speed_rad_s == 0.0 and loop.plant.fin_rad == 0.0


def test_electrical_dynamics_lag_the_current_by_la_over_ra() -> None:
    p = load_params(overrides={"motor.electrical_dynamics": True})
    tau = p.motor.electrical_time_constant_s
    plant = Plant(p)
    plant.advance_tick(6.5, 6.5, T)
    assert plant.motor_current_a == pytest.approx(6.5 * (1 - math.exp(-T / tau)), rel=1e-9)
    # The speed lags the instantaneous-current model by the lost charge K_M * I * tau (1 - e).
    ideal = Plant(P)
    ideal.advance_tick(6.5, 6.5, T)
    assert 0.0 < plant.motor_speed_rad_s < ideal.motor_speed_rad_s


def test_pot_quantisation_noise_and_clipping() -> None:
    quiet = Sensors(load_params(overrides={"sensors.pot_noise_sigma_deg": 0.0}))
    lsb = quiet.pot_deg_per_lsb
    for deg in (0.0, 1.0, -7.3, 10.0):
        _, raw, _ = quiet.read(0.0, math.radians(deg), 0.0)
        assert raw == math.floor(deg / lsb + 0.5)
        assert abs(raw * lsb - deg) <= lsb / 2 + 1e-12
    assert quiet.read(0.0, math.radians(45.0), 0.0)[1] == 2047
    assert quiet.read(0.0, math.radians(-45.0), 0.0)[1] == -2048
    noisy = Sensors(P)
    raws = [noisy.read(0.0, math.radians(5.0), 0.0)[1] for _ in range(10_000)]
    degs = np.array(raws) * lsb
    assert np.mean(degs) == pytest.approx(5.0, abs=0.002)
    assert np.std(degs) == pytest.approx(math.hypot(0.02, lsb / math.sqrt(12)), rel=0.05)


def test_load_cell_range_and_sign() -> None:
    quiet = Sensors(load_params(overrides={"sensors.load_noise_sigma_nm": 0.0}))
    assert quiet.read(0.0, 0.0, -19.0)[2] == round(-19.0 / quiet.load_nm_per_lsb)
    assert quiet.read(0.0, 0.0, 100.0)[2] == 32767
    assert quiet.read(0.0, 0.0, -100.0)[2] == -32768


def _noise_run(seed: int) -> tuple[list[int], list[int]]:
    loop = ActuatorLoop(load_params(overrides={"seed": seed}))
    pots, loads = [], []
    for _ in range(5000):  # more than one noise block
        s = loop.tick(2.0, True)
        pots.append(s.pot_raw)
        loads.append(s.load_raw)
    return pots, loads


def test_same_seed_same_output_different_seed_different_noise() -> None:
    a, b, c = _noise_run(1), _noise_run(1), _noise_run(2)
    assert a == b
    assert a[0] != c[0] and a[1] != c[1]
    sensors = Sensors(P)
    first = [sensors.read(0.0, 0.0, 0.0) for _ in range(10)]
    sensors.reseed(P.seed)
    assert [sensors.read(0.0, 0.0, 0.0) for _ in range(10)] == first
