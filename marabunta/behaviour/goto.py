"""Go to a point, or along a path of waypoints, then stop.

Waypoints are passed in order once within ``tolerance`` m
(:func:`~marabunta.behaviour.motions.follow_path`); the robot steers straight at the
next one at the cruise speed, bent around obstacles and never driving into one in
front (:mod:`marabunta.behaviour.avoidance`).  At the last waypoint it stops
(``status`` becomes ``"arrived"``).  If ``max_time`` s pass first it stops there and
says so (``status`` ``"timed_out"``, one warning in the robot's log output) instead of
driving on forever.  ``max_time`` counts from the first step towards the path, and
restarts when an operator's ``goto {x, y}`` gives a new target; ``stop`` stops it.
The original (2017) ``go_to`` called a function that no longer existed.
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
from marabunta.behaviour.motions import follow_path, steer, stop
from marabunta.geometry import POSITION_LIMIT, Pose, RangeReading
from marabunta.schema import Invalid

log = logging.getLogger(__name__)

Status = Literal["moving", "arrived", "timed_out", "stopped"]


def check_points(name: str, points: Sequence[Sequence[float]]) -> None:
    """Each point is [x, y] in metres within the wire format's range."""
    for i, p in enumerate(points):
        if len(p) != 2:
            raise Invalid(f"{name}[{i}]", f"must be a point [x, y] in m, got {list(p)}")
        if not all(abs(c) <= POSITION_LIMIT for c in p):
            raise Invalid(f"{name}[{i}]", f"must be within ±{POSITION_LIMIT:g} m, got {list(p)}")


@dataclass(frozen=True)
class GoToOptions:
    """``behaviour.settings`` of ``go_to``: a target (x, y) or a ``path`` of [x, y] points."""

    x: float | None = None
    y: float | None = None
    path: list[list[float]] = field(default_factory=list)
    tolerance: float = 0.1  # m: a waypoint this near is reached
    max_time: float = 120.0  # s after which the robot stops wherever it is
    speed: float | None = None  # m/s; None: control.cruise_speed
    avoidance: AvoidanceOptions = field(default_factory=AvoidanceOptions)

    def check(self) -> None:
        if (self.x is None) != (self.y is None):
            raise Invalid("y" if self.y is None else "x", "x and y must be given together")
        if self.x is not None and self.path:
            raise Invalid("path", "give a target (x, y) or a path, not both")
        if self.x is None and not self.path:
            raise Invalid("x", "is required: a target (x, y) or a path of [x, y] points")
        check_points("path", self.path)
        check_points("x", [[self.x, self.y]] if self.x is not None and self.y is not None else [])
        if not 0 < self.tolerance <= 100:
            raise Invalid("tolerance", f"must be from 0 to 100 m, got {self.tolerance}")
        if not 0 < self.max_time <= 1e7:
            raise Invalid("max_time", f"must be seconds in (0, 1e7], got {self.max_time}")
        if self.speed is not None and not 0 <= self.speed <= 5:
            raise Invalid("speed", f"must be a speed from 0 to 5 m/s, got {self.speed}")

    @property
    def points(self) -> list[tuple[float, float]]:
        if self.x is not None and self.y is not None:
            return [(self.x, self.y)]
        return [(p[0], p[1]) for p in self.path]


def point_arg(args: Mapping[str, float]) -> tuple[float, float] | None:
    """(x, y) of an operator command's arguments, or None if they are missing or not finite."""
    try:
        x, y = float(args["x"]), float(args["y"])
    except (KeyError, TypeError, ValueError):
        return None
    if not (math.isfinite(x) and math.isfinite(y)):
        return None
    return x, y


class GoTo(Behaviour):
    """Drive through the waypoints, then stop; stop after ``max_time`` (module docstring)."""

    Options = GoToOptions

    def __init__(self, ctx: BehaviourContext, options: GoToOptions) -> None:
        self.robot_id = ctx.robot_id
        self.options = options
        self.speed = ctx.cruise_speed if options.speed is None else options.speed
        self.path: list[tuple[float, float]] = options.points
        self.index = 0
        self.started: float | None = None
        self.status: Status = "moving"

    def step(
        self,
        t: float,
        own: Pose,
        neighbours: Mapping[int, Pose],
        obstacles: Sequence[RangeReading] = (),
    ) -> Command:
        o = self.options
        if self.status != "moving":
            return stop(own)
        if self.started is None:
            self.started = t
        self.index = follow_path(own.x, own.y, self.path, self.index, o.tolerance)
        if self.index >= len(self.path):
            self.status = "arrived"
            log.info("robot %d: go_to arrived at %s", self.robot_id, self.path[-1])
            return stop(own)
        if t - self.started > o.max_time:
            self.status = "timed_out"
            log.warning(
                "robot %d: go_to stopped after max_time %g s, %.2f m short of waypoint %d",
                self.robot_id,
                o.max_time,
                math.hypot(self.path[self.index][0] - own.x, self.path[self.index][1] - own.y),
                self.index,
            )
            return stop(own)
        tx, ty = self.path[self.index]
        return steer(own, (tx - own.x, ty - own.y), self.speed, 0.0, obstacles, o.avoidance)

    def on_command(self, name: str, args: Mapping[str, float]) -> bool:
        """``goto {x, y}``: a new target (and a new ``max_time``); ``stop``: stand still."""
        if name == "stop":
            self.status = "stopped"
            return True
        if name == "goto":
            point = point_arg(args)
            if point is None:
                log.warning("robot %d: goto needs finite x and y, got %s", self.robot_id, args)
                return False
            self.path, self.index, self.started, self.status = [point], 0, None, "moving"
            return True
        return False


__all__ = ["GoTo", "GoToOptions", "check_points", "point_arg"]
