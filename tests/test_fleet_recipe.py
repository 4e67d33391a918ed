"""The lab's real path with the configs ``tools/make_configs.py`` writes, used as written.

``marabunta serve`` robots on loopback UDP with per-sender multicast groups (what
make_configs writes), commanded by ``marabunta fleet`` over real sshd: a robot in idle
hears START whatever its groups setting; a robot that cannot start says why; a robot
killed mid-run rejoins its run and ``fleet collect`` reports its gap; robots of another
run are never neighbours; the journal says ready / run started / run ended at the
default level; an unsynchronised clock and stale commands are said once.
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from conftest import base_config
from conftest import table_row as row
from conftest import wait_for as wait
from robot_install import REPO

from marabunta import config
from marabunta.body import open_body
from marabunta.comms import keys, labkey, registry
from marabunta.comms.codec import Command, CommandOp, CommandSender, parse_command
from marabunta.lab.analysis.experiment import RobotTrack, RunData, gaps, load_track, response
from marabunta.lab.fleet.command import broadcast
from marabunta.lab.fleet.ops import why_not
from marabunta.logs.jsonl import read_records
from marabunta.runtime.clock import ManualClock
from marabunta.runtime.service import RobotService
from marabunta.runtime.timesync import ClockState

WALL0 = 1.8e9
LAB = labkey.LabSigner.generate()  # the lab's command key; robots' configs hold its public half


def lab_config(data: dict) -> dict:
    data["swarm"]["lab_public_key"] = LAB.public_text
    return data


def free_udp_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def make_configs(out: Path, *args: str) -> dict[int, Path]:
    """Run tools/make_configs.py as a user would; return its files by robot id."""
    proc = subprocess.run(
        [sys.executable, str(REPO / "tools" / "make_configs.py"), "--out", str(out), *args],
        capture_output=True, text=True, timeout=120, env={**os.environ, "PYTHONPATH": str(REPO)},
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    paths = [Path(line) for line in proc.stdout.split()]
    return {int(re.search(r"robot-(\d+)\.yaml", p.name).group(1)): p for p in paths}


def fleet(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "marabunta", "fleet", *args],
        capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )  # fmt: skip


def ticks(path: Path) -> list[dict]:
    try:
        return [r for r in read_records(path) if r["type"] == "tick"]
    except Exception:  # a log being rotated under us: try again
        return []


def state(log_dir: Path) -> str | None:
    try:
        return json.loads((log_dir / "status.json").read_text())["state"]
    except (OSError, ValueError, KeyError):
        return None


def serve(exe: list[str], cfg: Path, logs: Path, err: Path) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if k != "NOTIFY_SOCKET"}
    env["LOGS_DIRECTORY"] = str(logs)
    with err.open("ab") as f:
        return subprocess.Popen([*exe, "serve", "--config", str(cfg)], env=env,
                                stdout=subprocess.DEVNULL, stderr=f)  # fmt: skip


def stop_all(procs: dict[int, subprocess.Popen]) -> None:
    for p in procs.values():
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    for p in procs.values():
        try:
            p.wait(20)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


@dataclass
class ServedFleet:
    """Robots staged as the installer leaves them, behind real sshd, running ``serve``."""

    inv: Path  # the inventory that names them
    roots: dict[int, Path]
    logs: dict[int, Path]  # each robot's log folder ($LOGS_DIRECTORY)
    errs: dict[int, Path]  # each service's stderr (its journal)
    procs: dict[int, subprocess.Popen] = field(default_factory=dict)

    def serve(self, rid: int) -> subprocess.Popen:
        """Start (or restart, as Restart=on-failure would) robot ``rid``'s service."""
        exe = [str(self.roots[rid] / "opt/marabunta/venv/bin/marabunta")]
        conf = self.roots[rid] / f"etc/marabunta/{rid}.yaml"
        self.procs[rid] = serve(exe, conf, self.logs[rid], self.errs[rid])
        return self.procs[rid]


