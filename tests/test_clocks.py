"""Clock offsets between robots, estimated from rx records, and removed before measuring."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from marabunta.lab.analysis.clocks import estimate_clock_models, estimate_offsets
from marabunta.lab.analysis.experiment import load_run, load_track, response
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


def test_drift_from_summaries_counts_their_frames(tmp_path: Path) -> None:
    """``rxs`` summaries are one record for many frames: windows are judged by the frames.

    Each robot writes one summary per sender every 4 s (40 frames at 10 Hz), so a 10 s
    window holds 2–3 records but ~100 frames.  The drift and offsets injected below are
    the reference.
    """
    a = {0: 0.0, 1: 0.3, 2: -0.2}  # s at t = 100
    b = {0: 0.0, 1: 4e-3, 2: -3e-3}  # s/s

    def o(rid: int, t: float) -> float:
        return a[rid] + b[rid] * (t - 100.0)

    rng = np.random.default_rng(7)
    for rid in a:
        with JsonlWriter(tmp_path / f"robot-{rid}.jsonl", fsync_interval=0) as w:
            w.write({"type": "header", "run_id": "s", "robot_id": rid, "role": "follower"})
            w.write({"type": "tick", "n": 0, "t_wall": 1.7e9 + o(rid, 0.0), "heading": 0.0})
            for t_start in np.arange(0.0, 200.0, 4.0):
                for j in a:
                    if j == rid:
                        continue
                    t_arr = t_start + np.arange(40) * 0.1  # true arrival times
                    d = 0.002 + rng.exponential(0.004, size=40)
                    k = int(np.argmin(d))  # the summary keeps its frame of least delay
                    w.write(
                        {
                            "type": "rxs",
                            "from": j,
                            "n": 40,
                            "t_sent": 1.7e9 + t_arr[k] - d[k] + o(j, t_arr[k] - d[k]),
                            "t_wall": 1.7e9 + t_arr[k] + o(rid, t_arr[k]),
                        }
                    )
    tracks = {rid: load_track(tmp_path / f"robot-{rid}.jsonl") for rid in a}
    assert all(len(tr.rx_frames[j]) == 50 for tr in tracks.values() for j in tr.rx_frames)
    rx = {i: tr.rx for i, tr in tracks.items()}
    frames = {i: tr.rx_frames for i, tr in tracks.items()}
    est = estimate_clock_models(rx, sorted(a), reference=0, frames=frames)
    assert est.windows >= 3 * 18  # three pairs, ~20 windows each (edges may fall short)
    for rid in (1, 2):
        assert est.drift[rid] == pytest.approx(b[rid], abs=2e-4)
        t_mid = est.t0 - 1.7e9  # offsets are quoted at t0, on the reference clock
        assert est.offsets[rid] == pytest.approx(o(rid, t_mid), abs=0.01)
    # counted as one frame per record, every window has too few and no drift is fitted
    blind = estimate_clock_models(rx, sorted(a), reference=0)
    assert blind.windows == 0
    with pytest.raises(ValueError, match=r"frames\[1\]\[0\] has 3 counts for 50 entries"):
        estimate_clock_models(rx, sorted(a), 0, frames={1: {0: np.ones(3)}})
