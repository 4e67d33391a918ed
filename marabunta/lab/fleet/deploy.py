"""``marabunta fleet deploy``: push the wheel, the installer and each robot's config and key, then
run deploy/install-robot.sh on every robot at once.

Per robot: its config is validated here first (a mistake names the file and key
before anything is sent); one ``rsync`` sends a bundle that mirrors the source
tree (``deploy/``, ``systemd/``, the wheel, optional wheelhouse, config, key with
mode 0600) to a staging folder on the robot; one ``ssh`` runs the installer with
``sudo -n`` and streams its steps as progress.  The installer is idempotent, so a
deploy is also an update.
"""

from __future__ import annotations

import logging
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

from marabunta import config
from marabunta.comms import labkey
from marabunta.errors import ConfigError, UsageError, UserError
from marabunta.lab.fleet import ssh
from marabunta.lab.fleet.inventory import Inventory, Robot
from marabunta.lab.fleet.runner import Outcome

log = logging.getLogger(__name__)

INSTALL_TIMEOUT = 1800.0  # s: a first install on a Pi (numpy, scipy) is slow
BUNDLE_FILES = ("deploy/install-robot.sh", "deploy/requirements-robot.txt", "README.md")
BUNDLE_DIRS = ("systemd",)


def source_tree() -> Path:
    """The checkout holding deploy/ and systemd/ (they are not part of the wheel)."""
    here = Path(__file__).resolve()
    for parent in here.parents:
        if (parent / "deploy" / "install-robot.sh").exists() and (parent / "systemd").is_dir():
            return parent
    raise UsageError(
        "fleet deploy needs a source checkout of marabunta (deploy/ and systemd/); "
        "run it from one, or pass --source DIR"
    )


def build_wheel(source: Path, out: Path) -> Path:
    """``pip wheel --no-deps`` of the checkout."""
    proc = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(out), str(source)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    if proc.returncode != 0:
        raise UsageError(f"cannot build the wheel from {source}: {proc.stderr.strip()[-300:]}")
    wheels = sorted(out.glob("marabunta-*.whl"))
    if not wheels:
        raise UsageError(f"pip built no marabunta wheel from {source}")
    return wheels[-1]


def check_robot_configs(inv: Inventory, robots: list[Robot]) -> None:
    """Validate every robot's config here, as the robot will (ConfigError: file and key)."""
    if not inv.key_path.exists():
        raise ConfigError(str(inv.path), "swarm.key", f"{inv.key_path}: key file not found")
    lab_public = _lab_public_key(inv)
    for r in robots:
        cfg = config.load(r.config_path)
        if cfg.swarm.lab_public_key is None or (
            labkey.parse_public_key(cfg.swarm.lab_public_key) != lab_public
        ):
            raise ConfigError(
                str(r.config_path),
                "swarm.lab_public_key",
                f"must be the public half of the inventory's lab key {inv.lab_key_path} "
                f"({labkey.public_text(lab_public)}), or the robot will refuse every command",
            )
        if cfg.robot.id != r.id:
            raise ConfigError(
                str(r.config_path),
                "robot.id",
                f"is {cfg.robot.id}, but the inventory's robot {r.id}",
            )
        if r.entry.role is not None and r.entry.role != cfg.robot.role:
            raise ConfigError(
                str(inv.path),
                f"robots.{r.id}.role",
                f"is {r.entry.role}, but {r.config_path} says {cfg.robot.role}",
            )


def _lab_public_key(inv: Inventory) -> bytes:
    try:
        return labkey.load_lab_key(inv.lab_key_path).public_key
    except UserError as err:
        raise ConfigError(str(inv.path), "swarm.lab_key", str(err)) from err


class Bundle:
    """The files every robot gets, staged once in a local folder."""

    def __init__(self, source: Path, wheel: Path, wheelhouse: Path | None, key: Path) -> None:
        self.dir = Path(tempfile.mkdtemp(prefix="marabunta-bundle-"))
        for f in BUNDLE_FILES:
            (self.dir / f).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source / f, self.dir / f)
        for d in BUNDLE_DIRS:
            shutil.copytree(source / d, self.dir / d)
        self.wheel = self.dir / wheel.name
        shutil.copy2(wheel, self.wheel)
        self.wheelhouse = wheelhouse
        self.key = self.dir / "swarm.key"
        shutil.copyfile(key, self.key)
        self.key.chmod(0o600)

    def close(self) -> None:
        shutil.rmtree(self.dir, ignore_errors=True)


