"""Optimal degree, power-law fit, crossovers and the paper's frequencies."""

from __future__ import annotations

import numpy as np
import pytest

from marabunta.errors import AnalysisError
from marabunta.lab import theory as th
from marabunta.lab.theory import optimal


def test_k_star_matches_brute_force_dense() -> None:
    n = 40
    om = np.array([1e-3, 0.01, 0.05, 0.2, 1.0])
    ks = th.model_ks("ring", n)
    brute = np.array([th.h2_dense(th.ring(n, int(k)), om) for k in ks])
    expected = ks[np.argmax(brute, axis=0)]
    assert np.array_equal(optimal.k_star("ring", n, om), expected)
    assert optimal.k_star("ring", n, om.reshape(1, -1)).shape == (1, om.size)
    assert optimal.k_star("ring", n, 1e-4) == n  # all-to-all at low frequency
    assert optimal.k_star("ring", n, 5.0) == 2  # nearest neighbours at high frequency


def _brute_force(model: str, n: int, om: np.ndarray, ks=None, samples: int = 1) -> np.ndarray:
    """argmax over k of the dense H² (averaged over the seeded samples for random graphs)."""
    ks = th.model_ks(model, n) if ks is None else np.asarray(ks)
    h = []
    for k in ks:
        graphs = [th.model_adjacency(model, n, int(k), seed=s) for s in range(samples)]
        h.append(np.mean([th.h2_dense(a, om) for a in graphs], axis=0))
    return ks[np.argmax(np.array(h), axis=0)]


def test_k_star_other_models() -> None:
    om = np.array([1e-4, 0.03, 3.0])
    mesh = optimal.k_star("mesh", 48, om)
    assert np.array_equal(mesh, _brute_force("mesh", 48, om))
    assert mesh.tolist()[::2] == [48, 4]  # the paper: abrupt, all-to-all to minimal
    cave = optimal.k_star("caveman", 59, om)
    assert np.array_equal(cave, _brute_force("caveman", 59, om))
    rnd = optimal.k_star("random", 30, om, ks=[2, 4, 8, 30], samples=2)
    assert np.array_equal(rnd, _brute_force("random", 30, om, ks=[2, 4, 8, 30], samples=2))
    assert rnd[0] == 30
    with pytest.raises(AnalysisError, match="omega > 0"):
        optimal.k_star("ring", 10, 0.0)


def test_default_ks_random_is_a_subset() -> None:
    ks = optimal.default_ks("random", 1024)
    assert ks[0] == 2 and ks[-1] == 1024
    assert np.all(ks % 2 == 0) and ks.size < 60
    assert np.array_equal(optimal.default_ks("ring", 20), np.arange(2, 21, 2))


def test_crossover_is_a_root_and_orients_the_winner() -> None:
    n = 512
    w = optimal.crossover(n, 10, 30)
    h10 = th.h2_dense(th.ring(n, 10), [0.99 * w, w, 1.01 * w])  # the dense reference
    h30 = th.h2_dense(th.ring(n, 30), [0.99 * w, w, 1.01 * w])
    assert h10[1] == pytest.approx(h30[1], rel=1e-10)
    assert h10[2] > h30[2] and h10[0] < h30[0]
    assert optimal.crossover(n, 10, 30, omega0=2.0) == pytest.approx(2 * w, rel=1e-9)
    with pytest.raises(AnalysisError, match="does not beat"):
        optimal.crossover(n, 30, 10)
    with pytest.raises(AnalysisError, match="different"):
        optimal.crossover(n, 10, 10)


def test_finite_size_jump_and_floor_frequency() -> None:
    n = 256
    w, k = optimal.finite_size_jump("ring", n, with_k=True)
    assert 2 < k < n
    assert th.h2_dense(th.ring(n, k), w) == pytest.approx(n / (1 + (n * w) ** 2), rel=1e-9)
    assert optimal.k_star("ring", n, 0.98 * w) == n
    assert optimal.k_star("ring", n, 1.02 * w) < n
    hi = optimal.floor_frequency("ring", n)
    assert optimal.k_star("ring", n, 1.01 * hi) == 2
    assert optimal.k_star("ring", n, 0.99 * hi) > 2


def test_paper_frequencies_n2048() -> None:
    f = optimal.paper_frequencies(2048)
    # our exact crossings (docs/theory.md compares them with the paper)
    assert f.k30_beats_all == pytest.approx(2.24162e-3, rel=1e-5)
    assert f.k10_beats_k30 == pytest.approx(1.39101e-2, rel=1e-5)
    assert f.k2_optimal == pytest.approx(0.257795, rel=1e-5)
    paper = optimal.PAPER_FREQUENCIES
    assert f.k30_beats_all == pytest.approx(paper["k30_beats_all"], rel=0.01)
    assert f.k10_beats_k30 == pytest.approx(paper["k10_beats_k30"], rel=0.02)
    assert f.k2_optimal == pytest.approx(paper["k2_optimal"], rel=0.1)


def test_fit_power_law_recovers_synthetic_law_and_excludes_ends() -> None:
    om = np.geomspace(1e-4, 10, 300)
    bulk = 1.5 * om**-0.6
    k = np.clip(bulk, 2, 1000)
    k[om < 1e-3] = 4000  # the all-to-all plateau
    fit = optimal.fit_power_law(om, k)
    assert (fit.K0, fit.gamma) == pytest.approx((1.5, 0.6), rel=1e-9)
    assert fit.K0_err < 1e-8 and fit.gamma_err < 1e-8
    with pytest.raises(AnalysisError, match="too few"):
        optimal.fit_power_law(om[:2], k[:2])
    with pytest.raises(AnalysisError, match="length"):
        optimal.fit_power_law(om, k[:-1])


def test_fit_model_ring_close_to_paper_law() -> None:
    fit, om, kst = optimal.fit_model("ring", 1024)
    assert om.size == kst.size == 200
    # docs/theory.md's per-N fit for N = 1024, quoted to 3 decimals: ±1e-3
    assert fit.K0 == pytest.approx(1.450, abs=1e-3)
    assert fit.gamma == pytest.approx(0.580, abs=1e-3)
    # and the paper's law (K0 = 1.56, γ = 0.56) within the spread of fit rules (docs)
    assert fit.K0 == pytest.approx(1.56, rel=0.08) and fit.gamma == pytest.approx(0.56, rel=0.04)
