"""``marabunta serve``: robots wait for a START signed by the lab, start together at T, stop on
STOP, and ignore unsigned, stale, replayed and conflicting commands, also across a restart."""

from __future__ import annotations

import json
import logging
import os
import signal
import struct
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
from marabunta.comms.labkey import LabSigner
from marabunta.lab.fleet.command import broadcast
from marabunta.logs.jsonl import read_records
from marabunta.logs.manifest import verify
from marabunta.runtime.clock import ManualClock
from marabunta.runtime.service import RobotService
from marabunta.runtime.timesync import ClockState

WALL0 = 1.8e9
LAB = LabSigner.generate()  # the lab's command key; the robots' configs name its public half


def lab_config(data: dict) -> dict:
    """``data`` with the lab's public key, as tools/make_configs.py writes it."""
    data["swarm"]["lab_public_key"] = LAB.public_text
    return data


def make_service(
    write_config, tmp_path: Path, clock: ManualClock | None = None
) -> tuple[RobotService, bytes, ManualClock]:
    cfg = config.load(write_config(lab_config(base_config(3))))
    clock = clock or ManualClock(0.0, wall_start=WALL0)
    bus = registry.open_bus("virtual", 3, {"channel": uuid.uuid4().hex})
    body = open_body("sim", 3, cfg.body_options, clock=clock.monotonic)
    key = keys.load_key(cfg.key_path)
    # a clock the probe calls synchronised: the machine's own may not be (a warning per START)
    svc = RobotService(cfg, clock=clock, bus=bus, body=body, key=key,
                       clock_probe=lambda: ClockState(True, "test"))  # fmt: skip
    return svc, key, clock


def start(run_id: str = "r1", t_at: float = WALL0 + 5, **kw) -> Command:
    return Command(CommandOp.START, run_id, int(t_at * 1e9), **kw)


def test_start_schedules_and_repeats_are_one_command(write_config, tmp_path: Path) -> None:
    svc, key, clock = make_service(write_config, tmp_path)
    sender = CommandSender(key, 65534, LAB, wall_ns=lambda: int(clock.wall() * 1e9))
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
    forger = CommandSender(bytes(32), 65534, LAB, wall_ns=lambda: int(clock.wall() * 1e9))
    svc.on_command(forger.frame(start()))
    stale = CommandSender(key, 65534, LAB, wall_ns=lambda: int((clock.wall() - 30) * 1e9))
    svc.on_command(stale.frame(start()))
    assert svc.pending is None
    assert svc.commands.stats["tag"] == 1 and svc.commands.stats["stale"] == 1
    good = CommandSender(key, 65534, LAB, wall_ns=lambda: int(clock.wall() * 1e9)).frame(start())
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
    sender = CommandSender(key, 65534, LAB, wall_ns=lambda: int(clock.wall() * 1e9))
    svc.on_command(sender.frame(start(**kw)))
    assert svc.pending is None and svc.stats[reason] == 1


def test_a_run_that_already_has_a_log_here_is_not_started_again(write_config, tmp_path) -> None:
    svc, key, clock = make_service(write_config, tmp_path)
    (svc.cfg.log_dir / "r1").mkdir(parents=True)
    (svc.cfg.log_dir / "r1" / "robot-3.jsonl").write_text("")
    sender = CommandSender(key, 65534, LAB, wall_ns=lambda: int(clock.wall() * 1e9))
    svc.on_command(sender.frame(start()))
    assert svc.pending is None and svc.stats["exists"] == 1


def test_parameters_of_the_command_reach_the_run(write_config, tmp_path: Path) -> None:
    svc, key, clock = make_service(write_config, tmp_path)
    sender = CommandSender(key, 65534, LAB, wall_ns=lambda: int(clock.wall() * 1e9))
    svc.on_command(sender.frame(start(k=4, frequency=0.02, duration=1.0)))
    assert svc.pending_cfg is not None
    assert svc.pending_cfg.k_resolved == 4 and svc.pending_cfg.leader.frequency == 0.02
    assert svc.pending_cfg.neighbours == frozenset({1, 2, 4, 5})  # ring k=4 around robot 3


def test_our_own_frames_after_a_run_are_not_a_duplicate_id(write_config, tmp_path) -> None:
    svc, key, clock = make_service(write_config, tmp_path)
    listener = registry.open_bus("virtual", 9, {"channel": svc.bus.options.channel})
    sender = CommandSender(key, 65534, LAB, wall_ns=lambda: int(clock.wall() * 1e9))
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


