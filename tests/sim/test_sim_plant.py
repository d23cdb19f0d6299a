"""Plant physics: speed limit, stiction, backlash, load, friction, encoder, stops, gear model."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim_obc.params import Params, load_params
from sim_obc.plant import (
    GD_SERIES_MAX_X,
    Plant,
    cosine,
    gd_series,
    gear_angle_rad,
    gear_ratio,
    gudermannian,
    motor_angle_for_gear_rad,
)
from sim_obc.sensors import Sensors

P = Params()
T = P.firmware.control_period_s
N0 = P.mechanics.gear_ratio_n0


def theta_for_gear_deg(gear_deg: float, model: str = "cos") -> float:
    return motor_angle_for_gear_rad(math.radians(gear_deg), N0, model)


def energy_j(plant: Plant, params: Params = P) -> float:
    """Kinetic energy at the motor plus torsion-bar potential energy, J."""
    k = params.mechanics.torsion_stiffness_nm_per_rad
    return 0.5 * params.j_total_kg_m2 * plant.motor_speed_rad_s**2 + 0.5 * k * plant.fin_rad**2


def test_speed_never_exceeds_omega_max_and_fin_rate_is_limited() -> None:
    plant = Plant(P)
    w_max = P.motor.omega_max_rad_s
    speeds, flags, fins = [], [], []
    for _ in range(400):  # 0.2 s at +I_max from rest at 0 deg
        rl, _ = plant.advance_tick(6.5, 6.5, T)
        speeds.append(plant.motor_speed_rad_s)
        flags.append(rl)
        fins.append(plant.fin_deg)
    speeds_a = np.array(speeds)
    assert speeds_a.max() <= w_max
    assert speeds_a.max() == pytest.approx(w_max)
    assert any(flags) and not flags[0]
    # At the limit the fin moves at omega_max cos(alpha) / N0 (about 144 deg/s near zero).
    i = int(np.argmax(flags))
    rate = (fins[i + 20] - fins[i]) / (20 * T)
    alpha = math.radians(fins[i + 10])
    assert rate == pytest.approx(math.degrees(w_max * math.cos(alpha) / N0), rel=1e-3)
    assert rate == pytest.approx(P.fin_rate_max_deg_s, rel=0.01)


def test_stays_exactly_at_rest_below_breakaway_without_chatter() -> None:
    plant = Plant(P)
    c_motor_side = (1 - P.mechanics.fin_friction_share) * P.coulomb_c_nm
    i_hold = 0.9 * c_motor_side / P.motor.torque_constant_nm_per_a  # just below breakaway
    for _ in range(2000):
        plant.advance_tick(i_hold, i_hold, T)
        assert plant.motor_speed_rad_s == 0.0
        assert plant.motor_angle_rad == 0.0
    # Just above breakaway it moves.
    plant.advance_tick(1.2 * i_hold / 0.9, 1.2 * i_hold / 0.9, T)
    assert plant.motor_speed_rad_s > 0.0


def test_engaged_against_the_torsion_bar_holds_within_the_friction_band() -> None:
    # Fin at 8 deg pressed on the gear by the torsion bar: the motor must hold 15.2 N m at the
    # fin; friction (all of Tf, since engaged) gives a band of +-Tf around it.
    plant = Plant(P)
    plant.set_state(motor_angle_rad=theta_for_gear_deg(8.1), fin_deg=8.0)
    assert plant.contact == 1
    r = math.cos(plant.gear_rad) / N0
    spring_m = P.mechanics.torsion_stiffness_nm_per_rad * plant.fin_rad * r
    c_total = P.mechanics.friction_tf_nm * r
    km = P.motor.torque_constant_nm_per_a
    for torque in (spring_m - 0.95 * c_total, spring_m, spring_m + 0.95 * c_total):
        plant.set_state(motor_angle_rad=theta_for_gear_deg(8.1), fin_deg=8.0)
        th0 = plant.motor_angle_rad
        speeds = []
        for _ in range(1000):
            plant.advance_tick(torque / km, torque / km, T)
            speeds.append(plant.motor_speed_rad_s)
        assert speeds == [0.0] * 1000
        assert plant.motor_angle_rad == th0
    plant.advance_tick((spring_m + 1.05 * c_total) / km, (spring_m + 1.05 * c_total) / km, T)
    assert plant.motor_speed_rad_s > 0.0
    plant.set_state(motor_angle_rad=theta_for_gear_deg(8.1), fin_deg=8.0)
    plant.advance_tick((spring_m - 1.05 * c_total) / km, (spring_m - 1.05 * c_total) / km, T)
    assert plant.motor_speed_rad_s < 0.0


def test_reversal_takes_up_the_backlash_before_the_fin_moves() -> None:
    # Near zero the torsion bar is weaker than the fin-side friction: the fin is held.
    plant = Plant(P)
    plant.set_state(motor_angle_rad=theta_for_gear_deg(0.5))
    for _ in range(60):  # push positive: the gear takes up the play and drives the fin
        plant.advance_tick(3.0, 3.0, T)
    assert plant.contact == 1
    assert plant.gear_deg - plant.fin_deg == pytest.approx(0.1, abs=1e-9)
    while plant.motor_speed_rad_s > 0.0:  # brake and reverse
        plant.advance_tick(-3.0, -3.0, T)
    gear_turn, fin_turn = plant.gear_deg, plant.fin_deg
    fin_moved_at_gear_travel = None
    for _ in range(200):
        plant.advance_tick(-3.0, -3.0, T)
        if fin_moved_at_gear_travel is None and plant.fin_deg < fin_turn - 1e-9:
            fin_moved_at_gear_travel = gear_turn - plant.gear_deg
    assert plant.contact == -1
    assert fin_moved_at_gear_travel is not None
    # The gear travels the whole play (0.2 deg) before the fin moves (one tick resolution).
    assert 0.2 <= fin_moved_at_gear_travel <= 0.2 + 0.08
    assert plant.fin_deg - plant.gear_deg == pytest.approx(0.1, abs=1e-9)


def test_torsion_bar_preloads_the_backlash_away_from_zero() -> None:
    # At 8 deg the bar (15.2 N m) beats the fin friction (5 N m): reversing towards zero, the
    # fin follows the gear at once (stays on the same wall), as a spring-loaded train does.
    plant = Plant(P)
    plant.set_state(motor_angle_rad=theta_for_gear_deg(8.1), fin_deg=8.0)
    for _ in range(100):
        plant.advance_tick(-2.0, -2.0, T)
        assert plant.contact == 1
        assert plant.gear_deg - plant.fin_deg == pytest.approx(0.1, abs=1e-9)
    assert plant.fin_deg < 7.5


def test_load_cell_reads_19_nm_at_10_deg() -> None:
    plant = Plant(P)
    plant.set_state(motor_angle_rad=theta_for_gear_deg(10.1), fin_deg=10.0)
    sensors = Sensors(P)
    i_hold = plant.torsion_torque_nm * math.cos(plant.gear_rad) / N0 / 0.026
    readings = []
    for _ in range(4000):
        plant.advance_tick(i_hold, i_hold, T)
        _, _, raw = sensors.read(plant.motor_angle_rad, plant.fin_rad, plant.torsion_torque_nm)
        readings.append(raw * sensors.load_nm_per_lsb)
    assert plant.fin_deg == pytest.approx(10.0, abs=1e-12)  # held statically
    assert np.mean(readings) == pytest.approx(19.0, abs=0.005)
    assert np.std(readings) == pytest.approx(P.sensors.load_noise_sigma_nm, rel=0.1)


def test_friction_dissipates_energy_and_stops_the_motor() -> None:
    plant = Plant(P)
    plant.set_state(motor_angle_rad=theta_for_gear_deg(1.0), motor_speed_rad_s=600.0)
    e_prev = energy_j(plant)
    stopped_at = None
    for k in range(2000):
        plant.advance_tick(0.0, 0.0, T)
        e = energy_j(plant)
        assert e <= e_prev + 1e-12  # never gains energy
        e_prev = e
        if plant.motor_speed_rad_s == 0.0 and stopped_at is None:
            stopped_at = k
    assert stopped_at is not None
    assert plant.motor_speed_rad_s == 0.0  # and stays stopped (torque below breakaway)


def test_coasting_deceleration_is_the_coulomb_friction() -> None:
    # No load (Ta_max = 0), all friction at the motor side: dw/dt = -C / J exactly.
    p = load_params(overrides={"mechanics.ta_max_nm": 0.0, "mechanics.fin_friction_share": 0.0})
    plant = Plant(p)
    plant.set_state(motor_angle_rad=0.0, motor_speed_rad_s=100.0)
    plant.advance_tick(0.0, 0.0, T)
    expected = 100.0 - p.coulomb_c_nm / p.j_total_kg_m2 * T
    assert plant.motor_speed_rad_s == pytest.approx(expected, rel=1e-12)
    # Friction opposes motion in both directions and never reverses it.
    plant.set_state(motor_angle_rad=0.0, motor_speed_rad_s=-1.0)
    for _ in range(10):
        plant.advance_tick(0.0, 0.0, T)
        assert plant.motor_speed_rad_s == 0.0 or plant.motor_speed_rad_s < 0.0
    assert plant.motor_speed_rad_s == 0.0


def test_encoder_counts_per_output_degree() -> None:
    sensors = Sensors(P)
    expected = N0 * 1024 / 360.0  # 1123.6 counts per fin degree at small angle
    for model in ("cos", "constant"):
        th = theta_for_gear_deg(0.5, model)
        assert sensors.encoder_count(th) / 0.5 == pytest.approx(expected, rel=2e-3)
    assert sensors.encoder_count(-1e-9) == -1  # floor, signed
    assert sensors.encoder_count(2 * math.pi) == 1024


def test_end_stops_hold() -> None:
    plant = Plant(P)
    stop = P.mechanics.end_stop_deg
    for current in (6.5, -6.5):
        plant.reset()
        flags = []
        for _ in range(1000):
            _, at_stop = plant.advance_tick(current, current, T)
            flags.append(at_stop)
            assert abs(plant.fin_deg) <= stop + 1e-9
        assert flags[-1] and not flags[0]
        assert abs(plant.fin_deg) == pytest.approx(stop, abs=1e-9)
        assert abs(plant.gear_deg) == pytest.approx(stop + 0.1, abs=1e-9)
        assert plant.motor_speed_rad_s == 0.0
    # Released, the torsion bar (22.8 N m at 12 deg) drives it back off the stop.
    plant.advance(0.05, 0.0)
    assert abs(plant.fin_deg) < stop - 0.5


def _gd_exact(x: float, n_terms: int = 40) -> Fraction:
    """gd(x) from 40 terms of its Taylor series in exact rationals (error < 1e-35 here)."""
    euler = [1]
    for m in range(1, n_terms):
        euler.append(-sum(math.comb(2 * m, 2 * k) * euler[k] for k in range(m)))
    xf = Fraction(x)
    return sum(
        (Fraction(e, math.factorial(2 * k + 1)) * xf ** (2 * k + 1) for k, e in enumerate(euler)),
        Fraction(0),
    )


def test_gudermannian_series_is_within_an_ulp_of_the_exact_value() -> None:
    """The plant's gear function (and the batched kernel's) against exact arithmetic."""
    rng = np.random.default_rng(7)
    edge = np.nextafter(GD_SERIES_MAX_X, 0.0)
    xs = [*rng.uniform(-GD_SERIES_MAX_X, GD_SERIES_MAX_X, 300), 1e-9, -1e-3, 0.211, edge]
    worst_series = worst_libm = 0.0
    for x in xs:
        exact = _gd_exact(float(x))
        ulp = math.ulp(float(exact))
        worst_series = max(worst_series, float(abs(Fraction(gd_series(float(x))) - exact)) / ulp)
        libm = math.atan(math.sinh(float(x)))
        worst_libm = max(worst_libm, float(abs(Fraction(libm) - exact)) / ulp)
        assert gudermannian(float(x)) == gd_series(float(x))
    assert worst_series <= 1.0  # 0.59 ULP measured; the C library's atan(sinh(x)): 2.1
    assert worst_libm <= 3.0
    assert gd_series(0.0) == 0.0 and gd_series(-0.3) == -gd_series(0.3)
    # beyond the series' range, the C library (the series would be wrong there)
    assert gudermannian(1.2) == math.atan(math.sinh(1.2))
    assert gudermannian(-GD_SERIES_MAX_X * 1.01) == math.atan(math.sinh(-GD_SERIES_MAX_X * 1.01))


def test_cos_series_is_within_an_ulp_of_the_exact_value() -> None:
    """The tick's cos(alpha) (plant and batched kernel) against 40 terms in exact rationals."""
    rng = np.random.default_rng(8)
    edge = np.nextafter(GD_SERIES_MAX_X, 0.0)
    worst = 0.0
    for alpha in [*rng.uniform(-GD_SERIES_MAX_X, GD_SERIES_MAX_X, 300), 1e-9, 0.211, edge]:
        a = Fraction(float(alpha))
        exact = sum(
            (Fraction((-1) ** k, math.factorial(2 * k)) * a ** (2 * k) for k in range(40)),
            Fraction(0),
        )
        error = float(abs(Fraction(cosine(float(alpha))) - exact))
        worst = max(worst, error / math.ulp(float(exact)))
    assert worst <= 1.0  # 0.78 ULP measured (the C library's: 0.5)
    assert cosine(0.0) == 1.0 and cosine(-0.3) == cosine(0.3)
    assert cosine(1.0) == math.cos(1.0)  # beyond the range, the C library


