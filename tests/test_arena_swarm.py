"""``marabunta swarm --arena``: robots placed in the free area, sensing and stopping at the
arena's obstacles, the motion metrics and pictures in the result."""

from __future__ import annotations

import gzip
import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import run_cli

from marabunta.arena import EBOT_RADIUS, from_mapping
from marabunta.lab.analysis.experiment import load_run
from marabunta.lab.fleet import collect

#: a 3 x 3 m room crowded with posts and a block: the heading-consensus robots (which do not
#: avoid anything) run into them within seconds
CROWDED = {
    "bounds": [0, 0, 3, 3],
    "start": [0.2, 0.2, 2.8, 2.8],
    "obstacles": [
        {"point": [1.0, 1.0], "radius": 0.25},
        {"point": [2.0, 2.0], "radius": 0.25},
        {"point": [1.0, 2.2], "radius": 0.2},
        {"segment": [[2.0, 0.3], [2.0, 1.2]]},
        {"polygon": [[2.3, 1.4], [2.8, 1.4], [2.8, 1.7], [2.3, 1.7]]},
    ],
}


def test_a_mock_swarm_in_an_arena_never_ends_up_inside_an_obstacle(tmp_path: Path) -> None:
    path = tmp_path / "crowded.yaml"
    path.write_text(yaml.safe_dump(CROWDED))
    out = tmp_path / "run"
    proc = run_cli(
        "swarm", "--robots", "5", "--k", "4", "--frequency", "0.1", "--periods", "3",
        "--settle", "2", "--speedup", "10", "--arena", str(path), "--out", str(out), "--json",
    )  # fmt: skip
    assert proc.returncode in (0, 3), proc.stderr
    result = json.loads(proc.stdout)
    arena = from_mapping(CROWDED)
    run = load_run(result["logs"])
    hits = 0
    starts = []
    for tr in run.tracks.values():
        # it started in the start region, clear of every obstacle, where the launcher put it
        settings = tr.header["config"]["body"]["settings"]
        assert settings["arena"] == str(path.resolve())
        assert arena.clearance(settings["x"], settings["y"]) >= EBOT_RADIUS + 0.05
        starts.append((settings["x"], settings["y"]))
        # no logged position (the sim body's true pose) overlaps a wall or an obstacle
        assert tr.x is not None and tr.y is not None
        assert np.min(arena.distance(tr.x, tr.y)) >= EBOT_RADIUS - 1e-6, tr.robot_id
        assert tr.footer is not None
        hits += tr.footer["body"]["collisions"]
    # and clear of one another
    for i, (x, y) in enumerate(starts):
        assert all(np.hypot(x - a, y - b) >= 2 * EBOT_RADIUS + 0.05 for a, b in starts[:i])
    m = result["metrics"]
    assert m["collisions"]["obstacle"] == hits
    assert hits >= 1  # 32 s at 0.05 m/s among these posts: someone runs into one
    assert m["min_clearance"] >= -1e-6
    assert 0.0 <= m["polarisation"]["last_third"] <= 1.0
    assert Path(result["trajectories"]).stat().st_size > 0
    assert Path(result["animation"]).read_bytes()[:6] == b"GIF89a"
    assert Path(result["animation"]).parent == Path(result["plot"]).parent
    # the collected report of the same logs (fleet collect's path) shows the same metrics
    logs = Path(result["logs"])
    an = collect.analyse(logs.parent, logs.name, collect.local_outcomes(logs.parent, logs.name))
    report = collect.write_report(an, tmp_path / "collected").read_text()
    assert "## Motion" in report and f"collisions: {hits} with obstacles" in report
    assert "![the run](run.gif)" in report
    saved = json.loads((tmp_path / "collected" / logs.name / "response.json").read_text())
    assert saved["metrics"]["collisions"] == m["collisions"]
    # and marabunta analyse's
    proc = run_cli("analyse", str(logs), "--omega0", "6.7", "--json", "--include-invalid")
    assert proc.returncode == 0, proc.stderr
    row = json.loads(proc.stdout)["runs"][0]
    assert row["metrics"]["min_clearance"] == m["min_clearance"]


# -- the example arenas' own commands, as their comments give them ----------------------

ARENAS = Path(__file__).resolve().parent.parent / "marabunta" / "examples" / "arenas"
ROBOT_RADIUS = 0.075
"""m: docs/arena.md's robot disc (half the eBot's 15 cm housing)."""


