"""Optimal structure of a small swarm by simulated annealing (Results, "Optimal Structure").

The search space is every unweighted, undirected graph without self-loops on
n = N+1 agents (2^(n(n-1)/2) graphs, disconnected ones included).  The objective
does not single out a leader: it is the response averaged over every choice of
leader l,

    F(A; omega) = (1/n) sum_l H^2_l(omega),    H^2_l = sum_{i != l} |h_i^(l)|^2,

with W = omega0 (D^{-1} A - I) for the whole graph.  An agent of degree 0 has a
zero row in D^{-1} A (w_ii = -omega0, no input): it never responds, and neither
does any agent in a component that does not contain the leader.

One inversion gives all n leaders.  With G = (i omega - W)^{-1} of the *full*
graph, the Schur complement on the leader's row and column gives
h^(l) = G_{F,l} / G_{ll}, whatever the leader's own row is, so

    H^2_l = sum_{i != l} |G_il|^2 / |G_ll|^2.

W is similar to a real symmetric matrix (D^{1/2} W D^{-1/2}), so i omega - W is
invertible and G_ll != 0 for omega > 0; components decouple (G is block
diagonal), which gives the zero response of the other components for free.  At
omega = 0 the limit is used: H^2_l = (size of the leader's component) - 1.

Moves (one per step and chain, Metropolis acceptance on the maximisation):

* toggle one of the n(n-1)/2 possible edges (the elementary move);
* with probability ``p_swap`` a second, opposite toggle, i.e. rewire one edge
  while keeping the number of edges;
* with probability ``p_clone`` re-attach one agent v as a copy of another agent u
  (v's neighbourhood becomes N(u) + u).  This moves an agent from one cluster to
  another in one step; without it the chains freeze in clustered local optima at
  omega >= 0.3.

The temperature falls geometrically from ``t_start`` to ``t_end``, both relative
to a fixed scale (the larger of F(all-to-all) and the best initial F).  Several
independent chains run in lock-step (one batched inversion per step); the best
state of each chain is finally polished by steepest-ascent single-edge toggles
(so the result is a local optimum for the elementary move) and the best chain wins.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

from marabunta.errors import AnalysisError

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
Progress = Callable[[float, str], None]

PAPER_OMEGAS: tuple[float, ...] = (0.1, 0.2, 0.3, 0.4, 0.6, 1.0)

__all__ = [
    "PAPER_OMEGAS",
    "AnnealResult",
    "anneal",
    "best_clique_partition",
    "cluster_summary",
    "figure_2_bottom",
    "leader_averaged_h2",
    "polish",
]


@dataclass(frozen=True)
class AnnealResult:
    """Best graph found.

    ``history[s]`` is the best objective reached by any chain up to step s
    (before the final polish, which can only raise ``objective``).
    """

    adjacency: NDArray[np.int8]
    objective: float
    mean_degree: float
    history: FloatArray


# --------------------------------------------------------------------------- objective


def _check_adjacency(A: ArrayLike) -> FloatArray:
    A = np.asarray(A, dtype=float)
    n = A.shape[-1]
    if A.ndim < 2 or A.shape[-2] != n or n < 2:
        raise AnalysisError(f"adjacency must be (..., n, n) with n >= 2, got {A.shape}")
    if not np.all((A == 0) | (A == 1)):
        raise AnalysisError("adjacency must be unweighted (entries 0 or 1)")
    if not np.array_equal(A, np.swapaxes(A, -1, -2)):
        raise AnalysisError("adjacency must be symmetric (undirected graph)")
    if np.any(np.diagonal(A, axis1=-2, axis2=-1)):
        raise AnalysisError("adjacency must have no self-loops")
    return A


def _objective(A: FloatArray, omega: float, omega0: float) -> FloatArray:
    """F for a batch (..., n, n) of valid adjacencies (no checks), omega > 0."""
    n = A.shape[-1]
    deg = A.sum(axis=-1)
    P = A / np.where(deg > 0, deg, 1.0)[..., None]  # D^{-1} A, zero rows for degree 0
    M = (1j * omega + omega0) * np.eye(n) - omega0 * P  # i omega - W
    G2 = np.abs(np.linalg.inv(M)) ** 2
    diag = np.diagonal(G2, axis1=-2, axis2=-1)
    h2 = (G2.sum(axis=-2) - diag) / diag  # column sums: sum_i |G_il|^2
    return h2.mean(axis=-1)


def _objective_static(A: FloatArray) -> FloatArray:
    """omega = 0 limit: the leader's component follows exactly, the rest not at all."""
    n = A.shape[-1]
    reach = (A + np.eye(n)) > 0
    for _ in range(int(np.ceil(np.log2(n))) + 1):  # transitive closure by squaring
        reach = (reach.astype(np.int64) @ reach.astype(np.int64)) > 0
    return (reach.sum(axis=-1) - 1).mean(axis=-1).astype(float)


