"""What a behaviour may know of its robot's config: one small typed context.

A behaviour is built from its own settings (its ``Options``) and this context, never
from the whole config, so a plug-in depends on these few fields only.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

if TYPE_CHECKING:
    from marabunta.behaviour.leader import LeaderSchedule


@dataclass(frozen=True, slots=True)
class LeaderSettings:
    """The ``leader`` section: rotation ``frequency`` (Hz; a schedule's first step's) from
    ``initial_heading`` (rad), and the ``schedule`` when the leader changes pace."""

    frequency: float
    initial_heading: float
    schedule: LeaderSchedule | None = None


@dataclass(frozen=True, slots=True)
class BehaviourContext:
    """The robot's id and role, the swarm's robot ids, the ids it listens to (``network``),
    its cruise speed (m/s), control period ΔT (s) and the leader settings (None without a
    ``leader`` section); :func:`marabunta.config.behaviour_context` makes it from a config."""

    robot_id: int
    role: Literal["follower", "leader"]
    swarm_ids: tuple[int, ...]
    neighbours: frozenset[int]
    cruise_speed: float
    period: float
    leader: LeaderSettings | None = None


__all__ = ["BehaviourContext", "LeaderSettings"]
