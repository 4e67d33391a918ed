"""Simulated differential-drive body: the only simulated part of a mock robot.

Model, integrated lazily in fixed sub-steps up to the injected clock's "now":

- first-order heading response to the commanded heading θ*:
  r = wrap(θ* − θ) / τ, so dθ/dt ≈ (θ* − θ)/τ and the agent frequency is ω0 = 1/τ;
- wheel speeds v_R,L = v ± r·L/2, limited to ±v_max (turning has priority over
  forward speed, so a saturated robot still turns);
- seeded Gaussian noise on each wheel speed, held over a sub-step;
- kinematics θ' = (v_R − v_L)/L, x' = ½(v_R + v_L) cos θ, y' = ½(v_R + v_L) sin θ.

The pose estimate is the true pose plus optional seeded heading measurement noise.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from marabunta.body.base import Body
from marabunta.geometry import Pose, wrap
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
        for name in ("time_constant", "wheel_base", "max_wheel_speed", "substep", "arena"):
            if getattr(self, name) <= 0:
                raise Invalid(name, f"must be a positive number, got {getattr(self, name)!r}")
        for name in ("wheel_noise", "heading_measurement_noise"):
            if getattr(self, name) < 0:
                raise Invalid(name, f"must be >= 0, got {getattr(self, name)!r}")
        if self.substep > self.time_constant:
            raise Invalid("substep", f"must not exceed time_constant ({self.time_constant})")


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
        self.stats = {"substeps": 0, "saturated": 0}
        self._noise = np.empty((0, 2))

    # -- physics -------------------------------------------------------------
    def _wheel_noise(self) -> tuple[float, float]:
        if self.options.wheel_noise == 0.0:
            return 0.0, 0.0
        if not len(self._noise):
            self._noise = self.rng.normal(0.0, self.options.wheel_noise, size=(256, 2))
        (n_r, n_l), self._noise = self._noise[0], self._noise[1:]
        return float(n_r), float(n_l)

    def _advance(self, now: float) -> None:
        o = self.options
        half_l = 0.5 * o.wheel_base
        r_max = o.max_wheel_speed / half_l
        due = math.floor((now - self.t0) / o.substep + 1e-9)
        while self.steps < due:
            r = wrap(self.target_heading - self.theta) / o.time_constant
            if abs(r) > r_max:
                r = math.copysign(r_max, r)
                self.stats["saturated"] += 1
            v_lim = o.max_wheel_speed - abs(r) * half_l
            v = min(max(self.target_speed, -v_lim), v_lim)
            n_r, n_l = self._wheel_noise()
            v_r = min(max(v + r * half_l + n_r, -o.max_wheel_speed), o.max_wheel_speed)
            v_l = min(max(v - r * half_l + n_l, -o.max_wheel_speed), o.max_wheel_speed)
            dt = o.substep
            self.theta = wrap(self.theta + (v_r - v_l) / o.wheel_base * dt)
            v_fwd = 0.5 * (v_r + v_l)
            self.x += v_fwd * math.cos(self.theta) * dt
            self.y += v_fwd * math.sin(self.theta) * dt
            self.steps += 1
            self.stats["substeps"] += 1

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

    def stop(self) -> None:
        if self._closed:
            return
        self._advance(self.clock())
        self.target_speed = 0.0
        self.target_heading = self.theta
        log.debug("robot %d body stopped at %s", self.robot_id, self.pose())
