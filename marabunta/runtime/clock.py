"""Clocks: monotonic for control, wall for logs, optionally accelerated.

A real robot uses :class:`Clock` (speedup 1).  The mock swarm runs every robot
process on a :class:`Clock` with ``speedup`` S and a shared ``origin`` (a wall
time on this machine): both time bases then run S times faster than real time
from the origin on, identically in every process, so logs, wire timestamps and
TTLs stay consistent across robots.  :class:`ManualClock` is for tests.

``wall_offset`` (s, default 0) shifts the wall clock only, as a board whose clock
is wrong (no RTC, NTP not yet synced) would see it; tests set it to play a robot
whose clock is an hour behind, and change it to play the NTP step that fixes it.
Control time never moves with it.
"""

from __future__ import annotations

import time


class Clock:
    """Monotonic and wall time, both accelerated by ``speedup`` from ``origin``."""

    def __init__(
        self, speedup: float = 1.0, origin: float | None = None, wall_offset: float = 0.0
    ) -> None:
        if not speedup > 0:
            raise ValueError(f"speedup must be positive, got {speedup}")
        self.speedup = float(speedup)
        self.wall_offset = float(wall_offset)
        wall, mono = time.time(), time.monotonic()
        self.origin_wall = wall if origin is None else float(origin)
        # the monotonic instant that corresponds to origin_wall on this machine
        self.origin_mono = mono - (wall - self.origin_wall)

    def monotonic(self) -> float:
        """Control time (s): never jumps; S× real time since the origin."""
        return self.origin_mono + self.speedup * (time.monotonic() - self.origin_mono)

    def wall(self) -> float:
        """Log time (s since the epoch): S× real time since the origin, plus ``wall_offset``."""
        return self.origin_wall + self.speedup * (time.time() - self.origin_wall) + self.wall_offset

    def sleep(self, dt: float) -> None:
        if dt > 0:
            time.sleep(dt / self.speedup)

    def at_real_wall(self, stamp: float) -> tuple[float, float]:
        """(monotonic, wall) clock times of an event stamped ``stamp`` on the real wall clock
        (e.g. a kernel receive timestamp)."""
        now_real = time.time()
        ago = max(0.0, now_real - stamp) * self.speedup
        return self.monotonic() - ago, self.wall() - ago


class ManualClock(Clock):
    """A clock that moves only when told (tests, offline simulation)."""

    def __init__(self, start: float = 0.0, wall_start: float = 1.7e9) -> None:
        self.speedup = 1.0
        # wall_offset (the Clock attribute) is the whole wall-minus-monotonic offset here
        self.t = float(start)
        self.wall_offset = float(wall_start) - float(start)
        self.origin_mono = float(start)
        self.origin_wall = float(wall_start)

    def monotonic(self) -> float:
        return self.t

    def wall(self) -> float:
        return self.t + self.wall_offset

    def sleep(self, dt: float) -> None:
        if dt > 0:
            self.t += dt

    def at_real_wall(self, stamp: float) -> tuple[float, float]:
        return self.t, self.wall()  # no real time here: the event is "now"

    def advance(self, dt: float) -> None:
        self.t += dt