def documented_command(arena: Path) -> list[str]:
    """The ``marabunta swarm ...`` command in the arena file's comment, as arguments
    (from ``swarm`` on)."""
    lines = [line.lstrip("#").strip() for line in arena.read_text().splitlines()]
    first = next(i for i, line in enumerate(lines) if line.startswith("marabunta swarm"))
    words: list[str] = []
    for line in lines[first:]:
        words += line.rstrip("\\").split()
        if not line.endswith("\\"):
            break
    assert words[:2] == ["marabunta", "swarm"]
    return words[1:]


def robot_ticks(log_dir: Path) -> tuple[dict[int, np.ndarray], dict[int, dict]]:
    """Every robot's ticks as rows (t, x, y, heading) and its footer, read from its logs."""
    tracks: dict[int, list[tuple[float, float, float, float]]] = {}
    footers: dict[int, dict] = {}
    for path in sorted(log_dir.glob("robot-*.jsonl*")):
        rid = int(path.name.split("-")[1].split(".")[0])
        opener = gzip.open if path.suffix == ".gz" else open
        with opener(path, "rt") as f:
            for line in f:
                if not line.strip():
                    continue
                r = json.loads(line)
                if r["type"] == "tick":
                    tracks.setdefault(rid, []).append((r["t"], r["x"], r["y"], r["heading"]))
                elif r["type"] == "footer":
                    footers[rid] = r
    return {rid: np.array(rows) for rid, rows in tracks.items()}, footers


def sample(track: np.ndarray, t: float) -> np.ndarray:
    """The robot's last tick at or before ``t``."""
    return track[max(0, int(np.searchsorted(track[:, 0], t, side="right")) - 1)]


def documented_run(tmp: Path, arena: Path, *extra: str) -> tuple[dict, dict, dict]:
    """The arena's documented command, run faster (``extra``: --speedup, --workers, which
    change the wall-clock pace only); the run must be valid, so an overrun shows as one."""
    out = tmp / "run"
    args = [*documented_command(arena), "--out", str(out), "--json", *extra]
    proc = run_cli(*args, cwd=arena.parent.parent.parent.parent, timeout=600)
    assert proc.returncode in (0, 3), proc.stderr
    result = json.loads(proc.stdout)
    assert result["valid"], f"the run was not valid (no figure holds): {result['problems']}"
    tracks, footers = robot_ticks(Path(result["logs"]))
    return result, tracks, footers


def assert_marched_across(arena_file: Path, tracks: dict[int, np.ndarray]) -> None:
    """Every robot ends in the goal, never touched a post or a wall (from its logged
    poses, against the file's geometry), and the flock was polarised (above 0.9)
    throughout the last third."""
    arena = yaml.safe_load(arena_file.read_text())
    x0, y0, x1, y1 = arena["bounds"]
    gx0, gy0, gx1, gy1 = arena["goal"]
    posts = np.array([[*o["point"], o["radius"]] for o in arena["obstacles"]])
    assert len(tracks) == 11 and len(posts) == 3
    for rid, tr in tracks.items():
        x, y = tr[:, 1], tr[:, 2]
        assert x[0] < posts[:, 0].min() - 0.3, rid  # it started before every post
        to_posts = np.hypot(x[:, None] - posts[:, 0], y[:, None] - posts[:, 1]) - posts[:, 2]
        assert to_posts.min() > ROBOT_RADIUS, (rid, to_posts.min())
        to_walls = np.minimum.reduce([x - x0, x1 - x, y - y0, y1 - y])
        assert to_walls.min() > ROBOT_RADIUS, (rid, to_walls.min())
        assert gx0 <= x[-1] <= gx1 and gy0 <= y[-1] <= gy1, (rid, x[-1], y[-1])
    end = min(tr[-1, 0] for tr in tracks.values())
    assert end > 100.0
    polar = [
        abs(np.mean([np.exp(1j * sample(tr, t)[3]) for tr in tracks.values()]))
        for t in np.arange(2 * end / 3, end, 1.0)
    ]
    assert min(polar) > 0.9, polar


