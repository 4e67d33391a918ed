"""Metrics of a run's motion, from the logs' positions and headings.

Every figure here is computed from what each robot logged at its ticks (``x``, ``y``,
``heading`` of the tick records): the body's pose estimate.  For the ``sim`` body that
is its true pose; for an eBot it is the Kalman localiser's estimate, so the emulated
firmware's own counts (``run.json``: ``body_truth``, the true collisions and least
clearance) are reported beside it when a mock swarm recorded them.

The robots' tracks are sampled on one time grid over the span they all cover (linear
interpolation between ticks, at the followers' control period):

- ``polarisation``: the modulus of the mean unit heading vector,
  |(1/n) Σ_i (cos θ_i, sin θ_i)|, averaged over the last third of the span and at its end;
- with an arena, ``collisions``: robot-obstacle from the bodies' own counts (each new
  contact with a wall or an obstacle) and robot-robot from the positions (a pair closer
  than 2r whose previous sample was not), and ``min_clearance``: the least distance from
  any robot's edge (a disc of radius r) to any wall or obstacle over the span (m);
- ``cohesion`` (marching): the largest distance from a robot to the centroid at the end (m);
- ``coverage`` (area coverage, with an arena): the share of the arena's free area within
  :data:`marabunta.arena.RANGE_MAX` (1 m) of some robot at the end, on a grid;
- ``reached_goal`` (an arena with a ``goal``): the share of robots inside it at the end.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

import numpy as np

from marabunta.arena import EBOT_RADIUS, RANGE_MAX, Arena, load_arena
from marabunta.errors import ConfigError
from marabunta.lab.analysis.experiment import RunData

log = logging.getLogger(__name__)

COVERAGE_STEP = 0.02
"""Grid step (m) of the coverage and free-area estimates."""
MAX_PAIR_SAMPLES = 20_000_000
"""Most pair-distances the robot-robot contact count computes (time samples are thinned)."""


def sampled(run: RunData, step: float | None = None) -> dict[str, Any]:
    """Every robot's x, y and heading on one grid over the span all tracks cover."""
    ids = sorted(run.tracks)
    starts = [float(run.tracks[i].t[0]) for i in ids]
    ends = [float(run.tracks[i].t[-1]) for i in ids]
    t0, t1 = max(starts), min(ends)
    if not t1 > t0:
        t0 = t1 = max(ends)
    dt = step or run.period or 0.1
    n = max(2, math.floor((t1 - t0) / dt) + 1)
    grid = np.linspace(t0, t1, n)
    xs, ys, hs = [], [], []
    for i in ids:
        tr = run.tracks[i]
        xs.append(np.interp(grid, tr.t, tr.x if tr.x is not None else np.full(len(tr.t), np.nan)))
        ys.append(np.interp(grid, tr.t, tr.y if tr.y is not None else np.full(len(tr.t), np.nan)))
        hs.append(np.interp(grid, tr.t, tr.heading))
    return {"ids": ids, "t": grid, "x": np.array(xs), "y": np.array(ys), "heading": np.array(hs)}


def polarisation(headings: np.ndarray) -> np.ndarray:
    """|mean unit heading vector| of each column of ``headings`` (robots × samples)."""
    h = np.atleast_2d(headings)
    return np.hypot(np.cos(h).mean(axis=0), np.sin(h).mean(axis=0))


def robot_contacts(x: np.ndarray, y: np.ndarray, radius: float) -> int:
    """New robot-robot contacts: pairs closer than 2·radius at a sample and not at the one
    before (a pair in contact at the first sample counts once)."""
    n, m = x.shape
    if n < 2 or m == 0:
        return 0
    stride = max(1, math.ceil(n * (n - 1) / 2 * m / MAX_PAIR_SAMPLES))
    x, y = x[:, ::stride], y[:, ::stride]
    a, b = np.triu_indices(n, 1)
    close = np.hypot(x[a] - x[b], y[a] - y[b]) < 2.0 * radius  # pairs × samples
    started = close[:, 1:] & ~close[:, :-1]
    return int(close[:, 0].sum() + started.sum())


def coverage(
    arena: Arena,
    xs: np.ndarray,
    ys: np.ndarray,
    reach: float = RANGE_MAX,
    step: float = COVERAGE_STEP,
) -> float:
    """Share of the arena's free area within ``reach`` m of some point (xs, ys)."""
    gx, gy, free = arena.free_mask(step)
    gx, gy = gx[free], gy[free]
    if not len(gx):
        return math.nan
    covered = np.zeros(len(gx), dtype=bool)
    for px, py in zip(np.ravel(xs), np.ravel(ys), strict=True):
        if math.isfinite(px) and math.isfinite(py):
            covered |= (gx - px) ** 2 + (gy - py) ** 2 <= reach * reach
    return float(covered.mean())


