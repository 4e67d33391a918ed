"""Start-up through the real CLI: check agrees with run, exit statuses, keys, no abbreviations.

* ``marabunta check`` refuses exactly what ``marabunta run`` refuses at start-up, with
  the same exit status and the same ``FILE: KEY:`` (a config that passes check and
  then fails at run is a bug): both run over one set of configs, good and bad.
* A start-up failure a restart may fix (port in use, interface address not there)
  exits 75; one it cannot fix exits 2.  Real UDP sockets on loopback.
* Key files: keygen writes 0600 whatever the umask; a key its group or others can
  read is refused with the fix (``chmod 600``); a missing key hints at keygen.
* Options are never abbreviated, in the top-level parser or a subcommand's.
"""

from __future__ import annotations

import ast
import os
import socket
import stat
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml
from conftest import base_config, run_cli, run_python

from marabunta import config
from marabunta.comms import keys
from marabunta.errors import EXIT_RETRY, EXIT_USER
from marabunta.logs.jsonl import read_records
from marabunta.logs.segments import find_logs


@pytest.fixture
def held_port() -> Iterator[int]:
    """A loopback UDP port held by this test (no SO_REUSEADDR), so a robot cannot bind it."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    try:
        yield sock.getsockname()[1]
    finally:
        sock.close()


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def unicast(port: int, interface: str = "127.0.0.1") -> dict[str, Any]:
    """A unicast udp section whose only peer is on loopback: nothing leaves the host."""
    peer = f"127.0.0.1:{free_port()}"
    settings = {"mode": "unicast", "interface": interface, "port": port, "peers": [peer]}
    return {"backend": "udp", "settings": settings}


def _write(folder: Path, data: dict[str, Any]) -> Path:
    if not (folder / "swarm.key").exists():
        keys.generate_key(folder / "swarm.key")
    path = folder / "robot.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


# Each builds a config in a folder; what check and run must agree on is measured, not given.
CONFIGS: dict[str, Callable[[Path], Path]] = {
    "valid-virtual": lambda f: _write(f, base_config(3)),
    "valid-udp-unicast": lambda f: _write(f, base_config(3, comms=unicast(free_port()))),
    "valid-udp-multicast": lambda f: _write(
        f, base_config(3, comms={"backend": "udp", "settings": {"port": free_port()}})
    ),
    "valid-log-dir-to-create": lambda f: _write(f, base_config(3, log={"dir": "a/b/c"})),
    "log-dir-is-a-file": lambda f: (
        (f / "blocker").write_text("x"),
        _write(f, base_config(3, log={"dir": "blocker"})),
    )[1],
    "log-dir-under-a-file": lambda f: (
        (f / "blocker").write_text("x"),
        _write(f, base_config(3, log={"dir": "blocker/logs"})),
    )[1],
    "key-missing": lambda f: _write(f, base_config(3, swarm={"size": 11, "key_file": "no.key"})),
    "key-group-readable": lambda f: (
        _write(f, base_config(3)),
        (f / "swarm.key").chmod(0o640),
    )[0],
    "key-fifo": lambda f: (
        os.mkfifo(f / "fifo.key"),
        _write(f, base_config(3, swarm={"size": 11, "key_file": "fifo.key"})),
    )[1],
    "interface-not-here": lambda f: _write(
        f, base_config(3, comms=unicast(free_port(), "192.0.2.1"))
    ),
    "bad-value": lambda f: _write(f, base_config(3, network={"kind": "ring", "k": 3})),
}


def _status(proc: subprocess.CompletedProcess) -> tuple[int, str]:
    """Exit status and the ``FILE: KEY`` the error names (everything before the message)."""
    if proc.returncode == 0:
        return 0, ""
    lines = proc.stderr.splitlines()
    assert len(lines) == 1, proc.stderr
    # "marabunta: error: FILE: KEY: message" or, exit 75, "marabunta: FILE: KEY: message"
    head = lines[0].removeprefix("marabunta: ").removeprefix("error: ")
    file, key = head.split(": ")[:2]
    return proc.returncode, f"{file}: {key}"


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_check_and_run_agree(tmp_path: Path, name: str) -> None:
    path = CONFIGS[name](tmp_path)
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    check = run_cli("check", "--config", str(path), cwd=tmp_path, timeout=60)
    assert "Traceback" not in check.stderr
    after = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    assert after == before, "check left files behind"
    run = run_cli("run", "--config", str(path), "--duration", "0.5", "--speedup", "5", cwd=tmp_path)
    assert "Traceback" not in run.stderr
    assert _status(check) == _status(run), (check.stderr, run.stderr)
    if name.startswith("valid"):
        assert check.returncode == 0 and "ok: robot 3" in check.stdout
        # one log (its segments gzipped after the clean stop), read back whole
        logs = find_logs(config.load(path).log_dir)
        assert [p.name for p in logs] == ["robot-3.jsonl"]
        records = list(read_records(logs[0]))
        assert records[0]["type"] == "header" and records[-1]["type"] == "footer"
    else:
        assert check.returncode in (EXIT_USER, EXIT_RETRY)


def test_the_agreement_set_covers_both_failure_statuses(tmp_path: Path) -> None:
    """The set above holds configs that fail with 2 and with 75, each naming its key."""
    seen = {}
    for name in ("log-dir-is-a-file", "key-fifo", "interface-not-here"):
        folder = tmp_path / name
        folder.mkdir()
        proc = run_cli("check", "--config", str(CONFIGS[name](folder)), cwd=folder, timeout=60)
        seen[name] = _status(proc)
    assert seen["log-dir-is-a-file"][0] == EXIT_USER
    assert seen["log-dir-is-a-file"][1].endswith(": log.dir")
    assert seen["key-fifo"] == (
        EXIT_USER,
        f"{tmp_path / 'key-fifo' / 'robot.yaml'}: swarm.key_file",
    )
    assert seen["interface-not-here"][0] == EXIT_RETRY
    assert seen["interface-not-here"][1].endswith(": comms.settings.interface")


@pytest.mark.parametrize("command", ["check", "run"])
def test_port_in_use_exits_75_naming_the_key(tmp_path: Path, held_port: int, command: str):
    path = _write(tmp_path, base_config(3, comms=unicast(held_port)))
    extra = ("--duration", "0.5") if command == "run" else ()
    proc = run_cli(command, "--config", str(path), *extra, cwd=tmp_path, timeout=60)
    assert proc.returncode == EXIT_RETRY == 75, proc.stderr
    lines = proc.stderr.splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr
    assert lines[0].startswith(f"marabunta: {path}: comms.settings.port: ")
    assert f"cannot open port {held_port} on 127.0.0.1: Address already in use" in lines[0]
    assert not (tmp_path / "logs").exists()


def test_port_in_use_is_retryable_then_succeeds(tmp_path: Path) -> None:
    """What exit 75 promises: the same command succeeds once the port is free again."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    path = _write(tmp_path, base_config(3, comms=unicast(port)))
    assert run_cli("check", "--config", str(path), cwd=tmp_path).returncode == EXIT_RETRY
    sock.close()
    proc = run_cli("check", "--config", str(path), cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr


def test_systemd_unit_restarts_on_75_and_not_on_2() -> None:
    unit = (Path(__file__).resolve().parent.parent / "systemd" / "marabunta@.service").read_text()
    lines = {
        line.split("=", 1)[0]: line.split("=", 1)[1] for line in unit.splitlines() if "=" in line
    }
    assert lines["Restart"] == "on-failure"  # 75 is a failure: restarted
    assert lines["RestartPreventExitStatus"].split() == [str(EXIT_USER)]


def test_exit_statuses_are_documented() -> None:
    proc = run_cli("run", "--help")
    assert proc.returncode == 0
    for status, words in ((0, "ended as asked"), (2, "restart cannot fix"), (75, "port")):
        assert any(
            line.strip().startswith(str(status)) and words in line
            for line in proc.stdout.splitlines()
        ), proc.stdout
    readme = (Path(__file__).resolve().parent.parent / "README.md").read_text()
    section = readme.split("### Exit statuses", 1)[1].split("\n#", 1)[0]
    for status in ("0", "1", "2", "75", "130"):
        assert f"| {status} |" in section


# -- key files through the CLI ------------------------------------------------------------


def test_keygen_writes_0600_whatever_the_umask(tmp_path: Path) -> None:
    env = dict(os.environ)
    for name, extra in (("new.key", ()), ("old.key", ("--force",))):
        target = tmp_path / name
        if extra:
            target.write_text("old")
            target.chmod(0o666)
        proc = subprocess.run(
            [sys.executable, "-m", "marabunta", "keygen", str(target), *extra],
            capture_output=True,
            text=True,
            timeout=60,
            env=env,
            preexec_fn=lambda: os.umask(0),
        )
        assert proc.returncode == 0, proc.stderr
        assert stat.S_IMODE(target.stat().st_mode) == 0o600
        assert len(keys.load_key(target)) == keys.KEY_SIZE


@pytest.mark.parametrize("mode", [0o644, 0o640, 0o660, 0o604])
def test_key_readable_by_others_is_refused_with_the_fix(tmp_path: Path, mode: int) -> None:
    path = _write(tmp_path, base_config(3))
    key = tmp_path / "swarm.key"
    key.chmod(mode)
    proc = run_cli("check", "--config", str(path), cwd=tmp_path)
    assert proc.returncode == 2
    assert proc.stderr.splitlines() == [
        f"marabunta: error: {path}: swarm.key_file: {key}: key file is accessible by group or "
        f"others (mode 0{mode:o}); a swarm key must be private: run chmod 600 {key}"
    ]
    key.chmod(0o600)  # the fix the message gives works
    assert run_cli("check", "--config", str(path), cwd=tmp_path).returncode == 0


def test_check_on_a_shipped_example_hints_at_keygen(tmp_path: Path) -> None:
    examples = Path(config.__file__).parent / "examples"
    for name in ("follower.yaml", "leader.yaml"):
        copy = tmp_path / name  # a copy: the hint's command must not write into the package
        copy.write_text((examples / name).read_text())
        proc = run_cli("check", "--config", str(copy), cwd=tmp_path)
        key = tmp_path / "swarm.key"
        assert proc.returncode == 2
        assert proc.stderr.splitlines() == [
            f"marabunta: error: {copy}: swarm.key_file: {key}: key file not found; "
            f"create one with: marabunta keygen {key}"
        ]
    assert run_cli("keygen", str(tmp_path / "swarm.key")).returncode == 0  # the hint, followed
    for name in ("follower.yaml", "leader.yaml"):
        proc = run_cli("check", "--config", str(tmp_path / name), cwd=tmp_path)
        assert proc.returncode == 0, proc.stderr


# -- no prefix matching of options ----------------------------------------------------------


@pytest.mark.parametrize(
    ("args", "complaint"),
    [
        (("swarm", "--robot", "5"), "unrecognized arguments: --robot 5"),
        (("swarm", "--robots", "5", "--freq", "0.1"), "unrecognized arguments: --freq 0.1"),
        (("--verb", "check", "--config", "x.yaml"), "unrecognized arguments: --verb"),
        (("--vers",), "required: COMMAND"),  # --version would have exited 0
        (("check", "--conf", "x.yaml"), "the following arguments are required: --config"),
        (("keygen", "k.key", "--forc"), "unrecognized arguments: --forc"),
        (
            ("theory", "response", "--mod", "ring", "--n", "10", "--k", "2", "--omega", "0.1"),
            "unrecognized arguments: --mod ring",
        ),
    ],
)
def test_options_are_never_abbreviated(tmp_path: Path, args: tuple[str, ...], complaint: str):
    proc = run_cli(*args, cwd=tmp_path, timeout=60)
    assert proc.returncode == 2
    lines = proc.stderr.splitlines()
    assert len(lines) == 1 and complaint in lines[0], proc.stderr
    assert list(tmp_path.iterdir()) == []  # nothing ran: no key, no swarm folder


def test_full_option_names_still_work(tmp_path: Path) -> None:
    """The same parsers accept the spelled-out options (the test above is not vacuous)."""
    assert run_cli("-v", "--version").returncode == 0
    assert run_cli("keygen", str(tmp_path / "k.key"), "--force").returncode == 0


# -- a swarm robot says "ready" once its libraries are loaded ---------------------------------

PRELOAD_CASES = {
    # (comms, body) -> the module that opening them imports, and one it must not
    "sim": ({}, {"backend": "sim", "settings": {"seed": 3}}, None, "scipy"),
    "ebot-filterpy": (
        {},
        {"backend": "ebot", "settings": {"emulate": True, "localiser": {"engine": "filterpy"}}},
        "scipy",
        None,
    ),
    "ebot-structured": ({}, {"backend": "ebot", "settings": {"emulate": True}}, None, "scipy"),
    "xbee": (
        {"backend": "xbee", "settings": {"port": "/dev/null"}},
        {"backend": "sim", "settings": {"seed": 3}},
        "digi.xbee.devices",
        None,
    ),
}


@pytest.mark.parametrize("case", sorted(PRELOAD_CASES))
def test_preload_imports_what_opening_the_parts_will(write_config, case: str) -> None:
    comms, body, loaded, absent = PRELOAD_CASES[case]
    over = {"body": body} | ({"comms": comms} if comms else {})
    path = write_config(base_config(**over))
    code = (
        "import sys\n"
        "from marabunta import config\n"
        "from marabunta.runtime.startup import preload_parts\n"
        f"cfg = config.load({str(path)!r})\n"
        "before = set(sys.modules)\n"
        "preload_parts(cfg)\n"
        "print(sorted(set(sys.modules) - before))\n"
    )
    proc = run_python(code)
    assert proc.returncode == 0, proc.stderr
    new = ast.literal_eval(proc.stdout)  # a printed list of module names
    if loaded is not None:
        assert loaded in new
    if absent is not None:
        assert not [m for m in new if m == absent or m.startswith(absent + ".")]


def _mapped(pid: int, fragment: str) -> bool:
    """Whether process ``pid`` has a file whose path holds ``fragment`` mapped (a loaded
    C extension shows there, whatever the process's own bookkeeping says)."""
    return fragment in Path(f"/proc/{pid}/maps").read_text()


@pytest.mark.parametrize("engine", ["filterpy", "structured"])
def test_a_swarm_robot_says_ready_only_once_its_libraries_are_loaded(
    write_config, tmp_path: Path, engine: str
) -> None:
    # the launcher sets the clock origin a short lead after the last "ready": a robot
    # that imported filterpy and scipy only after it began whole seconds late, and an
    # 11-robot eBot swarm measured its own start-up transient (H²/N 0.53 for 0.98)
    settings = {"emulate": True, "localiser": {"engine": engine}}
    path = write_config(base_config(body={"backend": "ebot", "settings": settings}))
    cmd = [sys.executable, "-m", "marabunta", "run", "--config", str(path)]
    cmd += ["--run-id", "ready-test", "--duration", "2", "--speedup", "5", "--start-from-stdin"]
    proc = subprocess.Popen(
        cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=tmp_path
    )
    try:
        assert proc.stdout is not None and proc.stdin is not None
        assert proc.stdout.readline().strip() == b"ready"
        # filterpy's engine pulls in scipy's compiled linear algebra; the structured one
        # needs neither, and must not pay for it
        assert _mapped(proc.pid, "/scipy/") is (engine == "filterpy")
        # a lead that covers opening the body (spawning its emulator, the handshake, the
        # gyro's stationary samples) even on a loaded machine
        origin = time.time() + 3.0
        _out, err = proc.communicate(f"{origin!r}\n".encode(), timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err.decode()
    (log,) = find_logs(tmp_path / "logs")
    ticks = [r for r in read_records(log) if r["type"] == "tick"]
    # t_wall runs x5 from the origin: the robot ticks from the origin, not before it
    # and within a few control periods (0.1 s each) of clock time after it
    assert ticks and 0.0 <= ticks[0]["t_wall"] - origin < 1.0, ticks[:1]
