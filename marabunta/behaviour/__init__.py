"""Behaviours: what a robot wants to do, from its own pose, its fresh neighbours and the
obstacles it senses (docs/behaviours.md).  A config names one (``behaviour.name``);
:mod:`marabunta.behaviour.registry` finds it, built in or a plug-in's."""

from marabunta.behaviour.base import Behaviour, Command
from marabunta.behaviour.consensus import HeadingConsensus
from marabunta.behaviour.context import BehaviourContext, LeaderSettings
from marabunta.behaviour.leader import LeaderRotation
from marabunta.behaviour.network import neighbour_set, ring_neighbours

__all__ = [
    "Behaviour",
    "BehaviourContext",
    "Command",
    "HeadingConsensus",
    "LeaderRotation",
    "LeaderSettings",
    "neighbour_set",
    "ring_neighbours",
]
