"""Structure optimisation by simulated annealing on 11 agents (the "Annealing" must-show)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from marabunta.errors import AnalysisError
from marabunta.lab.theory import anneal as an
from marabunta.lab.theory import response


def _per_leader_reference(A: np.ndarray, omega: float, omega0: float = 1.0) -> float:
    """Direct (i omega - W_F)^{-1} W_L for each leader, W = omega0 (D^-1 A - I)."""
    n = A.shape[0]
    deg = A.sum(axis=1)
    W = omega0 * (A / np.where(deg > 0, deg, 1)[:, None] - np.eye(n))
    total = 0.0
    for leader in range(n):
        f = [i for i in range(n) if i != leader]
        h = np.linalg.solve(1j * omega * np.eye(n - 1) - W[np.ix_(f, f)], W[f, leader])
        total += float(np.sum(np.abs(h) ** 2))
    return total / n


def _random_graph(rng: np.random.Generator, n: int, p: float) -> np.ndarray:
    A = np.triu((rng.random((n, n)) < p).astype(float), 1)
    return A + A.T


@pytest.mark.parametrize("p", [0.15, 0.4, 0.9])
@pytest.mark.parametrize("omega", [0.01, 0.3, 2.0])
def test_objective_matches_per_leader_solves(p: float, omega: float) -> None:
    rng = np.random.default_rng(int(100 * p))
    for _ in range(3):
        A = _random_graph(rng, 9, p)  # sparse draws have isolated agents and several components
        got = an.leader_averaged_h2(A, omega, omega0=1.7)
        assert got == pytest.approx(_per_leader_reference(A, omega, 1.7), rel=1e-9)


def test_objective_matches_response_engine() -> None:
    rng = np.random.default_rng(5)
    A = _random_graph(rng, 8, 0.6)
    while np.any(A.sum(axis=1) == 0):
        A = _random_graph(rng, 8, 0.6)
    omega = np.array([0.05, 0.5])
    ref = np.zeros(2)
    for leader in range(8):
        h = np.asarray(response.response_dense(A, omega, leader=leader))
        ref += np.sum(np.abs(h) ** 2, axis=1) / 8
    assert np.allclose([an.leader_averaged_h2(A, om) for om in omega], ref, rtol=1e-9)


def test_objective_special_graphs_and_static_limit() -> None:
    n = 11
    K = np.ones((n, n)) - np.eye(n)
    for om in (0.05, 0.3):
        # All-to-all: first-order low-pass with cutoff omega0/N, whatever the leader.
        assert an.leader_averaged_h2(K, om) == pytest.approx((n - 1) / (1 + ((n - 1) * om) ** 2))
    assert an.leader_averaged_h2(np.zeros((n, n)), 0.2) == 0.0
    # Two disjoint triangles plus an isolated agent: components do not talk.
    A = np.zeros((7, 7))
    for a, b in [(0, 1), (1, 2), (0, 2), (3, 4), (4, 5), (3, 5)]:
        A[a, b] = A[b, a] = 1
    assert an.leader_averaged_h2(A, 0.0) == pytest.approx(12 / 7)
    assert an.leader_averaged_h2(A, 1e-7) == pytest.approx(12 / 7, rel=1e-9)
    batch = np.stack([K, np.zeros((n, n))])
    assert np.allclose(an.leader_averaged_h2(batch, 0.3), [an.leader_averaged_h2(K, 0.3), 0.0])


def test_objective_rejects_bad_graphs() -> None:
    with pytest.raises(AnalysisError, match="symmetric"):
        an.leader_averaged_h2(np.array([[0, 1], [0, 0]]), 0.1)  # directed
    with pytest.raises(AnalysisError, match="self-loops"):
        an.leader_averaged_h2(np.eye(3), 0.1)  # self-loops
    with pytest.raises(AnalysisError, match="unweighted"):
        an.leader_averaged_h2(0.5 * (np.ones((3, 3)) - np.eye(3)), 0.1)  # weighted
    with pytest.raises(AnalysisError, match="omega > 0"):
        an.anneal(11, 0.0, 10, 0)


def test_polish_reaches_a_single_toggle_local_optimum() -> None:
    rng = np.random.default_rng(0)
    A, f = an.polish(_random_graph(rng, 8, 0.5), 0.4)
    for i in range(8):
        for j in range(i + 1, 8):
            B = A.astype(float).copy()
            B[i, j] = B[j, i] = 1 - B[i, j]
            assert an.leader_averaged_h2(B, 0.4) <= f * (1 + 1e-12)


def test_anneal_is_deterministic_for_a_seed() -> None:
    a = an.anneal(8, 0.3, 300, seed=4, chains=3)
    b = an.anneal(8, 0.3, 300, seed=np.random.default_rng(4), chains=3)
    assert np.array_equal(a.adjacency, b.adjacency)
    assert a.objective == b.objective
    assert np.all(np.diff(a.history) >= 0)
    assert a.objective >= a.history[-1]
    assert a.mean_degree == pytest.approx(a.adjacency.sum() / 8)


SEEDS = (0, 1)


@pytest.fixture(scope="module")
def annealed() -> dict[float, an.AnnealResult]:
    """Best of two seeded runs (8 chains each) at each of the paper's frequencies."""
    best: dict[float, an.AnnealResult] = {}
    for om in an.PAPER_OMEGAS:
        runs = [an.anneal(11, om, 2500, seed=s, chains=8) for s in SEEDS]
        best[om] = max(runs, key=lambda r: r.objective)
    return best


