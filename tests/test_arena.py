"""Arenas: the file's validation, ray casting, clearance and free area against hand-computed
values; the sim body's sonars and physics in a known arena; the motion metrics on
hand-made logs."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from conftest import base_config, run_cli

from marabunta import config
from marabunta.arena import (
    EBOT_RADIUS,
    RANGE_MAX,
    RANGE_MIN,
    SONAR_BEARINGS,
    SONAR_OFFSET,
    from_mapping,
    load_arena,
)
from marabunta.body.sim import SimBody, SimOptions
from marabunta.errors import ConfigError
from marabunta.lab.analysis import metrics
from marabunta.lab.analysis.experiment import load_run

#: a 10 x 6 m room with a post of radius 1 at (5, 3), a thin wall x = 2 from y = 0 to 2 and
#: a 1 m square block from (7, 4) to (8, 5)
ROOM = {
    "bounds": [0, 0, 10, 6],
    "obstacles": [
        {"point": [5, 3], "radius": 1.0},
        {"segment": [[2, 0], [2, 2]]},
        {"polygon": [[7, 4], [8, 4], [8, 5], [7, 5]]},
    ],
}


@pytest.fixture
def room():
    return from_mapping(ROOM, "room.yaml")


# -- ray casting, clearance, free area ---------------------------------------------------
def test_rays_hit_walls_posts_and_polygon_edges_at_hand_computed_distances(room) -> None:
    east, north, west, south = 0.0, math.pi / 2, math.pi, -math.pi / 2
    # from (1, 3): the post's near side x = 4 is 3 m east; the walls x = 0, y = 6, y = 0
    assert room.cast(1, 3, [east, west, north, south]) == pytest.approx([3, 1, 3, 3])
    # from (1, 1) east: the thin wall x = 2 (it spans y 0..2) 1 m away
    assert room.cast(1, 1, [east])[0] == pytest.approx(1.0)
    # from (7.5, 3) north: the block's lower edge y = 4, 1 m away
    assert room.cast(7.5, 3, [north])[0] == pytest.approx(1.0)
    # at 45° from (5, 0.5): the line y = x - 4.5 passes the post's centre (5, 3) at
    # |5 - 3 - 4.5| / √2 = 1.77 > 1, a miss, and passes under the block (y = 2.5 to 3.5 for
    # x = 7 to 8): it ends on the east wall x = 10 at y = 5.5, 5·√2 away
    assert room.cast(5, 0.5, [math.pi / 4])[0] == pytest.approx(5 * math.sqrt(2))
    # a ray at 20° off a post 2.5 m ahead (it passes the centre at 2.5 sin 20° = 0.86 < 1):
    # from (2.5, 3) the post (5, 3) r = 1 is hit where (t cos 20° - 2.5)² + (t sin 20°)² = 1
    a = math.radians(20)
    b = 2.5 * math.cos(a)
    t = b - math.sqrt(b * b - (2.5**2 - 1))
    assert room.cast(2.5, 3, [a])[0] == pytest.approx(t)
    # an arena with no walls in the way: nothing to hit from outside, pointing away
    assert room.cast(11, 3, [east])[0] == math.inf


def test_clearance_is_the_distance_to_the_nearest_surface_negative_inside(room) -> None:
    assert room.clearance(1, 3) == pytest.approx(1.0)  # the wall x = 0
    assert room.clearance(5, 4.5) == pytest.approx(0.5)  # the post's rim (the wall y = 6: 1.5)
    assert room.clearance(5, 3.5) == pytest.approx(-0.5)  # inside the post
    assert room.clearance(7.5, 4.5) == pytest.approx(-0.5)  # inside the block
    assert room.clearance(2.3, 2.4) == pytest.approx(0.5)  # the thin wall's end (2, 2)
    assert room.clearance(11, 3) == pytest.approx(-1.0)  # outside the bounds
    assert room.overlaps(1.07, 3, EBOT_RADIUS) is False  # 1.07 from the wall x = 0
    assert room.overlaps(1.95, 1.0, EBOT_RADIUS) is True  # 0.05 from the thin wall x = 2
    rng = np.random.default_rng(3)
    xs, ys = rng.uniform(-1, 11, 500), rng.uniform(-1, 7, 500)
    # the plain-float clearance and the vectorised one agree everywhere
    assert room.distance(xs, ys) == pytest.approx(
        [room.clearance(x, y) for x, y in zip(xs, ys, strict=True)]
    )


def test_free_area_is_the_floor_less_the_solids(room) -> None:
    # 60 m² less the post (π) and the block (1); the thin wall has no area
    assert room.free_area(0.01) == pytest.approx(60 - math.pi - 1, rel=2e-3)


def test_start_positions_are_clear_of_the_arena_and_of_each_other(room) -> None:
    # 40 robots in a 3.5 x 1.5 m start region: drawn at random, about 20 pairs would be
    # closer than 2r + gap
    corner = from_mapping({**ROOM, "start": [6.0, 0.3, 9.5, 1.8]}, "room.yaml")
    spots = corner.place(40, seed=1)
    assert len(spots) == 40
    for i, (x, y) in enumerate(spots):
        assert 6.0 <= x <= 9.5 and 0.3 <= y <= 1.8
        assert room.clearance(x, y) >= EBOT_RADIUS + 0.05
        for a, b in spots[:i]:
            assert math.hypot(x - a, y - b) >= 2 * EBOT_RADIUS + 0.05
    with pytest.raises(ConfigError, match=r"room\.yaml: start: has no room for 2000 robots"):
        room.place(2000, seed=1)


# -- the file's validation -----------------------------------------------------------------
BAD = {
    "no-bounds": ({"obstacles": []}, "bounds: is required"),
    "flat-bounds": ({"bounds": [0, 0, 0, 5]}, r"bounds: must have xmax > xmin"),
    "unknown-key": ({"bounds": [0, 0, 1, 1], "walls": []}, "walls: unknown key"),
    "nan": ({}, r"bounds\[2\]: must be a finite number"),
    "no-radius": (
        {"bounds": [0, 0, 5, 5], "obstacles": [{"point": [1, 1]}]},
        r"obstacles\[0\]\.radius: is required",
    ),
    "negative-radius": (
        {"bounds": [0, 0, 5, 5], "obstacles": [{"point": [1, 1], "radius": -1}]},
        r"obstacles\[0\]\.radius: must be positive",
    ),
    "two-kinds": (
        {"bounds": [0, 0, 5, 5], "obstacles": [{"point": [1, 1], "segment": [[0, 0], [1, 1]]}]},
        r"obstacles\[0\]: must have exactly one of",
    ),
    "flat-polygon": (
        {"bounds": [0, 0, 5, 5], "obstacles": [{"polygon": [[0, 0], [1, 1], [2, 2]]}]},
        r"obstacles\[0\]\.polygon: must enclose an area",
    ),
    "bad-corner": (
        {"bounds": [0, 0, 5, 5], "obstacles": [{"polygon": [[0, 0], [1, 0], "x"]}]},
        r"obstacles\[0\]\.polygon\[2\]: must be a point",
    ),
    "start-outside": ({"bounds": [0, 0, 5, 5], "start": [4, 4, 6, 6]}, "start: must lie inside"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_a_bad_arena_file_is_one_error_naming_the_file_and_the_key(case, tmp_path: Path) -> None:
    data, message = BAD[case]
    path = tmp_path / "arena.yaml"
    path.write_text("bounds: [0, 0, .nan, 1]\n" if case == "nan" else yaml.safe_dump(data))
    with pytest.raises(ConfigError, match=message) as err:
        load_arena(path)
    assert str(err.value).startswith(f"{path}: ") and "\n" not in str(err.value)


def test_swarm_with_a_bad_arena_file_says_so_in_one_line_before_starting(tmp_path: Path) -> None:
    arena = tmp_path / "arena.yaml"
    arena.write_text("bounds: [0, 0, 5, 5]\nobstacles:\n  - point: [1, 1]\n    radius: 0\n")
    proc = run_cli("swarm", "--robots", "3", "--arena", str(arena), "--out", str(tmp_path / "o"))
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert lines == [f"marabunta: error: {arena}: obstacles[0].radius: must be positive, got 0.0"]
    assert not (tmp_path / "o" / "configs").exists()  # nothing started
    missing = run_cli("swarm", "--arena", str(tmp_path / "nope.yaml"), "--out", str(tmp_path))
    assert missing.returncode == 2 and "nope.yaml: cannot read the arena file" in missing.stderr


def test_a_config_names_its_arena_relative_to_its_own_folder(tmp_path: Path, write_config) -> None:
    (tmp_path / "maps").mkdir()
    (tmp_path / "maps" / "room.yaml").write_text(yaml.safe_dump(ROOM))
    cfg = base_config(body={"backend": "sim", "settings": {"arena": "maps/room.yaml"}})
    opts = config.load(write_config(cfg)).body_options
    assert isinstance(opts, SimOptions) and opts.arena == str(tmp_path / "maps" / "room.yaml")
    inside = base_config(
        body={"backend": "sim", "settings": {"arena": "maps/room.yaml", "x": 5.0, "y": 3.0}}
    )
    with pytest.raises(ConfigError, match=r"body\.settings\.x: puts the robot .* inside"):
        config.load(write_config(inside, "inside.yaml"))
    (tmp_path / "maps" / "bad.yaml").write_text("bounds: [0, 0, 1]\n")
    bad = base_config(body={"backend": "sim", "settings": {"arena": "maps/bad.yaml"}})
    with pytest.raises(ConfigError, match=r"body\.settings\.arena: .*bad\.yaml: bounds: must be"):
        config.load(write_config(bad, "bad.yaml"))


# -- the sim body in an arena ----------------------------------------------------------------
def sim(tmp_path: Path, arena: dict, **settings) -> tuple[SimBody, list[float]]:
    path = tmp_path / "arena.yaml"
    path.write_text(yaml.safe_dump(arena))
    now = [0.0]
    opts = SimOptions(arena=str(path), **{"wheel_noise": 0.0, **settings})
    opts.check()
    return SimBody(1, opts, clock=lambda: now[0]), now


def test_sim_sonars_read_the_arena_at_the_ebot_bearings_within_the_kept_range(tmp_path) -> None:
    # a 3 x 2 m room, a post r = 0.2 at (1.6, 1.0); the robot at (1, 0.6) facing east
    arena = {"bounds": [0, 0, 3, 2], "obstacles": [{"point": [1.6, 1.0], "radius": 0.2}]}
    b, _ = sim(tmp_path, arena, x=1.0, y=0.6, heading=0.0, range_noise=0.0)
    got = {round(math.degrees(r.bearing)): r.distance for r in b.ranges()}
    r = SONAR_OFFSET
    s2 = math.sqrt(2)
    # right: wall y = 0 from the mount at y = 0.6 - r; back: x = 0 from x = 1 - r; front:
    # x = 3 from 1 + r is 1.95 m, left: y = 2 from 0.6 + r is 1.35 m: beyond 1.0, no reading.
    # Front right (-45°) from (1 + r/√2, 0.6 - r/√2) down to y = 0: (0.6 - r/√2)·√2.
    # Front left (45°): the ray's points are (1 + u, 0.6 + u) with u = (t + r)/√2; on the
    # post where (u - 0.6)² + (u - 0.4)² = 0.2², u² - u + 0.24 = 0, u = 0.4: t = 0.4·√2 - r
    front_right = (0.6 - r / s2) * s2
    front_left = 0.4 * s2 - r
    assert set(got) == {-90, -45, 45, 180}, got
    assert got[-90] == pytest.approx(0.6 - r)
    assert got[-45] == pytest.approx(front_right)
    assert got[45] == pytest.approx(front_left)
    assert got[180] == pytest.approx(1.0 - r)
    assert all(RANGE_MIN <= d <= RANGE_MAX for d in got.values())
    # close to a wall: a reading under 0.15 m is no reading; noise is seeded
    near, _ = sim(tmp_path, arena, x=0.18, y=1.0, heading=0.0, range_noise=0.0)
    seen = {round(math.degrees(r.bearing)): r.distance for r in near.ranges()}
    assert 180 not in seen  # the wall x = 0 is 0.13 m from the back sonar
    assert seen[-90] == pytest.approx(1.0 - r) and seen[90] == pytest.approx(1.0 - r)
    noisy, _ = sim(tmp_path, arena, x=1.0, y=0.6, heading=0.0, seed=5)
    again, _ = sim(tmp_path, arena, x=1.0, y=0.6, heading=0.0, seed=5)
    a, b2 = noisy.ranges(), again.ranges()
    assert a == b2 and a != b.ranges()
    assert all(abs(x.distance - got[round(math.degrees(x.bearing))]) < 0.03 for x in a)
    assert [round(math.degrees(x)) for x in SONAR_BEARINGS] == [-90, -45, 0, 45, 90, 180]


def test_a_robot_driven_into_a_wall_stops_at_contact_and_counts_one_collision(tmp_path) -> None:
    b, now = sim(tmp_path, {"bounds": [0, 0, 2, 2]}, x=1.0, y=1.0, heading=0.0)
    b.command(0.0, 0.3)
    for _ in range(100):  # 10 s at 0.3 m/s: it would be 3 m further without the wall
        now[0] += 0.1
        p = b.pose()
    # it stops at contact: its edge within one sub-step's travel (0.3 · 0.01 m) of x = 2
    assert 2.0 - EBOT_RADIUS - 0.003 <= p.x <= 2.0 - EBOT_RADIUS
    assert b.stats["collisions"] == 1
    b.command(math.pi, 0.3)  # back off, then in again: a second collision
    for _ in range(30):
        now[0] += 0.1
        b.pose()
    assert b.stats["collisions"] == 1
    b.command(0.0, 0.3)
    for _ in range(60):
        now[0] += 0.1
        p = b.pose()
    assert b.stats["collisions"] == 2
    assert p.x <= 2.0 - EBOT_RADIUS


def test_a_robot_never_passes_through_a_thin_wall_or_a_post(tmp_path) -> None:
    arena = {
        "bounds": [0, 0, 6, 6],
        "obstacles": [{"segment": [[3, 1], [3, 5]]}, {"point": [1.5, 5.0], "radius": 0.3}],
    }
    for tick in (0.1, 0.37, 1.3):  # however far one tick integrates (10 to 130 sub-steps)
        wall, now = sim(tmp_path, arena, x=1.0, y=3.0, heading=0.0, wheel_noise=0.02, seed=4)
        wall.command(0.0, 0.3)
        for _ in range(round(20 / tick)):
            now[0] += tick
            assert wall.pose().x <= 3.0 - EBOT_RADIUS + 1e-9, tick
        assert wall.stats["collisions"] >= 1
    post, now = sim(tmp_path, arena, x=1.5, y=3.0, heading=90.0)
    post.command(math.pi / 2, 0.3)
    for _ in range(200):
        now[0] += 0.1
        p = post.pose()
        assert math.hypot(p.x - 1.5, p.y - 5.0) >= 0.3 + EBOT_RADIUS - 1e-9
    assert p.y == pytest.approx(5.0 - 0.3 - EBOT_RADIUS, abs=0.004)
    assert post.stats["collisions"] == 1
    free, _ = sim(tmp_path, arena, x=1.0, y=3.0)
    assert SimBody(2, SimOptions(), clock=lambda: 0.0).ranges() == ()  # no arena, no sonars
    assert free.ranges()  # the wall x = 0 is 0.95 m behind


# -- metrics on hand-made logs -------------------------------------------------------------
def write_log(
    folder: Path,
    rid: int,
    ticks: list[tuple[float, float, float, float]],
    role: str = "follower",
    body: dict | None = None,
    footer: dict | None = None,
    behaviour: str | None = None,
) -> None:
    cfg: dict[str, Any] = {"leader": {"frequency": 0.05}, "control": {"period": 0.1}}
    if body is not None:
        cfg["body"] = body
    if behaviour is not None:
        cfg["behaviour"] = {"name": behaviour}
    lines = [
        {
            "type": "header",
            "robot_id": rid,
            "role": role,
            "run_id": "hand",
            "config": cfg,
            "period": 0.1,
        }
    ]
    for t, x, y, h in ticks:
        lines.append({"type": "tick", "t_wall": t, "heading": h, "x": x, "y": y})
    lines.append({"type": "footer", **(footer or {})})
    (folder / f"robot-{rid}.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines))


def test_polarisation_of_known_headings(tmp_path: Path) -> None:
    ts = np.arange(0.0, 30.01, 0.1)
    # the leader east, robot 1 north, robot 2 east: |(2, 1)/3| = √5/3 all along, and at
    # the end robot 2 turns west for the last third (from t = 20): |(0, 1)/3| = 1/3
    write_log(tmp_path, 0, [(t, 0, 0, 0.0) for t in ts], role="leader")
    write_log(tmp_path, 1, [(t, 0, 0, math.pi / 2) for t in ts])
    write_log(tmp_path, 2, [(t, 0, 0, 0.0 if t < 19.95 else math.pi) for t in ts])
    m = metrics.compute(load_run(tmp_path))
    assert m["polarisation"]["end"] == pytest.approx(1 / 3, abs=1e-6)
    assert m["polarisation"]["last_third"] == pytest.approx(1 / 3, abs=0.02)
    assert metrics.polarisation(np.array([[0.0], [math.pi / 2], [0.0]]))[0] == pytest.approx(
        math.sqrt(5) / 3
    )
    assert "collisions" not in m and "coverage" not in m  # no arena, not area coverage


def test_coverage_of_one_robot_in_a_big_arena_is_a_unit_disc_over_the_free_area(tmp_path) -> None:
    big = from_mapping({"bounds": [0, 0, 20, 20], "obstacles": [{"point": [15, 15], "radius": 2}]})
    free = 400 - math.pi * 4
    assert metrics.coverage(big, np.array([5.0]), np.array([5.0])) == pytest.approx(
        math.pi * RANGE_MAX**2 / free, rel=0.01
    )
    # two robots 1 m apart: two unit discs less their lens, 2·acos(d/2) - (d/2)·√(4 - d²)
    lens = 2 * math.acos(0.5) - 0.5 * math.sqrt(3)
    union = 2 * math.pi - lens
    got = metrics.coverage(big, np.array([5.0, 6.0]), np.array([5.0, 5.0]))
    assert got == pytest.approx(union / free, rel=0.01)


def test_arena_metrics_from_logs_and_the_bodies_counts(tmp_path: Path) -> None:
    room = tmp_path / "room.yaml"
    room.write_text(yaml.safe_dump({**ROOM, "goal": [8, 0, 10, 6]}))
    body = {"backend": "sim", "settings": {"arena": str(room)}}
    ts = np.arange(0.0, 10.01, 0.1)
    # the leader parked at (1, 3) (clearance 1 - r), robot 1 along y = 4.7 from x = 1.5 at
    # 0.4 m/s past robot 2 parked at (3, 4.7): one contact (closer than 2r for t in 3.4..4.1),
    # robot 1 then in the goal (x = 9 at the end)
    write_log(
        tmp_path, 0, [(t, 1.0, 3.0, 0.0) for t in ts], "leader", body, {"body": {"collisions": 2}}
    )
    write_log(
        tmp_path,
        1,
        [(t, 1.5 + 0.4 * t + 3.54 * (t > 9.95), 4.7, 0.0) for t in ts],
        body=body,
        footer={"body": {"collisions": 1}},
        behaviour="area_coverage",
    )
    write_log(tmp_path, 2, [(t, 3.0, 4.7, 0.0) for t in ts], body=body, footer={"body": {}})
    run = load_run(tmp_path)
    m = metrics.compute(run, metrics.run_arena(run))
    assert m["behaviour"] == "area_coverage"
    assert m["collisions"] == {"obstacle": 3, "robot": 1}
    # the closest any edge came: robot 1 passing (5, 4.7), 0.7 from the post's rim (robot 2
    # is 1.3 from the wall y = 6, the leader 1.0 from x = 0, robot 1 at the end 1.0 from x = 10)
    assert m["min_clearance"] == pytest.approx(0.7 - EBOT_RADIUS, abs=0.01)
    assert m["reached_goal"] == pytest.approx(1 / 3)
    assert 0 < m["coverage"] < 1


def test_robot_contacts_count_each_new_contact_once() -> None:
    # two robots meet (closer than 2r) twice, a third never
    x = np.array([[0, 0, 0, 0, 0, 0], [1, 0.1, 0.1, 1, 0.1, 1], [5, 5, 5, 5, 5, 5]], float)
    y = np.zeros_like(x)
    assert metrics.robot_contacts(x, y, EBOT_RADIUS) == 2


@pytest.mark.parametrize("name", ["march.yaml", "room.yaml", "hall.yaml"])
def test_shipped_example_arenas_hold_eleven_robots(name: str) -> None:
    path = Path(config.__file__).parent / "examples" / "arenas" / name
    arena = load_arena(path)
    spots = arena.place(11, seed=0)
    assert arena.start is not None and all(
        arena.start[0] <= x <= arena.start[2] and arena.start[1] <= y <= arena.start[3]
        for x, y in spots
    )
    assert (
        0
        < arena.free_area()
        < (arena.bounds[2] - arena.bounds[0]) * (arena.bounds[3] - arena.bounds[1])
    )
