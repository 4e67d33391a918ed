"""The systemd units: valid for systemd itself (``systemd-analyze verify``), hardened
(``systemd-analyze security --offline=true`` exposure <= 2.5), and consistent with the CLI."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from robot_install import read_unit

from marabunta import cli
from marabunta.errors import EXIT_USER

REPO = Path(__file__).resolve().parent.parent
SYSTEMD = REPO / "systemd"
UNIT = SYSTEMD / "marabunta@.service"
RFCOMM = SYSTEMD / "marabunta-rfcomm@.service"
TIME_WAIT = SYSTEMD / "marabunta-time-wait.service"
MAX_EXPOSURE = 2.5


def staged_units(tmp_path: Path) -> Path:
    """The units with their executables pointed at ones this machine has (verify checks that
    they exist), plus a stand-in bluetooth.service for the rfcomm unit's dependency."""
    exe = shutil.which("marabunta") or str(Path(sys.executable).parent / "marabunta")
    (tmp_path / UNIT.name).write_text(
        UNIT.read_text().replace("/opt/marabunta/venv/bin/marabunta", exe)
    )
    rf = RFCOMM.read_text()
    for tool in ("/usr/bin/rfcomm", "/usr/bin/udevadm"):
        if not Path(tool).exists():
            rf = rf.replace(tool, "/bin/true")
    (tmp_path / RFCOMM.name).write_text(rf)
    (tmp_path / TIME_WAIT.name).write_text(TIME_WAIT.read_text())
    if not Path("/lib/systemd/system/bluetooth.service").exists():
        (tmp_path / "bluetooth.service").write_text("[Service]\nExecStart=/bin/true\n")
    return tmp_path


@pytest.mark.parametrize(
    "unit", ["marabunta@3.service", "marabunta-rfcomm@3.service", "marabunta-time-wait.service"]
)
def test_units_pass_systemd_analyze_verify(tmp_path: Path, unit: str) -> None:
    d = staged_units(tmp_path)
    proc = subprocess.run(
        ["systemd-analyze", "verify", str(d / unit)], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.strip() == "", proc.stderr  # no unknown keys, no bad values


@pytest.mark.parametrize(
    "unit", ["marabunta@3.service", "marabunta-rfcomm@3.service", "marabunta-time-wait.service"]
)
def test_units_exposure_is_at_most_2_5(tmp_path: Path, unit: str) -> None:
    d = staged_units(tmp_path)
    proc = subprocess.run(
        ["systemd-analyze", "security", "--offline=true", "--no-pager", str(d / unit)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    m = re.search(r"Overall exposure level for \S+: (\d+\.\d+)", proc.stdout)
    assert m, proc.stdout + proc.stderr
    assert float(m.group(1)) <= MAX_EXPOSURE, proc.stdout


def test_unit_matches_the_runtime() -> None:
    svc = read_unit(UNIT)
    (exec_start,) = svc["ExecStart"]
    argv = exec_start.split()
    assert argv == ["/opt/marabunta/venv/bin/marabunta", "serve", "--config",
                    "/etc/marabunta/%i.yaml"]  # fmt: skip
    assert "serve" in cli.COMMANDS
    assert svc["Type"] == ["notify"] and svc["WatchdogSec"]
    assert svc["RestartPreventExitStatus"] == [str(EXIT_USER)]
    assert svc["Restart"] == ["on-failure"]  # 75 (retryable) is a failure: restarted
    assert svc["LogsDirectory"] == ["marabunta/%i"]  # $LOGS_DIRECTORY: the default log.dir
    assert svc["User"] == ["marabunta"] and svc["SupplementaryGroups"] == ["dialout"]
    assert svc["CapabilityBoundingSet"] == [""] and svc["DevicePolicy"] == ["closed"]
    allowed = {v.split()[0] for v in svc["DeviceAllow"]}
    assert {"char-ttyUSB", "char-rfcomm"} <= allowed
    assert svc["InaccessiblePaths"] == ["/dev/shm"]  # ProtectSystem= leaves /dev writable
    # never held by network-online.target (120 s on a network that is never online) or
    # time-sync.target (chrony-wait: 180 s without a time server); a bounded wait instead
    unit = read_unit(UNIT, "Unit")
    after = " ".join(unit["After"] + unit["Wants"])
    assert "network-online" not in after and "time-sync" not in after, after
    assert "marabunta-time-wait.service" in " ".join(unit["Wants"]).split()
    unit = UNIT.read_text()
    for after in ("marabunta-time-wait.service", "marabunta-rfcomm@%i.service"):
        assert re.search(rf"^After=.*{re.escape(after)}", unit, re.M), after
    assert re.search(r"^StartLimitBurst=\d+", unit, re.M)
    # the user the unit names is the one sysusers.d creates
    sysusers = (SYSTEMD / "sysusers.d" / "marabunta.conf").read_text()
    assert re.search(r"^u marabunta ", sysusers, re.M)
    # the udev rules give what the units are ordered after
    rules = (SYSTEMD / "udev" / "99-marabunta.rules").read_text()
    assert 'SYMLINK+="xbee"' in rules and 'KERNEL=="rfcomm[0-9]*"' in rules
    # deploy/install-robot.sh installs exactly these files
    deploy = (REPO / "deploy" / "install-robot.sh").read_text()
    for f in ("marabunta@.service", "marabunta-rfcomm@.service", "marabunta-time-wait.service",
              "99-marabunta.rules", "sysusers.d/marabunta.conf"):  # fmt: skip
        assert f in deploy
