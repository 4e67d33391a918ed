"""The eBot driver over real ptys against the emulated firmware (and a hostile one)."""

from __future__ import annotations

import itertools
import math
import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import serial

from marabunta.body.ebot import protocol
from marabunta.body.ebot.driver import DriverConfig, EbotDriver, HandshakeError
from marabunta.emulators.ebot import FirmwareHost, FirmwareOptions
from marabunta.errors import BodyError, DeviceUnavailable

REPO = Path(__file__).resolve().parent.parent


def wait_for(cond, timeout: float = 20.0, step: float = 0.01) -> bool:
    """Poll ``cond`` until true (generous timeouts: the CI machine is busy)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(step)
    return bool(cond())


@pytest.fixture
def host():
    h = FirmwareHost(speedup=1.0).start()
    yield h
    h.stop()


@pytest.fixture
def drivers():
    made: list[EbotDriver] = []

    def make(port: str, **cfg) -> EbotDriver:
        d = EbotDriver(DriverConfig(port=port, **cfg))
        made.append(d)
        return d

    yield make
    for d in made:
        d.close()


def started(make, bot, **cfg) -> EbotDriver:
    d = make(bot.port, **cfg)
    d.connect()
    d.start()
    return d


def test_handshake_over_a_pty(host, drivers, tmp_path: Path) -> None:
    bot = host.add(FirmwareOptions(robot_id=4), tmp_path / "ebot")
    d = drivers(bot.port)
    t0 = time.monotonic()
    assert d.connect() == "eBot-emu-4"
    # the API's fixed waits after <<1O (0.4 s) and F (0.2 s) are kept
    assert time.monotonic() - t0 >= 0.6
    fw = bot.firmware()
    assert fw.enabled and fw.opened and fw.streaming
    assert d.stats["handshakes"] == 1


def test_stream_is_parsed_at_the_real_rate(host, drivers, tmp_path: Path) -> None:
    bot = host.add(FirmwareOptions(), tmp_path / "ebot")
    d = started(drivers, bot)
    d.drain()
    assert wait_for(lambda: len(d.samples) >= 40)
    got = d.drain()
    stamps = [s.t_ms for s, _ in got]
    steps = sorted(b - a for a, b in itertools.pairwise(stamps))
    assert steps[len(steps) // 2] == 50  # the firmware's 50 ms period, none lost or doubled
    assert sum(d.stats[f"rejected_{r}"] for r in protocol.REASONS) == 0
    assert bot.stats["lines"] >= d.stats["samples"] > 0


def test_wheel_commands_reach_the_physics(host, drivers, tmp_path: Path) -> None:
    bot = host.add(FirmwareOptions(encoder_noise=0.0), tmp_path / "ebot")
    d = started(drivers, bot)
    assert d.wheels(0.5, -0.25)
    assert wait_for(lambda: (bot.truth().u_l, bot.truth().u_r) == (0.5, -0.25))
    time.sleep(0.5)  # > 5 τ_w: the wheels are at their targets
    d.drain()
    assert wait_for(lambda: len(d.samples) >= 2)
    sample, _ = d.drain()[-1]
    assert (sample.enc_left, sample.enc_right) == (150.0, -75.0)  # 0.5·0.3 m/s, -0.25·0.3
    # the keepalive holds the dead-man off while the link is healthy
    time.sleep(1.5)
    assert bot.firmware().deadman_fired == [] and d.stats["keepalives"] >= 5
    assert bot.truth().u_l == 0.5
    assert d.halt() and wait_for(lambda: bot.truth().u_l == 0.0)


def test_light_led_and_buzzer(host, drivers, tmp_path: Path) -> None:
    bot = host.add(FirmwareOptions(), tmp_path / "ebot")
    d = started(drivers, bot)
    assert wait_for(lambda: d.light() is not None)
    top, front = d.light()
    assert 0.0 <= top <= 1.0 and 0.0 <= front <= 1.0
    d.led(True)
    d.buzzer(250, 880)
    assert wait_for(lambda: bot.firmware().led and bot.firmware().buzzer == (250, 880))
    d.led(False)
    assert wait_for(lambda: not bot.firmware().led)
    with pytest.raises(ValueError, match="buzzer time"):
        d.buzzer(10**6, 440)


@pytest.mark.parametrize("kind", ["hangup", "mute"])
def test_reconnects_after_the_link_drops(host, drivers, tmp_path: Path, kind: str) -> None:
    bot = host.add(FirmwareOptions(), tmp_path / "ebot")
    d = started(drivers, bot, reconnect_min=0.1)
    d.wheels(0.4, 0.4)
    assert wait_for(lambda: d.stats["samples"] > 5)
    host_drop = bot.drop_link
    host_drop(kind, 1.5)
    assert wait_for(lambda: d.stats["link_drops"] == 1)
    assert wait_for(lambda: d.stats["reconnects"] == 1 and d.connected.is_set(), timeout=30)
    n = d.stats["samples"]
    assert wait_for(lambda: d.stats["samples"] > n + 5)
    assert d.stats["handshakes"] >= 2
    # the last wheel command is re-sent after the handshake: nothing lost but the outage
    assert wait_for(lambda: bot.truth().u_l == 0.4)
    assert d._thread is not None and d._thread.is_alive()


def test_motors_are_told_to_stop_when_the_stream_dies(host, drivers, tmp_path: Path) -> None:
    bot = host.add(FirmwareOptions(), tmp_path / "ebot")
    d = started(drivers, bot, stale_timeout=0.5)
    d.wheels(0.6, 0.6)
    assert wait_for(lambda: bot.truth().u_l == 0.6)
    t_quiet = bot.now()
    bot.drop_link("quiet", 3.0)  # it still hears us, but says nothing
    assert wait_for(lambda: d.stats["link_drops"] == 1)
    assert wait_for(lambda: bot.firmware().halts)
    fw = bot.firmware()
    # stale_timeout after the last line, which came at most one stream period before t_quiet
    assert len(fw.halts) == 1 and fw.halts[0] - t_quiet >= 0.5 - 0.05
    assert wait_for(lambda: bot.truth().u_l == 0.0)


def test_hostile_stream_is_counted_and_never_delivered(host, drivers, tmp_path: Path) -> None:
    bot = host.add(FirmwareOptions(), tmp_path / "ebot")
    d = started(drivers, bot, max_line=256)
    rng = random.Random(1)
    valid = bot.stream_line(bot.now()).rstrip(b"\n").split(b";")

    def variant(field: int, value: bytes) -> bytes:
        parts = list(valid)
        parts[field] = value
        return b"\n" + b";".join(parts) + b"\n"

    junk = [
        b"\n" + b"9" * 5000 + b"\n",  # overlong
        b"\n1;2;3\n",  # wrong field count
        variant(6, b"nan"),
        variant(4, b"inf"),
        variant(13, b"99999"),  # out of range
        variant(2, b"0x1f"),  # not numeric
    ]
    for _ in range(60):
        assert bot.master is not None
        noise = rng.randbytes(rng.randint(1, 300))
        burst = rng.choice(junk) if rng.random() < 0.6 else noise
        with bot.lock:  # between two of the firmware's own lines
            os.write(bot.master, burst)
        time.sleep(0.005)
    assert wait_for(lambda: all(d.stats[f"rejected_{r}"] > 0 for r in protocol.REASONS))
    n = d.stats["samples"]
    assert wait_for(lambda: d.stats["samples"] > n + 10)  # still streaming, still connected
    assert d.connected.is_set() and d._thread is not None and d._thread.is_alive()
    for s, _ in d.drain():
        values = (s.t_ms, *s.accel, *s.gyro, s.enc_left, s.enc_right, s.temp, s.voltage)
        assert all(math.isfinite(v) for v in values)
        assert abs(s.enc_left) <= 2000 and 0 <= s.ldr_top <= 1 and abs(s.gyro[2]) < 252


def test_nonexistent_port_is_device_unavailable(drivers, tmp_path: Path) -> None:
    d = drivers(str(tmp_path / "rfcomm9"))
    with pytest.raises(DeviceUnavailable, match=r"rfcomm9 cannot be opened: No such file"):
        d.connect()


@pytest.mark.parametrize("kind", ["directory", "regular-file", "dev-null"])
def test_a_port_that_is_no_device_is_a_mistake_naming_port(drivers, tmp_path, kind) -> None:
    """Exit 2 (BodyError), not 75: no restart turns a folder or /dev/null into a serial port."""
    port = {"directory": tmp_path, "regular-file": tmp_path / "f", "dev-null": "/dev/null"}[kind]
    if kind == "regular-file":
        (tmp_path / "f").write_text("")
    d = drivers(str(port))
    with pytest.raises(BodyError, match=r"is (a directory|a regular file|not a serial)") as info:
        d.connect()
    assert not isinstance(info.value, DeviceUnavailable) and info.value.key == "port"


def test_reconnect_keeps_trying_a_port_that_became_no_device(drivers, tmp_path) -> None:
    """Mid-run, a port path replaced by a regular file is retried like a missing device
    (the motors are already stopped), not an exception that ends the reader thread."""
    (tmp_path / "rfcomm0").write_text("")
    d = drivers(str(tmp_path / "rfcomm0"), reconnect_min=0.01, reconnect_max=0.01)
    opened = []
    real_open = d._open

    def counting_open():
        opened.append(1)
        if len(opened) == 3:
            d._closing.set()
        return real_open()

    d._open = counting_open  # type: ignore[method-assign]
    d._reconnect()  # returns once closing; must not raise
    assert len(opened) == 3 and d._link is None


def test_silent_device_fails_the_handshake_in_its_time_limit(host, drivers, tmp_path) -> None:
    bot = host.add(FirmwareOptions(silent=True), tmp_path / "ebot")
    d = drivers(bot.port, handshake_interval=0.25, handshake_attempts=4)
    t0 = time.monotonic()
    with pytest.raises(HandshakeError, match=r"did not answer the handshake within 1 s"):
        d.connect()
    elapsed = time.monotonic() - t0
    assert 1.0 <= elapsed < 1.0 + 5.0  # the limit, plus slack for a loaded machine only
    assert bot.stats["rx_bytes"] == 0 or bot.stats["commands"] == 0


def test_loop_url_opens_but_is_no_ebot(drivers) -> None:
    d = drivers("loop://", handshake_interval=0.1, handshake_attempts=2)
    with pytest.raises(HandshakeError, match="loop:// did not answer"):
        d.connect()


def test_socket_url_reaches_the_emulator(host, drivers, tmp_path: Path) -> None:
    """socket://host:port, through a TCP relay to the emulator's pty (loopback only)."""
    bot = host.add(FirmwareOptions(robot_id=9), tmp_path / "ebot")
    srv = socket.create_server(("127.0.0.1", 0))
    port = srv.getsockname()[1]
    stop = threading.Event()

    def relay() -> None:
        conn, _ = srv.accept()
        pty = serial.serial_for_url(bot.port, timeout=0.01)
        conn.settimeout(0.01)
        with conn, pty:
            while not stop.is_set():
                try:
                    data = conn.recv(4096)
                    if not data:
                        return
                    pty.write(data)
                except TimeoutError:
                    pass
                if pty.in_waiting:
                    conn.sendall(pty.read(pty.in_waiting))

    t = threading.Thread(target=relay, daemon=True)
    t.start()
    try:
        d = drivers(f"socket://127.0.0.1:{port}")
        assert d.connect() == "eBot-emu-9"
        d.start()
        assert wait_for(lambda: d.stats["samples"] > 3)
        d.wheels(0.3, 0.3)
        assert wait_for(lambda: bot.truth().u_r == 0.3)
    finally:
        stop.set()
        t.join(5)
        srv.close()


