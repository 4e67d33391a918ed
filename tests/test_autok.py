"""``network: {k: auto}`` on the robot side: numpy only, against independent references.

* the phase-locking prediction (``phase_lock``, a Dormand–Prince integrator and
  Newton's method written with numpy) against scipy's ``solve_ivp`` and ``root``
  used on the same equations, and against the all-to-all lag found by bisection;
* the chosen k against a brute-force argmax of the lab's dense H²;
* a robot process that loads a ``k: auto`` config has no scipy, matplotlib or
  networkx in ``sys.modules``.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import base_config

from marabunta import config
from marabunta.behaviour import autok
from marabunta.errors import ConfigError
from marabunta.lab.theory import response
from marabunta.model import phase_lock
from marabunta.model.ring_response import ring_adjacency
from marabunta.schema import Invalid

scipy_integrate = pytest.importorskip("scipy.integrate")
scipy_optimize = pytest.importorskip("scipy.optimize")

W0 = 6.5  # rad/s, about the simulated body's 1/τ
TAU = 0.1  # s, ΔT


def drive(a: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """arg Σ_j a_ij e^{i(φ_i − φ_j)} for followers 1..N, the leader (agent 0) at φ = 0."""
    full = np.concatenate([[0.0], phi])
    return np.array(
        [np.angle(np.sum(a[i] * np.exp(1j * (full[i] - full)))) for i in range(1, a.shape[0])]
    )


def scipy_reference(a: np.ndarray, x: float, s_window: float) -> np.ndarray:
    """The same protocol with scipy: solve_ivp (RK45) to 10/λ_min, root (hybr), else average."""
    m = a.shape[0] - 1
    p = a / a.sum(axis=1)[:, None]
    lam = np.linalg.eigvals(np.eye(m) - p[1:, 1:]).real
    sol = scipy_integrate.solve_ivp(
        lambda _s, y: x - drive(a, y), (0, 10 / lam.min()), np.zeros(m), rtol=1e-8, atol=1e-10
    )
    phi_t = sol.y[:, -1]
    fix = scipy_optimize.root(lambda y: drive(a, y) - x, phi_t, method="hybr")
    if np.max(np.abs(drive(a, fix.x) - x)) < 1e-9 and np.max(np.abs(fix.x - phi_t)) < 0.05:
        eps = 1e-7
        jac = np.array([(drive(a, fix.x + eps * e) - drive(a, fix.x - eps * e)) / (2 * eps)
                        for e in np.eye(m)]).T  # fmt: skip
        if np.all(np.linalg.eigvals(jac).real > 0):
            return np.cos(fix.x)

    def rhs(_s: float, y: np.ndarray) -> np.ndarray:
        return np.concatenate([x - drive(a, y[:m]), np.cos(y[:m])])

    sol = scipy_integrate.solve_ivp(
        rhs, (0, s_window), np.concatenate([phi_t, np.zeros(m)]), rtol=1e-8, atol=1e-10
    )
    return sol.y[m:, -1] / s_window


CASES = [(n, k, f) for n in (4, 10) for k in range(2, n + 1, 2) for f in (0.01, 0.04, 0.06, 0.1)]


@pytest.mark.parametrize(("n", "k", "f"), CASES)
def test_phase_locked_matches_scipy(n: int, k: int, f: float) -> None:
    a = ring_adjacency(n, k)
    x = 2 * np.pi * f * (1 / W0 + TAU)
    window = phase_lock.window_in_model_time(4, f, W0, TAU)
    ours = phase_lock.phase_locked(a, 0, x, window)
    # both integrate to rtol 1e-8; the slip averages agree to the error of that tolerance
    assert np.max(np.abs(ours - scipy_reference(a, x, window))) < 1e-5


def test_batch_equals_one_by_one() -> None:
    n, f = 10, 0.05
    nets = np.stack([ring_adjacency(n, k) for k in range(2, n + 1, 2)])
    x = 2 * np.pi * f * (1 / W0 + TAU)
    window = phase_lock.window_in_model_time(4, f, W0, TAU)
    batch = phase_lock.phase_locked_batch(nets, 0, x, window)
    for row, a in zip(batch, nets, strict=True):
        assert np.max(np.abs(row - phase_lock.phase_locked(a, 0, x, window))) < 1e-5


def test_all_to_all_lock_lag_by_bisection() -> None:
    """Identical followers: φ solves atan2(sin φ, N−1+cos φ) = x (stable branch)."""
    n = 10
    x = 0.9 * np.arcsin(1 / (n - 1))
    lo, hi = 0.0, float(np.arccos(-1.0 / (n - 1)))
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if np.arctan2(np.sin(mid), n - 1 + np.cos(mid)) < x else (lo, mid)
    h = phase_lock.phase_locked(ring_adjacency(n, n), 0, x, 100.0)
    assert np.allclose(h, np.cos(0.5 * (lo + hi)), atol=1e-9)


def test_dopri5_against_a_closed_form() -> None:
    """y' = A y with a rotation-and-decay A: y(s) = exp(A s) y0, here in closed form."""
    a, b = -0.3, 2.0
    mat = np.array([[a, -b], [b, a]])
    y = phase_lock.dopri5(lambda v: mat @ v, np.array([1.0, 0.0]), 7.0)
    exact = np.exp(a * 7.0) * np.array([np.cos(b * 7.0), np.sin(b * 7.0)])
    assert np.allclose(y, exact, rtol=0, atol=1e-8)