def test_a_start_signed_by_another_lab_key_is_dropped_and_status_says_so(
    write_config, tmp_path: Path
) -> None:
    """What `fleet start` reads when nothing started: the drop, in status.json at once."""
    svc, key, clock = make_service(write_config, tmp_path)
    other = CommandSender(key, 65534, LabSigner.generate(), wall_ns=lambda: int(clock.wall() * 1e9))
    svc.on_command(other.frame(start()))
    assert svc.pending is None and svc.commands.stats["signature"] == 1
    assert json.loads(svc.status_path.read_text())["commands"]["signature"] == 1
    before = svc.status_path.stat().st_mtime_ns
    for _ in range(50):  # a flood within 0.15 s: counted, status not rewritten
        svc.on_command(other.frame(start()))
    assert svc.commands.stats["signature"] == 51
    assert svc.status_path.stat().st_mtime_ns == before
    for n in range(4):  # the lab's other repeats, 0.2 s apart: each one shows
        clock.advance(0.2)
        svc.on_command(other.frame(start()))
        assert json.loads(svc.status_path.read_text())["commands"]["signature"] == 52 + n
    _close(svc)


def _close(svc: RobotService) -> None:
    svc.body.close()
    svc.bus.close()


def test_a_cancelled_run_stays_cancelled_across_a_restart_whatever_the_clock_says(
    write_config, tmp_path: Path
) -> None:
    """The record in the log folder, not the clock, refuses a replayed START of a cancelled
    run: here the restarted robot's wall clock is 5 s behind, so the recording looks as if it
    were issued after the restart (issue 21, item 9)."""
    svc, key, clock = make_service(write_config, tmp_path)
    sender = CommandSender(key, 65534, LAB, wall_ns=lambda: int(clock.wall() * 1e9))
    recorded = sender.frame(start("r9", t_at=WALL0 + 8, duration=5.0))
    missed = sender.frame(start("r9", t_at=WALL0 + 8, duration=5.0))  # a repeat not heard
    svc.on_command(recorded)
    assert svc.state == "scheduled"
    clock.advance(1.0)
    svc.on_command(sender.frame(Command(CommandOp.STOP, "r9")))
    assert svc.state == "idle" and svc.stats["stopped"] == 1
    _close(svc)
    state = json.loads((svc.cfg.log_dir / "commands.json").read_text())
    assert state["ended"] == {"r9": "stopped"}
    # restart 1 s later, on a clock set 5 s back: the floor of "issued before my start" alone
    # would let both frames through
    behind = ManualClock(0.0, wall_start=clock.wall() + 1.0 - 5.0)
    svc2, _key, _clock = make_service(write_config, tmp_path, clock=behind)
    svc2.on_command(recorded)
    assert svc2.commands.stats["replay"] == 1  # this very frame was accepted before
    svc2.on_command(missed)
    assert svc2.commands.stats["accepted"] == 1 and svc2.stats["ended"] == 1
    assert svc2.pending is None and svc2.state != "scheduled"
    # the lab's next run, signed now, is taken
    lab = CommandSender(key, 65534, LAB, wall_ns=lambda: int(behind.wall() * 1e9))
    svc2.on_command(lab.frame(start("r10", t_at=behind.wall() + 3)))
    assert svc2.pending is not None and svc2.pending.run_id == "r10"
    _close(svc2)


@pytest.mark.parametrize(
    "damage",
    [
        b"\x00\xff garbage \x89PNG",
        b'{"version": 1, "issuers": {"65534": {"seen": [1800000000',  # truncated
        b'{"version": 1, "issuers": {"65534": {"seen": "x", "forgotten": 0}}, "ended": {}}',
        b"[" * 100_000 + b"]" * 100_000,  # deep nesting
        b"",
    ],
    ids=["garbage", "truncated", "wrong-type", "nested", "empty"],
)
def test_a_damaged_command_record_is_counted_and_refuses_every_older_command(
    write_config, tmp_path: Path, caplog, damage: bytes
) -> None:
    """A record that cannot be read: one warning naming the file, counted in the status, and
    the safe side: no command issued before this start is obeyed; the lab's next one is."""
    svc, key, clock = make_service(write_config, tmp_path)
    sender = CommandSender(key, 65534, LAB, wall_ns=lambda: int(clock.wall() * 1e9))
    recorded = sender.frame(start("r1", t_at=WALL0 + 8, duration=5.0))
    unheard = sender.frame(start("r1", t_at=WALL0 + 8, duration=5.0))
    svc.on_command(recorded)
    svc.on_command(sender.frame(Command(CommandOp.STOP, "r1")))
    _close(svc)
    path = svc.cfg.log_dir / "commands.json"
    path.write_bytes(damage)
    clock.advance(2.0)
    with caplog.at_level(logging.WARNING, logger="marabunta.runtime.ledger"):
        svc2, _key, _clock = make_service(write_config, tmp_path, clock=clock)
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 1 and lines[0].startswith(f"{path}: command record unreadable"), lines
    assert svc2.ledger.stats["corrupt"] == 1 and svc2.status()["ledger"]["corrupt"] == 1
    for frame in (recorded, unheard):
        svc2.on_command(frame)
    assert svc2.commands.stats["replay"] == 2 and svc2.pending is None
    svc2.on_command(sender.frame(start("r2", t_at=clock.wall() + 3)))
    assert svc2.pending is not None and svc2.pending.run_id == "r2"
    assert json.loads(path.read_text())["version"] == 1  # rewritten whole
    _close(svc2)


