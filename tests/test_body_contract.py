"""The contract every body keeps, run against every registered body backend.

A body added to the registry must add a ``BODIES`` entry (a context manager
yielding an open body on an explicit clock, and a function advancing that
clock); ``test_every_registered_body_has_a_case`` fails until it does.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from marabunta.body import Body, registry
from marabunta.errors import BodyError, ConfigError
from marabunta.geometry import wrap
from marabunta.runtime.clock import Clock


class ManualClock:
    """A monotonic clock the test advances by hand (no sleeping)."""

    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


BodyCase = Callable[[], contextlib.AbstractContextManager[tuple[Body, Callable[[float], None]]]]


@contextlib.contextmanager
def sim_body() -> Iterator[tuple[Body, Callable[[float], None]]]:
    clock = ManualClock()
    body = registry.open_body("sim", 3, {"seed": 3, "wheel_noise": 0.0}, clock=clock)

    def advance(dt: float) -> None:
        clock.t += dt

    with body:
        yield body, advance


class SteppedClock(Clock):
    """Runs ``speedup`` times fast until :meth:`freeze`, then only moves when advanced:
    the eBot opens (handshake, gyro calibration) on moving time, then the contract runs
    the body, its driver and the emulated firmware in lock-step on explicit time."""

    def __init__(self, speedup: float) -> None:
        super().__init__(speedup)
        self.frozen: float | None = None

    def monotonic(self) -> float:
        return super().monotonic() if self.frozen is None else self.frozen

    def freeze(self) -> None:
        self.frozen = super().monotonic()


@contextlib.contextmanager
def ebot_body() -> Iterator[tuple[Body, Callable[[float], None]]]:
    """The real driver, localiser and PID against the emulated firmware on a pty."""
    from marabunta.emulators.ebot import FirmwareHost, FirmwareOptions

    clock = SteppedClock(speedup=10.0)
    with tempfile.TemporaryDirectory() as tmp, FirmwareHost(clock=clock) as host:
        bot = host.add(FirmwareOptions(x=5.0, y=5.0, heading=20.0, encoder_noise=1.0),
                       Path(tmp) / "ebot")  # fmt: skip
        settings = {"port": bot.port, "x": 5.0, "y": 5.0, "heading": 20.0, "stale_timeout": 30}
        body = registry.open_body("ebot", 3, settings, clock=clock.monotonic)
        clock.freeze()

        def advance(dt: float) -> None:
            assert clock.frozen is not None
            clock.frozen += dt
            host.wake()  # the firmware sends the line now due; the body acts on it
            # the firmware's lines are due every T_s from its stream's start: wait for the
            # last one due by now
            now, period = clock.frozen - bot.boot, bot.o.stream_period
            last = bot.stream_start + math.floor((now - bot.stream_start) / period + 1e-9) * period
            due = int(last * 1000) - 1
            end = time.monotonic() + 30.0
            while (body._last_t_ms or 0) < due:  # type: ignore[attr-defined]
                assert time.monotonic() < end, "no sample from the emulated eBot"
                time.sleep(0.001)

        with body:
            yield body, advance


BODIES: dict[str, BodyCase] = {"sim": sim_body, "ebot": ebot_body}
"""Body name -> a context manager yielding (an open body, advance(dt))."""


def test_every_registered_body_has_a_case() -> None:
    assert set(registry.names()) == set(BODIES)


@pytest.fixture(params=sorted(BODIES))
def body(request: pytest.FixtureRequest) -> Iterator[tuple[Body, Callable[[float], None]]]:
    with BODIES[request.param]() as case:
        yield case


def test_pose_is_finite_and_heading_wrapped(body: tuple[Body, Callable[[float], None]]) -> None:
    b, _ = body
    p = b.pose()
    assert all(math.isfinite(v) for v in (p.x, p.y, p.heading))
    assert -math.pi <= p.heading <= math.pi


def test_commanded_heading_is_reached(body: tuple[Body, Callable[[float], None]]) -> None:
    b, advance = body
    target = wrap(b.pose().heading + 1.5)  # a 86° turn
    for _ in range(100):  # 10 s at 10 Hz, as the runtime drives it
        b.command(target, 0.0)
        advance(0.1)
    assert abs(wrap(b.pose().heading - target)) < math.radians(5)


def test_speed_moves_the_body_along_its_heading(body: tuple[Body, Callable[[float], None]]) -> None:
    b, advance = body
    p0 = b.pose()
    for _ in range(50):
        b.command(p0.heading, 0.05)
        advance(0.1)
    p1 = b.pose()
    dx, dy = p1.x - p0.x, p1.y - p0.y
    assert math.hypot(dx, dy) > 0.1  # 5 s at 5 cm/s is 25 cm
    assert abs(wrap(math.atan2(dy, dx) - p0.heading)) < math.radians(15)


def test_stop_halts_and_close_is_idempotent(body: tuple[Body, Callable[[float], None]]) -> None:
    b, advance = body
    for _ in range(20):
        b.command(b.pose().heading, 0.05)
        advance(0.1)
    b.stop()
    advance(1.0)
    p0 = b.pose()
    advance(1.0)
    p1 = b.pose()
    assert math.hypot(p1.x - p0.x, p1.y - p0.y) < 0.005
    b.close()
    b.close()
    assert b.closed
    with pytest.raises(BodyError, match="closed"):
        b.command(0.0, 0.0)


@pytest.mark.parametrize("name", sorted(BODIES))
def test_options_are_frozen_dataclasses_and_unknown_keys_are_errors(name: str) -> None:
    cls = registry.options_class(name)
    assert dataclasses.is_dataclass(cls)
    params = getattr(cls, "__dataclass_params__", None)
    assert params is not None and params.frozen
    with pytest.raises(ConfigError, match=r"robot\.yaml: body\.settings\.no_such_key"):
        registry.open_body(name, 1, {"no_such_key": 1}, file="robot.yaml")
