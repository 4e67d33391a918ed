"""marabunta analyse: logs of known ground truth, measured and fitted against the theory."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
from conftest import run_cli

from marabunta.lab.analysis.compare import analyse_runs, fit_omega0, predict_h2n, predict_runs
from marabunta.lab.theory.simulate import simulate_heading_consensus
from marabunta.logs.jsonl import JsonlWriter

OMEGA0 = 4.0
GRID = [(2, 0.02), (10, 0.02), (2, 0.06), (10, 0.06)]
#: Margin on the fitted ω0 against the simulation's.  The fit matches the effective rate
#: ω0_eff = ω0 / (1 + ω0 τ) to within the "phase" mapping's error (docs: 0.02–0.05 in
#: H²/N), a few per cent; recovering ω0 = ω0_eff / (1 − ω0_eff τ) multiplies that by
#: 1 + ω0 τ (1.4 at ΔT = 0.1 s, 2 at 0.25 s).  And the simulation, stepped at
#: dt = 0.01 s, acts on information dt/2 younger than the runtime's τ = ΔT that the
#: analysis assumes (+2 %).  Measured: +8 % at ΔT = 0.1 s, +13 % at 0.25 s.
OMEGA0_REL = 0.15
#: margin on the effective rate (what a fit ignoring ΔT returns); measured 2–6 %
EFFECTIVE_REL = 0.08


def write_sim_logs(
    folder: Path, k: int, f: float, dt_update: float = 0.1, substeps: int = 10
) -> float:
    """Logs in the runtime's format from the nonlinear simulation; returns its H²/N."""
    sim = simulate_heading_consensus(
        10, k, f, omega0=OMEGA0, periods=4, seed=k, dt_update=dt_update, substeps=substeps
    )
    folder.mkdir(parents=True)
    for rid in range(11):
        with JsonlWriter(folder / f"robot-{rid}.jsonl", fsync_interval=0) as w:
            w.write(
                {
                    "type": "header",
                    "run_id": f"k{k}-f{f}-dt{dt_update}",
                    "robot_id": rid,
                    "k": k,
                    "role": "leader" if rid == 0 else "follower",
                    "period": dt_update,  # as the runtime's header records ΔT
                    "speedup": 1.0,
                    "config": {
                        "leader": {"frequency": f},
                        "network": {"kind": "ring", "k": k},
                        "control": {"period": dt_update},
                    },
                }
            )
            for n, (t, th) in enumerate(zip(sim.t, sim.theta[:, rid], strict=True)):
                wrapped = (th + math.pi) % (2 * math.pi) - math.pi
                w.write({"type": "tick", "n": n, "t_wall": 1.7e9 + t, "heading": wrapped})
    # the simulation measures the last 4 periods, after its transient; say so, as the swarm does
    t_end = 1.7e9 + float(sim.t[-1])
    window = {"t_start": t_end - 4 / f, "t_end": t_end}
    (folder / "run.json").write_text(json.dumps({"window": window}))
    return sim.h2_per_n


@pytest.fixture(scope="module")
def sim_runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    truth = {(k, f): write_sim_logs(root / f"k{k}-f{f:g}", k, f) for k, f in GRID}
    return root, truth


@pytest.fixture(scope="module")
def slow_period_runs(tmp_path_factory):
    """The same agents (ω0 = 4 rad/s) with ΔT = 0.25 s instead of 0.1 s."""
    root = tmp_path_factory.mktemp("runs-dt025")
    for k, f in GRID:
        write_sim_logs(root / f"k{k}-f{f:g}", k, f, dt_update=0.25, substeps=25)
    return root


def test_measured_response_matches_the_simulation(sim_runs) -> None:
    root, truth = sim_runs
    results = analyse_runs([root])
    assert sorted((r.k, r.frequency) for r in results) == sorted(GRID)
    for r in results:
        assert r.n_followers == 10
        assert r.period == 0.1 and r.speedup == 1.0  # read from the headers
        assert r.h2n == pytest.approx(truth[(r.k, r.frequency)], abs=0.01)


def test_fitted_omega0_recovers_the_agent_rate(sim_runs) -> None:
    root, _ = sim_runs
    fit = fit_omega0(analyse_runs([root]))
    # ground truth: the simulation's own ω0 (the analysis knows ΔT from the headers)
    assert fit.omega0 == pytest.approx(OMEGA0, rel=OMEGA0_REL)
    assert 0 < fit.sigma < 0.03 * fit.omega0  # measured 1.3 %
    assert fit.rss < 4 * 0.02**2  # 4 runs, each within the mapping's 0.02


