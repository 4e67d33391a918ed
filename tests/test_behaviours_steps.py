"""Each built-in behaviour's step, the motions and the sonar avoidance against hand-computed
cases: the expected numbers are the module docstrings' formulas worked out by hand here
(fractions and atan2 of literal vectors), never the code under test."""

from __future__ import annotations

import logging
import math

import pytest

from marabunta.behaviour.avoidance import (
    AvoidanceOptions,
    correct_heading,
    deflect,
    kept,
    nearest,
    obstacle_in_front,
    repulsion,
)
from marabunta.behaviour.base import Command
from marabunta.behaviour.context import BehaviourContext
from marabunta.behaviour.coverage import AreaCoverage, CoverageOptions
from marabunta.behaviour.goto import GoTo, GoToOptions
from marabunta.behaviour.marching import Marching, MarchingOptions, pace, update_course
from marabunta.behaviour.motions import align, follow_path, move_forward, rotate
from marabunta.behaviour.perimeter import PerimeterDefence, PerimeterOptions
from marabunta.geometry import Pose, RangeReading

PI = math.pi
AV = AvoidanceOptions()
CTX = BehaviourContext(
    robot_id=0,
    role="follower",
    swarm_ids=(0, 1, 2, 3),
    neighbours=frozenset({1, 2, 3}),
    cruise_speed=0.05,
    period=0.1,
)


def same_angle(a: float, b: float) -> bool:
    return abs(math.remainder(a - b, 2 * PI)) < 1e-9


def assert_command(cmd: Command, heading: float, speed: float) -> None:
    assert same_angle(cmd.heading, heading), (cmd.heading, heading)
    assert cmd.speed == pytest.approx(speed, abs=1e-12)


# -- avoidance -------------------------------------------------------------------------


def test_readings_are_kept_from_015_to_1_m() -> None:
    readings = [RangeReading(0.0, d) for d in (0.1, 0.15, 0.5, 1.0, 1.2)]
    assert [r.distance for r in kept(readings, AV)] == [0.15, 0.5, 1.0]
    assert kept(readings, AvoidanceOptions(enabled=False)) == []


def test_every_reading_out_of_range_means_no_correction() -> None:
    out = [RangeReading(0.0, 0.1), RangeReading(0.5, 1.5), RangeReading(-0.5, 0.149)]
    assert nearest(out, AV) is None  # never min([])
    assert nearest((), AV) is None
    assert correct_heading(1.0, 0.0, out, AV) == 1.0
    assert not obstacle_in_front(out, AV)
    assert repulsion(0.0, out, AV) == (0.0, 0.0)


def test_straight_at_an_obstacle_turns_left_along_it() -> None:
    # own heading 0, obstacle dead ahead at 0.4 m (< near 0.5): β = 0, rel = 0 -> β + 90°
    assert same_angle(correct_heading(0.0, 0.0, [RangeReading(0.0, 0.4)], AV), PI / 2)


def test_an_obstacle_on_the_left_bends_the_heading_right() -> None:
    # own heading 90°, obstacle at +45° (world β = 135°) 0.3 m; wanted 90°: rel = -45°,
    # cos > 0, sin < 0 -> β - 90° = 45°
    got = correct_heading(PI / 2, PI / 2, [RangeReading(PI / 4, 0.3)], AV)
    assert same_angle(got, PI / 4)


def test_the_nearest_obstacle_decides() -> None:
    # 0.45 m at -45° and 0.2 m at +45°, own heading 0, wanted 0: the +45° one (β = 45°),
    # rel = -45° -> 45° - 90° = -45°
    readings = [RangeReading(-PI / 4, 0.45), RangeReading(PI / 4, 0.2)]
    assert same_angle(correct_heading(0.0, 0.0, readings, AV), -PI / 4)


