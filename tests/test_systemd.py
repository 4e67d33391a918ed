"""The systemd unit: valid for systemd itself, and consistent with the CLI it starts."""

from __future__ import annotations

import configparser
import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
UNIT = REPO / "systemd" / "marabunta.service"


def test_unit_passes_systemd_analyze_verify(tmp_path: Path) -> None:
    exe = shutil.which("marabunta") or str(Path(sys.executable).parent / "marabunta")
    text = UNIT.read_text().replace("/opt/marabunta/venv/bin/marabunta", exe)
    unit = tmp_path / "marabunta.service"
    unit.write_text(text)
    proc = subprocess.run(
        ["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.strip() == "", proc.stderr  # no unknown keys, no bad values


def test_unit_matches_the_runtime() -> None:
    cp = configparser.ConfigParser(strict=False, interpolation=None)
    cp.read_string(UNIT.read_text())
    svc = cp["Service"]
    assert svc["ExecStart"].split()[1:] == ["run", "--config", "/etc/marabunta/robot.yaml"]
    assert svc["KillSignal"] == "SIGTERM"  # the runtime's clean shutdown
    assert svc["RestartPreventExitStatus"] == "2"  # the CLI's status for a config mistake
    assert "/var/lib/marabunta" in svc["ReadWritePaths"]
    # deploy/install-robot.sh installs exactly this unit and these paths
    deploy = (REPO / "deploy" / "install-robot.sh").read_text()
    assert "systemd/marabunta.service" in deploy and "/var/lib/marabunta" in deploy
