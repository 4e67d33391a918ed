"""Nonlinear heading-consensus simulation and its mapping to the linear theory."""

from __future__ import annotations

import numpy as np
import pytest

from marabunta.errors import AnalysisError
from marabunta.lab.theory import simulate as sm

N = 10
KS = (2, 4, 6, 8, 10)
W0 = sm.DEFAULT_OMEGA0
TAU = sm.effective_latency()


def _all_to_all_lock_lag(n: int, x: float) -> float:
    """phi solving atan2(sin phi, n-1+cos phi) = x on the stable branch (bisection)."""
    lo, hi = 0.0, float(np.arccos(-1.0 / (n - 1)))
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if np.arctan2(np.sin(mid), n - 1 + np.cos(mid)) < x else (lo, mid)
    return 0.5 * (lo + hi)


def test_lock_threshold_and_default_omega0() -> None:
    # the largest lead a follower's target can have over identical followers, numerically:
    # max over phi of arg((N - 1) + e^{i phi})
    phi = np.linspace(0, np.pi, 2_000_001)
    x_c = float(np.max(np.arctan2(np.sin(phi), N - 1 + np.cos(phi))))
    f_c = sm.lock_threshold_hz(N, W0, TAU)
    assert f_c == pytest.approx(x_c / (2 * np.pi * (1 / W0 + TAU)), rel=1e-9)
    assert 0.045 < f_c < 0.055  # the paper's omega_c ~ 0.05 Hz
    assert TAU == pytest.approx(0.1 - 0.01 / 2)  # ΔT - dt/2 with 10 sub-steps


def test_phase_mapping_is_exact_locking_for_all_to_all() -> None:
    a = sm.ring_network(N, N)
    f_c = sm.lock_threshold_hz(N, W0, TAU)
    for f in (0.2 * f_c, 0.6 * f_c, 0.97 * f_c):
        x = 2 * np.pi * f * (1 / W0 + TAU)
        h = sm.predicted_H_i(a, f, W0, latency=TAU)
        assert np.allclose(h, np.cos(_all_to_all_lock_lag(N, x)), atol=1e-7)
    # Above the threshold the followers slip: they hardly follow at all.  Independent
    # reference: the cycle average of cos φ along dφ/ds = x − arg((N−1) + e^{iφ}) by
    # quadrature, ∮cos φ dφ/φ' / ∮dφ/φ'.  The prediction averages over a window of W
    # (4 leader periods); the unfinished slip cycle (length T_s) moves it by ≤ 2 T_s/W.
    for fac in (1.2, 2.0):
        f = fac * f_c
        x = 2 * np.pi * f * (1 / W0 + TAU)
        phi = np.linspace(0, 2 * np.pi, 200_001)[:-1]
        dwell = 1 / (x - np.arctan2(np.sin(phi), N - 1 + np.cos(phi)))
        cycle_avg = float(np.sum(np.cos(phi) * dwell) / np.sum(dwell))
        t_slip = float(np.mean(dwell) * 2 * np.pi)
        window = 4 / f / (1 / W0 + TAU)
        h = sm.predicted_H_i(a, f, W0, latency=TAU)
        assert np.all(np.abs(h - cycle_avg) <= 2 * t_slip / window), (fac, h[0], cycle_avg)


def test_linear_mappings_closed_forms_for_all_to_all() -> None:
    a = sm.ring_network(N, N)
    f = 0.02
    w0_eff = W0 / (1 + W0 * TAU)
    om = 2 * np.pi * f / w0_eff
    assert np.allclose(sm.predicted_H_i(a, f, W0, "ramp", latency=TAU), np.cos(N * om))
    assert np.allclose(
        sm.predicted_H_i(a, f, W0, "phasor", latency=TAU), 1 / np.sqrt(1 + (N * om) ** 2)
    )
    assert np.allclose(sm.predicted_H_i(a, f, W0, "real", latency=TAU), 1 / (1 + (N * om) ** 2))
    # latency = 0 with the effective rate is the same prediction
    assert np.allclose(
        sm.predicted_H_i(a, f, w0_eff, "ramp"), sm.predicted_H_i(a, f, W0, "ramp", latency=TAU)
    )


def test_phase_reduces_to_ramp_at_low_frequency() -> None:
    a = sm.ring_network(N, 4)
    for f in (1e-3, 4e-3):
        d = np.abs(sm.predicted_H_i(a, f, W0, "phase") - sm.predicted_H_i(a, f, W0, "ramp"))
        x = 2 * np.pi * f / W0
        assert np.max(d) < 30 * (30 * x) ** 3  # third order in the largest lag (~30 x)
    assert np.allclose(sm.predicted_H_i(a, [0.0], W0), 1.0)


def test_predictions_shapes_and_disconnected_followers() -> None:
    a = sm.ring_network(6, 2)
    assert sm.predicted_H_i(a, [[0.01, 0.02]], W0).shape == (1, 2, 6)
    b = a.copy()
    b[3, :] = b[:, 3] = 0  # agent 3 isolated: cut off from the leader
    for mapping in sm.MAPPINGS:
        h = sm.predicted_H_i(b, 0.01, W0, mapping)
        assert h[2] == 0.0, mapping  # follower index 2 is agent 3
    with pytest.raises(AnalysisError, match="mapping must be one of"):
        sm.predicted_H_i(a, 0.01, W0, "amplitude")
    with pytest.raises(AnalysisError, match="need frequencies >= 0"):
        sm.predicted_H_i(a, -0.01, W0)


