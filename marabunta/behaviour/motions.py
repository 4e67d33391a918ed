"""Robot motions as pure helpers: what a behaviour's step composes its command from."""

from __future__ import annotations

import math
from collections.abc import Sequence

from marabunta.behaviour.avoidance import AvoidanceOptions, correct_heading, obstacle_in_front
from marabunta.behaviour.base import Command
from marabunta.geometry import Pose, RangeReading, wrap


def rotate(heading: float, dtheta: float) -> float:
    """The heading ``dtheta`` rad counter-clockwise of ``heading``, wrapped to [-π, π)."""
    return wrap(heading + dtheta)


def align(heading: float, direction: tuple[float, float]) -> float:
    """The turn (rad, in [-π, π)) that points ``heading`` along the vector ``direction``;
    0 for a zero vector, which has no direction."""
    dx, dy = direction
    if dx == 0.0 and dy == 0.0:
        return 0.0
    return wrap(math.atan2(dy, dx) - heading)


def heading_of(vector: tuple[float, float], fallback: float) -> float:
    """The direction of ``vector`` (rad), or ``fallback`` for a zero vector."""
    return rotate(fallback, align(fallback, vector))


def move_forward(
    heading: float,
    speed: float,
    obstacles: Sequence[RangeReading] = (),
    avoidance: AvoidanceOptions | None = None,
) -> Command:
    """Steer to ``heading`` at ``speed``, but with speed 0 (turning only) while an obstacle
    is in front (:func:`~marabunta.behaviour.avoidance.obstacle_in_front`)."""
    opts = avoidance or AvoidanceOptions()
    blocked = obstacle_in_front(obstacles, opts)
    return Command(heading, 0.0 if blocked else speed)


def stop(own: Pose) -> Command:
    """Stand still, keeping the current heading."""
    return Command(own.heading, 0.0)


def steer(
    own: Pose,
    vector: tuple[float, float],
    speed: float,
    threshold: float,
    obstacles: Sequence[RangeReading] = (),
    avoidance: AvoidanceOptions | None = None,
) -> Command:
    """Move along ``vector`` (world frame) at ``speed``: its heading bent around a near
    obstacle, no forward motion with one in front; stand still when ``|vector|`` is below
    ``threshold`` (nothing worth moving for)."""
    if math.hypot(*vector) < threshold or math.hypot(*vector) == 0.0:
        return stop(own)
    opts = avoidance or AvoidanceOptions()
    heading = correct_heading(heading_of(vector, own.heading), own.heading, obstacles, opts)
    return move_forward(heading, speed, obstacles, opts)


def follow_path(
    x: float, y: float, path: Sequence[tuple[float, float]], index: int, tolerance: float
) -> int:
    """The index of the next waypoint of ``path`` to head for from (x, y), starting at
    ``index``: every waypoint within ``tolerance`` m is passed.  ``len(path)``: arrived."""
    while index < len(path) and math.hypot(path[index][0] - x, path[index][1] - y) <= tolerance:
        index += 1
    return index


__all__ = ["align", "follow_path", "heading_of", "move_forward", "rotate", "steer", "stop"]


def spread(own: Pose, neighbours: Sequence[Pose], radius: float) -> tuple[float, float]:
    """Away from the neighbours nearer than ``radius``:
    s = Σ_{d_j < radius} (r_i − r_j)/d_j · (1 − d_j/radius); a neighbour at distance 0
    (no direction to leave it by) pushes along the robot's own heading with weight 1."""
    sx = sy = 0.0
    for nb in neighbours:
        ex, ey = own.x - nb.x, own.y - nb.y
        d = math.hypot(ex, ey)
        if d == 0.0:
            sx += math.cos(own.heading)
            sy += math.sin(own.heading)
        elif d < radius:
            w = (1.0 - d / radius) / d
            sx += ex * w
            sy += ey * w
    return sx, sy
