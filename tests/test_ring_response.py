"""The robot side's ring closed form (numpy only) against independent references.

References: the paper's sum over neighbours evaluated directly in extended
precision, numpy's symmetric eigensolver on the matrix W, and the lab's dense
reference H(ω) = (iω − W_F)⁻¹ W_L (one complex LU solve per ω).
"""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest

from marabunta.errors import AnalysisError
from marabunta.lab.theory import response
from marabunta.model import ring_response as rr

RTOL = 1e-9


def paper_w(n: int, k: int) -> np.ndarray:
    """w_ij = a_ij/k − δ_ij of the ring (ω0 = 1), built entry by entry from |i − j| mod M."""
    m = n + 1
    w = -np.eye(m)
    for i in range(m):
        for j in range(m):
            d = min((i - j) % m, (j - i) % m)
            if i != j and (k == n or d <= k // 2):
                w[i, j] = 1.0 / k
    return w


def rel_err(a: np.ndarray, b: np.ndarray) -> float:
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-300)))


def direct_mu(n: int, k: int) -> np.ndarray:
    """μ_m = −(4/k) Σ_{d ≤ k/2} sin²(πmd/M) term by term in long double (the definition)."""
    m = n + 1
    modes = np.arange(1, m // 2 + 1, dtype=np.longdouble)
    d = np.arange(1, k // 2 + 1, dtype=np.longdouble)
    s = np.sin(np.pi * np.outer(modes, d) / m)
    return np.asarray(-(4 / np.longdouble(k)) * (s * s).sum(axis=1), dtype=float)


@pytest.mark.parametrize("n", [2, 3, 10, 11, 64, 101, 1000, 2047])
def test_eigenvalues_match_the_direct_sum_to_full_relative_precision(n: int) -> None:
    ks = list(range(2, n + 1, 2))
    if n > 200:
        ks = ks[:8] + ks[-2:] + ks[::151]
    mu = rr.ring_mu(n, ks)
    for row, k in zip(mu, ks, strict=True):
        # relative precision also on the slow modes (μ ~ 1e-6 at N = 2047): a few ulp
        assert rel_err(row, direct_mu(n, k)) < 1e-14, k


@pytest.mark.parametrize(("n", "k"), [(10, 2), (10, 10), (11, 11), (20, 6), (31, 30), (64, 64)])
def test_eigenvalues_match_numpy_eigvalsh_of_w(n: int, k: int) -> None:
    mu, mult = rr.ring_eigenvalues(n, k)
    spectrum = np.sort(np.concatenate([[0.0], np.repeat(mu, mult.astype(int))]))
    assert spectrum.size == n + 1
    assert np.allclose(spectrum, np.linalg.eigvalsh(paper_w(n, k)), rtol=0, atol=1e-13)


@pytest.mark.parametrize(
    ("n", "k"), [(4, 2), (10, 2), (10, 4), (10, 10), (11, 11), (21, 20), (45, 12), (100, 100)]
)
def test_h2_matches_the_dense_reference(n: int, k: int) -> None:
    om = np.geomspace(1e-4, 30, 37)
    dense = response.h2_dense((paper_w(n, k) > 0).astype(float), om)  # a_ij of W
    assert rel_err(rr.h2_ring(n, k, om), dense) < RTOL
    assert rel_err(rr.h2_ring_sweep(n, [k], om)[0], dense) < RTOL


def test_sweep_over_every_k_in_any_order_matches_dense() -> None:
    n = 64
    ks = np.array([*range(2, n + 1, 2)])[::-1]
    om = np.geomspace(1e-3, 5, 9)
    sweep = rr.h2_ring_sweep(n, ks, om)
    ref = np.array([response.h2_dense(rr.ring_adjacency(n, int(k)), om) for k in ks])
    assert sweep.shape == (ks.size, om.size)
    assert rel_err(sweep, ref) < RTOL


def test_adjacency_is_the_ring_of_the_paper() -> None:
    for n, k in [(10, 2), (10, 6), (9, 9), (12, 12)]:
        a = rr.ring_adjacency(n, k)
        assert np.array_equal(a, (paper_w(n, k) > 0).astype(float))
        assert np.all(a.sum(axis=1) == k)


def test_omega0_and_shapes() -> None:
    om = np.array([[0.05, 0.5], [5.0, 0.0]])
    assert rr.h2_ring(30, 6, om, omega0=2.5).shape == (2, 2)
    assert rel_err(rr.h2_ring(30, 6, om, omega0=2.5), rr.h2_ring(30, 6, om / 2.5)) < 1e-15
    assert rr.h2_ring(30, 6, 0.0) == pytest.approx(30, rel=1e-14)  # H²(0) = N


def test_all_to_all_at_65536_followers_in_o_n_memory() -> None:
    """k = N at N = 65,536: the first-order low-pass N/(1 + (Nω)²) within 32 MB of memory."""
    n = 65_536
    om = np.array([1e-6, 1e-5, 1e-3, 0.1])
    tracemalloc.start()
    try:
        got = rr.h2_ring(n, n, om)
        got2 = rr.h2_ring(n, 2, om[:1])
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert rel_err(got, n / (1 + (n * om) ** 2)) < 1e-9
    assert got2[0] > 0
    assert peak < 32 * 2**20, peak  # a dense (M/2)² array would be 8 GiB


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: rr.ring_mu(10, [3]), "even"),
        (lambda: rr.ring_mu(10, [12]), "k must be <="),
        (lambda: rr.ring_mu(0, [2]), "n_followers"),
        (lambda: rr.ring_mu(10, []), "non-empty"),
        (lambda: rr.h2_ring(10, 2, -1.0), "omega must be finite"),
        (lambda: rr.h2_ring(10, 2, np.nan), "omega must be finite"),
        (lambda: rr.h2_ring(10, 2, 1.0, omega0=0), "omega0"),
        (lambda: rr.h2_ring(10, 2.5, 1.0), "k must be an integer"),
        (lambda: rr.h2_ring(10, 2, "fast"), "omega must be numeric"),
    ],
)
def test_invalid_requests(call, match: str) -> None:
    with pytest.raises(AnalysisError, match=match):
        call()