def test_a_record_that_cannot_be_written_is_warned_once_and_the_robot_goes_on(
    write_config, tmp_path: Path, caplog
) -> None:
    svc, key, clock = make_service(write_config, tmp_path)
    (svc.cfg.log_dir / "commands.json").mkdir(parents=True)  # os.replace onto it fails
    sender = CommandSender(key, 65534, LAB, wall_ns=lambda: int(clock.wall() * 1e9))
    with caplog.at_level(logging.WARNING, logger="marabunta.runtime.ledger"):
        for _ in range(5):
            svc.on_command(sender.frame(start()))
    assert svc.ledger.stats["write_failed"] == 5 and svc.stats["scheduled"] == 1
    assert len([r for r in caplog.records if "cannot write" in r.getMessage()]) == 1
    _close(svc)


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
        data = lab_config(base_config(rid, comms=comms))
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
        # forged STARTs first, with another swarm key, and by a holder of the swarm key (a
        # robot) with a lab key of its own: every robot must ignore them
        broadcast([Command(CommandOp.START, "forged", int(t_at * 1e9))], key=bytes(32),
                  signer=LAB, backend="udp", settings=comms["settings"], repeat=2)  # fmt: skip
        broadcast([Command(CommandOp.START, "forged", int(t_at * 1e9))], key=key,
                  signer=LabSigner.generate(), backend="udp", settings=comms["settings"],
                  repeat=2)  # fmt: skip
        broadcast([cmd], key=key, signer=LAB, backend="udp", settings=comms["settings"])
        for rid in procs:
            _wait(lambda r=rid: _state(dirs[r]) == "running", what=f"robot {rid} running")
        time.sleep(1.5)
        broadcast([Command(CommandOp.STOP, "sync1")], key=key, signer=LAB, backend="udp",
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
                  signer=LAB, backend="udp", settings=comms["settings"])  # fmt: skip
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


def _udp_robot(tmp_path: Path, rid: int, comms: dict, size: int = 3) -> tuple[Path, Path]:
    """Robot ``rid``'s config (as make_configs writes it: the lab's public key in it)."""
    data = lab_config(base_config(rid, comms=comms))
    data["swarm"]["size"] = size
    data["robot"]["role"] = "leader" if rid == 0 else "follower"
    data["log"] = {"dir": f"logs-{rid}"}
    cfg = tmp_path / f"robot-{rid}.yaml"
    cfg.write_text(yaml.safe_dump(data))
    return cfg, tmp_path / f"logs-{rid}"


def _stop_all(procs) -> list[str]:
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    errs = []
    for p in procs:
        try:
            _out, err = p.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            p.kill()
            _out, err = p.communicate()
        errs.append(err)
    return errs


def _status(log_dir: Path) -> dict:
    return json.loads((log_dir / "status.json").read_text())


@pytest.mark.offclock
def test_serve_without_a_lab_key_is_one_line_and_exit_2(write_config) -> None:
    cfg = write_config(base_config(3))  # no swarm.lab_public_key
    proc = _serve(cfg)
    _out, err = proc.communicate(timeout=60)
    assert proc.returncode == 2 and "Traceback" not in err
    assert err.strip().count("\n") == 0, err
    assert f"{cfg}: swarm.lab_public_key: is required to serve" in err
    bad = write_config({**base_config(3), "swarm": {"size": 11, "lab_public_key": "c2hvcnQ="}})
    proc = _serve(bad)
    _out, err = proc.communicate(timeout=60)
    assert proc.returncode == 2 and "Traceback" not in err
    assert f"{bad}: swarm.lab_public_key: must be 32 bytes of base64" in err


