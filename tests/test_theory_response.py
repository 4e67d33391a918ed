"""Response engine: fast paths vs the dense reference vs python-control, and sanity.

python-control is the independent check: its state space is built here, entry by
entry, from the paper's definition (Methods, Eq. local-consensus), not from the
project's ``consensus_matrix``, and evaluated by ``frequency_response`` (one call
over every ω, python-control's own solver).
"""

from __future__ import annotations

import control
import networkx as nx
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from marabunta.errors import AnalysisError
from marabunta.lab import theory as th

RTOL = 1e-9


def rel_err(a: np.ndarray, b: np.ndarray) -> float:
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-300)))


def paper_state_space(adjacency: np.ndarray, leader: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A = W_F and B = W_L of the paper (ω0 = 1), written out from its definition.

    dx_i/dt = (1/k_i) Σ_j a_ij (x_j − x_i), k_i = Σ_j a_ij, for every follower i; the
    leader's x is the input u.  An agent without neighbours (k_i = 0) does not move.
    """
    a = np.asarray(adjacency, dtype=float)
    followers = [i for i in range(a.shape[0]) if i != leader]
    n = len(followers)
    big_a = np.zeros((n, n))
    big_b = np.zeros((n, 1))
    for r, i in enumerate(followers):
        k_i = sum(a[i, j] for j in range(a.shape[0]))
        if k_i == 0:
            continue
        big_a[r, r] -= 1.0  # −(1/k_i) Σ_j a_ij x_i
        for c, j in enumerate(followers):
            big_a[r, c] += a[i, j] / k_i
        big_b[r, 0] = a[i, leader] / k_i
    return big_a, big_b


def h2_control(adjacency: np.ndarray, omega: np.ndarray, leader: int = 0) -> np.ndarray:
    """Σ_i |h_i(ω)|² from python-control's frequency response of (A, B, C = I, D = 0)."""
    big_a, big_b = paper_state_space(adjacency, leader)
    n = big_a.shape[0]
    sys = control.ss(big_a, big_b, np.eye(n), np.zeros((n, 1)))
    om = np.asarray(omega, dtype=float)
    order = np.argsort(om)
    resp = control.frequency_response(sys, om[order], squeeze=False)
    h2 = np.empty(om.size)
    h2[order] = (resp.magnitude[:, 0, :] ** 2).sum(axis=0)
    return h2


def random_frequencies(rng: np.random.Generator, size: int = 7) -> np.ndarray:
    return 10.0 ** rng.uniform(-3.5, 1.0, size)


def random_graph(rng: np.random.Generator, n: int, p: float, weighted: bool) -> np.ndarray:
    a = (rng.random((n, n)) < p).astype(float)
    a = np.triu(a, 1)
    a = a + a.T
    if weighted:
        w = rng.uniform(0.2, 2.0, (n, n))
        a = a * (w + w.T)
    return a


# --------------------------------------------------------------------------- agreement


@pytest.mark.parametrize("seed", range(6))
def test_eig_path_matches_dense_and_control_on_random_graphs(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(8, 40))
    a = random_graph(rng, n, p=float(rng.uniform(0.15, 0.6)), weighted=bool(seed % 2))
    leader = int(rng.integers(n))
    om = random_frequencies(rng)
    dense = th.h2_dense(a, om, leader=leader)
    assert rel_err(th.h2_eig(a, om, leader=leader), dense) < RTOL
    assert rel_err(h2_control(a, om, leader=leader), dense) < RTOL
    assert rel_err(th.h2(a, om, leader=leader), dense) < RTOL


@pytest.mark.parametrize("seed", range(3))
def test_dense_matches_control_on_directed_graphs(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    n = 25
    a = (rng.random((n, n)) < 0.3).astype(float)
    np.fill_diagonal(a, 0)
    om = random_frequencies(rng)
    assert rel_err(th.h2_dense(a, om), h2_control(a, om)) < RTOL
    assert rel_err(th.h2(a, om), h2_control(a, om)) < RTOL
    with pytest.raises(AnalysisError, match="symmetric"):
        th.h2_eig(a, om)


@pytest.mark.parametrize(("n", "k"), [(20, 2), (20, 6), (21, 4), (21, 21), (30, 30), (45, 12)])
def test_ring_closed_form_matches_dense_and_control(n: int, k: int) -> None:
    rng = np.random.default_rng(n * 100 + k)
    om = random_frequencies(rng)
    a = th.ring(n, k)
    dense = th.h2_dense(a, om)
    assert rel_err(th.h2_ring(n, k, om), dense) < RTOL
    assert rel_err(th.h2_ring_sweep(n, [k], om)[0], dense) < RTOL
    assert rel_err(th.h2_eig(a, om), dense) < RTOL
    assert rel_err(th.h2_circulant(a[0], om), dense) < RTOL
    assert rel_err(h2_control(a, om), dense) < RTOL


def test_ring_sweep_matches_dense_for_every_k() -> None:
    n = 101
    ks = np.concatenate([th.model_ks("ring", n)[::-5], [2]])  # unsorted order is kept
    om = np.geomspace(1e-4, 10, 23)
    sweep = th.h2_ring_sweep(n, ks, om)
    ref = np.array([th.h2_dense(th.ring(n, int(k)), om) for k in ks])
    assert sweep.shape == (ks.size, om.size)
    assert rel_err(sweep, ref) < RTOL


def test_large_ring_closed_form_matches_the_eigen_path() -> None:
    """N = 600: the closed form against LAPACK's tridiagonal eigensolver on the matrix."""
    n = 600
    om = np.geomspace(1e-5, 3, 11)
    for k in (2, 30, 300, n):
        assert rel_err(th.h2_ring(n, k, om), th.h2_eig(th.ring(n, k), om)) < 1e-8, k


def test_huge_all_to_all_ring_is_cheap() -> None:
    """k = N = 65,536 (issue 6): O(N) memory, and the first-order low-pass N/(1 + (Nω)²)."""
    n = 65_536
    om = np.array([1e-6, 1e-4, 1e-2])
    assert rel_err(th.h2_ring(n, n, om), n / (1 + (n * om) ** 2)) < 1e-9
    assert rel_err(th.h2_ring_sweep(n, [n], om)[0], n / (1 + (n * om) ** 2)) < 1e-9


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    n=st.integers(3, 40),
    half_k=st.integers(1, 20),
    log_omega=st.lists(st.floats(-4, 1.5), min_size=1, max_size=4),
)
def test_ring_fast_path_matches_dense_property(n: int, half_k: int, log_omega: list) -> None:
    k = min(2 * half_k, n - (n % 2))
    om = 10.0 ** np.array(log_omega)
    assert rel_err(th.h2_ring(n, k, om), th.h2_dense(th.ring(n, k), om)) < RTOL


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(6, 30), weighted=st.booleans())
def test_eig_path_matches_dense_property(seed: int, n: int, weighted: bool) -> None:
    rng = np.random.default_rng(seed)
    a = random_graph(rng, n, p=0.35, weighted=weighted)
    om = random_frequencies(rng, 3)
    assert rel_err(th.h2_eig(a, om), th.h2_dense(a, om)) < RTOL


