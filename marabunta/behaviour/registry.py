"""Behaviour names -> behaviour classes, imported lazily (:mod:`marabunta.plugins`).

A config chooses one with ``behaviour: {name: NAME, settings: {...}}``; without a
name a follower runs ``heading_consensus`` and a leader ``leader_rotation``.  Other
packages add behaviours through the entry-point group ``marabunta.behaviours``
(docs/behaviours.md).
"""

from __future__ import annotations

from typing import Any

from marabunta.behaviour.base import Behaviour
from marabunta.behaviour.context import BehaviourContext
from marabunta.plugins import GROUPS, Registry

OPTIONS_PATH = "behaviour.settings"

BEHAVIOURS: Registry[Behaviour] = Registry(
    "behaviour",
    Behaviour,
    {
        "heading_consensus": "marabunta.behaviour.consensus:HeadingConsensus",
        "leader_rotation": "marabunta.behaviour.leader:LeaderRotation",
        "marching": "marabunta.behaviour.marching:Marching",
        "area_coverage": "marabunta.behaviour.coverage:AreaCoverage",
        "perimeter_defence": "marabunta.behaviour.perimeter:PerimeterDefence",
        "go_to": "marabunta.behaviour.goto:GoTo",
    },
    OPTIONS_PATH,
    GROUPS["behaviour"],
)

CONSENSUS = frozenset({"heading_consensus", "leader_rotation"})
"""The paper's two behaviours: the ones whose runs have a collective response (H_i, H²)."""

names = BEHAVIOURS.names
register = BEHAVIOURS.register
get_behaviour = BEHAVIOURS.get
options_class = BEHAVIOURS.options_class


def default_name(role: str) -> str:
    """The behaviour of a config that names none: the leader rotates, a follower follows."""
    return "leader_rotation" if role == "leader" else "heading_consensus"


def build_behaviour(name: str, ctx: BehaviourContext, options: Any) -> Behaviour:
    """Behaviour ``name`` for the robot ``ctx`` describes, with its validated ``options``."""
    return get_behaviour(name).build(ctx, options)


__all__ = [
    "BEHAVIOURS",
    "CONSENSUS",
    "build_behaviour",
    "default_name",
    "get_behaviour",
    "names",
    "options_class",
    "register",
]
