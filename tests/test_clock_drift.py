"""Clock offsets with drift, recovered from a mock swarm's logs.

The swarm runs on one machine (one clock); the test then rewrites each robot's log as a robot
whose clock was off by o_i(t) = a_i + b_i (t − t_mid) would have written it: its own stamps
(ticks, arrivals, header, footer) shifted by o_i, and the send stamps it put in its frames
(the ``t_sent`` of the others' rx records) shifted by o_i too.  The injected a_i, b_i are the
reference the estimate is checked against.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from marabunta.lab.analysis.clocks import estimate_clock_models, estimate_offsets
from marabunta.lab.analysis.experiment import load_run, response
from marabunta.lab.fleet import collect
from marabunta.lab.swarm.launcher import SwarmSpec, run_swarm
from marabunta.logs.jsonl import read_records
from marabunta.logs.manifest import write_manifest
from marabunta.logs.segments import find_logs

PERIOD = 0.1  # control period ΔT of the mock robots
A = {0: 0.2, 1: 0.5, 2: -0.5, 3: 0.5, 4: -0.5}  # s, clock minus true time at t_mid
B = {0: 0.0, 1: 5e-3, 2: -5e-3, 3: -2e-3, 4: 3e-3}  # s/s: up to ±0.125 s over the 50 s run
CLOCK_BOUND = 5e-3  # s; docs/log-format.md: recovered to within 2.6 ms (2.3 ms idle or loaded)


def skew(src: Path, dst: Path, t_mid: float) -> None:
    dst.mkdir(parents=True)

    def o(rid: int, t: float) -> float:
        return A[rid] + B[rid] * (t - t_mid)

    logs = find_logs(src)  # each robot's log, whatever its (compressed) segments
    assert len(logs) == len(A)
    for path in logs:
        rid = int(path.stem.split("-")[1])
        lines = []
        for rec in read_records(path):
            if "t_wall" in rec:
                rec["t_wall"] += o(rid, rec["t_wall"])
            if rec["type"] in ("rx", "rxs"):  # one frame, or a sender's summary
                rec["t_sent"] += o(int(rec["from"]), rec["t_sent"])
            lines.append(json.dumps(rec))
        out = dst / f"robot-{rid}" / path.name
        out.parent.mkdir()
        out.write_text("\n".join(lines) + "\n")
        write_manifest(out, run_id=dst.name, robot_id=rid)


@pytest.fixture(scope="module")
def swarm_logs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("swarm")
    spec = SwarmSpec(out=out, robots=5, k=2, frequency=0.05, periods=2, settle=10, speedup=10)
    swarm, _run, _resp = run_swarm(spec)
    return swarm.log_dir


@pytest.mark.slow
def test_offsets_and_drift_are_recovered_within_a_few_ms(swarm_logs: Path, tmp_path: Path) -> None:
    truth = load_run(swarm_logs, align="none")
    t_all = np.concatenate([tr.t for tr in truth.tracks.values()])
    t_mid = 0.5 * (t_all.min() + t_all.max())
    skew(swarm_logs, tmp_path / "skewed", t_mid)
    skewed = load_run(tmp_path / "skewed", align="none")
    rx = {i: tr.rx for i, tr in skewed.tracks.items()}
    frames = {i: tr.rx_frames for i, tr in skewed.tracks.items()}  # an rxs stands for n frames
    est = estimate_clock_models(rx, sorted(skewed.tracks), reference=0, frames=frames)
    const = estimate_offsets(rx, sorted(skewed.tracks), reference=0)
    worst, worst_const = 0.0, 0.0
    for rid, tr in truth.tracks.items():
        t = tr.t  # true times of this robot's ticks
        want = (A[rid] - A[0]) + (B[rid] - B[0]) * (t - t_mid)  # o_i − o_ref at those times
        t_ref = t + A[0] + B[0] * (t - t_mid)  # the same instants on the reference clock
        err = np.abs(est.at(rid, t_ref) - want)
        worst = max(worst, float(err.max()))
        worst_const = max(worst_const, float(np.abs(const.offsets[rid] - want).max()))
        assert err.max() < CLOCK_BOUND, f"robot {rid}: off by up to {err.max() * 1e3:.2f} ms"
        assert est.drift[rid] == pytest.approx(B[rid] - B[0], abs=1e-3)
    # the drift matters here: one constant offset per robot misses by more than a period
    assert worst_const > PERIOD > worst
    print(f"clock error: drift model {worst * 1e3:.2f} ms, constant offsets {worst_const:.3f} s")


@pytest.mark.slow
def test_collected_run_measures_what_the_unskewed_logs_say(
    swarm_logs: Path, tmp_path: Path
) -> None:
    truth = load_run(swarm_logs, align="none")
    lead = truth.tracks[0]
    t_mid = 0.5 * (lead.t[0] + lead.t[-1])
    skew(swarm_logs, tmp_path / "skewed", t_mid)
    t0, t1 = lead.t[0] + 12.0, lead.t[-1] - 2.0  # true time
    want = response(truth, t0, t1)
    outcomes = collect.local_outcomes(tmp_path, "skewed")
    assert all(o.status == "ok" for o in outcomes.values())
    an = collect.analyse(tmp_path, "skewed", outcomes)
    assert an.run is not None and an.offsets is not None
    ref = lambda t: t + A[0] + B[0] * (t - t_mid)  # noqa: E731  the leader's clock
    got = response(an.run, ref(t0), ref(t1))
    raw = response(load_run(tmp_path / "skewed", align="none"), ref(t0), ref(t1))
    for rid, h in want.H_i.items():
        assert got.H_i[rid] == pytest.approx(h, abs=5e-3)
    assert max(abs(raw.H_i[r] - want.H_i[r]) for r in want.H_i) > 0.02  # skew did matter
    assert got.H2 == pytest.approx(want.H2, abs=0.02)
    report = collect.write_report(an, tmp_path, plot=False).read_text()
    assert "| 1 | ok |" in report and math.isfinite(an.response.H2)
