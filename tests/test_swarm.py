"""The 11-robot mock swarm over real UDP loopback sockets, accelerated: robots shared by two
worker processes (the default), or one ``marabunta run`` process per robot."""

from __future__ import annotations

import json
import math
import signal
import time
from pathlib import Path

import pytest
from conftest import run_cli, wait_for

from marabunta.errors import SwarmError, UsageError
from marabunta.lab.analysis.experiment import load_run, run_start
from marabunta.lab.analysis.validity import judge
from marabunta.lab.swarm.launcher import (
    LATE_REAL,
    Swarm,
    SwarmSpec,
    initial_pose,
    robot_config,
    run_swarm,
)
from marabunta.logs.jsonl import read_records

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def slow_all_to_all(tmp_path_factory):
    out = tmp_path_factory.mktemp("slow")
    # x5, as the main job: at x10 beside two CPU hogs and a busy second worker one robot
    # skipped 3 % of its deadlines (a run that is not valid), and at x20 a worker starved
    # for 75 ms outlived the TTL in robot time, and its five robots lost their neighbours.
    # settle 30 s: the followers agree within 2 s on the circular mean of the random start
    # headings, which can lie almost opposite the leader; escaping that antipodal state
    # took 18 s in one run on a busy machine (lag 174° at 2 s, 15° at 16 s, the steady
    # 9° from 24 s on), and a 10 s settle measured that transient as H²/N 0.89.
    spec = SwarmSpec(
        out=out, robots=11, k=10, frequency=0.01, periods=1, settle=30, speedup=5, workers=2
    )
    return run_swarm(spec)


def test_all_to_all_follows_a_slow_leader(slow_all_to_all) -> None:
    swarm, run, resp = slow_all_to_all
    assert sorted(run.tracks) == list(range(11))
    assert run.leader_id == 0 and run.k == 10
    assert len(resp.H_i) == 10
    # the figure is the swarm's only if the robots held their clock (else it names why)
    assert swarm.verdict.valid, swarm.verdict.problems
    assert resp.H2_over_N > 0.9, resp.H_i
    assert pytest.approx(sum(h * h for h in resp.H_i.values())) == resp.H2
    # two worker processes hosted the robots, which talked over UDP
    pids = {tr.header["pid"] for tr in run.tracks.values()}
    assert len(pids) == 2
    assert sorted(tr.footer["process"]["robots"] for tr in run.tracks.values()) == [5] * 5 + [6] * 6
    for tr in run.tracks.values():
        assert tr.header["config"]["comms"]["backend"] == "udp"
        assert tr.footer is not None and tr.footer["decoder"]["accepted"] > 100
        # every robot heard exactly its configured neighbours (all 10 others here)
        assert sorted(tr.rx) == tr.header["neighbours"] == sorted(set(range(11)) - {tr.robot_id})
        assert tr.rx_count > 100
    # one machine, one clock: the offsets estimated from the frames are ~0
    aligned = load_run(swarm.log_dir, align="clocks")
    assert aligned.offsets is not None and aligned.offsets.pairs == 55
    assert max(abs(o) for o in aligned.offsets.offsets.values()) < 0.005


def test_fast_leader_drops_the_response_markedly(slow_all_to_all, tmp_path: Path) -> None:
    _swarm, _run, slow = slow_all_to_all
    out = tmp_path / "fast"
    proc = run_cli(
        "swarm",
        "--robots",
        "11",
        "--k",
        "10",
        "--frequency",
        "0.1",
        "--periods",
        "2",
        "--settle",
        "10",
        "--speedup",
        "5",
        "--out",
        str(out),
        "--json",
    )
    # x5: at x20 a busy machine made the robots overrun (a figure the swarm did not
    # hold is not valid, exit 3), and that alone lowers H²/N
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert result["valid"] is True and result["problems"] == []
    assert set(result) >= {"H2", "H2_over_N", "H_i"}
    assert len(result["H_i"]) == 10
    assert result["H2_over_N"] < 0.3
    assert result["H2_over_N"] < slow.H2_over_N / 3
    assert (out / "headings.png").stat().st_size > 10_000
    assert json.loads((out / "response.json").read_text())["H2"] == result["H2"]


def signal_during_run(spec: SwarmSpec, at: float, key: int, sig: signal.Signals) -> Swarm:
    """Start ``spec``'s swarm, send ``sig`` to process ``key`` at ``at`` clock s, reap it."""
    swarm = Swarm(spec)
    swarm.prepare()
    swarm.start()
    try:
        while swarm.elapsed() < at:
            time.sleep(0.05)
        swarm.procs[key].send_signal(sig)
        swarm.procs[key].wait(30)
    except BaseException:
        swarm.terminate()
        raise
    return swarm


