"""Operator commands on the user's paths, in real time: ``marabunta fleet goto|halt``
against ``marabunta serve`` robots reached over real sshd (configs from
``tools/make_configs.py``: per-sender groups; two run perimeter defence, one heading
consensus), and ``marabunta swarm --command``: its orders at their time, and perimeter
defence gathering at a light sent by the lab."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from conftest import table_row as row
from conftest import wait_for as wait
from robot_install import REPO
from test_fleet_recipe import LAB, _udp_configs, fleet, serve_fleet, stop_all, ticks

from marabunta.comms import keys
from marabunta.comms.codec import Command, CommandOp
from marabunta.lab.fleet.command import broadcast
from marabunta.logs.jsonl import read_records


def _orders(log: Path) -> list[dict]:
    try:
        return [r for r in read_records(log) if r.get("event") == "operator_command"]
    except Exception:  # a log being written under us: try again
        return []


@pytest.mark.slow
@pytest.mark.skipif(os.geteuid() != 0, reason="needs root: sshd")
def test_fleet_orders_reach_the_running_behaviours_and_the_table_says_what_came_of_them(
    tmp_path: Path, lab, stage_root
) -> None:
    ids = [0, 1, 2]
    paths, _key, settings = _udp_configs(tmp_path, 3)
    key = tmp_path / "configs" / "swarm.key"
    (tmp_path / "lab.key").write_bytes(LAB.pem())
    (tmp_path / "lab.key").chmod(0o600)

    def perimeter_on_two(rid: int, data: dict) -> None:
        data["log"].pop("dir")  # as make_configs wrote it: the unit's $LOGS_DIRECTORY
        if rid in (0, 1):  # robot 2 keeps heading consensus, which takes no orders
            data["behaviour"] = {"name": "perimeter_defence"}

    served = serve_fleet(tmp_path, lab, stage_root, paths, key, settings,
                                   perimeter_on_two)  # fmt: skip
    inv, logs, procs, errs = served.inv, served.logs, served.procs, served.errs
    try:
        # -- during a run (started as `fleet start` does, without its ssh confirmation) -----
        t_at = time.time() + 1.0
        broadcast([Command(CommandOp.START, "op1", int(t_at * 1e9))], key=keys.load_key(key),
                  signer=LAB, backend="udp", settings=settings)  # fmt: skip
        run_logs = {rid: logs[rid] / "op1" / f"robot-{rid}.jsonl" for rid in ids}
        for rid in ids:
            wait(lambda r=rid: len(ticks(run_logs[r])) >= 5, what=f"robot {rid} ticking")
        proc = fleet("goto", "1.5", "-2", "--inventory", str(inv))
        assert proc.returncode == 1, proc.stdout + proc.stderr  # robot 2 did not take it
        for rid in (0, 1):
            assert "taken by PerimeterDefence" in row(proc.stdout, rid), proc.stdout
            assert row(proc.stdout, rid).split()[2] == "ok", proc.stdout
        assert "ignored by HeadingConsensus" in row(proc.stdout, 2), proc.stdout
        assert "FAILED" in row(proc.stdout, 2), proc.stdout
        proc = fleet("halt", "--inventory", str(inv), "--robots", "1")
        assert proc.returncode == 0, proc.stdout + proc.stderr  # robot 1 took it: all did
        assert "taken by PerimeterDefence" in row(proc.stdout, 1) and "1/1 robots ok" in proc.stdout
        with pytest.raises(AssertionError, match="no row for robot 2"):
            row(proc.stdout, 2)
        for rid in ids:
            wait(lambda r=rid: len(_orders(run_logs[r])) >= (2 if r == 1 else 1),
                 what=f"robot {rid}'s order events")  # fmt: skip
        broadcast([Command(CommandOp.STOP, "op1")], key=keys.load_key(key), signer=LAB,
                  backend="udp", settings=settings)  # fmt: skip
        for rid in ids:
            wait(lambda r=rid: (logs[r] / "op1" / f"robot-{r}.manifest.json").exists(),
                 what=f"robot {rid} ending op1")  # fmt: skip
        for rid in ids:
            got = [(e["name"], e["args"], e["taken"]) for e in _orders(run_logs[rid])]
            want = [("goto", {"x": 1.5, "y": -2.0}, rid != 2)]
            assert got == ([*want, ("stop", {}, True)] if rid == 1 else want), got
            # the run went on after the orders, to the STOP
            recs = list(read_records(run_logs[rid]))
            last_order = _orders(run_logs[rid])[-1]["t_wall"]
            assert sum(1 for r in recs if r["type"] == "tick" and r["t_wall"] > last_order) >= 3
            assert recs[-1]["type"] == "footer" and recs[-1]["stop_reason"] == "stop command"
            status = json.loads((logs[rid] / "status.json").read_text())
            outcomes = [e["outcome"] for e in status["operator"]["recent"]]
            taken = "ignored" if rid == 2 else "taken"
            assert outcomes == ([taken, taken] if rid == 1 else [taken]), outcomes
        assert (
            "robot 1: operator command goto x=1.5 y=-2 taken by PerimeterDefence"
            in errs[1].read_text()
        )
        assert (
            "robot 2: operator command goto x=1.5 y=-2 ignored by HeadingConsensus"
            in errs[2].read_text()
        )
    except AssertionError as err:
        tails = "".join(f"\n--- robot {r}:\n" + errs[r].read_text()[-3000:] for r in ids)
        raise AssertionError(f"{err}{tails}") from err
    finally:
        stop_all(procs)


@pytest.mark.offclock
def test_fleet_order_mistakes_are_one_line_and_exit_2(tmp_path: Path) -> None:
    inv = tmp_path / "fleet.yaml"
    inv.write_text(yaml.safe_dump({"robots": {1: "192.0.2.7"}}))
    for args, message in [
        (("goto", "1", "nan"), "goto: y must be finite, got nan"),
        (("light", "1e6", "0"), "light: x must be within ±100000"),
        (("order", "Spread", "r=1"), "Spread: operator command name must be"),
        (("order", "spread", "r"), "argument 'r': expected KEY=NUMBER"),
        (("goto", "1", "two"), "argument Y: invalid float value: 'two'"),
    ]:
        proc = fleet(*args, "--inventory", str(inv))
        assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
        assert message in proc.stderr and proc.stderr.strip().count("\n") == 0, proc.stderr


@pytest.mark.slow
def test_the_mock_swarm_sends_its_orders_at_their_time_on_the_swarms_clock(tmp_path) -> None:
    out = tmp_path / "sw"
    speedup = 10.0
    proc = subprocess.run(
        [sys.executable, "-m", "marabunta", "swarm", "--robots", "3", "--k", "2",
         "--frequency", "0.5", "--periods", "2", "--settle", "1", "--speedup", f"{speedup:g}",
         "--command", "2:goto:1.25:-0.5", "--command", "4:stop", "--out", str(out), "--json"],
        capture_output=True, text=True, timeout=300, env={**os.environ, "PYTHONPATH": str(REPO)},
    )  # fmt: skip
    # 3: the run's H^2/N is not valid (overruns on a busy machine): not what is tested here
    assert proc.returncode in (0, 3), proc.stderr
    result = json.loads(proc.stdout)
    run = json.loads((Path(result["logs"]) / "run.json").read_text())
    origin = run["clock_origin_wall"]
    sent = run["orders"]
    assert [(o["name"], o["args"]) for o in sent] == [("goto", {"x": 1.25, "y": -0.5}),
                                                      ("stop", {})]  # fmt: skip
    for rid in range(3):
        events = _orders(Path(result["logs"]) / f"robot-{rid}.jsonl")
        assert [(e["name"], e["args"], e["cmd_id"]) for e in events] == [
            ("goto", {"x": 1.25, "y": -0.5}, 1),
            ("stop", {}, 2),
        ]
        for e, t in zip(events, (2.0, 4.0), strict=True):
            # sent at T on the swarm's clock (every process shares it) and heard at the
            # robot's next read: within 1 s of swarm time (10 ticks, 0.1 s real at x10)
            assert 0 <= e["t_issued"] - (origin + t) <= e["t_wall"] - (origin + t) < 1.0, e


def _track_ends(log: Path) -> tuple[dict, dict]:
    ticks = [r for r in read_records(log) if r["type"] == "tick"]
    return ticks[0], ticks[-1]


@pytest.mark.slow
def test_perimeter_defence_gathers_at_a_light_sent_by_the_lab(tmp_path: Path) -> None:
    """The issue's "perimeter defence gathers at a light sent by the lab": five robots,
    started close together around the origin, are shown a light at (1.5, 1) 2 s into the
    run; by the end of 60 s (enough at 0.05 m/s for the ~1.8 m) every one stands within
    0.9 m of it: the behaviour's default gather_radius (0.6 m, where it stops driving to
    the point) plus one spacing (0.3 m, the push that keeps gathered robots apart)."""
    light = (1.5, 1.0)
    proc = subprocess.run(
        [sys.executable, "-m", "marabunta", "swarm", "--behaviour", "perimeter_defence",
         "--robots", "5", "--duration", "60", "--speedup", "10",
         "--command", f"2:light:{light[0]:g}:{light[1]:g}", "--out", str(tmp_path / "pd"),
         "--json"],
        capture_output=True, text=True, timeout=300, env={**os.environ, "PYTHONPATH": str(REPO)},
    )  # fmt: skip
    # 3: the run's timing is not valid (overruns on a busy machine); the sim body moves on
    # the clock whatever the ticks, so where the robots end is still what is tested
    assert proc.returncode in (0, 3), proc.stderr
    logs = Path(json.loads(proc.stdout)["logs"])
    for rid in range(5):
        log = logs / f"robot-{rid}.jsonl"
        assert [(e["name"], e["args"], e["outcome"]) for e in _orders(log)] == [
            ("light", {"x": light[0], "y": light[1]}, "taken")
        ]
        first, last = _track_ends(log)
        start = math.hypot(first["x"] - light[0], first["y"] - light[1])
        end = math.hypot(last["x"] - light[0], last["y"] - light[1])
        assert start > 1.2, (rid, start)  # it had to travel to get there
        assert end <= 0.9, (rid, end, last)
