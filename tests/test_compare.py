"""marabunta analyse: logs of known ground truth, measured and fitted against the theory."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from conftest import run_cli

from marabunta.lab.analysis.compare import analyse_runs, fit_omega0, predict_h2n
from marabunta.lab.theory.simulate import effective_latency, simulate_heading_consensus
from marabunta.logs.jsonl import JsonlWriter

OMEGA0 = 4.0
GRID = [(2, 0.02), (10, 0.02), (2, 0.06), (10, 0.06)]


def write_sim_logs(folder: Path, k: int, f: float) -> float:
    """Logs in the runtime's format from the nonlinear simulation; returns its H²/N."""
    sim = simulate_heading_consensus(10, k, f, omega0=OMEGA0, periods=4, seed=k)
    folder.mkdir(parents=True)
    for rid in range(11):
        with JsonlWriter(folder / f"robot-{rid}.jsonl", fsync_interval=0) as w:
            w.write(
                {
                    "type": "header",
                    "run_id": f"k{k}-f{f}",
                    "robot_id": rid,
                    "k": k,
                    "role": "leader" if rid == 0 else "follower",
                    "config": {"leader": {"frequency": f}, "network": {"kind": "ring", "k": k}},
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


def test_measured_response_matches_the_simulation(sim_runs) -> None:
    root, truth = sim_runs
    results = analyse_runs([root])
    assert sorted((r.k, r.frequency) for r in results) == sorted(GRID)
    for r in results:
        assert r.n_followers == 10
        assert r.h2n == pytest.approx(truth[(r.k, r.frequency)], abs=0.01)


def test_fitted_omega0_recovers_the_effective_agent_frequency(sim_runs) -> None:
    root, _ = sim_runs
    fit = fit_omega0(analyse_runs([root]))
    # stale information (mean age τ) slows the agents: ω0_eff = ω0 / (1 + ω0 τ)
    expected = OMEGA0 / (1 + OMEGA0 * effective_latency())
    assert fit.omega0 == pytest.approx(expected, rel=0.10)
    assert 0 < fit.sigma < 0.2 * fit.omega0
    assert fit.rss < 0.05


def test_mapped_prediction_orders_k_like_the_paper() -> None:
    # slow leader: more neighbours respond better; fast leader: fewer do
    assert predict_h2n(10, 10, 0.02, 3.0) > predict_h2n(10, 2, 0.02, 3.0)
    assert predict_h2n(10, 2, 0.06, 3.0) > predict_h2n(10, 10, 0.06, 3.0)
    # the LTI |h|² reading misses the fast-leader reversal at N = 10
    assert predict_h2n(10, 10, 0.06, 3.0, "lti") > predict_h2n(10, 2, 0.06, 3.0, "lti")


def test_analyse_cli(sim_runs, tmp_path: Path) -> None:
    root, truth = sim_runs
    proc = run_cli("analyse", str(root), "--omega0", "2.9", "--out", str(tmp_path), "--json")
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert len(result["runs"]) == 4
    assert result["fit"]["omega0"] == 2.9
    for r in result["runs"]:
        assert r["H2_over_N"] == pytest.approx(truth[(r["k"], r["frequency_hz"])], abs=0.01)
        assert abs(r["predicted_H2_over_N"] - r["H2_over_N"]) < 0.15
    assert (tmp_path / "compare.png").stat().st_size > 10_000
    assert json.loads((tmp_path / "analysis.json").read_text())["runs"] == result["runs"]


def test_analyse_cli_errors(tmp_path: Path) -> None:
    proc = run_cli("analyse", str(tmp_path / "missing"))
    assert proc.returncode == 2 and "missing: no such run folder" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    empty = tmp_path / "empty"
    empty.mkdir()
    proc = run_cli("analyse", str(empty))
    assert proc.returncode == 1 and "no run logs" in proc.stderr and "Traceback" not in proc.stderr
