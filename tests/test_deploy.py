"""deploy/install-robot.sh staged into a folder, and tools/make_configs.py."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from marabunta.comms import keys

REPO = Path(__file__).resolve().parent.parent


def make_configs(out: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(REPO / "tools" / "make_configs.py"), "--out", str(out), *extra],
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
    assert data["log"]["dir"] == "/var/lib/marabunta/logs"


def test_make_configs_rejects_bad_k(tmp_path: Path) -> None:
    proc = make_configs(tmp_path, "--robots", "11", "--k", "5")
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "--k must be an even integer" in proc.stderr


@pytest.mark.slow
def test_install_robot_stages_a_working_installation(tmp_path: Path) -> None:
    cfgs = tmp_path / "cfgs"
    assert make_configs(cfgs, "--robots", "5", "--k", "2").returncode == 0
    key = tmp_path / "swarm.key"
    keys.generate_key(key)
    root = tmp_path / "root"
    cfg = cfgs / "robot-3.yaml"
    data = yaml.safe_load(cfg.read_text())
    data["swarm"]["key_file"] = "swarm.key"  # next to robot.yaml under the staged /etc
    data["log"]["dir"] = str(root / "var/lib/marabunta/logs")
    cfg.write_text(yaml.safe_dump(data))
    cmd = [
        "bash",
        str(REPO / "deploy" / "install-robot.sh"),
        "--root",
        str(root),
        "--no-systemd",
        "--system-site-packages",
        "--config",
        str(cfg),
        "--key",
        str(key),
        "--source",
        str(REPO),
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr + proc.stdout
    assert "ok: robot 3 (follower)" in proc.stdout
    assert (root / "etc/systemd/system/marabunta.service").read_text().count("ExecStart=") == 1
    assert (root / "etc/marabunta/swarm.key").stat().st_mode & 0o777 == 0o600
    exe = root / "opt/marabunta/venv/bin/marabunta"
    check = subprocess.run(
        [str(exe), "check", "--config", str(root / "etc/marabunta/robot.yaml")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert check.returncode == 0, check.stderr

    # a broken config is refused before the unit is (re)installed
    (root / "etc/systemd/system/marabunta.service").unlink()
    data["network"]["k"] = 3
    cfg.write_text(yaml.safe_dump(data))
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 2
    assert "network.k: must be an even integer from 2 to 4, got 3" in proc.stderr
    assert not (root / "etc/systemd/system/marabunta.service").exists()
