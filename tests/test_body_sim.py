"""The simulated differential drive, on an explicit clock (no sleeps)."""

from __future__ import annotations

import math

import pytest

from marabunta import schema
from marabunta.body import open_body
from marabunta.body.sim import SimBody, SimOptions
from marabunta.errors import BodyError
from marabunta.runtime.clock import ManualClock


def body(clock: ManualClock, **opts) -> SimBody:
    options = schema.build(SimOptions, {"x": 0.0, "y": 0.0, "heading": 0.0, **opts})
    return SimBody(1, options, clock.monotonic)


def test_first_order_heading_response() -> None:
    clock = ManualClock()
    b = body(clock, wheel_noise=0.0, time_constant=0.2, max_wheel_speed=10.0)
    b.command(0.5, 0.0)
    clock.advance(0.2)  # one time constant
    got = b.pose().heading
    # discrete sub-steps of 10 ms: (1 - dt/τ)^(τ/dt) vs exp(-1)
    expected = 0.5 * (1 - (1 - 0.01 / 0.2) ** 20)
    assert math.isclose(got, expected, rel_tol=1e-6)
    assert abs(got - 0.5 * (1 - math.exp(-1))) < 0.01
    clock.advance(2.0)
    assert abs(b.pose().heading - 0.5) < 1e-4


def test_turn_rate_is_limited_by_wheel_speed() -> None:
    clock = ManualClock()
    b = body(clock, wheel_noise=0.0, time_constant=0.05, max_wheel_speed=0.1, wheel_base=0.1)
    b.command(math.pi / 2, 0.05)
    clock.advance(0.5)
    # |r| <= 2 v_max / L = 2 rad/s, so at most 1 rad in 0.5 s
    assert 0.99 <= b.pose().heading <= 1.0 + 1e-9
    assert b.stats["saturated"] > 0


def test_drives_forward_along_heading() -> None:
    clock = ManualClock()
    b = body(clock, wheel_noise=0.0, heading=90.0)
    b.command(math.pi / 2, 0.1)
    clock.advance(10.0)
    p = b.pose()
    assert math.isclose(p.y, 1.0, rel_tol=1e-6) and abs(p.x) < 1e-9


def test_seeded_noise_is_reproducible() -> None:
    poses = []
    for _ in range(2):
        clock = ManualClock()
        b = body(clock, wheel_noise=0.01, seed=7)
        b.command(0.0, 0.05)
        clock.advance(5.0)
        poses.append(b.pose())
    assert poses[0] == poses[1]
    clock = ManualClock()
    other = body(clock, wheel_noise=0.01, seed=8)
    other.command(0.0, 0.05)
    clock.advance(5.0)
    assert other.pose() != poses[0]


def test_random_initial_pose_is_seeded_by_robot_id() -> None:
    clock = ManualClock()
    a = open_body("sim", 4, {}, clock=clock.monotonic).pose()
    b = open_body("sim", 4, {}, clock=clock.monotonic).pose()
    c = open_body("sim", 5, {}, clock=clock.monotonic).pose()
    assert a == b and a != c
    assert 0 <= a.x <= 4.5 and 0 <= a.y <= 4.5


def test_stop_and_close() -> None:
    clock = ManualClock()
    b = body(clock, wheel_noise=0.0)
    b.command(0.0, 0.1)
    clock.advance(1.0)
    b.stop()
    x = b.pose().x
    clock.advance(1.0)
    assert b.pose().x == x
    b.close()
    b.close()
    with pytest.raises(BodyError):
        b.pose()


def test_options_are_validated() -> None:
    with pytest.raises(schema.Invalid, match="time_constant"):
        schema.build(SimOptions, {"time_constant": 0})
    with pytest.raises(schema.Invalid, match="unknown key"):
        schema.build(SimOptions, {"mass": 3})


def test_motors_off_before_the_first_command_and_after_stop() -> None:
    """With wheel noise on, a robot that was never commanded (or was stopped) stays exactly
    where it is, however long it waits: its motors are off.  Commanded, it moves."""
    clock = ManualClock()
    body = SimBody(1, SimOptions(x=1.0, y=2.0, heading=30.0, wheel_noise=0.01), clock.monotonic)
    clock.advance(60.0)
    p = body.pose()
    assert (p.x, p.y, p.heading) == (1.0, 2.0, math.radians(30.0))
    assert body.stats["substeps"] == 0
    body.command(math.radians(30.0), 0.1)
    clock.advance(1.0)
    moved = body.pose()
    assert math.hypot(moved.x - 1.0, moved.y - 2.0) == pytest.approx(0.1, rel=0.05)
    assert body.stats["substeps"] == 100
    body.stop()
    clock.advance(60.0)
    assert body.pose() == moved