def test_no_correction_away_from_or_far_from_an_obstacle() -> None:
    ahead = [RangeReading(0.0, 0.3)]
    assert correct_heading(PI, 0.0, ahead, AV) == PI  # going away: cos(π) < 0
    assert correct_heading(0.0, 0.0, [RangeReading(0.0, 0.6)], AV) == 0.0  # beyond near


# -- deflect: marching's bend out of the nearest obstacle's cone --------------------------


def test_deflect_dead_ahead_at_the_clearance_is_the_tangent_on_the_left() -> None:
    # echo at bearing 0, 0.3 m (= clearance): α = asin(1) = 90°; rel = 0 -> left (+1)
    heading, side = deflect(0.0, 0.0, [RangeReading(0.0, 0.3)], AV)
    assert same_angle(heading, PI / 2) and side == 1


def test_deflect_turns_only_to_the_cone_edge() -> None:
    # echo at bearing 0.5 rad, 0.6 m, near 1: α = asin(0.3/0.6) = π/6; wanted 0: rel = -0.5,
    # inside the cone, on the right (sin < 0) -> β - α = 0.5 - π/6
    opts = AvoidanceOptions(near=1.0)
    heading, side = deflect(0.0, 0.0, [RangeReading(0.5, 0.6)], opts)
    assert same_angle(heading, 0.5 - PI / 6) and side == -1
    # the same echo at bearing 1.0: rel = -1 is outside the cone: wanted kept, side noted
    assert deflect(0.0, 0.0, [RangeReading(1.0, 0.6)], opts) == (0.0, -1)


def test_deflect_keeps_the_side_it_was_given() -> None:
    # echo slightly left (bearing +0.1) at 0.4 m: rel = -0.1 would pick the right, but the
    # robot passes on the left it chose: β + α = 0.1 + asin(0.75)
    heading, side = deflect(0.0, 0.0, [RangeReading(0.1, 0.4)], AV, side=1)
    assert same_angle(heading, 0.1 + math.asin(0.75)) and side == 1
    heading, side = deflect(0.0, 0.0, [RangeReading(0.1, 0.4)], AV)
    assert same_angle(heading, 0.1 - math.asin(0.75)) and side == -1


def test_deflect_degenerate_cases() -> None:
    out = [RangeReading(0.0, 0.1), RangeReading(0.5, 1.5)]  # every reading out of range
    assert deflect(1.0, 0.0, out, AV, side=1) == (1.0, 0)  # no echo: side forgotten
    assert deflect(1.0, 0.0, [RangeReading(0.0, 0.6)], AV) == (1.0, 0)  # beyond near
    assert deflect(1.0, 0.0, (), AV) == (1.0, 0)
    # a contact (distance 0, min_range 0): α = 90°, no ZeroDivisionError
    contact = AvoidanceOptions(min_range=0.0)
    heading, side = deflect(0.0, 0.0, [RangeReading(0.0, 0.0)], contact)
    assert same_angle(heading, PI / 2) and side == 1
    # clearance 0: α = 0, nothing is ever deflected
    assert deflect(0.0, 0.0, [RangeReading(0.0, 0.3)], AvoidanceOptions(clearance=0.0)) == (
        0.0,
        1,
    )


@pytest.mark.parametrize(
    ("bearing_deg", "distance", "blocked"),
    [
        (0, 0.2, True),
        (45, 0.2, True),  # the ±45° sonars are inside the 50° cone
        (-45, 0.25, True),  # at the threshold
        (90, 0.2, False),  # beside, not in front
        (0, 0.3, False),  # beyond in_front (0.25)
        (0, 0.1, False),  # not kept (under 0.15 m)
    ],
)
def test_in_front(bearing_deg: float, distance: float, blocked: bool) -> None:
    readings = [RangeReading(math.radians(bearing_deg), distance)]
    assert obstacle_in_front(readings, AV) is blocked


