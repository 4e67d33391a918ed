"""The leader: ignores everyone and rotates, θ_L(t) = θ0 + 2π ω t (ω in Hz)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from marabunta.behaviour.base import Behaviour, Command
from marabunta.behaviour.context import BehaviourContext
from marabunta.geometry import Pose, RangeReading, wrap
from marabunta.schema import Invalid


class LeaderRotation(Behaviour):
    """Continuous rotation of the commanded heading at ``frequency`` Hz from ``initial_heading``."""

    def __init__(self, frequency: float, initial_heading: float, cruise_speed: float) -> None:
        self.frequency = frequency
        self.initial_heading = initial_heading
        self.cruise_speed = cruise_speed

    @classmethod
    def check_context(cls, ctx: BehaviourContext) -> None:
        if ctx.leader is None:
            raise Invalid("leader", "is required for behaviour leader_rotation (frequency in Hz)")

    @classmethod
    def build(cls, ctx: BehaviourContext, options: Any) -> LeaderRotation:
        """No settings: the rotation is the config's ``leader`` section."""
        cls.check_context(ctx)
        assert ctx.leader is not None
        return cls(ctx.leader.frequency, ctx.leader.initial_heading, ctx.cruise_speed)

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
