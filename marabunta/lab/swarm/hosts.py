"""A mock swarm across machines: the hosts file, and the workers started there over ssh.

``marabunta swarm --hosts hosts.yaml`` runs the robots of one mock swarm on several
machines of a LAN.  The launcher (this machine) writes every robot's config as for one
machine, then for each host, in parallel:

1. **probe** it over ssh (the same ssh as ``marabunta fleet``: BatchMode, ConnectTimeout,
   the host key checked, :func:`marabunta.lab.fleet.ssh.ssh_options`): is marabunta
   importable by the host's ``python``, which version, how many cores, and how far its
   wall clock is from this one's (a few ping-pongs over the open session, the offset
   taken at the shortest round trip, NTP's way);
2. **push** the swarm key and the configs of its robots (rsync) into ``<dir>/<run_id>``;
3. **start** its workers, one ssh session each, on the protocol of one machine's workers
   (``ready``, then the common clock origin on stdin); each session first writes its
   shell's pid to ``<dir>/<run_id>/pids/`` so the launcher can stop its process group;
4. **pull** the robots' logs and manifests back (rsync) into the local run folder and
   check every log against its manifest.

A host that cannot be reached, lacks marabunta, has its clock too far off, or whose
worker fails mid-run ends the whole run at once, with one line naming the host; every
worker already started on the other hosts is stopped (SIGTERM to its process group over
ssh, SIGKILL after a grace), since closing an ssh session does not stop a command run
without a terminal.

The origin is a unix time: each host's robots start when *its* wall clock reaches it,
so the hosts' clocks must agree (chrony on a LAN keeps them within a millisecond or
less; docs/hosts.md).  The probe refuses a host whose measured offset exceeds
:data:`OFFSET_SHARE` of a control period on the swarm's clock.
"""

from __future__ import annotations

import ipaddress
import logging
import shlex
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, ClassVar, TypeVar

import yaml

import marabunta
from marabunta import schema
from marabunta.errors import ConfigError, SwarmError
from marabunta.lab.fleet import ssh
from marabunta.lab.fleet.inventory import Robot as SshTarget
from marabunta.lab.fleet.inventory import RobotEntry
from marabunta.lab.swarm.launcher import Host, Swarm
from marabunta.logs.manifest import verify
from marabunta.schema import Invalid

log = logging.getLogger(__name__)

DEFAULT_DIR = "/tmp/marabunta-swarm"
"""Where a host keeps each run's key, configs and logs (``<dir>/<run_id>``)."""

SSH_KEYS = ("host", "user", "port", "key", "known_hosts", "host_key_checking", "connect_timeout")
"""A host's ssh settings: the fields, checks and defaults of a fleet inventory's robot."""

OFFSET_SHARE = 0.5
"""Most clock offset a host may have, as a share of the control period on the swarm's clock
(so ``0.5 * period / speedup`` s of real time): beyond it the robots of two hosts tick
measurably out of step and their logs disagree on when things happened."""

PINGS = 5
"""Round trips the probe makes to measure a host's clock offset."""

STOP_GRACE = 5.0
"""Seconds the remote workers have to end after SIGTERM before SIGKILL."""

T = TypeVar("T")


@dataclass(frozen=True)
class HostSettings:
    """A host's part of the swarm (the keys beside its ssh settings)."""

    workers: int | None = None  # worker processes (None: --workers, else that host's cores)
    robots: int | None = None  # robots it takes (None: an even share of the rest)
    interface: str | None = None  # the robots' bus address (default: the host's address)
    python: str | None = None  # the interpreter with marabunta there (default: this one's path)
    dir: str = DEFAULT_DIR

    def check(self) -> None:
        if self.workers is not None and not 0 <= self.workers <= 256:
            raise Invalid("workers", f"must be from 0 to 256, got {self.workers}")
        if self.robots is not None and not 1 <= self.robots <= 1000:
            raise Invalid("robots", f"must be from 1 to 1000, got {self.robots}")
        if self.interface is not None:
            try:
                ipaddress.IPv4Address(self.interface)
            except ValueError:
                raise Invalid(
                    "interface", f"must be an IPv4 address, got {self.interface!r}"
                ) from None
        if not self.dir.startswith("/"):
            raise Invalid("dir", f"must be an absolute path on the host, got {self.dir!r}")
        if self.python is not None and not self.python.strip():
            raise Invalid("python", "must be a path or a command name")