def test_cos_and_constant_gear_models() -> None:
    th = N0 * math.radians(10.0)  # the motor angle of 10 deg in the constant-ratio model
    assert math.degrees(gear_angle_rad(th, N0, "constant")) == pytest.approx(10.0)
    # N(alpha) = N0 / cos(alpha): integrating gives sin(alpha) = tanh(theta / N0), so the fin
    # reaches slightly less than 10 deg (about 0.05 deg less) for the same motor angle.
    cos_deg = math.degrees(gear_angle_rad(th, N0, "cos"))
    assert cos_deg == pytest.approx(math.degrees(math.asin(math.tanh(th / N0))))
    assert 9.94 < cos_deg < 9.96
    # The mapping integrates eq. (14): d(alpha)/d(theta) = 1 / N(alpha).
    a = math.radians(10.0)
    t0 = motor_angle_for_gear_rad(a, N0, "cos")
    slope = (gear_angle_rad(t0 + 1e-3, N0, "cos") - gear_angle_rad(t0 - 1e-3, N0, "cos")) / 2e-3
    assert slope == pytest.approx(1.0 / gear_ratio(a, N0, "cos"), rel=1e-8)
    assert gear_ratio(a, N0, "cos") == pytest.approx(N0 / math.cos(a))
    assert gear_ratio(a, N0, "constant") == N0
    # Fin-side torques reach the motor through N(alpha): 19 N m * cos(10 deg) / N0 for the
    # bar; the motor-side share of the friction sits before the lever and uses N0.
    for model, factor in (("cos", math.cos(a + math.radians(0.1))), ("constant", 1.0)):
        p = load_params(overrides={"mechanics.gear_model": model})
        plant = Plant(p)
        th_gear = motor_angle_for_gear_rad(a + math.radians(0.1), N0, model)
        plant.set_state(motor_angle_rad=th_gear, fin_deg=10.0)
        km = p.motor.torque_constant_nm_per_a
        share = p.mechanics.fin_friction_share
        c_total = p.mechanics.friction_tf_nm * ((1.0 - share) + share * factor) / N0
        hold = 19.0 * factor / N0
        i_break = (hold + c_total) / km
        plant.advance_tick(0.999 * i_break, 0.999 * i_break, T)
        assert plant.motor_speed_rad_s == 0.0
        plant.advance_tick(1.001 * i_break, 1.001 * i_break, T)
        assert plant.motor_speed_rad_s > 0.0