def test_repulsion_is_one_over_d_away_from_each_echo() -> None:
    # own heading 0, an echo at +90° 0.5 m: -(cos 90°, sin 90°)/0.5 = (0, -2); and one dead
    # ahead at 0.25 m: -(1, 0)/0.25 = (-4, 0)
    x, y = repulsion(0.0, [RangeReading(PI / 2, 0.5), RangeReading(0.0, 0.25)], AV)
    assert (x, y) == pytest.approx((-4.0, -2.0))


# -- motions ---------------------------------------------------------------------------


def test_rotate_and_align() -> None:
    assert rotate(3.0, 0.5) == pytest.approx(3.5 - 2 * PI)
    assert align(0.0, (0.0, 1.0)) == pytest.approx(PI / 2)
    assert align(3.0, (-1.0, 0.0)) == pytest.approx(PI - 3.0)
    assert align(-3.0, (-1.0, 0.0)) == pytest.approx(-(PI - 3.0))  # the short way round
    assert align(1.0, (0.0, 0.0)) == 0.0  # a zero vector has no direction


def test_move_forward_refuses_with_an_obstacle_in_front() -> None:
    assert_command(move_forward(1.0, 0.05, [RangeReading(0.0, 0.2)]), 1.0, 0.0)
    assert_command(move_forward(1.0, 0.05, [RangeReading(PI / 2, 0.2)]), 1.0, 0.05)
    assert_command(move_forward(1.0, 0.05), 1.0, 0.05)


def test_follow_path_passes_waypoints_in_order() -> None:
    path = [(0.05, 0.0), (1.0, 0.0), (2.0, 0.0)]
    assert follow_path(0.0, 0.0, path, 0, 0.1) == 1  # the first is within 0.1 m
    assert follow_path(2.0, 0.05, path, 1, 0.1) == 1  # (1, 0) still ahead: in order
    assert follow_path(1.0, 0.0, path, 1, 0.1) == 2
    assert follow_path(2.0, 0.0, path, 2, 0.1) == 3  # arrived: len(path)


# -- marching --------------------------------------------------------------------------


def marching(**kw: object) -> Marching:
    return Marching(CTX, MarchingOptions(**kw))  # type: ignore[arg-type]


def test_marching_one_close_neighbour() -> None:
    # own (0, 0) heading 0 (course 0 at the first step); neighbour 1 at (0, 0.1) heading
    # 90°.  d = 0.1 < R = 0.35: s = -(0, 0.1)·(1 - 0.1/0.35)/0.1 = (0, -5/7); c_m = (0, 0.1),
    # σ = 0 -> g = (0, 0.1)/0.35 = (0, 2/7).  v = u(0) + 2·s + 0.2·g = (1, -9.6/7):
    # φ = atan2(-9.6/7, 1) (-53.9°, inside ±60°); v·u(0)/w_heading = 1: speed 0.05
    cmd = marching().step(0.0, Pose(0, 0, 0), {1: Pose(0, 0.1, PI / 2)})
    assert_command(cmd, math.atan2(-9.6 / 7, 1.0), 0.05)


def test_marching_group_term_normalised_by_the_spread() -> None:
    # own heading 1.0 = course; neighbours (2, 2) and (2, 0), far (no spread): c_m = (2, 1),
    # σ = sqrt((1 + 1)/2) = 1 -> g = (2, 1).  v = (cos 1 + 0.4, sin 1 + 0.2); along the
    # course v·u(1) = 1 + 0.4 cos 1 + 0.2 sin 1 (< catch_up 1.5): a straggler speeds up
    cmd = marching().step(0.0, Pose(0, 0, 1.0), {1: Pose(2, 2, 0), 2: Pose(2, 0, 0)})
    vx, vy = math.cos(1.0) + 0.4, math.sin(1.0) + 0.2
    along = 1 + 0.4 * math.cos(1.0) + 0.2 * math.sin(1.0)
    assert_command(cmd, math.atan2(vy, vx), 0.05 * along)


