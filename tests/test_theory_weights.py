"""Distance-parametrised ring weights: fast circulant H^2, its gradient, the optimiser."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from marabunta.errors import AnalysisError
from marabunta.lab.theory import response
from marabunta.lab.theory import weights as wt


def _dense_h2(W: np.ndarray, omega: float) -> float:
    h = np.linalg.solve(1j * omega * np.eye(W.shape[0] - 1) - W[1:, 1:], W[1:, 0])
    return float(np.sum(np.abs(h) ** 2))


def _distance_ring(c: np.ndarray, n: int) -> np.ndarray:
    """W of the Methods' linear parametrisation, w_ij = c_{d(i,j)}, w_ii = −Σ_j w_ij, by hand."""
    m = n + 1
    W = np.zeros((m, m))
    for i in range(m):
        for j in range(m):
            d = min(abs(i - j), m - abs(i - j))
            if d:
                W[i, j] = c[d - 1]
        W[i, i] = -W[i].sum()
    return W


def _unweighted_ring_h2(n: int, k: int, omega: float) -> float:
    """H² of the k-ring from the paper's W = D⁻¹A − I, built by hand (k = N: all-to-all)."""
    m = n + 1
    A = np.zeros((m, m))
    for i in range(m):
        for j in range(m):
            d = min(abs(i - j), m - abs(i - j))
            A[i, j] = float(0 < d and (k == n or d <= k // 2))
    return _dense_h2(A / A.sum(axis=1)[:, None] - np.eye(m), omega)


def _random_profile(rng: np.random.Generator, n: int, omega0: float = 1.0) -> np.ndarray:
    nd = wt.distance_multiplicities(n)
    c = rng.random(nd.size)
    return omega0 * c / (c @ nd)


@pytest.mark.parametrize("n", [5, 6, 17, 40])
@pytest.mark.parametrize("omega", [1e-3, 0.07, 0.9, 6.0])
def test_circulant_h2_matches_dense(n: int, omega: float) -> None:
    rng = np.random.default_rng(n)
    c = _random_profile(rng, n)
    W = wt.ring_weight_matrix(c, n)
    assert np.allclose(W.sum(axis=1), 0.0)
    assert wt.h2_circulant(c, n, omega) == pytest.approx(_dense_h2(W, omega), rel=1e-9)


def test_circulant_h2_matches_response_engine() -> None:
    n = 24
    omega = np.array([0.01, 0.3, 2.0])
    # Distance weights are not degree-normalised, so compare with the engine on the
    # unweighted Heaviside profile (W = D^-1 A - I) instead.
    c = wt.heaviside_profile(n, 6)
    W = wt.ring_weight_matrix(c, n)
    A = (W > 0).astype(float)
    h = np.asarray(response.response_dense(A, omega))
    ours = [wt.h2_circulant(c, n, om) for om in omega]
    assert np.allclose(np.sum(np.abs(h) ** 2, axis=1), ours, rtol=1e-9)


def test_circulant_h2_matches_a_hand_built_weighted_ring() -> None:
    """On the constraint (rows sum to zero) the profile is a degree-normalised weighted ring:
    both circulant paths (weights.h2_circulant, response.h2_circulant) against a dense solve."""
    rng = np.random.default_rng(11)
    for n in (9, 16):
        c = _random_profile(rng, n)
        first_row = np.zeros(n + 1)
        d = np.minimum(np.arange(1, n + 1), n + 1 - np.arange(1, n + 1))
        first_row[1:] = c[d - 1]
        omega = np.array([0.02, 0.5])
        ref = [_dense_h2(_distance_ring(c, n), om) for om in omega]
        assert np.allclose([wt.h2_circulant(c, n, om) for om in omega], ref, rtol=1e-9)
        assert np.allclose(response.h2_circulant(first_row, omega), ref, rtol=1e-9)


def test_unweighted_k_star_is_the_dense_argmax() -> None:
    n = 64
    ks = [*range(2, n, 2), n]
    for omega in (0.005, 0.05, 0.5):
        dense = [_unweighted_ring_h2(n, k, omega) for k in ks]
        assert wt.unweighted_k_star(n, omega) == ks[int(np.argmax(dense))], omega


def test_heaviside_profile_is_the_unweighted_ring() -> None:
    n = 12
    for k in (2, 4, 8, 12):
        c = wt.heaviside_profile(n, k)
        A = (wt.ring_weight_matrix(c, n) > 0).astype(int)
        assert np.all(A.sum(axis=1) == k)
        assert np.allclose(c @ wt.distance_multiplicities(n), 1.0)


@pytest.mark.parametrize("n", [7, 10, 31])
@pytest.mark.parametrize("omega", [0.004, 0.2, 3.0])
def test_circulant_gradient_matches_finite_differences_and_dense(n: int, omega: float) -> None:
    rng = np.random.default_rng(10 * n)
    c = _random_profile(rng, n) * 1.3  # off the constraint: the formula holds for any c
    h2, g = wt.h2_circulant_grad(c, n, omega)
    eps = 1e-6 * max(1.0, float(np.max(c)))
    fd = np.empty_like(c)
    for d in range(c.size):
        e = np.zeros_like(c)
        e[d] = eps
        fd[d] = (wt.h2_circulant(c + e, n, omega) - wt.h2_circulant(c - e, n, omega)) / (2 * eps)
    scale = float(np.max(np.abs(g)))
    assert np.max(np.abs(fd - g)) <= 1e-6 * scale
    h2d, gd = wt.ring_distance_gradient_dense(c, n, omega)
    assert h2d == pytest.approx(h2, rel=1e-9)
    assert np.allclose(gd, g, rtol=1e-8, atol=1e-10 * scale)


def test_dense_gradient_general_matrix() -> None:
    """dH^2/dw_ij of the Methods (corrected ordering) on a random non-symmetric W."""
    rng = np.random.default_rng(7)
    n, omega, leader = 6, 0.4, 2
    W = rng.random((n, n))
    np.fill_diagonal(W, -1.0)
    _, G = wt.h2_gradient_dense(W, omega, leader=leader)
    assert np.all(G[leader] == 0.0)
    eps = 1e-6
    for i in range(n):
        for j in range(n):
            if i == leader:
                continue
            E = np.zeros_like(W)
            E[i, j] = eps
            hp = wt.h2_gradient_dense(W + E, omega, leader)[0]
            hm = wt.h2_gradient_dense(W - E, omega, leader)[0]
            assert (hp - hm) / (2 * eps) == pytest.approx(G[i, j], rel=1e-5, abs=1e-9)


def test_omega0_is_a_time_scale() -> None:
    rng = np.random.default_rng(1)
    n = 15
    c = _random_profile(rng, n)
    assert wt.h2_circulant(2.5 * c, n, 0.75, omega0=2.5) == pytest.approx(
        wt.h2_circulant(c, n, 0.3), rel=1e-12
    )


@settings(max_examples=40, deadline=None)
@given(st.integers(min_value=2, max_value=60).map(lambda h: 2 * h), st.data())
def test_heaviside_fit_recovers_steps(n: int, data: st.DataObject) -> None:
    k = data.draw(st.sampled_from([*range(2, n, 2), n]))
    assert wt.heaviside_fit(wt.heaviside_profile(n, k), n) == k


def test_heaviside_fit_odd_ring() -> None:
    n = 9  # N+1 = 10 agents: the antipode (d = 5) is counted once
    assert wt.heaviside_fit(wt.heaviside_profile(n, 9), n) == 9
    assert wt.heaviside_fit(wt.heaviside_profile(n, 4), n) == 4


def test_all_to_all_is_optimal_at_low_frequency() -> None:
    n = 128
    omega = 0.005
    assert wt.unweighted_k_star(n, omega) == n
    r = wt.optimise_ring_weights(n, omega)
    assert r.converged
    assert r.k_eff == n
    assert np.allclose(r.c, 1.0 / n, rtol=1e-4)
    assert r.h2 == pytest.approx(n / (1 + (n * omega) ** 2), rel=1e-9)


@pytest.mark.parametrize("omega", [0.03, 0.1, 0.3])
def test_high_frequency_profile_decreases_and_matches_unweighted_k_star(omega: float) -> None:
    n = 256
    r = wt.optimise_ring_weights(n, omega)
    nd = wt.distance_multiplicities(n)
    assert r.converged
    assert np.all(r.c >= 0)
    assert r.c @ nd == pytest.approx(1.0, rel=1e-12)
    # A plateau that falls off with distance: the exact optimum has a slight hump
    # (a few per cent) before the edge, then decreases monotonically to zero.
    peak = int(np.argmax(r.c))
    assert r.c[peak] <= 1.1 * r.c[0]
    assert np.all(np.diff(r.c[peak:]) <= 1e-9)
    assert r.c[-1] == 0.0
    k_star = wt.unweighted_k_star(n, omega)
    assert abs(r.k_eff - k_star) <= 2
    # Weights can only help: at least the best unweighted ring.
    best_unweighted = _unweighted_ring_h2(n, k_star, omega)
    assert r.h2 >= best_unweighted * (1 - 1e-9)
    assert r.h2 == pytest.approx(_dense_h2(_distance_ring(r.c, n), omega), rel=1e-9)


def test_errors() -> None:
    with pytest.raises(AnalysisError, match="omega must be a finite positive frequency"):
        wt.h2_circulant(np.ones(3), 6, 0.0)
    with pytest.raises(AnalysisError, match="c must have length D = 3 for N = 6"):
        wt.h2_circulant(np.ones(2), 6, 0.1)
    with pytest.raises(AnalysisError, match="n_followers must be an integer >= 2"):
        wt.optimise_ring_weights(1, 0.1)
    with pytest.raises(AnalysisError, match="k must be even in"):
        wt.heaviside_profile(10, 3)


def test_figure_smoke(tmp_path) -> None:
    seen: list[float] = []
    paths = wt.figure_2_top_right(
        tmp_path,
        lambda f, msg: seen.append(f),
        n_followers=64,
        profile_omegas=(0.01, 0.3),
        k_omegas=[0.01, 0.3],
    )
    assert all(p.exists() for p in paths)
    assert seen[-1] == 1.0
    rows = paths[1].read_text().splitlines()
    assert rows[0].startswith("omega,k_eff")
    assert len(rows) == 3
