"""The code base stays ruff-clean (lint and format) and mypy-clean, as pyproject.toml configures."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


def ruff(*args: str) -> subprocess.CompletedProcess:
    exe = shutil.which("ruff")
    cmd = [exe] if exe else [sys.executable, "-m", "ruff"]
    return subprocess.run([*cmd, *args], cwd=REPO, capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("args", [("check", "."), ("format", "--check", ".")])
def test_ruff(args: tuple[str, ...]) -> None:
    proc = ruff(*args)
    assert proc.returncode == 0, proc.stdout + proc.stderr


# mypy (configured in pyproject.toml).  The files below still had errors when the check
# was added, in modules other branches were rewriting at the time; empty this tuple once
# they are fixed, and every file is then held to a clean run.
MYPY_PENDING = (
    "marabunta/comms/codec.py",
    "marabunta/comms/udp.py",
    "marabunta/lab/analysis/clocks.py",
    "marabunta/lab/fleet/cli.py",
    "marabunta/lab/fleet/collect.py",
    "marabunta/lab/fleet/inventory.py",
    "marabunta/lab/fleet/ssh.py",
    "marabunta/runtime/robot.py",
    "marabunta/schema.py",
    "marabunta/yamlsafe.py",
)


def test_mypy() -> None:
    exe = shutil.which("mypy")
    cmd = [exe] if exe else [sys.executable, "-m", "mypy"]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=600)
    errors = [line for line in proc.stdout.splitlines() if ": error: " in line]
    held = [line for line in errors if not line.startswith(MYPY_PENDING)]
    assert not held, "\n".join(held)
    assert proc.returncode in (0, 1) and (errors or proc.returncode == 0), (
        proc.stdout[-2000:] + proc.stderr[-2000:]
    )
