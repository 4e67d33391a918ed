"""Helpers for tests that install marabunta as on a robot: the wheel, an offline wheelhouse of its
dependencies for the robot's interpreter, and the unit's sandbox rebuilt from the unit file.

The robot's interpreter is the system's /usr/bin/python3, as on a robot: a service running as
an unprivileged user with ProtectHome= cannot use an interpreter under /root or /home.
"""

from __future__ import annotations

import configparser
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
ROBOT_PYTHON = "/usr/bin/python3"


def _cache_dir() -> Path:
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "marabunta-tests"


@pytest.fixture(scope="session")
def robot_wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    proc = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(out), str(REPO)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    (wheel,) = out.glob("marabunta-*.whl")
    return wheel


@pytest.fixture(scope="session")
def wheelhouse(robot_wheel: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The wheel's dependencies for the robot's interpreter (downloaded once per machine)."""
    assert Path(ROBOT_PYTHON).exists(), f"{ROBOT_PYTHON} is needed (apt-get install python3-venv)"
    tag = subprocess.run(
        [ROBOT_PYTHON, "-c", "import sys; print(f'cp{sys.version_info[0]}{sys.version_info[1]}')"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    house = _cache_dir() / f"wheelhouse-{tag}"
    house.mkdir(parents=True, exist_ok=True)
    venv = tmp_path_factory.mktemp("dl") / "venv"
    subprocess.run([ROBOT_PYTHON, "-m", "venv", str(venv)], check=True, timeout=300)
    pip = [str(venv / "bin" / "python"), "-m", "pip", "download", "-q", "-d", str(house)]
    req = ["-r", str(REPO / "deploy" / "requirements-robot.txt")]
    offline = subprocess.run(
        [*pip, "--no-index", "--find-links", str(house), *req, str(robot_wheel)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    if offline.returncode != 0:
        online = subprocess.run(
            [*pip, *req, str(robot_wheel)], capture_output=True, text=True, timeout=1200
        )
        assert online.returncode == 0, online.stderr
    # the filterpy localiser's extra: only for a config naming that engine (filterpy
    # without the matplotlib it declares but never imports)
    for extra in (["scipy>=1.10"], ["--no-deps", "filterpy>=1.4"]):
        got = subprocess.run(
            [*pip, "--no-index", "--find-links", str(house), *extra],
            capture_output=True,
            text=True,
            timeout=600,
        )
        if got.returncode != 0:
            got = subprocess.run([*pip, *extra], capture_output=True, text=True, timeout=1200)
            assert got.returncode == 0, got.stderr
    for stale in house.glob("marabunta-*.whl"):
        stale.unlink()
    return house


@pytest.fixture
def stage_root():
    """make() -> a fresh folder the service user can traverse, outside /tmp and /var/tmp (the
    unit's PrivateTmp hides both, and pytest's tmp is 0700 root); removed after the test."""
    import tempfile

    made: list[Path] = []
    parent = Path("/var/lib/marabunta-tests")

    def make() -> Path:
        parent.mkdir(mode=0o755, exist_ok=True)
        root = Path(tempfile.mkdtemp(prefix="robot-", dir=parent))
        root.chmod(0o755)
        made.append(root)
        return root

    yield make
    for root in made:
        shutil.rmtree(root, ignore_errors=True)


def install(root: Path, rid: int, config: Path, key: Path, wheel: Path, house: Path, *extra: str):
    return subprocess.run(
        [
            "bash",
            str(REPO / "deploy" / "install-robot.sh"),
            "--root",
            str(root),
            "--id",
            str(rid),
            "--config",
            str(config),
            "--key",
            str(key),
            "--wheel",
            str(wheel),
            "--wheelhouse",
            str(house),
            "--python",
            ROBOT_PYTHON,
            *extra,
        ],
        capture_output=True,
        text=True,
        timeout=900,
        stdin=subprocess.DEVNULL,
    )


def read_unit(path: Path, section: str = "Service") -> dict[str, list[str]]:
    """One section of a unit ([Service]), every value of repeated keys kept in order."""
    cp = configparser.ConfigParser(strict=False, interpolation=None, dict_type=_MultiDict)
    cp.optionxform = str  # type: ignore[assignment,method-assign]
    cp.read_string(path.read_text())
    return {k: v.split("\n") for k, v in cp[section].items()}


class _MultiDict(dict):
    def __setitem__(self, key, value):  # type: ignore[no-untyped-def]
        if isinstance(value, list) and key in self:
            self[key].extend(value)
            return
        super().__setitem__(key, value)


def passwd_entry(root: Path, name: str) -> tuple[int, int]:
    for line in (root / "etc" / "passwd").read_text().splitlines():
        fields = line.split(":")
        if fields[0] == name:
            return int(fields[2]), int(fields[3])
    raise AssertionError(f"no user {name} in {root}/etc/passwd")


def group_id(root: Path, name: str) -> int:
    for line in (root / "etc" / "group").read_text().splitlines():
        fields = line.split(":")
        if fields[0] == name:
            return int(fields[2])
    raise AssertionError(f"no group {name} in {root}/etc/group")


def unit_sandbox(root: Path, instance: int, env: dict[str, str]) -> tuple[list[str], Path]:
    """The command systemd would run for marabunta@<instance>, staged under ``root``, inside
    the unit's sandbox rebuilt with bubblewrap, as the unit's user.  Returns (argv, logs dir).

    Granted, as the unit says: the whole file system read-only (ProtectSystem=strict), no
    /home, /root, /run/user (ProtectHome), private /tmp and /var/tmp (PrivateTmp), a minimal /dev
    (DevicePolicy=closed), LogsDirectory= read-write; User=, Group=, SupplementaryGroups=;
    no capabilities (CapabilityBoundingSet=), NoNewPrivileges=; Environment= and
    $LOGS_DIRECTORY.  Nothing else is writable.
    """
    assert shutil.which("bwrap"), "bubblewrap is needed (apt-get install bubblewrap)"
    unit = read_unit(root / "etc/systemd/system/marabunta@.service")

    def one(key: str) -> str:
        (value,) = unit[key]
        return value.replace("%i", str(instance))

    argv = one("ExecStart").split()
    staged = [str(root) + a if a.startswith(("/opt/marabunta", "/etc/marabunta")) else a
              for a in argv]  # fmt: skip
    logs = root / "var/log" / one("LogsDirectory")
    assert one("ProtectSystem") == "strict" and one("ProtectHome") == "yes"
    assert one("PrivateTmp") == "yes" and one("DevicePolicy") == "closed"
    assert one("CapabilityBoundingSet") == "" and one("NoNewPrivileges") == "yes"
    assert "ReadWritePaths" not in unit  # the logs folder is the only writable path
    uid, gid = passwd_entry(root, one("User"))
    assert group_id(root, one("Group")) == gid
    groups = [gid] + [group_id(root, g) for g in one("SupplementaryGroups").split()]
    unit_env = dict(kv.split("=", 1) for v in unit.get("Environment", []) for kv in v.split())
    bwrap = [
        "bwrap",
        "--ro-bind", "/", "/",
        "--dev", "/dev",
        "--proc", "/proc",
        "--tmpfs", "/tmp",
        "--tmpfs", "/var/tmp",
        *(a for d in ("/home", "/root", "/run/user") if Path(d).is_dir() for a in ("--tmpfs", d)),
        "--bind", str(logs), str(logs),
        "--unshare-ipc",
        "--die-with-parent",  # lost at setpriv's change of user: see kill_sandboxed
        "--chdir", "/",
        "--",
        "setpriv",
        f"--reuid={uid}",
        f"--regid={gid}",
        "--groups=" + ",".join(map(str, groups)),
        "--inh-caps=-all",
        "--bounding-set=-all",
        "--no-new-privs",
        "env", "-i", "PATH=/usr/bin:/bin",
        *(f"{k}={v}" for k, v in {**unit_env, "LOGS_DIRECTORY": str(logs), **env}.items()),
        *staged,
    ]  # fmt: skip
    return bwrap, logs


def sandboxed_pid(bwrap_pid: int, timeout: float = 30.0) -> int:
    """The pid of the command bwrap started: systemd signals the service itself, and SIGTERM
    to bwrap would kill the service without its clean shutdown."""
    import time

    end = time.monotonic() + timeout
    pid = bwrap_pid
    while time.monotonic() < end:
        path = Path(f"/proc/{pid}/task/{pid}/children")
        kids = path.read_text().split() if path.exists() else []
        if kids:
            pid = int(kids[0])
            exe = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")[0]
            if not exe.endswith(b"bwrap"):
                return pid
            continue
        time.sleep(0.02)
    raise AssertionError("bwrap started no child")


def kill_sandboxed(proc: subprocess.Popen) -> None:
    """SIGKILL a sandboxed service and its bwrap (cleanup after a failed test)."""
    import contextlib

    if proc.poll() is None:
        with contextlib.suppress(AssertionError, ProcessLookupError, FileNotFoundError):
            os.kill(sandboxed_pid(proc.pid, timeout=2), 9)
        proc.kill()
    proc.wait()
