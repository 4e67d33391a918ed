"""The localiser of a differential-drive robot: :class:`Localiser`, which calibrates the
gyro's bias at start-up and then runs the engine its options name (robot side).

Two engines compute the same extended Kalman filter (its equations are in
:mod:`marabunta.localisation.kalman`):

- ``filterpy`` (:class:`~marabunta.localisation.kalman.DiffDriveEKF`, the reference):
  filterpy's EKF over numpy arrays.  filterpy imports scipy, a slow import on a small
  machine.
- ``structured`` (:class:`~marabunta.localisation.structured.StructuredEKF`, the
  default): the same f, F, Q, H and R in plain Python floats, written out over the
  zeros of F and H, with one scalar update per measurement (R is diagonal, so that
  equals the joint update).  It agrees with the filterpy engine to rounding
  (tests/test_kalman_structured.py), costs a fraction of its step
  (bench/bench_control.py, docs/benchmarks.md), and loads neither filterpy nor scipy,
  which keeps the eBot's robot loop within its CPU goal per tick.

What both engines share (options, motion model, command schedule, gyro bias) is in
:mod:`marabunta.localisation.model`.  This module imports neither engine at import
time; :func:`make_engine` imports the one asked for.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

from marabunta.errors import DependencyError
from marabunta.geometry import Pose
from marabunta.localisation.model import ENGINES, ORIGIN, Engine, GyroBias, KalmanOptions

log = logging.getLogger(__name__)


def engine_class(name: str) -> Callable[[KalmanOptions, Pose], Engine]:
    """The class of the EKF engine ``name`` ("filterpy" or "structured"), its module
    imported now: filterpy's engine brings filterpy and scipy, a slow import."""
    if name == "structured":
        from marabunta.localisation.structured import StructuredEKF

        return StructuredEKF
    try:
        from marabunta.localisation.kalman import DiffDriveEKF
    except ImportError as err:
        raise DependencyError(
            f"localiser.engine: filterpy needs the filterpy and scipy packages ({err}); "
            "deploy/install-robot.sh installs them on a robot whose config names this engine"
        ) from err
    return DiffDriveEKF


def make_engine(options: KalmanOptions, pose: Pose = ORIGIN) -> Engine:
    """The EKF engine that ``options.engine`` names, at ``pose`` (its module imported now)."""
    return engine_class(options.engine)(options, pose)


class Localiser:
    """Start-up gyro-bias calibration, then one EKF predict + update per stream sample."""

    def __init__(self, options: KalmanOptions | None = None, pose: Pose = ORIGIN) -> None:
        self.options = o = options or KalmanOptions()
        self.ekf: Engine = make_engine(o, pose)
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


__all__ = [
    "ENGINES",
    "Engine",
    "GyroBias",
    "KalmanOptions",
    "Localiser",
    "engine_class",
    "make_engine",
]
