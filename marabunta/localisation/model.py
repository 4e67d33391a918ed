"""The model both localiser engines share (robot side): the options, the motion model
f and its Jacobian F, the command schedule, the engines' common state, and the start-up
gyro bias.

:mod:`~marabunta.localisation.structured` and :mod:`~marabunta.localisation.kalman`
import this module; :mod:`~marabunta.localisation.localiser` (the factory that picks an
engine) imports it and them, so no arrow runs back from an engine to its factory.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np

from marabunta.geometry import Pose, wrap
from marabunta.schema import Invalid, check_seconds

ENGINES = ("filterpy", "structured")

#: r_gyro ((rad/s)²) until the start-up samples give one, when r_gyro is not configured
R_GYRO_DEFAULT = 1e-4
#: least r_gyro taken from start-up samples: 10× the quantisation noise of the eBot's gyro
#: (one count = 1/130.5 °/s = 1.34e-4 rad/s, variance q²/12 = 1.5e-9)
R_GYRO_FLOOR = 1.5e-8
ORIGIN = Pose(0.0, 0.0, 0.0)


@dataclass(frozen=True)
class KalmanOptions:
    """Noise model and geometry of the localiser (SI units: m, s, rad)."""

    wheel_base: float = 0.1  # L (m)
    # τ_w (s) of the wheels' first-order response to a command; None = unknown (random walk)
    wheel_time_constant: float | None = 0.05
    command_delay: float = 0.03  # s from sending a wheel command to the motors applying it
    q_xy: float = 1e-6  # process noise of x and y per second (m²/s): wheel slip
    q_heading: float = 1e-5  # process noise of θ per second (rad²/s)
    q_wheel: float = 0.01  # process noise of each wheel speed per second ((m/s)²/s)
    # gyro rate noise variance ((rad/s)²); None = the start-up samples' variance (floored)
    r_gyro: float | None = None
    r_encoder: float = 1e-4  # encoder speed noise variance ((m/s)²)
    bias_samples: int = 20  # stationary gyro samples averaged for the bias at start-up
    stationary_speed: float = 0.005  # m/s: encoders below this count as standing still
    # who does the arithmetic: the filter written out over F's and H's zeros in plain
    # floats (no filterpy or scipy loaded), or filterpy's EKF (numpy, the reference it is
    # tested against)
    engine: Literal["filterpy", "structured"] = "structured"

    def check(self) -> None:
        for name in ("wheel_base", "q_xy", "q_heading", "q_wheel", "r_gyro", "r_encoder"):
            value = getattr(self, name)
            if value is None and name == "r_gyro":
                continue
            if not (math.isfinite(value) and value > 0):
                raise Invalid(name, f"must be a positive number, got {value!r}")
        if self.wheel_time_constant is not None and not 0 < self.wheel_time_constant <= 10:
            raise Invalid(
                "wheel_time_constant",
                f"must be a number of seconds in (0, 10] or null, got {self.wheel_time_constant!r}",
            )
        check_seconds("command_delay", self.command_delay, 10.0, zero=True)
        if self.bias_samples < 1:
            raise Invalid("bias_samples", f"must be at least 1, got {self.bias_samples}")
        if not self.stationary_speed >= 0:
            raise Invalid("stationary_speed", f"must be >= 0, got {self.stationary_speed}")
        if self.engine not in ENGINES:
            raise Invalid("engine", f"must be one of {', '.join(ENGINES)}, got {self.engine!r}")


#: The free entries of F = ∂f/∂x over an interval; the rest are those of the identity:
#: (∂x/∂θ, ∂x/∂v_R, ∂x/∂v_L, ∂y/∂θ, ∂y/∂v_R, ∂y/∂v_L, ∂θ/∂v_R, ∂θ/∂v_L, ∂v_R/∂v_R = ∂v_L/∂v_L).
#: A product of two such matrices has the same zeros (:func:`compose`).
Jacobian = tuple[float, float, float, float, float, float, float, float, float]
State = tuple[float, float, float, float, float]


def transition(
    x: State, dt: float, command: tuple[float, float] | None, o: KalmanOptions
) -> tuple[State, Jacobian]:
    """f(x) over ``dt`` with the wheel targets ``command`` (None: random walk), and F.

    Midpoint rule along the arc; first-order wheels, exact over the interval:
    v(dt) = v + a·(u − v) and the interval's mean speed v̄ = v + b·(u − v)."""
    px, py, th, vr, vl = x
    inv_l = 1.0 / o.wheel_base
    tau = o.wheel_time_constant
    if command is None or tau is None:
        a = b = 0.0
        ur, ul = vr, vl
    else:
        ur, ul = command
        r = dt / tau
        a = -math.expm1(-r)
        b = 1.0 - a / r
    mr, ml = vr + b * (ur - vr), vl + b * (ul - vl)  # v̄_R, v̄_L
    v = 0.5 * (mr + ml)
    w = (mr - ml) * inv_l
    phi = th + 0.5 * w * dt
    c, s = math.cos(phi), math.sin(phi)
    vdt = v * dt
    fx = (px + vdt * c, py + vdt * s, wrap(th + w * dt), vr + a * (ur - vr), vl + a * (ul - vl))
    # ∂v̄/∂v = 1 − b, ∂φ/∂v̄_R = dt/(2L), ∂φ/∂v̄_L = −dt/(2L)
    g = 1.0 - b
    dphi = 0.5 * dt * inv_l
    hc, hs = 0.5 * dt * c, 0.5 * dt * s
    jac = (
        -vdt * s,
        g * (hc - vdt * s * dphi),
        g * (hc + vdt * s * dphi),
        vdt * c,
        g * (hs + vdt * c * dphi),
        g * (hs - vdt * c * dphi),
        g * dt * inv_l,
        -g * dt * inv_l,
        1.0 - a,
    )
    return fx, jac


