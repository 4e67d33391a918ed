"""The leader: ignores everyone and rotates, θ_L(t) = θ0 + 2π ∫_0^t f(s) ds (f in Hz).

``f`` is constant (``leader: {frequency: HZ}``) or piecewise constant
(``leader: {schedule: [{frequency: HZ, duration: S}, ...]}``, docs/schedule.md).  The
heading is phase-continuous across a change of pace, and it is computed in closed
form per step from the turns completed at the step's start, so no error accumulates
over ticks however long the robot runs.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

from marabunta.behaviour.base import Behaviour, Command
from marabunta.behaviour.context import BehaviourContext
from marabunta.geometry import Pose, RangeReading, wrap
from marabunta.schema import Invalid

ScheduleEnd = Literal["repeat", "hold"]


@dataclass(frozen=True)
class LeaderSchedule:
    """A piecewise-constant leader frequency: ``steps`` of (frequency Hz, duration s).

    ``end``: after the last step the schedule starts again from its first ("repeat"),
    or stays at the last step's frequency for ever ("hold").  Before t = 0 the first
    step's frequency applies (the leader's time starts at the run's origin).
    """

    steps: tuple[tuple[float, float], ...]
    end: ScheduleEnd = "repeat"

    def __post_init__(self) -> None:
        if not self.steps:
            raise ValueError("a schedule needs at least one step")
        for f, d in self.steps:
            if not (f > 0 and d > 0 and math.isfinite(f) and math.isfinite(d)):
                raise ValueError(f"every step needs frequency > 0 and duration > 0, got {f}, {d}")
        if self.end not in ("repeat", "hold"):
            raise ValueError(f"end must be repeat or hold, got {self.end!r}")
        starts, turns = [0.0], [0.0]
        for f, d in self.steps:
            starts.append(starts[-1] + d)
            turns.append(turns[-1] + f * d)
        object.__setattr__(self, "_starts", tuple(starts))
        object.__setattr__(self, "_turns", tuple(turns))

    @classmethod
    def constant(cls, frequency: float) -> LeaderSchedule:
        """One step at ``frequency`` held for ever (``leader.frequency`` alone; > 0)."""
        return cls(((frequency, 1.0),), "hold")

    @property
    def cycle(self) -> float:
        """Seconds of one pass through the steps."""
        return float(self._starts[-1])  # type: ignore[attr-defined]

    @property
    def cycle_turns(self) -> float:
        """Leader turns in one pass (Σ f·d)."""
        return float(self._turns[-1])  # type: ignore[attr-defined]

    @property
    def mean_frequency(self) -> float:
        """Turns per second over one pass."""
        return self.cycle_turns / self.cycle

    def _locate(self, t: float) -> tuple[float, int, float]:
        """(whole turns before this pass, step index, seconds into the step) at ``t`` ≥ 0."""
        starts: tuple[float, ...] = self._starts  # type: ignore[attr-defined]
        base = 0.0
        if t >= self.cycle:
            if self.end == "hold":
                return 0.0, len(self.steps) - 1, t - starts[-2]
            passes = math.floor(t / self.cycle)
            base = passes * self.cycle_turns
            t -= passes * self.cycle
        i = max(0, min(bisect.bisect_right(starts, t) - 1, len(self.steps) - 1))
        return base, i, t - starts[i]

    def frequency_at(self, t: float) -> float:
        """f(t) in Hz (a step's frequency from its start, inclusive, to its end)."""
        if t < 0:
            return self.steps[0][0]
        return self.steps[self._locate(t)[1]][0]

    def turns_at(self, t: float) -> float:
        """∫_0^t f(s) ds: the leader's turns since the origin (closed form per step)."""
        if t < 0:
            return self.steps[0][0] * t
        base, i, into = self._locate(t)
        return base + self._turns[i] + self.steps[i][0] * into  # type: ignore[attr-defined]

    def phase_at(self, t: float) -> float:
        """2π ∫_0^t f(s) ds modulo 2π, in [0, 2π), without the rounding of a large product."""
        if t < 0:
            return 2.0 * math.pi * math.fmod(self.steps[0][0] * t, 1.0) % (2.0 * math.pi)
        base, i, into = self._locate(t)
        frac = (
            math.fmod(base, 1.0)
            + math.fmod(self._turns[i], 1.0)  # type: ignore[attr-defined]
            + math.fmod(self.steps[i][0] * into, 1.0)
        )
        return 2.0 * math.pi * math.fmod(frac, 1.0)

    def switch_times(self, t_end: float) -> list[float]:
        """Every time in (0, t_end) at which the frequency changes (a step to one of the
        same frequency is no change; a repeat's return to the first step may be one)."""
        out: list[float] = []
        starts: tuple[float, ...] = self._starts  # type: ignore[attr-defined]
        n = len(self.steps)
        offset = 0.0
        while offset < t_end:
            for j in range(1, n + 1):
                t = offset + starts[j]
                if t >= t_end or (j == n and self.end == "hold"):
                    return out
                if self.steps[j % n][0] != self.steps[j - 1][0]:
                    out.append(t)
            offset += self.cycle
        return out

    def to_plain(self) -> dict[str, Any]:
        """As the config writes it (``leader.schedule`` and ``leader.schedule_end``)."""
        return {
            "schedule": [{"frequency": f, "duration": d} for f, d in self.steps],
            "schedule_end": self.end,
        }

    @classmethod
    def from_plain(
        cls, steps: Iterable[Mapping[str, Any]], end: str | None = None
    ) -> LeaderSchedule:
        """From the config's (or a log header's) ``leader.schedule`` and ``schedule_end``."""
        pairs = tuple((float(s["frequency"]), float(s["duration"])) for s in steps)
        return cls(pairs, "hold" if end == "hold" else "repeat")


def leader_schedule(leader: Mapping[str, Any] | None) -> LeaderSchedule | None:
    """The schedule a plain ``leader`` section (a log header's config) gives, or None when
    the leader turns at one ``frequency`` (or there is no leader section)."""
    steps = (leader or {}).get("schedule")
    if not steps:
        return None
    return LeaderSchedule.from_plain(steps, (leader or {}).get("schedule_end"))


class LeaderRotation(Behaviour):
    """Rotation of the commanded heading from ``initial_heading``: at ``frequency`` Hz, or
    following ``schedule`` (then ``frequency`` is ignored)."""

    def __init__(
        self,
        frequency: float,
        initial_heading: float,
        cruise_speed: float,
        schedule: LeaderSchedule | None = None,
    ) -> None:
        self.frequency = schedule.steps[0][0] if schedule is not None else frequency
        self.initial_heading = initial_heading
        self.cruise_speed = cruise_speed
        self.schedule = schedule

    @classmethod
    def check_context(cls, ctx: BehaviourContext) -> None:
        if ctx.leader is None:
            raise Invalid("leader", "is required for behaviour leader_rotation (frequency in Hz)")

    @classmethod
    def build(cls, ctx: BehaviourContext, options: Any) -> LeaderRotation:
        """No settings: the rotation is the config's ``leader`` section."""
        cls.check_context(ctx)
        assert ctx.leader is not None
        lead = ctx.leader
        return cls(lead.frequency, lead.initial_heading, ctx.cruise_speed, lead.schedule)

    def heading_at(self, t: float) -> float:
        if self.schedule is None:
            return wrap(self.initial_heading + 2.0 * math.pi * self.frequency * t)
        return wrap(self.initial_heading + self.schedule.phase_at(t))

    def frequency_at(self, t: float) -> float:
        """The leader's frequency (Hz) at ``t``."""
        return self.frequency if self.schedule is None else self.schedule.frequency_at(t)

    def step(
        self,
        t: float,
        own: Pose,
        neighbours: Mapping[int, Pose],
        obstacles: Sequence[RangeReading] = (),
    ) -> Command:
        return Command(self.heading_at(t), self.cruise_speed)
