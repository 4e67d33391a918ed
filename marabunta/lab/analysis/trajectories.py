"""Pictures of where the robots went: a trajectories plot and an animation of the run.

Both draw the logged positions (:func:`marabunta.lab.analysis.metrics.sampled`) and,
with an arena, its walls, obstacles and start and goal regions.  The animation is a GIF
(Pillow, from matplotlib's frames) of at most :data:`MAX_FRAMES` frames, the run subsampled
evenly, so that it takes seconds to write whatever the run's length.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from marabunta.arena import EBOT_RADIUS, Arena
from marabunta.lab.analysis.experiment import RunData
from marabunta.lab.analysis.metrics import sampled

MAX_FRAMES = 40
FPS = 8
MAX_PATHS = 50
"""Robots whose paths the plot draws one by one (a larger swarm: that many, spread)."""


def _draw_arena(ax: Any, arena: Arena | None) -> None:
    import matplotlib.patches as mpatches

    if arena is None:
        return
    x0, y0, x1, y1 = arena.bounds
    ax.add_patch(mpatches.Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, lw=2.0, color="k"))
    for name, box, colour in (
        ("start", arena.start, "tab:blue"),
        ("goal", arena.goal, "tab:green"),
    ):
        if box is not None:
            ax.add_patch(
                mpatches.Rectangle(
                    (box[0], box[1]),
                    box[2] - box[0],
                    box[3] - box[1],
                    color=colour,
                    alpha=0.08,
                    label=name,
                )
            )
    for cx, cy, r in arena.discs:
        ax.add_patch(mpatches.Circle((cx, cy), r, color="0.35"))
    for sx0, sy0, sx1, sy1 in arena.segments:
        ax.plot([sx0, sx1], [sy0, sy1], color="0.35", lw=2.5)
    for p in arena.polygons:
        ax.add_patch(mpatches.Polygon(p, closed=True, color="0.35"))


def _limits(ax: Any, arena: Arena | None, x: np.ndarray, y: np.ndarray) -> None:
    if arena is not None:
        x0, y0, x1, y1 = arena.bounds
    else:
        x0, x1 = float(np.nanmin(x)), float(np.nanmax(x))
        y0, y1 = float(np.nanmin(y)), float(np.nanmax(y))
    pad = 0.05 * max(x1 - x0, y1 - y0, 1.0)
    ax.set_xlim(x0 - pad, x1 + pad)
    ax.set_ylim(y0 - pad, y1 + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def plot_trajectories(
    run: RunData, path: str | Path, arena: Arena | None = None, title: str = ""
) -> Path:
    """Every robot's path (the leader in black), its start (o) and end (a disc of the
    robot's size), among the arena's obstacles; PNG at ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = sampled(run)
    x, y = s["x"], s["y"]
    fig, ax = plt.subplots(figsize=(7, 6), layout="constrained")
    _draw_arena(ax, arena)
    shown = np.unique(np.linspace(0, len(s["ids"]) - 1, min(MAX_PATHS, len(s["ids"]))).astype(int))
    cmap = plt.get_cmap("tab20")
    for j in shown:
        rid = s["ids"][j]
        colour = "black" if rid == run.leader_id else cmap(j % 20)
        ax.plot(x[j], y[j], lw=0.9, color=colour, alpha=0.9)
        ax.plot(x[j, 0], y[j, 0], "o", ms=3, color=colour, mfc="none")
    for j in range(len(s["ids"])):
        ax.add_patch(plt.Circle((x[j, -1], y[j, -1]), EBOT_RADIUS, color="tab:red", alpha=0.6))
    _limits(ax, arena, x, y)
    ax.set_title(
        title
        or f"run {run.run_id}: {len(s['ids'])} robots' paths "
        f"({s['t'][-1] - s['t'][0]:.0f} s; o start, red disc end)"
    )
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def animate_run(run: RunData, path: str | Path, arena: Arena | None = None) -> Path:
    """A GIF of the robots moving (at most :data:`MAX_FRAMES` frames; each robot a disc of
    its size with a heading tick, the last tenth of its path behind it).

    The arena and the axes are drawn once; each frame redraws only the robots on a copy
    of that background (blitting) and hands the pixels to Pillow, which writes the GIF:
    a frame costs milliseconds, where a full redraw per frame cost tens."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from PIL import Image

    s = sampled(run)
    x, y, h, t = s["x"], s["y"], s["heading"], s["t"]
    frames = np.unique(np.linspace(0, len(t) - 1, min(MAX_FRAMES, len(t))).astype(int))
    fig, ax = plt.subplots(figsize=(5.0, 4.2))
    fig.subplots_adjust(left=0.12, right=0.97, bottom=0.11, top=0.92)
    _draw_arena(ax, arena)
    _limits(ax, arena, x, y)
    n = len(s["ids"])
    dots: list[Any] = [
        ax.add_patch(
            plt.Circle((x[j, 0], y[j, 0]), EBOT_RADIUS, color="tab:red", alpha=0.7, animated=True)
        )
        for j in range(n)
    ]
    ticks = [ax.plot([], [], color="k", lw=1.0, animated=True)[0] for _ in range(n)]
    trails = [
        ax.plot([], [], color="tab:red", lw=0.6, alpha=0.4, animated=True)[0] for _ in range(n)
    ]
    label = ax.set_title(f"run {run.run_id}", animated=True)
    canvas: Any = fig.canvas  # Agg's: copy_from_bbox, restore_region, buffer_rgba
    canvas.draw()
    background = canvas.copy_from_bbox(fig.bbox)
    tail = max(1, len(t) // 10)
    images = []
    for k in frames:
        canvas.restore_region(background)
        for j in range(n):
            dots[j].center = (x[j, k], y[j, k])
            tip = 2.5 * EBOT_RADIUS
            ticks[j].set_data(
                [x[j, k], x[j, k] + tip * np.cos(h[j, k])],
                [y[j, k], y[j, k] + tip * np.sin(h[j, k])],
            )
            trails[j].set_data(x[j, max(0, k - tail) : k + 1], y[j, max(0, k - tail) : k + 1])
            for artist in (trails[j], dots[j], ticks[j]):
                ax.draw_artist(artist)
        label.set_text(f"run {run.run_id}: t = {t[k] - t[0]:.0f} s")
        fig.draw_artist(label)
        rgba = np.asarray(canvas.buffer_rgba())
        frame = Image.fromarray(rgba[..., :3])
        images.append(frame.convert("P", palette=Image.Palette.WEB, dither=Image.Dither.NONE))
    plt.close(fig)
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    images[0].save(out, save_all=True, append_images=images[1:], duration=round(1000 / FPS), loop=0)
    return out


def motion_report(
    run: RunData, folder: str | Path, arena: Arena | None = None, pictures: bool = True
) -> dict[str, Any]:
    """The run's :func:`~marabunta.lab.analysis.metrics.compute` (its arena read from the
    run when not given) and, with ``pictures``, ``trajectories.png`` and ``run.gif`` in
    ``folder``: what ``marabunta swarm`` and ``fleet collect`` add to a result."""
    from marabunta.lab.analysis.metrics import compute, run_arena

    arena = arena if arena is not None else run_arena(run)
    out: dict[str, Any] = {"metrics": compute(run, arena)}
    if pictures:
        folder = Path(folder)
        out["trajectories"] = str(plot_trajectories(run, folder / "trajectories.png", arena))
        out["animation"] = str(animate_run(run, folder / "run.gif", arena))
    return out
