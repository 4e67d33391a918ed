"""Plots of runs (matplotlib, Agg backend, imported only when a plot is drawn)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from marabunta.lab.analysis.experiment import Response, RunData


def _wrapped(t: np.ndarray, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(t, heading in degrees wrapped to [-180, 180)) with NaN at each wrap so lines don't jump."""
    deg = np.degrees((theta + math.pi) % (2 * math.pi) - math.pi)
    jumps = np.flatnonzero(np.abs(np.diff(deg)) > 180.0) + 1
    return np.insert(t.astype(float), jumps, np.nan), np.insert(deg, jumps, np.nan)


def time_label(speedup: float | None) -> str:
    """The x-axis label: robot (clock) seconds, and how much faster the run went."""
    base = "robot time from the start of the analysis window (s)"
    if speedup is None or speedup == 1:
        return base + ", real time"
    return base + f", run ×{speedup:g} accelerated"


def _colours(n: int) -> list:
    """n distinct colours: tab10 up to 10 followers, tab20 up to 20, then a hue circle."""
    import matplotlib.pyplot as plt

    if n <= 10:
        return [plt.get_cmap("tab10")(j) for j in range(n)]
    if n <= 20:
        return [plt.get_cmap("tab20")(j) for j in range(n)]
    return [plt.get_cmap("hsv")(j / n) for j in range(n)]


#: followers drawn one by one; a larger swarm shows this many, spread evenly over its ids
#: (a figure of 499 small panels and a 500-line legend took 8.5 minutes to lay out)
MAX_SHOWN = 20


def shown_followers(followers: list[int], limit: int = MAX_SHOWN) -> list[int]:
    """All of ``followers`` up to ``limit``; beyond, ``limit`` of them spread evenly over
    the list (the first and the last among them), so a ring is seen all the way round."""
    if len(followers) <= limit:
        return list(followers)
    picks = np.linspace(0, len(followers) - 1, limit).round().astype(int)
    return [followers[i] for i in sorted(set(picks.tolist()))]


def plot_headings(run: RunData, resp: Response, path: str | Path, title: str = "") -> Path:
    """Draw :func:`headings_figure` to ``path`` (PNG)."""
    fig = headings_figure(run, resp, title)  # (selects the Agg backend first)
    import matplotlib.pyplot as plt

    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def headings_figure(run: RunData, resp: Response, title: str = ""):  # -> matplotlib Figure
    """Every robot's heading against time, the leader in black (like the paper's Figure 3),
    each follower's H_i beside it, and one small panel per follower of its lag behind the
    leader, θ_i − θ_L (what H_i = ⟨cos(θ_i − θ_L)⟩ averages), so that followers who move
    together do not hide one another.  Beyond :data:`MAX_SHOWN` followers the headings and
    the panels show that many (:func:`shown_followers`) and H_i is a scatter over all."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    everyone = run.followers
    followers = shown_followers(everyone)
    colours = _colours(len(followers))
    n_cols = min(5, max(1, len(followers)))
    n_rows = math.ceil(len(followers) / n_cols)
    fig = plt.figure(figsize=(13, 4.6 + 1.9 * n_rows), layout="constrained")
    outer = fig.add_gridspec(2, 1, height_ratios=[4.6, 1.9 * n_rows])
    top = outer[0].subgridspec(1, 2, width_ratios=[5, 1])
    ax = fig.add_subplot(top[0])
    bar = fig.add_subplot(top[1])
    t_ref = resp.t_start
    lead = run.tracks[run.leader_id]
    for rid, colour in zip(followers, colours, strict=True):
        tr = run.tracks[rid]
        ax.plot(*_wrapped(tr.t - t_ref, tr.heading), lw=0.8, alpha=0.85, color=colour,
                label=f"robot {rid}")  # fmt: skip
    ax.plot(
        *_wrapped(lead.t - t_ref, lead.heading),
        lw=2.0,
        color="black",
        label=f"leader {run.leader_id}",
        zorder=3,
    )
    ax.axvspan(0, resp.t_end - t_ref, color="0.93", zorder=-1, label="analysis window")
    if run.schedule is not None and run.leader_origin is not None:  # the changes of pace
        o = run.leader_origin
        for j, ts in enumerate(run.schedule.switch_times(lead.t[-1] - o)):
            ax.axvline(ts + o - t_ref, color="0.45", lw=0.8, ls="--", zorder=-1,
                       label="leader changes pace" if j == 0 else None)  # fmt: skip
    xlabel = time_label(run.speedup)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("heading (degrees)")
    ax.set_ylim(-180, 180)
    ax.set_yticks([-180, -90, 0, 90, 180])
    k = f", k = {run.k}" if run.k is not None else ""
    some = (
        f" ({len(followers)} of {len(everyone)} followers shown)" if followers != everyone else ""
    )
    pace = f"at {run.frequency:g} Hz" if run.schedule is None else "on a schedule"
    ax.set_title(title or f"run {run.run_id}: leader {pace}{k}{some}")
    # outside the axes, so the start-up transient stays visible
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    ids = list(resp.H_i)
    vals = [resp.H_i[i] for i in ids]
    by_id = dict(zip(followers, colours, strict=True))
    low = min(0.0, min(vals, default=0.0))
    if some:  # hundreds of bars would not be read: H_i against the follower's id
        bar.scatter(vals, ids, s=4, color=[by_id.get(i, "0.6") for i in ids])
        bar.invert_yaxis()
    else:
        bar.barh([str(i) for i in ids], vals, color=[by_id.get(i, "0.5") for i in ids])
    bar.set_xlim(low, 1.0)
    bar.set_xlabel("H_i")
    bar.set_ylabel("follower")
    bar.set_title(f"H²/N = {resp.H2_over_N:.3f}")
    # small multiples: each follower's lag behind the leader, on a shared scale
    grid = outer[1].subgridspec(n_rows, n_cols)
    first = None
    for j, (rid, colour) in enumerate(zip(followers, colours, strict=True)):
        sub = fig.add_subplot(grid[j // n_cols, j % n_cols], sharex=first, sharey=first)
        first = first or sub
        tr = run.tracks[rid]
        lag = tr.heading - np.interp(tr.t, lead.t, lead.heading)
        sub.axvspan(0, resp.t_end - t_ref, color="0.93", zorder=-1)
        sub.axhline(0, color="black", lw=0.6)
        sub.plot(*_wrapped(tr.t - t_ref, lag), lw=0.9, color=colour)
        sub.set_title(f"robot {rid}: H_i = {resp.H_i.get(rid, math.nan):+.2f}", fontsize=8)
        sub.set_ylim(-180, 180)
        sub.set_yticks([-180, -90, 0, 90, 180])
        sub.tick_params(labelsize=7)
        if j % n_cols:
            sub.tick_params(labelleft=False)
        else:
            sub.set_ylabel("θ_i − θ_L (°)", fontsize=8)
    fig.supxlabel(xlabel, fontsize=9)
    return fig
