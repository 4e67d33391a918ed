"""Interaction-network models of the paper (Methods, "Models of Interaction Network").

Every constructor returns a dense ``(n_agents, n_agents)`` float adjacency matrix
``A`` with ``a_ij ∈ {0, 1}``, symmetric, zero diagonal; agent 0 is the leader by
convention.  Sizes:

- :func:`ring` and :func:`all_to_all` take ``n_followers = N`` (``N + 1`` agents);
- :func:`mesh`, :func:`caveman` and :func:`random_regular` take ``n_agents = N + 1``
  (their size constraints are on the number of nodes: ``L²``, ``(k+1)·n``, ``n·k`` even).

Besides the matrices this module provides the *spectra* of the vertex-transitive
models (ring and mesh are Cayley graphs of Z_M and Z_L², so ``W`` is normal with known
eigenvalues and uniform eigenvector weight ``1/M`` on every node), which the fast
response paths in :mod:`marabunta.lab.theory.response` use.

Degree conventions (``k``):

- ring: ``k`` even, ``2 ≤ k ≤ N``, each agent linked to the ``k/2`` closest on each
  side; ``k = N`` is all-to-all (also allowed when ``N`` is odd, where it is the
  complete graph rather than a ring).
- mesh: ``L × L`` periodic torus, ``N + 1 = L²``; ``k`` a multiple of 4; the
  neighbourhood is the union of the ``k/4`` closest 90°-rotation orbits of lattice
  offsets (Euclidean minimal-image distance; ties inside a distance shell, e.g.
  ``(2,1)`` vs ``(1,2)`` at d² = 5, broken by the polar angle of the first-quadrant
  representative).  For even ``L`` the three half-turn offsets ``(L/2,0), (0,L/2),
  (L/2,L/2)`` form degenerate orbits and are never used, so the largest proper
  mesh degree is ``L² − 4``; ``k = N = L² − 1`` is accepted as the complete graph.
- caveman: connected caveman graph (Watts 1999) of ``n_agents/(k+1)`` cliques of
  ``k + 1`` nodes, one edge per clique rewired to the previous clique (networkx'
  construction), giving degrees ``k − 1, k, k + 1``; one clique is the complete graph.
- random: uniformly sampled ``k``-regular graph (networkx, Steger–Wormald), seeded;
  for ``k > (n−1)/2`` the complement of a ``(n−1−k)``-regular sample is returned.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np
from numpy.typing import NDArray

from marabunta.errors import AnalysisError
from marabunta.model import ring_response

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

MODELS = ("ring", "mesh", "caveman", "random")

__all__ = [
    "MODELS",
    "MeshOrbits",
    "all_to_all",
    "as_adjacency",
    "caveman",
    "from_networkx",
    "mesh",
    "mesh_eigenvalues",
    "mesh_mu_blocks",
    "mesh_orbits",
    "mesh_side",
    "model_adjacency",
    "model_ks",
    "random_regular",
    "ring",
    "ring_eigenvalues",
    "validate_model_k",
]


# --------------------------------------------------------------------------- helpers


_int_param = ring_response.int_param


def as_adjacency(graph: Any) -> FloatArray:
    """A float adjacency matrix from an array-like or a networkx graph (sorted nodes).

    Checks: square, at least 2 nodes, finite, non-negative weights.
    """
    if hasattr(graph, "nodes") and hasattr(graph, "edges"):
        return from_networkx(graph)
    a = np.asarray(graph, dtype=float)
    if a.ndim != 2 or a.shape[0] != a.shape[1]:
        raise AnalysisError(f"adjacency must be a square matrix, got shape {a.shape}")
    if a.shape[0] < 2:
        raise AnalysisError("adjacency needs at least 2 agents (a leader and a follower)")
    if not np.all(np.isfinite(a)):
        raise AnalysisError("adjacency has non-finite entries")
    if np.any(a < 0):
        raise AnalysisError("adjacency weights must be non-negative")
    return a


def from_networkx(graph: Any) -> FloatArray:
    """Adjacency of a networkx graph, nodes in sorted order, ``weight`` attribute if any."""
    import networkx as nx

    try:
        nodes = sorted(graph.nodes)
    except TypeError as err:
        raise AnalysisError(f"graph nodes must be sortable: {err}") from err
    a = nx.to_numpy_array(graph, nodelist=nodes, weight="weight", dtype=float)
    return as_adjacency(a)


# --------------------------------------------------------------------------- ring


_check_ring = ring_response.check_ring


def ring(n_followers: int, k: int) -> FloatArray:
    """Ring of ``N + 1`` agents, each linked to its ``k/2`` closest neighbours per side."""
    return ring_response.ring_adjacency(n_followers, k)


def all_to_all(n_followers: int) -> FloatArray:
    """Complete graph of ``N + 1`` agents."""
    n = _int_param("n_followers", n_followers, 1)
    return np.ones((n + 1, n + 1)) - np.eye(n + 1)


def ring_eigenvalues(n_followers: int, k: int) -> tuple[FloatArray, FloatArray]:
    """Non-zero spectrum of ``W = D⁻¹A − I`` (ω0 = 1) of the ring, folded by symmetry.

    Returns ``(mu, mult)`` for modes ``m = 1 … ⌊M/2⌋`` (``M = N + 1``): the mode
    ``m = 0`` (μ = 0) is left out, and ``mult`` (2, or 1 for ``m = M/2``) counts the
    pair ``μ_m = μ_{M−m}``.  With ``θ = 2πm/M``::

        μ_m = (2/k) Σ_{d=1}^{k/2} cos(dθ) − 1 = −(4/k) Σ_{d=1}^{k/2} sin²(dθ/2)

    in closed form, O(M) time and memory: the robot side's
    :func:`marabunta.model.ring_response.ring_eigenvalues`, the one implementation.
    """
    return ring_response.ring_eigenvalues(n_followers, k)


# --------------------------------------------------------------------------- mesh


def mesh_side(n_agents: int) -> int:
    """Side ``L`` of the torus with ``n_agents = L²`` nodes (AnalysisError if not square)."""
    n_agents = _int_param("n_agents", n_agents, 4)
    side = math.isqrt(n_agents)
    if side * side != n_agents:
        raise AnalysisError(
            f"mesh needs a square number of agents N + 1 = L², got N + 1 = {n_agents}"
        )
    return side


@dataclass(frozen=True)
class MeshOrbits:
    """Rotation orbits of torus offsets, sorted by distance: ``offsets[j]`` is (4, 2)."""

    side: int
    offsets: NDArray[np.int64]  # (n_orbits, 4, 2) in minimal-image coordinates
    dist2: NDArray[np.int64]  # (n_orbits,)

    @property
    def k_max(self) -> int:
        return 4 * len(self.dist2)


@lru_cache(maxsize=32)
def mesh_orbits(side: int) -> MeshOrbits:
    """The 4-element orbits under 90° rotation of the non-zero offsets of Z_L²."""
    side = _int_param("side", side, 2)
    half = side // 2

    def mi(v: int) -> int:  # minimal image in (−L/2, L/2]
        v %= side
        return v - side if v > half else v

    seen: set[tuple[int, int]] = set()
    orbits: list[tuple[int, float, list[tuple[int, int]]]] = []
    for x in range(side):
        for y in range(side):
            if (x, y) == (0, 0) or (x, y) in seen:
                continue
            orb: list[tuple[int, int]] = []
            a, b = x, y
            for _ in range(4):
                if (a, b) not in orb:
                    orb.append((a, b))
                a, b = (-b) % side, a
            seen.update(orb)
            if len(orb) != 4:  # half-turn offsets of an even torus: never used
                continue
            pts = [(mi(a), mi(b)) for a, b in orb]
            d2 = pts[0][0] ** 2 + pts[0][1] ** 2
            angle = min(math.atan2(py, px) % (2 * math.pi) for px, py in pts)
            orbits.append((d2, angle, pts))
    orbits.sort(key=lambda t: (t[0], t[1]))
    offsets = np.array([t[2] for t in orbits], dtype=np.int64).reshape(-1, 4, 2)
    dist2 = np.array([t[0] for t in orbits], dtype=np.int64)
    return MeshOrbits(side=side, offsets=offsets, dist2=dist2)


def _check_mesh(n_agents: int, k: int) -> tuple[int, int, bool]:
    side = mesh_side(n_agents)
    k = _int_param("k", k, 1)
    n = n_agents - 1
    if k == n:
        return side, k, True
    if k % 4:
        raise AnalysisError(f"mesh degree k must be a multiple of 4 (or k = N = {n}), got {k}")
    orbits = mesh_orbits(side)
    if k > orbits.k_max:
        raise AnalysisError(
            f"mesh degree k must be <= {orbits.k_max} on a {side}x{side} torus"
            f" (or k = N = {n}), got {k}"
        )
    return side, k, False


def mesh(n_agents: int, k: int) -> FloatArray:
    """2D periodic mesh of ``n_agents = L²`` agents; agent ``i`` sits at ``(i // L, i % L)``."""
    side, k, complete = _check_mesh(n_agents, k)
    if complete:
        return all_to_all(n_agents - 1)
    offs = mesh_orbits(side).offsets[: k // 4].reshape(-1, 2) % side
    c = np.zeros(n_agents)
    c[offs[:, 0] * side + offs[:, 1]] = 1.0
    # Cayley graph of Z_L²: A[(x,y), (x',y')] = c[(x'−x) mod L, (y'−y) mod L]
    x, y = np.divmod(np.arange(n_agents), side)
    dx = (x[None, :] - x[:, None]) % side
    dy = (y[None, :] - y[:, None]) % side
    return np.ascontiguousarray(c[dx * side + dy])


#: memory budget (bytes) of the orbit phases computed at once by :func:`mesh_mu_blocks`
MESH_BLOCK_BYTES = 16 * 2**20


def mesh_mu_blocks(n_agents: int, ks: Any, block: int = 16) -> Any:
    """Yield ``(indices, mu)`` for the mesh degrees ``ks``, ``block`` degrees at a time.

    ``mu`` is (len(indices), L²): the spectrum of ``W = D⁻¹A − I`` (ω0 = 1) of each
    ``ks[indices]``; mode ``(m1, m2)`` (flattened ``m1·L + m2``; mode 0 is μ = 0)::

        μ(m) = (1/k) Σ_{v ∈ S_k} cos(2π m·v / L) − 1
             = −(2/k) Σ_{v ∈ S_k} sin²(π m·v / L)

    The degrees are visited in ascending order and the orbit sums are accumulated
    once, orbit by orbit, in a running sum carried from block to block: the whole
    sweep over every k costs O(N) per orbit, O(N²) in all, in memory of at most
    :data:`MESH_BLOCK_BYTES` plus one block of spectra.
    """
    side = mesh_side(n_agents)
    ks_arr = np.atleast_1d(np.asarray(ks, dtype=np.int64))
    complete = np.array([_check_mesh(n_agents, int(k))[2] for k in ks_arr], dtype=bool)
    m1, m2 = np.divmod(np.arange(n_agents), side)
    orbits = mesh_orbits(side).offsets
    carry = np.zeros(n_agents)  # Σ over orbits 1 … j_done of Σ_v sin²(π m·v / L)
    j_done = 0
    per_orbit = max(1, MESH_BLOCK_BYTES // (8 * 4 * 3 * n_agents))  # phase, s and s² arrays
    order = np.argsort(ks_arr, kind="stable")
    for start in range(0, ks_arr.size, block):
        idx = order[start : start + block]
        mu = np.empty((idx.size, n_agents))
        for row, i in enumerate(idx):
            if complete[i]:
                mu[row] = -(1.0 + 1.0 / (n_agents - 1))
                mu[row, 0] = 0.0
                continue
            j = int(ks_arr[i]) // 4
            while j_done < j:
                hi = min(j, j_done + per_orbit)
                offs = orbits[j_done:hi]  # (orbits, 4, 2)
                phase = (
                    np.outer(offs[..., 0].ravel(), m1) + np.outer(offs[..., 1].ravel(), m2)
                ) % side
                s = np.sin(np.pi / side * phase)
                carry = carry + (s * s).sum(axis=0)
                j_done = hi
            mu[row] = -(2.0 / int(ks_arr[i])) * carry
        yield idx, mu


def mesh_eigenvalues(n_agents: int, ks: Any) -> FloatArray:
    """Spectrum of ``W = D⁻¹A − I`` (ω0 = 1) of the mesh for each ``k``: shape (len(ks), L²).

    See :func:`mesh_mu_blocks` (which this collects).
    """
    ks_arr = np.atleast_1d(np.asarray(ks, dtype=np.int64))
    out = np.empty((ks_arr.size, n_agents))
    for idx, mu in mesh_mu_blocks(n_agents, ks_arr):
        out[idx] = mu
    return out


# --------------------------------------------------------------------------- caveman


def _check_caveman(n_agents: int, k: int) -> tuple[int, int]:
    n_agents = _int_param("n_agents", n_agents, 3)
    k = _int_param("k", k, 2)
    if k >= n_agents:
        raise AnalysisError(f"caveman degree k must be < n_agents = {n_agents}, got {k}")
    if n_agents % (k + 1):
        raise AnalysisError(
            f"caveman degree k needs (k + 1) to divide n_agents = {n_agents}, got k = {k}"
        )
    return n_agents, k


def caveman(n_agents: int, k: int) -> FloatArray:
    """Connected caveman graph: ``n_agents/(k+1)`` cliques of ``k + 1`` nodes (Watts 1999)."""
    import networkx as nx

    n_agents, k = _check_caveman(n_agents, k)
    n_cliques = n_agents // (k + 1)
    if n_cliques == 1:
        return all_to_all(n_agents - 1)
    g = nx.connected_caveman_graph(n_cliques, k + 1)
    return from_networkx(g)


# --------------------------------------------------------------------------- random


def _check_random(n_agents: int, k: int) -> tuple[int, int]:
    n_agents = _int_param("n_agents", n_agents, 3)
    k = _int_param("k", k, 1)
    if k >= n_agents:
        raise AnalysisError(f"random regular degree k must be < n_agents = {n_agents}, got {k}")
    if (n_agents * k) % 2:
        raise AnalysisError(
            f"random regular graph needs n_agents·k even, got n_agents = {n_agents}, k = {k}"
        )
    return n_agents, k


def random_regular(n_agents: int, k: int, seed: int = 0) -> FloatArray:
    """A seeded uniformly random ``k``-regular graph on ``n_agents`` nodes."""
    import networkx as nx

    n_agents, k = _check_random(n_agents, k)
    if k == n_agents - 1:
        return all_to_all(n_agents - 1)
    complement = k > (n_agents - 1) // 2
    d = n_agents - 1 - k if complement else k
    a = np.zeros((n_agents, n_agents))
    if d > 0:
        a = from_networkx(nx.random_regular_graph(d, n_agents, seed=int(seed)))
    if complement:
        a = 1.0 - a - np.eye(n_agents)
    return a


# --------------------------------------------------------------------------- models


def validate_model_k(model: str, n_followers: int, k: int) -> None:
    """Raise AnalysisError unless ``k`` is a valid degree of ``model`` with N followers."""
    n = _int_param("n", n_followers, 1)
    if model == "ring":
        _check_ring(n, k)
    elif model == "mesh":
        _check_mesh(n + 1, k)
    elif model == "caveman":
        _check_caveman(n + 1, k)
    elif model == "random":
        _check_random(n + 1, k)
    else:
        raise AnalysisError(f"model must be one of {', '.join(MODELS)}, got {model!r}")


def model_ks(model: str, n_followers: int) -> NDArray[np.int64]:
    """Every valid degree of ``model`` with N followers (``N + 1`` agents), ascending."""
    n = _int_param("n", n_followers, 1)
    if model == "ring":
        ks = list(range(2, n + 1, 2))
        if n % 2:
            ks.append(n)
    elif model == "mesh":
        side = mesh_side(n + 1)
        ks = list(range(4, mesh_orbits(side).k_max + 1, 4))
        if not ks or ks[-1] != n:
            ks.append(n)
    elif model == "caveman":
        ks = [k for k in range(2, n + 1) if (n + 1) % (k + 1) == 0]
    elif model == "random":
        ks = [k for k in range(2, n + 1) if ((n + 1) * k) % 2 == 0]
    else:
        raise AnalysisError(f"model must be one of {', '.join(MODELS)}, got {model!r}")
    if not ks:
        raise AnalysisError(f"model {model!r} has no valid degree with N = {n}")
    return np.array(ks, dtype=np.int64)


def model_adjacency(model: str, n_followers: int, k: int, seed: int = 0) -> FloatArray:
    """Adjacency of ``model`` with N followers (``N + 1`` agents) and degree ``k``."""
    validate_model_k(model, n_followers, k)
    n_agents = int(n_followers) + 1
    if model == "ring":
        return ring(n_followers, k)
    if model == "mesh":
        return mesh(n_agents, k)
    if model == "caveman":
        return caveman(n_agents, k)
    return random_regular(n_agents, k, seed=seed)
