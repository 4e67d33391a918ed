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
from types import TracebackType
from typing import Any, ClassVar

from marabunta.errors import BodyError
from marabunta.geometry import Pose


class Body(ABC):
    """A robot body: pose estimate in, heading/speed command out."""

    #: Frozen dataclass of the backend's settings (loaded with marabunta.schema.build).
    Options: ClassVar[type[Any]]

    def __init__(
        self, robot_id: int, options: Any, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.robot_id = robot_id
        self.options = options
        self.clock = clock
        self.stats: dict[str, int] = {}
        self._closed = False

    @classmethod  # noqa: B027 - an optional hook: most backends need nothing loaded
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

    @abstractmethod
    def stop(self) -> None:
        """Stop the wheels now (safe to call at any time)."""

    def _close(self) -> None:  # noqa: B027 - optional hook, most bodies hold nothing
        """Release resources; called once by :meth:`close`."""

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Stop and release the body; safe to call twice."""
        if self._closed:
            return
        try:
            self.stop()
        finally:
            self._closed = True
            self._close()

    def _check_open(self) -> None:
        if self._closed:
            raise BodyError(f"body of robot {self.robot_id} is closed")

    def __enter__(self) -> Body:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