@dataclass(frozen=True)
class RemoteHost(Host):
    """A host reached over ssh: its robots' processes run there."""

    name: str = ""
    target: SshTarget | None = None  # the ssh side, as fleet's robots
    python: str = sys.executable
    dir: str = DEFAULT_DIR

    remote: ClassVar[bool] = True

    @property
    def ssh(self) -> SshTarget:
        assert self.target is not None
        return self.target

    def label(self) -> str:
        return f"host {self.name} ({self.ssh.label()})"

    def run_dir(self, run_id: str) -> str:
        return f"{self.dir.rstrip('/')}/{run_id}"

    def command(self, argv: Iterable[str], *, out: Path, run_id: str, name: str) -> list[str]:
        """ssh running ``argv`` there, with this machine's run folder mapped to the host's
        and this interpreter to the host's; the session's pid is written first."""
        local, there = str(out), self.run_dir(run_id)
        mapped = []
        for arg in argv:
            if arg == sys.executable:
                arg = self.python
            elif arg.startswith(local):
                arg = there + arg[len(local) :]
            mapped.append(arg)
        pids = shlex.quote(f"{there}/pids")
        shell = (
            f"mkdir -p {pids} && echo $$ > {pids}/{shlex.quote(name)}.pid && "
            f"exec {shlex.join(mapped)}"
        )
        return ["ssh", *ssh.ssh_options(self.ssh), self.ssh.host, "--", shell]


def _read_yaml(p: Path) -> Any:
    try:
        return yaml.safe_load(p.read_text(encoding="utf-8"))
    except OSError as err:
        raise ConfigError(
            str(p), "", f"cannot read the hosts file ({err.strerror or err})"
        ) from err
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark else ""
        raise ConfigError(str(p), "", f"invalid YAML{where}") from err


def _resolve(host: str) -> str:
    try:
        return str(ipaddress.IPv4Address(host))
    except ValueError:
        pass
    try:
        return socket.gethostbyname(host)
    except OSError:
        raise Invalid(
            "host", f"cannot resolve {host!r} to an IPv4 address (give interface:)"
        ) from None


def load_hosts(path: str | Path) -> tuple[RemoteHost, ...]:
    """Read and validate a hosts file; every mistake is one ConfigError naming file and key.

    Relative ``key`` and ``known_hosts`` paths are relative to the hosts file."""
    p = Path(path)
    data = _read_yaml(p)
    try:
        if not isinstance(data, dict):
            raise Invalid("", f"must be a mapping with hosts:, got {schema.describe(data)}")
        unknown = sorted(set(data) - {"defaults", "hosts"})
        if unknown:
            raise Invalid(
                schema.join_user("", unknown[0]), "is not a known section (defaults, hosts)"
            )
        defaults = data.get("defaults") or {}
        if not isinstance(defaults, dict):
            raise Invalid("defaults", f"must be a mapping, got {schema.describe(defaults)}")
        entries = data.get("hosts")
        if not isinstance(entries, dict) or not entries:
            raise Invalid("hosts", "must map host names to {host: ADDRESS, workers: W, ...}")
        out: list[RemoteHost] = []
        seen: dict[tuple[str, int], str] = {}
        for raw_name, entry in entries.items():
            key = schema.join_user("hosts", raw_name)
            if isinstance(entry, str):
                entry = {"host": entry}
            if not isinstance(entry, dict):
                raise Invalid(key, f"must be a mapping with host:, got {schema.describe(entry)}")
            host = _one_host(p, str(raw_name), key, {**defaults, **entry})
            machine = (host.ssh.host, host.ssh.entry.port)
            if machine in seen:
                raise Invalid(f"{key}.host", f"is the same machine as host {seen[machine]}")
            seen[machine] = host.name
            out.append(host)
    except Invalid as err:
        raise ConfigError(str(p), err.key, err.message) from None
    return tuple(out)


