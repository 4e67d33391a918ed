"""The schedule's prediction against the one-frequency theory and direct simulations.

The direct simulations integrate the consensus ODE in the lab frame with scipy's
``solve_ivp`` (not the model's integrator): the leader's heading is the schedule's
integral, and H_i is the trapezoid average of cos(θ_i − θ_L) on a fine grid.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from conftest import run_cli
from scipy.integrate import solve_ivp

from marabunta.model import phase_lock
from marabunta.model.predict import ring_h2n_by_degree
from marabunta.model.schedule import adaptive_ks, pieces, predict_schedule


def ring(n_followers: int, k: int) -> np.ndarray:
    """The ring by hand: agent 0 the leader, i linked to i ± 1 … i ± k/2 (mod N + 1)."""
    m = n_followers + 1
    a = np.zeros((m, m))
    for i in range(m):
        for d in range(1, k // 2 + 1):
            a[i, (i + d) % m] = a[i, (i - d) % m] = 1.0
    return a


def simulate(
    n: int,
    steps: list[tuple[float, float]],
    k_at,
    omega_eff: float,
    settle: float,
    nonlinear: bool,
) -> np.ndarray:
    """H_i over the steps after ``settle`` s at the first step's frequency (same degree),
    from aligned headings: dθ_i/dt = ω_eff (mean of the neighbours' θ − θ_i) (linear) or
    ω_eff arg Σ_j a_ij e^{i(θ_j − θ_i)} (the protocol)."""
    starts = np.cumsum([0.0, settle] + [d for _, d in steps])
    freqs = [steps[0][0]] + [f for f, _ in steps]
    turns = np.concatenate([[0.0], np.cumsum(np.diff(starts) * freqs)])

    def theta_leader(t: float) -> float:
        j = min(int(np.searchsorted(starts, t, side="right")) - 1, len(freqs) - 1)
        return 2.0 * math.pi * (turns[j] + freqs[j] * (t - starts[j]))

    nets = {k: ring(n, k) for k in {k_at(t) for t in np.linspace(0, starts[-1], 4001)}}

    def rhs(t: float, th: np.ndarray) -> np.ndarray:
        a = nets[k_at(t)][1:]
        full = np.concatenate([[theta_leader(t)], th])
        if nonlinear:
            z = (a * np.exp(1j * (full[None, :] - th[:, None]))).sum(axis=1)
            return omega_eff * np.angle(z)
        return omega_eff * (a @ full / a.sum(axis=1) - th)

    t_eval = np.linspace(starts[1], starts[-1], 40001)
    sol = solve_ivp(
        rhs,
        (0.0, starts[-1]),
        np.zeros(n),
        t_eval=t_eval,
        rtol=1e-10,
        atol=1e-12,
        max_step=0.05,
    )
    lead = np.array([theta_leader(t) for t in t_eval])
    c = np.cos(sol.y - lead[None, :])
    return np.trapezoid(c, t_eval, axis=1) / (t_eval[-1] - t_eval[0])


def test_one_step_is_the_one_frequency_prediction() -> None:
    """A 1-step schedule of P periods is ring_h2n_by_degree's "phase" metric at P periods."""
    for k, f in [(2, 0.02), (4, 0.04), (10, 0.08)]:
        d = 100.0
        got = predict_schedule(10, [(f, d)], k, 6.5, 0.1).h2n
        want = ring_h2n_by_degree(10, [k], f, 6.5, "phase", 0.1, periods=f * d)[0]
        assert got == pytest.approx(want, abs=1e-12), (k, f)


def test_one_step_ramp_is_the_linear_lag_by_hand() -> None:
    """Linear metric: H_i = cos(x τ̂_i), τ̂ = (I − P_F)⁻¹ 1 of the hand-built ring."""
    n, k, f, w0, tau = 8, 4, 0.03, 5.0, 0.1
    a = ring(n, k)
    p = a / a.sum(axis=1)[:, None]
    tau_hat = np.linalg.solve(np.eye(n) - p[1:, 1:], np.ones(n))
    x = 2 * math.pi * f * (1 / w0 + tau)
    h = np.cos(x * tau_hat)
    got = predict_schedule(n, [(f, 60.0)], k, w0, tau, metric="ramp")
    np.testing.assert_allclose(got.H_i, h, atol=1e-12)


def test_two_steps_are_the_duration_weighted_mean_of_each_steps_h_i() -> None:
    """H_i = Σ (d_j/T) H_i^j, and H²/N = |H|²/N of that (not the mean of the H²/N)."""
    n, k, w0, tau = 10, 4, 6.5, 0.1
    one = predict_schedule(n, [(0.02, 90.0)], k, w0, tau)
    two = predict_schedule(n, [(0.07, 30.0)], k, w0, tau)
    both = predict_schedule(n, [(0.02, 90.0), (0.07, 30.0)], k, w0, tau)
    h = 0.75 * one.H_i + 0.25 * two.H_i
    assert both.h2n == pytest.approx(float(h @ h) / n, abs=1e-12)
    assert both.h2n_steps == pytest.approx(0.75 * one.h2n + 0.25 * two.h2n, abs=1e-12)
    assert abs(both.h2n - both.h2n_steps) > 0.05  # the two readings differ here


@pytest.mark.parametrize("nonlinear", [False, True])
def test_two_steps_against_a_direct_simulation(nonlinear: bool) -> None:
    """The prediction with its transients against solve_ivp of the ODE itself, and the
    settled combination within what the neglected switch transients cost."""
    n, k, w0, tau = 6, 2, 5.0, 0.1
    steps = [(0.02, 60.0), (0.06, 40.0)]
    w_eff = 1.0 / (1.0 / w0 + tau)
    h = simulate(n, steps, lambda t: k, w_eff, 60.0, nonlinear)
    metric = "phase" if nonlinear else "ramp"
    with_transients = predict_schedule(n, steps, k, w0, tau, metric=metric, transient=True)
    settled = predict_schedule(n, steps, k, w0, tau, metric=metric)
    np.testing.assert_allclose(with_transients.H_i, h, atol=1e-5)
    assert with_transients.h2n == pytest.approx(float(h @ h) / n, abs=1e-5)
    # what the settled combination leaves out at these steps (docs/schedule.md)
    assert settled.h2n == pytest.approx(float(h @ h) / n, abs=0.03)


def test_the_settled_combination_misses_by_the_switch_transients_over_the_window() -> None:
    """Its error is the transients' area over T: four times the steps, a quarter the error."""
    n, k, w0, tau = 6, 2, 5.0, 0.1
    errors = []
    for scale in (1, 4):
        steps = [(0.02, 60.0 * scale), (0.06, 40.0 * scale)]
        h = simulate(n, steps, lambda t: k, 1.0 / (1.0 / w0 + tau), 60.0, nonlinear=False)
        settled = predict_schedule(n, steps, k, w0, tau, metric="ramp")
        errors.append(settled.h2n - float(h @ h) / n)
    assert errors[0] != pytest.approx(0.0, abs=0.01)  # a real transient at 40 s steps
    assert errors[1] * 4 == pytest.approx(errors[0], rel=0.1)


def test_a_degree_that_switches_late_against_a_direct_simulation() -> None:
    """k 6 on the slow step, 2 on the fast one, each 3 s after its change of pace, two
    passes: the pieces and the prediction against the protocol integrated directly."""
    n, w0, tau, delay, settle = 6, 5.0, 0.1, 3.0, 40.0
    steps = [(0.01, 40.0), (0.05, 20.0)]
    got = pieces(steps, [6, 2], delay, cycles=2)
    want = [(0.01, 6, 40.0), (0.05, 6, 3.0), (0.05, 2, 17.0), (0.01, 2, 3.0), (0.01, 6, 37.0)]
    want += [(0.05, 6, 3.0), (0.05, 2, 17.0)]
    assert [(p.frequency, p.k) for p in got] == [(f, k) for f, k, _ in want]
    assert [p.duration for p in got] == pytest.approx([d for _, _, d in want])

    def k_at(t: float) -> int:
        r = (t - settle - delay) % 60.0 if t >= settle + delay else 0.0
        return 6 if r < 40.0 else 2

    h = simulate(n, steps + steps, k_at, 1.0 / (1.0 / w0 + tau), settle, nonlinear=True)
    pred = predict_schedule(n, steps, [6, 2], w0, tau, delay, cycles=2, transient=True)
    np.testing.assert_allclose(pred.H_i, h, atol=1e-5)


def test_adaptive_takes_each_steps_best_degree() -> None:
    """k*(f) of each step is the degree with the largest settled H²/N at that frequency
    (scanned one k at a time here), and the adaptive prediction uses them."""
    n, w0, tau = 10, 6.5, 0.1
    best = []
    for f in (0.02, 0.08):
        scores = {k: ring_h2n_by_degree(n, [k], f, w0, "phase", tau)[0] for k in (2, 4, 6, 8, 10)}
        best.append(max(scores, key=lambda k: (scores[k], -k)))
    assert adaptive_ks(n, [0.02, 0.08], w0, tau) == best == [10, 2]
    steps = [(0.02, 100.0), (0.08, 50.0)]
    adaptive = predict_schedule(n, steps, "adaptive", w0, tau)
    assert adaptive.h2n == pytest.approx(predict_schedule(n, steps, best, w0, tau).h2n)


def test_theory_schedule_cli_prints_the_model_prediction() -> None:
    proc = run_cli(
        "theory", "schedule", "--n", "6", "--schedule", "0.02:60,0.06:40", "--omega0", "5",
        "--k", "2", "adaptive", "--json",
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    fixed, adaptive = out["predictions"]
    h = simulate(6, [(0.02, 60.0), (0.06, 40.0)], lambda t: 2, 1 / (1 / 5 + 0.1), 60.0, True)
    assert fixed["H2_over_N"] == pytest.approx(float(h @ h) / 6, abs=1e-5)
    assert adaptive["k_per_step"] == adaptive_ks(6, [0.02, 0.06], 5.0, 0.1)
    assert out["latency"] == pytest.approx(phase_lock.information_age(0.1))