@pytest.mark.parametrize(("side", "k"), [(5, 4), (5, 12), (5, 24), (6, 8), (6, 32), (6, 35)])
def test_mesh_spectrum_matches_dense(side: int, k: int) -> None:
    om = random_frequencies(np.random.default_rng(side + k))
    a = th.mesh(side * side, k)
    dense = th.h2_dense(a, om)
    assert rel_err(th.h2_model("mesh", side * side - 1, k, om), dense) < RTOL
    assert rel_err(th.h2_eig(a, om), dense) < RTOL


def test_mesh_sweep_in_any_order_matches_dense() -> None:
    """The running orbit sum over sorted degrees, returned in the caller's order."""
    side = 7
    n = side * side - 1
    ks = th.model_ks("mesh", n)
    rng = np.random.default_rng(3)
    ks = rng.permutation(ks)
    om = np.geomspace(1e-3, 5, 7)
    sweep = th.h2_mesh_sweep(n, ks, om)
    ref = np.array([th.h2_dense(th.mesh(side * side, int(k)), om) for k in ks])
    assert rel_err(sweep, ref) < RTOL


@pytest.mark.parametrize(("n_agents", "k"), [(12, 2), (12, 3), (24, 5), (30, 29), (40, 4)])
def test_caveman_eigen_path_matches_dense_and_control(n_agents: int, k: int) -> None:
    om = random_frequencies(np.random.default_rng(k))
    a = th.caveman(n_agents, k)
    dense = th.h2_dense(a, om)
    assert rel_err(th.h2_model("caveman", n_agents - 1, k, om), dense) < RTOL
    assert rel_err(h2_control(a, om), dense) < RTOL


def test_random_regular_average_matches_dense() -> None:
    om = np.geomspace(1e-3, 3, 5)
    got = th.h2_model("random", 30, 4, om, seed=7, samples=3)
    ref = np.mean([th.h2_dense(th.random_regular(31, 4, seed=7 + j), om) for j in range(3)], axis=0)
    assert rel_err(got, ref) < RTOL