def serve_fleet(
    tmp_path: Path,
    lab: Any,
    stage_root: Any,
    paths: dict[int, Path],
    key: Path,
    settings: dict,
    edit: Callable[[int, dict], None] | None = None,
) -> ServedFleet:
    """Stage each robot (its config after ``edit(rid, data)``), write the inventory, start
    every robot's service and wait until all are idle."""
    roots, robots = {}, {}
    for rid in paths:
        r = lab.start_robot(rid, stage_root())
        roots[rid] = r.root
        if edit is not None:
            data = yaml.safe_load(paths[rid].read_text())
            edit(rid, data)
            paths[rid].write_text(yaml.safe_dump(data))
        stage(r.root, rid, paths[rid], key)
        robots[rid] = {"host": "127.0.0.1", "port": r.port, "root": str(r.root)}
    robots[0]["role"] = "leader"
    inv = tmp_path / "fleet.yaml"
    inv.write_text(yaml.safe_dump({
        "swarm": {"key": str(key), "comms": {"backend": "udp", "settings": settings}},
        "defaults": lab.defaults(),
        "robots": robots,
    }))  # fmt: skip
    logs = {rid: roots[rid] / f"var/log/marabunta/{rid}" for rid in paths}
    errs = {rid: tmp_path / f"service-{rid}.log" for rid in paths}
    served = ServedFleet(inv, roots, logs, errs)
    try:
        for rid in paths:
            served.serve(rid)
        for rid in paths:
            wait(lambda r=rid: state(logs[r]) == "idle", what=f"robot {rid} idle")
    except BaseException:
        stop_all(served.procs)
        raise
    return served


# -- the lab's commands reach idle robots with per-sender groups ------------------------------


def test_the_lab_reaches_an_idle_per_sender_robot_as_issuer_0xFFFE(tmp_path: Path) -> None:
    """The lab's issuer (0xFFFE, past any per-sender group) sends a START that a robot with
    per-sender groups, idle (subscribed to nobody), receives and authenticates."""
    key = keys.generate_key(tmp_path / "swarm.key")
    settings = {"groups": "per_sender", "port": free_udp_port(), "interface": "127.0.0.1"}
    robot = registry.open_bus("udp", 1, dict(settings))
    try:
        cmd = Command(CommandOp.START, "r1", int((time.time() + 5) * 1e9), 10.0)
        broadcast([cmd], key=key, signer=LAB, backend="udp", settings=settings, repeat=1)
        got = robot.recv(timeout=5.0)
        assert got is not None, "an idle per-sender robot heard no command"
        heard = parse_command(got, key, LAB.public_key)
        assert (heard.run_id, heard.t_at_ns, heard.sender) == ("r1", cmd.t_at_ns, 0xFFFE)
    finally:
        robot.close()


def _idle_service(cfg, clock_state):  # type: ignore[no-untyped-def]
    """Robot 3's service on a virtual bus and a manual clock, its clock probe fixed."""
    clock = ManualClock(0.0, wall_start=WALL0)
    bus = registry.open_bus("virtual", 3, {"channel": uuid.uuid4().hex})
    body = open_body("sim", 3, cfg.body_options, clock=clock.monotonic)
    key = keys.load_key(cfg.key_path)
    svc = RobotService(cfg, clock=clock, bus=bus, body=body, key=key,
                       clock_probe=lambda: clock_state)  # fmt: skip
    return svc, clock, bus, key


def test_a_robot_that_heard_nothing_says_so(write_config, tmp_path: Path) -> None:
    cfg = config.load(write_config(lab_config(base_config(3))))
    svc, clock, bus, _key = _idle_service(cfg, ClockState(True, "test"))
    why = why_not({"service": svc.status()}, "r1", "started")
    assert "no command for run r1 heard" in why
    forger = CommandSender(bytes(32), 65534, LAB, wall_ns=lambda: int(clock.wall() * 1e9))
    svc.on_command(forger.frame(Command(CommandOp.START, "r1", int((WALL0 + 5) * 1e9))))
    why = why_not({"service": svc.status()}, "r1", "started")
    assert "1 with a wrong tag (another swarm key?)" in why
    bus.close()


