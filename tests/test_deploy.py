"""deploy/install-robot.sh staged under a folder, then the installed service run as its user inside
the unit's sandbox; and tools/make_configs.py."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from conftest import wait_for as _wait
from robot_install import (
    REPO,
    install,
    kill_sandboxed,
    passwd_entry,
    sandboxed_pid,
    unit_sandbox,
)
from test_notify import NotifySocket

from marabunta.comms import keys, labkey
from marabunta.comms.codec import Command, CommandOp
from marabunta.lab.fleet.command import broadcast
from marabunta.logs.jsonl import read_records
from marabunta.logs.manifest import log_files, verify

EXAMPLE = REPO / "marabunta" / "examples" / "follower.yaml"
LAB = labkey.LabSigner.generate()


def example_with_lab_key(tmp_path: Path) -> Path:
    """The shipped example with its ``lab_public_key`` line filled in, as its comment says."""
    text = EXAMPLE.read_text()
    line = "  # lab_public_key: ...  #"
    assert line in text
    out = tmp_path / "follower.yaml"
    out.write_text(text.replace(line, f"  lab_public_key: {LAB.public_text}  #", 1))
    return out


def make_configs(out: Path, *extra: str) -> subprocess.CompletedProcess:
    """tools/make_configs.py, with the lab key pair of ``out/lab/`` (made on first use)."""
    lab = out / "lab" / "lab.key"
    if not lab.exists():
        lab.parent.mkdir(parents=True)
        labkey.generate_lab_key(lab)
    pub = lab.with_suffix(".pub")
    tool = [sys.executable, str(REPO / "tools" / "make_configs.py")]
    return subprocess.run(
        [*tool, "--out", str(out), "--lab-key", str(pub), *extra],
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_make_configs_writes_valid_ring_configs(tmp_path: Path) -> None:
    proc = make_configs(tmp_path, "--robots", "11", "--k", "4", "--interface", "192.0.2.10")
    assert proc.returncode == 0, proc.stderr
    files = sorted(tmp_path.glob("robot-*.yaml"))
    assert len(files) == 11
    data = yaml.safe_load((tmp_path / "robot-0.yaml").read_text())
    assert data["robot"] == {"id": 0, "role": "leader"}
    assert data["network"]["k"] == 4
    assert data["comms"]["settings"]["interface"] == "192.0.2.10"
    # the installed layout: key beside the config, logs in the unit's LogsDirectory
    assert data["swarm"]["key_file"] == "swarm.key" and "dir" not in data["log"]
    # the lab's public key, as keygen wrote it, in every config (the robots obey only it)
    pub = (tmp_path / "lab" / "lab.pub").read_text().strip()
    for f in files:
        assert yaml.safe_load(f.read_text())["swarm"]["lab_public_key"] == pub


def test_make_configs_needs_the_lab_key_and_refuses_a_readable_private_one(tmp_path) -> None:
    proc = subprocess.run(
        [sys.executable, str(REPO / "tools" / "make_configs.py"), "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert proc.returncode == 2 and "--lab-key" in proc.stderr
    lab = tmp_path / "lab.key"
    labkey.generate_lab_key(lab)
    lab.chmod(0o644)
    proc = make_configs(tmp_path / "out", "--lab-key", str(lab))
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert f"{lab}: key file is accessible by group or others" in proc.stderr
    lab.chmod(0o600)  # the private key is accepted too: its public half is written
    proc = make_configs(tmp_path / "out2", "--lab-key", str(lab), "--robots", "3", "--k", "2")
    assert proc.returncode == 0, proc.stderr
    data = yaml.safe_load((tmp_path / "out2" / "robot-1.yaml").read_text())
    assert data["swarm"]["lab_public_key"] == labkey.load_lab_key(lab).public_text


def test_make_configs_rejects_bad_k(tmp_path: Path) -> None:
    proc = make_configs(tmp_path, "--robots", "11", "--k", "5")
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "--k must be an even integer" in proc.stderr


def wheel_requirements(wheel: Path) -> tuple[set[str], set[str]]:
    """(base dependencies, dependencies of extras only) from the wheel's METADATA."""
    import re
    import zipfile

    with zipfile.ZipFile(wheel) as z:
        meta = next(n for n in z.namelist() if n.endswith(".dist-info/METADATA"))
        lines = z.read(meta).decode().splitlines()
    base, extra = set(), set()
    for line in lines:
        if line.startswith("Requires-Dist:"):
            req = line.split(":", 1)[1].strip()
            name = re.match(r"[A-Za-z0-9._-]+", req).group(0).lower().replace("_", "-")
            (extra if "extra ==" in req else base).add(name)
    return base, extra - base


def _ticks(path: Path) -> list[dict]:
    return [r for r in read_records(path) if r["type"] == "tick"] if path.exists() else []


