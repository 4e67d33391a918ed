"""systemd's notify protocol: the Notifier against real AF_UNIX sockets, and robot processes
against a fake notify socket (READY, WATCHDOG from the loop, STATUS, STOPPING)."""

from __future__ import annotations

import fcntl
import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest
from conftest import base_config

from marabunta.logs.jsonl import read_records
from marabunta.runtime.notify import Notifier


class NotifySocket:
    """What systemd listens on: a datagram socket, on a path or in the abstract namespace."""

    def __init__(self, path: Path | None = None) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        if path is None:
            self.name = f"@marabunta-test-{uuid.uuid4().hex}"
            self.sock.bind(b"\0" + self.name[1:].encode())
        else:
            self.name = str(path)
            self.sock.bind(self.name)
        self.messages: list[tuple[float, dict[str, str]]] = []

    def drain(self, timeout: float = 0.0) -> list[dict[str, str]]:
        """Messages that arrive within ``timeout`` s (at least all that are queued now)."""
        got = []
        end = time.monotonic() + timeout
        while True:
            left = end - time.monotonic()
            if left > 0:
                self.sock.settimeout(left)
            else:
                self.sock.setblocking(False)
            try:
                data = self.sock.recv(4096)
            except (BlockingIOError, TimeoutError):
                return got
            fields = dict(line.split("=", 1) for line in data.decode().splitlines() if line)
            self.messages.append((time.monotonic(), fields))
            got.append(fields)

    def wait_for(
        self, key: str, timeout: float = 60.0, proc: subprocess.Popen | None = None
    ) -> dict[str, str]:
        """The first message with ``key``; fails early (with its stderr) if ``proc`` exits."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for m in self.drain(0.2):
                if key in m:
                    return m
            if proc is not None and proc.poll() is not None:
                err = proc.stderr.read() if proc.stderr else ""
                raise AssertionError(f"exited {proc.returncode} before {key}: {err[-2000:]}")
        raise AssertionError(f"no {key} notification within {timeout} s")

    def close(self) -> None:
        self.sock.close()


@pytest.fixture(params=["path", "abstract"])
def notify_socket(request, tmp_path: Path):
    s = NotifySocket(tmp_path / "notify" if request.param == "path" else None)
    yield s
    s.close()


def test_notifier_sends_each_message_to_the_socket(notify_socket: NotifySocket) -> None:
    t = [0.0]
    n = Notifier(notify_socket.name, watchdog_usec=2_000_000, clock=lambda: t[0])
    assert n.ready("up")
    assert n.watchdog()  # first ping at once
    t[0] = 0.5
    assert not n.watchdog()  # rate limit: half of the 2 s timeout
    t[0] = 1.0
    assert n.watchdog()
    assert n.stopping()
    got = notify_socket.drain(1.0)
    assert got == [{"READY": "1", "STATUS": "up"}, {"WATCHDOG": "1"}, {"WATCHDOG": "1"},
                   {"STOPPING": "1"}]  # fmt: skip


def test_notifier_from_env_honours_watchdog_pid(notify_socket: NotifySocket) -> None:
    env = {"NOTIFY_SOCKET": notify_socket.name, "WATCHDOG_USEC": "1000000"}
    assert Notifier.from_env(env).watchdog_enabled
    assert Notifier.from_env({**env, "WATCHDOG_PID": str(os.getpid())}).watchdog_enabled
    # the watchdog is meant for another process (a forking parent): we must not ping
    assert not Notifier.from_env({**env, "WATCHDOG_PID": "1"}).watchdog_enabled
    assert not Notifier.from_env({}).enabled
    assert Notifier.from_env({}).ready() is False  # no socket: a no-op, no error


def test_notifier_survives_a_vanished_supervisor(tmp_path: Path) -> None:
    n = Notifier(str(tmp_path / "gone"), watchdog_usec=10)
    assert n.ready() is False and n.watchdog() is False  # logged once, never raised


def _fifo_reader(path: Path) -> int:
    os.mkfifo(path)
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    fcntl.fcntl(fd, fcntl.F_SETPIPE_SZ, 4096)  # one page: a stalled reader blocks the writer soon
    return fd


def _read_all(fd: int) -> bytes:
    out = b""
    while True:
        try:
            chunk = os.read(fd, 65536)
        except BlockingIOError:
            return out
        if not chunk:
            return out
        out += chunk


def _queued(fd: int) -> int:
    import array
    import termios

    buf = array.array("i", [0])
    fcntl.ioctl(fd, termios.FIONREAD, buf)
    return buf[0]


@pytest.mark.slow
def test_watchdog_pings_come_from_the_loop_and_stop_when_it_hangs(
    write_config, tmp_path: Path
) -> None:
    """The log is a pipe the test reads: when the test stops reading, the loop blocks in its
    write (a hung SD card, say), and the pings must stop although the process is alive."""
    notify = NotifySocket(None)
    fifo = tmp_path / "robot.jsonl"
    fd = _fifo_reader(fifo)
    data = base_config(3, comms={"backend": "virtual", "settings": {"channel": "solo"}})
    data["log"] = {"fsync_interval": 0}
    cfg = write_config(data)
    env = {**os.environ, "NOTIFY_SOCKET": notify.name, "WATCHDOG_USEC": "400000"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "marabunta", "run", "--config", str(cfg), "--log", str(fifo)],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        ready = notify.wait_for("READY")
        assert "comms and body up" in ready.get("STATUS", "")
        # healthy: pings while we read the log
        log = b""
        pings = 0
        end = time.monotonic() + 60
        while pings < 5 and time.monotonic() < end:
            log += _read_all(fd)
            pings += sum("WATCHDOG" in m for m in notify.drain(0.1))
        assert pings >= 5
        status = notify.wait_for("STATUS")
        assert "ticks/s" in status["STATUS"] and "neighbours" in status["STATUS"]
        # stall: stop reading until the pipe is full, so the loop's next write blocks
        end = time.monotonic() + 60
        while _queued(fd) < 4096 - 600 and time.monotonic() < end:
            notify.drain(0.1)
        assert _queued(fd) >= 4096 - 600, "the pipe never filled"
        notify.drain(0.5)  # a tick already past its write may still ping once
        stalled = [m for m in notify.drain(3.0) if "WATCHDOG" in m]
        assert proc.poll() is None  # alive, just hung
        assert stalled == [], f"{len(stalled)} pings while the loop was blocked"
        # unblock: the loop resumes and so do the pings
        end = time.monotonic() + 60
        resumed = 0
        while resumed < 2 and time.monotonic() < end:
            log += _read_all(fd)
            resumed += sum("WATCHDOG" in m for m in notify.drain(0.1))
        assert resumed >= 2
        proc.send_signal(signal.SIGTERM)
        end = time.monotonic() + 30
        while proc.poll() is None and time.monotonic() < end:
            log += _read_all(fd)
            time.sleep(0.05)
        log += _read_all(fd)
        assert proc.wait(10) == 0, proc.stderr.read() if proc.stderr else ""
        notify.drain(0.5)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        os.close(fd)
        notify.close()
    assert any("STOPPING" in m for _, m in notify.messages)
    records = [line for line in log.decode().splitlines() if line]
    assert records[-1].startswith('{"type":"footer"')


@pytest.mark.slow
def test_stopping_is_sent_after_the_motors_stopped(
    write_config, tmp_path: Path, notify_socket: NotifySocket
) -> None:
    data = base_config(3, comms={"backend": "virtual", "settings": {"channel": "solo"}})
    cfg = write_config(data)
    env = {**os.environ, "NOTIFY_SOCKET": notify_socket.name, "WATCHDOG_USEC": "1000000"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "marabunta", "run", "--config", str(cfg), "--run-id", "stop"],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    log_path = tmp_path / "logs" / "stop" / "robot-3.jsonl"
    try:
        notify_socket.wait_for("READY")
        notify_socket.wait_for("WATCHDOG")
        proc.send_signal(signal.SIGTERM)
        notify_socket.wait_for("STOPPING")
        # read at the moment STOPPING arrived: the motors had already been stopped
        events = [r.get("event") for r in read_records(log_path) if r["type"] == "event"]
        assert "motors_stopped" in events
        assert proc.wait(20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