@pytest.mark.slow
def test_a_recorded_start_replayed_after_stop_and_kill_9_starts_nothing(tmp_path: Path) -> None:
    """Issue 21, item 9, as found: START, STOP, kill -9 and restart the robot within the
    command window, replay the recorded START over the air: the robot stays idle."""
    key = keys.generate_key(tmp_path / "swarm.key")
    port = 20000 + (os.getpid() * 19) % 30000
    comms = {"backend": "udp", "settings": {"port": port, "group": "239.255.91.23"}}
    cfg, logs = _udp_robot(tmp_path, 1, comms)
    lab = CommandSender(key, 65534, LAB)
    air = registry.open_bus("udp", 65534, comms["settings"])  # the lab's, and a recorder's
    procs = [_serve(cfg)]
    try:
        _wait(lambda: _state(logs) == "idle", what="robot idle")
        t_at = time.time() + 8.0
        recorded = lab.frame(Command(CommandOp.START, "ghost", int(t_at * 1e9), duration=2.0))
        air.send(recorded)
        _wait(lambda: _state(logs) == "scheduled", what="ghost scheduled")
        air.send(lab.frame(Command(CommandOp.STOP, "ghost")))
        _wait(lambda: _state(logs) == "idle", what="ghost cancelled")
        procs[0].kill()  # kill -9: no clean-up of any kind
        procs[0].wait(timeout=20)
        procs.append(_serve(cfg))
        _wait(lambda: _state(logs) == "idle" and _status(logs)["pid"] == procs[1].pid,
              what="robot idle again")  # fmt: skip
        assert time.time() < recorded_issue(recorded) + 10.0, "the restart took too long"
        for _ in range(3):
            air.send(recorded)  # the replay, within the 10 s window of the recording
        # a barrier: the lab's next command, sent after the replays on the same socket
        t_next = time.time() + 1.5
        air.send(lab.frame(Command(CommandOp.START, "next", int(t_next * 1e9), duration=0.5)))
        _wait(lambda: (logs / "next" / "robot-1.manifest.json").exists(), what="the next run")
        status = _status(logs)
        assert status["commands"]["replay"] == 3 and status["stats"]["busy"] == 0
        assert not (logs / "ghost").exists()
    finally:
        air.close()
        errs = _stop_all(procs)
    assert procs[1].returncode == 0, errs[1]
    assert "Traceback" not in errs[1]


def recorded_issue(frame: bytes) -> float:
    """The issue time (s) a command frame carries (bytes 8..15)."""
    return struct.unpack_from("<q", frame, 8)[0] * 1e-9


@pytest.mark.slow
def test_a_robot_cannot_block_the_labs_next_start_with_a_future_stamp(tmp_path: Path) -> None:
    """Issue 21, item 10, as found: a command frame stamped 9.5 s ahead, made with the swarm
    key that every robot holds (and a lab key of the robot's own), then the lab's real START:
    every robot runs it."""
    key = keys.generate_key(tmp_path / "swarm.key")
    port = 20000 + (os.getpid() * 23) % 30000
    comms = {"backend": "udp", "settings": {"port": port, "group": "239.255.91.29"}}
    robots = [_udp_robot(tmp_path, rid, comms) for rid in range(3)]
    procs = [_serve(cfg) for cfg, _logs in robots]
    try:
        for _cfg, logs in robots:
            _wait(lambda d=logs: _state(d) == "idle", what=f"{logs.name} idle")
        ahead = int((time.time() + 9.5) * 1e9)
        rogue = CommandSender(key, 65534, LabSigner.generate(), wall_ns=lambda: ahead)
        broadcast_frames(comms, [rogue.frame(Command(CommandOp.STOP))] * 1)
        t_at = time.time() + 1.5
        broadcast([Command(CommandOp.START, "real", int(t_at * 1e9), duration=0.5)], key=key,
                  signer=LAB, backend="udp", settings=comms["settings"])  # fmt: skip
        for rid, (_cfg, logs) in enumerate(robots):
            _wait(lambda d=logs, r=rid: (d / "real" / f"robot-{r}.manifest.json").exists(),
                  what=f"robot {rid} ran the lab's start")  # fmt: skip
            status = _status(logs)
            assert status["commands"]["signature"] == 1 and status["commands"]["replay"] == 0
    finally:
        errs = _stop_all(procs)
    assert all(p.returncode == 0 for p in procs), errs


