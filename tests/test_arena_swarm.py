"""``marabunta swarm --arena``: robots placed in the free area, sensing and stopping at the
arena's obstacles, the motion metrics and pictures in the result."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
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
