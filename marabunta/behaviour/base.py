"""The behaviour interface: one pure step from (time, own pose, neighbours) to a command."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

from marabunta.geometry import Pose, RangeReading

if TYPE_CHECKING:
    from marabunta.behaviour.context import BehaviourContext


@dataclass(frozen=True)
class NoOptions:
    """A behaviour without settings (``behaviour.settings`` must be empty)."""


@dataclass(frozen=True, slots=True)
class Command:
    """What the body should do: steer to ``heading`` (rad) at forward ``speed`` (m/s)."""

    heading: float
    speed: float


class Behaviour(ABC):
    """A cooperative control rule.

    ``step`` gets the time since the run started (s, monotonic), the robot's own
    pose estimate, the *fresh* states of its configured neighbours, keyed by
    robot id, and the obstacles its body senses (range readings in its own frame).
    It must be cheap and side-effect free apart from its own state, so it can be
    tested with explicit times.
    """

    #: Robot ids this behaviour listens to (empty = nobody, e.g. the leader).
    neighbours: frozenset[int] = frozenset()

    #: The frozen dataclass of ``behaviour.settings`` (checked like comms and body settings).
    Options: ClassVar[type[Any]] = NoOptions

    @classmethod
    def check_context(cls, ctx: BehaviourContext) -> None:
        """Refuse a config this behaviour cannot run with (raise
        :class:`~marabunta.schema.Invalid` naming the key); called at config validation."""
        return None  # a hook: most behaviours run with any config

    @classmethod
    def build(cls, ctx: BehaviourContext, options: Any) -> Behaviour:
        """The behaviour for the robot ``ctx`` describes, with its ``options``
        (an instance of :attr:`Options`).  The default calls ``cls(ctx, options)``."""
        return cls(ctx, options)  # type: ignore[call-arg]

    def used(self, fresh: Mapping[int, Pose]) -> list[int]:
        """The neighbour ids that count this tick: configured and fresh, sorted."""
        nbrs = self.neighbours
        if isinstance(nbrs, (frozenset, set)):  # (one C call, not a generator)
            return sorted(nbrs.intersection(fresh))
        return sorted(i for i in fresh if i in nbrs)

    @abstractmethod
    def step(
        self,
        t: float,
        own: Pose,
        neighbours: Mapping[int, Pose],
        obstacles: Sequence[RangeReading] = (),
    ) -> Command:
        """Return the command for this tick."""

    def on_command(self, name: str, args: Mapping[str, float]) -> bool:
        """An operator's command from the lab (``goto``, ``light``, ``stop``, ``rendezvous``
        with their arguments, e.g. ``{"x": 1.0, "y": 2.0}``); True if this behaviour took
        it.  A behaviour that takes no commands ignores them."""
        return False