def test_a_worker_stopped_from_outside_makes_the_run_incomplete(tmp_path: Path) -> None:
    # SIGINT ends a worker's robots cleanly, with status 0: what a `pkill -INT` of a
    # swarm's workers does.  Their logs then stop short of the measured window.
    spec = SwarmSpec(
        out=tmp_path, robots=5, k=2, frequency=0.02, periods=1, settle=0, speedup=10, workers=2
    )
    swarm = signal_during_run(spec, 10.0, 0, signal.SIGINT)
    assert swarm.procs[0].returncode == 0
    try:
        with pytest.raises(
            SwarmError,
            match=r"1 process\(es\) ended before the run's end \(worker 0 \(robots 0\.\.2\) "
            r"exited 0 at \d+\.\d s of 50 s: stopped from outside\?\); the run is incomplete",
        ):
            swarm.wait()
    except BaseException:
        swarm.terminate()
        raise
    # the other worker ran its robots to the end, and the stopped ones' logs say why
    assert swarm.procs[1].returncode == 0
    footers = {}
    for rid in range(5):
        recs = list(read_records(swarm.log_dir / f"robot-{rid}.jsonl"))
        footers[rid] = recs[-1]
        assert footers[rid]["type"] == "footer"
    assert all(footers[rid]["ticks"] < 0.5 * footers[4]["ticks"] for rid in (0, 1, 2))
    assert {footers[rid]["stop_reason"] for rid in (0, 1, 2)} == {"SIGINT"}
    assert {footers[rid]["stop_reason"] for rid in (3, 4)} == {"duration reached"}


def test_a_robot_that_begins_inside_the_measured_window_fails_the_run(tmp_path: Path) -> None:
    # a robot held up (here SIGSTOP, from before the origin until well past the settle)
    # begins inside the measured window: its start transient would read as its
    # response, so the run is refused, and its logs are kept
    spec = SwarmSpec(out=tmp_path, robots=3, k=2, frequency=0.05, periods=1, settle=5, speedup=10)
    swarm = Swarm(spec)
    swarm.prepare()
    swarm.start()
    try:
        swarm.procs[1].send_signal(signal.SIGSTOP)
        resume = spec.settle + LATE_REAL * spec.speedup + 4.0  # clock s after the origin
        while swarm.elapsed() < resume:
            time.sleep(0.05)
        swarm.procs[1].send_signal(signal.SIGCONT)
        swarm.wait()
        swarm.write_manifest()
    except BaseException:
        swarm.terminate()
        raise
    finally:
        swarm.close()
    run = load_run(swarm.log_dir)
    first = {rid: float(tr.t[0]) - swarm.start_at for rid, tr in run.tracks.items()}
    assert first[1] >= resume and max(first[0], first[2]) < spec.settle, first
    with pytest.raises(
        SwarmError,
        match=r"^1 robot\(s\) began inside the measured window \(robot 1 at \d+\.\d s of clock "
        r"time; the settle is 5 s\): their start transient would bias the response; logs kept in ",
    ):
        swarm.check_starts(run)
    assert swarm.late_starts(run).keys() == {1}
    # the run's verdict names the late start (the launcher measures such a run and
    # reports it not valid rather than refusing it)
    verdict = judge(run, *swarm.window())
    assert not verdict.valid and "late_start" in verdict.kinds
    assert verdict.checks["late_starts"].keys() == {"1"}
    assert verdict.checks["late_starts"]["1"] == pytest.approx(first[1] - spec.settle, abs=1e-3)


