"""PID and modified PID: the sqrt law, discretisation, saturation, anti-windup."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_obc.controllers import PositionController, modified_error
from sim_obc.loop import ActuatorLoop
from sim_obc.params import load_params

T = 5e-4


def make(
    kind: str = "pid", kp: float = 0.0, ki: float = 0.0, kd: float = 0.0, **kw
) -> PositionController:
    return PositionController(
        kind=kind,
        kp_v_per_deg=kp,
        ki_v_per_deg_s=ki,
        kd_v_s_per_deg=kd,
        output_limit_v=2.5,
        period_s=T,
        **kw,
    )


def test_sqrt_law_and_sign() -> None:
    assert modified_error(4.0) == 2.0
    assert modified_error(-4.0) == -2.0
    assert modified_error(0.0) == 0.0
    assert modified_error(0.25) == 0.5
    assert modified_error(-0.01) == pytest.approx(-0.1)


def test_proportional_term_and_saturation() -> None:
    c = make(kp=1.5)
    assert c.update(1.0) == pytest.approx(1.5) and not c.saturated
    assert c.update(2.0) == 2.5 and c.saturated
    assert c.update(-10.0) == -2.5 and c.saturated
    m = make("mpid", kp=1.5)
    assert m.update(1.0) == pytest.approx(1.5)
    assert m.update(0.25) == pytest.approx(0.75)  # 1.5 * sqrt(0.25)
    assert m.update(-4.0) == -2.5 and m.saturated  # 1.5 * -2 = -3 -> clipped


def test_integral_is_backward_euler_on_the_modified_error() -> None:
    c = make(ki=0.1)
    for _ in range(10):
        u = c.update(2.0)
    assert u == pytest.approx(10 * 0.1 * T * 2.0)
    m = make("mpid", ki=0.1)
    for _ in range(10):
        u = m.update(4.0)
    assert u == pytest.approx(10 * 0.1 * T * 2.0)  # integrates sqrt(4) = 2, not 4


def test_derivative_is_a_backward_difference_without_kick_on_arming() -> None:
    c = make(kd=0.001)
    assert c.update(1.0) == 0.0  # first update after reset: no derivative kick
    assert c.update(1.5) == pytest.approx(0.001 * 0.5 / T)
    m = make("mpid", kd=0.001)
    m.update(1.0)
    assert m.update(4.0) == pytest.approx(0.001 * (2.0 - 1.0) / T)  # d(e_c)/dt
    c.reset()
    assert c.update(-3.0) == 0.0


def test_derivative_filter() -> None:
    fc = 100.0
    c = make(kd=0.001, derivative_filter_hz=fc)
    c.update(0.0)
    beta = T / (T + 1.0 / (2 * math.pi * fc))
    assert c.update(1.0) == pytest.approx(beta * 0.001 / T)
    assert c.update(1.0) == pytest.approx((1 - beta) * beta * 0.001 / T)


def test_anti_windup_keeps_the_integrator_bounded_and_recovers_at_once() -> None:
    held = make(kp=1.5, ki=1.0)
    free = make(kp=1.5, ki=1.0, anti_windup="none")
    for _ in range(20_000):  # 10 s of a 5 deg error: saturated all the time
        held.update(5.0)
        free.update(5.0)
    assert abs(held.integral_v) <= 2.5
    assert held.integral_v == 0.0  # never integrated: saturated in the error's direction
    assert free.integral_v == pytest.approx(50.0)
    # The error reverses: the held controller answers at once, the wound-up one stays stuck.
    assert held.update(-0.5) == pytest.approx(-0.75 - 1.0 * T * 0.5)
    assert free.update(-0.5) == 2.5


def test_closed_loop_anti_windup_under_a_stall() -> None:
    # A torsion bar 5x stiffer than the paper's stalls the fin short of 10 deg: the output stays
    # saturated for 3 s. Then a reachable reference (4 deg) must be reached promptly.
    def run(anti_windup: str) -> tuple[float, float, float, float]:
        p = load_params(
            overrides={"mechanics.ta_max_nm": 100.0, "controller.anti_windup": anti_windup}
        )
        loop = ActuatorLoop(p)
        loop.configure(
            controller="pid", kp=1.5, ki=2.0, kd=0.1, output_limit_v=2.5, feedback="encoder"
        )
        i_max, sat = 0.0, []
        for _ in range(6000):
            s = loop.tick(10.0, True)
            sat.append(s.saturated)
            i_max = max(i_max, abs(loop.controller.integral_v))
        assert np.mean(sat[2000:]) == 1.0  # sustained saturation
        fins = np.array([loop.tick(4.0, True).fin_deg for _ in range(4000)])
        t_in = float(np.argmax(np.abs(fins - 4.0) < 1.0)) * T
        return i_max, t_in, float(fins.min()), float(fins[-1])

    i_max, t_in, fin_min, fin_end = run("conditional")
    assert i_max <= 2.5
    assert t_in < 0.15, t_in
    assert fin_min > 4.0 - 0.5  # no large overshoot
    assert abs(fin_end - 4.0) < 0.5
    i_max_free, t_in_free, _, _ = run("none")
    assert i_max_free > 10.0 and t_in_free > 1.0  # what the anti-windup prevents


def test_invalid_settings_raise() -> None:
    with pytest.raises(ValueError, match="kind"):
        make("pd")
    with pytest.raises(ValueError, match="kp"):
        make(kp=-1.0)
    with pytest.raises(ValueError, match="V s/deg"):
        make(kd=math.nan)
    with pytest.raises(ValueError, match="anti_windup"):
        make(anti_windup="clamp")
