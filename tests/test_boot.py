"""The robot's unit under a real systemd: a Debian bookworm booted with systemd-nspawn.

The container is a debootstrapped tree (built once per machine and cached, see
:data:`CACHE`), booted on a copy-on-write overlay so the cache stays clean.  Inside it
the test installs robots with deploy/install-robot.sh (offline, from a wheelhouse built
on this machine) and drives them with systemctl, as on a robot's computer: READY, the
watchdog's restart of a hung loop, the manifest on stop, no restart on a config mistake
(exit 2), a device that appears late, the sandbox (checked from inside the real unit, and
its firewall and device programs seen attached with bpftool), two robots hearing each
other, a whole fleet run over the container's real sshd, and a boot on a network that
never counts as online with no time server.

Two traps of systemd-nspawn, both silent: without ``--register=no --keep-unit`` it fails
on the system bus; without a unified cgroup hierarchy, ``CAP_BPF`` and ``bpf()`` the
unit starts but ``IPAddressDeny=`` and ``DevicePolicy=`` are not enforced (hence the
bpftool assertion).  Each phase's duration is printed (``-s``) and kept in the report.
"""

from __future__ import annotations

import fcntl
import json
import os
import shlex
import shutil
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import yaml

from marabunta.comms import keys
from marabunta.logs.jsonl import read_records

REPO = Path(__file__).resolve().parent.parent
CACHE = Path(os.environ.get("MARABUNTA_NSPAWN_CACHE", "/var/cache/marabunta/nspawn-bookworm"))
SUITE = "bookworm"
PACKAGES = ("systemd,systemd-sysv,dbus,python3,python3-venv,iproute2,procps,bluez,chrony,udev,"
            "openssh-server,rsync")  # fmt: skip
PATH = "/usr/sbin:/usr/bin:/sbin:/bin"
PORT = 47870  # the robots' udp port inside the container (its own network namespace)
GROUP = "239.255.93.7"
WATCHDOG_SEC = 10.0  # systemd/marabunta@.service

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(os.geteuid() != 0, reason="needs root: systemd-nspawn, overlayfs"),
]

TIMES: list[tuple[str, float]] = []


def phase(name: str, seconds: float) -> None:
    TIMES.append((name, seconds))
    print(f"boot test: {name}: {seconds:.1f} s", file=sys.stderr)


def wait_for(pred: Callable[[], object], timeout: float, what: str, step: float = 0.2) -> object:
    end = time.monotonic() + timeout
    while True:
        got = pred()
        if got:
            return got
        if time.monotonic() > end:
            raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")
        time.sleep(step)


def debian_mirror() -> str:
    """The mirror of this machine's apt sources that serves Debian's SUITE (one-line
    ``.list`` or deb822 ``.sources``; deb.debian.org if none does)."""
    apt = Path("/etc/apt")
    files = [apt / "sources.list", *sorted((apt / "sources.list.d").glob("*.list")),
             *sorted((apt / "sources.list.d").glob("*.sources"))]  # fmt: skip
    for src in files:
        try:
            text = src.read_text()
        except OSError:
            continue
        if src.suffix == ".sources":
            for stanza in text.split("\n\n"):
                fields = dict(
                    line.split(":", 1) for line in stanza.splitlines()
                    if ":" in line and not line.startswith("#")
                )  # fmt: skip
                if (
                    "deb" in fields.get("Types", "").split()
                    and SUITE in fields.get("Suites", "").split()
                    and "main" in fields.get("Components", "").split()
                ):
                    return fields["URIs"].split()[0]
            continue
        for line in text.splitlines():
            words = [w for w in line.split() if not w.startswith("[") and not w.endswith("]")]
            if words[:1] == ["deb"] and len(words) >= 4 and words[2] == SUITE and "main" in words:
                return words[1]
    return "http://deb.debian.org/debian"