def leader_averaged_h2(A: ArrayLike, omega: float, omega0: float = 1.0) -> FloatArray | float:
    """F(A; omega) = mean over leaders l of H^2_l(omega); A may be a batch (..., n, n)."""
    A = _check_adjacency(A)
    omega = float(omega)
    if not np.isfinite(omega) or omega < 0 or omega0 <= 0:
        raise AnalysisError(f"need omega >= 0 and omega0 > 0, got {omega!r}, {omega0!r}")
    out = _objective_static(A) if omega == 0.0 else _objective(A, omega, float(omega0))
    return float(out) if np.ndim(out) == 0 else out


# --------------------------------------------------------------------------- search


def polish(
    A: ArrayLike, omega: float, omega0: float = 1.0, max_rounds: int = 1000
) -> tuple[NDArray[np.int8], float]:
    """Steepest ascent over single-edge toggles until no toggle improves F."""
    adj = _check_adjacency(A).copy()
    n = adj.shape[0]
    iu, ju = np.triu_indices(n, 1)
    e = np.arange(iu.size)
    f = float(_objective(adj[None], omega, omega0)[0])
    for _ in range(max_rounds):
        B = np.repeat(adj[None], iu.size, axis=0)
        B[e, iu, ju] = 1.0 - B[e, iu, ju]
        B[e, ju, iu] = B[e, iu, ju]
        fb = _objective(B, omega, omega0)
        best = int(np.argmax(fb))
        if fb[best] <= f * (1 + 1e-13):
            break
        adj, f = B[best], float(fb[best])
    return adj.astype(np.int8), f


