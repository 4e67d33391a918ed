"""Heading consensus, leader rotation and ring neighbour sets."""

from __future__ import annotations

import math

import pytest

from marabunta.behaviour import HeadingConsensus, LeaderRotation, neighbour_set, ring_neighbours
from marabunta.geometry import Pose, angular_mean, wrap

D = math.radians


def test_angular_mean_across_the_seam() -> None:
    mean = angular_mean([D(179), D(-179)])
    assert mean is not None
    assert math.isclose(abs(math.degrees(mean)), 180.0, abs_tol=1e-9)  # not 0
    assert math.isclose(math.degrees(angular_mean([D(350), D(20)])), 5.0, abs_tol=1e-9)


def test_angular_mean_undefined_cases() -> None:
    assert angular_mean([]) is None
    assert angular_mean([0.0, math.pi]) is None


def test_wrap_range() -> None:
    for a in (-10.0, -math.pi, 0.0, math.pi, 7.0, 1e6):
        w = wrap(a)
        assert -math.pi <= w < math.pi
        assert math.isclose(math.cos(w), math.cos(a), abs_tol=1e-9)


@pytest.mark.parametrize("k", [2, 4, 6, 8, 10])
def test_ring_neighbour_sets_for_11_robots(k: int) -> None:
    ids = list(range(11))
    for i in ids:
        expected = {(i + d) % 11 for d in range(-k // 2, k // 2 + 1) if d}
        assert ring_neighbours(ids, i, k) == expected
        assert len(expected) == k
    if k == 10:
        assert ring_neighbours(ids, 0, 10) == set(range(1, 11))  # all-to-all


def test_ring_is_symmetric_and_uses_id_order() -> None:
    ids = [7, 2, 30, 11, 5]  # sorted: 2 5 7 11 30
    assert ring_neighbours(ids, 2, 2) == {30, 5}
    for a in ids:
        for b in ring_neighbours(ids, a, 2):
            assert a in ring_neighbours(ids, b, 2)


@pytest.mark.parametrize("k", [0, 1, 3, 11, 12])
def test_ring_rejects_bad_k(k: int) -> None:
    with pytest.raises(ValueError, match="even integer from 2 to 10"):
        ring_neighbours(list(range(11)), 0, k)


def test_other_network_kinds() -> None:
    ids = list(range(5))
    assert neighbour_set("all", ids, 2) == {0, 1, 3, 4}
    assert neighbour_set("explicit", ids, 2, explicit=[4, 2, 0]) == {0, 4}


def test_consensus_targets_mean_of_fresh_configured_neighbours() -> None:
    b = HeadingConsensus({1, 2}, cruise_speed=0.05)
    own = Pose(0, 0, 0.3)
    fresh = {1: Pose(0, 0, D(179)), 2: Pose(0, 0, D(-179)), 5: Pose(0, 0, 0.0)}
    cmd = b.step(1.0, own, fresh)
    assert math.isclose(abs(cmd.heading), math.pi, abs_tol=1e-9)  # robot 5 is not a neighbour
    assert cmd.speed == 0.05
    assert b.used(fresh) == [1, 2]


def test_consensus_keeps_heading_without_fresh_neighbours() -> None:
    b = HeadingConsensus({1, 2}, cruise_speed=0.05)
    own = Pose(0, 0, 1.234)
    assert b.step(0.0, own, {}).heading == 1.234
    assert b.step(0.0, own, {7: Pose(0, 0, 0.0)}).heading == 1.234


def test_leader_rotates_at_its_frequency() -> None:
    lead = LeaderRotation(frequency=0.05, initial_heading=0.5, cruise_speed=0.1)
    assert lead.neighbours == frozenset()
    for t in (0.0, 3.0, 17.5, 400.0):
        expected = wrap(0.5 + 2 * math.pi * 0.05 * t)
        got = lead.step(t, Pose(0, 0, 0), {1: Pose(0, 0, 2.0)}).heading
        assert math.isclose(got, expected, abs_tol=1e-9)
