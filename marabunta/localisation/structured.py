"""The ``structured`` engine: the localiser's EKF in plain Python floats, without filterpy.

The same filter as :class:`~marabunta.localisation.kalman.DiffDriveEKF` (the equations
are in that module's docstring): the same f, F, Q = diag(q)·dt, H and R.  Three
properties of the model make it cheap to write out:

- F has nine free entries (:data:`~marabunta.localisation.model.Jacobian`);
  x, y and θ keep identity diagonals, and the wheel speeds depend only on themselves.
  So P⁻ = F P Fᵀ + Q takes about 90 multiply-adds instead of 250.
- H reads only v_R and v_L, and R is diagonal.  So the joint update equals three scalar
  updates in turn, each  s = h P hᵀ + r,  k = P hᵀ / s,  x += k (z − h x),  P −= k s kᵀ.
  This is the textbook sequential form: with one scalar at a time, S⁻¹ is a division.
- P is symmetric, so only its 15 upper-triangle entries are kept.  Each update then
  leaves P symmetric by construction.

It agrees with the filterpy engine to rounding, about 1e-14 over thousands of steps
(tests/test_kalman_structured.py).  A step takes a fifth of the filterpy engine's time
on this machine (bench/bench_control.py).  It imports neither filterpy nor scipy, nor
numpy.
"""

from __future__ import annotations

import logging
import math

from marabunta.geometry import Pose, wrap
from marabunta.localisation.model import EngineBase, State, check_sample

log = logging.getLogger(__name__)

#: position of P[i][j] (i <= j) in the 15 upper-triangle floats, row by row
_UPPER = {(i, j): n for n, (i, j) in enumerate((i, j) for i in range(5) for j in range(i, 5))}


