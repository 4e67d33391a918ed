"""Marching: the swarm moves as one, spread out, aligned and together.

The robot's wanted direction is v = w_spread·s + w_heading·h + w_group·g over its fresh
neighbours j (positions r_j and headings θ_j from their broadcast poses, d_j = |r_j − r_i|):

- spread s = Σ_{j: d_j < radius} (r_i − r_j)/d_j · (1 − d_j/radius): away from every
  neighbour nearer than ``radius``, 1 at contact falling to 0 at the radius; a neighbour
  at distance 0 (no direction to flee) pushes along the robot's own heading, with weight 1;
- heading h = (1/n) Σ_j (cos θ_j, sin θ_j): the neighbours' mean unit heading;
- group g = (c − r_i) / max(σ, radius), c the neighbours' centre of mass and σ the spread
  of their positions, sqrt((1/n) Σ |r_j − c|²): "far from the group" is relative to the
  group's size, and σ = 0 (one neighbour, or all at one point) divides by ``radius``.

The robot steers along v at the cruise speed (obstacles bend it and stop it,
:mod:`marabunta.behaviour.avoidance`); with |v| under ``threshold`` it stands still.
With no fresh neighbour it keeps its heading and cruises on.  The original (2017)
divided by d² and by σ with no guard: a neighbour at distance 0, or neighbours at one
point, crashed it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from marabunta.behaviour.avoidance import AvoidanceOptions
from marabunta.behaviour.base import Behaviour, Command
from marabunta.behaviour.context import BehaviourContext
from marabunta.behaviour.motions import steer
from marabunta.geometry import Pose, RangeReading
from marabunta.schema import Invalid


@dataclass(frozen=True)
class MarchingOptions:
    """``behaviour.settings`` of ``marching`` (m, m/s, weights without unit)."""

    radius: float = 0.35  # neighbours nearer than this are spread from (m)
    w_spread: float = 2.0
    w_heading: float = 1.0
    w_group: float = 0.2
    threshold: float = 0.05  # |v| below this: stand still
    speed: float | None = None  # m/s; None: control.cruise_speed
    avoidance: AvoidanceOptions = field(default_factory=AvoidanceOptions)

    def check(self) -> None:
        if not 0 < self.radius <= 100:
            raise Invalid("radius", f"must be from 0 to 100 m, got {self.radius}")
        for name in ("w_spread", "w_heading", "w_group", "threshold"):
            if not 0 <= getattr(self, name) <= 1e6:
                raise Invalid(name, f"must be from 0 to 1e6, got {getattr(self, name)}")
        if self.speed is not None and not 0 <= self.speed <= 5:
            raise Invalid("speed", f"must be a speed from 0 to 5 m/s, got {self.speed}")


def march_vector(
    own: Pose, neighbours: Sequence[Pose], opts: MarchingOptions
) -> tuple[float, float] | None:
    """v = w_spread·s + w_heading·h + w_group·g (module docstring); None without neighbours."""
    n = len(neighbours)
    if n == 0:
        return None
    sx = sy = hx = hy = cx = cy = 0.0
    for nb in neighbours:
        dx, dy = nb.x - own.x, nb.y - own.y
        d = math.hypot(dx, dy)
        if d == 0.0:
            sx += math.cos(own.heading)
            sy += math.sin(own.heading)
        elif d < opts.radius:
            weight = (1.0 - d / opts.radius) / d
            sx -= dx * weight
            sy -= dy * weight
        hx += math.cos(nb.heading)
        hy += math.sin(nb.heading)
        cx += nb.x
        cy += nb.y
    cx, cy = cx / n, cy / n
    var = sum((nb.x - cx) ** 2 + (nb.y - cy) ** 2 for nb in neighbours) / n
    scale = max(math.sqrt(var), opts.radius)
    gx, gy = (cx - own.x) / scale, (cy - own.y) / scale
    return (
        opts.w_spread * sx + opts.w_heading * hx / n + opts.w_group * gx,
        opts.w_spread * sy + opts.w_heading * hy / n + opts.w_group * gy,
    )


class Marching(Behaviour):
    """Spread, align and group (module docstring) over the configured neighbours."""

    Options = MarchingOptions

    def __init__(self, ctx: BehaviourContext, options: MarchingOptions) -> None:
        self.neighbours = ctx.neighbours
        self.options = options
        self.speed = ctx.cruise_speed if options.speed is None else options.speed

    def step(
        self,
        t: float,
        own: Pose,
        neighbours: Mapping[int, Pose],
        obstacles: Sequence[RangeReading] = (),
    ) -> Command:
        o = self.options
        v = march_vector(own, [neighbours[i] for i in self.used(neighbours)], o)
        if v is None:  # alone: keep going the way it goes (around obstacles)
            v = (math.cos(own.heading), math.sin(own.heading))
            return steer(own, v, self.speed, 0.0, obstacles, o.avoidance)
        return steer(own, v, self.speed, o.threshold, obstacles, o.avoidance)


__all__ = ["Marching", "MarchingOptions", "march_vector"]
