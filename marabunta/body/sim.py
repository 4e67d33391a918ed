"""Simulated differential-drive body: the only simulated part of a mock robot.

Model, integrated lazily in fixed sub-steps up to the injected clock's "now":

- first-order heading response to the commanded heading θ*:
  r = wrap(θ* − θ) / τ, so dθ/dt ≈ (θ* − θ)/τ and the agent frequency is ω0 = 1/τ;
- wheel speeds v_R,L = v ± r·L/2, limited to ±v_max (turning has priority over
  forward speed, so a saturated robot still turns);
- seeded Gaussian noise on each wheel speed, held over a sub-step;
- kinematics θ' = (v_R − v_L)/L, x' = ½(v_R + v_L) cos θ, y' = ½(v_R + v_L) sin θ.

The pose estimate is the true pose plus optional seeded heading measurement noise.
Before the first command and after ``stop()`` the motors are off: the robot stands still.

With ``arena: FILE`` (:mod:`marabunta.arena`) the robot is a disc of ``radius`` m among
the arena's walls and obstacles: a sub-step that would make it overlap one is refused
(the robot stops at contact; it still turns in place), and each new contact counts one
``collisions`` in its stats (the contact ends once it is ``CONTACT_RELEASE`` m clear).
Its six sonars (:data:`marabunta.arena.SONAR_BEARINGS`) read the arena with seeded
Gaussian noise (``range_noise``), and :meth:`SimBody.ranges` reports those within the
eBot's kept range.  Far from everything (further than the sub-steps due can travel at
``max_wheel_speed``) the sub-steps are integrated without a look at the arena.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace
from itertools import repeat
from pathlib import Path

import numpy as np

from marabunta.arena import EBOT_RADIUS, Arena, load_arena, readings
from marabunta.body.base import Body
from marabunta.errors import BodyError, ConfigError
from marabunta.geometry import POSITION_LIMIT, Pose, RangeReading, wrap
from marabunta.schema import Invalid

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SimOptions:
    """Settings of the simulated body (SI units, radians)."""

    time_constant: float = 0.15  # τ of the heading response (s); ω0 = 1/τ
    wheel_base: float = 0.1  # L (m)
    max_wheel_speed: float = 0.3  # v_max (m/s)
    wheel_noise: float = 0.003  # std of each wheel's speed noise per sub-step (m/s)
    heading_measurement_noise: float = 0.0  # std added to the reported heading (rad)
    substep: float = 0.01  # integration step (s)
    spread: float = 4.5  # initial positions uniform in [0, spread]² (m), without an arena
    arena: str | None = None  # arena file (relative: from the config file's folder)
    radius: float = EBOT_RADIUS  # the robot as a disc among the arena's obstacles (m)
    range_noise: float = 0.005  # std of each sonar reading (m)
    x: float | None = None  # initial pose; None = seeded random
    y: float | None = None
    heading: float | None = None  # degrees
    seed: int | None = None  # None = robot id

    def check(self) -> None:
        for name, (low, high, unit) in _RANGES.items():
            value = getattr(self, name)
            if value is not None and not low <= value <= high:
                span = f"{low:g} to {high:g} {unit}" if unit else f"{low} to {high}"
                raise Invalid(name, f"must be from {span}, got {value!r}")
        if self.substep > self.time_constant:
            raise Invalid("substep", f"must not exceed time_constant ({self.time_constant})")
        if self.arena is not None and Path(self.arena).is_absolute():
            arena = self.load_arena()
            assert arena is not None
            if (
                self.x is not None
                and self.y is not None
                and arena.overlaps(self.x, self.y, self.radius)
            ):
                raise Invalid(
                    "x",
                    f"puts the robot (radius {self.radius:g} m) inside an "
                    f"obstacle or a wall of {arena.source}: ({self.x:g}, {self.y:g})",
                )

    def resolve(self, base_dir: Path) -> SimOptions:
        """The arena path relative to the config file's folder (config.py calls this)."""
        if self.arena is None or Path(self.arena).is_absolute():
            return self
        resolved = replace(self, arena=str(base_dir / Path(self.arena).expanduser()))
        resolved.check()
        return resolved

    def load_arena(self) -> Arena | None:
        """The arena the settings name (Invalid("arena", ...) if it is unusable)."""
        if self.arena is None:
            return None
        try:
            return load_arena(self.arena)
        except ConfigError as err:
            raise Invalid("arena", str(err)) from None


SEED_MAX = 2**63 - 1

CONTACT_RELEASE = 0.01
"""Clearance (m) beyond contact at which a contact ends: the next touch is a new collision."""

#: sub-steps of wheel noise drawn from the generator at once (5.12 s at the default step)
NOISE_BLOCK = 512
_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0

