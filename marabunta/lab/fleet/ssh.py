"""OpenSSH and rsync, as installed, driven per robot with timeouts that fail fast.

Why the system's ssh and rsync rather than a Python library: they are on every
Debian and Raspberry Pi OS machine; they use the operator's own keys, agent,
``~/.ssh/config`` and known_hosts exactly as ``ssh robot3`` does; rsync gives
resumable, checksummed, incremental transfers (logs, wheels) that would otherwise
need writing; and the laptop needs no extra Python dependency (paramiko, fabric)
nor an Ansible controller for what is a handful of commands per robot.

Every ssh runs with ``BatchMode=yes`` (never a password prompt that would hang a
parallel run) and ``ConnectTimeout`` (an unreachable robot fails in seconds; the
timeout also covers the SSH handshake, so a host that accepts TCP but never
answers fails as fast), plus ``ServerAliveInterval`` for a robot that vanishes
mid-command.  Exit status 255 is ssh's own failure: the robot is *unreachable*.
"""

from __future__ import annotations

import contextlib
import logging
import os
import selectors
import shlex
import subprocess
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from marabunta.lab.fleet.inventory import Robot

log = logging.getLogger(__name__)

SSH_FAILED = 255


@dataclass
class Result:
    """A finished (or timed-out) command."""

    rc: int
    out: str
    err: str
    seconds: float
    timed_out: bool = False

    @property
    def ok(self) -> bool:
        return self.rc == 0 and not self.timed_out

    @property
    def unreachable(self) -> bool:
        return self.rc == SSH_FAILED or self.timed_out

    def why(self) -> str:
        """One line saying what went wrong."""
        if self.timed_out:
            return f"timed out after {self.seconds:.0f} s"
        lines = [ln.strip() for ln in self.err.splitlines() if ln.strip()]
        lines = [ln for ln in lines if not ln.startswith("Warning: Permanently added")]
        return lines[-1] if lines else f"exit status {self.rc}"


def ssh_options(robot: Robot) -> list[str]:
    e = robot.entry
    opts = [
        "-o", "BatchMode=yes",
        "-o", f"ConnectTimeout={max(1, round(e.connect_timeout))}",
        "-o", "ConnectionAttempts=1",
        "-o", "ServerAliveInterval=5",
        "-o", "ServerAliveCountMax=3",
        "-o", f"StrictHostKeyChecking={e.host_key_checking}",
        "-o", "LogLevel=ERROR",
        "-p", str(e.port),
    ]  # fmt: skip
    if e.known_hosts:
        opts += ["-o", f"UserKnownHostsFile={os.path.expanduser(e.known_hosts)}"]
    if e.key:
        opts += ["-i", os.path.expanduser(e.key), "-o", "IdentitiesOnly=yes"]
    if e.user:
        opts += ["-l", e.user]
    return opts


def ssh_argv(robot: Robot, command: Sequence[str]) -> list[str]:
    """``ssh ... host -- 'command'`` (the command quoted for the remote shell)."""
    return ["ssh", *ssh_options(robot), robot.host, "--", shlex.join(command)]


def rsync_remote(robot: Robot, path: str) -> str:
    host = f"[{robot.host}]" if ":" in robot.host else robot.host
    return f"{host}:{path}"


def rsync_argv(robot: Robot, *args: str) -> list[str]:
    """``rsync -e 'ssh <options>' ARGS`` (paths given by the caller; see :func:`rsync_remote`)."""
    e = robot.entry
    ssh = shlex.join(["ssh", *ssh_options(robot)])
    return ["rsync", "-e", ssh, f"--timeout={max(10, round(e.connect_timeout * 6))}", *args]


def run(
    argv: Sequence[str],
    timeout: float,
    on_line: Callable[[str], None] | None = None,
    split: str = "\n",
) -> Result:
    """Run ``argv``; each stdout line goes to ``on_line`` as it comes (progress).

    ``split`` also breaks lines on that character (``"\\r"``: rsync's progress).
    Never raises on failure; a timeout kills the process.
    """
    t0 = time.monotonic()
    try:
        proc = subprocess.Popen(
            list(argv),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
        )
    except OSError as exc:
        return Result(127, "", f"{argv[0]}: {exc.strerror or exc}", 0.0)
    assert proc.stdout is not None and proc.stderr is not None
    out, err = bytearray(), bytearray()
    pending = b""
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ, "out")
    sel.register(proc.stderr, selectors.EVENT_READ, "err")
    timed_out = False
    open_streams = 2
    while open_streams:
        left = timeout - (time.monotonic() - t0)
        if left <= 0:
            timed_out = True
            break
        for key, _ in sel.select(min(left, 1.0)):
            chunk = os.read(key.fileobj.fileno(), 65536)  # type: ignore[union-attr]
            if not chunk:
                sel.unregister(key.fileobj)
                open_streams -= 1
                continue
            if key.data == "err":
                err += chunk
                continue
            out += chunk
            if on_line is not None:
                pending += chunk
                if split != "\n":
                    pending = pending.replace(split.encode(), b"\n")
                *lines, pending = pending.split(b"\n")
                for line in lines:
                    if line.strip():
                        on_line(line.decode(errors="replace").strip())
    sel.close()
    if timed_out:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, 9)
    rc = proc.wait()
    proc.stdout.close()
    proc.stderr.close()
    if on_line is not None and pending.strip():
        on_line(pending.decode(errors="replace").strip())
    return Result(
        rc, out.decode(errors="replace"), err.decode(errors="replace"),
        time.monotonic() - t0, timed_out,
    )  # fmt: skip


def remote(
    robot: Robot,
    command: Sequence[str],
    timeout: float = 60.0,
    on_line: Callable[[str], None] | None = None,
) -> Result:
    """Run ``command`` on the robot over ssh."""
    return run(ssh_argv(robot, command), timeout, on_line)


__all__ = ["Result", "remote", "rsync_argv", "rsync_remote", "run", "ssh_argv", "ssh_options"]
