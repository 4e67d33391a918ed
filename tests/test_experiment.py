"""The experimental metric from logs: H_i = (1/T)∫cos(θ_i − θ_L)dt, H² = Σ H_i², H²/N."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from marabunta.errors import LogFormatError
from marabunta.lab.analysis.experiment import default_window, load_run, response, run_start
from marabunta.logs.jsonl import JsonlWriter


def write_robot(
    folder: Path,
    rid: int,
    role: str,
    t: np.ndarray,
    heading: np.ndarray,
    frequency: float = 0.05,
    k: int = 2,
) -> Path:
    path = folder / f"robot-{rid}.jsonl"
    with JsonlWriter(path, fsync_interval=0) as w:
        w.write(
            {
                "type": "header",
                "run_id": "synthetic",
                "robot_id": rid,
                "role": role,
                "k": k,
                "config": {"leader": {"frequency": frequency}, "network": {"kind": "ring", "k": k}},
            }
        )
        for n, (ti, hi) in enumerate(zip(t, heading, strict=True)):
            wrapped = (hi + math.pi) % (2 * math.pi) - math.pi
            w.write(
                {
                    "type": "tick",
                    "n": n,
                    "t_wall": float(ti),
                    "t_mono": float(ti),
                    "heading": float(wrapped),
                }
            )
    return path


def synthetic_run(folder: Path, lags: dict[int, float], f: float = 0.05, T: float = 100.0):
    t = 1000.0 + np.arange(0, T, 0.1)
    theta_l = 0.3 + 2 * math.pi * f * (t - t[0])
    write_robot(folder, 0, "leader", t, theta_l, f)
    for rid, lag in lags.items():
        # followers tick out of phase with the leader, as real robots do
        tf = t + 0.037 * rid
        write_robot(folder, rid, "follower", tf, 0.3 + 2 * math.pi * f * (tf - t[0]) - lag, f)
    return load_run(folder)


def test_constant_lags_give_their_cosines(tmp_path: Path) -> None:
    lags = {1: 0.1, 2: 0.5, 3: 1.2, 4: 2.5, 5: math.pi}
    run = synthetic_run(tmp_path, lags)
    resp = response(run)
    for rid, lag in lags.items():
        assert resp.H_i[rid] == pytest.approx(math.cos(lag), abs=1e-4)
    assert resp.H2 == pytest.approx(sum(math.cos(v) ** 2 for v in lags.values()), abs=1e-3)
    assert resp.H2_over_N == pytest.approx(resp.H2 / 5)
    assert resp.periods == pytest.approx(round(resp.periods))  # whole leader periods


def test_default_window_is_whole_periods_at_the_end(tmp_path: Path) -> None:
    run = synthetic_run(tmp_path, {1: 0.2}, f=0.03, T=120.0)
    t0, t1 = default_window(run)
    assert (t1 - t0) * 0.03 == pytest.approx(3.0)
    assert t1 == pytest.approx(min(tr.span[1] for tr in run.tracks.values()))


def test_manifest_window_is_used(tmp_path: Path) -> None:
    synthetic_run(tmp_path, {1: 0.2, 2: 0.4})
    (tmp_path / "run.json").write_text(json.dumps({"window": {"t_start": 1010, "t_end": 1050}}))
    run = load_run(tmp_path)
    resp = response(run)
    assert (resp.t_start, resp.t_end) == (1010, 1050)
    assert resp.periods == pytest.approx(2.0)


def test_a_sinusoidal_lag_averages(tmp_path: Path) -> None:
    t = np.arange(0, 200, 0.05)
    lead = 2 * math.pi * 0.05 * t
    write_robot(tmp_path, 0, "leader", t, lead)
    write_robot(tmp_path, 1, "follower", t, lead - 0.8 * np.sin(2 * math.pi * 0.1 * t))
    resp = response(load_run(tmp_path), t_start=0.0, t_end=200.0)
    # (1/T)∫cos(a sin x) = J0(a)
    from scipy.special import j0

    assert resp.H_i[1] == pytest.approx(float(j0(0.8)), abs=1e-3)


def test_runs_need_one_leader_and_headers(tmp_path: Path) -> None:
    t = np.arange(0, 10, 0.1)
    write_robot(tmp_path, 1, "follower", t, t)
    with pytest.raises(LogFormatError, match="exactly one leader"):
        load_run(tmp_path)
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "robot-0.jsonl").write_text('{"type": "tick", "t_wall": 1, "heading": 0}\n')
    with pytest.raises(LogFormatError, match="no header"):
        load_run(bad)
    with pytest.raises(LogFormatError, match="no such"):
        load_run(tmp_path / "missing")


def test_period_and_speedup_come_from_the_headers(tmp_path: Path) -> None:
    run = synthetic_run(tmp_path, {1: 0.2})
    assert run.period is None and run.speedup is None  # these headers say neither
    for f in tmp_path.glob("robot-*.jsonl"):
        lines = f.read_text().splitlines()
        header = json.loads(lines[0])
        header.update(period=0.25, speedup=20.0)
        f.write_text("\n".join([json.dumps(header), *lines[1:]]) + "\n")
    run = load_run(tmp_path)
    assert (run.period, run.speedup) == (0.25, 20.0)


def test_heading_plot_says_its_time_is_accelerated(tmp_path: Path) -> None:
    from marabunta.lab.analysis.plots import plot_headings, time_label

    assert time_label(10.0).endswith("run ×10 accelerated")
    assert time_label(1.0).endswith("real time") and time_label(None).endswith("real time")
    run = synthetic_run(tmp_path, {i: 0.1 * i for i in range(1, 11)})
    png = plot_headings(run, response(run), tmp_path / "headings.png")
    assert png.stat().st_size > 20_000


def test_a_large_swarm_plot_shows_some_followers_and_every_h_i(tmp_path: Path) -> None:
    """Beyond 20 followers the heading plot draws 20 of them (spread over the ids, the
    first and last among them) and a panel each, and H_i of every follower as a scatter:
    499 panels and a 500-line legend took 8.5 minutes to lay out."""
    import matplotlib.pyplot as plt

    from marabunta.lab.analysis.plots import MAX_SHOWN, headings_figure, shown_followers

    assert shown_followers(list(range(1, 11))) == list(range(1, 11))
    picked = shown_followers(list(range(1, 300)))
    assert len(picked) == MAX_SHOWN and picked[0] == 1 and picked[-1] == 299
    assert max(np.diff(picked)) - min(np.diff(picked)) <= 1  # evenly spread

    run = synthetic_run(tmp_path, {i: 0.01 * i for i in range(1, 61)})
    fig = headings_figure(run, response(run))
    heading_ax, h_ax, *panels = fig.axes
    assert len(panels) == MAX_SHOWN
    assert len(heading_ax.get_legend().get_texts()) == MAX_SHOWN + 2  # + leader, window
    assert len(h_ax.collections[0].get_offsets()) == 60  # every follower's H_i
    assert "20 of 60 followers shown" in heading_ax.get_title()
    plt.close(fig)


def test_a_follower_that_logged_no_tick_gets_no_start_lag_and_h_zero(tmp_path: Path) -> None:
    f = 0.05
    run = synthetic_run(tmp_path, {1: 0.4, 2: 1.1, 3: 0.2}, f=f)
    # load_run refuses a header-only log by name; a track without ticks (a RunData built
    # by other means) gets no start lag and H_i = 0 instead of failing the run
    path = tmp_path / "robot-3.jsonl"
    path.write_text(path.read_text().splitlines()[0] + "\n")
    with pytest.raises(LogFormatError, match=r"robot-3\.jsonl: no tick records"):
        load_run(tmp_path)
    empty = dataclasses.replace(run.tracks[3], t=np.zeros(0), heading=np.zeros(0))
    run = dataclasses.replace(run, tracks={**run.tracks, 3: empty})
    origin, lags = run_start(run)
    assert origin == pytest.approx(1000.0)  # the earliest tick: no manifest here
    assert sorted(lags) == [1, 2]
    # a follower's first tick is 0.037·rid s after the leader's (synthetic_run), by which
    # time the leader has turned 2π f·0.037·rid further than the follower's lag shows
    for rid, lag in ((1, 0.4), (2, 1.1)):
        assert lags[rid] == pytest.approx(lag - 2 * math.pi * f * 0.037 * rid, abs=1e-5)
    resp = response(run)
    assert resp.H_i[3] == 0.0
    for rid, lag in ((1, 0.4), (2, 1.1)):
        assert resp.H_i[rid] == pytest.approx(math.cos(lag), abs=1e-4)
    # without the leader's ticks there is no origin to measure lags from
    lead = dataclasses.replace(run.tracks[0], t=np.zeros(0), heading=np.zeros(0))
    with pytest.raises(LogFormatError, match=r"run synthetic: the leader logged no tick"):
        run_start(dataclasses.replace(run, tracks={**run.tracks, 0: lead}))