def test_all_to_all_at_low_frequency(annealed: dict[float, an.AnnealResult]) -> None:
    K = np.ones((11, 11), dtype=np.int8) - np.eye(11, dtype=np.int8)
    assert np.array_equal(annealed[0.1].adjacency, K)
    assert np.array_equal(an.anneal(11, 0.05, 1000, seed=3).adjacency, K)


def test_mean_degree_falls_with_frequency(annealed: dict[float, an.AnnealResult]) -> None:
    degrees = [annealed[om].mean_degree for om in an.PAPER_OMEGAS]
    assert all(a > b for a, b in itertools.pairwise(degrees)), degrees


def test_annealer_beats_the_clique_partition_baseline(
    annealed: dict[float, an.AnnealResult],
) -> None:
    for om, r in annealed.items():
        _, baseline = an.best_clique_partition(11, om)
        assert r.objective >= baseline * (1 - 1e-12), om
        assert r.objective == pytest.approx(_per_leader_reference(r.adjacency, om), rel=1e-9)


def test_cluster_structure_at_high_frequency(annealed: dict[float, an.AnnealResult]) -> None:
    """Paper: clusters of four, three and two agents at omega = 0.4, 0.6 and 1."""
    s04 = an.cluster_summary(annealed[0.4].adjacency)
    s06 = an.cluster_summary(annealed[0.6].adjacency)
    s1 = an.cluster_summary(annealed[1.0].adjacency)
    assert s04["components"] == [4, 4, 3] and s04["disjoint_cliques"]
    assert s06["components"] == [3, 3, 3, 2] and s06["disjoint_cliques"]
    assert s1["components"] == [3, 2, 2, 2, 2]  # 11 is odd: one path of three
    assert s1["max_clique"] == 2


def test_figure_smoke(tmp_path) -> None:
    seen: list[str] = []
    paths = an.figure_2_bottom(
        tmp_path, lambda f, m: seen.append(m), omegas=(0.1, 1.0), steps=200, chains=2
    )
    assert all(p.exists() and p.stat().st_size > 0 for p in paths)
    assert len(seen) == 3
    summary = paths[1].read_text().splitlines()
    assert summary[0].startswith("omega,objective,mean_degree")
    assert len(summary) == 3