def _one_host(p: Path, name: str, key: str, merged: dict[str, Any]) -> RemoteHost:
    known = (*SSH_KEYS, *HostSettings.__dataclass_fields__)
    for k in merged:
        if k not in known:
            raise Invalid(
                schema.join_user(key, k), f"unknown key (known keys: {', '.join(sorted(known))})"
            )
    if "host" not in merged:
        raise Invalid(f"{key}.host", "is required (the host's name or address)")
    ssh_part = {k: v for k, v in merged.items() if k in SSH_KEYS}
    for k in ("key", "known_hosts"):
        if isinstance(ssh_part.get(k), str):
            f = Path(ssh_part[k]).expanduser()
            ssh_part[k] = str(f if f.is_absolute() else p.parent / f)
    entry = schema.build(RobotEntry, ssh_part, key)
    settings = schema.build(
        HostSettings, {k: v for k, v in merged.items() if k not in SSH_KEYS}, key
    )
    try:
        interface = settings.interface or _resolve(entry.host)
    except Invalid as err:
        raise Invalid(f"{key}.{err.key}", err.message) from None
    return RemoteHost(
        interface=interface,
        workers=settings.workers,
        robots=settings.robots,
        name=name,
        target=SshTarget(0, entry, Path()),
        python=settings.python or sys.executable,
        dir=settings.dir,
    )


@dataclass
class Probe:
    """What a host said before the run: marabunta's version, its cores, its clock."""

    version: str
    cpus: int
    offset: float  # s: its wall clock minus this one's
    rtt: float  # s: the round trip of the sample the offset comes from

    def describe(self) -> str:
        return (
            f"marabunta {self.version}, {self.cpus} cores, clock {self.offset * 1e3:+.1f} ms "
            f"(± {self.rtt / 2 * 1e3:.1f})"
        )


_PROBE = """\
import os, sys, time
import marabunta
os.makedirs(sys.argv[1] + "/configs", exist_ok=True)
print("marabunta", marabunta.__version__, os.cpu_count() or 1, flush=True)
for _ in sys.stdin:
    print(repr(time.time()), flush=True)
"""

_STOP = """\
import glob, os, signal, sys, time
folder, run_id, grace = sys.argv[1], sys.argv[2].encode(), float(sys.argv[3])

def alive(pid):
    try:
        with open("/proc/%d/stat" % pid) as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False

groups = {}
for name in glob.glob(folder + "/pids/*.pid"):
    try:
        pid = int(open(name).read())
        with open("/proc/%d/cmdline" % pid, "rb") as f:
            if run_id in f.read():
                groups[pid] = os.getpgid(pid)
    except (OSError, ValueError):
        pass

def signal_all(sig):
    for pid, pgid in groups.items():
        if alive(pid):
            try:
                os.killpg(pgid, sig)
            except OSError:
                pass

signal_all(signal.SIGTERM)
end = time.monotonic() + grace
while any(alive(p) for p in groups) and time.monotonic() < end:
    time.sleep(0.05)
signal_all(signal.SIGKILL)
time.sleep(0.1)
print("left", sum(alive(p) for p in groups), "of", len(groups), flush=True)
"""