DRIVER_SCRIPT = """
import sys, time
from marabunta.body.ebot.driver import DriverConfig, EbotDriver
d = EbotDriver(DriverConfig(port=sys.argv[1]))
d.connect()
d.start()
d.wheels(0.5, 0.5)
print("driving", flush=True)
while True:
    time.sleep(1)
"""


@pytest.mark.slow
def test_deadman_stops_the_wheels_when_the_driver_process_dies(host, tmp_path: Path) -> None:
    bot = host.add(FirmwareOptions(), tmp_path / "ebot")
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(
        [sys.executable, "-c", DRIVER_SCRIPT, bot.port], stdout=subprocess.PIPE, env=env
    )
    try:
        assert proc.stdout is not None and proc.stdout.readline() == b"driving\n"
        assert wait_for(lambda: bot.truth().v_r > 0.14)
        rx0 = bot.firmware().last_wheels_rx
        assert wait_for(lambda: bot.firmware().last_wheels_rx != rx0)  # keepalives flow
        assert bot.firmware().deadman_fired == []
        t_kill = bot.now()
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert wait_for(lambda: bot.firmware().deadman_fired, timeout=10)
    fired = bot.firmware().deadman_fired[0]
    # the last keepalive came at most 0.2 s (+ a loaded machine's scheduling) before the
    # kill, and the dead-man fires exactly 0.5 s of firmware time after it
    assert 0.5 - 0.2 - 0.3 <= fired - t_kill <= 0.5 + 0.1
    assert wait_for(lambda: bot.now() > fired + 0.3)
    s = bot.truth()
    assert s.u_l == s.u_r == 0.0
    assert abs(s.v_r) < 0.15 * math.exp(-0.25 / 0.05)  # decayed with τ_w = 50 ms


