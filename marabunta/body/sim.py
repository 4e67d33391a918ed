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
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from marabunta.body.base import Body
from marabunta.geometry import POSITION_LIMIT, Pose, wrap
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
    arena: float = 4.5  # initial positions uniform in [0, arena]² (m)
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


SEED_MAX = 2**63 - 1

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
    "arena": (1e-3, 1e4, "m"),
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
        self.x = float(self.rng.uniform(0, o.arena)) if o.x is None else o.x
        self.y = float(self.rng.uniform(0, o.arena)) if o.y is None else o.y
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
        noise = self._noise
        n_r = n_l = 0.0
        saturated = 0
        # conditionals in place of min()/max() and the noise popped inline: the same
        # arithmetic, operand for operand, for a third of the calls
        for _ in range(due - self.steps):
            r = ((target - theta + pi) % two_pi - pi) / tau
            if r > r_max or r < -r_max:
                r = r_max if r > 0 else -r_max
                saturated += 1
            v_lim = v_max - abs(r) * half_l
            v = v_lim if speed > v_lim else (-v_lim if speed < -v_lim else speed)
            if noisy:
                if not noise:
                    self._refill()
                    noise = self._noise
                n_r = noise.pop()
                n_l = noise.pop()
            v_r = v + r * half_l + n_r  # clipped to [-v_max, v_max] as max() then min() would
            v_r = low if low > v_r else v_r
            v_r = v_max if v_max < v_r else v_r
            v_l = v - r * half_l + n_l
            v_l = low if low > v_l else v_l
            v_l = v_max if v_max < v_l else v_l
            theta = (theta + (v_r - v_l) / base * dt + pi) % two_pi - pi
            v_fwd = 0.5 * (v_r + v_l) * dt
            x += v_fwd * cos(theta)
            y += v_fwd * sin(theta)
        self.stats["substeps"] += due - self.steps
        self.stats["saturated"] += saturated
        self.steps = due
        self.theta, self.x, self.y = theta, x, y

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

    def stop(self) -> None:
        if self._closed:
            return
        self._advance(self.clock())
        self.target_speed = 0.0
        self.target_heading = self.theta
        self.driven = False
        log.debug("robot %d body stopped at %s", self.robot_id, self.pose())