@pytest.mark.slow
@pytest.mark.skipif(os.geteuid() != 0, reason="needs root: a real service user and a sandbox")
def test_staged_install_of_the_example_reaches_its_first_tick_in_the_units_sandbox(
    tmp_path: Path, stage_root, robot_wheel: Path, wheelhouse: Path
) -> None:
    root = stage_root()
    key = tmp_path / "swarm.key"
    keys.generate_key(key)
    example = example_with_lab_key(tmp_path)
    proc = install(root, 3, example, key, robot_wheel, wheelhouse, "--chrony-server", "192.0.2.1")
    assert proc.returncode == 0, proc.stderr + proc.stdout
    assert "ok: robot 3 installed" in proc.stdout
    uid, gid = passwd_entry(root, "marabunta")
    assert uid != 0 and gid != 0
    staged_key = root / "etc/marabunta/swarm.key"
    st = staged_key.stat()
    assert (st.st_mode & 0o777, st.st_uid) == (0o600, uid)
    cfg = root / "etc/marabunta/3.yaml"
    assert cfg.read_bytes() == example.read_bytes() and cfg.stat().st_mode & 0o777 == 0o644
    assert "server 192.0.2.1 iburst" in (root / "etc/chrony/conf.d/marabunta.conf").read_text()
    assert (root / "etc/udev/rules.d/99-marabunta.rules").exists()
    assert (root / "etc/sysusers.d/marabunta.conf").exists()
    # the robot install: the wheel's base dependencies, and nothing of the lab's extra
    site = next((root / "opt/marabunta/venv/lib").glob("python3*/site-packages"))
    installed = {p.name.split("-")[0].lower().replace("_", "-") for p in site.glob("*.dist-info")}
    base, extras_only = wheel_requirements(robot_wheel)
    assert base <= installed, base - installed
    lab_only = {"matplotlib", "networkx"}
    assert lab_only <= extras_only and not lab_only & installed, lab_only & installed

    # idempotent: a second run changes nothing
    again = install(root, 3, example, key, robot_wheel, wheelhouse, "--chrony-server", "192.0.2.1")
    assert again.returncode == 0 and "nothing changed" in again.stdout, again.stdout

    # the unit's sandbox really is read-only outside its logs folder (a check of the harness)
    notify = NotifySocket(None)  # abstract: reachable from inside the private /tmp
    argv, logs = unit_sandbox(root, 3, {"NOTIFY_SOCKET": notify.name, "WATCHDOG_USEC": "2000000"})
    probe = [*argv[: argv.index("env")], "touch", str(root / "etc/marabunta/probe")]
    assert subprocess.run(probe, capture_output=True, timeout=60).returncode != 0
    assert logs == root / "var/log/marabunta/3" and logs.stat().st_uid == uid

    svc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        ready = notify.wait_for("READY", timeout=120, proc=svc)
        assert ready["STATUS"].startswith("idle")
        comms = yaml.safe_load(EXAMPLE.read_text())["comms"]
        t_at = time.time() + 1.0
        broadcast(
            [Command(CommandOp.START, "first", int(t_at * 1e9))],
            key=keys.load_key(key),
            signer=LAB,
            backend=comms["backend"],
            settings=comms["settings"],
        )
        log = logs / "first" / "robot-3.jsonl"
        _wait(lambda: len(_ticks(log)) >= 1, what="the first tick")
        assert notify.wait_for("WATCHDOG")
        broadcast([Command(CommandOp.STOP, "first")], key=keys.load_key(key), signer=LAB,
                  backend=comms["backend"], settings=comms["settings"])  # fmt: skip
        _wait(lambda: (logs / "first" / "robot-3.manifest.json").exists(), what="the manifest")
        assert verify(logs / "first", 3).status == "ok"
        files = log_files(log)
        assert files and all(f.stat().st_uid == uid for f in files)  # by the service user
        status = json.loads((logs / "status.json").read_text())
        assert status["state"] == "idle" and status["last_run"]["stop_reason"] == "stop command"
        os.kill(sandboxed_pid(svc.pid), signal.SIGTERM)  # as systemd: the service, not bwrap
        notify.wait_for("STOPPING")
        _out, err = svc.communicate(timeout=30)
        assert svc.returncode == 0, err
    finally:
        kill_sandboxed(svc)
        notify.close()
    assert not (root / "etc/marabunta/probe").exists()


@pytest.mark.slow
@pytest.mark.skipif(os.geteuid() != 0, reason="needs root: a real service user")
def test_installer_refuses_a_config_the_service_could_not_run(
    tmp_path: Path, stage_root, robot_wheel: Path, wheelhouse: Path
) -> None:
    root = stage_root()
    key = tmp_path / "swarm.key"
    keys.generate_key(key)
    data = yaml.safe_load(EXAMPLE.read_text())
    # logs next to the config: /etc/marabunta/logs, read-only for the service
    data["log"]["dir"] = "logs"
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(data))
    proc = install(root, 3, bad, key, robot_wheel, wheelhouse)
    assert proc.returncode == 2
    assert "3.yaml: log.dir: cannot write logs in" in proc.stderr
    assert "the service was not (re)started" in proc.stderr
    assert not (root / "etc/systemd/system/marabunta@.service").exists()
    # a key the service user cannot use, a config for another robot: one line each, exit 2
    data["log"].pop("dir")
    bad.write_text(yaml.safe_dump(data))
    proc = install(root, 4, bad, key, robot_wheel, wheelhouse)
    assert proc.returncode == 2 and "robot.id: is 3, but this is robot --id 4" in proc.stderr
    data["network"]["k"] = 3
    bad.write_text(yaml.safe_dump(data))
    proc = install(root, 3, bad, key, robot_wheel, wheelhouse)
    assert proc.returncode == 2 and "network.k: must be an even integer" in proc.stderr
    assert "Traceback" not in proc.stderr