def test_marching_crosses_the_example_arena_of_posts(tmp_path: Path) -> None:
    arena = ARENAS / "march.yaml"
    args = documented_command(arena)
    assert "--behaviour-setting" not in args  # the behaviour's defaults, as a user gets them
    result, tracks, footers = documented_run(tmp_path, arena, "--speedup", "6", "--workers", "1")
    assert result["behaviour"] == "marching" and result["robots"] == 11
    assert_marched_across(arena, tracks)
    # the sim bodies' own count of contacts: none
    assert sorted(footers) == sorted(tracks)
    assert all(f["body"]["collisions"] == 0 for f in footers.values())


#: one post between a start and a goal, small enough for eBots emulated at x3 in a test:
#: the march.yaml crossing in miniature (5 robots, 60 s)
ONE_POST = {
    "bounds": [0, 0, 4, 3],
    "start": [0.3, 1.0, 0.9, 2.0],
    "goal": [2.3, 0, 4, 3],
    "obstacles": [{"point": [1.5, 1.5], "radius": 0.15}],
}


def test_marching_on_ebots_passes_a_post_through_the_real_driver(tmp_path: Path) -> None:
    path = tmp_path / "one-post.yaml"
    path.write_text(yaml.safe_dump(ONE_POST))
    out = tmp_path / "run"
    proc = run_cli(
        "swarm", "--behaviour", "marching", "--robots", "5", "--duration", "60",
        "--start", "aligned", "--body", "ebot", "--speedup", "3", "--arena", str(path),
        "--out", str(out), "--json", timeout=300,
    )  # fmt: skip
    assert proc.returncode in (0, 3), proc.stderr
    result = json.loads(proc.stdout)
    assert result["valid"], f"the run was not valid (no figure holds): {result['problems']}"
    tracks, _ = robot_ticks(Path(result["logs"]))
    assert len(tracks) == 5
    gx0, gy0, gx1, gy1 = ONE_POST["goal"]
    px = ONE_POST["obstacles"][0]["point"][0]
    for rid, tr in tracks.items():  # the localisers' estimates: in the goal at the end
        assert tr[0, 1] < px - 0.3 and gx0 <= tr[-1, 1] <= gx1 and gy0 <= tr[-1, 2] <= gy1, rid
    # the emulated firmware's true state: no contact, never nearer than the robot's radius
    manifest = json.loads((Path(result["logs"]) / "run.json").read_text())
    truth = manifest["body_truth"]
    assert sorted(truth) == [str(i) for i in range(5)]
    assert all(t["collisions"] == 0 for t in truth.values()), truth
    # the flock went past the post, not round it: polarised over the last third
    end = min(tr[-1, 0] for tr in tracks.values())
    polar = [
        abs(np.mean([np.exp(1j * sample(tr, t)[3]) for tr in tracks.values()]))
        for t in np.arange(2 * end / 3, end, 1.0)
    ]
    assert min(polar) > 0.9, polar


def test_area_coverage_covers_most_of_the_example_hall(tmp_path: Path) -> None:
    """The hall's documented command, the behaviour's defaults: eleven robots from one
    corner cover most of the hall's free area (within 1 m, the sonars' kept range, of some
    robot at the end), computed here on a grid from the logs and the file's geometry."""
    arena = ARENAS / "hall.yaml"
    args = documented_command(arena)
    assert "--behaviour-setting" not in args and args[args.index("--robots") + 1] == "11"
    result, tracks, footers = documented_run(tmp_path, arena, "--speedup", "4")
    assert result["behaviour"] == "area_coverage" and len(tracks) == 11
    geometry = yaml.safe_load(arena.read_text())
    x0, y0, x1, y1 = geometry["bounds"]
    gx, gy = np.meshgrid(np.arange(x0, x1, 0.02) + 0.01, np.arange(y0, y1, 0.02) + 0.01)
    free = np.ones_like(gx, dtype=bool)
    for o in geometry["obstacles"]:  # the hall's obstacles are pillars (discs)
        (px, py), r = o["point"], o["radius"]
        free &= np.hypot(gx - px, gy - py) > r
    ends = np.array([tr[-1, 1:3] for tr in tracks.values()])
    near = np.min(np.hypot(gx[..., None] - ends[:, 0], gy[..., None] - ends[:, 1]), axis=-1)
    coverage = float(np.sum(free & (near <= 1.0)) / np.sum(free))
    assert coverage > 0.75, coverage  # docs/arena.md: most of it (84-90 % measured)
    assert result["metrics"]["coverage"] == pytest.approx(coverage, abs=0.02)
    assert all(f["body"]["collisions"] == 0 for f in footers.values())
