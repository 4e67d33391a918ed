"""Marching: the swarm moves as one, spread out, aligned and together, on a course it keeps.

Each robot keeps a *course* c (a world heading), its idea of where the flock goes: it
starts at the robot's own heading and relaxes towards its fresh neighbours' mean unit
heading H = (1/n) Σ_j (cos θ_j, sin θ_j) (θ_j from their broadcast poses) as

    c ← direction of (cos c, sin c) + a·H,   a = min(1, Δt/(course_time·|H|²)),

Δt the time since the last step (c is kept when that vector is 0, or with no
neighbour).  The more the neighbours agree, the slower the course follows them: a
disordered swarm (|H| small) aligns at once, as plain heading alignment would, while in
an aligned flock (|H| near 1) a few robots turning round a post barely move anyone's
course.  The robot's wanted direction is then v = w_heading·u(c) + w_spread·s +
w_group·g over its fresh neighbours j (positions r_j, d_j = |r_j − r_i|):

- spread s = Σ_{j: d_j < radius} (r_i − r_j)/d_j · (1 − d_j/radius): away from every
  neighbour nearer than ``radius``, 1 at contact falling to 0 at the radius; a neighbour
  at distance 0 (no direction to flee) pushes along the robot's own heading, with weight 1;
- group g = (c_m − r_i) / max(σ, radius), c_m the neighbours' centre of mass and σ the
  spread of their positions, sqrt((1/n) Σ |r_j − c_m|²): "far from the group" is relative
  to the group's size, and σ = 0 (one neighbour, or all at one point) divides by ``radius``.

With φ = wrap(angle(v) − c) the robot steers to c + clamp(φ, ±max_turn) at
speed·clamp(v·u(c)/w_heading, 0, catch_up): v's component along the course, relative to
the alignment term alone.  A robot its neighbours push backwards slows down instead of
turning round (turning round would show its neighbours a reversed heading to align
with); one the group term pulls forward, a straggler, goes up to ``catch_up`` times
faster and closes up, unless a neighbour is within ``radius`` (it would rush into it);
one ahead of the group waits.  With w_heading 0 the factor is
max(0, cos φ).  The obstacles then bend that heading out of the nearest one's cone and stop
forward motion with one in front (:func:`~marabunta.behaviour.avoidance.deflect`).  The
course is not bent: the robot returns to it once past.  With |v| under ``threshold`` it
stands still.  The original (2017) divided by d² and by σ with no guard, and aligned with
the neighbours' headings directly, so one robot's turn round a post spread through the
flock until it turned back.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from marabunta.behaviour.avoidance import AvoidanceOptions, deflect
from marabunta.behaviour.base import Behaviour, Command
from marabunta.behaviour.context import BehaviourContext
from marabunta.behaviour.motions import move_forward, spread, stop
from marabunta.geometry import Pose, RangeReading, wrap
from marabunta.schema import Invalid


@dataclass(frozen=True)
class MarchingOptions:
    """``behaviour.settings`` of ``marching`` (m, m/s, weights without unit)."""

    radius: float = 0.35  # neighbours nearer than this are spread from (m)
    w_spread: float = 2.0
    w_heading: float = 1.0
    w_group: float = 0.2
    threshold: float = 0.05  # |v| below this: stand still
    course_time: float = 8.0  # s: how slowly the course follows agreeing neighbours
    max_turn: float = 60.0  # degrees: the most the heading leaves the course by
    catch_up: float = 1.5  # the most a straggler speeds up by (times speed)
    speed: float | None = None  # m/s; None: control.cruise_speed
    avoidance: AvoidanceOptions = field(default_factory=AvoidanceOptions)

    def check(self) -> None:
        if not 0 < self.radius <= 100:
            raise Invalid("radius", f"must be from 0 to 100 m, got {self.radius}")
        for name in ("w_spread", "w_heading", "w_group", "threshold"):
            if not 0 <= getattr(self, name) <= 1e6:
                raise Invalid(name, f"must be from 0 to 1e6, got {getattr(self, name)}")
        if not 0 < self.course_time <= 1e6:
            raise Invalid("course_time", f"must be from 0 to 1e6 s, got {self.course_time}")
        if not 0 <= self.max_turn <= 90:
            raise Invalid("max_turn", f"must be degrees from 0 to 90, got {self.max_turn}")
        if not 1 <= self.catch_up <= 10:
            raise Invalid("catch_up", f"must be from 1 to 10, got {self.catch_up}")
        if self.speed is not None and not 0 <= self.speed <= 5:
            raise Invalid("speed", f"must be a speed from 0 to 5 m/s, got {self.speed}")


def unit(angle: float) -> tuple[float, float]:
    """(cos angle, sin angle)."""
    return math.cos(angle), math.sin(angle)


def update_course(course: float, headings: Sequence[float], rate: float) -> float:
    """The course moved towards the mean unit heading H of ``headings``: the direction of
    u(course) + a·H with a = min(1, rate/|H|²) (``rate`` = Δt/course_time); ``course``
    itself with no heading or when that vector is 0 (to 1e-9: opposite headings cancel
    only to rounding)."""
    if not headings:
        return course
    hx = sum(math.cos(h) for h in headings) / len(headings)
    hy = sum(math.sin(h) for h in headings) / len(headings)
    agree = hx * hx + hy * hy
    a = 1.0 if rate >= agree else rate / agree
    x, y = math.cos(course) + a * hx, math.sin(course) + a * hy
    return course if math.hypot(x, y) < 1e-9 else math.atan2(y, x)


def march_vector(
    own: Pose, course: float, neighbours: Sequence[Pose], opts: MarchingOptions
) -> tuple[float, float]:
    """v = w_heading·u(course) + w_spread·s + w_group·g (module docstring); without
    neighbours, w_heading·u(course)."""
    cx0, cy0 = unit(course)
    n = len(neighbours)
    if n == 0:
        return opts.w_heading * cx0, opts.w_heading * cy0
    sx, sy = spread(own, neighbours, opts.radius)
    cx = sum(nb.x for nb in neighbours) / n
    cy = sum(nb.y for nb in neighbours) / n
    var = sum((nb.x - cx) ** 2 + (nb.y - cy) ** 2 for nb in neighbours) / n
    scale = max(math.sqrt(var), opts.radius)
    gx, gy = (cx - own.x) / scale, (cy - own.y) / scale
    return (
        opts.w_heading * cx0 + opts.w_spread * sx + opts.w_group * gx,
        opts.w_heading * cy0 + opts.w_spread * sy + opts.w_group * gy,
    )


def pace(vector: tuple[float, float], course: float, opts: MarchingOptions) -> tuple[float, float]:
    """(heading, speed factor) along ``vector`` for a robot on ``course`` (module
    docstring): heading course + clamp(φ, ±max_turn), φ the angle from the course to the
    vector, and factor clamp(v·u(course)/w_heading, 0, catch_up); a zero vector gives
    (course, 0)."""
    x, y = vector
    if x == 0.0 and y == 0.0:
        return course, 0.0
    phi = wrap(math.atan2(y, x) - course)
    limit = math.radians(opts.max_turn)
    turn = max(-limit, min(limit, phi))
    along = x * math.cos(course) + y * math.sin(course)
    ref = opts.w_heading if opts.w_heading > 0 else math.hypot(x, y)
    return wrap(course + turn), max(0.0, min(opts.catch_up, along / ref))


class Marching(Behaviour):
    """Spread, align and group (module docstring) over the configured neighbours."""

    Options = MarchingOptions

    def __init__(self, ctx: BehaviourContext, options: MarchingOptions) -> None:
        self.neighbours = ctx.neighbours
        self.options = options
        self.speed = ctx.cruise_speed if options.speed is None else options.speed
        self.course: float | None = None  # set from the own heading at the first step
        self.side = 0  # the side the robot passes its nearest obstacle on
        self.last_t: float | None = None

    def step(
        self,
        t: float,
        own: Pose,
        neighbours: Mapping[int, Pose],
        obstacles: Sequence[RangeReading] = (),
    ) -> Command:
        o = self.options
        used = [neighbours[i] for i in self.used(neighbours)]
        dt = 0.0 if self.last_t is None else max(0.0, t - self.last_t)
        self.last_t = t
        if self.course is None:
            self.course = own.heading
        self.course = update_course(self.course, [nb.heading for nb in used], dt / o.course_time)
        v = march_vector(own, self.course, used, o)
        if math.hypot(*v) < o.threshold:
            self.side = 0
            return stop(own)
        heading, factor = pace(v, self.course, o)
        if factor > 1.0 and any(math.hypot(nb.x - own.x, nb.y - own.y) < o.radius for nb in used):
            factor = 1.0  # a neighbour within the spread radius: no rushing into it
        heading, self.side = deflect(heading, own.heading, obstacles, o.avoidance, self.side)
        return move_forward(heading, self.speed * factor, obstacles, o.avoidance)


__all__ = ["Marching", "MarchingOptions", "march_vector", "pace", "update_course"]
