"""The 11-robot mock swarm with ``--body ebot``: every robot process runs the real eBot
driver, Kalman localiser and heading PID against its own emulated eBot on a pty."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import run_cli

from marabunta.lab.swarm.launcher import SwarmSpec, run_swarm
from marabunta.logs.jsonl import read_records
from marabunta.logs.segments import find_logs

pytestmark = pytest.mark.slow

# x5, not the sim tests' x20: 11 Kalman filters at 20 Hz of accelerated time, plus their
# firmware, must still fit in real time on a shared 2-core machine (README, --body ebot)
SPEEDUP = 5


@pytest.fixture(scope="module")
def slow_all_to_all(tmp_path_factory):
    out = tmp_path_factory.mktemp("ebot-slow")
    spec = SwarmSpec(
        out=out, robots=11, k=10, frequency=0.01, periods=1, settle=10, speedup=SPEEDUP, body="ebot"
    )
    return run_swarm(spec)


def test_ebot_swarm_follows_a_slow_leader(slow_all_to_all) -> None:
    swarm, run, resp = slow_all_to_all
    assert sorted(run.tracks) == list(range(11))
    assert len(resp.H_i) == 10
    # the figure is the swarm's only if the robots held their clock (else it names why)
    assert swarm.verdict.valid, swarm.verdict.problems
    assert resp.H2_over_N > 0.9, resp.H_i
    # every robot ticked within the settle: its libraries were loaded before the launcher
    # set the origin (fb86cd4 imported filterpy after "ready", and its robots began 30-48 s
    # of clock time late, so the measured window held their start transient)
    origin = run.manifest["clock_origin_wall"]
    first = {rid: float(tr.t[0]) - origin for rid, tr in run.tracks.items()}
    assert max(first.values()) < swarm.spec.settle, first
    pids = {tr.header["pid"] for tr in run.tracks.values()}
    assert len(pids) == 11
    for tr in run.tracks.values():
        body = tr.header["config"]["body"]
        assert body["backend"] == "ebot"
        assert body["settings"]["port"].endswith(f"ptys/ebot-{tr.robot_id}")
        foot = tr.footer
        assert foot is not None and foot["body"]["handshakes"] >= 1
        # the stream really flowed through the driver into the localiser: 20 Hz of clock
        # time over 110 s is 2200 lines; allow for samples a loaded machine skipped
        assert foot["body"]["kalman_updates"] > 1000
        assert foot["body"]["wheel_commands"] > 500
    assert not list((swarm.out / "ptys").iterdir())  # the emulators cleaned up


def test_ebot_fast_leader_drops_the_response_markedly(slow_all_to_all, tmp_path: Path) -> None:
    swarm, _run, slow = slow_all_to_all
    out = tmp_path / "fast"
    # through filterpy's engine (the slow run has the default, structured one): the two
    # compute the same filter, so the contrast holds across them
    proc = run_cli(
        "swarm", "--robots", "11", "--k", "10", "--frequency", "0.1", "--periods", "2",
        "--settle", "10", "--speedup", "2", "--body", "ebot",
        "--ebot-localiser", "filterpy", "--out", str(out), "--json",
    )  # fmt: skip
    # x2: filterpy costs about twice the CPU, and a run the machine did not hold (exit 3)
    # reads a lower H²/N whatever the leader does
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert result["valid"] is True
    assert len(result["H_i"]) == 10
    assert result["H2_over_N"] < 0.3
    assert result["H2_over_N"] < slow.H2_over_N / 3
    # every robot ran the engine the flag named (its log's header holds its whole config)
    engines = {}
    for log in find_logs(out / "logs"):
        header = next(read_records(log))
        engines[header["robot_id"]] = header["config"]["body"]["settings"]["localiser"]["engine"]
    assert engines == {rid: "filterpy" for rid in range(11)}
    slow_header = next(read_records(find_logs(swarm.log_dir)[0]))
    assert "localiser" not in slow_header["config"]["body"]["settings"]  # the default


@pytest.mark.offclock
def test_ebot_localiser_without_the_ebot_body_is_a_usage_error(tmp_path: Path) -> None:
    proc = run_cli("swarm", "--ebot-localiser", "filterpy", "--out", str(tmp_path))
    assert proc.returncode == 2
    assert proc.stderr.strip() == "marabunta: error: --ebot-localiser needs --body ebot"