class StructuredEKF(EngineBase):
    """EKF over [x, y, θ, v_R, v_L] in floats; the interface of ``DiffDriveEKF``."""

    def _start(self, pose: Pose, p0: tuple[float, float, float, float, float]) -> None:
        o = self.options
        self._x: list[float] = [pose.x, pose.y, wrap(pose.heading), 0.0, 0.0]
        self._p = [float(p0[i]) if i == j else 0.0 for i in range(5) for j in range(i, 5)]
        self._q = (o.q_xy, o.q_xy, o.q_heading, o.q_wheel, o.q_wheel)  # Q per second
        self._inv_l = 1.0 / o.wheel_base

    # -- state -------------------------------------------------------------------
    @property
    def x(self) -> list[float]:
        """The state estimate [x, y, θ, v_R, v_L] (a copy)."""
        return list(self._x)

    @property
    def P(self) -> list[list[float]]:
        """The covariance as a full 5×5 list of rows (a copy)."""
        p = self._p
        return [[p[_UPPER[min(i, j), max(i, j)]] for j in range(5)] for i in range(5)]

    def set_state(self, x: list[float], P: list[list[float]]) -> None:
        """Replace the estimate (P must be symmetric; its upper triangle is kept)."""
        if len(x) != 5 or len(P) != 5 or any(len(row) != 5 for row in P):
            raise ValueError("x must have 5 entries and P 5×5")
        self._x = [float(v) for v in x]
        self._x[2] = wrap(self._x[2])
        self._p = [float(P[i][j]) for i in range(5) for j in range(i, 5)]

    def pose(self) -> Pose:
        x = self._x
        return Pose(x[0], x[1], x[2])

    # -- filter ------------------------------------------------------------------
    def predict(
        self, dt: float, command: tuple[float, float] | None = None, lag: float = 0.0
    ) -> None:
        """Propagate by ``dt`` s; ``command`` and ``lag`` as for ``DiffDriveEKF.predict``."""
        x0: State = (self._x[0], self._x[1], self._x[2], self._x[3], self._x[4])
        x, jac = self._propagate(x0, dt, command, lag)
        self._x = list(x)
        a2, a3, a4, b2, b3, b4, c3, c4, d = jac
        (p00, p01, p02, p03, p04, p11, p12, p13, p14, p22, p23, p24, p33, p34, p44) = self._p
        # M = F P, the entries that P⁻ = M Fᵀ needs (F's rows: (1, 0, a2, a3, a4),
        # (0, 1, b2, b3, b4), (0, 0, 1, c3, c4), d·e3, d·e4)
        m00 = p00 + a2 * p02 + a3 * p03 + a4 * p04
        m01 = p01 + a2 * p12 + a3 * p13 + a4 * p14
        m02 = p02 + a2 * p22 + a3 * p23 + a4 * p24
        m03 = p03 + a2 * p23 + a3 * p33 + a4 * p34
        m04 = p04 + a2 * p24 + a3 * p34 + a4 * p44
        m11 = p11 + b2 * p12 + b3 * p13 + b4 * p14
        m12 = p12 + b2 * p22 + b3 * p23 + b4 * p24
        m13 = p13 + b2 * p23 + b3 * p33 + b4 * p34
        m14 = p14 + b2 * p24 + b3 * p34 + b4 * p44
        m22 = p22 + c3 * p23 + c4 * p24
        m23 = p23 + c3 * p33 + c4 * p34
        m24 = p24 + c3 * p34 + c4 * p44
        q0, q1, q2, q3, q4 = self._q
        self._p = [
            m00 + a2 * m02 + a3 * m03 + a4 * m04 + q0 * dt,
            m01 + b2 * m02 + b3 * m03 + b4 * m04,
            m02 + c3 * m03 + c4 * m04,
            d * m03,
            d * m04,
            m11 + b2 * m12 + b3 * m13 + b4 * m14 + q1 * dt,
            m12 + c3 * m13 + c4 * m14,
            d * m13,
            d * m14,
            m22 + c3 * m23 + c4 * m24 + q2 * dt,
            d * m23,
            d * m24,
            d * d * p33 + q3 * dt,
            d * d * p34,
            d * d * p44 + q4 * dt,
        ]
        self.stats["predicts"] += 1

    def _scalar(self, ph: tuple[float, float, float, float, float], s: float, y: float) -> None:
        """One scalar update: k = ph / s, x += k y, P −= k phᵀ (ph = P hᵀ, s = h P hᵀ + r)."""
        inv = 1.0 / s
        h0, h1, h2, h3, h4 = ph
        k0, k1, k2, k3, k4 = h0 * inv, h1 * inv, h2 * inv, h3 * inv, h4 * inv
        x = self._x
        self._x = [x[0] + k0 * y, x[1] + k1 * y, x[2] + k2 * y, x[3] + k3 * y, x[4] + k4 * y]
        p = self._p
        self._p = [
            p[0] - k0 * h0, p[1] - k0 * h1, p[2] - k0 * h2, p[3] - k0 * h3, p[4] - k0 * h4,
            p[5] - k1 * h1, p[6] - k1 * h2, p[7] - k1 * h3, p[8] - k1 * h4,
            p[9] - k2 * h2, p[10] - k2 * h3, p[11] - k2 * h4,
            p[12] - k3 * h3, p[13] - k3 * h4,
            p[14] - k4 * h4,
        ]  # fmt: skip

    def update(self, gyro_rate: float, v_right: float, v_left: float) -> None:
        """Fuse one sample: gyro yaw rate (rad/s, bias included) and encoder speeds (m/s)."""
        check_sample(gyro_rate, v_right, v_left)
        il = self._inv_l
        p = self._p
        # gyro: h = (0, 0, 0, 1/L, −1/L), z = ω − b_g
        ph = (
            (p[3] - p[4]) * il,
            (p[7] - p[8]) * il,
            (p[10] - p[11]) * il,
            (p[12] - p[13]) * il,
            (p[13] - p[14]) * il,
        )
        y = gyro_rate - self.bias - (self._x[3] - self._x[4]) * il
        self._scalar(ph, (ph[3] - ph[4]) * il + self.r_gyro, y)
        # right encoder: h = e3
        p = self._p
        self._scalar((p[3], p[7], p[10], p[12], p[13]), p[12] + self.options.r_encoder,
                     v_right - self._x[3])  # fmt: skip
        # left encoder: h = e4
        p = self._p
        self._scalar((p[4], p[8], p[11], p[13], p[14]), p[14] + self.options.r_encoder,
                     v_left - self._x[4])  # fmt: skip
        self._x[2] = wrap(self._x[2])
        self.stats["updates"] += 1

    def update_heading(self, heading: float, variance: float) -> None:
        """Fuse an absolute heading fix (rad) with the wrapped residual y = wrap(z − θ)."""
        if not (math.isfinite(heading) and variance > 0):
            raise ValueError(f"bad heading fix {heading!r} with variance {variance!r}")
        p = self._p
        self._scalar((p[2], p[6], p[9], p[10], p[11]), p[9] + variance,
                     wrap(heading - self._x[2]))  # fmt: skip
        self._x[2] = wrap(self._x[2])
        self.stats["heading_fixes"] += 1


__all__ = ["StructuredEKF"]