def probe(host: RemoteHost, run_id: str, timeout: float = 60.0) -> Probe:
    """Reach ``host``, check its marabunta and measure its clock offset (SwarmError if not)."""
    argv = ssh.ssh_argv(host.ssh, [host.python, "-c", _PROBE, host.run_dir(run_id)])
    proc = subprocess.Popen(
        argv,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        start_new_session=True,
        bufsize=0,
    )
    assert proc.stdin is not None and proc.stdout is not None and proc.stderr is not None
    timer = threading.Timer(timeout, proc.kill)  # a silent host ends the readline below
    timer.start()
    try:
        first = proc.stdout.readline().decode(errors="replace").split()
        samples: list[tuple[float, float]] = []
        if first[:1] == ["marabunta"]:
            for _ in range(PINGS):
                t0 = time.time()
                proc.stdin.write(b"\n")
                remote = float(proc.stdout.readline() or "nan")
                t1 = time.time()
                samples.append((t1 - t0, remote - (t0 + t1) / 2))
        proc.stdin.close()
        err = proc.stderr.read().decode(errors="replace")
        rc = proc.wait()
    finally:
        timer.cancel()
    if first[:1] != ["marabunta"] or len(first) < 3:
        why = ssh.Result(rc, "", err, timeout, timed_out=rc == -9).why()
        kind = "unreachable" if rc in (ssh.SSH_FAILED, -9) else "cannot run marabunta"
        raise SwarmError(f"{host.label()}: {kind}: {why}")
    rtt, offset = min(samples)
    return Probe(first[1], int(first[2]), offset, rtt)


def stop_remote(host: RemoteHost, run_id: str) -> str:
    """Stop every process of ``run_id`` that ``host``'s sessions started; what is left."""
    cmd = [host.python, "-c", _STOP, host.run_dir(run_id), run_id, repr(STOP_GRACE)]
    res = ssh.remote(host.ssh, cmd, timeout=STOP_GRACE + 30.0)
    if not res.ok:
        return f"not stopped: {res.why()}"
    return res.out.strip()


def _each(
    hosts: Iterable[RemoteHost], fn: Callable[[RemoteHost], T]
) -> list[tuple[RemoteHost, T | BaseException]]:
    """``fn`` on every host at once; each result or the exception it raised."""
    items = list(hosts)

    def call(h: RemoteHost) -> T | BaseException:
        try:
            return fn(h)
        except Exception as err:
            return err

    with ThreadPoolExecutor(max_workers=max(1, len(items))) as pool:
        return list(zip(items, pool.map(call, items), strict=True))


def _first_error(results: list[tuple[RemoteHost, Any]]) -> None:
    for _host, res in results:
        if isinstance(res, BaseException):
            if isinstance(res, SwarmError):
                raise res
            raise SwarmError(str(res)) from res


@dataclass
class _State:
    probes: dict[str, Probe] = field(default_factory=dict)
    started: set[str] = field(default_factory=set)
    stopped: dict[str, str] = field(default_factory=dict)