# -- the clock in the journal -------------------------------------------------------------------


def test_an_unsynchronised_clock_and_stale_commands_are_said_once(
    write_config, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    cfg = config.load(write_config(lab_config(base_config(3))))
    svc, clock, bus, key = _idle_service(cfg, ClockState(False, "test probe"))
    caplog.set_level(logging.WARNING)
    good = CommandSender(key, 65534, LAB, wall_ns=lambda: int(clock.wall() * 1e9))
    svc.on_command(good.frame(Command(CommandOp.START, "r1", int((WALL0 + 5) * 1e9), 10.0)))
    unsync = [r for r in caplog.records if "NOT synchronised" in r.getMessage()]
    assert len(unsync) == 1 and "run r1" in unsync[0].getMessage()
    # a lab clock 30 s behind ours: 30 stale commands in 30 s, one line, with the offset
    behind = CommandSender(key, 65534, LAB, wall_ns=lambda: int((clock.wall() - 30.0) * 1e9))
    caplog.clear()
    for _ in range(30):
        svc.on_command(behind.frame(Command(CommandOp.STOP, "r1")))
        clock.advance(1.0)
    stale = [r for r in caplog.records if "stale" in r.getMessage()]
    assert len(stale) == 1, [r.getMessage() for r in stale]
    assert "issued 30.000 s old" in stale[0].getMessage()
    assert svc.commands.stats["stale"] == 30
    assert svc.status()["clock"]["stale_offset"] == pytest.approx(30.0, abs=1e-6)
    clock.advance(31.0)  # a minute after the first line: the next one, counting the rest
    svc.on_command(behind.frame(Command(CommandOp.STOP, "r1")))
    stale = [r for r in caplog.records if "stale" in r.getMessage()]
    assert len(stale) == 2 and "29 more like it" in stale[1].getMessage()
    bus.close()


# -- H_i of a robot with a gap -------------------------------------------------------------------


def test_the_H_i_of_a_robot_with_a_gap_is_over_the_time_it_ran() -> None:
    """A follower in phase with the leader for 10 s, then restarted (gone 20 s), then a
    quarter turn behind for 30 s: by the definition H_i = (1/T)∫cos(θ_i − θ_L)dt over the
    40 s it ran, H_i = (10·1 + 30·0)/40 = 0.25 (interpolating across the gap gave 20/60)."""
    dt, f = 0.1, 0.05
    tl = np.linspace(0.0, 60.0, 601)
    lead = RobotTrack(0, "leader", tl, 2 * math.pi * f * tl, header={"period": dt})
    t1, t2 = np.linspace(0.0, 10.0, 101), np.linspace(30.0, 60.0, 301)
    t = np.concatenate([t1, t2])
    heading = 2 * math.pi * f * t - np.where(t >= 30.0, math.pi / 2, 0.0)
    restarted = t == 30.0  # its log's second header is before the tick at 30 s
    follower = RobotTrack(1, "follower", t, heading, header={"period": dt}, restarted=restarted)
    assert gaps(follower) == [(10.0, 30.0)]
    run = RunData(tracks={0: lead, 1: follower}, leader_id=0, frequency=f, run_id="g")
    r = response(run, 0.0, 60.0)
    assert r.H_i[1] == pytest.approx(0.25, abs=1e-9)
    assert r.coverage[1] == pytest.approx(40.0 / 60.0, abs=1e-9)


# -- real robots: the journal, and runs kept apart ---------------------------------------------


def _udp_configs(tmp_path: Path, robots: int) -> tuple[dict[int, Path], bytes, dict]:
    """make_configs' files, on a port and group of this test's own (another test may use
    the defaults at the same time); the key beside them."""
    out = tmp_path / "configs"
    pub = tmp_path / "lab.pub"
    pub.write_text(LAB.public_text + "\n")
    paths = make_configs(out, "--robots", str(robots), "--lab-key", str(pub))
    port, group = free_udp_port(), f"239.{os.getpid() % 200 + 20}.{uuid.uuid4().int % 250}.0"
    for p in paths.values():
        data = yaml.safe_load(p.read_text())
        assert data["comms"]["settings"]["groups"] == "per_sender"
        data["comms"]["settings"].update(port=port, group=group)
        data["log"] = {"dir": f"../logs-{data['robot']['id']}"}
        p.write_text(yaml.safe_dump(data))
    key = keys.generate_key(out / "swarm.key")
    settings = yaml.safe_load(paths[0].read_text())["comms"]["settings"]
    return paths, key, settings


@pytest.mark.slow
def test_serve_journals_ready_run_started_and_run_ended(tmp_path: Path) -> None:
    paths, key, settings = _udp_configs(tmp_path, 3)
    logs, err = tmp_path / "logs-0", tmp_path / "serve-0.log"
    proc = serve([sys.executable, "-m", "marabunta"], paths[0], logs, err)
    try:
        wait(lambda: state(logs) == "idle", what="robot 0 idle")
        t_at = time.time() + 1.5
        broadcast([Command(CommandOp.START, "j1", int(t_at * 1e9), 1.0)], key=key,
                  signer=LAB, backend="udp", settings=settings)  # fmt: skip
        wait(lambda: (logs / "j1" / "robot-0.manifest.json").exists(), what="run j1 ended")
    finally:
        stop_all({0: proc})
    text = err.read_text()
    n = len(ticks(logs / "j1" / "robot-0.jsonl"))
    assert re.search(r"robot 0: ready \(udp bus, sim body\), waiting for a start command", text)
    assert f"robot 0: run j1 started: origin T={t_at:.3f}" in text, text
    assert f"robot 0: run j1 ended: {n} ticks, duration reached" in text, text


@pytest.mark.slow
def test_robots_of_another_run_are_never_neighbours(tmp_path: Path) -> None:
    """Robot 2 runs r2 while its ring neighbours 3 and 4 run r3 (per-sender groups, so robot
    3 receives robot 2's frames): robot 3's neighbour in r3 is 4 alone; 2's frames are
    counted (tag) and dropped."""
    paths, key, settings = _udp_configs(tmp_path, 5)
    ids = (2, 3, 4)
    logs = {i: tmp_path / f"logs-{i}" for i in ids}
    exe = [sys.executable, "-m", "marabunta"]
    procs = {i: serve(exe, paths[i], logs[i], tmp_path / f"serve-{i}.log") for i in ids}
    try:
        for i in ids:
            wait(lambda i=i: state(logs[i]) == "idle", what=f"robot {i} idle")
        t_at = time.time() + 1.5
        cmds = [Command(CommandOp.START, "r2", int(t_at * 1e9), 4.0, target=2)]
        cmds += [Command(CommandOp.START, "r3", int(t_at * 1e9), 4.0, target=i) for i in (3, 4)]
        broadcast(cmds, key=key, signer=LAB, backend="udp", settings=settings)
        for i, run in ((2, "r2"), (3, "r3"), (4, "r3")):
            wait(lambda i=i, run=run: (logs[i] / run / f"robot-{i}.manifest.json").exists(),
                 what=f"robot {i} ending {run}")  # fmt: skip
    finally:
        stop_all(procs)
    recs = list(read_records(logs[3] / "r3" / "robot-3.jsonl"))
    heard = {r["from"] for r in recs if r["type"] in ("rx", "rxs")}
    joined = {r["robot"] for r in recs if r.get("event") == "neighbour_joined"}
    assert heard == {4} and joined == {4}, (heard, joined)
    footer = recs[-1]
    assert footer["type"] == "footer" and footer["decoder"]["tag"] >= 20  # robot 2's, 10 Hz
    assert recs[0]["frame_key"] == "run"
    used = {i for r in recs if r["type"] == "tick" for i in r["nbrs"]}
    assert used == {4}  # the consensus used robot 4 alone: 2 was never a neighbour
    r2 = list(read_records(logs[2] / "r2" / "robot-2.jsonl"))
    assert not {r["from"] for r in r2 if r["type"] in ("rx", "rxs")}


# -- the README's robot recipe, make_configs output unmodified, over real sshd -----------------


def stage(root: Path, rid: int, cfg: Path, key: Path) -> None:
    """A robot's file system as the installer leaves it: the config and the key in
    /etc/marabunta, the venv (this test's) at /opt/marabunta/venv, the unit's logs folder."""
    etc = root / "etc/marabunta"
    etc.mkdir(parents=True)
    shutil.copy(cfg, etc / f"{rid}.yaml")
    shutil.copy(key, etc / "swarm.key")
    (etc / "swarm.key").chmod(0o600)
    (root / "opt/marabunta").mkdir(parents=True)
    (root / "opt/marabunta/venv").symlink_to(Path(sys.prefix))
    (root / f"var/log/marabunta/{rid}").mkdir(parents=True)


def _reference_H(folder: Path, rid: int, lead: Path, t0: float, t1: float) -> float:
    """H_i of robot ``rid`` by a second method: each incarnation (split at its log's
    headers, not by the time between ticks) integrated apart, over [t0, t1]."""
    pieces: list[list[tuple[float, float]]] = []
    for r in read_records(folder / f"robot-{rid}.jsonl"):
        if r["type"] == "header":
            pieces.append([])
        elif r["type"] == "tick" and t0 <= r["t_wall"] <= t1:
            pieces[-1].append((r["t_wall"], r["heading"]))
    lt = [(r["t_wall"], r["heading"]) for r in read_records(lead) if r["type"] == "tick"]
    lt_t = np.array([a for a, _ in lt])
    lt_h = np.unwrap(np.array([b for _, b in lt]))
    num = den = 0.0
    for piece in pieces:
        if len(piece) < 2:
            continue
        t = np.array([a for a, _ in piece])
        c = np.cos(np.array([b for _, b in piece]) - np.interp(t, lt_t, lt_h))
        num += float(np.sum((c[1:] + c[:-1]) / 2 * np.diff(t)))
        den += float(t[-1] - t[0])
    return num / den


@pytest.mark.slow
@pytest.mark.skipif(os.geteuid() != 0, reason="needs root: sshd")
def test_the_robot_recipe_with_make_configs_output_unmodified(
    tmp_path: Path, lab, stage_root
) -> None:
    ids = [0, 1, 2]
    labkey.generate_lab_key(tmp_path / "lab.key")  # marabunta keygen --lab lab.key
    paths = make_configs(
        tmp_path / "configs", "--robots", "3", "--lab-key", str(tmp_path / "lab.pub")
    )
    key = tmp_path / "configs" / "swarm.key"
    keys.generate_key(key)
    settings = yaml.safe_load(paths[0].read_text())["comms"]["settings"]
    assert settings["groups"] == "per_sender"  # what make_configs writes, used as written
    served = serve_fleet(tmp_path, lab, stage_root, paths, key, settings)
    inv, logs, procs, errs = served.inv, served.logs, served.procs, served.errs
    try:
        # -- start, stop, collect ------------------------------------------------------------
        proc = fleet("start", "--inventory", str(inv), "--run", "rec1", "--in", "2")
        assert proc.returncode == 0, proc.stdout + proc.stderr
        assert "3/3 robots ok" in proc.stdout, proc.stdout
        for rid in ids:
            wait(lambda r=rid: len(ticks(logs[r] / "rec1" / f"robot-{r}.jsonl")) >= 40,
                 what=f"robot {rid} ticking")  # fmt: skip
        proc = fleet("stop", "--inventory", str(inv), "--run", "rec1")
        assert proc.returncode == 0 and "3/3 robots ok" in proc.stdout, proc.stdout + proc.stderr
        for rid in ids:
            wait(lambda r=rid: (logs[r] / "rec1" / f"robot-{r}.manifest.json").exists(),
                 what=f"robot {rid} ending rec1")  # fmt: skip
        out = tmp_path / "collected"
        proc = fleet("collect", "--inventory", str(inv), "--run", "rec1", "--out", str(out))
        assert proc.returncode == 0, proc.stdout + proc.stderr
        assert "3/3 robots ok" in proc.stdout and "problem:" not in proc.stdout, proc.stdout
        assert re.search(r"H2 = \d\.\d{4}, H2/N = \d\.\d{4}", proc.stdout), proc.stdout
        h_i = json.loads((out / "rec1" / "response.json").read_text())["H_i"]
        assert set(h_i) == {"1", "2"} and all(-1 <= v <= 1 for v in h_i.values())
        for rid in (1, 2):
            assert row(proc.stdout, rid).split()[2] == "ok"
        # -- a robot that cannot start says why ------------------------------------------------
        proc = fleet("start", "--inventory", str(inv), "--run", "rec1", "--in", "2",
                     "--robots", "1")  # fmt: skip
        assert proc.returncode == 1
        assert "refused (ended): it was stopped here" in row(proc.stdout, 1), proc.stdout

        # -- kill -9 mid-run: the robot comes back, rejoins, collect reports its gap ----------
        # 30 s: `fleet start` returns once ssh confirms every robot, which beside two CPU
        # hogs took 12 s of the run; the kill must leave the rejoined robot time to tick
        duration = 30.0
        proc = fleet("start", "--inventory", str(inv), "--run", "rec2", "--in", "2",
                     "--duration", f"{duration:g}")  # fmt: skip
        assert proc.returncode == 0 and "3/3 robots ok" in proc.stdout, proc.stdout + proc.stderr
        victim = logs[2] / "rec2" / "robot-2.jsonl"
        wait(lambda: len(ticks(victim)) >= 30, what="robot 2 ticking")
        t_at = next(iter(read_records(victim)))["command"]["t_at"]
        procs[2].send_signal(signal.SIGKILL)
        procs[2].wait(10)
        t_kill = time.time()
        assert t_kill < t_at + duration - 10, "the kill came too late in rec2 to see a rejoin"
        served.serve(2)  # as Restart=on-failure would
        for rid in ids:
            wait(lambda r=rid: (logs[r] / "rec2" / f"robot-{r}.manifest.json").exists(),
                 timeout=60, what=f"robot {rid} ending rec2")  # fmt: skip
        recs = list(read_records(victim))
        headers = [r for r in recs if r["type"] == "header"]
        assert len(headers) == 2 and headers[1]["rejoin"]["incarnation"] == 1
        after = [r for r in recs if r["type"] == "tick" and r["t_wall"] > t_kill]
        assert len(after) >= 20, "robot 2 did not rejoin rec2"
        for r in after:  # the run's origin T: the same tick grid as before the restart
            assert r["t_wall"] - r["t"] == pytest.approx(t_at, abs=0.05)
        assert recs[-1]["type"] == "footer" and recs[-1]["stop_reason"] == "duration reached"
        assert "run rec2 rejoined after a restart" in errs[2].read_text()
        proc = fleet("collect", "--inventory", str(inv), "--run", "rec2", "--out", str(out))
        assert proc.returncode == 1, proc.stdout + proc.stderr  # a gap: H_i covers less
        assert "3/3 robots ok" in proc.stdout, proc.stdout
        m = re.search(r"problem: robot 2: gap from T\+([\d.]+) s to T\+([\d.]+) s \(([\d.]+) s",
                      proc.stdout)  # fmt: skip
        assert m, proc.stdout
        inc1 = [r["t_wall"] for r in recs if r["type"] == "tick" and r["t_wall"] < t_kill]
        gap_from, gap_to = inc1[-1] - t_at, after[0]["t_wall"] - t_at
        assert float(m.group(1)) == pytest.approx(gap_from, abs=0.06)
        assert float(m.group(2)) == pytest.approx(gap_to, abs=0.06)
        assert float(m.group(3)) == pytest.approx(gap_to - gap_from, abs=0.06)
        assert not re.search(r"problem: robot [01]: gap", proc.stdout)
        report = (out / "rec2" / "report.md").read_text()
        assert "## Gaps" in report and re.search(r"\| 2 \| [\d.]+ \| [\d.]+ \| [\d.]+ \|", report)
        got = json.loads((out / "rec2" / "response.json").read_text())["H_i"]["2"]
        ref = _reference_H(out / "rec2" / "robot-2", 2, out / "rec2" / "robot-0" / "robot-0.jsonl",
                           t_at, t_at + duration)  # fmt: skip
        assert got == pytest.approx(ref, abs=0.01)
    except AssertionError as err:  # what the robots said, for the one reading the failure
        tails = "".join(f"\n--- robot {r}:\n" + errs[r].read_text()[-3000:] for r in ids)
        raise AssertionError(f"{err}{tails}") from err
    finally:
        stop_all(procs)


def test_a_restart_is_a_gap_however_short(tmp_path: Path) -> None:
    """A rejoined robot's log: ticks every 0.1 s, a second header, ticks again 0.2 s later
    (a restart faster than any stall threshold): the gap is where the header is."""
    lines = [{"type": "header", "robot_id": 1, "role": "follower", "period": 0.1}]
    lines += [{"type": "tick", "t_wall": 100 + i / 10, "heading": 0.0} for i in range(20)]
    lines += [{"type": "header", "robot_id": 1, "role": "follower", "period": 0.1,
               "rejoin": {"last_tick": 101.9, "incarnation": 1}}]  # fmt: skip
    lines += [{"type": "tick", "t_wall": 102.1 + i / 10, "heading": 0.0} for i in range(20)]
    path = tmp_path / "robot-1.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in lines))
    tr = load_track(path)
    assert gaps(tr) == [(pytest.approx(101.9), pytest.approx(102.1))]


@pytest.mark.parametrize(
    ("duration", "t_at", "manifest", "rejoined", "said"),
    [
        (60.0, WALL0 - 10, False, True, ""),  # killed 10 s into a 60 s run: rejoined
        (60.0, WALL0 - 10, True, False, ""),  # the run ended cleanly (manifest): not again
        (5.0, WALL0 - 10, False, False, "ended 5.0 s ago"),  # the run is over by now
        (0.0, WALL0 - 10, False, False, "it has no duration"),  # a STOP meanwhile was missed
    ],
)
def test_which_runs_a_restarted_robot_rejoins(
    write_config, tmp_path: Path, caplog, duration, t_at, manifest, rejoined, said
) -> None:
    from marabunta.runtime.rejoin import find_rejoin
    from marabunta.runtime.service import run_config

    cfg = config.load(write_config(base_config(3)))
    cmd = Command(CommandOp.START, "r9", int(t_at * 1e9), duration, sender=65534)
    folder = cfg.log_dir / "r9"
    folder.mkdir(parents=True)
    head = {"type": "header", "robot_id": 3, "role": "follower", "service": True,
            "command": cmd.to_json(), "t_at_ns": cmd.t_at_ns}  # fmt: skip
    tick = {"type": "tick", "t_wall": t_at + 9.5, "heading": 0.0}
    (folder / "robot-3.jsonl").write_text(json.dumps(head) + "\n" + json.dumps(tick) + "\n")
    if manifest:
        (folder / "robot-3.manifest.json").write_text("{}")
    with caplog.at_level(logging.WARNING):
        found = find_rejoin(cfg, WALL0, run_config)
    assert (found is not None) == rejoined
    assert said in caplog.text
    if found is not None:
        assert found.command.identity == cmd.identity and found.last_tick == t_at + 9.5
