"""What a robot is doing, as one JSON object (``marabunta status``; read by ``fleet status``).

Gathered on the robot, without privileges: the service's ``status.json`` (is its
process alive?), the systemd unit's state and status line if systemctl answers,
the clock's offset from chrony if chronyc answers, and the runs in the log folder
with whether each ended cleanly (a manifest beside its log).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path
from typing import Any

from marabunta import __version__
from marabunta.config import RobotConfig
from marabunta.logs.manifest import log_files, manifest_path
from marabunta.runtime.service import STATUS_FILE

UNIT = "marabunta@{id}.service"
MAX_RUNS = 20


def _pid_alive(pid: object) -> bool | None:
    if not isinstance(pid, int) or pid <= 0:
        return None
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # alive, owned by the service user
    return True


def _run_quiet(cmd: list[str], timeout: float = 5.0) -> str | None:
    if shutil.which(cmd[0]) is None:
        return None
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, check=False)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return proc.stdout if proc.returncode == 0 else None


def unit_state(robot_id: int) -> dict[str, str] | None:
    """``systemctl show`` of the robot's unit, or None where systemd does not answer."""
    out = _run_quiet(
        [
            "systemctl",
            "show",
            UNIT.format(id=robot_id),
            "--property=ActiveState,SubState,StatusText,NRestarts,ExecMainStatus",
        ]
    )
    if out is None:
        return None
    props = dict(line.split("=", 1) for line in out.splitlines() if "=" in line)
    return props if props.get("ActiveState") else None


def clock_offset() -> float | None:
    """chrony's estimate of this clock's offset from its source (s, + = fast), if known."""
    out = _run_quiet(["chronyc", "-n", "tracking"])
    for line in (out or "").splitlines():
        # System time     : 0.000012345 seconds fast of NTP time
        if line.startswith("System time"):
            parts = line.split(":", 1)[1].split()
            try:
                value = float(parts[0])
            except (IndexError, ValueError):
                return None
            return value if "fast" in parts else -value
    return None


def runs(log_dir: Path, robot_id: int) -> list[dict[str, Any]]:
    """The newest runs in ``log_dir`` that hold this robot's log."""
    out: list[dict[str, Any]] = []
    if not log_dir.is_dir():
        return out
    for d in sorted((p for p in log_dir.iterdir() if p.is_dir()), key=lambda p: p.name)[-MAX_RUNS:]:
        lp = d / f"robot-{robot_id}.jsonl"
        files = log_files(lp)
        if files:
            out.append(
                {
                    "run_id": d.name,
                    "bytes": sum(f.stat().st_size for f in files),
                    "complete": manifest_path(lp).exists(),
                }
            )
    return out


def robot_status(cfg: RobotConfig) -> dict[str, Any]:
    rid = cfg.robot.id
    service: dict[str, Any] | None = None
    path = cfg.log_dir / STATUS_FILE
    try:
        service = json.loads(path.read_text())
    except (OSError, ValueError):
        service = None
    if service is not None:
        alive = _pid_alive(service.get("pid"))
        service["alive"] = alive
        if alive is False and service.get("state") not in ("stopped",):
            service["state"] = f"dead (was {service.get('state')})"
    return {
        "robot_id": rid,
        "role": cfg.robot.role,
        "version": __version__,
        "config": cfg.source,
        "log_dir": str(cfg.log_dir),
        "service": service,
        "unit": unit_state(rid),
        "clock_offset": clock_offset(),
        "runs": runs(cfg.log_dir, rid),
    }


__all__ = ["clock_offset", "robot_status", "runs", "unit_state"]
