"""Extended Kalman localiser of a differential-drive robot from its gyro and wheel encoders.

The ``filterpy`` engine of :class:`~marabunta.localisation.localiser.Localiser`, and the
only module of marabunta that imports filterpy (which imports scipy): it is loaded only
when a localiser with this engine is made, never by ``marabunta run`` on the ``sim``
body.  The import costs about a second on a small machine (bench/bench_control.py
measures it).  :mod:`marabunta.localisation.structured` computes the same filter
without it.

State and model (filterpy notation; SI units, radians)::

    x = [x, y, θ, v_R, v_L]ᵀ          position (m), heading (rad, wrapped), wheel speeds (m/s)
    L: wheel base (m)

Predict (midpoint rule, second order in dt along arcs)::

    x⁻ = f(x) :  x + v̄·dt·cos φ,  y + v̄·dt·sin φ,  wrap(θ + ω̄·dt),
                 v_R + a·(u_R − v_R),  v_L + a·(u_L − v_L)
    v̄ = (v̄_R + v̄_L)/2,  ω̄ = (v̄_R − v̄_L)/L,  φ = θ + ω̄·dt/2,  v̄_i = v_i + b·(u_i − v_i)

    With the commanded wheel speeds u and first-order wheels of time constant τ_w the
    wheel step is exact: a = 1 − e^(−dt/τ_w) and the interval's mean speed uses
    b = 1 − (τ_w/dt)·a.  Without a command (or τ_w None) a = b = 0: a random walk.
    A command sent ``lag`` s into an interval reaches the motors ``command_delay`` s
    later (the link and motor driver; the emulator's 0.03 s by default): f runs over
    that piece with the previous command, then over the rest with the new one, and F
    is the product of the pieces' Jacobians (a late command, due after the interval's
    end, takes effect in the next).  The body measures ``lag`` from the command's send
    time, so a process that answers a sample late does not mislead the prediction.
    The defaults (τ_w = 0.05 s, delay 0.03 s) are the emulated eBot's documented
    dynamics; set them for a real robot.
    F = ∂f/∂x   (the Jacobian below, evaluated at the prior state)
    P⁻ = F P Fᵀ + Q,   Q = diag(q_xy, q_xy, q_θ, q_w, q_w)·dt    (Q scales with dt)

Update from one stream sample, z = [ω_gyro − b_g, v_R,enc, v_L,enc]ᵀ (b_g: gyro bias)::

    h(x) = H x,   H = [[0, 0, 0, 1/L, −1/L], [0, 0, 0, 1, 0], [0, 0, 0, 0, 1]]
    R = diag(r_gyro, r_enc, r_enc)
    y = z − H x⁻,  S = H P⁻ Hᵀ + R,  K = P⁻ Hᵀ S⁻¹,  x = x⁻ + K y
    P = (I − K H) P⁻ (I − K H)ᵀ + K R Kᵀ      (Joseph form, filterpy's update)

These residuals are rates, so they need no wrapping; the heading state is wrapped after
every step, and an absolute heading fix (:meth:`DiffDriveEKF.update_heading`) uses the
wrapped residual y = wrap(z − θ), so the filter survives ±π crossings.  P is
symmetrised after each step, so it stays symmetric positive definite over long runs.

Gyro bias: :class:`GyroBias` averages the gyro while the robot stands still at start-up
(the encoders read ~0); its sample variance also gives the gyro's r_gyro.
"""

from __future__ import annotations

import logging
import math

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from filterpy.kalman import update as kalman_update

from marabunta.geometry import Pose, wrap
from marabunta.localisation.model import (
    EngineBase,
    GyroBias,
    Jacobian,
    KalmanOptions,
    State,
    check_sample,
)

log = logging.getLogger(__name__)


class _MidpointEKF(ExtendedKalmanFilter):
    """filterpy's EKF with the nonlinear state transition f(x) (filterpy: override
    predict_x), whose measurement model is linear (H constant), so the update is
    filterpy's own Kalman update function: the same Joseph form as ``EKF.update``, with
    numpy's inverse of the 3×3 S instead of scipy's input-checked one and no deep copy
    of z: 20–25% less per sample, measured beside the old update in one process."""

    f_x: np.ndarray
    x: np.ndarray
    P: np.ndarray

    def predict_x(self, u: object = 0) -> None:
        self.x = self.f_x

    def update_linear(self, z: np.ndarray, H: np.ndarray, R: np.ndarray) -> None:
        """y = z − H x, S = H P Hᵀ + R, K = P Hᵀ S⁻¹, x += K y, P Joseph form."""
        self.x, self.P = kalman_update(self.x, self.P, z, R, H)
        self.z = z
        self.x_post = self.x.copy()
        self.P_post = self.P.copy()


