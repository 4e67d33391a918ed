"""A mock swarm whose leader follows a schedule: its window, its leader, its prediction."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from conftest import run_cli

from marabunta.logs.jsonl import read_records
from marabunta.logs.segments import find_logs

pytestmark = pytest.mark.slow

SETTLE = 3.0
STEPS = [(0.05, 10.0), (0.2, 5.0)]


def hand_turns(t: float) -> float:
    """The leader's turns: 0.05 Hz through the settle and step one, then 0.2 Hz (held)."""
    if t <= SETTLE + 10.0:
        return 0.05 * t
    return 0.05 * (SETTLE + 10.0) + 0.2 * (t - SETTLE - 10.0)


@pytest.fixture(scope="module")
def scheduled_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, Path]:
    out = tmp_path_factory.mktemp("schedule")
    proc = run_cli(
        "swarm", "--robots", "5", "--k", "2", "--schedule", "0.05:10,0.2:5",
        "--settle", str(SETTLE), "--start", "aligned", "--speedup", "5", "--json",
        "--out", str(out),
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads(proc.stdout), out


def records(result: dict, rid: int) -> list[dict]:
    (path,) = [p for p in find_logs(Path(result["logs"])) if f"robot-{rid}." in p.name]
    return list(read_records(path))


def test_the_window_is_the_whole_schedule_after_the_settle(scheduled_run) -> None:
    result, _ = scheduled_run
    manifest = json.loads((Path(result["logs"]) / "run.json").read_text())
    w = manifest["window"]
    assert w["t_end"] - w["t_start"] == pytest.approx(15.0, abs=1e-6)
    assert w["t_start"] - manifest["clock_origin_wall"] == pytest.approx(SETTLE, abs=1e-6)
    assert result["window"]["periods"] == pytest.approx(0.05 * 10 + 0.2 * 5, abs=1e-6)
    assert [(s["frequency_hz"], s["duration"]) for s in result["steps"]] == STEPS


def test_the_leader_turns_as_the_schedule_says_and_its_header_says_so(scheduled_run) -> None:
    result, _ = scheduled_run
    recs = records(result, 0)
    header = next(r for r in recs if r["type"] == "header")
    leader = header["config"]["leader"]
    assert leader["schedule"] == [
        {"frequency": 0.05, "duration": SETTLE},
        {"frequency": 0.05, "duration": 10.0},
        {"frequency": 0.2, "duration": 5.0},
    ]
    assert leader["schedule_end"] == "hold" and leader.get("frequency") is None
    ticks = [r for r in recs if r["type"] == "tick"]
    assert ticks[-1]["t"] > SETTLE + 14.0  # the whole schedule ran
    worst = max(
        abs(math.remainder(r["target"] - 2.0 * math.pi * hand_turns(r["t"]), 2.0 * math.pi))
        for r in ticks
    )
    assert worst < 1e-5  # the log's 6 decimals


def test_each_steps_h2n_is_the_paper_metric_over_that_step(scheduled_run) -> None:
    """H²/N of the fast step, recomputed from the tick records by the paper's definition."""
    result, _ = scheduled_run
    manifest = json.loads((Path(result["logs"]) / "run.json").read_text())
    origin = manifest["clock_origin_wall"]
    lead = [r for r in records(result, 0) if r["type"] == "tick"]
    lt = np.array([r["t_wall"] for r in lead])
    lh = np.unwrap([r["heading"] for r in lead])
    a, b = origin + SETTLE + 10.0, origin + SETTLE + 15.0
    hs = []
    for rid in range(1, 5):
        ticks = [r for r in records(result, rid) if r["type"] == "tick"]
        t = np.array([r["t_wall"] for r in ticks])
        h = np.unwrap([r["heading"] for r in ticks])
        sel = (t >= a) & (t <= b)
        c = np.cos(h[sel] - np.interp(t[sel], lt, lh))
        hs.append(np.trapezoid(c, t[sel]) / (t[sel][-1] - t[sel][0]))
    assert result["steps"][1]["H2_over_N"] == pytest.approx(sum(x * x for x in hs) / 4, abs=1e-9)


def test_the_prediction_is_printed_beside_the_measurement_and_agrees(scheduled_run) -> None:
    """The sim body's ω0 as the 11-robot grid fitted it (docs/benchmarks.md: 6.49 rad/s,
    the one table the adaptive band table also uses); the phase-locking model with its
    switch transients (docs/schedule.md: the mock swarm within 0.05 of it)."""
    result, _ = scheduled_run
    pred = result["predicted"]
    assert pred["omega0"] == pytest.approx(6.49)
    assert result["H2_over_N"] == pytest.approx(pred["H2_over_N"], abs=0.05)
    assert result["H2_over_N_steps"] == pytest.approx(pred["H2_over_N_steps"], abs=0.05)
