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


def plot_headings(run: RunData, resp: Response, path: str | Path, title: str = "") -> Path:
    """Every robot's heading against time, the leader in black (like the paper's Figure 3),
    with a lateral bar of each follower's H_i."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bar) = plt.subplots(
        1, 2, figsize=(11, 4.8), gridspec_kw={"width_ratios": [5, 1]}, constrained_layout=True
    )
    t_ref = resp.t_start
    cmap = plt.get_cmap("viridis")
    followers = run.followers
    for j, rid in enumerate(followers):
        tr = run.tracks[rid]
        colour = cmap(j / max(1, len(followers) - 1))
        ax.plot(
            *_wrapped(tr.t - t_ref, tr.heading),
            lw=1.0,
            color=colour,
            label=f"robot {rid}",
        )
    lead = run.tracks[run.leader_id]
    ax.plot(
        *_wrapped(lead.t - t_ref, lead.heading),
        lw=2.2,
        color="black",
        label=f"leader {run.leader_id}",
    )
    ax.axvspan(0, resp.t_end - t_ref, color="0.9", zorder=-1)
    ax.set_xlabel("time from the start of the analysis window (s)")
    ax.set_ylabel("heading (degrees)")
    ax.set_ylim(-180, 180)
    ax.set_yticks([-180, -90, 0, 90, 180])
    k = f", k = {run.k}" if run.k is not None else ""
    ax.set_title(title or f"run {run.run_id}: leader at {run.frequency:g} Hz{k}")
    ax.legend(fontsize=7, ncol=2, loc="lower left", framealpha=0.8)
    ids = list(resp.H_i)
    vals = [resp.H_i[i] for i in ids]
    colours = [cmap(j / max(1, len(ids) - 1)) for j in range(len(ids))]
    bar.barh([str(i) for i in ids], vals, color=colours)
    bar.set_xlim(min(0.0, min(vals, default=0.0)), 1.0)
    bar.set_xlabel("H_i")
    bar.set_ylabel("follower")
    bar.set_title(f"H²/N = {resp.H2_over_N:.3f}")
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out
