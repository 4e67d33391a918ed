"""Obstacle avoidance from range readings: a pure function of the sonars' echoes.

The eBot senses with five forward sonars (bearings ±90°, ±45° and 0° in its own
frame).  Readings are kept between ``min_range`` and ``max_range`` (0.15 and 1 m,
the sonars' reliable span); the rest is ignored, so a robot with every reading out
of range (or none) gets no correction.  Two thresholds:

- *near* (``near`` m): the nearest kept obstacle bends the wanted heading; if the
  wanted direction points towards it (within 90°), the heading becomes the tangent
  to it, bearing ± 90°, on the side of the wanted direction (left when it is straight
  at the obstacle);
- *in front* (``in_front`` m within ``front_cone``° of straight ahead): the robot must
  not move forward (:func:`~marabunta.behaviour.motions.move_forward`) and only turns.

:func:`deflect` is the gentler bend marching uses: only a wanted direction inside the
cone of half-angle asin(``clearance``/d) around the nearest obstacle is turned, and only
to the cone's edge, on a side kept while the obstacle stays near; a flock that passes a
post then turns back to its course instead of along the post's tangent.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from marabunta.geometry import RangeReading, wrap
from marabunta.schema import Invalid

EBOT_BEARINGS = tuple(math.radians(a) for a in (90.0, 45.0, 0.0, -45.0, -90.0))
"""The eBot's five forward sonars (rad, robot frame, counter-clockwise positive)."""


@dataclass(frozen=True)
class AvoidanceOptions:
    """Avoidance settings (m, degrees); ``enabled: false`` ignores every reading."""

    enabled: bool = True
    min_range: float = 0.15  # readings nearer than this are not trusted (m)
    max_range: float = 1.0  # nor farther (m)
    near: float = 0.5  # an obstacle this near bends the heading (m)
    in_front: float = 0.25  # one this near, inside front_cone, stops forward motion (m)
    front_cone: float = 50.0  # half-angle of "in front" (degrees): the 0° and ±45° sonars
    clearance: float = 0.3  # deflect: an echo this near is passed along its tangent (m)

    def check(self) -> None:
        if not 0 <= self.min_range < self.max_range <= 100:
            raise Invalid(
                "max_range",
                f"must be above min_range ({self.min_range}) and at most 100 m, got "
                f"{self.max_range}",
            )
        for name in ("near", "in_front", "clearance"):
            value = getattr(self, name)
            if not 0 <= value <= self.max_range:
                raise Invalid(name, f"must be from 0 to max_range ({self.max_range}), got {value}")
        if not 0 <= self.front_cone <= 180:
            raise Invalid("front_cone", f"must be degrees from 0 to 180, got {self.front_cone}")


def kept(readings: Sequence[RangeReading], opts: AvoidanceOptions) -> list[RangeReading]:
    """The readings inside [min_range, max_range] (all of them dropped when disabled)."""
    if not opts.enabled:
        return []
    return [r for r in readings if opts.min_range <= r.distance <= opts.max_range]


def nearest(readings: Sequence[RangeReading], opts: AvoidanceOptions) -> RangeReading | None:
    """The nearest kept reading, or None when no reading is kept (never ``min([])``)."""
    keep = kept(readings, opts)
    return min(keep, key=lambda r: r.distance) if keep else None


def obstacle_in_front(readings: Sequence[RangeReading], opts: AvoidanceOptions) -> bool:
    """Whether a kept reading within ``front_cone`` of ahead is nearer than ``in_front``."""
    cone = math.radians(opts.front_cone)
    return any(
        r.distance <= opts.in_front and abs(wrap(r.bearing)) <= cone + 1e-12
        for r in kept(readings, opts)
    )


def correct_heading(
    wanted: float, own_heading: float, readings: Sequence[RangeReading], opts: AvoidanceOptions
) -> float:
    """``wanted`` (world heading, rad) bent around the nearest obstacle nearer than ``near``.

    With the obstacle at world bearing β = own_heading + bearing: if cos(wanted − β) > 0
    (the wanted direction goes towards it) the result is β + 90° when sin(wanted − β) ≥ 0,
    else β − 90°; otherwise, and with no near obstacle, ``wanted`` unchanged.
    """
    obs = nearest(readings, opts)
    if obs is None or obs.distance > opts.near:
        return wanted
    beta = own_heading + obs.bearing
    rel = wrap(wanted - beta)
    if math.cos(rel) <= 0:
        return wanted
    side = 1.0 if math.sin(rel) >= 0 else -1.0
    return wrap(beta + side * math.pi / 2)


def deflect(
    wanted: float,
    own_heading: float,
    readings: Sequence[RangeReading],
    opts: AvoidanceOptions,
    side: int = 0,
) -> tuple[float, int]:
    """``wanted`` (world heading, rad) turned out of the nearest near obstacle's cone, and
    the side (+1 left, −1 right, 0 none) to keep passing it on at the next tick.

    With the nearest kept echo at distance d ≤ ``near`` and world bearing
    β = own_heading + bearing, the cone's half-angle is α = asin(min(1, clearance/d)) (90°,
    the tangent, once d ≤ clearance).  A wanted direction within α of β becomes β + side·α;
    ``side`` is the one given when non-zero (the robot keeps passing on the side it chose),
    else the side of the wanted direction, sin(wanted − β) ≥ 0 meaning left.  Outside the
    cone ``wanted`` is kept.  With no near echo: (``wanted``, 0), the side forgotten.
    """
    obs = nearest(readings, opts)
    if obs is None or obs.distance > opts.near:
        return wanted, 0
    beta = own_heading + obs.bearing
    rel = wrap(wanted - beta)
    if side == 0:
        side = 1 if math.sin(rel) >= 0 else -1
    ratio = opts.clearance / obs.distance if obs.distance > 0 else 1.0
    alpha = math.asin(min(1.0, ratio))
    if abs(rel) >= alpha:
        return wanted, side
    return wrap(beta + side * alpha), side


def repulsion(
    own_heading: float, readings: Sequence[RangeReading], opts: AvoidanceOptions
) -> tuple[float, float]:
    """Σ −û_k / d_k over the kept readings (world frame; û_k the unit vector to obstacle k):
    the 1/d² repulsion (r_i − r_k)/|r_i − r_k|² of each sensed obstacle point."""
    x = y = 0.0
    for r in kept(readings, opts):
        d = r.distance if r.distance > 0 else 1e-3  # min_range 0 lets a contact through
        beta = own_heading + r.bearing
        x -= math.cos(beta) / d
        y -= math.sin(beta) / d
    return x, y


__all__ = [
    "EBOT_BEARINGS",
    "AvoidanceOptions",
    "correct_heading",
    "deflect",
    "kept",
    "nearest",
    "obstacle_in_front",
    "repulsion",
]
