"""The emulated eBot in an arena, through the real serial driver over a pty: its six sonar
channels read what the sim body's ray cast reads in the same pose, and it cannot drive
through a wall (one collision counted)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest
import yaml
from conftest import wait_for

from marabunta.arena import EBOT_RADIUS, SONAR_OFFSET
from marabunta.body import open_body
from marabunta.body.sim import SimBody, SimOptions
from marabunta.emulators.ebot import FirmwareHost, FirmwareOptions
from marabunta.runtime.clock import Clock

SPEEDUP = 4.0
#: a 3 x 2 m room with a post r = 0.2 at (1.6, 1.0), as test_arena's sonar case
ROOM = {"bounds": [0, 0, 3, 2], "obstacles": [{"point": [1.6, 1.0], "radius": 0.2}]}


@pytest.fixture
def room(tmp_path: Path) -> Path:
    path = tmp_path / "room.yaml"
    path.write_text(yaml.safe_dump(ROOM))
    return path


@pytest.fixture
def host():
    h = FirmwareHost(clock=Clock(SPEEDUP)).start()
    yield h
    h.stop()


def ebot(host, tmp_path: Path, room: Path, **pose):
    fw = FirmwareOptions(arena=str(room), range_noise=0.0, **pose)
    bot = host.add(fw, tmp_path / f"ebot-{len(host.robots)}")
    body = open_body("ebot", 2, {"port": bot.port, **pose}, host.clock.monotonic)
    return body, bot


def test_the_emulated_sonars_through_the_driver_read_what_the_sim_body_casts(
    host, tmp_path: Path, room: Path
) -> None:
    pose: dict[str, Any] = {"x": 1.0, "y": 0.6, "heading": 0.0}
    body, _bot = ebot(host, tmp_path, room, **pose)
    try:
        wait_for(lambda: body.sonar_mm() is not None, 20, "a stream sample")
        mm = body.sonar_mm()
        got = {round(math.degrees(r.bearing)): r.distance for r in body.ranges()}
    finally:
        body.close()
    r, s2 = SONAR_OFFSET, math.sqrt(2)
    # by hand (test_arena's case): right 0.6 - r, front right (0.6 - r/√2)·√2, front 1.95,
    # front left 0.4·√2 - r (the post), left 1.35, back 1 - r; in mm, to the nearest mm
    expected = [0.6 - r, (0.6 - r / s2) * s2, 2.0 - r, 0.4 * s2 - r, 1.4 - r, 1.0 - r]
    assert mm == pytest.approx([round(1000 * d) for d in expected], abs=0.5)
    sim = SimBody(2, SimOptions(arena=str(room), range_noise=0.0, **pose), clock=lambda: 0.0)
    cast = {round(math.degrees(x.bearing)): x.distance for x in sim.ranges()}
    assert set(got) == set(cast) == {-90, -45, 45, 180}  # the kept range: 0.15 .. 1.0 m
    for bearing, d in cast.items():
        assert got[bearing] == pytest.approx(d, abs=0.0006)  # the stream's whole mm


def test_the_emulated_ebot_stops_at_a_wall_and_counts_one_collision(
    host, tmp_path: Path, room: Path
) -> None:
    # 0.3 m from the wall x = 3, facing it, driven at 0.15 m/s for 8 s of clock time
    body, bot = ebot(host, tmp_path, room, x=2.6, y=1.6, heading=0.0)
    try:
        end = host.clock.monotonic() + 8.0
        while host.clock.monotonic() < end:
            body.command(0.0, 0.15)
            host.clock.sleep(0.1)
        truth = bot.truth()
        stats = bot.arena_stats()
    finally:
        body.close()
    # at contact: the edge within a sub-step's travel (0.3 m/s · 0.01 s) of the wall
    assert 3.0 - EBOT_RADIUS - 0.003 <= truth.x <= 3.0 - EBOT_RADIUS
    assert stats["collisions"] == 1
    assert 0.0 <= stats["min_clearance"] <= 0.003
