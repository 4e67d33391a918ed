"""Behaviours: what a robot wants to do, from its own pose and its fresh neighbours."""

from marabunta.behaviour.base import Behaviour, Command
from marabunta.behaviour.consensus import HeadingConsensus
from marabunta.behaviour.leader import LeaderRotation
from marabunta.behaviour.network import neighbour_set, ring_neighbours

__all__ = [
    "Behaviour",
    "Command",
    "HeadingConsensus",
    "LeaderRotation",
    "neighbour_set",
    "ring_neighbours",
]
