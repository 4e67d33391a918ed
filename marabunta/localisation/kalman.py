"""Extended Kalman localiser of a differential-drive robot from its gyro and wheel encoders.

The only module of marabunta that imports filterpy (which imports scipy): it is loaded
only by the body that localises with it, never by ``marabunta run`` on the ``sim`` body.
The import costs about a second on a small machine (bench/bench_control.py measures it).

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
from collections import deque
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from filterpy.kalman import update as kalman_update

from marabunta.geometry import Pose, wrap
from marabunta.schema import Invalid

log = logging.getLogger(__name__)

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

    def check(self) -> None:
        for name in ("wheel_base", "q_xy", "q_heading", "q_wheel", "r_gyro", "r_encoder"):
            value = getattr(self, name)
            if value is None and name == "r_gyro":
                continue
            if not (math.isfinite(value) and value > 0):
                raise Invalid(name, f"must be a positive number, got {value!r}")
        if self.wheel_time_constant is not None and not self.wheel_time_constant > 0:
            raise Invalid("wheel_time_constant", "must be a positive number of seconds or null")
        if not (math.isfinite(self.command_delay) and self.command_delay >= 0):
            raise Invalid("command_delay", f"must be >= 0 s, got {self.command_delay!r}")
        if self.bias_samples < 1:
            raise Invalid("bias_samples", f"must be at least 1, got {self.bias_samples}")
        if not self.stationary_speed >= 0:
            raise Invalid("stationary_speed", f"must be >= 0, got {self.stationary_speed}")


class _MidpointEKF(ExtendedKalmanFilter):  # type: ignore[misc]
    """filterpy's EKF with the nonlinear state transition f(x) (filterpy: override
    predict_x), whose measurement model is linear (H constant), so the update is
    filterpy's own Kalman update function: the same Joseph form as ``EKF.update``, with
    numpy's inverse of the 3×3 S instead of scipy's input-checked one and no deep copy
    of z: 20–25% less per sample, measured beside the old update in one process."""

    f_x: np.ndarray

    def predict_x(self, u: object = 0) -> None:
        self.x = self.f_x

    def update_linear(self, z: np.ndarray, H: np.ndarray, R: np.ndarray) -> None:
        """y = z − H x, S = H P Hᵀ + R, K = P Hᵀ S⁻¹, x += K y, P Joseph form."""
        self.x, self.P = kalman_update(self.x, self.P, z, R, H)
        self.z = z
        self.x_post = self.x.copy()
        self.P_post = self.P.copy()


class DiffDriveEKF:
    """EKF over [x, y, θ, v_R, v_L]: :meth:`predict` with dt, :meth:`update` with a sample."""

    def __init__(
        self,
        options: KalmanOptions | None = None,
        pose: Pose = ORIGIN,
        *,
        p0: tuple[float, float, float, float, float] = (1e-4, 1e-4, 1e-4, 1e-4, 1e-4),
    ) -> None:
        self.options = o = options or KalmanOptions()
        kf = _MidpointEKF(dim_x=5, dim_z=3)
        kf.x = np.array([pose.x, pose.y, wrap(pose.heading), 0.0, 0.0])
        kf.P = np.diag(np.asarray(p0, dtype=float))
        inv_l = 1.0 / o.wheel_base
        self.H = np.array(
            [[0.0, 0.0, 0.0, inv_l, -inv_l], [0.0, 0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 0.0, 1.0]]
        )
        self.H_heading = np.array([[0.0, 0.0, 1.0, 0.0, 0.0]])
        self.r_gyro = R_GYRO_DEFAULT if o.r_gyro is None else o.r_gyro
        self.R = np.diag([self.r_gyro, o.r_encoder, o.r_encoder])
        self._q = np.array([o.q_xy, o.q_xy, o.q_heading, o.q_wheel, o.q_wheel])
        self._Q1 = np.diag(self._q)  # Q per second
        self.kf = kf
        self.bias = 0.0  # gyro bias b_g (rad/s), subtracted from every gyro sample
        self._active: tuple[float, float] = (0.0, 0.0)  # wheel command in force (m/s)
        # commands sent but not yet in force: (s from the next interval's start, (u_R, u_L))
        self._pending: deque[tuple[float, tuple[float, float]]] = deque()
        self.stats = {"predicts": 0, "updates": 0, "heading_fixes": 0}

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
        """Use gyro bias b_g (rad/s) and, unless ``r_gyro`` is configured, the measured
        noise variance (floored at :data:`R_GYRO_FLOOR`) as r_gyro."""
        self.bias = float(bias)
        if variance is not None and self.options.r_gyro is None:
            self.r_gyro = max(float(variance), R_GYRO_FLOOR)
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
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be a positive number of seconds, got {dt!r}")
        if not math.isfinite(lag):
            raise ValueError(f"lag must be a finite number of seconds, got {lag!r}")
        kf = self.kf
        if command is None or self.options.wheel_time_constant is None:
            x, F = self._transition(kf.x, dt, None)
        else:
            u = (float(command[0]), float(command[1]))
            due = lag + self.options.command_delay  # when u reaches the motors
            events = self._pending
            if due <= 0.0:
                events.clear()  # u has been in force since before the interval
                self._active = u
            elif not events or events[-1][1] != u:
                events.append((due, u))
            x, F, t = kf.x, None, 0.0
            while events and events[0][0] < dt:
                at, nxt = events.popleft()
                if at > t:
                    x, Fi = self._transition(x, at - t, self._active)
                    F = Fi if F is None else Fi @ F
                    t = at
                self._active = nxt
            x, Fi = self._transition(x, dt - t, self._active)
            F = Fi if F is None else Fi @ F
            for i, (at, nxt) in enumerate(events):  # still to come: times from the next start
                events[i] = (at - dt, nxt)
        kf.f_x = x
        kf.F = F
        kf.Q = self._Q1 * dt  # Q = diag(q)·dt
        kf.predict()  # x = f(x); P = F P Fᵀ + Q
        self._symmetrise()
        self.stats["predicts"] += 1

    def _transition(
        self, x: np.ndarray, dt: float, command: tuple[float, float] | None
    ) -> tuple[np.ndarray, np.ndarray]:
        """f(x) over ``dt`` with the wheel targets ``command`` (None: random walk) and F."""
        o = self.options
        px, py, th, vr, vl = x
        inv_l = 1.0 / o.wheel_base
        tau = o.wheel_time_constant
        if command is None or tau is None:
            a = b = 0.0
            ur, ul = vr, vl
        else:
            # first-order wheels, exact over the interval: v(dt) = v + a·(u − v) and
            # the interval's mean speed v̄ = v + b·(u − v)
            ur, ul = command
            r = dt / tau
            a = -math.expm1(-r)
            b = 1.0 - a / r
        mr, ml = vr + b * (ur - vr), vl + b * (ul - vl)  # v̄_R, v̄_L
        v = 0.5 * (mr + ml)
        w = (mr - ml) * inv_l
        phi = th + 0.5 * w * dt
        c, s = math.cos(phi), math.sin(phi)
        fx = np.array(
            [
                px + v * dt * c,
                py + v * dt * s,
                wrap(th + w * dt),
                vr + a * (ur - vr),
                vl + a * (ul - vl),
            ]
        )
        # F = ∂f/∂x: ∂v̄/∂v = 1 − b, ∂φ/∂v̄_R = dt/(2L), ∂φ/∂v̄_L = −dt/(2L)
        g = 1.0 - b
        dphi = 0.5 * dt * inv_l
        vdt = v * dt
        hc, hs = 0.5 * dt * c, 0.5 * dt * s
        F = np.array(
            [
                [1.0, 0.0, -vdt * s, g * (hc - vdt * s * dphi), g * (hc + vdt * s * dphi)],
                [0.0, 1.0, vdt * c, g * (hs + vdt * c * dphi), g * (hs - vdt * c * dphi)],
                [0.0, 0.0, 1.0, g * dt * inv_l, -g * dt * inv_l],
                [0.0, 0.0, 0.0, 1.0 - a, 0.0],
                [0.0, 0.0, 0.0, 0.0, 1.0 - a],
            ]
        )
        return fx, F

    def update(self, gyro_rate: float, v_right: float, v_left: float) -> None:
        """Fuse one sample: gyro yaw rate (rad/s, bias included) and encoder speeds (m/s)."""
        z = np.array([gyro_rate - self.bias, v_right, v_left])
        if not (math.isfinite(gyro_rate) and math.isfinite(v_right) and math.isfinite(v_left)):
            raise ValueError(f"non-finite measurement {z.tolist()}")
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


class Localiser:
    """Start-up gyro-bias calibration, then one EKF predict + update per stream sample."""

    def __init__(self, options: KalmanOptions | None = None, pose: Pose = ORIGIN) -> None:
        self.options = o = options or KalmanOptions()
        self.ekf = DiffDriveEKF(o, pose)
        self.calibration = GyroBias(o.bias_samples, o.stationary_speed)

    @property
    def calibrated(self) -> bool:
        return self.calibration.done

    def step(
        self,
        dt: float,
        gyro_rate: float,
        v_right: float,
        v_left: float,
        command: tuple[float, float] | None = None,
        lag: float = 0.0,
    ) -> Pose:
        """Feed one sample ``dt`` s after the previous one; return the pose estimate.

        Until the bias is known the samples calibrate the gyro (the robot must stand still;
        the pose is held).  ``command``: the wheel speeds (m/s) last commanded, sent
        ``lag`` s after the previous sample (negative: before it).
        """
        if not self.calibration.done:
            if self.calibration.add(gyro_rate, v_right, v_left):
                c = self.calibration
                self.ekf.set_gyro(c.bias, c.variance)
                log.info("gyro bias %.5f rad/s (variance %s)", c.bias, c.variance)
            return self.ekf.pose()
        self.ekf.predict(dt, command, lag)
        self.ekf.update(gyro_rate, v_right, v_left)
        return self.ekf.pose()


__all__ = ["DiffDriveEKF", "GyroBias", "KalmanOptions", "Localiser"]
