"""Real OpenSSH servers on loopback ports, each standing in for one robot's computer.

Each robot gets its own host key, sshd_config (127.0.0.1, a free unprivileged port, key
login only), known_hosts line and staging root (its file system: /opt, /etc, /var/log
under that folder).  The test is the laptop: one user key, BatchMode ssh, rsync.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

SSHD = "/usr/sbin/sshd"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class SshRobot:
    id: int
    port: int
    root: Path  # the robot's own file system
    proc: subprocess.Popen
    dir: Path

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


class SilentHost:
    """A TCP port that accepts connections and never says a word (a hung robot)."""

    def __init__(self) -> None:
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(8)
        self.port = self.sock.getsockname()[1]
        self.conns: list[socket.socket] = []
        self._stop = False
        self.thread = threading.Thread(target=self._accept, daemon=True)
        self.thread.start()

    def _accept(self) -> None:
        self.sock.settimeout(0.2)
        while not self._stop:
            with contextlib.suppress(OSError):
                conn, _ = self.sock.accept()
                self.conns.append(conn)

    def close(self) -> None:
        self._stop = True
        self.thread.join(5)
        for c in self.conns:
            c.close()
        self.sock.close()


class Lab:
    """The laptop's side: a user key and a known_hosts file for all the robots."""

    def __init__(self, tmp: Path) -> None:
        self.dir = tmp
        tmp.mkdir(parents=True, exist_ok=True)
        self.key = tmp / "id_ed25519"
        subprocess.run(
            ["ssh-keygen", "-q", "-t", "ed25519", "-N", "", "-f", str(self.key)], check=True
        )
        self.known_hosts = tmp / "known_hosts"
        self.known_hosts.write_text("")
        self.robots: list[SshRobot] = []

    def start_robot(self, rid: int, root: Path) -> SshRobot:
        d = self.dir / f"sshd-{rid}"
        d.mkdir()
        host_key = d / "host_ed25519"
        subprocess.run(
            ["ssh-keygen", "-q", "-t", "ed25519", "-N", "", "-f", str(host_key)], check=True
        )
        (d / "authorized_keys").write_text(self.key.with_suffix(".pub").read_text())
        # Each ssh session is a session of its own (sshd calls setsid), hence its own
        # scheduler autogroup, and CFS weighs every autogroup like the whole test run: three
        # parallel `pip install`s over ssh left the test run, real-time swarms and all,
        # a quarter of the machine.  These sshds stand in for the robots' own computers, so
        # their installs and copies run at the lowest autogroup weight and take only idle
        # CPU; a short session (a status, a stop) keeps the normal weight: at the lowest,
        # on a busy machine, `fleet goto`'s status calls took over 30 s of starved CPU.
        session = d / "session.sh"
        session.write_text(
            "#!/bin/sh\n"
            'case "$SSH_ORIGINAL_COMMAND" in\n'
            "  *install-robot*|*rsync*|*pip*) echo 19 > /proc/self/autogroup 2>/dev/null ;;\n"
            "esac\n"
            'if [ -n "$SSH_ORIGINAL_COMMAND" ]; then exec "$SHELL" -c "$SSH_ORIGINAL_COMMAND"; fi\n'
            'exec "$SHELL"\n'
        )
        session.chmod(0o755)
        port = free_port()
        (d / "sshd_config").write_text(
            f"""Port {port}
ListenAddress 127.0.0.1
HostKey {host_key}
PidFile {d}/sshd.pid
AuthorizedKeysFile {d}/authorized_keys
PubkeyAuthentication yes
PasswordAuthentication no
KbdInteractiveAuthentication no
PermitRootLogin prohibit-password
UsePAM no
StrictModes no
X11Forwarding no
AllowTcpForwarding no
PrintMotd no
LogLevel ERROR
ForceCommand {session}
"""
        )
        Path("/run/sshd").mkdir(mode=0o755, exist_ok=True)  # sshd's privilege separation dir
        proc = subprocess.Popen(
            [SSHD, "-D", "-e", "-f", str(d / "sshd_config")],
            stdout=subprocess.DEVNULL,
            stderr=open(d / "sshd.log", "wb"),  # noqa: SIM115
        )
        end = time.monotonic() + 30
        while time.monotonic() < end:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            if proc.poll() is not None:
                raise AssertionError(f"sshd exited: {(d / 'sshd.log').read_text()}")
            time.sleep(0.05)
        pub = host_key.with_suffix(".pub").read_text().split()
        with open(self.known_hosts, "a") as f:
            f.write(f"[127.0.0.1]:{port} {pub[0]} {pub[1]}\n")
        robot = SshRobot(rid, port, root, proc, d)
        self.robots.append(robot)
        return robot

    def defaults(self) -> dict:
        return {
            "user": "root",
            "key": str(self.key),
            "known_hosts": str(self.known_hosts),
            "host_key_checking": "yes",
            "connect_timeout": 3,
        }

    def close(self) -> None:
        for r in self.robots:
            r.stop()


@pytest.fixture
def lab(tmp_path: Path):
    assert Path(SSHD).exists(), "openssh-server is needed (apt-get install openssh-server)"
    assert os.path.exists("/usr/bin/rsync"), "rsync is needed (apt-get install rsync)"
    lab = Lab(tmp_path / "lab")
    yield lab
    lab.close()
