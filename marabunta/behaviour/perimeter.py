"""Perimeter defence: spread out (along a perimeter when one is given) and answer the operator.

Modes, changed by operator commands (:meth:`PerimeterDefence.on_command`):

- ``defend`` (the start, after the waypoints of ``path`` if any, which it drives
  through first): spread from the fresh neighbours by the 1/d² repulsion
  s = Σ_j (r_i − r_j)/d_j² (:func:`~marabunta.behaviour.coverage.neighbour_repulsion`).
  Without a perimeter (``radius`` unset) v = s, the original's free spreading.  With a
  perimeter circle (``centre_x``, ``centre_y``, ``radius`` R), v = k_radial·(R − ρ)·ρ̂ +
  (s·τ̂)·τ̂, ρ the distance from the centre, ρ̂ the unit vector from it (the own heading at
  the centre itself) and τ̂ = ρ̂ turned by +90°: to the circle, and spread along it.
  |v| under ``threshold``: stand still.
- ``goto {x, y}``: drive to the point; stop within ``tolerance``.
- ``rendezvous {x, y}`` and ``light {x, y}`` (a light seen there): gather at the point,
  v = û_p (towards it) while farther than ``gather_radius``, plus a spacing push
  Σ_{d_j < spacing} (r_i − r_j)/d_j · (1 − d_j/spacing) so the robots gather around the
  point without driving into each other; |v| under 0.05: stand still.
- ``stop``: speed 0 until the next command.  (The original raised an exception.)

Obstacles bend the heading and stop forward motion in front (:mod:`.avoidance`).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal

from marabunta.behaviour.avoidance import AvoidanceOptions
from marabunta.behaviour.base import Behaviour, Command
from marabunta.behaviour.context import BehaviourContext
from marabunta.behaviour.coverage import neighbour_repulsion
from marabunta.behaviour.goto import check_points, point_arg
from marabunta.behaviour.motions import follow_path, spread, steer, stop
from marabunta.geometry import POSITION_LIMIT, Pose, RangeReading
from marabunta.schema import Invalid

log = logging.getLogger(__name__)

Mode = Literal["path", "defend", "goto", "gather", "stopped"]
GATHER_STILL = 0.05
"""|v| under which a gathered robot stands still."""


@dataclass(frozen=True)
class PerimeterOptions:
    """``behaviour.settings`` of ``perimeter_defence`` (m, m/s)."""

    centre_x: float = 0.0
    centre_y: float = 0.0
    radius: float | None = None  # the perimeter circle's radius (m); None: spread freely
    k_radial: float = 4.0  # 1/m: pull towards the circle per metre off it
    threshold: float = 0.5  # |v| below which a defending robot stands still
    min_distance: float = 0.05  # distances floored here before dividing (m)
    path: list[list[float]] = field(default_factory=list)  # waypoints driven first
    tolerance: float = 0.15  # m: a waypoint or goto target this near is reached
    gather_radius: float = 0.6  # m: rendezvous/light: close enough to the point
    spacing: float = 0.3  # m: gathered robots keep this far apart
    speed: float | None = None  # m/s; None: control.cruise_speed
    avoidance: AvoidanceOptions = field(default_factory=AvoidanceOptions)

    def check(self) -> None:
        for name in ("centre_x", "centre_y"):
            if abs(getattr(self, name)) > POSITION_LIMIT:
                raise Invalid(name, f"must be within ±{POSITION_LIMIT:g} m")
        if self.radius is not None and not 0 < self.radius <= 1e4:
            raise Invalid("radius", f"must be from 0 to 1e4 m, got {self.radius}")
        for name in ("k_radial", "threshold"):
            if not 0 <= getattr(self, name) <= 1e6:
                raise Invalid(name, f"must be from 0 to 1e6, got {getattr(self, name)}")
        for name in ("min_distance", "tolerance", "gather_radius", "spacing"):
            if not 1e-4 <= getattr(self, name) <= 100:
                raise Invalid(name, f"must be from 1e-4 to 100 m, got {getattr(self, name)}")
        check_points("path", self.path)
        if self.speed is not None and not 0 <= self.speed <= 5:
            raise Invalid("speed", f"must be a speed from 0 to 5 m/s, got {self.speed}")


def perimeter_vector(
    own: Pose, spread: tuple[float, float], opts: PerimeterOptions
) -> tuple[float, float]:
    """``defend``'s v from the spread vector s (module docstring)."""
    if opts.radius is None:
        return spread
    rx, ry = own.x - opts.centre_x, own.y - opts.centre_y
    rho = math.hypot(rx, ry)
    if rho == 0.0:
        ux, uy = math.cos(own.heading), math.sin(own.heading)
    else:
        ux, uy = rx / rho, ry / rho
    tx, ty = -uy, ux
    radial = opts.k_radial * (opts.radius - rho)
    along = spread[0] * tx + spread[1] * ty
    return radial * ux + along * tx, radial * uy + along * ty


