"""``marabunta swarm --hosts``: one mock swarm across three machines, each a network
namespace running its own real sshd, joined by veth pairs to a bridge in a fourth
namespace, the launcher's (the lab laptop).

The namespaces, bridge and documentation-range addresses (192.0.2.0/24, RFC 5737) are
this module's own; nothing leaves the machine.  The hosts share this machine's file
system, so each is given its own run folder (``dir:``): what reaches the launcher's
output folder came back over rsync.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml
from conftest import run_cli, wait_for
from sshd_robots import SSHD, Lab

from marabunta.errors import ConfigError
from marabunta.lab.analysis.experiment import load_run
from marabunta.lab.swarm.hosts import load_hosts
from marabunta.logs.manifest import verify

pytestmark = pytest.mark.slow

NET = "192.0.2"
LAB_ADDR = f"{NET}.254"
SILENT_ADDR = f"{NET}.9"  # on the LAN, and nobody answers
#: the swarm of test_lan's multi-host test: 12 robots on a ring of 4, 14 s of clock at x5
SWARM = ["--robots", "12", "--k", "4", "--frequency", "0.05", "--periods", "1"]
SWARM += ["--settle", "4", "--speedup", "5", "--seed", "3", "--start", "aligned"]

needs_root = pytest.mark.skipif(os.geteuid() != 0, reason="needs root: netns, veth, sshd")


def sh(*cmd: str) -> None:
    subprocess.run(cmd, check=True, capture_output=True, timeout=30)


@dataclass
class NsHost:
    name: str
    ns: str
    addr: str
    dir: Path  # its run folder (dir: in the hosts file)
    sshd: subprocess.Popen


@dataclass
class Lan:
    lab_ns: str
    hosts: list[NsHost]
    lab: Lab  # the user key and known_hosts

    def hosts_file(self, path: Path, **over: dict) -> Path:
        """A hosts file for h1..h3 (h2 with two workers), each run folder under ``path``'s."""
        entries = {
            h.name: {"host": h.addr, "workers": 2 if h.name == "h2" else 1, "dir": str(h.dir)}
            for h in self.hosts
        }
        for name, entry in over.items():
            entries[name] = {**entries.get(name, {}), **entry}
        data = {"defaults": self.lab.defaults(), "hosts": entries}
        path.write_text(yaml.safe_dump(data, sort_keys=False))
        return path

    def swarm(self, *args: str, timeout: float = 120) -> subprocess.CompletedProcess:
        return subprocess.run(
            self.swarm_argv(*args), capture_output=True, text=True, timeout=timeout
        )

    def swarm_argv(self, *args: str) -> list[str]:
        """``marabunta swarm ARGS`` as the user types it, on the lab laptop."""
        ns = ["ip", "netns", "exec", self.lab_ns]
        return [*ns, sys.executable, "-m", "marabunta", "swarm", *args]


def workers_left(*folders: Path) -> list[str]:
    """Command lines of live processes started from any of ``folders`` (every host's runs)."""
    found = []
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
            state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if state != "Z" and any(str(f) in cmd for f in folders) and "marabunta" in cmd:
            found.append(f"{pid}: {cmd}")
    return found


def start_sshd(lab: Lab, ns: str, addr: str, d: Path) -> subprocess.Popen:
    """sshd in namespace ``ns`` on ``addr``:22, with its own host key (in known_hosts)."""
    d.mkdir(parents=True)
    host_key = d / "host_ed25519"
    sh("ssh-keygen", "-q", "-t", "ed25519", "-N", "", "-f", str(host_key))
    (d / "authorized_keys").write_text(lab.key.with_suffix(".pub").read_text())
    (d / "sshd_config").write_text(
        f"Port 22\nListenAddress {addr}\nHostKey {host_key}\nPidFile {d}/sshd.pid\n"
        f"AuthorizedKeysFile {d}/authorized_keys\nPubkeyAuthentication yes\n"
        "PasswordAuthentication no\nKbdInteractiveAuthentication no\n"
        "PermitRootLogin prohibit-password\nUsePAM no\nStrictModes no\nX11Forwarding no\n"
        "AllowTcpForwarding no\nPrintMotd no\nLogLevel ERROR\nMaxStartups 50\nMaxSessions 50\n"
    )
    Path("/run/sshd").mkdir(mode=0o755, exist_ok=True)
    proc = subprocess.Popen(
        ["ip", "netns", "exec", ns, SSHD, "-D", "-e", "-f", str(d / "sshd_config")],
        stdout=subprocess.DEVNULL,
        stderr=open(d / "sshd.log", "wb"),  # noqa: SIM115
    )
    # sshd writes its pid file once it listens
    wait_for(lambda: (d / "sshd.pid").exists() or proc.poll() is not None, 30, "sshd")
    assert proc.poll() is None, (d / "sshd.log").read_text()
    kind, key = host_key.with_suffix(".pub").read_text().split()[:2]
    with open(lab.known_hosts, "a") as f:
        f.write(f"{addr} {kind} {key}\n")
    return proc