def ensure_tree() -> Path:
    """The cached bootstrapped tree; debootstrapped now when this machine has none (one
    session at a time: a lock beside the cache)."""
    CACHE.parent.mkdir(parents=True, exist_ok=True)
    with open(CACHE.parent / f".{CACHE.name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        return _bootstrap()


def _bootstrap() -> Path:
    if (CACHE / "usr/lib/systemd/systemd").exists():
        return CACHE
    for tool in ("debootstrap", "systemd-nspawn", "bpftool"):
        assert shutil.which(tool), (
            f"{tool} is missing: apt-get install debootstrap systemd-container bpftool"
        )
    tmp = CACHE.with_name(CACHE.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    proc = subprocess.run(
        ["debootstrap", "--variant=minbase", f"--include={PACKAGES}", SUITE, str(tmp),
         debian_mirror()],
        capture_output=True, text=True, timeout=1500,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    tmp.rename(CACHE)
    phase("debootstrap (fresh tree)", time.monotonic() - t0)
    return CACHE


class Container:
    """A booted container on an overlay of the cached tree; commands run through nsenter."""

    def __init__(self, lower: Path, work: Path) -> None:
        self.work = work
        self.root = work / "root"
        for d in ("up", "w", "root"):
            (work / d).mkdir(parents=True, exist_ok=True)
        opts = f"lowerdir={lower},upperdir={work / 'up'},workdir={work / 'w'}"
        subprocess.run(["mount", "-t", "overlay", "overlay", "-o", opts, str(self.root)],
                       check=True)  # fmt: skip
        self.proc: subprocess.Popen | None = None
        self.leader = 0
        self.boots = 0

    def boot(self) -> float:
        """Boot; returns the seconds until systemd reported the system running."""
        t0 = time.monotonic()
        self.boots += 1
        env = {**os.environ, "SYSTEMD_NSPAWN_UNIFIED_HIERARCHY": "1"}
        self.log = open(self.work / f"nspawn-{self.boots}.log", "wb")  # noqa: SIM115
        self.proc = subprocess.Popen(
            ["systemd-nspawn", "-q", "-b", "-D", str(self.root), "--register=no", "--keep-unit",
             "--private-network", "--capability=CAP_BPF,CAP_PERFMON",
             "--system-call-filter=bpf", f"--machine=marabunta-boot-{os.getpid()}"],
            stdin=subprocess.DEVNULL, stdout=self.log, stderr=subprocess.STDOUT, env=env,
        )  # fmt: skip

        def leader() -> int:
            # nspawn's first child is for a moment its own outer child, still in this
            # machine's pid namespace: the leader is the child that is pid 1 of its own
            assert self.proc is not None and self.proc.poll() is None, self.console()
            kids = Path(f"/proc/{self.proc.pid}/task/{self.proc.pid}/children")
            for pid in kids.read_text().split() if kids.exists() else []:
                try:
                    status = Path(f"/proc/{pid}/status").read_text()
                except OSError:
                    continue
                nspid = next((ln.split()[1:] for ln in status.splitlines()
                              if ln.startswith("NSpid:")), [])  # fmt: skip
                if len(nspid) >= 2 and nspid[-1] == "1":
                    return int(pid)
            return 0

        self.leader = int(wait_for(leader, 60, "the container's init"))
        finished = ("running", "degraded", "maintenance", "stopping")
        state = wait_for(
            lambda: next((s for s in [self.sh("systemctl is-system-running --wait",
                                              check=False).stdout.strip()] if s in finished), ""),
            120, "systemd in the container",
        )  # fmt: skip
        assert state in ("running", "degraded"), (state, self.sh("systemctl --failed").stdout)
        return time.monotonic() - t0

    def console(self) -> str:
        return (self.work / f"nspawn-{self.boots}.log").read_text(errors="replace")[-3000:]

    def sh(
        self, cmd: str, *, check: bool = True, timeout: float = 120
    ) -> subprocess.CompletedProcess:
        """``cmd`` in bash inside the container (all its namespaces), a clean environment."""
        proc = subprocess.run(
            ["nsenter", "-t", str(self.leader), "-a", "env", "-i", f"PATH={PATH}", "LANG=C.UTF-8",
             "bash", "-c", cmd],
            capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL,
        )  # fmt: skip
        if check:
            assert proc.returncode == 0, (
                f"{cmd}: exit {proc.returncode}\n{proc.stdout}\n{proc.stderr}"
            )
        return proc

    def netns(self, *argv: str, timeout: float = 300) -> subprocess.CompletedProcess:
        """A program of this machine run in the container's network namespace only (the
        lab's side: its files, the container's loopback where the robots and sshd listen)."""
        env = dict(os.environ)
        env.pop("PYTHONWARNINGS", None)
        return subprocess.run(
            ["nsenter", "-t", str(self.leader), "-n", *argv],
            capture_output=True, text=True, timeout=timeout, env=env, stdin=subprocess.DEVNULL,
        )  # fmt: skip

    def show(self, unit: str, *props: str) -> dict[str, str]:
        out = self.sh(f"systemctl show {shlex.quote(unit)} -p {','.join(props)}").stdout
        return dict(line.split("=", 1) for line in out.splitlines() if "=" in line)

    def path(self, inside: str) -> Path:
        return self.root / inside.lstrip("/")

    def poweroff(self) -> None:
        if self.proc is None:
            return
        if self.proc.poll() is None:
            subprocess.run(["nsenter", "-t", str(self.leader), "-a", "systemctl", "poweroff"],
                           capture_output=True, timeout=30)  # fmt: skip
            try:
                self.proc.wait(60)
            except subprocess.TimeoutExpired:
                self.proc.terminate()
                try:
                    self.proc.wait(20)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
                    self.proc.wait()
        self.log.close()
        self.proc = None

    def remove(self) -> None:
        self.poweroff()
        subprocess.run(["umount", str(self.root)], check=False)
        shutil.rmtree(self.work, ignore_errors=True)


class Robots:
    """The container as a robot computer: the checkout, wheelhouse and key copied in."""

    def __init__(self, box: Container, wheel: Path, wheelhouse: Path, key: Path, lab: Path) -> None:
        self.box = box
        self.key = key
        self.lab_key = lab
        self.src = box.path("/root/marabunta")
        self.src.mkdir(parents=True)
        for part in ("deploy", "systemd"):
            shutil.copytree(REPO / part, self.src / part)
        shutil.copy2(REPO / "README.md", self.src / "README.md")
        shutil.copytree(wheelhouse, self.src / "wheels")
        shutil.copy2(wheel, self.src / "wheels" / wheel.name)
        shutil.copy2(key, self.src / "swarm.key")
        self.wheel = f"/root/marabunta/wheels/{wheel.name}"
        (self.src / "configs").mkdir()

    def install(
        self, rid: int, data: dict, *extra: str, check: bool = True
    ) -> subprocess.CompletedProcess:
        cfg = self.src / "configs" / f"robot-{rid}.yaml"
        cfg.write_text(yaml.safe_dump(data, sort_keys=False))
        return self.install_file(
            rid, f"/root/marabunta/configs/robot-{rid}.yaml", *extra, check=check
        )

    def install_file(
        self, rid: int, cfg: str, *extra: str, check: bool = True
    ) -> subprocess.CompletedProcess:
        cmd = ["bash", "/root/marabunta/deploy/install-robot.sh", "--id", str(rid), "--config", cfg,
               "--key", "/root/marabunta/swarm.key", "--wheel", self.wheel,
               "--wheelhouse", "/root/marabunta/wheels", *extra]  # fmt: skip
        return self.box.sh(shlex.join(cmd), check=check, timeout=900)

    def broadcast(self, *commands: str) -> None:
        """START/STOP from the lab (this machine's marabunta) on the container's loopback."""
        code = (
            "import sys, time\n"
            "from marabunta.comms import keys, labkey\n"
            "from marabunta.comms.codec import Command, CommandOp\n"
            "from marabunta.lab.fleet.command import broadcast\n"
            "cmds = [eval(c) for c in sys.argv[3:]]\n"
            "broadcast(cmds, key=keys.load_key(sys.argv[1]),"
            " signer=labkey.load_lab_key(sys.argv[2]), backend='udp', settings="
            f"{{'interface': '127.0.0.1', 'port': {PORT}, 'group': '{GROUP}', 'ttl': 1}})\n"
        )
        proc = self.box.netns(
            sys.executable, "-c", code, str(self.key), str(self.lab_key), *commands, timeout=60
        )
        assert proc.returncode == 0, proc.stderr


def shared_config(make_configs_dir: Path, rid: int) -> dict:
    """make_configs' robot ``rid`` on this test's port and one shared group (the fleet test
    runs make_configs' output unmodified)."""
    data = yaml.safe_load((make_configs_dir / f"robot-{rid}.yaml").read_text())
    data["comms"]["settings"] = {"interface": "127.0.0.1", "port": PORT, "group": GROUP, "ttl": 1}
    return data


@pytest.fixture(scope="module")
def configs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("configs")
    # the lab's command key pair, as the README says: marabunta keygen --lab lab.key
    lab = subprocess.run(
        [sys.executable, "-m", "marabunta", "keygen", "--lab", str(out / "lab.key")],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert lab.returncode == 0, lab.stderr
    proc = subprocess.run(
        [sys.executable, str(REPO / "tools/make_configs.py"), "--robots", "3", "--out", str(out),
         "--backend", "udp", "--interface", "127.0.0.1", "--lab-key", str(out / "lab.pub")],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    keys.generate_key(out / "swarm.key")
    return out


@pytest.fixture(scope="module")
def box(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Container]:
    t0 = time.monotonic()
    tree = ensure_tree()
    phase("tree ready", time.monotonic() - t0)
    work = Path(tempfile_dir()) / f"marabunta-boot-{os.getpid()}"
    shutil.rmtree(work, ignore_errors=True)
    c = Container(tree, work)
    try:
        phase("first boot", c.boot())
        yield c
    finally:
        c.remove()
        print("boot test phases: " + ", ".join(f"{n} {s:.1f} s" for n, s in TIMES), file=sys.stderr)


def tempfile_dir() -> str:
    """Beside the cache (same file system, not a tmpfs): the overlay's upper layer."""
    d = CACHE.parent / "runs"
    d.mkdir(parents=True, exist_ok=True)
    return str(d)


@pytest.fixture(scope="module")
def robots(box: Container, robot_wheel: Path, wheelhouse: Path, configs: Path) -> Robots:
    return Robots(box, robot_wheel, wheelhouse, configs / "swarm.key", configs / "lab.key")


def site_size(box: Container) -> int:
    out = box.sh("du -sb /opt/marabunta/venv/lib/python3*/site-packages | cut -f1").stdout
    return int(out.strip())


# -- the installer, READY, idempotence ------------------------------------------------------------
def test_installer_brings_the_unit_to_ready_and_a_second_run_leaves_it_alone(
    box: Container, robots: Robots, configs: Path
) -> None:
    t0 = time.monotonic()
    first = robots.install(1, shared_config(configs, 1))
    phase("first install (robot 1)", time.monotonic() - t0)
    assert "ok: robot 1 installed" in first.stdout, first.stdout
    st = box.show("marabunta@1.service", "ActiveState", "SubState", "StatusText", "MainPID",
                  "NRestarts")  # fmt: skip
    assert (st["ActiveState"], st["SubState"]) == ("active", "running"), st
    assert st["StatusText"].startswith("idle"), st  # READY=1 sent with the idle status
    status = json.loads(box.path("/var/log/marabunta/1/status.json").read_text())
    assert status["state"] == "idle" and status["pid"] == int(st["MainPID"])
    lean = site_size(box)
    assert not list(box.path("/opt/marabunta/venv/lib").glob("python3*/site-packages/scipy"))

    t0 = time.monotonic()
    again = robots.install(1, shared_config(configs, 1))
    second = time.monotonic() - t0
    phase("second install, nothing changed", second)
    assert "nothing changed" in again.stdout, again.stdout
    st2 = box.show("marabunta@1.service", "MainPID", "NRestarts", "ActiveEnterTimestampMonotonic")
    assert st2["MainPID"] == st["MainPID"] and st2["NRestarts"] == st["NRestarts"], (st, st2)
    assert second < 10, second

    # the filterpy localiser's robot: scipy and filterpy are installed for it only
    data = shared_config(configs, 2)
    data["body"] = {
        "backend": "ebot",
        "settings": {"emulate": True, "localiser": {"engine": "filterpy"}},
    }
    fat = robots.install(2, data, "--no-start")  # the emulated eBot's pty: not in the sandbox
    assert "installing scipy and filterpy" in fat.stdout, fat.stdout
    full = site_size(box)
    print(f"boot test: site-packages {lean / 1e6:.1f} MB lean, {full / 1e6:.1f} MB with filterpy",
          file=sys.stderr)  # fmt: skip
    back = robots.install(2, shared_config(configs, 2))
    assert "removing scipy and filterpy" in back.stdout, back.stdout
    assert site_size(box) == pytest.approx(lean, rel=0.05)
    assert full > lean + 50e6, (lean, full)


def test_an_update_never_restarts_a_robot_mid_run(
    box: Container, robots: Robots, configs: Path
) -> None:
    robots.install(1, shared_config(configs, 1))
    pid = box.show("marabunta@1.service", "MainPID")["MainPID"]
    run = f"mid{os.getpid() % 10000}"
    t_at = time.time() + 1.5
    robots.broadcast(f"Command(CommandOp.START, {run!r}, {int(t_at * 1e9)}, duration=60.0)")
    status = box.path("/var/log/marabunta/1/status.json")
    wait_for(lambda: json.loads(status.read_text())["state"] == "running", 30, "the run")
    changed = shared_config(configs, 1)
    changed["control"]["cruise_speed"] = 0.04
    proc = robots.install(1, changed, check=False)
    assert proc.returncode == 75, proc.stdout + proc.stderr
    assert "nothing was changed" in proc.stderr
    assert box.show("marabunta@1.service", "MainPID")["MainPID"] == pid
    cfg = box.path("/etc/marabunta/1.yaml").read_text()
    assert "cruise_speed: 0.04" not in cfg  # the old config is still in place
    robots.broadcast(f"Command(CommandOp.STOP, {run!r})")
    # with --wait-run the update waits for the run's end, then restarts
    done = robots.install(1, changed, "--wait-run", "60")
    assert "cruise_speed: 0.04" in box.path("/etc/marabunta/1.yaml").read_text()
    assert box.show("marabunta@1.service", "MainPID")["MainPID"] != pid, done.stdout
    robots.install(1, shared_config(configs, 1))


# -- the sandbox, from inside the real unit -------------------------------------------------------
PROBE = r"""
import json, os, socket, sys
out = {}
def attempt(name, fn):
    try:
        fn()
        out[name] = "ok"
    except OSError as err:
        out[name] = err.errno
def write(path):
    with open(path, "w") as f:
        f.write("x")
logs = os.environ["LOGS_DIRECTORY"]
attempt("write_logs", lambda: write(os.path.join(logs, "probe.txt")))
for p in ("/etc/marabunta/probe", "/opt/marabunta/probe", "/var/lib/probe", "/dev/shm/probe",
          "/root/probe", "/home/probe"):
    attempt("write " + p, lambda p=p: write(p))
attempt("netlink", lambda: socket.socket(socket.AF_NETLINK, socket.SOCK_RAW, 0).close())
def udp(addr):
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.sendto(b"x", (addr, 9))
    finally:
        s.close()
attempt("udp 127.0.0.1", lambda: udp("127.0.0.1"))
attempt("udp 192.168.1.1", lambda: udp("192.168.1.1"))
attempt("udp 8.8.8.8", lambda: udp("8.8.8.8"))
attempt("open /dev/net/tun", lambda: os.close(os.open("/dev/net/tun", os.O_RDWR)))
attempt("open /dev/null", lambda: os.close(os.open("/dev/null", os.O_RDWR)))
out["uid"] = os.getuid()
with open(os.path.join(logs, "probe.json"), "w") as f:
    json.dump(out, f)
"""


def test_the_real_units_sandbox_refuses_what_it_must(
    box: Container, robots: Robots, configs: Path
) -> None:
    robots.install(1, shared_config(configs, 1))
    # the service's firewall and device programs are attached to its cgroup (without a
    # unified hierarchy, CAP_BPF and bpf() the unit starts and none is)
    slice_dir = f"/proc/{box.leader}/root/sys/fs/cgroup/system.slice/system-marabunta.slice"
    cg = Path(slice_dir) / "marabunta@1.service"
    progs = subprocess.run(["bpftool", "cgroup", "show", str(cg)], capture_output=True, text=True,
                           timeout=30)  # fmt: skip
    assert progs.returncode == 0, progs.stderr
    attached = {line.split()[1] for line in progs.stdout.splitlines()[1:] if line.split()}
    assert {"cgroup_inet_ingress", "cgroup_inet_egress", "cgroup_device"} <= attached, progs.stdout
    # robot 9: the same unit file, its ExecStart replaced by the probe above
    box.path("/etc/marabunta/probe.py").write_text(PROBE)
    dropin = box.path("/etc/systemd/system/marabunta@9.service.d/90-probe.conf")
    dropin.parent.mkdir(parents=True, exist_ok=True)
    dropin.write_text(
        "[Service]\nType=oneshot\nRemainAfterExit=no\nExecStart=\n"
        "ExecStart=/opt/marabunta/venv/bin/python /etc/marabunta/probe.py\n"
    )
    # every address routed (through lo), so only the unit's firewall can refuse a send
    box.sh("ip route replace default dev lo")
    box.sh("systemctl daemon-reload && systemctl start marabunta@9.service")
    got = json.loads(box.path("/var/log/marabunta/9/probe.json").read_text())
    EPERM, EACCES, EROFS, ENOENT = 1, 13, 30, 2
    assert got["write_logs"] == "ok" and got["uid"] != 0, got
    for p in ("/etc/marabunta/probe", "/opt/marabunta/probe", "/var/lib/probe", "/dev/shm/probe",
              "/root/probe", "/home/probe"):  # fmt: skip
        assert got["write " + p] in (EACCES, EROFS, ENOENT, EPERM), (p, got)
    assert got["netlink"] in (EPERM, 97), got  # RestrictAddressFamilies: EAFNOSUPPORT (97)
    assert got["udp 127.0.0.1"] == "ok" and got["udp 192.168.1.1"] == "ok", got
    assert got["udp 8.8.8.8"] == EPERM, got  # IPAddressDeny=any: the egress program
    assert got["open /dev/net/tun"] == EPERM and got["open /dev/null"] == "ok", got
    assert not box.path("/etc/marabunta/probe").exists()


# -- the watchdog, the manifest on stop, two robots -----------------------------------------------
def ticks(path: Path) -> list[dict]:
    if not path.exists():
        return []
    try:
        return [r for r in read_records(path) if r["type"] == "tick"]
    except Exception:
        return []


def test_two_robots_hear_each_other_the_watchdog_restarts_a_hung_loop_and_stop_writes_the_manifest(
    box: Container, robots: Robots, configs: Path
) -> None:
    for rid in (1, 2):
        robots.install(rid, shared_config(configs, rid))
    run = f"pair{os.getpid() % 10000}"
    t_at = time.time() + 1.5
    robots.broadcast(f"Command(CommandOp.START, {run!r}, {int(t_at * 1e9)}, duration=120.0)")
    logs = {rid: box.path(f"/var/log/marabunta/{rid}/{run}/robot-{rid}.jsonl") for rid in (1, 2)}
    for rid, other in ((1, 2), (2, 1)):
        wait_for(lambda rid=rid, other=other: any(other in t["nbrs"] for t in ticks(logs[rid])),
                 30, f"robot {rid} hearing robot {other}")  # fmt: skip

    # a hung loop (SIGSTOP): no WATCHDOG=1 for WatchdogSec, then systemd kills and restarts it
    before = box.show("marabunta@1.service", "MainPID", "NRestarts")
    t0 = time.monotonic()
    box.sh(f"kill -STOP {before['MainPID']}")
    restarts = before["NRestarts"]
    wait_for(lambda: box.show("marabunta@1.service", "NRestarts")["NRestarts"] != restarts,
             WATCHDOG_SEC + 20, "the watchdog's restart")  # fmt: skip
    restarted_after = time.monotonic() - t0
    phase("SIGSTOP -> watchdog kill + RestartSec=3 -> restarted", restarted_after)
    # the last ping came up to half WatchdogSec before the SIGSTOP; then RestartSec=3
    assert WATCHDOG_SEC / 2 + 3 - 0.5 <= restarted_after <= WATCHDOG_SEC + 3 + 8, restarted_after
    journal = box.sh("journalctl -u marabunta@1 --no-pager -o cat").stdout
    assert "Watchdog timeout" in journal, journal[-2000:]
    wait_for(lambda: box.show("marabunta@1.service", "ActiveState")["ActiveState"] == "active", 60,
             "robot 1 active again")  # fmt: skip

    # systemctl stop mid-run: exit 0 within TimeoutStopSec, the run's manifest written
    t0 = time.monotonic()
    box.sh("systemctl stop marabunta@2.service")
    phase("systemctl stop mid-run", time.monotonic() - t0)
    st = box.show("marabunta@2.service", "Result", "ExecMainStatus", "ActiveState")
    assert st == {"Result": "success", "ExecMainStatus": "0", "ActiveState": "inactive"}, st
    manifest = json.loads(box.path(f"/var/log/marabunta/2/{run}/robot-2.manifest.json").read_text())
    assert manifest["robot_id"] == 2 and manifest["stop_reason"] == "SIGTERM", manifest
    box.sh("systemctl start marabunta@2.service")
    robots.broadcast(f"Command(CommandOp.STOP, {run!r})")


def test_a_config_mistake_exit_2_is_not_restarted(
    box: Container, robots: Robots, configs: Path
) -> None:
    data = shared_config(configs, 2)
    data["robot"] = {"id": 3, "role": "follower"}
    data["swarm"]["size"] = 4
    robots.install(3, data, "--no-start")
    # a hand edit the installer did not see: an odd k, a config mistake (exit 2)
    data["network"]["k"] = 3
    box.path("/etc/marabunta/3.yaml").write_text(yaml.safe_dump(data))
    box.sh("systemctl start marabunta@3.service", check=False)
    # failed at once (a restart would show as activating, auto-restart), and stays so past
    # RestartSec=3, when a restart would have come
    wait_for(lambda: box.show("marabunta@3.service", "ActiveState")["ActiveState"] == "failed",
             30, "robot 3's exit")  # fmt: skip
    time.sleep(3 + 2)
    st = box.show("marabunta@3.service", "ActiveState", "Result", "ExecMainStatus", "NRestarts")
    assert st == {"ActiveState": "failed", "Result": "exit-code", "ExecMainStatus": "2",
                  "NRestarts": "0"}, st  # fmt: skip


# -- a device that appears late -------------------------------------------------------------------
def test_a_robot_whose_ebot_appears_late_comes_up_by_itself(
    box: Container, robots: Robots, configs: Path
) -> None:
    late = 18.0  # beyond the 13 s after which 5 quick restarts used to fail the unit for good
    data = shared_config(configs, 2)
    data["robot"] = {"id": 4, "role": "follower"}
    data["swarm"]["size"] = 5
    data["body"] = {"backend": "ebot", "settings": {"port": "/dev/ebot4"}}
    # the emulated eBot is on a pty (char-pts): let this instance open it, nothing else
    dropin = box.path("/etc/systemd/system/marabunta@4.service.d/90-pty.conf")
    dropin.parent.mkdir(parents=True, exist_ok=True)
    dropin.write_text("[Service]\nDeviceAllow=char-pts rw\n")
    box.sh("rm -f /dev/ebot4; systemctl stop marabunta-ebot4-emulator.service 2>/dev/null || true")
    t0 = time.monotonic()
    # the installer's check cannot open the eBot: it says so, and starts the service anyway
    proc = robots.install(4, data)
    assert "not there yet" in proc.stdout, proc.stdout
    st = box.show("marabunta@4.service", "ActiveState", "StatusText")
    assert st["ActiveState"] == "active" and st["StatusText"].startswith("waiting"), st
    assert "/dev/ebot4" in st["StatusText"], st
    time.sleep(max(0.0, late - (time.monotonic() - t0)))
    st = box.show("marabunta@4.service", "ActiveState", "NRestarts", "StatusText")
    assert (st["ActiveState"], st["NRestarts"]) == ("active", "0"), st  # fed its watchdog
    assert (
        json.loads(box.path("/var/log/marabunta/4/status.json").read_text())["state"] == "waiting"
    )
    # the eBot appears (the emulated firmware on a pty linked at /dev/ebot4)
    box.sh(
        "systemd-run --unit=marabunta-ebot4-emulator /opt/marabunta/venv/bin/python -m "
        "marabunta.emulators.ebot --pty-link /dev/ebot4 --robot-id 4 --seed 4"
    )
    # as udev gives a serial device: group dialout, 0660 (the service's supplementary group)
    wait_for(lambda: box.sh("test -L /dev/ebot4", check=False).returncode == 0, 30, "the pty")
    box.sh('p=$(readlink -f /dev/ebot4) && chgrp dialout "$p" && chmod 0660 "$p"')
    t1 = time.monotonic()  # the device is there and usable
    wait_for(lambda: box.show("marabunta@4.service", "StatusText")["StatusText"].startswith("idle"),
             60, "robot 4 up once its eBot appeared")  # fmt: skip
    recovery = time.monotonic() - t1
    phase("late eBot: device appeared -> robot idle", recovery)
    assert recovery < 15, recovery
    assert box.show("marabunta@4.service", "NRestarts")["NRestarts"] == "0"
    box.sh("systemctl stop marabunta@4.service marabunta-ebot4-emulator.service; "
           "systemctl disable -q marabunta@4.service")  # fmt: skip


# -- the README's fleet recipe over the container's sshd, make_configs' output unmodified ---------
def test_fleet_deploy_start_collect_over_real_sshd_with_make_configs_output(
    box: Container,
    robots: Robots,
    configs: Path,
    robot_wheel: Path,
    wheelhouse: Path,
    tmp_path: Path,
) -> None:
    lab = tmp_path / "lab"
    lab.mkdir()
    shutil.copytree(configs, lab / "configs")
    ident = lab / "id_ed25519"
    subprocess.run(["ssh-keygen", "-q", "-t", "ed25519", "-N", "", "-f", str(ident)], check=True)
    ssh_dir = box.path("/root/.ssh")
    ssh_dir.mkdir(mode=0o700, exist_ok=True)
    (ssh_dir / "authorized_keys").write_text((lab / "id_ed25519.pub").read_text())
    os.chmod(ssh_dir / "authorized_keys", 0o600)
    box.sh("systemctl is-active ssh || systemctl start ssh")
    comms = yaml.safe_load((configs / "robot-0.yaml").read_text())["comms"]
    inv = lab / "fleet.yaml"
    inv.write_text(yaml.safe_dump({
        "swarm": {"key": "configs/swarm.key", "lab_key": "configs/lab.key", "comms": comms},
        "lab": {"wheelhouse": str(wheelhouse)},
        "defaults": {"user": "root", "key": str(ident), "known_hosts": str(lab / "known_hosts")},
        # three robots on this one computer: three loopback addresses of its one sshd
        "robots": {rid: {"host": f"127.0.0.{rid + 1}", "config": f"configs/robot-{rid}.yaml"}
                   for rid in range(3)},
    }))  # fmt: skip
    marabunta = [sys.executable, "-m", "marabunta", "fleet"]
    t0 = time.monotonic()
    dep = box.netns(*marabunta, "deploy", "--inventory", str(inv), "--wheel", str(robot_wheel),
                    timeout=900)  # fmt: skip
    phase("fleet deploy (3 robots)", time.monotonic() - t0)
    assert dep.returncode == 0 and "3/3 robots ok" in dep.stdout, dep.stdout + dep.stderr
    start = box.netns(*marabunta, "start", "--inventory", str(inv), "--run", "fleet1",
                      "--in", "3", "--duration", "8")  # fmt: skip
    assert start.returncode == 0 and "3/3 robots ok" in start.stdout, start.stdout + start.stderr
    wait_for(lambda: all(box.path(f"/var/log/marabunta/{r}/fleet1/robot-{r}.manifest.json").exists()
                         for r in range(3)), 60, "the three manifests")  # fmt: skip
    col = box.netns(*marabunta, "collect", "--inventory", str(inv), "--run", "fleet1",
                    "--out", str(lab / "collected"), "--no-plot")  # fmt: skip
    assert col.returncode == 0 and "3/3 robots ok" in col.stdout, col.stdout + col.stderr
    assert "H2/N = " in col.stdout and "problem:" not in col.stdout, col.stdout


# -- a boot with no online network and no time server ---------------------------------------------
def test_a_boot_on_a_network_never_online_without_time_server_starts_the_robot_promptly(
    box: Container, robots: Robots, configs: Path
) -> None:
    robots.install(1, shared_config(configs, 1))
    # systemd-networkd enabled with nothing to configure (a first boot): network-online never
    # comes; chronyd running (not allowed to set this clock) with no reachable server
    box.sh("systemctl enable -q systemd-networkd.service systemd-networkd-wait-online.service")
    d = box.path("/etc/systemd/system/chrony.service.d/90-test.conf")
    d.parent.mkdir(parents=True, exist_ok=True)
    d.write_text("[Unit]\nConditionCapability=\n[Service]\nExecStart=\n"
                 "ExecStart=!/usr/sbin/chronyd -x $DAEMON_OPTS\n")  # fmt: skip
    box.path("/etc/chrony/conf.d/marabunta.conf").write_text("server 192.0.2.1 iburst\n")
    box.poweroff()
    phase("second boot", box.boot())
    st = box.show("marabunta@1.service", "ActiveState", "ActiveEnterTimestampMonotonic")
    assert st["ActiveState"] == "active", st
    began = box.sh("systemctl show -p UserspaceTimestampMonotonic --value").stdout
    up = (int(st["ActiveEnterTimestampMonotonic"]) - int(began)) / 1e6  # since its systemd began
    phase("boot -> robot 1 active (no online network, no time server)", up)
    assert box.show("chrony.service", "ActiveState")["ActiveState"] == "active"
    journal = box.sh("journalctl -b -u marabunta-time-wait --no-pager -o cat").stdout
    assert "NOT synchronised" in journal, journal
    # the bounded 20 s wait, not 120 s (network-online) or 180 s (chrony-wait)
    assert up < 20 + 15, up

    # the installer pointing chrony at the lab: chrony restarted, the clock wait not re-armed
    t0 = time.monotonic()
    robots.install(1, shared_config(configs, 1), "--chrony-server", "192.0.2.1")
    took = time.monotonic() - t0
    phase("install with --chrony-server (no time server)", took)
    assert took < 15, took  # chrony-wait (which the old installer enabled) held it 180 s
    journal = box.sh("journalctl -b -u marabunta-time-wait --no-pager -o cat").stdout
    assert journal.count("NOT synchronised") == 1, journal
    assert box.show("marabunta@1.service", "ActiveState")["ActiveState"] == "active"