def test_runs_of_another_period_give_the_same_omega0(sim_runs, slow_period_runs) -> None:
    fast = analyse_runs([sim_runs[0]])
    slow = analyse_runs([slow_period_runs])
    assert {r.period for r in slow} == {0.25}
    fit_fast, fit_slow = fit_omega0(fast), fit_omega0(slow)
    assert fit_slow.omega0 == pytest.approx(OMEGA0, rel=OMEGA0_REL)
    assert fit_slow.omega0 == pytest.approx(fit_fast.omega0, rel=0.10)  # measured 4.5 %
    # one ω0 explains the runs of both periods together, about as well as each set alone
    both = fit_omega0(fast + slow)
    assert both.omega0 == pytest.approx(OMEGA0, rel=OMEGA0_REL)
    assert both.rss < 1.5 * (fit_fast.rss + fit_slow.rss)
    # ΔT ignored (τ = 0, the old analysis) each period gets its own "effective" rate,
    # ω0 / (1 + ω0 ΔT) = 2.86 and 2.0 rad/s: the fitted ω0 silently absorbed ΔT
    blind = [fit_omega0([dataclasses.replace(r, period=0.0) for r in rs]) for rs in (fast, slow)]
    assert blind[0].omega0 == pytest.approx(OMEGA0 / (1 + OMEGA0 * 0.1), rel=EFFECTIVE_REL)
    assert blind[1].omega0 == pytest.approx(OMEGA0 / (1 + OMEGA0 * 0.25), rel=EFFECTIVE_REL)
    assert blind[0].omega0 > 1.3 * blind[1].omega0


def test_mapped_prediction_orders_k_like_the_paper() -> None:
    # slow leader: more neighbours respond better; fast leader: fewer do
    assert predict_h2n(10, 10, 0.02, 3.0) > predict_h2n(10, 2, 0.02, 3.0)
    assert predict_h2n(10, 2, 0.06, 3.0) > predict_h2n(10, 10, 0.06, 3.0)
    # the LTI |h|² reading misses the fast-leader reversal at N = 10
    assert predict_h2n(10, 10, 0.06, 3.0, "lti") > predict_h2n(10, 2, 0.06, 3.0, "lti")


def test_analyse_cli(sim_runs, tmp_path: Path) -> None:
    root, truth = sim_runs
    proc = run_cli("analyse", str(root), "--out", str(tmp_path), "--json")
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert len(result["runs"]) == 4
    assert result["fit"]["omega0"] == pytest.approx(OMEGA0, rel=OMEGA0_REL)
    for r in result["runs"]:
        assert r["H2_over_N"] == pytest.approx(truth[(r["k"], r["frequency_hz"])], abs=0.01)
        # docs/experiment-vs-theory.md: the phase mapping is within 0.02 of the simulation
        # at these frequencies (measured here: 0.015 at most)
        assert abs(r["predicted_H2_over_N"] - r["H2_over_N"]) < 0.02
        assert r["period"] == 0.1 and r["latency"] == 0.1
        w0 = result["fit"]["omega0"]
        assert r["omega0_eff"] == pytest.approx(w0 / (1 + w0 * 0.1))
    assert (tmp_path / "compare.png").stat().st_size > 10_000
    assert json.loads((tmp_path / "analysis.json").read_text())["runs"] == result["runs"]
    proc = run_cli("analyse", str(root), "--omega0", "2.9", "--out", str(tmp_path), "--json")
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["fit"]["omega0"] == 2.9


def test_analyse_cli_errors(tmp_path: Path) -> None:
    proc = run_cli("analyse", str(tmp_path / "missing"))
    assert proc.returncode == 2 and "missing: no such run folder" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    empty = tmp_path / "empty"
    empty.mkdir()
    proc = run_cli("analyse", str(empty))
    assert proc.returncode == 1 and "no run logs" in proc.stderr and "Traceback" not in proc.stderr
    # a run whose headers do not say ΔT is refused rather than assumed to be 0.1 s
    undated = tmp_path / "undated"
    write_sim_logs(undated, 2, 0.06)
    for log in undated.glob("robot-*.jsonl"):
        lines = log.read_text().splitlines()
        header = json.loads(lines[0])
        del header["period"], header["config"]["control"]
        log.write_text("\n".join([json.dumps(header), *lines[1:]]) + "\n")
    proc = run_cli("analyse", str(undated))
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    assert "give no control period" in proc.stderr