def behaviour_name(run: RunData) -> str:
    """The followers' behaviour (their headers' ``behaviour.name``, else their configs';
    heading consensus when neither names one)."""
    for rid in run.followers:
        header = run.tracks[rid].header
        for where in (header, header.get("config") or {}):
            name = (where.get("behaviour") or {}).get("name")
            if name:
                return str(name)
    return "heading_consensus"


def run_arena(run: RunData) -> Arena | None:
    """The arena the run was in: the manifest's, else the sim bodies' setting (None if none
    or if the file cannot be read any more, with a warning)."""
    path = run.manifest.get("arena")
    if path is None:
        for tr in run.tracks.values():
            body = (tr.header.get("config") or {}).get("body") or {}
            path = (body.get("settings") or {}).get("arena")
            if path:
                break
    if not path:
        return None
    try:
        return load_arena(Path(path))
    except ConfigError as err:
        log.warning("the run's arena is not readable, no arena metrics: %s", err)
        return None


def _body_counts(run: RunData) -> tuple[int | None, float | None]:
    """Obstacle collisions counted by the bodies (footers, or the emulated eBots' truth) and
    the least true clearance the emulators saw (None when no body counted)."""
    truth = run.manifest.get("body_truth") or {}
    if truth:
        hits = sum(int(v.get("collisions", 0)) for v in truth.values())
        clear = min(float(v.get("min_clearance", math.inf)) for v in truth.values())
        return hits, clear
    counted = [
        int(body["collisions"])
        for tr in run.tracks.values()
        if "collisions" in (body := (tr.footer or {}).get("body") or {})
    ]
    return (sum(counted) if counted else None), None


def compute(
    run: RunData,
    arena: Arena | None = None,
    behaviour: str | None = None,
    radius: float = EBOT_RADIUS,
) -> dict[str, Any]:
    """The run's metrics (see the module's docstring) as a JSON-ready mapping."""
    s = sampled(run)
    pol = polarisation(s["heading"])
    third = pol[len(pol) - max(1, len(pol) // 3) :]
    behaviour = behaviour or behaviour_name(run)
    x, y = s["x"], s["y"]
    out: dict[str, Any] = {
        "behaviour": behaviour,
        "positions": "logged pose estimates (the sim body's true pose; an eBot's localiser)",
        "span_s": float(s["t"][-1] - s["t"][0]),
        "polarisation": {"last_third": float(third.mean()), "end": float(pol[-1])},
    }
    if behaviour == "marching":
        cx, cy = x[:, -1].mean(), y[:, -1].mean()
        out["cohesion"] = float(np.hypot(x[:, -1] - cx, y[:, -1] - cy).max())
    if arena is None:
        return out
    hits, true_clear = _body_counts(run)
    finite = np.isfinite(x) & np.isfinite(y)
    clear = arena.distance(x[finite], y[finite]) - radius
    out["arena"] = arena.source
    out["collisions"] = {"obstacle": hits, "robot": robot_contacts(x, y, radius)}
    out["min_clearance"] = float(clear.min()) if len(clear) else math.nan
    if true_clear is not None:
        out["min_clearance_true"] = true_clear
    if behaviour == "area_coverage":
        out["coverage"] = coverage(arena, x[:, -1], y[:, -1])
    if arena.goal is not None:
        gx0, gy0, gx1, gy1 = arena.goal
        inside = (x[:, -1] >= gx0) & (x[:, -1] <= gx1) & (y[:, -1] >= gy0) & (y[:, -1] <= gy1)
        out["reached_goal"] = float(inside.mean())
    return out


def summary_lines(m: dict[str, Any]) -> list[str]:
    """The metrics as the CLI prints them (one figure per line, with its unit)."""
    pol = m["polarisation"]
    lines = [
        f"behaviour {m['behaviour']}: polarisation {pol['last_third']:.3f} over the last "
        f"third, {pol['end']:.3f} at the end"
    ]
    if "cohesion" in m:
        lines.append(f"cohesion: {m['cohesion']:.2f} m (largest distance to the centroid)")
    if "collisions" in m:
        c = m["collisions"]
        hits = "not counted" if c["obstacle"] is None else str(c["obstacle"])
        lines.append(f"collisions: {hits} with obstacles, {c['robot']} robot-robot contacts")
        extra = f" (true: {m['min_clearance_true']:.3f} m)" if "min_clearance_true" in m else ""
        lines.append(f"min clearance: {m['min_clearance']:.3f} m{extra}")
    if "coverage" in m:
        lines.append(f"coverage: {m['coverage']:.1%} of the free area within 1 m of a robot")
    if "reached_goal" in m:
        lines.append(f"reached the goal: {m['reached_goal']:.0%} of the robots")
    return lines