def stage_dir(robot: Robot) -> str:
    """Where the bundle lands on the robot (relative paths are in the ssh user's home)."""
    if robot.prefix:
        return f"{robot.prefix}/var/tmp/marabunta-deploy"
    return f".marabunta-deploy/{robot.id}"


def deploy_one(
    robot: Robot, say: Callable[[str], None], *, inv: Inventory, bundle: Bundle
) -> Outcome:
    e = robot.entry
    stage = stage_dir(robot)
    t = ssh.remote(
        robot, ["mkdir", "-p", f"{stage}/wheels", f"{stage}/robot"], timeout=30 + e.connect_timeout
    )
    if not t.ok:
        return Outcome(
            robot.id, robot.label(), "unreachable" if t.unreachable else "failed", t.why()
        )
    say("sending the wheel, installer, config and key")
    sync = ssh.run(
        ssh.rsync_argv(
            robot, "-rlpt", "--partial", f"{bundle.dir}/", ssh.rsync_remote(robot, stage)
        ),
        timeout=600,
    )
    if not sync.ok:
        return Outcome(robot.id, robot.label(), "failed", f"rsync: {sync.why()}")
    sync = ssh.run(
        ssh.rsync_argv(robot, "-pt", "--chmod=F640", str(robot.config_path),
                       ssh.rsync_remote(robot, f"{stage}/robot/{robot.id}.yaml")),
        timeout=120,
    )  # fmt: skip
    if not sync.ok:
        return Outcome(robot.id, robot.label(), "failed", f"rsync config: {sync.why()}")
    if bundle.wheelhouse is not None:
        say(f"sending the wheelhouse {bundle.wheelhouse}")
        sync = ssh.run(
            ssh.rsync_argv(robot, "-rt", "--partial", f"{bundle.wheelhouse}/",
                           ssh.rsync_remote(robot, f"{stage}/wheels")),
            timeout=1800,
        )  # fmt: skip
        if not sync.ok:
            return Outcome(robot.id, robot.label(), "failed", f"rsync wheelhouse: {sync.why()}")
    cmd = [
        "bash", f"{stage}/deploy/install-robot.sh",
        "--id", str(robot.id),
        "--config", f"{stage}/robot/{robot.id}.yaml",
        "--key", f"{stage}/swarm.key",
        "--wheel", f"{stage}/{bundle.wheel.name}",
        "--python", e.python,
    ]  # fmt: skip
    if bundle.wheelhouse is not None:
        cmd += ["--wheelhouse", f"{stage}/wheels"]
    if robot.prefix:
        cmd += ["--root", robot.prefix]
    if inv.lab.chrony_server:
        cmd += ["--chrony-server", inv.lab.chrony_server]
    if e.rfcomm:
        cmd += ["--rfcomm", e.rfcomm]
    if e.sudo and e.user != "root":
        cmd = ["sudo", "-n", *cmd]
    lines: list[str] = []

    def line(text: str) -> None:
        lines.append(text)
        if text.startswith("install-robot: "):
            say(text.removeprefix("install-robot: ").removeprefix(f"[{robot.id}] "))

    res = ssh.remote(robot, cmd, timeout=INSTALL_TIMEOUT, on_line=line)
    if res.ok and any(ln.startswith("install-robot: ok:") for ln in lines):
        changed = next((ln for ln in lines if "changed" in ln), "")
        detail = changed.split("] ", 1)[-1] if changed else "installed"
        return Outcome(robot.id, robot.label(), "ok", detail)
    status = "unreachable" if res.rc == ssh.SSH_FAILED else "failed"
    return Outcome(robot.id, robot.label(), status, res.why())


__all__ = ["Bundle", "build_wheel", "check_robot_configs", "deploy_one", "source_tree"]
