"""Shared fixtures: configs in temporary folders, swarm keys, subprocess helpers."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml

from marabunta.comms import keys

# fixtures for installing marabunta as on a robot (wheel, wheelhouse, staging roots), and
# real sshd processes on loopback standing in for the robots' computers
pytest_plugins = ["robot_install", "sshd_robots"]


def base_config(rid: int = 3, **over: Any) -> dict[str, Any]:
    """A valid follower config mapping on the virtual backend; ``over`` replaces sections."""
    cfg: dict[str, Any] = {
        "robot": {"id": rid, "role": "follower"},
        "swarm": {"size": 11, "key_file": "swarm.key"},
        "leader": {"frequency": 0.04, "initial_heading": 0.0},
        "control": {"period": 0.1, "cruise_speed": 0.05},
        "network": {"kind": "ring", "k": 2, "ttl": 1.5},
        "comms": {"backend": "virtual", "settings": {"channel": "test"}},
        "body": {"backend": "sim", "settings": {"seed": rid}},
        "log": {"dir": "logs"},
    }
    cfg.update(over)
    return cfg


@pytest.fixture
def write_config(tmp_path: Path):
    """write_config(mapping, name="robot3.yaml") -> path, with a swarm key beside it."""
    key = tmp_path / "swarm.key"
    if not key.exists():
        keys.generate_key(key)

    def write(data: dict[str, Any], name: str = "robot3.yaml") -> Path:
        path = tmp_path / name
        path.write_text(yaml.safe_dump(data, sort_keys=False))
        return path

    return write


def run_cli(
    *args: str, cwd: Path | None = None, timeout: float = 120
) -> subprocess.CompletedProcess:
    """Run ``python -m marabunta ARGS`` as a user would."""
    env = dict(os.environ)
    env.pop("PYTHONWARNINGS", None)
    return subprocess.run(
        [sys.executable, "-m", "marabunta", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
        stdin=subprocess.DEVNULL,
    )
