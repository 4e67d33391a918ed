"""The wall between the robot side and the lab side.

Two independent checks: import-linter's static contracts (pyproject.toml), and a
fresh interpreter per robot-side module that records what importing it loads.
"""

from __future__ import annotations

import json
import os
import pkgutil
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import marabunta

ROBOT_PACKAGES = (
    "behaviour",
    "body",
    "comms",
    "control",
    "localisation",
    "logs",
    "model",
    "runtime",
    "emulators",  # not robot code, but a robot with emulate: true runs the eBot one
)
ROBOT_MODULES = ("config", "errors", "geometry", "plugins", "schema", "cli_base", "closeable")
LAB_LIBRARIES = ("matplotlib", "networkx")
# filterpy imports scipy: only the modules of a real robot's body may load it
SCIPY_ALLOWED_PREFIXES = ("marabunta.localisation", "marabunta.body.ebot", "marabunta.runtime.tune")


def robot_modules() -> list[str]:
    root = Path(marabunta.__file__).parent
    names = [f"marabunta.{m}" for m in ROBOT_MODULES]
    for pkg in ROBOT_PACKAGES:
        names.append(f"marabunta.{pkg}")
        for info in pkgutil.walk_packages([str(root / pkg)], prefix=f"marabunta.{pkg}."):
            names.append(info.name)
    return sorted(names)


def loaded_after(code: str, cwd: Path | None = None) -> set[str]:
    probe = f"import json, sys\n{code}\nprint(json.dumps(sorted(sys.modules)))"
    out = subprocess.run(
        [sys.executable, "-c", probe],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
        cwd=cwd,
    )
    return set(json.loads(out.stdout.splitlines()[-1]))


def test_import_linter_contracts_hold() -> None:
    exe = shutil.which("lint-imports") or str(Path(sys.executable).with_name("lint-imports"))
    root = Path(marabunta.__file__).parent.parent
    env = dict(os.environ, PYTHONPATH=str(root))
    proc = subprocess.run(
        [exe, "--no-cache"], cwd=root, capture_output=True, text=True, timeout=300, env=env
    )
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
    declared = (root / "pyproject.toml").read_text().count("[[tool.importlinter.contracts]]")
    assert f"Contracts: {declared} kept, 0 broken" in proc.stdout


@pytest.mark.parametrize("module", robot_modules())
def test_robot_module_loads_nothing_of_the_lab(module: str) -> None:
    mods = loaded_after(f"import {module}")
    assert not {m for m in mods if m.startswith("marabunta.lab")}, module
    for lib in LAB_LIBRARIES:
        assert lib not in mods, f"{module} loads {lib}"
    if not module.startswith(SCIPY_ALLOWED_PREFIXES):
        assert "scipy" not in mods, f"{module} loads scipy"


def test_marabunta_run_with_k_auto_loads_no_lab_library(write_config, tmp_path: Path) -> None:
    from tests.conftest import base_config

    cfg = base_config(
        3,
        network={"kind": "ring", "k": "auto", "omega0": 3.7, "ttl": 1.5},
    )
    path = write_config(cfg)
    code = (
        "from marabunta.cli import main\n"
        f"rc = main(['run', '--config', {str(path)!r}, '--duration', '0.3'])\n"
        "assert rc == 0, rc"
    )
    mods = loaded_after(code, cwd=tmp_path)
    assert "marabunta.runtime.robot" in mods  # it really ran the robot loop
    for lib in ("scipy", *LAB_LIBRARIES):
        assert lib not in mods
    assert not {m for m in mods if m.startswith("marabunta.lab")}


def test_the_ebot_body_starts_the_emulator_by_a_module_that_exists() -> None:
    """The robot side names the eBot emulator in a string (it starts it as a process):
    import-linter cannot follow a string, so the name is checked here."""
    import importlib.util

    from marabunta.body.ebot.body import EMULATOR_MODULE

    assert EMULATOR_MODULE.startswith("marabunta.emulators."), EMULATOR_MODULE
    assert importlib.util.find_spec(EMULATOR_MODULE) is not None, EMULATOR_MODULE