#: every numeric option's range: a value inside runs.  The floor on substep bounds the
#: work a tick can ask for (a sub-step costs microseconds, and a nanosecond step would
#: hang the loop), so that an accelerated mock swarm stays within its cores.
_RANGES: dict[str, tuple[float, float, str]] = {
    "time_constant": (1e-3, 100.0, "s"),
    "wheel_base": (1e-3, 10.0, "m"),
    "max_wheel_speed": (1e-3, 10.0, "m/s"),
    "wheel_noise": (0.0, 10.0, "m/s"),
    "heading_measurement_noise": (0.0, math.pi, "rad"),
    "substep": (1e-3, 1.0, "s"),
    "spread": (1e-3, 1e4, "m"),
    "radius": (1e-3, 10.0, "m"),
    "range_noise": (0.0, 10.0, "m"),
    "x": (-POSITION_LIMIT, POSITION_LIMIT, "m"),  # what the wire format carries
    "y": (-POSITION_LIMIT, POSITION_LIMIT, "m"),
    "heading": (-360.0, 360.0, "degrees"),
    "seed": (0, SEED_MAX, ""),
}


class SimBody(Body):
    """A simulated differential-drive robot driven by the injected monotonic clock."""

    Options = SimOptions

    def __init__(
        self, robot_id: int, options: SimOptions, clock: Callable[[], float] = time.monotonic
    ) -> None:
        super().__init__(robot_id, options, clock)
        o = options
        self.rng = np.random.default_rng(robot_id if o.seed is None else o.seed)
        self.arena = o.load_arena()
        if self.arena is not None and (o.x is None or o.y is None):
            spot = self.arena.place(1, robot_id if o.seed is None else o.seed, o.radius)[0]
            self.x, self.y = (spot[0] if o.x is None else o.x), (spot[1] if o.y is None else o.y)
        else:
            self.x = float(self.rng.uniform(0, o.spread)) if o.x is None else o.x
            self.y = float(self.rng.uniform(0, o.spread)) if o.y is None else o.y
        self.theta = (
            float(self.rng.uniform(-math.pi, math.pi))
            if o.heading is None
            else math.radians(o.heading)
        )
        self.target_heading = self.theta
        self.target_speed = 0.0
        self.t0 = clock()
        self.steps = 0  # sub-steps integrated since t0 (integer: no drift from summing dt)
        # motors off until the first command and after stop(): the robot stands still
        # (no wheel noise either), and the time at rest costs no sub-steps
        self.driven = False
        self.stats = {"substeps": 0, "saturated": 0}
        self.touching = False  # in contact with a wall or obstacle now
        if self.arena is not None:
            self.stats.update(collisions=0, refused_substeps=0)
            if self.arena.overlaps(self.x, self.y, o.radius):
                raise BodyError(
                    f"robot {robot_id} would start inside an obstacle or a wall "
                    f"of {self.arena.source} at ({self.x:g}, {self.y:g})",
                    key="x",
                )
        # the sonars' noise, drawn apart so that the wheels' noise stays as without an arena
        self._range_rng = np.random.default_rng((robot_id if o.seed is None else o.seed, 1))
        # wheel noise still to use, flat and reversed: pop() gives n_R then n_L.  The
        # first block is drawn now, before any tick, and its length is spread over
        # robot ids, so that robots started together (the hundreds of one mock-swarm
        # worker) do not all draw their next block in the same tick (in lockstep, a large
        # swarm's workers fell behind at every block boundary).  Blocks are
        # consecutive values of one generator, so the noise of each sub-step does not
        # depend on where they split.
        self._noise: list[float] = []
        self._next_block = 1 + int((robot_id * _GOLDEN) % 1.0 * NOISE_BLOCK)
        if o.wheel_noise != 0.0:
            self._refill()

    # -- physics -------------------------------------------------------------
    def _refill(self) -> None:
        """Draw the next block of wheel noise: one flat list of floats, not a tuple per
        sub-step (floats are not tracked by the garbage collector, so a refill starts
        no collection)."""
        block = self.rng.normal(0.0, self.options.wheel_noise, size=2 * self._next_block)
        self._next_block = NOISE_BLOCK
        self._noise = block[::-1].tolist()

    def _noise_pair(self) -> tuple[float, float]:
        """The next sub-step's wheel-speed noise (n_R, n_L)."""
        if not self._noise:
            self._refill()
        noise = self._noise
        return noise.pop(), noise.pop()

    def _take_noise(self, count: int) -> list[float]:
        """The next ``count`` wheel-noise values in the order :meth:`_noise_pair` pops them
        (blocks drawn as they run out, as popping one by one would draw them)."""
        noise = self._noise
        if len(noise) >= count:
            out = noise[-count:]
            del noise[-count:]
            out.reverse()
            return out
        out = noise[::-1]
        noise.clear()
        while len(out) < count:
            self._refill()
            noise = self._noise
            take = min(count - len(out), len(noise))
            out += noise[::-1][:take]
            del noise[len(noise) - take :]
        return out

    def _advance(self, now: float) -> None:
        o = self.options
        due = math.floor((now - self.t0) / o.substep + 1e-9)
        if self.steps >= due:
            return
        if not self.driven:
            self.steps = due
            return
        # locals: this loop is the body's whole per-tick cost
        dt, tau, base, v_max = o.substep, o.time_constant, o.wheel_base, o.max_wheel_speed
        half_l = 0.5 * base
        r_max = v_max / half_l
        noisy = o.wheel_noise != 0.0
        target, speed = self.target_heading, self.target_speed
        theta, x, y = self.theta, self.x, self.y
        cos, sin, pi, two_pi = math.cos, math.sin, math.pi, 2.0 * math.pi
        low = -v_max
        n = due - self.steps
        # the sub-steps' noise pairs (n_R, n_L) in the order pop() gives them, taken at once
        if noisy:
            values = self._take_noise(2 * n)
            pairs: Iterable[tuple[float, float]] = zip(values[::2], values[1::2], strict=True)
        else:
            pairs = repeat((0.0, 0.0), n)
        saturated = 0
        arena, radius = self.arena, o.radius
        guard = arena is not None and (
            self.touching or arena.clearance(x, y) - radius <= (due - self.steps) * dt * v_max
        )
        # conditionals in place of min()/max() and the noise popped inline: the same
        # arithmetic, operand for operand, for a third of the calls
        for n_r, n_l in pairs:
            r = ((target - theta + pi) % two_pi - pi) / tau
            if r > r_max or r < -r_max:
                r = r_max if r > 0 else -r_max
                saturated += 1
            v_lim = v_max - (r if r >= 0.0 else -r) * half_l  # abs(r), without the call
            v = v_lim if speed > v_lim else (-v_lim if speed < -v_lim else speed)
            v_r = v + r * half_l + n_r  # clipped to [-v_max, v_max] as max() then min() would
            v_r = low if low > v_r else v_r
            v_r = v_max if v_max < v_r else v_r
            v_l = v - r * half_l + n_l
            v_l = low if low > v_l else v_l
            v_l = v_max if v_max < v_l else v_l
            theta = (theta + (v_r - v_l) / base * dt + pi) % two_pi - pi
            v_fwd = 0.5 * (v_r + v_l) * dt
            if guard:
                x, y = self._guarded(x, y, x + v_fwd * cos(theta), y + v_fwd * sin(theta))
            else:
                x += v_fwd * cos(theta)
                y += v_fwd * sin(theta)
        self.stats["substeps"] += n
        self.stats["saturated"] += saturated
        self.steps = due
        self.theta, self.x, self.y = theta, x, y

    def _guarded(self, x: float, y: float, nx: float, ny: float) -> tuple[float, float]:
        """One sub-step's move from (x, y) to (nx, ny) among the arena's obstacles: refused
        if it would overlap one (a new contact is a collision)."""
        assert self.arena is not None
        radius = self.options.radius
        clear = self.arena.clearance(nx, ny)
        if clear < radius:
            self.stats["refused_substeps"] += 1
            if not self.touching:
                self.touching = True
                self.stats["collisions"] += 1
                log.info("robot %d: collision at (%.3f, %.3f)", self.robot_id, x, y)
            return x, y
        if self.touching and clear > radius + CONTACT_RELEASE:
            self.touching = False
        return nx, ny

    # -- Body interface --------------------------------------------------------
    def pose(self) -> Pose:
        self._check_open()
        self._advance(self.clock())
        heading = self.theta
        if self.options.heading_measurement_noise:
            heading = wrap(heading + self.rng.normal(0.0, self.options.heading_measurement_noise))
        return Pose(self.x, self.y, heading)

    def command(self, heading: float, speed: float) -> None:
        self._check_open()
        self._advance(self.clock())
        self.target_heading = heading
        self.target_speed = speed
        self.driven = True

    def ranges(self) -> tuple[RangeReading, ...]:
        """The six sonars' readings of the arena now, with noise, inside the kept range
        (no arena: nothing)."""
        self._check_open()
        if self.arena is None:
            return ()
        self._advance(self.clock())
        distances = self.arena.sonar(self.x, self.y, self.theta)
        noise = self.options.range_noise
        jitter = self._range_rng.normal(0.0, noise, size=len(distances)) if noise else None
        return readings(distances, jitter)

    def stop(self) -> None:
        if self._closed:
            return
        self._advance(self.clock())
        self.target_speed = 0.0
        self.target_heading = self.theta
        self.driven = False
        log.debug("robot %d body stopped at %s", self.robot_id, self.pose())
