"""The body interface.

Data flows one way through it: the runtime reads :meth:`Body.pose` (the body's
own estimate — odometry/IMU/Kalman on a real robot, ground truth plus noise in
simulation) and writes :meth:`Body.command`.  Bodies take an injectable
monotonic clock so simulation and tests run on explicit time.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import Any, ClassVar

from marabunta.closeable import Closeable
from marabunta.errors import BodyError
from marabunta.geometry import Pose, RangeReading


class Body(Closeable, ABC):
    """A robot body: pose estimate in, heading/speed command out.

    :meth:`close` (from :class:`~marabunta.closeable.Closeable`) stops the wheels, then
    releases the body; safe to call twice.  A backend releases its resources in
    ``_close``."""

    #: Frozen dataclass of the backend's settings (loaded with marabunta.schema.build).
    Options: ClassVar[type[Any]]

    def __init__(
        self, robot_id: int, options: Any, clock: Callable[[], float] = time.monotonic
    ) -> None:
        super().__init__()
        self.robot_id = robot_id
        self.options = options
        self.clock = clock
        self.stats: dict[str, int] = {}

    @classmethod
    def preload(cls, options: Any) -> None:
        """Import now what opening this body with ``options`` would import later.

        A mock-swarm robot calls it before it tells the launcher ``ready``, so a slow
        import (filterpy and scipy, a second or more on a loaded machine) is over before
        the clock origin is set, not eaten out of the run's settle time.
        """

    @abstractmethod
    def pose(self) -> Pose:
        """The current pose estimate."""

    @abstractmethod
    def command(self, heading: float, speed: float) -> None:
        """Steer towards world-frame ``heading`` (rad) at forward ``speed`` (m/s)."""

    def ranges(self) -> tuple[RangeReading, ...]:
        """The range sensors' readings now (the obstacles the body senses), inside
        their kept range; a body without range sensors senses nothing."""
        return ()

    @abstractmethod
    def stop(self) -> None:
        """Stop the wheels now (safe to call at any time)."""

    def _before_close(self) -> None:
        self.stop()

    def _check_open(self) -> None:
        if self._closed:
            raise BodyError(f"body of robot {self.robot_id} is closed")