def test_simulation_basic_properties() -> None:
    r = sm.simulate_heading_consensus(4, 2, 0.1, periods=1, seed=1)
    assert r.theta.shape == (r.t.size, 5)
    assert np.allclose(r.theta[:, 0], 2 * np.pi * 0.1 * r.t)
    assert np.all(np.abs(r.H_i) <= 1)
    assert r.H2 == pytest.approx(np.sum(r.H_i**2))
    assert 0 <= r.h2_per_n <= 1
    again = sm.simulate_heading_consensus(4, 2, 0.1, periods=1, seed=1)
    assert np.array_equal(r.H_i, again.H_i)
    # A sweep entry is the single run with the same seed (one k: same transient).
    s = sm.sweep(4, [2], [0.1], seeds=(1, 2), periods=1)
    assert s.h2_per_n[0, 0, 0] == pytest.approx(r.h2_per_n, rel=1e-12)
    assert s.mean.shape == (1, 1) and s.std.shape == (1, 1)
    with pytest.raises(AnalysisError, match="ring degree k must be even"):
        sm.simulate_heading_consensus(4, 3, 0.1)
    with pytest.raises(AnalysisError, match="frequency_hz must be positive"):
        sm.simulate_heading_consensus(4, 2, 0.0)


def test_latency_and_delay_set_the_lag() -> None:
    """All-to-all: invert the locking relation on the simulated lag to measure tau.

    The mean information age is tau = Delta T - dt/2 + delay in expectation over the
    random link phases; one draw of 10 x 10 link phases scatters it by ~dt/3, so
    three seeds are averaged and one sub-step dt = 0.01 s is the tolerance.
    """
    f, dt = 0.02, sm.DEFAULT_DT_UPDATE / 10
    for delay in (0.0, 0.2):
        res = sm.sweep(N, [N], [f], seeds=(0, 1, 2), noise=0.0, periods=1, delay=delay)
        phi = np.arccos(np.sqrt(res.h2_per_n[0, 0]))  # identical followers: H_i = cos phi
        x = np.arctan2(np.sin(phi), N - 1 + np.cos(phi))
        tau_fit = float(np.mean(x / (2 * np.pi * f) - 1 / W0))
        # half a refresh interval of age, half an update interval of hold, the extra delay
        assert tau_fit == pytest.approx(0.1 - dt / 2 + delay, abs=dt)


def test_noise_lowers_the_response() -> None:
    quiet = sm.simulate_heading_consensus(N, 4, 0.02, noise=0.0, periods=1, seed=0)
    noisy = sm.simulate_heading_consensus(N, 4, 0.02, noise=1.0, periods=1, seed=0)
    assert noisy.H2 < quiet.H2


@pytest.fixture(scope="module")
def noiseless_sweep() -> sm.SweepResult:
    return sm.sweep(N, KS, [0.02, 0.05], seeds=(0,), noise=0.0)


def _mapping_error(res: sm.SweepResult, mapping: str) -> np.ndarray:
    err = np.empty((len(res.frequencies_hz), len(KS)))
    for i, f in enumerate(res.frequencies_hz):
        for j, k in enumerate(KS):
            p = sm.predicted_H2_per_n(sm.ring_network(N, k), f, W0, mapping, latency=TAU)
            err[i, j] = abs(float(p) - res.mean[i, j])
    return err


def test_phase_mapping_matches_the_simulation(noiseless_sweep: sm.SweepResult) -> None:
    """Chosen mapping: |H^2/N predicted - simulated| <= 0.02 for every k at 0.02 and 0.05 Hz."""
    err = _mapping_error(noiseless_sweep, "phase")
    assert np.max(err) <= 0.02, err


def test_phase_mapping_beats_the_alternatives(noiseless_sweep: sm.SweepResult) -> None:
    best = np.max(_mapping_error(noiseless_sweep, "phase"), axis=1)
    for mapping in ("ramp", "phasor", "real"):
        other = np.max(_mapping_error(noiseless_sweep, mapping), axis=1)
        # At 0.02 Hz every follower is locked and "phase" equals "ramp" to O(x^3).
        assert np.all(best <= other + 1e-3), mapping
        if mapping != "ramp":
            assert np.all(best < other), mapping
    # Near the all-to-all threshold the linear ramp misses the loss of lock.
    assert _mapping_error(noiseless_sweep, "ramp")[1, -1] > 0.15


def test_simulation_shows_the_crossover(noiseless_sweep: sm.SweepResult) -> None:
    """Low frequency: more neighbours help; at 0.05 Hz, k = 2 beats all-to-all."""
    low, high = noiseless_sweep.mean
    assert np.all(np.diff(low) > 0)
    assert high[0] > high[-1] + 0.3


def test_figures_smoke(tmp_path) -> None:
    seen: list[float] = []
    p4c = sm.figure_4c(
        tmp_path, lambda f, m: seen.append(f), n_followers=4, frequencies_hz=(0.1,), seeds=(0, 1)
    )
    p4b = sm.figure_4b(tmp_path, lambda f, m: seen.append(f), n_followers=4, frequencies_hz=(0.1,))
    assert all(p.exists() and p.stat().st_size > 0 for p in [*p4c, *p4b])
    assert seen[-1] == 1.0
    rows = p4b[0].read_text().splitlines()
    assert rows[0].startswith("frequency_hz,k,omega_model") and len(rows) == 3