def anneal(
    n_agents: int,
    omega: float,
    steps: int,
    seed: int | np.random.Generator,
    *,
    omega0: float = 1.0,
    chains: int = 8,
    t_start: float = 0.3,
    t_end: float = 5e-4,
    p_swap: float = 0.2,
    p_clone: float = 0.2,
    edge_density: float = 0.5,
) -> AnnealResult:
    """Maximise the leader-averaged response F over graphs of ``n_agents`` agents.

    ``chains`` independent chains start from seeded Erdos-Renyi graphs of the given
    ``edge_density`` and anneal for ``steps`` steps; see the module docstring.
    """
    if int(n_agents) != n_agents or n_agents < 2:
        raise AnalysisError(f"n_agents must be an integer >= 2, got {n_agents!r}")
    if int(steps) != steps or steps < 1 or chains < 1:
        raise AnalysisError("steps and chains must be positive integers")
    omega = float(omega)
    if not np.isfinite(omega) or omega <= 0 or omega0 <= 0:
        raise AnalysisError(f"annealing needs omega > 0 and omega0 > 0, got {omega!r}")
    if not 0 < t_end <= t_start or p_swap < 0 or p_clone < 0 or p_swap + p_clone > 1:
        raise AnalysisError("need 0 < t_end <= t_start and p_swap + p_clone <= 1")
    n, steps, R = int(n_agents), int(steps), int(chains)
    rng = np.random.default_rng(seed)
    iu, ju = np.triu_indices(n, 1)
    n_pairs = iu.size
    r_all = np.arange(R)

    A = np.zeros((R, n, n))
    A[:, iu, ju] = rng.random((R, n_pairs)) < edge_density
    A = A + np.swapaxes(A, 1, 2)
    f = _objective(A, omega, omega0)
    complete = np.ones((n, n)) - np.eye(n)
    scale = max(float(_objective(complete[None], omega, omega0)[0]), float(f.max()))
    temps = scale * t_start * (t_end / t_start) ** (np.arange(steps) / max(1, steps - 1))
    best_f, best_A = f.copy(), A.copy()
    history = np.empty(steps)

    for s in range(steps):
        B = A.copy()
        kind = rng.random(R)
        # Elementary move: toggle edge e.
        e = rng.integers(n_pairs, size=R)
        i, j = iu[e], ju[e]
        B[r_all, i, j] = 1.0 - B[r_all, i, j]
        B[r_all, j, i] = B[r_all, i, j]
        # Rewire: a second toggle of the opposite kind keeps the edge count.
        e2 = rng.integers(n_pairs, size=R)
        i2, j2 = iu[e2], ju[e2]
        sw = (kind < p_swap) & (e2 != e) & (B[r_all, i2, j2] != A[r_all, i, j])
        rs = r_all[sw]
        B[rs, i2[sw], j2[sw]] = 1.0 - B[rs, i2[sw], j2[sw]]
        B[rs, j2[sw], i2[sw]] = B[rs, i2[sw], j2[sw]]
        # Clone: agent v takes the neighbourhood of agent u, plus u itself.
        cl = kind >= 1.0 - p_clone
        if cl.any():
            rc = r_all[cl]
            v = rng.integers(n, size=rc.size)
            u = (v + 1 + rng.integers(n - 1, size=rc.size)) % n
            row = A[rc, u].copy()
            k = np.arange(rc.size)
            row[k, u] = 1.0
            row[k, v] = 0.0
            B[rc] = A[rc]
            B[rc, v, :] = row
            B[rc, :, v] = row
        fb = _objective(B, omega, omega0)
        with np.errstate(over="ignore"):
            accept = (fb >= f) | (rng.random(R) < np.exp((fb - f) / temps[s]))
        A[accept] = B[accept]
        f[accept] = fb[accept]
        better = f > best_f
        best_f[better] = f[better]
        best_A[better] = A[better]
        history[s] = best_f.max()

    polished = [polish(best_A[r], omega, omega0) for r in range(R)]
    r_best = int(np.argmax([p[1] for p in polished]))
    adj, obj = polished[r_best]
    n_best = sum(p[1] > obj - 1e-9 * abs(obj) for p in polished)
    log.debug(
        "anneal n=%d omega=%g: F=%.6g <k>=%.3f (%d/%d chains reached it)",
        n, omega, obj, adj.sum() / n, n_best, R,
    )  # fmt: skip
    return AnnealResult(
        adjacency=adj, objective=float(obj), mean_degree=float(adj.sum()) / n, history=history
    )


def best_clique_partition(
    n_agents: int, omega: float, omega0: float = 1.0
) -> tuple[tuple[int, ...], float]:
    """Best graph made of disjoint cliques, an analytic baseline for the annealer.

    A clique of s agents with the leader inside is all-to-all with s-1 followers,
    a first-order low-pass: H^2 = (s-1) / (1 + ((s-1) omega/omega0)^2).  Averaging over
    leaders, F = (1/n) sum_c s_c (s_c - 1) / (1 + ((s_c - 1) omega/omega0)^2), maximised
    here over all integer partitions of n.  Each part wants s - 1 ~ omega0/omega.
    """
    if int(n_agents) != n_agents or n_agents < 1:
        raise AnalysisError(f"n_agents must be a positive integer, got {n_agents!r}")
    x = float(omega) / float(omega0)

    def part_value(s: int) -> float:
        return s * (s - 1) / (1.0 + ((s - 1) * x) ** 2)

    def partitions(m: int, largest: int) -> list[tuple[int, ...]]:
        if m == 0:
            return [()]
        return [(p, *rest) for p in range(min(m, largest), 0, -1) for rest in partitions(m - p, p)]

    best = max(partitions(int(n_agents), int(n_agents)), key=lambda p: sum(map(part_value, p)))
    return best, sum(map(part_value, best)) / n_agents