@pytest.fixture(scope="module")
def lan(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Lan]:
    """The lab namespace (a bridge, 192.0.2.254) and three hosts h1..h3 (192.0.2.1-3)."""
    if os.geteuid() != 0:
        pytest.skip("needs root: netns, veth, sshd")
    tmp = tmp_path_factory.mktemp("lan")  # (a module's: keep test_lan.py's one free)
    tag = f"{os.getpid() % 10000}"
    lab_ns = f"mh-lab{tag}"
    names = ["h1", "h2", "h3"]
    spaces = [lab_ns] + [f"mh-{n}-{tag}" for n in names]
    hosts: list[NsHost] = []
    lab = Lab(tmp / "lab")
    try:
        for ns in spaces:
            sh("ip", "netns", "add", ns)
            sh("ip", "-n", ns, "link", "set", "lo", "up")
        br = "br0"
        sh("ip", "-n", lab_ns, "link", "add", br, "type", "bridge", "mcast_snooping", "0")
        sh("ip", "-n", lab_ns, "addr", "add", f"{LAB_ADDR}/24", "dev", br)
        sh("ip", "-n", lab_ns, "link", "set", br, "up")
        for i, (name, ns) in enumerate(zip(names, spaces[1:], strict=True), start=1):
            outer, inner = f"mhb{i}-{tag}", f"mhh{i}-{tag}"
            sh("ip", "link", "add", outer, "type", "veth", "peer", "name", inner)
            sh("ip", "link", "set", outer, "netns", lab_ns)
            sh("ip", "link", "set", inner, "netns", ns)
            sh("ip", "-n", lab_ns, "link", "set", outer, "master", br, "up")
            sh("ip", "-n", ns, "addr", "add", f"{NET}.{i}/24", "dev", inner)
            sh("ip", "-n", ns, "link", "set", inner, "up", "multicast", "on")
            addr = f"{NET}.{i}"
            proc = start_sshd(lab, ns, addr, tmp / f"sshd-{name}")
            hosts.append(NsHost(name, ns, addr, tmp / f"host-{name}", proc))
        yield Lan(lab_ns, hosts, lab)
    finally:
        for h in hosts:
            h.sshd.terminate()
            h.sshd.wait(10)
        for ns in spaces:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=30)


