"""The code base stays ruff-clean (lint and format) and mypy-clean, as pyproject.toml configures."""

from __future__ import annotations

import ast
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


# mypy (configured in pyproject.toml), every file held to a clean run.  A file whose errors
# are being fixed on another branch may wait here (by path prefix) until that branch lands.
MYPY_PENDING: tuple[str, ...] = ()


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


# No robot-side class over MAX_CLASS_LINES lines (docs: the robot side is kept in rooms of
# its own size).  The robot side is every package under marabunta/ but the lab and the
# emulators, and the top-level modules.  A class being split on another branch may wait
# here as (file, class) until that branch lands.
MAX_CLASS_LINES = 300
NOT_ROBOT_SIDE = ("lab", "emulators")
CLASS_LINES_PENDING: tuple[tuple[str, str], ...] = ()


def class_lines(root: Path) -> list[tuple[str, str, int]]:
    """(file, class, lines from ``class`` to its last line) of every robot-side class."""
    found = []
    for path in sorted((root / "marabunta").rglob("*.py")):
        rel = path.relative_to(root)
        if rel.parts[1] in NOT_ROBOT_SIDE:
            continue
        tree = ast.parse(path.read_text(encoding="utf-8"), str(rel))
        for node in ast.walk(tree):
            if isinstance(node, ast.ClassDef):
                assert node.end_lineno is not None
                found.append((rel.as_posix(), node.name, node.end_lineno - node.lineno + 1))
    return found


def test_no_robot_side_class_is_over_300_lines() -> None:
    found = class_lines(REPO)
    assert len(found) > 50  # the walk saw the robot side
    over = [
        f"{file}: class {name} is {n} lines (at most {MAX_CLASS_LINES})"
        for file, name, n in found
        if n > MAX_CLASS_LINES and (file, name) not in CLASS_LINES_PENDING
    ]
    assert not over, "\n".join(over)
    names = {(file, name) for file, name, _ in found}
    assert set(CLASS_LINES_PENDING) <= names, "a pending class was renamed or moved"