def test_killed_robot_leaves_its_neighbours_tables_within_the_ttl(tmp_path: Path) -> None:
    # one `marabunta run` process per robot: the robot service's own command
    spec = SwarmSpec(
        out=tmp_path,
        robots=11,
        k=2,
        frequency=0.05,
        periods=1.5,
        settle=0,
        speedup=10,
        ttl=1.5,
        workers=0,
    )
    # killed once it has ticked 60 times (an event, not a clock time: on a busy machine
    # eleven interpreters start late, and robot 5 may have begun long after the origin)
    swarm = Swarm(spec)
    swarm.prepare()
    swarm.start()
    try:
        victim_log = swarm.log_dir / "robot-5.jsonl"
        wait_for(
            lambda: victim_log.exists() and victim_log.read_bytes().count(b'"type":"tick"') >= 60,
            60, "robot 5's 60th tick",
        )  # fmt: skip
        assert swarm.elapsed() < spec.duration - 5 * spec.ttl, "no run left after the kill"
        swarm.procs[5].send_signal(signal.SIGKILL)
        swarm.procs[5].wait(30)
        swarm.wait(expect_dead={5})
    except BaseException:
        swarm.terminate()
        raise
    period = spec.period
    victim = list(read_records(swarm.log_dir / "robot-5.jsonl"))
    assert victim[0]["type"] == "header" and victim[-1]["type"] != "footer"
    assert sum(r["type"] == "tick" for r in victim) > 50
    for nb in (4, 6):
        recs = list(read_records(swarm.log_dir / f"robot-{nb}.jsonl"))
        # the arrival of the last frame from 5: the end of the last rx summary of it
        last_rx = max(r["t1"] for r in recs if r["type"] == "rxs" and r["from"] == 5)
        ticks = [r for r in recs if r["type"] == "tick"]
        assert any(5 in r["nbrs"] for r in ticks if r["t_mono"] < last_rx)
        after = [r for r in ticks if r["t_mono"] > last_rx + spec.ttl + period]
        assert after, "the run should go on well past the TTL"
        assert all(5 not in r["nbrs"] for r in after)
        lost = [r for r in recs if r["type"] == "event" and r["event"] == "neighbour_lost"]
        assert [r["robot"] for r in lost] == [5]
        # dropped at exactly the first tick after the TTL ran out (however late that tick)
        t_lost = lost[0]["t_mono"]
        assert t_lost - last_rx > spec.ttl
        before = max(r["t_mono"] for r in ticks if r["t_mono"] < t_lost)
        assert before - last_rx <= spec.ttl
        assert recs[-1]["type"] == "footer"
    # robots that are not 5's neighbours never used it
    far = [r for r in read_records(swarm.log_dir / "robot-8.jsonl") if r["type"] == "tick"]
    assert all(5 not in r["nbrs"] for r in far)


#: the simulated body's heading rate 1/τ (body.settings.time_constant = 0.15 s)
BODY_OMEGA0 = 1 / 0.15
#: The analysis models a robot as that first-order body acting on information ΔT old
#: (docs/experiment-vs-theory.md).  Measured on this 2-core machine (load 7–11) at
#: speed-up 5: 6.73 rad/s at ΔT = 0.1 s, 6.3–6.4 at ΔT = 0.2 s, within 5 % of 1/τ.
#: (At speed-up 20 a loaded machine's scheduling delays, 20× longer in robot time, age
#: the information further: 2.8–6.2 rad/s were seen, so this test runs at 5.)
BODY_REL = 0.15


def test_grid_then_analyse_end_to_end(tmp_path: Path) -> None:
    fits = {}
    for period in ("0.1", "0.2"):
        out = tmp_path / f"grid-{period}"
        proc = run_cli(
            "swarm", "--robots", "5", "--k", "2", "4", "--frequency", "0.05", "--periods", "1",
            "--settle", "5", "--speedup", "5", "--period", period, "--out", str(out),
        )  # fmt: skip
        assert proc.returncode == 0, proc.stderr
        assert "k=2" in proc.stdout and "k=4" in proc.stdout
        summary = json.loads((out / "summary.json").read_text())
        # each cell shows its flag and its worst robot's overruns / rejected / coverage
        row = next(line for line in proc.stdout.splitlines() if line.startswith("   0.05 Hz"))
        for r in summary["runs"]:
            c = r["checks"]
            cell = (
                f"{r['H2_over_N']:.3f} ok {c['overrun_share']['worst']:.0%}/"
                f"{c['rejected_share']['worst']:.0%}/{c['coverage']['worst']:.0%}"
            )
            assert r["valid"] and cell in row, (cell, row)
        assert sorted(r["k"] for r in summary["runs"]) == [2, 4]
        assert all(len(r["H_i"]) == 4 and r["period"] == float(period) for r in summary["runs"])
        proc = run_cli("analyse", str(out), "--json")
        assert proc.returncode == 0, proc.stderr
        result = json.loads(proc.stdout)
        measured = {r["k"]: r["H2_over_N"] for r in result["runs"]}
        # analyse measures the same window the swarm did (the run manifest)
        assert measured == {r["k"]: pytest.approx(r["H2_over_N"]) for r in summary["runs"]}
        assert {r["period"] for r in result["runs"]} == {float(period)}  # from the headers
        fits[period] = result["fit"]
        assert result["fit"]["omega0"] == pytest.approx(BODY_OMEGA0, rel=BODY_REL)
        assert 0 < result["fit"]["omega0_sigma"] < 0.1 * result["fit"]["omega0"]
        assert (out / "compare.png").exists()
    # the period is read from the logs, so both grids see the same robots (measured: 5 %
    # apart); ignoring ΔT, their effective rates 1/(1/ω0 + ΔT) would be 4.0 and 2.9 rad/s
    assert fits["0.2"]["omega0"] == pytest.approx(fits["0.1"]["omega0"], rel=0.10)