def cluster_summary(A: ArrayLike) -> dict[str, object]:
    """Component sizes (descending), largest clique, whether every component is a clique."""
    import networkx as nx

    A = _check_adjacency(A)
    g = nx.from_numpy_array(A)
    comps = sorted((len(c) for c in nx.connected_components(g)), reverse=True)
    all_cliques = all(
        g.subgraph(c).number_of_edges() == len(c) * (len(c) - 1) // 2
        for c in nx.connected_components(g)
    )
    return {
        "components": comps,
        "max_clique": max(len(c) for c in nx.find_cliques(g)),
        "disjoint_cliques": all_cliques,
        "edges": g.number_of_edges(),
    }


# --------------------------------------------------------------------------- figure


def _component_layout(g: Any) -> dict[int, FloatArray]:
    """Each component on its own circle (cliques show as complete polygons), components
    spread on a ring, largest first; radius grows with the component size."""
    import networkx as nx

    comps = sorted(nx.connected_components(g), key=len, reverse=True)
    pos: dict[int, FloatArray] = {}
    if len(comps) == 1:
        return {int(v): p for v, p in nx.circular_layout(g).items()}
    for c, nodes in enumerate(comps):
        angle = 2 * np.pi * c / len(comps)
        centre = 1.6 * np.array([np.cos(angle), np.sin(angle)])
        members = sorted(nodes)
        r = 0.2 + 0.12 * len(members)
        for i, v in enumerate(members):
            a = 2 * np.pi * i / len(members) + np.pi / 2
            pos[int(v)] = centre + (0 if len(members) == 1 else r) * np.array(
                [np.cos(a), np.sin(a)]
            )
    return pos


def figure_2_bottom(
    out: Path,
    progress: Progress,
    *,
    omegas: Sequence[float] = PAPER_OMEGAS,
    n_agents: int = 11,
    steps: int = 20000,
    chains: int = 8,
    seed: int = 2024,
) -> list[Path]:
    """The annealed 11-agent graphs at the paper's six frequencies.

    Writes ``fig2_bottom_edges.csv`` (omega, i, j), ``fig2_bottom_summary.csv``
    (omega, objective, mean degree, components, largest clique) and a 2x3 PNG.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import networkx as nx

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    results: list[AnnealResult] = []
    for i, om in enumerate(omegas):
        progress(i / len(omegas), f"annealing n={n_agents} omega={om:g}")
        results.append(anneal(n_agents, om, steps, seed + i, chains=chains))
    progress(1.0, "writing figure 2 bottom")

    edges_csv = out / "fig2_bottom_edges.csv"
    summary_csv = out / "fig2_bottom_summary.csv"
    with edges_csv.open("w") as fe, summary_csv.open("w") as fs:
        fe.write("omega,i,j\n")
        fs.write("omega,objective,mean_degree,edges,components,max_clique,disjoint_cliques\n")
        for om, r in zip(omegas, results, strict=True):
            for a, b in np.argwhere(np.triu(r.adjacency, 1)):
                fe.write(f"{om:g},{a},{b}\n")
            s = cluster_summary(r.adjacency)
            comps = "+".join(map(str, cast("list[int]", s["components"])))
            fs.write(
                f"{om:g},{r.objective:.10g},{r.mean_degree:.6g},{s['edges']},{comps},"
                f"{s['max_clique']},{int(bool(s['disjoint_cliques']))}\n"
            )

    ncol = 3
    nrow = int(np.ceil(len(omegas) / ncol))
    fig, axes = plt.subplots(nrow, ncol, figsize=(4 * ncol, 4 * nrow), squeeze=False)
    for ax, om, r in zip(axes.flat, omegas, results, strict=False):
        g = nx.from_numpy_array(r.adjacency)
        pos = _component_layout(g)
        nx.draw_networkx(g, pos=pos, ax=ax, node_size=160, node_color="tab:blue", with_labels=False)
        ax.set_title(f"ω = {om:g}:  ⟨k⟩ = {r.mean_degree:.2f}")
        ax.set_axis_off()
    for ax in list(axes.flat)[len(omegas) :]:
        ax.set_axis_off()
    fig.suptitle(f"Annealed networks, N+1 = {n_agents}, leader-averaged $H^2$")
    fig.tight_layout()
    png = out / "fig2_bottom.png"
    fig.savefig(png, dpi=120)
    plt.close(fig)
    return [edges_csv, summary_csv, png]
