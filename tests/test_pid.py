"""The heading PID against hand-computed values of the textbook discrete PID.

Every expected number below was worked out by hand from the equations in the
module docstring of marabunta.control.pid (Åström & Murray §10.5), not by running
the code.
"""

from __future__ import annotations

import math

import pytest

from marabunta.control.pid import Gains, HeadingPID


def test_standard_form_conversion() -> None:
    # Ki = Kp/Ti, Kd = Kp·Td: the original eBot gains Kp=3, Ti=11, Td=0.01
    g = Gains.standard(3.0, 11.0, 0.01)
    assert g.kp == 3.0
    assert g.ki == pytest.approx(3.0 / 11.0)
    assert g.kd == pytest.approx(0.03)
    assert g.ti == pytest.approx(11.0)
    assert g.td == pytest.approx(0.01)
    p_only = Gains.standard(2.0)
    assert p_only.ki == 0.0 and p_only.kd == 0.0 and math.isinf(p_only.ti)


def test_hand_computed_sequence() -> None:
    # Kp=2, Ki=0.5, Kd=0.1, h=0.1, r=1, y = 0, 0.2, 0.5
    # k=1: e=1,   P=2,   D=0 (no past y),        I=0     -> u=2;    I <- 0.05
    # k=2: e=0.8, P=1.6, D=-0.1*0.2/0.1=-0.2,    I=0.05  -> u=1.45; I <- 0.09
    # k=3: e=0.5, P=1.0, D=-0.1*0.3/0.1=-0.3,    I=0.09  -> u=0.79; I <- 0.115
    pid = HeadingPID(Gains(2.0, 0.5, 0.1))
    out = [pid.update(1.0, y, dt=0.1) for y in (0.0, 0.2, 0.5)]
    assert out == pytest.approx([2.0, 1.45, 0.79])
    assert pid.integral == pytest.approx(0.115)
    assert (pid.p, pid.d) == pytest.approx((1.0, -0.3))


def test_setpoint_jump_does_not_kick_the_derivative() -> None:
    # y constant: D stays 0 whatever r does; a 0.3 rad jump (below the 90° threshold)
    # keeps the integrator: u = Kp·e + I exactly.
    pid = HeadingPID(Gains(1.0, 1.0, 5.0))
    pid.update(0.0, 0.0, dt=0.1)
    pid.update(0.1, 0.0, dt=0.1)  # I <- 0 + 0.1*0.1 = 0.01 after this step
    u = pid.update(0.4, 0.0, dt=0.1)
    assert pid.d == 0.0
    assert u == pytest.approx(0.4 + 0.01)


def test_wrap_of_error_and_measurement() -> None:
    pid = HeadingPID(Gains(1.0, 0.0, 0.5))
    # r = π−0.05, y = −π+0.05: the short way round is −0.1 rad, not 2π−0.1
    assert pid.update(math.pi - 0.05, -math.pi + 0.05, dt=0.1) == pytest.approx(-0.1)
    # y crosses ±π: π−0.01 -> −π+0.01 is an increment of +0.02 rad, so D = −0.5*0.02/0.1
    pid = HeadingPID(Gains(0.0, 0.0, 0.5))
    pid.update(math.pi - 0.01, math.pi - 0.01, dt=0.1)
    u = pid.update(math.pi - 0.01, -math.pi + 0.01, dt=0.1)
    assert u == pytest.approx(-0.1)


def test_conditional_integration_stops_windup() -> None:
    # limits ±1, Kp=Ki=1, e=3 rad for 50 steps: saturated with e>0 -> I never integrates,
    # so when e flips to −0.5 the output follows at once: u = −0.5 + I = −0.5 (the
    # set-point reset is off, so only the anti-windup keeps I at 0).
    pid = HeadingPID(Gains(1.0, 1.0), output_limits=(-1.0, 1.0), reset_threshold=None)
    for _ in range(50):
        assert pid.update(3.0, 0.0, dt=0.1) == 1.0
    assert pid.integral == 0.0
    assert pid.stats["saturated"] == 50
    assert pid.update(-0.5, 0.0, dt=0.1) == pytest.approx(-0.5)
    # saturated low with e > 0 (moving back in) does integrate
    pid = HeadingPID(Gains(10.0, 1.0, 0.0), output_limits=(-1.0, 1.0), reset_threshold=None)
    pid.integral = -3.0
    pid.update(0.05, 0.0, dt=0.1)  # v = 0.5 − 3 = −2.5 < −1, e > 0: I <- −3 + 0.005
    assert pid.integral == pytest.approx(-2.995)