def test_marching_no_neighbours_keeps_going() -> None:
    assert_command(marching().step(0.0, Pose(1, 2, 0.7), {}), 0.7, 0.05)
    # only unconfigured robots heard: the same
    assert_command(marching().step(0.0, Pose(1, 2, 0.7), {9: Pose(1, 2.1, 0)}), 0.7, 0.05)


def test_marching_neighbour_at_distance_zero() -> None:
    # coincident neighbour, own heading 0.5 = course: s = (cos .5, sin .5) (own heading),
    # g = 0 (c_m = own position) -> v = 3·(cos .5, sin .5): along the course, 3, but a
    # neighbour within the radius allows no catching up: speed 0.05; no ZeroDivisionError
    cmd = marching().step(0.0, Pose(1, 1, 0.5), {1: Pose(1, 1, 0.0)})
    assert_command(cmd, 0.5, 0.05)


def test_marching_all_neighbours_at_one_point() -> None:
    # two neighbours both at (1, 0) (σ = 0: the original divided by it), own heading 0:
    # d = 1 > R, g = ((1, 0) - 0)/max(0, 0.35) = (1/0.35, 0) -> v = (1 + 0.2/0.35, 0):
    # along +x, 1.571 capped at catch_up 1.5
    cmd = marching().step(0.0, Pose(0, 0, 0.0), {1: Pose(1, 0, 0), 2: Pose(1, 0, 0)})
    assert_command(cmd, 0.0, 0.05 * 1.5)
    cmd = marching(catch_up=1.0).step(0.0, Pose(0, 0, 0.0), {1: Pose(1, 0, 0)})
    assert_command(cmd, 0.0, 0.05)  # no catching up: never above speed


def test_marching_two_opposite_headings_keep_the_course() -> None:
    # neighbours (1, 0) heading 0 and (-1, 0) heading π: H = 0, the course stays at the own
    # heading 0.3 after 5 s; c_m = own position -> g = 0: v = u(0.3)
    b = marching()
    nbs = {1: Pose(1, 0, 0), 2: Pose(-1, 0, PI)}
    b.step(0.0, Pose(0, 0, 0.3), nbs)
    assert_command(b.step(5.0, Pose(0, 0, 0.3), nbs), 0.3, 0.05)
    # with no alignment weight v = 0 (< threshold): stand still, heading kept
    assert_command(marching(w_heading=0.0).step(0.0, Pose(0, 0, 0.3), nbs), 0.3, 0.0)


def test_marching_course_relaxes_towards_the_neighbours_headings() -> None:
    # w_group 0, a far neighbour heading 90° (|H| = 1): course 0 at t = 0; at t = 2 the
    # rate is 2/8 = 0.25: c1 = atan2(0.25, 1); at t = 4: c2 = atan2(sin c1 + 0.25, cos c1)
    b = marching(w_group=0.0, course_time=8.0)  # rates 2/8 = 0.25
    nbs = {1: Pose(0, 3, PI / 2)}
    assert_command(b.step(0.0, Pose(0, 0, 0), nbs), 0.0, 0.05)
    c1 = math.atan2(0.25, 1.0)
    assert_command(b.step(2.0, Pose(0, 0, 0), nbs), c1, 0.05)
    c2 = math.atan2(math.sin(c1) + 0.25, math.cos(c1))
    assert_command(b.step(4.0, Pose(0, 0, c1), nbs), c2, 0.05)
    assert update_course(0.0, [PI / 2, PI / 2], 0.25) == pytest.approx(math.atan2(0.25, 1.0))
    # headings 0 and 90°: H = (1/2, 1/2), |H|² = 1/2 -> a = 0.25/0.5 = 0.5: u(0) + H/2
    assert update_course(0.0, [0.0, PI / 2], 0.25) == pytest.approx(math.atan2(0.25, 1.25))
    # headings 0 and 180° + 0.2 barely agree: a = min(1, 0.25/|H|²) = 1
    h2 = PI + 0.2
    hx, hy = (1 + math.cos(h2)) / 2, math.sin(h2) / 2
    assert update_course(1.0, [0.0, h2], 0.25) == pytest.approx(
        math.atan2(math.sin(1.0) + hy, math.cos(1.0) + hx)
    )
    assert update_course(0.4, [], 1.0) == 0.4  # nobody heard: kept
    assert update_course(0.0, [PI], 1.0) == 0.0  # u(0) + u(π) = 0: kept


