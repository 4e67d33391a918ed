"""``orbit``: each robot circles a centre point counter-clockwise at a given radius.

At distance ρ from the centre (cx, cy), at polar angle φ = atan2(y − cy, x − cx), the
robot steers to

    θ* = φ + π/2 + clamp(gain · (ρ − radius), −π/2, π/2)

the circle's tangent, turned inwards when outside the circle and outwards inside it
(at most a quarter turn).  Exactly at the centre (no φ), it drives straight on to leave
it.  The speed is ``speed``, or the config's ``control.cruise_speed``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from marabunta.behaviour import Behaviour, BehaviourContext, Command
from marabunta.geometry import Pose, RangeReading, wrap
from marabunta.schema import Invalid


@dataclass(frozen=True)
class OrbitOptions:
    """``behaviour.settings`` of ``orbit``: the circle (m) and how hard to hold it."""

    cx: float = 0.0
    cy: float = 0.0
    radius: float = 0.5  # m
    gain: float = 4.0  # rad per metre off the circle
    speed: float | None = None  # m/s; None: control.cruise_speed

    def check(self) -> None:
        # a bad value is one line naming the key: robot.yaml: behaviour.settings.radius: ...
        if not 0 < self.radius <= 1000:
            raise Invalid("radius", f"must be from 0 to 1000 m, got {self.radius}")
        if not 0 <= self.gain <= 1000:
            raise Invalid("gain", f"must be from 0 to 1000 rad/m, got {self.gain}")
        if self.speed is not None and not 0 <= self.speed <= 5:
            raise Invalid("speed", f"must be from 0 to 5 m/s, got {self.speed}")


def orbit_heading(x: float, y: float, heading: float, o: OrbitOptions) -> float:
    """θ* of the module docstring for a robot at (x, y) heading ``heading``."""
    dx, dy = x - o.cx, y - o.cy
    rho = math.hypot(dx, dy)
    if rho == 0.0:
        return heading
    turn = max(-math.pi / 2, min(math.pi / 2, o.gain * (rho - o.radius)))
    return wrap(math.atan2(dy, dx) + math.pi / 2 + turn)


class Orbit(Behaviour):
    """Circle (cx, cy) at ``radius``; ignores neighbours and obstacles."""

    Options = OrbitOptions

    def __init__(self, ctx: BehaviourContext, options: OrbitOptions) -> None:
        self.options = options
        self.speed = ctx.cruise_speed if options.speed is None else options.speed

    def step(
        self,
        t: float,
        own: Pose,
        neighbours: Mapping[int, Pose],
        obstacles: Sequence[RangeReading] = (),
    ) -> Command:
        return Command(orbit_heading(own.x, own.y, own.heading, self.options), self.speed)


__all__ = ["Orbit", "OrbitOptions", "orbit_heading"]