def test_lti_choice_is_the_dense_argmax() -> None:
    n = 10
    for f in (0.01, 0.05, 0.2, 0.5):
        choice = autok.choose_ring_k(n, f, W0, "lti", TAU)
        w = 2 * np.pi * f * (1 / W0 + TAU)
        ks = list(range(2, n + 1, 2))
        dense = [float(response.h2_dense(ring_adjacency(n, k), w)) / n for k in ks]
        assert choice["k"] == ks[int(np.argmax(dense))], f
        assert np.allclose(list(choice["H2_over_N"].values()), dense, rtol=1e-9)


def test_phase_choice_is_the_scipy_argmax() -> None:
    n = 10
    for f in (0.02, 0.06):
        choice = autok.choose_ring_k(n, f, W0, "phase", TAU)
        x = 2 * np.pi * f * (1 / W0 + TAU)
        window = phase_lock.window_in_model_time(autok.PERIODS, f, W0, TAU)
        ks = list(range(2, n + 1, 2))
        ref = [float(np.sum(scipy_reference(ring_adjacency(n, k), x, window) ** 2)) / n
               for k in ks]  # fmt: skip
        assert choice["k"] == ks[int(np.argmax(ref))]
        assert np.allclose(list(choice["H2_over_N"].values()), ref, atol=1e-5)
    # the paper's reversal in the measured metric: k = 10 at 0.02 Hz, k = 2 at 0.06 Hz
    assert autok.choose_ring_k(n, 0.02, W0, "phase", TAU)["k"] == 10
    assert autok.choose_ring_k(n, 0.06, W0, "phase", TAU)["k"] == 2


@pytest.mark.parametrize(
    ("args", "key", "match"),
    [
        ((10, 0.04, None), "network.omega0", "is required when network.k is auto"),
        ((10, 0.0, 6.5), "leader.frequency", "must be > 0"),
    ],
)
def test_config_mistakes_name_the_key(args: tuple, key: str, match: str) -> None:
    with pytest.raises(Invalid, match=match) as info:
        autok.choose_ring_k(*args)
    assert info.value.key == key


def test_config_records_the_choice_with_the_control_period(write_config) -> None:
    net = {"kind": "ring", "k": "auto", "ttl": 1.5, "omega0": W0, "auto_metric": "phase"}
    cfg = config.load(write_config(base_config(network=net, leader={"frequency": 0.06})))
    assert cfg.k_resolved == 2 and cfg.k_auto is not None
    assert cfg.k_auto["latency"] == pytest.approx(0.1)  # τ = ΔT of control.period
    slow = base_config(network=net, leader={"frequency": 0.02}, control={"period": 0.1})
    assert config.load(write_config(slow)).k_resolved == 10
    big = base_config(network=net, swarm={"size": config.AUTO_K_MAX_ROBOTS["phase"] + 1})
    with pytest.raises(ConfigError, match=r"network\.k: auto \(auto_metric phase\) is computed"):
        config.load(write_config(big))


