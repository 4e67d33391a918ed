"""Planar pose and angle helpers shared by behaviour, body and analysis.

Angles are radians.  ``wrap`` maps to [-π, π); ``angular_mean`` is the
Vicsek-style average of Eq. heading_consensus, atan2(Σ sin θ_j, Σ cos θ_j).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

TAU = 2.0 * math.pi

POSITION_LIMIT = 1.0e5
"""Largest ``|x|`` and ``|y|`` of a robot's position in metres: what the wire format
carries (:mod:`marabunta.comms.codec`, exactly representable in float32), so every
body's start pose (``x``, ``y`` of its settings) is refused beyond it."""


@dataclass(frozen=True, slots=True)
class Pose:
    """Position (m) and heading (rad, world frame, counter-clockwise from +x)."""

    x: float
    y: float
    heading: float


@dataclass(frozen=True, slots=True)
class RangeReading:
    """One range sensor's echo: an obstacle ``distance`` m away along ``bearing`` (rad,
    in the robot's frame: 0 straight ahead, counter-clockwise positive).  A body reports
    only the readings inside its sensors' kept range; nothing in range, no reading."""

    bearing: float
    distance: float


def wrap(angle: float) -> float:
    """Wrap an angle to [-π, π)."""
    return (angle + math.pi) % TAU - math.pi


def angular_mean(headings: Iterable[float], *, eps: float = 1e-9) -> float | None:
    """Angular mean atan2(Σ sin θ, Σ cos θ), or None when it is undefined.

    Undefined means no headings, or a resultant shorter than ``eps`` (e.g. two
    opposite headings), where atan2 would return an arbitrary direction.
    """
    s = c = 0.0
    for theta in headings:
        s += math.sin(theta)
        c += math.cos(theta)
    if math.hypot(s, c) < eps:
        return None
    return math.atan2(s, c)