def test_marching_returns_to_its_course_after_an_obstacle() -> None:
    # alone, heading 0: an echo dead ahead at 0.4 m bends it to α = asin(0.3/0.4) on the
    # left at full speed (0.4 > in_front); the robot turned, and with the echo gone it
    # steers back to its course 0 (its own turn never moved the course)
    b = marching()
    alpha = math.asin(0.75)
    assert_command(b.step(0.0, Pose(0, 0, 0), {}, [RangeReading(0.0, 0.4)]), alpha, 0.05)
    assert_command(b.step(0.1, Pose(0, 0.01, alpha), {}, ()), 0.0, 0.05)


def test_marching_pushed_backwards_slows_down_instead_of_turning_round() -> None:
    opts = MarchingOptions()  # max_turn 60°, w_heading 1, catch_up 1.5
    # course 0, v = (-1, 0.1): φ = atan2(0.1, -1) (174°) -> heading +60°, v·u(0) < 0: 0
    heading, factor = pace((-1.0, 0.1), 0.0, opts)
    assert same_angle(heading, PI / 3) and factor == 0.0
    heading, factor = pace((0.5, 0.5), 0.0, opts)  # φ = 45°: inside; v·u(0) = 0.5
    assert same_angle(heading, PI / 4) and factor == pytest.approx(0.5)
    heading, factor = pace((0.3, 3.0), 0.0, opts)  # φ = 84°: clamped to 60°; 0.3
    assert same_angle(heading, PI / 3) and factor == pytest.approx(0.3)
    assert pace((0.0, 0.0), 0.7, opts) == (0.7, 0.0)  # no vector: course, standing
    # w_heading 0: the factor is max(0, cos φ), (3, 4)/5 along a course of 0 -> 0.6
    heading, factor = pace((3.0, 4.0), 0.0, MarchingOptions(w_heading=0.0))
    assert same_angle(heading, math.atan2(4.0, 3.0)) and factor == pytest.approx(0.6)


def test_marching_stops_in_front_of_an_obstacle() -> None:
    # alone, heading 0: an echo dead ahead at 0.2 m (< clearance 0.3): bent to +90° (the
    # tangent, on the left) and no forward motion (< in_front)
    cmd = marching().step(0.0, Pose(0, 0, 0), {}, [RangeReading(0.0, 0.2)])
    assert cmd.speed == 0.0
    assert same_angle(cmd.heading, PI / 2)


# -- area coverage ---------------------------------------------------------------------


def coverage(**kw: object) -> AreaCoverage:
    return AreaCoverage(CTX, CoverageOptions(**kw))  # type: ignore[arg-type]


def test_coverage_two_neighbours() -> None:
    # (0.5, 0): -(0.5, 0)/0.25 = (-2, 0); (0, 0.25): -(0, 0.25)/0.0625 = (0, -4)
    cmd = coverage().step(0.0, Pose(0, 0, 0), {1: Pose(0.5, 0, 0), 2: Pose(0, 0.25, 0)})
    assert_command(cmd, math.atan2(-4.0, -2.0), 0.05)


def test_coverage_neighbour_at_distance_zero_and_closer_than_the_floor() -> None:
    b = coverage()
    # coincident: (cos 1, sin 1)/0.05 along the own heading
    assert_command(b.step(0.0, Pose(0, 0, 1.0), {1: Pose(0, 0, 0)}), 1.0, 0.05)
    # 0.02 m (< min_distance 0.05): (-0.02, 0)/(0.05·0.02) = (-20, 0)
    assert b.vector(Pose(0, 0, 0), [Pose(0.02, 0, 0)], ()) == pytest.approx((-20.0, 0.0))


