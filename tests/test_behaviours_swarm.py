"""The mock swarm runs any behaviour by name (``marabunta swarm --behaviour NAME``), checked
from the robots' own logs: marching ends polarised and together, go_to reaches its target.

The figures are computed here from the tick records (x, y, heading, commanded speed), by
the definitions, not by the code under test: polarisation is |(1/N) Σ_i (cos θ_i, sin θ_i)|,
cohesion the largest distance of a robot to the swarm's centroid.  The outcomes do not
depend on the machine's speed (a busy machine's skipped ticks only slow the control), so
this module is not in the real-time group; the run's validity is reported, not required.
"""

from __future__ import annotations

import gzip
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.slow

COHESION_BOUND = 1.5
"""m: docs/behaviours.md's bound on marching's largest distance to the centroid (11 robots
started in a 1.3 m square, spread radius 0.35 m)."""


def ticks(log_dir: Path) -> dict[int, dict[str, object]]:
    """Every robot's header and ticks (t, x, y, heading, speed) from its JSONL segments."""
    out: dict[int, dict[str, object]] = {}
    for path in sorted(log_dir.glob("robot-*.jsonl*")):
        rid = int(path.name.split("-")[1].split(".")[0])
        opener = gzip.open if path.suffix == ".gz" else open
        with opener(path, "rt") as f:
            records = [json.loads(line) for line in f if line.strip()]
        robot = out.setdefault(rid, {"header": None, "ticks": []})
        for r in records:
            if r["type"] == "header" and robot["header"] is None:
                robot["header"] = r
            elif r["type"] == "tick":
                robot["ticks"].append((r["t"], r["x"], r["y"], r["heading"], r["speed"]))  # type: ignore[union-attr]
    return out


def swarm(tmp: Path, *args: str) -> tuple[dict, dict[int, dict[str, object]]]:
    proc = subprocess.run(
        [sys.executable, "-m", "marabunta", "swarm", "--json", "--out", str(tmp), *args],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode in (0, 3), proc.stderr  # 3: ran, but not valid (reported)
    result = json.loads(proc.stdout)
    if not result["valid"]:
        print(f"run not valid (figures below still what the robots did): {result['problems']}")
    return result, ticks(Path(result["logs"]))


def at(track: np.ndarray, t: float) -> np.ndarray:
    """The robot's last tick at or before ``t``."""
    return track[max(0, int(np.searchsorted(track[:, 0], t, side="right")) - 1)]


@pytest.fixture(scope="module")
def marching(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, dict]:
    out = tmp_path_factory.mktemp("marching")
    return swarm(
        out, "--behaviour", "marching", "--robots", "11", "--duration", "120",
        "--speedup", "20", "--workers", "1",
    )  # fmt: skip


def test_marching_ends_polarised_and_cohesive(marching: tuple[dict, dict]) -> None:
    result, robots = marching
    assert result["behaviour"] == "marching" and result["robots"] == 11
    assert "H_i" not in result and "H2" not in result  # no leader: no collective response
    tracks = {rid: np.array(r["ticks"]) for rid, r in robots.items()}
    assert sorted(tracks) == list(range(11))
    end = min(tr[-1, 0] for tr in tracks.values())
    assert end > 115.0
    start_pol = abs(np.mean([np.exp(1j * tr[0, 3]) for tr in tracks.values()]))
    assert start_pol < 0.5  # the seeded random headings start far from aligned
    polar, spread = [], []
    for t in np.arange(2 * end / 3, end, 1.0):  # the last third, every second
        poses = np.array([at(tr, t) for tr in tracks.values()])
        unit = np.exp(1j * poses[:, 3])
        polar.append(abs(unit.mean()))
        centre = poses[:, 1:3].mean(axis=0)
        spread.append(float(np.max(np.hypot(*(poses[:, 1:3] - centre).T))))
    assert min(polar) > 0.9, polar
    assert max(spread) < COHESION_BOUND, spread
    # and the swarm marched: its centroid moved well away from the origin, at cruise speed
    first = np.array([at(tr, 0.0)[1:3] for tr in tracks.values()]).mean(axis=0)
    last = np.array([at(tr, end)[1:3] for tr in tracks.values()]).mean(axis=0)
    assert np.hypot(*(last - first)) > 0.5 * 0.05 * end  # half the cruise speed's way, at least


def test_marching_robots_ran_it_without_a_leader(marching: tuple[dict, dict]) -> None:
    _result, robots = marching
    for rid, r in robots.items():
        header = r["header"]
        assert header["role"] == "follower", rid  # type: ignore[index]
        assert header["behaviour"]["name"] == "marching"  # type: ignore[index]
        assert header["behaviour"]["settings"]["w_spread"] == 2.0  # type: ignore[index]
    # started close together around the origin (a 1.3 m square)
    starts = np.array([r["ticks"][0][1:3] for r in robots.values()])  # type: ignore[index]
    assert np.all(np.abs(starts) <= 0.5 * 0.4 * math.sqrt(11) + 0.01)


def test_go_to_reaches_its_target(tmp_path: Path) -> None:
    tol = 0.1
    result, robots = swarm(
        tmp_path, "--behaviour", "go_to", "--robots", "3", "--duration", "40", "--speedup", "20",
        "--behaviour-setting", "x=1.0", "--behaviour-setting", "y=0.5",
        "--behaviour-setting", "speed=0.1", "--behaviour-setting", f"tolerance={tol}",
    )  # fmt: skip
    assert result["behaviour_settings"] == {"x": 1.0, "y": 0.5, "speed": 0.1, "tolerance": tol}
    for rid, r in robots.items():
        tr = np.array(r["ticks"])
        dist = np.hypot(tr[:, 1] - 1.0, tr[:, 2] - 0.5)
        assert dist[0] > 0.5, rid  # it had somewhere to go
        moving = np.nonzero(tr[:, 4] > 0)[0]
        assert len(moving), rid
        stopped = moving[-1] + 1  # the first tick after the last one that moved
        assert stopped < len(tr), f"robot {rid} never stopped"
        assert np.all(tr[stopped:, 4] == 0.0)  # stopped for good: arrived
        assert dist[stopped] <= tol, (rid, dist[stopped])  # where the step said "arrived"
        assert dist[-1] <= tol + 0.01, (rid, dist[-1])  # and stayed (wheel noise only)