class HostsSwarm(Swarm):
    """A :class:`~marabunta.lab.swarm.launcher.Swarm` whose processes run on ssh hosts."""

    fail_fast = True

    def __init__(self, spec: Any) -> None:
        super().__init__(spec)
        self.state = _State()

    @property
    def remote_hosts(self) -> list[RemoteHost]:
        return [h for h in self.spec.hosts if isinstance(h, RemoteHost)]

    def prepare(self) -> None:
        """The configs as for one machine, then probe every host and push its files."""
        super().prepare()
        spec = self.spec
        results = _each(self.remote_hosts, lambda h: probe(h, self.run_id))
        _first_error(results)
        bound = OFFSET_SHARE * spec.period / spec.speedup
        hosts: list[Host] = []
        for host, res in results:
            assert isinstance(res, Probe)
            self.state.probes[host.name] = res
            if res.version != marabunta.__version__:
                raise SwarmError(
                    f"{host.label()}: runs marabunta {res.version}, this machine "
                    f"{marabunta.__version__}: install the same version on every host"
                )
            if abs(res.offset) - res.rtt / 2 > bound:
                raise SwarmError(
                    f"{host.label()}: its clock is {res.offset * 1e3:+.1f} ms off this "
                    f"machine's (at most {bound * 1e3:.1f} ms for a {spec.period:g} s period "
                    f"at x{spec.speedup:g}): sync the hosts with chrony (docs/hosts.md)"
                )
            log.info("%s: %s", host.label(), res.describe())
            own = host.workers is not None or spec.workers is not None  # else: its cores
            hosts.append(host if own else replace(host, workers=res.cpus))
        spec.hosts = tuple(hosts)
        shares = dict(zip((h.name for h in self.remote_hosts), spec.shares(), strict=True))
        _first_error(_each(self.remote_hosts, lambda h: self._push(h, shares[h.name])))

    def _push(self, host: RemoteHost, rids: list[int]) -> None:
        configs = [str(self.config_paths[r].relative_to(self.out)) for r in rids]
        argv = ssh.rsync_argv(
            host.ssh, "-rtp", "--relative", f"{self.out}/./swarm.key",
            *(f"{self.out}/./{c}" for c in configs),
            ssh.rsync_remote(host.ssh, host.run_dir(self.run_id) + "/"),
        )  # fmt: skip
        res = ssh.run(argv, 120.0)
        if not res.ok:
            raise SwarmError(f"{host.label()}: could not copy the configs: {res.why()}")

    def start(self, ready_timeout: float = 120.0) -> None:
        self.state.started = {h.name for h in self.remote_hosts}
        super().start(ready_timeout)

    def terminate(self, grace: float = 5.0) -> None:
        """Stop the workers on every host (their process groups, over ssh), then the sessions."""
        todo = [h for h in self.remote_hosts if h.name in self.state.started]
        todo = [h for h in todo if h.name not in self.state.stopped]
        for host, res in _each(todo, lambda h: stop_remote(h, self.run_id)):
            self.state.stopped[host.name] = str(res)
            log.info("%s: %s", host.label(), res)
        super().terminate(grace)

    def collect(self) -> None:
        """Pull every host's robot logs and manifests, and check each log against its manifest."""
        shares = dict(zip((h.name for h in self.remote_hosts), self.spec.shares(), strict=True))
        _first_error(_each(self.remote_hosts, lambda h: self._pull(h, shares[h.name])))

    def _pull(self, host: RemoteHost, rids: list[int]) -> None:
        there = f"{host.run_dir(self.run_id)}/logs/{self.run_id}/"
        argv = ssh.rsync_argv(
            host.ssh, "-rt",
            "--include", "robot-*.jsonl", "--include", "robot-*.jsonl.gz",
            "--include", "robot-*.manifest.json", "--exclude", "*",
            ssh.rsync_remote(host.ssh, there), f"{self.log_dir}/",
        )  # fmt: skip
        res = ssh.run(argv, 600.0)
        if not res.ok:
            raise SwarmError(f"{host.label()}: could not bring the logs back: {res.why()}")
        for rid in rids:
            check = verify(self.log_dir, rid)
            if check.status != "ok":
                raise SwarmError(
                    f"{host.label()}: robot {rid}'s log is {check.status}: {check.detail}"
                )

    def _name(self, key: int) -> str:
        host = self.proc_hosts.get(key)
        inner = super()._name(key)
        return f"{host.label()}: {inner}" if isinstance(host, RemoteHost) else inner

    def host_lines(self) -> list[str]:
        """One line per host: its robots, workers and what its probe measured."""
        lines = []
        for host, rids in zip(self.spec.hosts, self.spec.shares(), strict=True):
            assert isinstance(host, RemoteHost)
            p = self.state.probes.get(host.name)
            what = p.describe() if p else "not probed"
            lines.append(
                f"{host.label()}: robots {rids[0]}..{rids[-1]} on {host.workers} worker(s); {what}"
            )
        return lines


__all__ = ["DEFAULT_DIR", "HostsSwarm", "Probe", "RemoteHost", "load_hosts", "probe", "stop_remote"]