def broadcast_frames(comms: dict, frames: list[bytes]) -> None:
    bus = registry.open_bus("udp", 65533, comms["settings"])
    try:
        for f in frames:
            bus.send(f)
    finally:
        bus.close()


@pytest.mark.slow
def test_serve_with_a_truncated_command_record_starts_and_obeys_the_lab(tmp_path: Path) -> None:
    key = keys.generate_key(tmp_path / "swarm.key")
    port = 20000 + (os.getpid() * 29) % 30000
    comms = {"backend": "udp", "settings": {"port": port, "group": "239.255.91.31"}}
    cfg, logs = _udp_robot(tmp_path, 2, comms)
    logs.mkdir()
    (logs / "commands.json").write_text('{"version": 1, "issuers": {"65534": {"seen": [17')
    procs = [_serve(cfg)]
    try:
        _wait(lambda: _state(logs) == "idle", what="robot idle")
        assert _status(logs)["ledger"]["corrupt"] == 1
        t_at = time.time() + 1.5
        broadcast([Command(CommandOp.START, "after", int(t_at * 1e9), duration=0.5)], key=key,
                  signer=LAB, backend="udp", settings=comms["settings"])  # fmt: skip
        _wait(lambda: (logs / "after" / "robot-2.manifest.json").exists(), what="the run")
    finally:
        errs = _stop_all(procs)
    assert procs[0].returncode == 0 and "Traceback" not in errs[0], errs[0]
    assert errs[0].count("command record unreadable") == 1
    assert json.loads((logs / "commands.json").read_text())["ended"] == {"after": "finished"}


@pytest.mark.slow
def test_a_start_signed_by_the_lab_over_xbee_starts_a_serve_robot_on_xbee(tmp_path: Path) -> None:
    """The paper's robots talk XBee: the lab's ``broadcast`` over its own (emulated) module
    reaches a ``marabunta serve`` robot on another, as two fragments per 128-byte command,
    and the robot runs from T and stops on the lab's STOP (digi-xbee on both sides)."""
    from xbee_support import Lab

    key = keys.generate_key(tmp_path / "swarm.key")
    with Lab() as radios:
        emu = radios.radios(2)
        robot = {"backend": "xbee", "settings": {"port": emu.path(1)}}
        lab_radio = {"port": emu.path(0)}
        cfg, logs = _udp_robot(tmp_path, 1, robot)
        procs = [_serve(cfg)]
        try:
            _wait(lambda: _state(logs) == "idle", what="robot idle")
            t_at = time.time() + 2.0
            sent = broadcast([Command(CommandOp.START, "radio", int(t_at * 1e9))], key=key,
                             signer=LAB, backend="xbee", settings=lab_radio)  # fmt: skip
            assert sent == 5
            _wait(lambda: _state(logs) == "running", what="robot running")
            log = logs / "radio" / "robot-1.jsonl"
            _wait(lambda: sum(r["type"] == "tick" for r in read_records(log)) >= 5,
                  what="five ticks")  # fmt: skip
            broadcast([Command(CommandOp.STOP, "radio")], key=key, signer=LAB, backend="xbee",
                      settings=lab_radio)  # fmt: skip
            _wait(lambda: _state(logs) == "idle", what="robot idle again")
        finally:
            errs = _stop_all(procs)
    assert procs[0].returncode == 0 and "Traceback" not in errs[0], errs[0]
    status = _status(logs)  # written as the service stopped: every counter is final
    assert status["state"] == "stopped"
    # every START repeat crossed whole and signed, the last one too (closing the lab's bus
    # lets its queue go out), and the repeats were one command; then at least one STOP
    assert status["stats"]["scheduled"] == 1 and status["stats"]["duplicate"] == 4, status
    assert status["stats"]["stopped"] == 1 and status["commands"]["accepted"] >= 6, status
    assert status["commands"]["tag"] == status["commands"]["signature"] == 0, status
    recs = list(read_records(log))
    ticks = [r for r in recs if r["type"] == "tick"]
    assert len(ticks) >= 5 and min(r["t_wall"] for r in ticks) >= t_at
    for r in ticks:  # every tick counts from the lab's T
        assert r["t_wall"] - r["t"] == pytest.approx(t_at, abs=0.02)
    footer = recs[-1]
    assert footer["type"] == "footer" and footer["stop_reason"] == "stop command"
    assert recs[0]["command"]["run_id"] == "radio"
    bus = footer["bus"]
    assert bus["frag_reassembled"] >= 2 and bus["frag_malformed"] == 0, bus
