"""``marabunta serve``: robots wait for an authenticated START, start together at T, stop on STOP,
and ignore unauthenticated, stale, replayed and conflicting commands."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest
import yaml
from conftest import base_config

from marabunta import config
from marabunta.body import open_body
from marabunta.comms import keys, registry
from marabunta.comms.codec import Command, CommandOp, CommandSender
from marabunta.lab.fleet.command import broadcast
from marabunta.logs.jsonl import read_records
from marabunta.logs.manifest import verify
from marabunta.runtime.clock import ManualClock
from marabunta.runtime.service import RobotService

WALL0 = 1.8e9


def make_service(write_config, tmp_path: Path) -> tuple[RobotService, bytes, ManualClock]:
    cfg = config.load(write_config(base_config(3)))
    clock = ManualClock(0.0, wall_start=WALL0)
    bus = registry.open_bus("virtual", 3, {"channel": uuid.uuid4().hex})
    body = open_body("sim", 3, cfg.body_options, clock=clock.monotonic)
    key = keys.load_key(cfg.key_path)
    return RobotService(cfg, clock=clock, bus=bus, body=body, key=key), key, clock


def start(run_id: str = "r1", t_at: float = WALL0 + 5, **kw) -> Command:
    return Command(CommandOp.START, run_id, int(t_at * 1e9), **kw)


def test_start_schedules_and_repeats_are_one_command(write_config, tmp_path: Path) -> None:
    svc, key, clock = make_service(write_config, tmp_path)
    sender = CommandSender(key, 65534, wall_ns=lambda: int(clock.wall() * 1e9))
    for _ in range(3):
        svc.on_command(sender.frame(start(duration=10.0)))
    assert svc.state == "scheduled" and svc.pending is not None
    assert svc.stats["scheduled"] == 1 and svc.stats["duplicate"] == 2
    status = json.loads(svc.status_path.read_text())
    assert status["state"] == "scheduled" and status["run_id"] == "r1"
    # a different run while r1 is pending is refused, not queued
    svc.on_command(sender.frame(start("r2", duration=10.0)))
    assert svc.stats["busy"] == 1 and svc.pending.run_id == "r1"
    # STOP of another run does nothing, STOP of r1 (or of any run) cancels it
    svc.on_command(sender.frame(Command(CommandOp.STOP, "other")))
    assert svc.pending is not None and svc.stats["no_run"] == 1
    svc.on_command(sender.frame(Command(CommandOp.STOP)))
    assert svc.pending is None and svc.state == "idle" and svc.stats["stopped"] == 1


def test_unauthenticated_stale_and_replayed_commands_are_ignored(
    write_config, tmp_path: Path
) -> None:
    svc, key, clock = make_service(write_config, tmp_path)
    forger = CommandSender(bytes(32), 65534, wall_ns=lambda: int(clock.wall() * 1e9))
    svc.on_command(forger.frame(start()))
    stale = CommandSender(key, 65534, wall_ns=lambda: int((clock.wall() - 30) * 1e9))
    svc.on_command(stale.frame(start()))
    assert svc.pending is None
    assert svc.commands.stats["tag"] == 1 and svc.commands.stats["stale"] == 1
    good = CommandSender(key, 65534, wall_ns=lambda: int(clock.wall() * 1e9)).frame(start())
    svc.on_command(good)
    svc.on_command(good)  # the very same frame, replayed
    assert svc.commands.stats["replay"] == 1 and svc.stats["scheduled"] == 1


@pytest.mark.parametrize(
    ("kw", "reason"),
    [
        ({"t_at": WALL0 - 20, "duration": 10.0}, "late"),  # the run is already over
        ({"k": 3}, "invalid"),  # the config rejects k=3 (odd)
        ({"t_at": WALL0 + 2 * 86400}, "invalid"),  # two days ahead
        ({"target": 4}, "other_robot"),
    ],
)
def test_commands_the_robot_cannot_honour(write_config, tmp_path, kw, reason) -> None:
    svc, key, clock = make_service(write_config, tmp_path)
    sender = CommandSender(key, 65534, wall_ns=lambda: int(clock.wall() * 1e9))
    svc.on_command(sender.frame(start(**kw)))
    assert svc.pending is None and svc.stats[reason] == 1


def test_a_run_that_already_has_a_log_here_is_not_started_again(write_config, tmp_path) -> None:
    svc, key, clock = make_service(write_config, tmp_path)
    (svc.cfg.log_dir / "r1").mkdir(parents=True)
    (svc.cfg.log_dir / "r1" / "robot-3.jsonl").write_text("")
    sender = CommandSender(key, 65534, wall_ns=lambda: int(clock.wall() * 1e9))
    svc.on_command(sender.frame(start()))
    assert svc.pending is None and svc.stats["exists"] == 1


def test_parameters_of_the_command_reach_the_run(write_config, tmp_path: Path) -> None:
    svc, key, clock = make_service(write_config, tmp_path)
    sender = CommandSender(key, 65534, wall_ns=lambda: int(clock.wall() * 1e9))
    svc.on_command(sender.frame(start(k=4, frequency=0.02, duration=1.0)))
    assert svc.pending_cfg is not None
    assert svc.pending_cfg.k_resolved == 4 and svc.pending_cfg.leader.frequency == 0.02
    assert svc.pending_cfg.neighbours == frozenset({1, 2, 4, 5})  # ring k=4 around robot 3


def test_our_own_frames_after_a_run_are_not_a_duplicate_id(write_config, tmp_path) -> None:
    svc, key, clock = make_service(write_config, tmp_path)
    listener = registry.open_bus("virtual", 9, {"channel": svc.bus.options.channel})
    sender = CommandSender(key, 65534, wall_ns=lambda: int(clock.wall() * 1e9))
    svc.on_command(sender.frame(start(t_at=WALL0 + 0.5, duration=1.0)))
    svc._run(svc.pending)
    frames = []
    while (got := listener.recv(0.0)) is not None:
        frames.append(got)
    ours = [f for f in frames if f[2:4] == (3).to_bytes(2, "little")]  # sender id: bytes 2-3
    assert len(ours) >= 5, len(frames)
    for f in ours[-3:]:  # what was still queued on the service's bus when the run ended
        svc._on_frame(f)
    assert svc.decoder.stats["own"] == 3
    assert svc.decoder.stats["duplicate_id"] == 0
    listener.close()


def _serve(cfg: Path) -> subprocess.Popen:
    env = dict(os.environ)
    env.pop("NOTIFY_SOCKET", None)
    return subprocess.Popen(
        [sys.executable, "-m", "marabunta", "serve", "--config", str(cfg)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )


def _wait(pred, timeout: float = 60.0, what: str = "condition") -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def _state(log_dir: Path) -> str | None:
    try:
        return json.loads((log_dir / "status.json").read_text())["state"]
    except (OSError, ValueError):
        return None


@pytest.mark.slow
def test_swarm_starts_together_at_T_and_stops_on_command(tmp_path: Path) -> None:
    """Three robot processes over loopback UDP: one START, every robot's run origin is T."""
    key_path = tmp_path / "swarm.key"
    key = keys.generate_key(key_path)
    port = 20000 + (os.getpid() * 13) % 30000
    comms = {"backend": "udp", "settings": {"port": port, "group": "239.255.91.17"}}
    procs, dirs = {}, {}
    for rid in range(3):
        data = base_config(rid, comms=comms)
        data["swarm"]["size"] = 3
        data["robot"]["role"] = "leader" if rid == 0 else "follower"
        data["log"] = {"dir": f"logs-{rid}"}
        cfg = tmp_path / f"robot-{rid}.yaml"
        cfg.write_text(yaml.safe_dump(data))
        dirs[rid] = tmp_path / f"logs-{rid}"
        procs[rid] = _serve(cfg)
    try:
        for rid in procs:
            _wait(lambda r=rid: _state(dirs[r]) == "idle", what=f"robot {rid} idle")
        t_at = time.time() + 2.0
        cmd = Command(CommandOp.START, "sync1", int(t_at * 1e9), duration=0.0)
        # a forged START first, with another key: every robot must ignore it
        broadcast([Command(CommandOp.START, "forged", int(t_at * 1e9))], key=bytes(32),
                  backend="udp", settings=comms["settings"], repeat=2)  # fmt: skip
        broadcast([cmd], key=key, backend="udp", settings=comms["settings"])
        for rid in procs:
            _wait(lambda r=rid: _state(dirs[r]) == "running", what=f"robot {rid} running")
        time.sleep(1.5)
        broadcast([Command(CommandOp.STOP, "sync1")], key=key, backend="udp",
                  settings=comms["settings"])  # fmt: skip
        for rid in procs:
            _wait(lambda r=rid: _state(dirs[r]) == "idle", what=f"robot {rid} idle again")
        for rid, d in dirs.items():
            assert not (d / "forged").exists()
            log = d / "sync1" / f"robot-{rid}.jsonl"
            recs = list(read_records(log))
            ticks = [r for r in recs if r["type"] == "tick"]
            assert len(ticks) >= 5
            # each tick's t counts from the run's origin: wall time minus t is T, to within the
            # monotonic/wall conversion, whenever the robot happened to wake
            for r in ticks:
                assert r["t_wall"] - r["t"] == pytest.approx(t_at, abs=0.02)
            assert min(r["t_wall"] for r in ticks) >= t_at
            assert recs[-1]["type"] == "footer" and recs[-1]["stop_reason"] == "stop command"
            assert recs[0]["command"]["run_id"] == "sync1"
            assert verify(d / "sync1", rid).status == "ok"
        # back to idle, the same robots take a second run
        t2 = time.time() + 1.0
        broadcast([Command(CommandOp.START, "sync2", int(t2 * 1e9), duration=1.0)], key=key,
                  backend="udp", settings=comms["settings"])  # fmt: skip
        for rid in procs:
            _wait(lambda r=rid: (dirs[r] / "sync2" / f"robot-{r}.manifest.json").exists(),
                  what=f"robot {rid} second run")  # fmt: skip
    finally:
        for p in procs.values():
            p.send_signal(signal.SIGTERM)
        for p in procs.values():
            try:
                _out, err = p.communicate(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                _out, err = p.communicate()
            assert p.returncode == 0, err
    for rid, d in dirs.items():
        assert _state(d) == "stopped"
        ticks = [r for r in read_records(d / "sync2" / f"robot-{rid}.jsonl") if r["type"] == "tick"]
        # the command's duration (1 s) ends the run: the last deadline (t - lateness) is within it
        assert 1.0 - 0.2 <= ticks[-1]["t"] - ticks[-1]["late"] <= 1.0 + 1e-6