def gather_vector(
    own: Pose, point: tuple[float, float], neighbours: Sequence[Pose], opts: PerimeterOptions
) -> tuple[float, float]:
    """``rendezvous``/``light``'s v: towards the point beyond gather_radius, plus spacing."""
    dx, dy = point[0] - own.x, point[1] - own.y
    dist = math.hypot(dx, dy)
    vx, vy = (dx / dist, dy / dist) if dist > opts.gather_radius else (0.0, 0.0)
    sx, sy = spread(own, neighbours, opts.spacing)
    return vx + sx, vy + sy


class PerimeterDefence(Behaviour):
    """Spread along a perimeter; go to, gather at and stop on operator commands."""

    Options = PerimeterOptions

    def __init__(self, ctx: BehaviourContext, options: PerimeterOptions) -> None:
        self.robot_id = ctx.robot_id
        self.neighbours = ctx.neighbours
        self.options = options
        self.speed = ctx.cruise_speed if options.speed is None else options.speed
        self.path = [(p[0], p[1]) for p in options.path]
        self.index = 0
        self.mode: Mode = "path" if self.path else "defend"
        self.point: tuple[float, float] | None = None
        self.reason = ""  # the command that set the point: goto, rendezvous or light

    def step(
        self,
        t: float,
        own: Pose,
        neighbours: Mapping[int, Pose],
        obstacles: Sequence[RangeReading] = (),
    ) -> Command:
        o = self.options
        if self.mode == "stopped":
            return stop(own)
        if self.mode == "path":
            self.index = follow_path(own.x, own.y, self.path, self.index, o.tolerance)
            if self.index < len(self.path):
                tx, ty = self.path[self.index]
                return steer(own, (tx - own.x, ty - own.y), self.speed, 0.0, obstacles, o.avoidance)
            self.mode = "defend"
        if self.mode == "goto":
            assert self.point is not None
            dx, dy = self.point[0] - own.x, self.point[1] - own.y
            if math.hypot(dx, dy) <= o.tolerance:
                return stop(own)
            return steer(own, (dx, dy), self.speed, 0.0, obstacles, o.avoidance)
        near = [neighbours[i] for i in self.used(neighbours)]
        if self.mode == "gather":
            assert self.point is not None
            v = gather_vector(own, self.point, near, o)
            return steer(own, v, self.speed, GATHER_STILL, obstacles, o.avoidance)
        spread = neighbour_repulsion(own, near, o.min_distance)
        v = perimeter_vector(own, spread, o)
        return steer(own, v, self.speed, o.threshold, obstacles, o.avoidance)

    def on_command(self, name: str, args: Mapping[str, float]) -> bool:
        """``goto``, ``rendezvous``, ``light`` (each with ``x``, ``y``) and ``stop``."""
        if name == "stop":
            self.mode = "stopped"
            log.info("robot %d: perimeter_defence stopped by the operator", self.robot_id)
            return True
        if name not in ("goto", "rendezvous", "light"):
            return False
        point = point_arg(args)
        if point is None:
            log.warning("robot %d: %s needs finite x and y, got %s", self.robot_id, name, args)
            return False
        self.point, self.reason = point, name
        self.mode = "goto" if name == "goto" else "gather"
        log.info("robot %d: perimeter_defence %s (%.2f, %.2f)", self.robot_id, name, *point)
        return True


__all__ = ["PerimeterDefence", "PerimeterOptions", "gather_vector", "perimeter_vector"]
