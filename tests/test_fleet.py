"""``marabunta fleet``: inventory errors, and deploy / status / start / stop / collect against real
sshd processes on loopback, each standing in for one robot with its own file system."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from conftest import table_row as row
from conftest import wait_for as _wait
from robot_install import REPO, kill_sandboxed, sandboxed_pid, unit_sandbox
from sshd_robots import SilentHost, free_port

from marabunta.comms import keys, labkey
from marabunta.errors import ConfigError
from marabunta.lab.fleet import inventory
from marabunta.logs.jsonl import read_records
from marabunta.logs.manifest import log_files, sha256_file

EXAMPLE = REPO / "marabunta" / "examples" / "follower.yaml"


def write_inventory(path: Path, data: dict) -> Path:
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"robots": {1: {"host": "a b"}}}, "robots.1.host: must be a host name or address"),
        ({"robots": {1: {"host": "h", "port": 0}}}, "robots.1.port: must be an integer from 1"),
        ({"robots": {"x": {"host": "h"}}}, "robots.x: robot ids must be integers"),
        ({"robots": {1: {"host": "h", "colour": 3}}}, "robots.1.colour"),
        ({"robots": {}}, "robots: must map robot ids"),
        ({"robot": {1: "h"}}, "robot: is not a known section"),
        ({"defaults": {"connect_timeout": 0}, "robots": {1: "h"}}, "defaults.connect_timeout"),
        ({"robots": {1: "h", 2: "h"}}, "robots.2.host: is the same machine as robot 1"),
        ({"swarm": {"issuer": -1}, "robots": {1: "h"}}, "swarm.issuer: must be an integer"),
    ],
)
def test_inventory_mistakes_are_one_line_naming_file_and_key(tmp_path, data, message) -> None:
    path = write_inventory(tmp_path / "fleet.yaml", data)
    with pytest.raises(ConfigError, match=message) as err:
        inventory.load(path)
    assert str(err.value).startswith(f"{path}: ") and "\n" not in str(err.value)


def test_inventory_cli_error_is_exit_2_without_traceback(tmp_path: Path) -> None:
    path = write_inventory(tmp_path / "fleet.yaml", {"robots": {1: {"host": "h", "port": 0}}})
    proc = fleet("status", "--inventory", str(path))
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.strip().count("\n") == 0
    assert "fleet.yaml: robots.1.port: must be an integer from 1 to 65535, got 0" in proc.stderr


def test_inventory_defaults_and_paths(tmp_path: Path) -> None:
    path = write_inventory(
        tmp_path / "fleet.yaml",
        {
            "defaults": {"user": "pi", "port": 2222},
            "robots": {0: {"host": "r0", "port": 22}, 1: "r1"},
        },
    )
    inv = inventory.load(path)
    assert inv.robots[0].entry.port == 22 and inv.robots[1].entry.port == 2222
    assert inv.robots[1].entry.user == "pi"
    assert inv.robots[1].config_path == tmp_path / "configs" / "robot-1.yaml"
    assert inv.robots[1].logs_dir == "/var/log/marabunta/1"  # the unit's LogsDirectory


def _lab_inventory(tmp_path: Path, public: str | None) -> Path:
    """An inventory of one robot whose config names ``public`` as the lab's key."""
    (tmp_path / "configs").mkdir(parents=True)
    keys.generate_key(tmp_path / "swarm.key")
    data = yaml.safe_load(EXAMPLE.read_text())
    data["robot"] = {"id": 1, "role": "follower"}
    if public is not None:
        data["swarm"]["lab_public_key"] = public
    (tmp_path / "configs" / "robot-1.yaml").write_text(yaml.safe_dump(data))
    return write_inventory(tmp_path / "fleet.yaml", {"robots": {1: "192.0.2.7"}})


def test_deploy_refuses_a_robot_config_without_the_inventorys_lab_key(tmp_path: Path) -> None:
    lab = labkey.generate_lab_key(tmp_path / "lab.key")
    other = labkey.LabSigner.generate().public_text
    for public in (None, other):
        inv = _lab_inventory(tmp_path / str(public is None), public)
        (inv.parent / "lab.key").write_bytes(lab.pem())
        (inv.parent / "lab.key").chmod(0o600)
        proc = fleet("deploy", "--inventory", str(inv), "--wheel", str(inv))
        assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
        cfg = inv.parent / "configs" / "robot-1.yaml"
        assert f"{cfg}: swarm.lab_public_key: must be the public half of" in proc.stderr
        assert lab.public_text in proc.stderr