PROBE = """
import json, sys
from marabunta import config
cfg = config.load(sys.argv[1])
heavy = sorted({m.split(".")[0] for m in sys.modules} & {"scipy", "matplotlib", "networkx"})
print(json.dumps({"k": cfg.k_resolved, "heavy": heavy}))
"""


@pytest.mark.parametrize("metric", ["lti", "phase"])
def test_a_k_auto_robot_loads_no_scipy(write_config, metric: str) -> None:
    net = {"kind": "ring", "k": "auto", "ttl": 1.5, "omega0": W0, "auto_metric": metric}
    path: Path = write_config(base_config(network=net))
    proc = subprocess.run(
        [sys.executable, "-c", PROBE, str(path)], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["heavy"] == []
    assert out["k"] == yaml.safe_load(path.read_text())["swarm"]["size"] - 1  # 0.04 Hz: all


FINITE = [(n, k, f) for n in (6, 12) for k in (2, n) for f in (0.02, 0.08)]


@pytest.mark.parametrize(("n", "k", "f"), FINITE)
def test_finite_run_average_matches_scipy(n: int, k: int, f: float) -> None:
    """A run from scattered start headings, averaged over its own window: scipy's solve_ivp
    on the paper's protocol, its dense output sampled on a fine grid and averaged by the
    trapezoid rule (a second method for the integral as well as for the trajectory)."""
    a = ring_adjacency(n, k)
    x = 2 * np.pi * f * (1 / W0 + TAU)
    phi0 = np.random.default_rng(n * 100 + k).uniform(-np.pi, np.pi, n)
    s0, s1 = 20.0 / (1 / W0 + TAU), (20.0 + 2 / f) / (1 / W0 + TAU)
    ours = phase_lock.phase_averaged_batch(a[None], 0, x, phi0[None], s0, s1)[0]
    sol = scipy_integrate.solve_ivp(
        lambda _s, y: x - drive(a, y), (0, s1), phi0, rtol=1e-10, atol=1e-12, dense_output=True
    )
    s = np.linspace(s0, s1, 40_001)
    ref = np.trapezoid(np.cos(sol.sol(s)), s, axis=1) / (s1 - s0)
    assert np.max(np.abs(ours - ref)) < 1e-5


def test_finite_run_from_aligned_tends_to_the_locked_state() -> None:
    """Started aligned, a run whose window begins long after the slowest relaxation
    (10/λ_min) measures what the settled prediction says, and a run that starts at the
    locked lags measures them from the first instant."""
    n, k, f = 10, 4, 0.03
    a = ring_adjacency(n, k)
    x = 2 * np.pi * f * (1 / W0 + TAU)
    locked = phase_lock.phase_locked(a, 0, x, 10.0)
    _tau, lam, _sub = phase_lock.lag_profile(a, 0)
    s0 = 30.0 / float(lam.min())
    late = phase_lock.phase_averaged_batch(a[None], 0, x, np.zeros((1, n)), s0, s0 + 5.0)[0]
    assert np.max(np.abs(late - locked)) < 1e-6
    early = phase_lock.phase_averaged_batch(a[None], 0, x, np.zeros((1, n)), 0.0, 5.0)[0]
    assert np.max(np.abs(early - locked)) > 0.01  # the transient is not the settled state


def test_finite_run_batch_equals_one_by_one_and_checks_its_input() -> None:
    n, f = 12, 0.05
    ks = (2, 4, 8)
    nets = np.stack([ring_adjacency(n, k) for k in ks])
    phi0 = np.random.default_rng(3).uniform(-np.pi, np.pi, (len(ks), n))
    x = 2 * np.pi * f * (1 / W0 + TAU)
    batch = phase_lock.phase_averaged_batch(nets, 0, x, phi0, 10.0, 60.0)
    for row, a, p in zip(batch, nets, phi0, strict=True):
        one = phase_lock.phase_averaged_batch(a[None], 0, x, p[None], 10.0, 60.0)[0]
        assert np.max(np.abs(row - one)) < 1e-6
    with pytest.raises(ValueError, match="phi0 must have shape"):
        phase_lock.phase_averaged_batch(nets, 0, x, phi0[:, 1:], 10.0, 60.0)
    with pytest.raises(ValueError, match="s_start < s_end"):
        phase_lock.phase_averaged_batch(nets, 0, x, phi0, 60.0, 10.0)
