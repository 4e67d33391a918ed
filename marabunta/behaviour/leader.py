"""The leader: ignores everyone and rotates, θ_L(t) = θ0 + 2π ω t (ω in Hz)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

from marabunta.behaviour.base import Behaviour, Command
from marabunta.geometry import Pose, RangeReading, wrap


class LeaderRotation(Behaviour):
    """Continuous rotation of the commanded heading at ``frequency`` Hz from ``initial_heading``."""

    def __init__(self, frequency: float, initial_heading: float, cruise_speed: float) -> None:
        self.frequency = frequency
        self.initial_heading = initial_heading
        self.cruise_speed = cruise_speed

    def heading_at(self, t: float) -> float:
        return wrap(self.initial_heading + 2.0 * math.pi * self.frequency * t)

    def step(
        self,
        t: float,
        own: Pose,
        neighbours: Mapping[int, Pose],
        obstacles: Sequence[RangeReading] = (),
    ) -> Command:
        return Command(self.heading_at(t), self.cruise_speed)
