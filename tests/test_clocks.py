"""Clock offsets between robots, estimated from rx records, and removed before measuring."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from marabunta.lab.analysis.clocks import estimate_offsets
from marabunta.lab.analysis.experiment import load_run, response
from marabunta.logs.jsonl import JsonlWriter

F = 0.05
TRUE_OFFSETS = {0: 0.0, 1: 0.4, 2: -0.25, 3: 1.5}  # s; robot clock minus the leader's
LAGS = {1: 0.3, 2: 0.6, 3: 0.9}  # rad behind the leader


def write_host_logs(folder: Path, seed: int = 0) -> None:
    """Four robots on four 'hosts' whose clocks are off by TRUE_OFFSETS; frames with delays."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, 200.0, 0.1)  # true time
    ids = sorted(TRUE_OFFSETS)
    for rid in ids:
        o = TRUE_OFFSETS[rid]
        theta = 2 * math.pi * F * t - (LAGS.get(rid, 0.0))
        with JsonlWriter(folder / f"robot-{rid}.jsonl", fsync_interval=0) as w:
            w.write(
                {
                    "type": "header",
                    "run_id": "hosts",
                    "robot_id": rid,
                    "host": f"sbc{rid}",
                    "role": "leader" if rid == 0 else "follower",
                    "k": 2,
                    "config": {"leader": {"frequency": F}, "network": {"kind": "ring", "k": 2}},
                }
            )
            for n, (tn, th) in enumerate(zip(t, theta, strict=True)):
                w.write(
                    {
                        "type": "tick",
                        "n": n,
                        "t_wall": 1.7e9 + tn + o,
                        "heading": (th + math.pi) % (2 * math.pi) - math.pi,
                    }
                )
                for j in ids:
                    if j == rid:
                        continue
                    # j sent at true time tn - d (on j's clock), i received at tn (on i's)
                    d = 0.002 + rng.exponential(0.004)
                    w.write(
                        {
                            "type": "rx",
                            "from": j,
                            "seq": n,
                            "t_sent": 1.7e9 + tn - d + TRUE_OFFSETS[j],
                            "t_wall": 1.7e9 + tn + o,
                            "t_mono": tn,
                        }
                    )


def test_offsets_recovered_from_frame_timings(tmp_path: Path) -> None:
    write_host_logs(tmp_path)
    run = load_run(tmp_path, align="clocks")
    assert run.offsets is not None and run.offsets.pairs == 6
    for rid, o in TRUE_OFFSETS.items():
        assert run.offsets.offsets[rid] == pytest.approx(o, abs=5e-4)
    assert run.offsets.rms_residual < 5e-4


def test_alignment_fixes_the_measured_lags(tmp_path: Path) -> None:
    write_host_logs(tmp_path)
    aligned = response(load_run(tmp_path))  # auto: four hosts -> aligned
    for rid, lag in LAGS.items():
        assert aligned.H_i[rid] == pytest.approx(math.cos(lag), abs=2e-3)
    raw = response(load_run(tmp_path, align="none"))
    # robot 3's clock runs 1.5 s ahead: read raw, it looks 2π·0.05·1.5 = 0.47 rad further behind
    assert raw.H_i[3] == pytest.approx(math.cos(0.9 + 2 * math.pi * F * 1.5), abs=5e-3)


def test_robots_without_two_way_frames_are_reported() -> None:
    rx = {1: {0: (np.array([0.0]), np.array([0.01]))}, 0: {1: (np.array([0.0]), np.array([0.03]))}}
    est = estimate_offsets(rx, [0, 1, 2], reference=0)
    assert est.unresolved == (2,)
    assert est.offsets[1] == pytest.approx((0.01 - 0.03) / 2)
    assert est.offsets[2] == 0.0