def test_coverage_obstacle_pushes_away() -> None:
    # own heading 90°, echo dead ahead at 0.5 m (world β = 90°): (0, -2) -> heading -90°;
    # the wanted direction leaves the obstacle, so no bend, and 0.5 m is not "in front"
    cmd = coverage().step(0.0, Pose(0, 0, PI / 2), {}, [RangeReading(0.0, 0.5)])
    assert_command(cmd, -PI / 2, 0.05)


def test_coverage_degenerate_cases_stand_still() -> None:
    b = coverage()
    assert_command(b.step(0.0, Pose(0, 0, 0.4), {}), 0.4, 0.0)  # nothing around
    out = [RangeReading(0.0, 1.5), RangeReading(1.0, 0.1)]
    assert_command(b.step(0.0, Pose(0, 0, 0.4), {}, out), 0.4, 0.0)  # readings out of range
    # a neighbour 2 m away: |v| = 1/2 < threshold 1 -> covered, stand still
    assert_command(b.step(0.0, Pose(0, 0, 0.4), {1: Pose(2, 0, 0)}), 0.4, 0.0)


# -- perimeter defence -----------------------------------------------------------------


def perimeter(**kw: object) -> PerimeterDefence:
    return PerimeterDefence(CTX, PerimeterOptions(**kw))  # type: ignore[arg-type]


def test_perimeter_free_spreading() -> None:
    cmd = perimeter().step(0.0, Pose(0, 0, 0), {1: Pose(0.5, 0, 0)})  # v = (-2, 0)
    assert_command(cmd, PI, 0.05)


def test_perimeter_circle_radial_and_along() -> None:
    b = perimeter(radius=2.0)
    # at (1, 0): ρ = 1, ρ̂ = (1, 0), radial 4·(2 - 1) = 4 -> v = (4, 0)
    assert_command(b.step(0.0, Pose(1, 0, 2.0), {}), 0.0, 0.05)
    # a neighbour at (1, 0.5): s = (0, -0.5)/0.25 = (0, -2); τ̂ = (0, 1), s·τ̂ = -2
    # -> v = (4, 0) + (-2)·(0, 1) = (4, -2)
    assert_command(b.step(0.0, Pose(1, 0, 2.0), {1: Pose(1, 0.5, 0)}), math.atan2(-2, 4), 0.05)
    # on the circle, alone: v = 0 -> stand still
    assert_command(b.step(0.0, Pose(2, 0, 2.0), {}), 2.0, 0.0)
    # at the centre itself: ρ̂ is the own heading, radial 4·2 = 8
    assert_command(b.step(0.0, Pose(0, 0, 0.7), {}), 0.7, 0.05)


def test_perimeter_stop_is_speed_zero_never_an_exception() -> None:
    b = perimeter()
    assert b.on_command("stop", {}) is True
    assert_command(b.step(1.0, Pose(0, 0, 0.2), {1: Pose(0.1, 0, 0)}), 0.2, 0.0)
    assert b.on_command("goto", {"x": 3.0, "y": 4.0}) is True  # the next command resumes
    assert b.step(2.0, Pose(0, 0, 0.2), {}).speed == 0.05


def test_perimeter_goto() -> None:
    b = perimeter()
    assert b.on_command("goto", {"x": 3.0, "y": 4.0})
    assert_command(b.step(0.0, Pose(0, 0, 0), {}), math.atan2(4, 3), 0.05)
    assert_command(b.step(1.0, Pose(3, 4.1, 1.0), {}), 1.0, 0.0)  # within 0.15 m: there