def compose(later: Jacobian, earlier: Jacobian) -> Jacobian:
    """The free entries of F_later · F_earlier (the chain rule over two pieces)."""
    b02, b03, b04, b12, b13, b14, b23, b24, bd = later
    a02, a03, a04, a12, a13, a14, a23, a24, ad = earlier
    return (
        a02 + b02,
        a03 + b02 * a23 + b03 * ad,
        a04 + b02 * a24 + b04 * ad,
        a12 + b12,
        a13 + b12 * a23 + b13 * ad,
        a14 + b12 * a24 + b14 * ad,
        a23 + b23 * ad,
        a24 + b24 * ad,
        bd * ad,
    )


class CommandSchedule:
    """When each wheel command reaches the motors, piece by piece over the intervals.

    A command sent ``lag`` s into an interval takes effect ``lag + command_delay`` s in;
    until then the one before it drives the wheels.  A command whose effect falls beyond
    the interval's end (a late send) is kept and takes effect in the next."""

    def __init__(self, command_delay: float) -> None:
        self.command_delay = command_delay
        self.active: tuple[float, float] = (0.0, 0.0)  # wheel command in force (m/s)
        # sent but not yet in force: (s from the next interval's start, (u_R, u_L))
        self._pending: deque[tuple[float, tuple[float, float]]] = deque()

    def pieces(
        self, dt: float, command: tuple[float, float], lag: float
    ) -> Iterator[tuple[float, tuple[float, float]]]:
        """(duration, command in force) of each piece of the next ``dt`` s, in order."""
        u = (float(command[0]), float(command[1]))
        due = lag + self.command_delay  # when u reaches the motors
        events = self._pending
        if due <= 0.0:
            events.clear()  # u has been in force since before the interval
            self.active = u
        elif not events or events[-1][1] != u:
            events.append((due, u))
        t = 0.0
        while events and events[0][0] < dt:
            at, nxt = events.popleft()
            if at > t:
                yield at - t, self.active
                t = at
            self.active = nxt
        yield dt - t, self.active
        for i, (at, nxt) in enumerate(events):  # still to come: times from the next start
            events[i] = (at - dt, nxt)


def check_step(dt: float, lag: float) -> None:
    """ValueError unless dt is a positive and lag a finite number of seconds."""
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive number of seconds, got {dt!r}")
    if not math.isfinite(lag):
        raise ValueError(f"lag must be a finite number of seconds, got {lag!r}")


def check_sample(gyro_rate: float, v_right: float, v_left: float) -> None:
    """ValueError for a measurement that is not finite."""
    if not (math.isfinite(gyro_rate) and math.isfinite(v_right) and math.isfinite(v_left)):
        raise ValueError(f"non-finite measurement {[gyro_rate, v_right, v_left]}")


