"""``marabunta swarm --k adaptive``: 11 robots over real loopback UDP with per-sender groups,
on a leader at a fixed fast frequency, as a user runs it (accelerated)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import run_cli

from marabunta.lab.analysis.experiment import load_run
from marabunta.logs.jsonl import read_records

pytestmark = pytest.mark.slow

FAST = 0.07  # Hz: above the sim body's band edge (k* = 2), below it k* = 10


def test_a_fast_leader_rewires_every_follower_once_to_k2(tmp_path: Path) -> None:
    out = tmp_path / "fast"
    proc = run_cli(
        "swarm", "--k", "adaptive", "--frequency", str(FAST), "--periods", "1",
        "--settle", "15", "--speedup", "5", "--workers", "2", "--json", "--out", str(out),
        timeout=300,
    )  # fmt: skip
    assert proc.returncode in (0, 3), proc.stderr
    result = json.loads(proc.stdout)
    assert result["k"] == "adaptive"
    assert Path(result["plot"]).stat().st_size > 10_000
    run = load_run(Path(result["logs"]))
    assert run.k is None  # the analysis takes no fixed k from an adaptive run
    assert run.tracks[1].header["k_adaptive"]["leader"] == 0  # the launcher names it
    logs = {rid: list(read_records(tr.path)) for rid, tr in run.tracks.items() if tr.path}
    sent = {  # each tick sends one frame: when each robot sent its frames
        rid: [r["t_wall"] for r in recs if r["type"] == "tick"] for rid, recs in logs.items()
    }
    for rid, tr in run.tracks.items():
        assert tr.path is not None
        records = logs[rid]
        switches = [r for r in records if r.get("event") == "ring_switched"]
        if rid == run.leader_id:
            assert switches == []  # the leader listens to nobody and never rewires
            continue
        assert len(switches) == 1, (rid, switches)
        ev = switches[0]
        assert (ev["k_old"], ev["k_new"]) == (10, 2)
        assert ev["f_hat"] == pytest.approx(FAST, rel=0.03)
        tick = next(r for r in records if r["type"] == "tick")
        t0 = tick["t_mono"] - tick["t"]  # the run's origin on this robot's clock
        # within the window, the hold and the start-up transient of random headings
        assert ev["t_mono"] - t0 < 8.0 + 2.0 + 5.0
        assert ev["neighbours"] == sorted({(rid - 1) % 11, (rid + 1) % 11})
        # after the switch the consensus takes the two ring neighbours only, while the robot
        # still hears the eight others (the broadcast its estimator observes): each frame
        # they sent after the switch, while it ran, is counted and goes no further
        after = [r for r in records if r["type"] == "tick" and r["t_mono"] > ev["t_mono"] + 1]
        assert after and all(set(r["nbrs"]) <= set(ev["neighbours"]) for r in after), rid
        a, b = ev["t_wall"] + 0.05, after[-1]["t_wall"] - 0.2  # clock s, two periods' room
        others = set(sent) - {rid, *ev["neighbours"]}
        unheard = sum(1 for j in others for t in sent[j] if a < t < b)
        assert unheard > 8 * 5 * 5  # five seconds of the run at least
        assert tr.footer is not None and tr.footer["rx"]["not_a_neighbour"] >= unheard
        assert tr.footer["adaptive"]["switches"] == 1