@pytest.fixture(scope="module")
def local_run(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """The same swarm (same seeds) on this one machine, over loopback."""
    out = tmp_path_factory.mktemp("local")
    res = run_cli("swarm", *SWARM, "--workers", "1", "--out", str(out), "--json")
    assert res.returncode == 0, res.stderr
    return yaml.safe_load(res.stdout.splitlines()[-1])


@pytest.fixture
def lan_here(lan: Lan, tmp_path: Path) -> Lan:
    """The LAN with every host's run folder in this test's own folder."""
    for h in lan.hosts:
        h.dir = tmp_path / f"host-{h.name}"
    return lan


@needs_root
def test_one_command_runs_a_swarm_across_three_hosts_and_brings_its_logs_back(
    lan_here: Lan, local_run: dict, tmp_path: Path
) -> None:
    lan = lan_here
    hosts = lan.hosts_file(tmp_path / "hosts.yaml")
    out = tmp_path / "run"
    res = lan.swarm(*SWARM, "--hosts", str(hosts), "--out", str(out))
    assert res.returncode == 0, res.stdout + res.stderr
    # the printout of one machine, and each host named on stderr with what its probe saw
    assert "valid: the robots held their clock" in res.stdout
    assert "H^2/N = " in res.stdout and "0 frames rejected, 0 kernel drops" in res.stdout
    for h in lan.hosts:
        line = next(ln for ln in res.stderr.splitlines() if f"host {h.name} (" in ln)
        assert "clock" in line, line
    assert not workers_left(*(h.dir for h in lan.hosts))
    # every robot's log and manifest came back and matches
    (log_dir,) = (out / "logs").iterdir()
    for rid in range(12):
        assert verify(log_dir, rid).status == "ok", rid
    # ... from the host that ran it: robots 0-3 on h1, 4-7 on h2 (two workers), 8-11 on h3
    run = load_run(log_dir)
    for rid, track in run.tracks.items():
        host = lan.hosts[rid // 4]
        assert track.header["config"]["comms"]["settings"]["interface"] == host.addr
        there = host.dir / log_dir.name / "logs" / log_dir.name
        assert verify(there, rid).status == "ok", (rid, host.name)
        ring = sorted({(rid + d) % 12 for d in (-2, -1, 1, 2)})
        assert sorted(track.rx) == ring, rid  # neighbours on the other hosts heard too
    # the response is the one-machine run's: same seeds, so only the frames' timing differs
    printed = float(res.stdout.split("H^2/N = ")[1].split()[0])
    assert printed == pytest.approx(local_run["H2_over_N"], abs=H2N_TOLERANCE)


#: |H²/N(hosts) - H²/N(one machine)| allowed.  The swarm starts aligned, so only the
#: frames' arrival times differ from run to run: on one machine H²/N was 0.1990-0.2002 over
#: five runs, idle and beside two CPU hogs (a random start at 0.1 Hz, tried first, spread
#: 0.10-0.15 on a busy machine: its transient fills the window).  Three hosts add the
#: veth bridge's delays to those arrivals; 0.01 is ten times the one-machine spread
H2N_TOLERANCE = 0.01


@needs_root
def test_an_unreachable_host_fails_the_run_naming_it_and_starts_nothing(
    lan_here: Lan, tmp_path: Path
) -> None:
    lan = lan_here
    hosts = lan.hosts_file(tmp_path / "hosts.yaml", h3={"host": SILENT_ADDR})
    t0 = time.monotonic()
    res = lan.swarm(*SWARM, "--hosts", str(hosts), "--out", str(tmp_path / "run"))
    assert res.returncode == 1, res.stderr
    lines = res.stderr.strip().splitlines()
    assert lines[-1].startswith(f"marabunta: SwarmError: host h3 (root@{SILENT_ADDR}): "), lines
    assert "unreachable" in lines[-1] and "Traceback" not in res.stderr
    assert time.monotonic() - t0 < 20  # ConnectTimeout (3 s) and the start-up, not a hang
    assert not workers_left(*(h.dir for h in lan.hosts))
    for h in lan.hosts:  # no worker was even started: the probe comes first
        assert not list(h.dir.glob("*/pids/*")), h.name


@needs_root
def test_a_host_failing_mid_run_ends_the_run_and_nothing_is_left_running(
    lan_here: Lan, tmp_path: Path
) -> None:
    """h2's worker killed mid-run: the launcher names h2, stops the workers of h1 and h3
    (their process groups, over ssh), and exits at once, not at the run's end."""
    lan = lan_here
    hosts = lan.hosts_file(tmp_path / "hosts.yaml")
    long = [*SWARM, "--periods", "4"]  # 44 s of clock: about 9 s of the run at x5
    proc = subprocess.Popen(
        lan.swarm_argv(*long, "--hosts", str(hosts), "--out", str(tmp_path / "run")),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    h2 = lan.hosts[1]
    try:
        # the robots are ticking when their logs grow past the header
        wait_for(lambda: len(list(h2.dir.glob("*/logs/*/robot-4.jsonl"))) == 1, 60, "h2 logs")
        (log,) = h2.dir.glob("*/logs/*/robot-4.jsonl")
        wait_for(lambda: log.stat().st_size > 20_000, 60, "h2's robots ticking")
        others = [h.dir for h in lan.hosts if h is not h2]
        assert workers_left(*others)  # the run is on
        pid = int(sorted(h2.dir.glob("*/pids/worker-*.pid"))[0].read_text())
        killed = time.monotonic()
        os.kill(pid, signal.SIGKILL)
        _out, err = proc.communicate(timeout=60)
        took = time.monotonic() - killed
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1, err
    last = err.strip().splitlines()[-1]
    assert last.startswith(f"marabunta: SwarmError: host h2 (root@{h2.addr}): worker"), last
    assert took < 8.0  # the stop, not the ~6 s of run left plus the closing
    assert not workers_left(*(h.dir for h in lan.hosts))


@needs_root
def test_a_host_whose_clock_is_off_is_refused_naming_it(lan_here: Lan, tmp_path: Path) -> None:
    """h2's interpreter sees a wall clock 250 ms ahead (sitecustomize shifts time.time):
    the probe measures it and refuses the host, far beyond the 10 ms that half a period
    (0.1 s at x5) allows, before anything starts."""
    lan = lan_here
    shim = tmp_path / "shim"
    shim.mkdir()
    (shim / "sitecustomize.py").write_text(
        "import time\n_wall = time.time\ntime.time = lambda: _wall() + 0.25\n"
    )
    late = tmp_path / "python-late"
    late.write_text(f'#!/bin/sh\nPYTHONPATH={shim} exec {sys.executable} "$@"\n')
    late.chmod(0o755)
    hosts = lan.hosts_file(tmp_path / "hosts.yaml", h2={"python": str(late)})
    res = lan.swarm(*SWARM, "--hosts", str(hosts), "--out", str(tmp_path / "run"))
    assert res.returncode == 1, res.stderr
    last = res.stderr.strip().splitlines()[-1]
    assert last.startswith("marabunta: SwarmError: host h2 (root@192.0.2.2): its clock is +2"), last
    offset_ms = float(last.split("its clock is ")[1].split()[0])
    assert 240 < offset_ms < 260 and "chrony" in last
    for h in lan.hosts:
        assert not list(h.dir.glob("*/pids/*")), h.name
    assert not workers_left(*(h.dir for h in lan.hosts))


@pytest.mark.parametrize(
    ("entry", "key", "message"),
    [
        ({"host": f"{NET}.1", "port": 0}, "hosts.h1.port", "from 1 to 65535"),
        ({"host": f"{NET}.1", "wrokers": 2}, "hosts.h1.wrokers", "unknown key"),
        ({"host": f"{NET}.1", "workers": -1}, "hosts.h1.workers", "from 0 to 256"),
        ({"host": f"{NET}.1", "dir": "runs"}, "hosts.h1.dir", "absolute path"),
        ({"workers": 1}, "hosts.h1.host", "is required"),
        ({"host": "no host"}, "hosts.h1.host", "host name or address"),
        ({"host": f"{NET}.1", "interface": "eth0"}, "hosts.h1.interface", "IPv4 address"),
    ],
)
def test_hosts_file_mistakes_name_the_file_and_key(
    tmp_path: Path, entry: dict, key: str, message: str
) -> None:
    path = tmp_path / "hosts.yaml"
    path.write_text(yaml.safe_dump({"hosts": {"h1": entry}}))
    with pytest.raises(ConfigError) as err:
        load_hosts(path)
    assert str(err.value).startswith(f"{path}: {key}: ") and message in str(err.value)


def test_hosts_file_gives_ssh_settings_as_fleet_does(tmp_path: Path) -> None:
    path = tmp_path / "hosts.yaml"
    data = {
        "defaults": {"user": "marabunta", "key": "id_lab", "connect_timeout": 2},
        "hosts": {"a": {"host": "192.0.2.1", "port": 2222, "robots": 5}, "b": "192.0.2.2"},
    }
    path.write_text(yaml.safe_dump(data))
    a, b = load_hosts(path)
    assert (a.name, a.interface, a.robots, a.workers) == ("a", "192.0.2.1", 5, None)
    cmd = a.command(["x"], out=tmp_path, run_id="r", name="worker-0")
    # the options of `marabunta fleet`'s ssh: batch mode, timeouts, the key beside the file
    assert cmd[:3] == ["ssh", "-o", "BatchMode=yes"] and "ConnectTimeout=2" in cmd
    assert cmd[cmd.index("-p") + 1] == "2222" and cmd[cmd.index("-l") + 1] == "marabunta"
    assert cmd[cmd.index("-i") + 1] == str(tmp_path / "id_lab")
    assert b.interface == "192.0.2.2" and b.ssh.entry.port == 22


@pytest.mark.parametrize(
    ("hosts", "message"),
    [
        ("hosts: {h1: {host: 192.0.2.1, port: 0}}\n", "hosts.yaml: hosts.h1.port: "),
        ("hosts: [192.0.2.1]\n", "hosts.yaml: hosts: must map host names"),
        ("hosts: {h1: 192.0.2.1\n", "hosts.yaml: invalid YAML"),
    ],
)
@pytest.mark.offclock
def test_a_bad_hosts_file_is_exit_2_and_one_line(tmp_path: Path, hosts: str, message: str) -> None:
    (tmp_path / "hosts.yaml").write_text(hosts)
    res = run_cli("swarm", "--hosts", "hosts.yaml", "--out", "run", cwd=tmp_path)
    assert res.returncode == 2, res.stderr
    assert res.stderr.count("\n") == 1 and message in res.stderr, res.stderr
    assert not (tmp_path / "run").exists()


@pytest.mark.offclock
def test_hosts_taking_more_robots_than_the_swarm_is_exit_2(tmp_path: Path) -> None:
    (tmp_path / "hosts.yaml").write_text(
        "hosts: {a: {host: 192.0.2.1, robots: 8}, b: {host: 192.0.2.2, robots: 8}}\n"
    )
    res = run_cli("swarm", "--robots", "12", "--hosts", "hosts.yaml", cwd=tmp_path)
    assert res.returncode == 2 and "the hosts take 16 robots; --robots is 12" in res.stderr