def test_aligned_start_puts_every_robot_at_the_leaders_initial_heading(tmp_path: Path) -> None:
    # the reference is the raw logs: each robot's first tick record, before it has turned
    headings = {}
    for start in ("random", "aligned"):
        out = tmp_path / start
        proc = run_cli(
            "swarm", "--robots", "7", "--k", "2", "--frequency", "0.05", "--periods", "0.2",
            "--settle", "1", "--speedup", "5", "--start", start, "--out", str(out),
        )  # fmt: skip
        # this test reads start headings, not H²/N: two overruns of a busy machine in this
        # 5 s run make it not valid (exit 3), which changes nothing below
        valid = json.loads((out / "response.json").read_text())["valid"]
        assert proc.returncode == (0 if valid else 3), proc.stderr
        (log_dir,) = (p.parent for p in out.rglob("run.json"))
        assert json.loads((log_dir / "run.json").read_text())["start"] == start
        headings[start] = {}
        for rid in range(7):
            recs = read_records(log_dir / f"robot-{rid}.jsonl")
            first = next(r for r in recs if r["type"] == "tick")
            headings[start][rid] = first["heading"]
    # aligned: the leader's initial heading, 0 (its config says 0 degrees)
    assert all(abs(h) < 1e-6 for h in headings["aligned"].values()), headings["aligned"]
    # random (the default): the seeded starts, spread around the circle
    assert max(abs(h) for h in headings["random"].values()) > 1.0, headings["random"]
    # the run's start lags, as the run mapping reads them, are all 0 when aligned
    run = load_run(log_dir)
    _origin, lags = run_start(run)
    assert sorted(lags) == list(range(1, 7))
    # a follower's lag is what the leader's command turned before the leader's own first
    # tick (its body stands still until then): 2π·0.05 Hz·t of that tick, from the raw log
    # (on time, a tick or less: under 0.05 rad; a busy machine may start the leader late)
    lead_t = next(r for r in read_records(log_dir / "robot-0.jsonl") if r["type"] == "tick")["t"]
    expected = math.remainder(-2.0 * math.pi * 0.05 * lead_t, 2.0 * math.pi)
    assert all(abs(lag - expected) < 0.01 for lag in lags.values()), (lags, lead_t)
    if lead_t <= 0.1:
        assert all(abs(lag) < 0.05 for lag in lags.values()), lags


@pytest.mark.offclock
def test_start_other_than_random_or_aligned_is_a_usage_error(tmp_path: Path) -> None:
    proc = run_cli("swarm", "--robots", "3", "--start", "sideways", "--out", str(tmp_path))
    assert proc.returncode == 2
    assert "--start" in proc.stderr and "sideways" in proc.stderr
    assert "Traceback" not in proc.stderr
    with pytest.raises(UsageError, match=r"--start must be random or aligned, got 'north'"):
        SwarmSpec(out=tmp_path, robots=3, k=2, start="north").check()  # type: ignore[arg-type]


def test_aligned_ebot_start_keeps_the_positions_and_zeroes_the_headings(tmp_path: Path) -> None:
    rand = SwarmSpec(out=tmp_path, robots=5, k=2, body="ebot", seed=3)
    aligned = SwarmSpec(out=tmp_path, robots=5, k=2, body="ebot", seed=3, start="aligned")
    for rid in range(5):
        x, y, _h = initial_pose(rand, rid)
        xa, ya, ha = initial_pose(aligned, rid)
        assert (xa, ya, ha) == (x, y, 0.0)
        cfg = robot_config(aligned, rid)["body"]["settings"]
        assert (cfg["x"], cfg["y"], cfg["heading"]) == (x, y, 0.0)
    assert len({initial_pose(rand, rid)[2] for rid in range(5)}) == 5
