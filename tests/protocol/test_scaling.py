"""The published encoder -> fin conversion (SPEC section 5) against the gear kinematics."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.integrate

from protocol import GearModel
from protocol.scaling import encoder_fin_deg, encoder_fin_deg_array, fin_deg_to_encoder_count

CPR = 4 * 256  # Maxon MR 256 pulses/rev, quadrature
N0 = 395.0


def test_constant_gear():
    count = math.radians(10.0) * N0 / (2 * math.pi) * CPR
    assert encoder_fin_deg(count, CPR, N0, GearModel.CONSTANT) == pytest.approx(10.0, rel=1e-12)
    arr = encoder_fin_deg_array(np.array([-count, 0.0, count]), CPR, N0, GearModel.CONSTANT)
    assert arr == pytest.approx([-10.0, 0.0, 10.0])


def test_cos_gear_matches_integrated_kinematics():
    """Integrate d alpha/dt = omega_m cos(alpha) / N0 (eq. 14) and compare."""
    omega_m = 2 * math.pi * 9500 / 60  # the motor's speed limit, rad/s
    duration = 0.15
    sol = scipy.integrate.solve_ivp(
        lambda _t, a: omega_m * np.cos(a) / N0, (0.0, duration), [0.0], rtol=1e-11, atol=1e-13
    )
    alpha_deg = math.degrees(sol.y[0, -1])
    count = omega_m * duration / (2 * math.pi) * CPR
    assert encoder_fin_deg(count, CPR, N0, GearModel.COS) == pytest.approx(alpha_deg, abs=1e-6)
    assert encoder_fin_deg_array(np.array([count]), CPR, N0, GearModel.COS)[0] == pytest.approx(
        alpha_deg, abs=1e-6
    )
    # the ratio grows with the angle: less fin travel per count than the constant model
    assert encoder_fin_deg(count, CPR, N0, GearModel.CONSTANT) > alpha_deg


def test_cos_gear_at_the_fin_limit_and_inverse():
    count = fin_deg_to_encoder_count(10.0, CPR, N0, GearModel.COS)
    assert count == pytest.approx(
        N0 * math.atanh(math.sin(math.radians(10.0))) * CPR / (2 * math.pi)
    )
    assert encoder_fin_deg(count, CPR, N0, GearModel.COS) == pytest.approx(10.0, abs=1e-9)
    # asin(theta_m / N0), the inverse relation, would read 0.1 deg high: half the backlash
    assert math.degrees(math.asin(2 * math.pi * count / CPR / N0)) == pytest.approx(10.1, abs=0.01)