class DiffDriveEKF(EngineBase):
    """EKF over [x, y, θ, v_R, v_L]: :meth:`predict` with dt, :meth:`update` with a sample."""

    def _start(self, pose: Pose, p0: tuple[float, float, float, float, float]) -> None:
        o = self.options
        kf = _MidpointEKF(dim_x=5, dim_z=3)
        kf.x = np.array([pose.x, pose.y, wrap(pose.heading), 0.0, 0.0])
        kf.P = np.diag(np.asarray(p0, dtype=float))
        inv_l = 1.0 / o.wheel_base
        self.H = np.array(
            [[0.0, 0.0, 0.0, inv_l, -inv_l], [0.0, 0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 0.0, 1.0]]
        )
        self.H_heading = np.array([[0.0, 0.0, 1.0, 0.0, 0.0]])
        self.R = np.diag([self.r_gyro, o.r_encoder, o.r_encoder])
        self._q = np.array([o.q_xy, o.q_xy, o.q_heading, o.q_wheel, o.q_wheel])
        self._Q1 = np.diag(self._q)  # Q per second
        self.kf = kf

    # -- state -------------------------------------------------------------------
    @property
    def x(self) -> np.ndarray:
        return self.kf.x

    @property
    def P(self) -> np.ndarray:
        return self.kf.P

    def pose(self) -> Pose:
        x = self.kf.x
        return Pose(float(x[0]), float(x[1]), float(x[2]))

    def set_gyro(self, bias: float, variance: float | None = None) -> None:
        super().set_gyro(bias, variance)
        self.R[0, 0] = self.r_gyro

    # -- filter ------------------------------------------------------------------
    def predict(
        self, dt: float, command: tuple[float, float] | None = None, lag: float = 0.0
    ) -> None:
        """Propagate by ``dt`` s; ``command`` = the wheel speeds (u_R, u_L) in m/s last
        sent, ``lag`` s after the start of the interval (negative: before it).

        A command takes effect ``lag + command_delay`` s into the interval; until then
        the one before it drives the wheels.  f runs piecewise over the interval and F is
        the product of the pieces' Jacobians.  A command whose effect falls beyond the
        interval's end (a late send) is kept and takes effect in the next one."""
        kf = self.kf
        x0: State = tuple(float(v) for v in kf.x)  # type: ignore[assignment]
        x, jac = self._propagate(x0, dt, command, lag)
        kf.f_x = np.array(x)
        kf.F = jacobian_matrix(jac)
        kf.Q = self._Q1 * dt  # Q = diag(q)·dt
        kf.predict()  # x = f(x); P = F P Fᵀ + Q
        self._symmetrise()
        self.stats["predicts"] += 1

    def update(self, gyro_rate: float, v_right: float, v_left: float) -> None:
        """Fuse one sample: gyro yaw rate (rad/s, bias included) and encoder speeds (m/s)."""
        check_sample(gyro_rate, v_right, v_left)
        z = np.array([gyro_rate - self.bias, v_right, v_left])
        self.kf.update_linear(z, self.H, self.R)  # Joseph-form update
        self._after_update()
        self.stats["updates"] += 1

    def update_heading(self, heading: float, variance: float) -> None:
        """Fuse an absolute heading fix (rad) with the wrapped residual y = wrap(z − θ)."""
        if not (math.isfinite(heading) and variance > 0):
            raise ValueError(f"bad heading fix {heading!r} with variance {variance!r}")
        # z moved by whole turns to within π of the prior heading: then z − H x = wrap(z − θ)
        theta = float(self.kf.x[2])
        z = np.array([theta + wrap(heading - theta)])
        self.kf.update_linear(z, self.H_heading, np.array([[variance]]))
        self._after_update()
        self.stats["heading_fixes"] += 1

    def _after_update(self) -> None:
        self.kf.x[2] = wrap(float(self.kf.x[2]))
        self._symmetrise()

    def _symmetrise(self) -> None:
        P = self.kf.P
        self.kf.P = 0.5 * (P + P.T)


def jacobian_matrix(jac: Jacobian) -> np.ndarray:
    """F as a 5×5 array from its free entries (``localiser.Jacobian``)."""
    f02, f03, f04, f12, f13, f14, f23, f24, d = jac
    return np.array(
        [
            [1.0, 0.0, f02, f03, f04],
            [0.0, 1.0, f12, f13, f14],
            [0.0, 0.0, 1.0, f23, f24],
            [0.0, 0.0, 0.0, d, 0.0],
            [0.0, 0.0, 0.0, 0.0, d],
        ]
    )


__all__ = ["DiffDriveEKF", "GyroBias", "KalmanOptions", "jacobian_matrix"]
