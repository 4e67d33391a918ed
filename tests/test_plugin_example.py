"""A user's behaviour plug-in, as a user installs and runs it: the example package
(examples/marabunta-behaviour-example) and marabunta, both installed into a FRESH virtual
environment (``python -m venv``), and the mock swarm run there with ``--behaviour orbit``.

The logs must show the plug-in's motion: every tick's commanded heading is the orbit
formula of the package's docstring, worked out here from the tick's own logged pose, and
the robots end up circling the centre at the radius, counter-clockwise.

Speed: both packages are built as wheels from copies of the repo's files (no build
isolation: the test's own setuptools), the venv is made without pip and filled by the
test's pip (``--python``); marabunta's dependencies come from the machine's test
wheelhouse when it has them (tests/robot_install.py), else from the package index.  About
20 s of wall time on two busy cores, most of it unpacking numpy and cryptography.
"""

from __future__ import annotations

import gzip
import json
import math
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "examples" / "marabunta-behaviour-example"
HOUSE = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "marabunta-tests"
RADIUS, SPEED, GAIN = 0.4, 0.08, 4.0


def run(cmd: list[str], **kw: object) -> subprocess.CompletedProcess:
    return subprocess.run([str(c) for c in cmd], capture_output=True, text=True, timeout=600, **kw)  # type: ignore[call-overload]


def clean_env() -> dict[str, str]:
    """The environment of a user's shell: no PYTHONPATH or virtualenv of this test's."""
    drop = {"PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME"}
    return {k: v for k, v in os.environ.items() if k not in drop}


@pytest.fixture(scope="module")
def venv(tmp_path_factory: pytest.TempPathFactory) -> Path:
    t0 = time.monotonic()
    root = tmp_path_factory.mktemp("plugin")
    wheels = root / "wheels"
    # built from copies: an in-tree build's build/ folder would carry stale modules along
    src = root / "src"
    skip = shutil.ignore_patterns("__pycache__", "*.egg-info", "build")
    shutil.copytree(REPO / "marabunta", src / "marabunta" / "marabunta", ignore=skip)
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, src / "marabunta" / name)
    shutil.copytree(EXAMPLE, src / "example", ignore=skip)
    built = run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
         "-w", wheels, src / "marabunta", src / "example"]
    )  # fmt: skip
    assert built.returncode == 0, built.stderr
    (mara,) = wheels.glob("marabunta-*.whl")
    (plug,) = wheels.glob("marabunta_behaviour_example-*.whl")
    env = root / "venv"
    made = run([sys.executable, "-m", "venv", "--without-pip", env])
    assert made.returncode == 0, made.stderr
    python = env / "bin" / "python"
    pip = [sys.executable, "-m", "pip", "--python", python, "install", "-q"]
    # the wheel files by path: pip must not take another "marabunta" from the index
    offline = run([*pip, "--no-index", "--find-links", HOUSE / "wheelhouse-cp311", mara, plug])
    if offline.returncode != 0:
        online = run([*pip, mara, plug])
        assert online.returncode == 0, online.stderr
    print(f"fresh venv with marabunta and the plug-in: {time.monotonic() - t0:.1f} s")
    return env


def test_plugin_runs_in_the_mock_swarm_by_name(venv: Path, tmp_path: Path) -> None:
    python = venv / "bin" / "python"
    where = run(
        [python, "-c", "import marabunta, marabunta_orbit; print(marabunta.__file__)"],
        cwd=tmp_path, env=clean_env(),
    )  # fmt: skip
    assert where.returncode == 0, where.stderr
    assert Path(where.stdout.strip()).is_relative_to(venv)  # marabunta installed in the venv
    t0 = time.monotonic()
    proc = run(
        [python, "-m", "marabunta", "swarm", "--behaviour", "orbit", "--robots", "3",
         "--duration", "40", "--speedup", "20", "--json", "--out", tmp_path / "out",
         "--behaviour-setting", f"radius={RADIUS}", "--behaviour-setting", f"speed={SPEED}"],
        cwd=tmp_path, env=clean_env(),
    )  # fmt: skip
    print(f"orbit swarm: {time.monotonic() - t0:.1f} s")
    assert proc.returncode in (0, 3), proc.stderr  # 3: ran, not valid (printed)
    result = json.loads(proc.stdout)
    assert result["behaviour"] == "orbit" and "H2" not in result
    # marabunta alone (no lab extra): the run is measured, its pictures are not drawn
    assert "metrics" in result and "trajectories" not in result
    logs = Path(result["logs"])
    for rid in range(3):
        (seg,) = logs.glob(f"robot-{rid}.*jsonl*")
        opener = gzip.open if seg.suffix == ".gz" else open
        with opener(seg, "rt") as f:
            records = [json.loads(line) for line in f]
        assert records[0]["behaviour"]["name"] == "orbit"
        assert records[0]["behaviour"]["settings"]["radius"] == RADIUS
        ticks = [r for r in records if r["type"] == "tick"]
        assert len(ticks) > 300
        for r in ticks:  # θ* = φ + π/2 + clamp(4·(ρ − R), −π/2, π/2) from the logged pose
            rho = math.hypot(r["x"], r["y"])
            turn = max(-math.pi / 2, min(math.pi / 2, GAIN * (rho - RADIUS)))
            want = math.atan2(r["y"], r["x"]) + math.pi / 2 + turn
            assert abs(math.remainder(r["target"] - want, 2 * math.pi)) < 1e-4, r
            assert r["speed"] == SPEED
        late = np.array([(r["x"], r["y"]) for r in ticks[len(ticks) // 2 :]])
        rho = np.hypot(late[:, 0], late[:, 1])
        assert np.all(np.abs(rho - RADIUS) < 0.1), (rid, rho.min(), rho.max())
        phi = np.unwrap(np.arctan2(late[:, 1], late[:, 0]))
        # counter-clockwise at about v/R = 0.2 rad/s over the last 20 s: at least half that
        assert phi[-1] - phi[0] > 0.5 * SPEED / RADIUS * 20.0, rid