@pytest.mark.parametrize("name", ["light", "rendezvous"])
def test_perimeter_gathers_at_a_point(name: str) -> None:
    b = perimeter()
    assert b.on_command(name, {"x": 1.0, "y": 0.0})
    # 2 m away (> gather_radius 0.6): û = (-1, 0)
    assert_command(b.step(0.0, Pose(3, 0, 0), {}), PI, 0.05)
    # plus a neighbour 0.1 m above (< spacing 0.3): (0, -0.1)·(1 - 1/3)/0.1 = (0, -2/3)
    assert_command(b.step(0.0, Pose(3, 0, 0), {1: Pose(3, 0.1, 0)}), math.atan2(-2 / 3, -1), 0.05)
    # inside the gather radius, nobody too close: stand still
    assert_command(b.step(0.0, Pose(1.2, 0, 0.3), {1: Pose(0.5, 0, 0)}), 0.3, 0.0)


def test_perimeter_refuses_bad_commands() -> None:
    b = perimeter()
    assert b.on_command("goto", {"x": 1.0}) is False
    assert b.on_command("light", {"x": math.nan, "y": 0.0}) is False
    assert b.on_command("dance", {}) is False
    assert b.mode == "defend"


def test_perimeter_drives_its_path_first() -> None:
    b = perimeter(path=[[1.0, 0.0]])
    assert_command(b.step(0.0, Pose(0, 0, 2.0), {}), 0.0, 0.05)
    b.step(1.0, Pose(0.95, 0, 0), {})  # within 0.15 m of the last waypoint: defend
    assert b.mode == "defend"


# -- go_to -----------------------------------------------------------------------------


def go_to(**kw: object) -> GoTo:
    return GoTo(CTX, GoToOptions(**kw))  # type: ignore[arg-type]


def test_go_to_target_then_stop() -> None:
    b = go_to(x=3.0, y=4.0)
    assert_command(b.step(0.0, Pose(0, 0, 0), {}), math.atan2(4, 3), 0.05)
    assert_command(b.step(5.0, Pose(3, 4.05, 1.0), {}), 1.0, 0.0)  # within 0.1 m
    assert b.status == "arrived"
    assert_command(b.step(6.0, Pose(2, 2, 1.0), {}), 1.0, 0.0)  # stays stopped


def test_go_to_path() -> None:
    b = go_to(path=[[1.0, 0.0], [1.0, 1.0]])
    assert_command(b.step(0.0, Pose(0, 0, 0), {}), 0.0, 0.05)
    assert_command(b.step(1.0, Pose(1.0, 0.05, 0), {}), PI / 2, 0.05)  # next: (1, 1)
    assert b.index == 1


def test_go_to_max_time_stops_and_says_so(caplog: pytest.LogCaptureFixture) -> None:
    b = go_to(x=10.0, y=0.0, max_time=10.0)
    assert b.step(2.0, Pose(0, 0, 0), {}).speed == 0.05  # max_time counts from here
    assert b.step(12.0, Pose(1, 0, 0), {}).speed == 0.05  # 10 s: not yet over
    with caplog.at_level(logging.WARNING, logger="marabunta.behaviour.goto"):
        assert_command(b.step(12.1, Pose(1, 0, 0.5), {}), 0.5, 0.0)
    assert b.status == "timed_out"
    assert "max_time" in caplog.text and "9.00 m short" in caplog.text


def test_go_to_around_an_obstacle() -> None:
    # target straight ahead, echo dead ahead at 0.2 m: heading +90°, no forward motion
    cmd = go_to(x=3.0, y=0.0).step(0.0, Pose(0, 0, 0), {}, [RangeReading(0.0, 0.2)])
    assert_command(cmd, PI / 2, 0.0)


def test_go_to_commands() -> None:
    b = go_to(x=3.0, y=0.0)
    assert b.on_command("goto", {"x": 0.0, "y": -2.0})
    assert_command(b.step(0.0, Pose(0, 0, 0), {}), -PI / 2, 0.05)
    assert b.on_command("stop", {})
    assert b.step(0.1, Pose(0, 0, 0), {}).speed == 0.0
    assert b.on_command("light", {"x": 1.0, "y": 1.0}) is False  # not one of go_to's