def write_unsettled_run(
    folder: Path, n: int, k: int, f: float, omega0: float, settle: float, periods: float
) -> tuple[float, np.ndarray]:
    """Logs of a ring that starts scattered and is measured long before it settles.

    An independent integration of the paper's protocol in real time, RK4 at 20 ms:
    dθ_i/dt = ω0_eff · arg Σ_j a_ij e^{i(θ_j − θ_i)}, θ_L = 2πft, with ω0_eff =
    1/(1/ω0 + ΔT) the rate the analysis assumes for agents at ω0 acting on information
    ΔT old.  The ring is built here from its definition (k/2 neighbours each side).
    Returns the true H²/N of the window and the start lags θ_L − θ_i."""
    period = 0.1
    rate = 1.0 / (1.0 / omega0 + period)
    a = np.zeros((n + 1, n + 1))
    for i in range(n + 1):
        for d in range(1, k // 2 + 1):
            a[i, (i + d) % (n + 1)] = a[i, (i - d) % (n + 1)] = 1.0
    rng = np.random.default_rng(n + k)
    theta = np.concatenate([[0.0], rng.uniform(-math.pi, math.pi, n)])
    lags0 = -theta[1:].copy()
    omega_l = 2 * math.pi * f

    def rhs(t: float, th: np.ndarray) -> np.ndarray:
        full = th.copy()
        full[0] = omega_l * t
        z = (a[1:] * np.exp(1j * (full[None, :] - full[1:, None]))).sum(axis=1)
        return np.concatenate([[omega_l], rate * np.angle(z)])

    dt, end = 0.02, settle + periods / f
    per_tick = round(period / dt)
    ticks = [(0.0, theta.copy())]
    for s in range(round(end / dt)):
        t = s * dt
        k1 = rhs(t, theta)
        k2 = rhs(t + dt / 2, theta + dt / 2 * k1)
        k3 = rhs(t + dt / 2, theta + dt / 2 * k2)
        k4 = rhs(t + dt, theta + dt * k3)
        theta = theta + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        if (s + 1) % per_tick == 0:
            ticks.append(((s + 1) * dt, theta.copy()))
    t = np.array([tk for tk, _ in ticks])
    th = np.array([v for _, v in ticks])
    th[:, 0] = omega_l * t
    folder.mkdir(parents=True)
    for rid in range(n + 1):
        with JsonlWriter(folder / f"robot-{rid}.jsonl", fsync_interval=0) as w:
            w.write(
                {
                    "type": "header",
                    "run_id": f"n{n}-k{k}-f{f}",
                    "robot_id": rid,
                    "k": k,
                    "role": "leader" if rid == 0 else "follower",
                    "period": period,
                    "speedup": 1.0,
                    "config": {
                        "leader": {"frequency": f},
                        "network": {"kind": "ring", "k": k},
                        "control": {"period": period},
                    },
                }
            )
            for i, (tk, h) in enumerate(zip(t, th[:, rid], strict=True)):
                wrapped = (h + math.pi) % (2 * math.pi) - math.pi
                w.write({"type": "tick", "n": i, "t_wall": 1.7e9 + tk, "heading": wrapped})
    window = {"t_start": 1.7e9 + settle, "t_end": 1.7e9 + end}
    (folder / "run.json").write_text(json.dumps({"clock_origin_wall": 1.7e9, "window": window}))
    sel = t >= settle - 1e-9
    c = np.cos(th[sel, 0:1] - th[sel, 1:])
    h_i = np.trapezoid(c, t[sel], axis=0) / (t[sel][-1] - t[sel][0])
    return float(np.sum(h_i**2) / n), lags0


UNSETTLED = [(40, 2, 0.01), (40, 8, 0.01), (20, 4, 0.02), (20, 2, 0.03)]


@pytest.fixture(scope="module")
def unsettled_runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("unsettled")
    truth = {
        (k, f): write_unsettled_run(root / f"k{k}-f{f:g}", n, k, f, OMEGA0, 15.0, 2)
        for n, k, f in UNSETTLED
    }
    return root, truth


def test_run_mapping_predicts_a_run_that_has_not_settled(unsettled_runs) -> None:
    """The "run" mapping integrates the protocol from the logged start headings: it must
    give the run's measured H²/N at the true ω0, where the settled prediction cannot
    (these rings relax over 10/λ_min, far longer than their 15 s of settling: the settled
    prediction misses them by 0.3–0.41 in H²/N)."""
    root, truth = unsettled_runs
    results = analyse_runs([root])
    assert len(results) == len(UNSETTLED)
    settled_miss = []
    for r in results:
        h2n, lags0 = truth[(r.k, r.frequency)]
        assert r.origin == 1.7e9
        got = np.array([r.start_lags[i] for i in range(1, r.n_followers + 1)])
        assert np.max(np.abs(np.angle(np.exp(1j * (got - lags0))))) < 1e-9
        # the analysis of the logs against the same trapezoid on the simulation's ticks
        assert r.h2n == pytest.approx(h2n, abs=1e-5)
        settled = predict_h2n(r.n_followers, r.k, r.frequency, OMEGA0, latency=r.latency)
        settled_miss.append(abs(settled - r.h2n))
    predicted = predict_runs(results, OMEGA0, "run")
    for r, p in zip(results, predicted, strict=True):
        # the model is the simulation's own equation, integrated by another method and
        # averaged over its own samples (docs/experiment-vs-theory.md: within 1e-4)
        print(f"N {r.n_followers} k {r.k} f {r.frequency}: measured {r.h2n:.6f} run {p:.6f}")
        assert p == pytest.approx(r.h2n, abs=1e-4), (r.k, r.frequency)
    print("settled prediction misses by", [round(m, 3) for m in settled_miss])
    assert min(settled_miss) > 0.1  # the runs had not settled: the mapping matters
    fit = fit_omega0(results, mapping="run")
    assert fit.omega0 == pytest.approx(OMEGA0, rel=0.02)