class Engine(Protocol):
    """What :class:`Localiser` and the body use of an EKF engine."""

    bias: float
    stats: dict[str, int]

    def pose(self) -> Pose: ...

    def set_gyro(self, bias: float, variance: float | None = None) -> None: ...

    def predict(
        self, dt: float, command: tuple[float, float] | None = None, lag: float = 0.0
    ) -> None: ...

    def update(self, gyro_rate: float, v_right: float, v_left: float) -> None: ...

    def update_heading(self, heading: float, variance: float) -> None: ...


#: P's diagonal at the start, (x, y, θ, v_R, v_L)
P0 = (1e-4, 1e-4, 1e-4, 1e-4, 1e-4)


class EngineBase:
    """What both engines keep beside x and P: the options, the gyro's bias and noise,
    the command schedule and the step counts."""

    def __init__(
        self,
        options: KalmanOptions | None = None,
        pose: Pose = ORIGIN,
        *,
        p0: tuple[float, float, float, float, float] = P0,
    ) -> None:
        self.options = o = options or KalmanOptions()
        self.r_gyro = R_GYRO_DEFAULT if o.r_gyro is None else o.r_gyro
        self.bias = 0.0  # gyro bias b_g (rad/s), subtracted from every gyro sample
        self._schedule = CommandSchedule(o.command_delay)
        self.stats = {"predicts": 0, "updates": 0, "heading_fixes": 0}
        self._start(pose, p0)

    def _start(self, pose: Pose, p0: tuple[float, float, float, float, float]) -> None:
        """Set x to ``pose`` at rest and P to diag(``p0``)."""
        raise NotImplementedError

    def set_gyro(self, bias: float, variance: float | None = None) -> None:
        """Use gyro bias b_g (rad/s) and, unless ``r_gyro`` is configured, the measured
        noise variance (floored at :data:`R_GYRO_FLOOR`) as r_gyro."""
        self.bias = float(bias)
        if variance is not None and self.options.r_gyro is None:
            self.r_gyro = max(float(variance), R_GYRO_FLOOR)

    def _propagate(
        self, x: State, dt: float, command: tuple[float, float] | None, lag: float
    ) -> tuple[State, Jacobian]:
        """f(x) over ``dt`` s and F, piece by piece as the commands reach the motors
        (:class:`CommandSchedule`); ValueError for a bad ``dt`` or ``lag``."""
        check_step(dt, lag)
        o = self.options
        if command is None or o.wheel_time_constant is None:
            return transition(x, dt, None, o)
        pieces = self._schedule.pieces(dt, command, lag)
        span, u = next(pieces)
        x, jac = transition(x, span, u, o)
        for span, u in pieces:
            x, piece = transition(x, span, u, o)
            jac = compose(piece, jac)
        return x, jac


class GyroBias:
    """Mean and variance of the gyro while the robot stands still (encoders below a speed)."""

    def __init__(self, samples: int = 20, stationary_speed: float = 0.005) -> None:
        self.needed = samples
        self.stationary_speed = stationary_speed
        self._rates: list[float] = []
        self.rejected = 0  # samples taken while a wheel moved

    @property
    def done(self) -> bool:
        return len(self._rates) >= self.needed

    def add(self, gyro_rate: float, v_right: float, v_left: float) -> bool:
        """Offer one sample; return True once enough stationary samples are in."""
        if not self.done:
            if max(abs(v_right), abs(v_left)) > self.stationary_speed or not math.isfinite(
                gyro_rate
            ):
                self.rejected += 1
            else:
                self._rates.append(gyro_rate)
        return self.done

    @property
    def bias(self) -> float:
        return float(np.mean(self._rates)) if self._rates else 0.0

    @property
    def variance(self) -> float | None:
        return float(np.var(self._rates, ddof=1)) if len(self._rates) > 1 else None


__all__ = [
    "ENGINES",
    "ORIGIN",
    "P0",
    "R_GYRO_DEFAULT",
    "R_GYRO_FLOOR",
    "CommandSchedule",
    "Engine",
    "EngineBase",
    "GyroBias",
    "Jacobian",
    "KalmanOptions",
    "State",
    "check_sample",
    "check_step",
    "compose",
    "transition",
]