def test_back_calculation_textbook_values() -> None:
    # Kp=Ki=1, limits ±1, Tt=0.5, h=0.1, e=0.8 constant:
    # k=1 v=0.80 u=0.80 I<-0.08;  k=2 v=0.88 I<-0.16;  k=3 v=0.96 I<-0.24
    # k=4 v=1.04 u=1 I<-0.24+0.08+0.2*(1−1.04)=0.312;  k=5 v=1.112 I<-0.3696
    # steady state: Ki·e + (u−v)/Tt = 0 -> v = 1 + Tt·Ki·e = 1.4 -> I = 0.6
    pid = HeadingPID(
        Gains(1.0, 1.0),
        output_limits=(-1.0, 1.0),
        anti_windup="back_calculation",
        tracking_time=0.5,
    )
    out, integ = [], []
    for _ in range(5):
        out.append(pid.update(0.8, 0.0, dt=0.1))
        integ.append(pid.integral)
    assert out == pytest.approx([0.8, 0.88, 0.96, 1.0, 1.0])
    assert integ == pytest.approx([0.08, 0.16, 0.24, 0.312, 0.3696])
    for _ in range(300):
        pid.update(0.8, 0.0, dt=0.1)
    assert pid.integral == pytest.approx(0.6, abs=1e-9)


def test_default_tracking_time_is_sqrt_ti_td() -> None:
    pid = HeadingPID(Gains.standard(2.0, 8.0, 0.5), anti_windup="back_calculation")
    assert pid.tracking_time == pytest.approx(2.0)  # √(8·0.5)
    assert HeadingPID(Gains.standard(2.0, 8.0)).tracking_time == pytest.approx(8.0)


def test_integrator_reset_on_large_setpoint_jump() -> None:
    pid = HeadingPID(Gains(1.0, 1.0), reset_threshold=math.radians(45))
    for _ in range(10):
        pid.update(0.2, 0.0, dt=0.1)
    assert pid.integral == pytest.approx(0.2)  # 10 · 1 · 0.1 · 0.2
    pid.update(0.2 + math.radians(40), 0.0, dt=0.1)  # below the threshold: kept
    assert pid.stats["integrator_resets"] == 0
    # a 50° jump across ±π (wrapped difference is what counts): cleared before integrating
    pid = HeadingPID(Gains(1.0, 1.0), reset_threshold=math.radians(45))
    pid.update(math.radians(170), math.radians(170), dt=0.1)
    pid.update(math.radians(170), math.radians(160), dt=0.1)
    assert pid.integral != 0.0
    u = pid.update(math.radians(-140), math.radians(160), dt=0.1)
    assert pid.stats["integrator_resets"] == 1
    assert u == pytest.approx(math.radians(60))  # P only: e = wrap(−140° − 160°) = 60°


def test_derivative_filter_first_order() -> None:
    # Tf=0.1, h=0.1, Kd=1, y ramps 0.1 per step (ẏ = 1):
    # D1 = 0, D2 = (0.1·0 − 0.1)/0.2 = −0.5, D3 = (0.1·(−0.5) − 0.1)/0.2 = −0.75 -> −1
    pid = HeadingPID(Gains(0.0, 0.0, 1.0), derivative_filter=0.1)
    ds = []
    for k in range(40):
        pid.update(0.0, 0.1 * k, dt=0.1)
        ds.append(pid.d)
    assert ds[:3] == pytest.approx([0.0, -0.5, -0.75])
    assert ds[-1] == pytest.approx(-1.0, abs=1e-9)


def test_injected_clock_matches_explicit_dt() -> None:
    t = [0.0]
    clocked = HeadingPID(Gains(2.0, 0.5, 0.1), clock=lambda: t[0])
    explicit = HeadingPID(Gains(2.0, 0.5, 0.1))
    ys = [0.0, 0.2, 0.5, 0.6]
    clocked.update(1.0, ys[0])  # first call: no elapsed time, no integration
    assert clocked.integral == 0.0
    explicit.update(1.0, ys[0], dt=0.1)
    explicit.integral = 0.0  # same state as the clocked one after its first call
    for y in ys[1:]:
        t[0] += 0.1
        assert clocked.update(1.0, y) == pytest.approx(explicit.update(1.0, y, dt=0.1))


def test_closed_loop_pi_removes_steady_error_on_a_disturbed_integrator() -> None:
    # plant ẏ = u + w with a constant disturbance w = −0.3: P alone settles at e = 0.3/Kp,
    # PI drives e to 0 (textbook: integral action rejects a constant load disturbance)
    def run(gains: Gains) -> float:
        pid, y = HeadingPID(gains), 0.0
        for _ in range(4000):
            y += (pid.update(0.5, y, dt=0.01) - 0.3) * 0.01
        return 0.5 - y

    assert run(Gains(2.0)) == pytest.approx(0.15, rel=1e-3)
    assert abs(run(Gains.standard(2.0, 2.0))) < 1e-4


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"output_limits": (1.0, -1.0)}, "output_limits"),
        ({"anti_windup": "none"}, "anti_windup"),
        ({"reset_threshold": 0.0}, "reset_threshold"),
        ({"derivative_filter": -1.0}, "derivative_filter"),
    ],
)
def test_bad_settings(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        HeadingPID(Gains(1.0), **kwargs)


def test_bad_gains_and_inputs() -> None:
    with pytest.raises(ValueError, match="kp must be"):
        Gains(-1.0)
    with pytest.raises(ValueError, match="Ti must be"):
        Gains.standard(1.0, 0.0)
    pid = HeadingPID(Gains(1.0))
    with pytest.raises(ValueError, match="non-finite"):
        pid.update(0.0, math.nan, dt=0.1)
    with pytest.raises(ValueError, match="dt must be"):
        pid.update(0.0, 0.0, dt=0.0)
