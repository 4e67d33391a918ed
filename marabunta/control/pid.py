"""Heading PID: a discrete PID on the wrapped heading error, for a robot that turns.

Convention (parallel form, the one the controller computes)::

    e(t) = wrap(r(t) − y(t))                       r: set-point heading, y: measured heading
    u(t) = Kp·e(t) + Ki·∫e dt − Kd·dy/dt            (derivative on the measurement)

The textbook "standard" (ISA) form ``u = Kp·(e + (1/Ti)·∫e dt + Td·de/dt)`` maps to it
with ``Ki = Kp/Ti`` and ``Kd = Kp·Td`` (:meth:`Gains.standard`); Ziegler–Nichols and the
original eBot code give (Kp, Ti, Td).  ``u`` is a turn rate (rad/s) when ``y`` is in rad
and the gains are in the matching units (Kp in 1/s, Ti and Td in s).

Discretisation (Åström & Murray, *Feedback Systems*, §10.5), period h = dt::

    P_k = Kp·e_k
    D_k = (Tf·D_{k−1} − Kd·Δy_k) / (Tf + h)         Δy_k = wrap(y_k − y_{k−1}); Tf = 0: −Kd·Δy_k/h
    v_k = P_k + I_k + D_k,   u_k = sat(v_k)          (output limits)
    I_{k+1} = I_k + Ki·h·e_k                         conditional: skipped while v_k saturates
                                                     and e_k pushes it further
    I_{k+1} = I_k + Ki·h·e_k + (h/Tt)·(u_k − v_k)    back-calculation (tracking time Tt)

Why these choices: the derivative acts on the wrapped measurement increment, so neither
a set-point jump nor the heading crossing ±π kicks it; anti-windup keeps the integrator
from charging while the wheels are saturated; a set-point jump larger than
``reset_threshold`` clears the integrator (an old error history is no use for a new
heading, e.g. when the consensus target jumps).  Time comes from an injectable clock or
an explicit ``dt`` per call, so tests run on explicit time and never sleep.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

from marabunta.geometry import wrap

AntiWindup = Literal["conditional", "back_calculation"]


@dataclass(frozen=True)
class Gains:
    """Parallel-form gains (Kp, Ki, Kd): u = Kp·e + Ki·∫e dt − Kd·dy/dt."""

    kp: float
    ki: float = 0.0
    kd: float = 0.0

    def __post_init__(self) -> None:
        for name in ("kp", "ki", "kd"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")

    @classmethod
    def standard(cls, kp: float, ti: float = math.inf, td: float = 0.0) -> Gains:
        """From the standard form Kp·(e + ∫e/Ti + Td·de/dt): Ki = Kp/Ti, Kd = Kp·Td."""
        if not ti > 0:
            raise ValueError(f"Ti must be > 0 (math.inf for no integral action), got {ti!r}")
        if not (math.isfinite(td) and td >= 0):
            raise ValueError(f"Td must be a finite number >= 0, got {td!r}")
        return cls(kp, 0.0 if math.isinf(ti) else kp / ti, kp * td)

    @property
    def ti(self) -> float:
        """Integral time Ti = Kp/Ki (s); inf without integral action."""
        return math.inf if self.ki == 0 else self.kp / self.ki

    @property
    def td(self) -> float:
        """Derivative time Td = Kd/Kp (s)."""
        return 0.0 if self.kp == 0 else self.kd / self.kp


class HeadingPID:
    """PID on the wrapped heading error; :meth:`update` returns the limited output."""

    def __init__(
        self,
        gains: Gains,
        *,
        output_limits: tuple[float, float] = (-math.inf, math.inf),
        anti_windup: AntiWindup = "conditional",
        tracking_time: float | None = None,
        reset_threshold: float | None = math.radians(90.0),
        derivative_filter: float = 0.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        """``tracking_time`` Tt (back-calculation; default √(Ti·Td), or Ti without D);
        ``reset_threshold`` (rad; None = never) the set-point jump that clears the
        integrator; ``derivative_filter`` Tf (s) of the first-order filter on D (0 = none)."""
        lo, hi = output_limits
        if not lo < hi:
            raise ValueError(f"output_limits must be (low, high) with low < high, got {lo, hi}")
        if anti_windup not in ("conditional", "back_calculation"):
            raise ValueError(f"anti_windup must be conditional or back_calculation: {anti_windup}")
        if reset_threshold is not None and not reset_threshold > 0:
            raise ValueError(f"reset_threshold must be > 0 rad or None, got {reset_threshold!r}")
        if not derivative_filter >= 0:
            raise ValueError(f"derivative_filter must be >= 0 s, got {derivative_filter!r}")
        self.gains = gains
        self.lo, self.hi = float(lo), float(hi)
        self.anti_windup = anti_windup
        if tracking_time is None:
            ti, td = gains.ti, gains.td
            tracking_time = math.sqrt(ti * td) if td > 0 and math.isfinite(ti) else ti
        if not tracking_time > 0:
            raise ValueError(f"tracking_time must be > 0 s, got {tracking_time!r}")
        self.tracking_time = tracking_time
        self.reset_threshold = reset_threshold
        self.derivative_filter = derivative_filter
        self.clock = clock
        self.stats = {"updates": 0, "integrator_resets": 0, "saturated": 0}
        self.reset()

    def reset(self) -> None:
        """Forget the past: integrator, derivative state, last set-point, measurement, time."""
        self.integral = 0.0  # I_k
        self.p = self.d = 0.0  # last P_k, D_k (for logs)
        self.output = 0.0  # last u_k
        self._last_y: float | None = None
        self._last_r: float | None = None
        self._last_t: float | None = None

    def update(self, setpoint: float, measurement: float, dt: float | None = None) -> float:
        """One step: u_k from r_k, y_k over ``dt`` (s; default: elapsed clock time)."""
        if not (math.isfinite(setpoint) and math.isfinite(measurement)):
            raise ValueError(f"non-finite input: setpoint {setpoint!r}, measured {measurement!r}")
        if dt is None:
            now = self.clock()
            h = 0.0 if self._last_t is None else now - self._last_t
            self._last_t = now
        else:
            if not (math.isfinite(dt) and dt > 0):
                raise ValueError(f"dt must be a positive number of seconds, got {dt!r}")
            h = dt
        g = self.gains
        if (
            self._last_r is not None
            and self.reset_threshold is not None
            and abs(wrap(setpoint - self._last_r)) > self.reset_threshold
        ):
            self.integral = 0.0
            self.stats["integrator_resets"] += 1
        self._last_r = setpoint
        e = wrap(setpoint - measurement)
        p = g.kp * e
        # D on the measurement: Δy is the wrapped increment, so a ±π crossing is a small step
        dy = 0.0 if self._last_y is None else wrap(measurement - self._last_y)
        self._last_y = measurement
        tf = self.derivative_filter
        # (no time has passed, as on the first call on the clock: hold D)
        d = (tf * self.d - g.kd * dy) / (tf + h) if h > 0 else self.d
        v = p + self.integral + d
        u = min(max(v, self.lo), self.hi)
        saturated = u != v
        self.stats["saturated"] += saturated
        if h > 0 and g.ki:
            if self.anti_windup == "back_calculation":
                # I_{k+1} = I_k + Ki·h·e_k + (h/Tt)(u_k − v_k)
                self.integral += g.ki * h * e + h / self.tracking_time * (u - v)
            elif not (saturated and (v > self.hi) == (e > 0)):
                # conditional integration: not while saturated with e pushing further out
                self.integral += g.ki * h * e
        self.p, self.d, self.output = p, d, u
        self.stats["updates"] += 1
        return u

    __call__ = update


__all__ = ["AntiWindup", "Gains", "HeadingPID"]
