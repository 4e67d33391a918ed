"""Heading consensus (paper Eq. heading_consensus).

θ̄_i = atan2(Σ_{j~i} sin θ_j, Σ_{j~i} cos θ_j) over the robot's configured
neighbours that are currently fresh, the leader included when it is one of
them.  With no fresh neighbour (or an undefined mean) the robot keeps its
heading.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from marabunta.behaviour.base import Behaviour, Command
from marabunta.behaviour.context import BehaviourContext
from marabunta.geometry import Pose, RangeReading, angular_mean


class HeadingConsensus(Behaviour):
    """Steer to the angular mean of the fresh neighbours' headings at cruise speed."""

    def __init__(self, neighbours: Iterable[int], cruise_speed: float) -> None:
        self.neighbours = frozenset(neighbours)
        self.cruise_speed = cruise_speed

    @classmethod
    def build(cls, ctx: BehaviourContext, options: Any) -> HeadingConsensus:
        """No settings: the neighbours are ``network``'s, the speed ``control.cruise_speed``."""
        return cls(ctx.neighbours, ctx.cruise_speed)

    def step(
        self,
        t: float,
        own: Pose,
        neighbours: Mapping[int, Pose],
        obstacles: Sequence[RangeReading] = (),
    ) -> Command:
        mean = angular_mean(neighbours[i].heading for i in self.used(neighbours))
        return Command(own.heading if mean is None else mean, self.cruise_speed)
