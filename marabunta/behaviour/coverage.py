"""Area coverage: the robots spread out over the free space, away from each other and walls.

The robot's wanted direction is the 1/d² repulsion of everything it knows about,

    v = w_neighbours · Σ_j (r_i − r_j)/d_j²  +  w_obstacles · Σ_k (−û_k)/d_k

over its fresh neighbours j (d_j = |r_i − r_j|, from their broadcast poses) and its kept
range readings k (:mod:`marabunta.behaviour.avoidance`; û_k the unit vector towards the
echo, d_k its distance): each pushes straight away with magnitude 1/d.  Distances are
floored at ``min_distance`` before dividing, and a neighbour at distance 0 (no
direction) pushes along the robot's own heading with magnitude 1/min_distance.  The
original (2017) divided by d² before checking for zero.

The robot moves along v at the cruise speed until |v| falls below ``threshold`` (1/m):
by default 1, i.e. once its nearest neighbour is about a metre away (the sonars' kept
range) and nothing else is near, it has covered its share and stands still.  Alone
with no obstacle in range, v = 0: it stands still.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from marabunta.behaviour.avoidance import AvoidanceOptions, repulsion
from marabunta.behaviour.base import Behaviour, Command
from marabunta.behaviour.context import BehaviourContext
from marabunta.behaviour.motions import steer
from marabunta.geometry import Pose, RangeReading
from marabunta.schema import Invalid


@dataclass(frozen=True)
class CoverageOptions:
    """``behaviour.settings`` of ``area_coverage``."""

    w_neighbours: float = 1.0
    w_obstacles: float = 1.0
    min_distance: float = 0.05  # distances are floored here before dividing (m)
    threshold: float = 1.0  # |v| (1/m) below which the robot stands still
    speed: float | None = None  # m/s; None: control.cruise_speed
    avoidance: AvoidanceOptions = field(default_factory=AvoidanceOptions)

    def check(self) -> None:
        for name in ("w_neighbours", "w_obstacles", "threshold"):
            if not 0 <= getattr(self, name) <= 1e6:
                raise Invalid(name, f"must be from 0 to 1e6, got {getattr(self, name)}")
        if not 1e-4 <= self.min_distance <= 10:
            raise Invalid("min_distance", f"must be from 1e-4 to 10 m, got {self.min_distance}")
        if self.speed is not None and not 0 <= self.speed <= 5:
            raise Invalid("speed", f"must be a speed from 0 to 5 m/s, got {self.speed}")


def neighbour_repulsion(
    own: Pose, neighbours: Sequence[Pose], min_distance: float
) -> tuple[float, float]:
    """Σ_j (r_i − r_j)/d_j² with d_j floored at ``min_distance``; a coincident neighbour
    pushes along the own heading with magnitude 1/min_distance."""
    x = y = 0.0
    for nb in neighbours:
        dx, dy = own.x - nb.x, own.y - nb.y
        d = math.hypot(dx, dy)
        if d == 0.0:
            x += math.cos(own.heading) / min_distance
            y += math.sin(own.heading) / min_distance
            continue
        scale = 1.0 / (max(d, min_distance) * d)  # |push| = 1/max(d, min_distance)
        x += dx * scale
        y += dy * scale
    return x, y


class AreaCoverage(Behaviour):
    """Spread from neighbours and sensed obstacles by 1/d² repulsion (module docstring)."""

    Options = CoverageOptions

    def __init__(self, ctx: BehaviourContext, options: CoverageOptions) -> None:
        self.neighbours = ctx.neighbours
        self.options = options
        self.speed = ctx.cruise_speed if options.speed is None else options.speed

    def vector(
        self, own: Pose, neighbours: Sequence[Pose], obstacles: Sequence[RangeReading]
    ) -> tuple[float, float]:
        o = self.options
        nx, ny = neighbour_repulsion(own, neighbours, o.min_distance)
        floored = o.avoidance  # readings are kept from min_range (> 0) on
        ox, oy = repulsion(own.heading, obstacles, floored)
        return o.w_neighbours * nx + o.w_obstacles * ox, o.w_neighbours * ny + o.w_obstacles * oy

    def step(
        self,
        t: float,
        own: Pose,
        neighbours: Mapping[int, Pose],
        obstacles: Sequence[RangeReading] = (),
    ) -> Command:
        o = self.options
        v = self.vector(own, [neighbours[i] for i in self.used(neighbours)], obstacles)
        return steer(own, v, self.speed, o.threshold, obstacles, o.avoidance)


__all__ = ["AreaCoverage", "CoverageOptions", "neighbour_repulsion"]