def test_circulant_weighted_matches_dense() -> None:
    rng = np.random.default_rng(5)
    m = 17
    half = rng.uniform(0, 1, m // 2)
    c = np.concatenate([[0.0], half, half[::-1]])
    full = np.array([np.roll(c, i) for i in range(m)])
    om = random_frequencies(rng)
    assert rel_err(th.h2_circulant(c, om), th.h2_dense(full, om)) < RTOL
    assert rel_err(th.h2_circulant(c, om), th.h2_dense(full, om, leader=5)) < RTOL


@pytest.mark.parametrize("c0", [0.5, 2.0])
def test_circulant_self_weight_matches_dense(c0: float) -> None:
    """c_0 > 0: a self-weight slows each agent (it counts in the normalisation Σc, as a
    diagonal entry of A does in D⁻¹A); the dense solve on the full matrix is the reference."""
    rng = np.random.default_rng(11)
    m = 16
    half = rng.uniform(0.2, 1, m // 2 - 1)
    c = np.concatenate([[c0], half, [rng.uniform(0.2, 1)], half[::-1]])
    full = np.array([np.roll(c, i) for i in range(m)])
    om = np.concatenate([random_frequencies(rng), [0.0, 0.3]])
    got = th.h2_circulant(c, om)
    assert rel_err(got, th.h2_dense(full, om)) < RTOL
    assert rel_err(got, th.h2_dense(full, om, leader=3)) < RTOL
    no_self = c.copy()
    no_self[0] = 0.0
    assert abs(th.h2_circulant(no_self, 0.3) - got[-1]) > 0.1 * got[-1]  # c_0 matters here


def test_high_frequency_keeps_relative_accuracy() -> None:
    om = np.array([10.0, 100.0, 1000.0])
    n, k = 40, 40  # all-to-all: H² ~ 1/(N ω²), the smallest responses
    exact = n / (1.0 + (n * om) ** 2)
    assert rel_err(th.h2_ring(n, k, om), exact) < 1e-11
    assert rel_err(th.h2_dense(th.ring(n, 10), om), th.h2_ring(n, 10, om)) < RTOL


# --------------------------------------------------------------------------- sanity


@pytest.mark.parametrize(
    "a",
    [th.ring(30, 4), th.mesh(25, 8), th.caveman(24, 3), th.random_regular(20, 5, seed=1)],
    ids=["ring", "mesh", "caveman", "random"],
)
def test_h2_at_zero_is_n_on_connected_graphs(a: np.ndarray) -> None:
    n = a.shape[0] - 1
    assert th.h2_dense(a, 0.0) == pytest.approx(n, rel=1e-12)
    assert th.h2_eig(a, 0.0) == pytest.approx(n, rel=1e-12)
    assert th.h2_eig(a, 1e-9) == pytest.approx(n, rel=1e-9)


def test_h2_ring_at_zero_is_n() -> None:
    for n, k in [(2048, 2), (2048, 30), (2048, 2048), (99, 99)]:
        assert th.h2_ring(n, k, 0.0) == pytest.approx(n, rel=1e-12)
        assert th.h2_ring(n, k, 1e-12) == pytest.approx(n, rel=1e-9)


def test_disconnected_graph_limits() -> None:
    a = np.zeros((7, 7))
    for i, j in [(0, 1), (1, 2), (3, 4), (4, 5)]:  # leader with 2 followers; 3 cut off; 6 alone
        a[i, j] = a[j, i] = 1.0
    om = np.array([0.0, 1e-3, 0.5])
    dense = th.h2_dense(a, om)
    assert dense[0] == pytest.approx(2.0)
    assert rel_err(th.h2_eig(a, om), dense) < RTOL
    h = th.response_dense(a, 0.5)
    assert np.all(h[2:] == 0)


def test_all_to_all_is_first_order_low_pass() -> None:
    n = 64
    om = np.geomspace(1e-4, 10, 40)
    a = th.all_to_all(n)
    expected = n / (1.0 + (n * om) ** 2)  # h_i = (1/N)/(iω + 1/N): cutoff 1/N
    assert rel_err(th.h2_dense(a, om), expected) < 1e-12
    assert rel_err(th.h2_ring(n, n, om), expected) < 1e-12
    assert rel_err(th.h2_ring(n + 1, n + 1, om), (n + 1) / (1 + ((n + 1) * om) ** 2)) < 1e-12
    # -3 dB point of H²/N at ω = ω0/N, for any ω0
    assert th.h2_ring(n, n, 2.0 / n, omega0=2.0) == pytest.approx(n / 2)


@pytest.mark.parametrize("seed", range(4))
def test_individual_gains_bounded_by_one(seed: int) -> None:
    rng = np.random.default_rng(seed)
    a = random_graph(rng, 30, 0.2, weighted=True)
    if seed % 2:
        a = (rng.random((30, 30)) < 0.2).astype(float)
    h = th.response_dense(a, random_frequencies(rng, 20))
    assert np.all(np.abs(h) <= 1 + 1e-12)


def test_omega0_rescales_frequency() -> None:
    a = th.caveman(12, 3)
    om = np.array([0.05, 0.5, 5.0])
    assert rel_err(th.h2(a, om, omega0=2.5, method="eig"), th.h2_dense(a, om / 2.5)) < RTOL
    assert rel_err(th.h2_ring(30, 6, om, omega0=2.5), th.h2_ring(30, 6, om / 2.5)) < 1e-14


def test_shapes_scalar_and_array() -> None:
    assert np.ndim(th.h2_ring(10, 2, 0.1)) == 0
    assert th.h2_ring(10, 2, [[0.1, 0.2]]).shape == (1, 2)
    assert th.response_dense(th.ring(10, 2), [0.1, 0.2, 0.3]).shape == (3, 10)
    assert th.response_dense(th.ring(10, 2), 0.1).shape == (10,)
    assert th.h2_model("ring", 10, 4, [0.1, 0.2]).shape == (2,)


def test_leader_choice_and_networkx_input() -> None:
    g = nx.path_graph(6)
    om = np.array([0.1, 1.0])
    mid = th.h2(g, om, leader=2)
    end = th.h2(g, om, leader=0)
    assert np.all(mid > end)  # a central leader responds better
    assert rel_err(th.h2_eig(g, om, leader=2), mid) < RTOL


# --------------------------------------------------------------------------- graphs


def test_graph_models_have_documented_degrees() -> None:
    assert np.all(th.ring(20, 6).sum(axis=1) == 6)
    assert np.all(th.mesh(36, 20).sum(axis=1) == 20)
    m = th.mesh(49, 48)
    assert np.array_equal(m, th.all_to_all(48))
    deg = th.caveman(40, 4).sum(axis=1)  # 8 cliques of 5: degrees k-1, k, k+1
    assert sorted(np.unique(deg)) == [3, 4, 5]
    assert (deg == 5).sum() == 8 and (deg == 3).sum() == 8
    assert nx.is_connected(nx.from_numpy_array(th.caveman(40, 4)))
    r = th.random_regular(31, 6, seed=2)
    assert np.all(r.sum(axis=1) == 6) and np.array_equal(r, r.T)
    assert np.array_equal(r, th.random_regular(31, 6, seed=2))
    dense = th.random_regular(31, 24, seed=2)  # complement path
    assert np.all(dense.sum(axis=1) == 24) and np.all(np.diag(dense) == 0)
    for a in (th.ring(20, 6), th.mesh(36, 8), th.caveman(24, 3)):
        assert np.array_equal(a, a.T) and np.all(np.diag(a) == 0)


def test_mesh_neighbourhoods_are_distance_shells() -> None:
    side = 9
    a = th.mesh(side * side, 12)  # d² = 1, 2, 4
    nb = np.flatnonzero(a[0])
    x, y = np.divmod(nb, side)
    x = np.where(x > side // 2, x - side, x)
    y = np.where(y > side // 2, y - side, y)
    assert sorted(set((x**2 + y**2).tolist())) == [1, 2, 4]


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: th.ring(10, 3), "even"),
        (lambda: th.ring(10, 12), "k must be <="),
        (lambda: th.ring(0, 2), "n_followers"),
        (lambda: th.mesh(24, 4), "square"),
        (lambda: th.mesh(25, 6), "multiple of 4"),
        (lambda: th.caveman(21, 4), "divide"),
        (lambda: th.random_regular(11, 3), "even"),
        (lambda: th.h2_ring(10, 2, -1.0), "omega"),
        (lambda: th.h2_ring(10, 2, np.nan), "omega"),
        (lambda: th.h2_ring(10, 2, 1.0, omega0=0), "omega0"),
        (lambda: th.h2(th.ring(10, 2), 1.0, leader=11), "leader"),
        (lambda: th.h2(th.ring(10, 2), 1.0, method="fast"), "method"),
        (lambda: th.h2([[0, 1, 1]], 1.0), "square"),
        (lambda: th.h2_model("tree", 10, 2, 1.0), "model"),
        (lambda: th.h2_model("random", 10, 2, 1.0, samples=0), "samples"),
    ],
)
def test_invalid_requests_raise_analysis_error(call, match: str) -> None:
    with pytest.raises(AnalysisError, match=match):
        call()