def test_start_without_a_usable_lab_key_is_exit_2_naming_it(tmp_path: Path) -> None:
    inv = _lab_inventory(tmp_path, labkey.LabSigner.generate().public_text)
    proc = fleet("start", "--inventory", str(inv), "--in", "2")
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert f"{inv}: swarm.lab_key: {tmp_path / 'lab.key'}: lab key not found" in proc.stderr
    labkey.generate_lab_key(tmp_path / "lab.key")
    (tmp_path / "lab.key").chmod(0o640)
    proc = fleet("stop", "--inventory", str(inv))
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "swarm.lab_key" in proc.stderr and "accessible by group or others" in proc.stderr
    assert "a lab key must be private" in proc.stderr


def fleet(*args: str, timeout: float = 1200) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run(
        [sys.executable, "-m", "marabunta", "fleet", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
        stdin=subprocess.DEVNULL,
    )


def _ticks(path: Path) -> list[dict]:
    return [r for r in read_records(path) if r["type"] == "tick"] if path.exists() else []


@pytest.mark.slow
@pytest.mark.skipif(os.geteuid() != 0, reason="needs root: sshd, a real service user")
def test_deploy_start_stop_collect_over_real_ssh(
    tmp_path: Path, lab, stage_root, robot_wheel: Path, wheelhouse: Path
) -> None:
    ids = [0, 1, 2]
    key = tmp_path / "swarm.key"
    keys.generate_key(key)
    lab_key = labkey.generate_lab_key(tmp_path / "lab.key")  # the inventory's default lab_key
    port = 20000 + (os.getpid() * 17) % 30000
    comms = {"mode": "multicast", "interface": "127.0.0.1", "port": port, "group": "239.255.93.5"}
    (tmp_path / "configs").mkdir()
    robots = {}
    for rid in ids:
        data = yaml.safe_load(EXAMPLE.read_text())  # the shipped example, made a 3-robot swarm
        data["robot"] = {"id": rid, "role": "leader" if rid == 0 else "follower"}
        data["swarm"]["size"] = 3
        data["swarm"]["lab_public_key"] = lab_key.public_text  # as make_configs --lab-key does
        data["comms"]["settings"] = comms
        (tmp_path / "configs" / f"robot-{rid}.yaml").write_text(yaml.safe_dump(data))
        r = lab.start_robot(rid, stage_root())
        robots[rid] = {"host": "127.0.0.1", "port": r.port, "root": str(r.root)}
    robots[0]["role"] = "leader"
    inv = write_inventory(
        tmp_path / "fleet.yaml",
        {
            "swarm": {"key": "swarm.key", "comms": {"backend": "udp", "settings": comms}},
            "lab": {"chrony_server": "192.0.2.1", "wheelhouse": str(wheelhouse)},
            "defaults": lab.defaults(),
            "robots": robots,
        },
    )
    # -- deploy: all three in parallel, over ssh + rsync --------------------------------------
    proc = fleet("deploy", "--inventory", str(inv), "--wheel", str(robot_wheel))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "3/3 robots ok" in proc.stdout
    assert "[1] installing marabunta-" in proc.stderr  # progress of the long step
    roots = {r.id: r.root for r in lab.robots}
    for rid in ids:
        root = roots[rid]
        assert (root / f"etc/marabunta/{rid}.yaml").exists()
        assert (root / "etc/marabunta/swarm.key").stat().st_mode & 0o777 == 0o600
        assert (root / "etc/marabunta/swarm.key").read_bytes() == key.read_bytes()
        assert "server 192.0.2.1" in (root / "etc/chrony/conf.d/marabunta.conf").read_text()
    again = fleet("deploy", "--inventory", str(inv), "--wheel", str(robot_wheel), "--robots", "1")
    assert again.returncode == 0 and "nothing changed" in row(again.stdout, 1), again.stdout

    # -- the services: run as systemd would, as the service user in the unit's sandbox ---------
    services: dict[int, subprocess.Popen] = {}
    try:
        _run_the_fleet(tmp_path, inv, ids, roots, services, lab)
    finally:
        for svc in services.values():
            kill_sandboxed(svc)


def _run_the_fleet(tmp_path, inv, ids, roots, services, lab) -> None:  # type: ignore[no-untyped-def]
    for rid in ids:
        argv, _logs = unit_sandbox(roots[rid], rid, {})
        # a file, not a pipe: a pipe nobody drains until the end would block a chatty service
        err = (tmp_path / f"service-{rid}.log").open("wb")
        services[rid] = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=err)
        err.close()
    logs = {rid: roots[rid] / f"var/log/marabunta/{rid}" for rid in ids}
    for rid in ids:
        _wait(lambda r=rid: (logs[r] / "status.json").exists(), what=f"robot {rid} up")

    # -- status, with one robot that refuses connections and one that never answers -----------
    silent = SilentHost()
    try:
        data = yaml.safe_load(inv.read_text())
        data["robots"][3] = {"host": "127.0.0.1", "port": free_port()}
        data["robots"][4] = {"host": "127.0.0.1", "port": silent.port}
        inv5 = write_inventory(tmp_path / "fleet5.yaml", data)
        t0 = time.monotonic()
        st = fleet("status", "--inventory", str(inv5), timeout=120)
        elapsed = time.monotonic() - t0
    finally:
        silent.close()
    assert st.returncode == 1, st.stdout + st.stderr  # not every robot is fine
    for rid in ids:
        assert "idle" in row(st.stdout, rid) and row(st.stdout, rid).split()[2] == "ok"
    assert "UNREACHABLE" in row(st.stdout, 3) and "UNREACHABLE" in row(st.stdout, 4)
    assert elapsed < 60, f"status took {elapsed:.0f} s with two dead robots"  # seconds, not minutes

    # -- a synchronous run ---------------------------------------------------------------------
    proc = fleet("start", "--inventory", str(inv), "--run", "e2e", "--in", "2", "--duration", "5")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "3/3 robots ok" in proc.stdout
    for rid in ids:
        _wait(lambda r=rid: (logs[r] / "e2e" / f"robot-{r}.manifest.json").exists(),
              timeout=60, what=f"robot {rid} finishing e2e")  # fmt: skip
    out = tmp_path / "collected"
    proc = fleet("collect", "--inventory", str(inv), "--run", "e2e", "--out", str(out))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "H2 = " in proc.stdout and "problem:" not in proc.stdout
    for rid in ids:  # every file of every robot's log, byte for byte
        theirs = log_files(logs[rid] / "e2e" / f"robot-{rid}.jsonl")
        ours = log_files(out / "e2e" / f"robot-{rid}" / f"robot-{rid}.jsonl")
        assert theirs and [f.name for f in ours] == [f.name for f in theirs]
        assert [sha256_file(f) for f in ours] == [sha256_file(f) for f in theirs]
    report = (out / "e2e" / "report.md").read_text()
    assert "H² = " in report and (out / "e2e" / "headings.png").exists()

    # resumable: a half-pulled log is completed in place (appended, then checksummed)
    part = max(log_files(out / "e2e" / "robot-1" / "robot-1.jsonl"), key=lambda f: f.stat().st_size)
    full = part.read_bytes()
    part.write_bytes(full[: len(full) // 2])
    inode = part.stat().st_ino
    proc = fleet("collect", "--inventory", str(inv), "--run", "e2e", "--out", str(out))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert part.read_bytes() == full and part.stat().st_ino == inode

    # -- crash safety: kill -9 one robot mid-run ------------------------------------------------
    proc = fleet("start", "--inventory", str(inv), "--run", "crash", "--in", "2")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    victim = logs[2] / "crash" / "robot-2.jsonl"
    _wait(lambda: len(_ticks(victim)) >= 20, timeout=60, what="robot 2 ticking")
    _wait(lambda: time.time() - _ticks(victim)[-1]["t_wall"] < 0.3, what="a fresh tick")
    seen = _ticks(victim)[-1]
    os.kill(sandboxed_pid(services[2].pid), signal.SIGKILL)
    t_kill = time.time()
    services[2].wait(30)
    ticks = _ticks(victim)
    assert [t["n"] for t in ticks] == list(range(len(ticks)))  # nothing lost before the end
    assert ticks[-1]["n"] >= seen["n"]
    assert t_kill - ticks[-1]["t_wall"] <= 1.0  # at most the last second is lost
    proc = fleet("stop", "--inventory", str(inv), "--run", "crash")
    assert proc.returncode == 1  # robot 2 is down, and the table says so
    assert "dead" in row(proc.stdout, 2) and row(proc.stdout, 0).split()[2] == "ok"
    proc = fleet("collect", "--inventory", str(inv), "--run", "crash", "--out", str(out))
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "TRUNCATED" in row(proc.stdout, 2)
    assert "problem: robot 2: log truncated" in proc.stdout
    assert row(proc.stdout, 1).split()[2] == "ok"
    report = (out / "crash" / "report.md").read_text()
    assert "| 2 | truncated |" in report

    for rid in (0, 1):
        os.kill(sandboxed_pid(services[rid].pid), signal.SIGTERM)
    for rid in (0, 1):
        services[rid].wait(30)
        assert services[rid].returncode == 0, (tmp_path / f"service-{rid}.log").read_text()