class _SlowEnable:
    """A hand-written eBot on a real pty: it answers the query, and ``<<1E`` only from its
    ``answer_from``-th request on (a reply lost on the link, or a firmware slow to answer)."""

    def __init__(self, answer_from: int) -> None:
        self.master, slave = os.openpty()
        self.port = os.ttyname(slave)
        self._slave = slave
        self.answer_from = answer_from
        self.enables = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        buf = b""
        os.set_blocking(self.master, False)
        while not self._stop.is_set():
            try:
                buf += os.read(self.master, 256)
            except BlockingIOError:
                time.sleep(0.005)
                continue
            except OSError:
                return
            while len(buf) >= 4:
                cmd, buf = buf[:4], buf[4:]
                if cmd == protocol.QUERY:
                    os.write(self.master, b"eBot-hand-1\n")
                elif cmd == protocol.ENABLE:
                    self.enables += 1
                    if self.enables >= self.answer_from:
                        os.write(self.master, b">>1B\n")
                elif not cmd.startswith(b"<<"):
                    buf = cmd[1:] + buf  # resynchronise on the next command

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        os.close(self.master)
        os.close(self._slave)


@pytest.mark.parametrize(("answer_from", "ok"), [(2, True), (3, True), (4, False)])
def test_a_late_enable_reply_is_asked_again(drivers, answer_from: int, ok: bool) -> None:
    """<<1E is asked again, up to three times, before the start-up gives up (the eBot
    enables its sensors once however often it is asked)."""
    bot = _SlowEnable(answer_from)
    d = drivers(bot.port, enable_wait=0.3, open_wait=0.0, flush_wait=0.0)
    try:
        if ok:
            assert d.connect() == "eBot-hand-1"
            assert bot.enables == answer_from
        else:
            with pytest.raises(HandshakeError, match=r"did not confirm <<1E within 0.3 s \(3 "):
                d.connect()
            assert bot.enables == 3
    finally:
        d.close()  # before its pty goes
        bot.close()