def test_substep_convergence() -> None:
    # The 10 kHz default agrees with a 100 kHz integration on a closed-loop square wave.
    from sim_obc.simulate import simulate_waveform

    fine = load_params(overrides={"firmware.substeps": 50})
    a = simulate_waveform(P, "square", 10.0, 2.0, 1.0)
    b = simulate_waveform(fine, "square", 10.0, 2.0, 1.0)
    assert np.max(np.abs(a["fin_deg"] - b["fin_deg"])) < 0.02  # measured: ~0.003 deg


def test_set_state_validates() -> None:
    plant = Plant(P)
    with pytest.raises(ValueError, match="end stops"):
        plant.set_state(motor_angle_rad=theta_for_gear_deg(13.0))
    with pytest.raises(ValueError, match="backlash"):
        plant.set_state(motor_angle_rad=0.0, fin_deg=0.2)
    with pytest.raises(ValueError, match="limit"):
        plant.set_state(motor_angle_rad=0.0, motor_speed_rad_s=2000.0)


@settings(max_examples=40, deadline=None)
@given(
    backlash_deg=st.sampled_from([0.0, 0.2, 1.0]),
    share=st.sampled_from([0.0, 0.5, 1.0]),
    gear_model=st.sampled_from(["cos", "constant"]),
    commands=st.lists(
        st.tuples(st.floats(-6.5, 6.5), st.floats(-6.5, 6.5), st.floats(0.0, 1.0)),
        min_size=1,
        max_size=30,
    ),
)
def test_invariants_under_arbitrary_drive(
    backlash_deg: float, share: float, gear_model: str, commands: list[tuple[float, float, float]]
) -> None:
    p = load_params(
        overrides={
            "mechanics.backlash_deg": backlash_deg,
            "mechanics.fin_friction_share": share,
            "mechanics.gear_model": gear_model,
        }
    )
    plant = Plant(p)
    hb = math.radians(backlash_deg) / 2
    stop = math.radians(p.mechanics.end_stop_deg)
    for i1, i2, duty in commands:
        for _ in range(40):  # each command held 20 ms
            plant.advance_tick(i1, i2, duty * T)
            assert abs(plant.motor_speed_rad_s) <= p.motor.omega_max_rad_s
            assert abs(plant.motor_angle_rad) <= plant.motor_angle_limit_rad
            assert abs(plant.fin_rad - plant.gear_rad) <= hb + 1e-12
            assert abs(plant.fin_rad) <= stop + 1e-12
            expected_gear = gear_angle_rad(plant.motor_angle_rad, N0, gear_model)
            assert plant.gear_rad == pytest.approx(expected_gear, rel=1e-12, abs=1e-15)
