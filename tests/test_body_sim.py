"""The simulated differential drive, on an explicit clock (no sleeps)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from marabunta import schema
from marabunta.body import open_body
from marabunta.body.sim import NOISE_BLOCK, SimBody, SimOptions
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


def test_wheel_noise_is_the_generators_consecutive_draws() -> None:
    """Each sub-step's (n_R, n_L) is the next pair of one seeded stream, wherever the
    body splits it into blocks (the first block is shorter, and differs by robot id)."""
    for robot_id in (1, 2, 77):
        options = schema.build(SimOptions, {"x": 0.0, "y": 0.0, "heading": 0.0, "seed": 11})
        b = SimBody(robot_id, options, ManualClock().monotonic)
        got = [b._noise_pair() for _ in range(1500)]  # three refills or more
        ref = np.random.default_rng(11).normal(0.0, options.wheel_noise, size=(1500, 2))
        assert np.array_equal(np.array(got), ref)


class _CountingRng:
    """A generator that counts the wheel-noise blocks drawn from it."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.blocks = 0

    def normal(self, *args, **kwargs):
        self.blocks += 1
        return self.rng.normal(*args, **kwargs)


def test_robots_started_together_do_not_draw_noise_in_the_same_tick() -> None:
    """Hundreds of sim bodies share one mock-swarm worker and start at one instant.
    Drawn in lockstep, every one refilled its noise block in the same tick every 5.12 s
    (the workers of a 500-robot swarm fell 20-80 ms behind then).  Spread by robot id,
    a tick sees about robots × ticks-per-block⁻¹ refills: 400 robots over 51.2 ticks."""
    clock = ManualClock()
    robots = 400
    bodies = []
    for i in range(robots):
        options = schema.build(SimOptions, {"x": 0.0, "y": 0.0, "heading": 0.0})
        b = SimBody(i, options, clock.monotonic)
        b.rng = _CountingRng(b.rng)  # type: ignore[assignment]
        b.command(0.3, 0.05)
        bodies.append(b)
    per_tick = []
    for _ in range(110):  # 11 s: two whole blocks of every robot
        clock.advance(0.1)
        before = sum(b.rng.blocks for b in bodies)
        for b in bodies:
            b.pose()
        per_tick.append(sum(b.rng.blocks for b in bodies) - before)
    even = robots / (NOISE_BLOCK * 0.01 / 0.1)  # 7.8 a tick
    assert sum(per_tick) >= 2 * robots  # every robot refilled at least twice
    assert max(per_tick) <= 2 * even, per_tick  # lockstep: all 400 in one tick
