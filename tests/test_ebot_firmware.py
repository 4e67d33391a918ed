"""The emulated eBot firmware: physics against closed forms and an ODE solver, sensors
against hand geometry, protocol framing, and the process mode on real ptys."""

from __future__ import annotations

import math
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import serial
from scipy.integrate import solve_ivp

from marabunta.emulators.ebot import EmulatedEbot, FirmwareOptions, ray_to_walls
from marabunta.runtime.clock import Clock, ManualClock

QUIET = {
    "gyro_noise": 0.0,
    "accel_noise": 0.0,
    "encoder_noise": 0.0,
    "range_noise": 0.0,
    "light_noise": 0.0,
}


@pytest.fixture
def make_bot():
    bots: list[EmulatedEbot] = []

    def make(**opts) -> tuple[EmulatedEbot, ManualClock]:
        clock = ManualClock()
        bot = EmulatedEbot(FirmwareOptions(**{"x": 1.0, "y": 1.0, **opts}), clock)
        bots.append(bot)
        return bot, clock

    yield make
    for b in bots:
        b.close()


def read_output(bot: EmulatedEbot, quiet: float = 0.2) -> bytes:
    """What the firmware sent, read from the far end of its pty until it has been quiet
    for ``quiet`` s (the kernel hands pty bytes over asynchronously)."""
    assert bot.slave is not None
    out = b""
    while select.select([bot.slave], [], [], quiet)[0]:
        out += os.read(bot.slave, 65536)
    return out


def test_straight_run_matches_the_first_order_wheels(make_bot) -> None:
    bot, _ = make_bot(latency=0.03, wheel_tau=0.05, top_speed=0.3)
    bot.feed(b"8w300;300", 0.0)
    d, tau, vmax = 0.03, 0.05, 0.3
    bot.advance(0.02)
    assert bot.drive.s.v_r == 0.0 and bot.drive.s.x == 1.0  # the pure delay
    t = 0.4
    bot.advance(t)
    s = bot.drive.s
    tt = t - d
    assert s.v_r == pytest.approx(vmax * (1 - math.exp(-tt / tau)), rel=1e-12)
    # x(t) = x0 + v_max [t' - τ (1 - e^{-t'/τ})]
    assert s.x == pytest.approx(1.0 + vmax * (tt - tau * (1 - math.exp(-tt / tau))), rel=1e-12)
    assert s.y == 1.0 and s.theta == 0.0


def test_spin_in_place_matches_the_heading_plant(make_bot) -> None:
    # G(s) = e^{-sd}/(s(τ_w s + 1)) from r* = v_max (u_R - u_L)/L to θ
    bot, _ = make_bot(latency=0.03, wheel_tau=0.05, top_speed=0.3, wheel_base=0.1)
    bot.feed(b"8w100;300", 0.0)  # u_L = -1, u_R = 1: r* = 0.3·2/0.1 = 6 rad/s
    t = 0.45
    bot.advance(t)
    tt = t - 0.03
    expected = 6.0 * (tt - 0.05 * (1 - math.exp(-tt / 0.05)))
    assert bot.drive.s.theta == pytest.approx(expected, rel=1e-12)
    assert (bot.drive.s.x, bot.drive.s.y) == pytest.approx((1.0, 1.0), abs=1e-12)


def test_arc_matches_an_ode_solver(make_bot) -> None:
    o = {"latency": 0.0, "wheel_tau": 0.05, "top_speed": 0.3, "wheel_base": 0.1}
    bot, _ = make_bot(heading=30.0, **o)
    bot.feed(b"8w240;290", 0.0)  # u_L = 0.4, u_R = 0.9
    t_end = 0.45
    bot.advance(t_end)

    def f(_t, z):
        _x, _y, th, vr, vl = z
        return [
            0.5 * (vr + vl) * math.cos(th),
            0.5 * (vr + vl) * math.sin(th),
            (vr - vl) / 0.1,
            (0.27 - vr) / 0.05,
            (0.12 - vl) / 0.05,
        ]

    ref = solve_ivp(f, (0, t_end), [1, 1, math.radians(30), 0, 0], rtol=1e-11, atol=1e-12)
    x, y, th, vr, vl = ref.y[:, -1]
    s = bot.drive.s
    assert s.theta == pytest.approx(th, abs=1e-9)
    assert (s.v_r, s.v_l) == pytest.approx((vr, vl), abs=1e-9)
    assert math.hypot(s.x - x, s.y - y) < 1e-5  # midpoint rule, 10 ms steps


def test_deadman_stops_the_wheels_half_a_second_after_the_last_command(make_bot) -> None:
    bot, _ = make_bot()
    for t in (0.0, 0.3, 0.6):
        bot.feed(b"8w300;300", t)
    bot.advance(1.09)
    assert bot.drive.s.u_r == 1.0 and bot.fw.deadman_fired == []
    bot.advance(1.2)
    assert bot.fw.deadman_fired == [pytest.approx(1.1)]
    assert bot.drive.s.u_r == 0.0 and bot.drive.s.u_l == 0.0
    # from 1.1 s on the wheels decay with τ_w: v(1.2) = v(1.1)·e^{-0.1/τ}
    v_at_stop = 0.3 * (1 - math.exp(-(1.1 - 0.03) / 0.05))  # full speed applied from 0.03 s
    assert bot.drive.s.v_r == pytest.approx(v_at_stop * math.exp(-0.1 / 0.05), rel=1e-9)


def test_halt_led_buzzer_and_framing_of_split_garbled_input(make_bot) -> None:
    bot, _ = make_bot()
    stream = b"\x00zz<<1?8w250;2" + b"502L8B500;440" + b"8w999;200" + b"2H2l2Q"
    for i in range(0, len(stream), 3):  # arrives in 3-byte pieces
        bot.feed(stream[i : i + 3], 0.0)
    assert bot.stats["wheel_commands"] == 1
    assert bot.fw.buzzer == (500, 440)
    assert bot.stats["bad_commands"] == 2  # 8w999;200 and 2Q
    assert bot.stats["skipped_bytes"] == 3
    assert bot.fw.led is False  # 2L then 2H (LED off) then 2l
    assert read_output(bot) == b"eBot-emu-0\n"
    bot.advance(1.0)
    assert bot.drive.s.u_r == 0.0  # halted


def test_stream_starts_after_the_handshake_and_carries_the_state(make_bot) -> None:
    bot, clock = make_bot(**QUIET, gyro_bias=1.2)
    assert bot.service(0.0) and read_output(bot) == b""  # no stream before the handshake
    bot.feed(b"<<1E<<1O", 0.0)
    assert read_output(bot) == b">>1B\n"
    bot.feed(b"8w250;300", 0.0)  # u_L = 0.5, u_R = 1
    bot.feed(b"F", 0.3)
    clock.advance(0.3)
    bot.service(0.3)
    line = read_output(bot)
    parts = line.rstrip(b"\n").split(b";")
    assert len(parts) == 20 and line.endswith(b"\n")
    s = bot.truth()
    assert int(parts[0]) == 300
    r = (s.v_r - s.v_l) / 0.1
    assert int(parts[6]) == round((math.degrees(r) + 1.2) * 130.5)
    assert int(parts[3]) == 16384 and int(parts[4]) == 0
    assert (int(parts[13]), int(parts[14])) == (round(s.v_r * 1000), round(s.v_l * 1000))
    assert 0.0 <= float(parts[15]) <= 1.0 and 0.0 <= float(parts[16]) <= 1.0


def test_rangefinders_see_the_arena_walls(make_bot) -> None:
    bot, _ = make_bot(**QUIET, arena_width=3.0, arena_height=2.0, x=1.0, y=0.5, heading=0.0)
    bot.fw.streaming = True
    parts = bot.stream_line(0.0).split(b";")
    ranges = [int(p) for p in parts[7:13]]
    r = 0.05
    # the eBot's sonars: right (-90°), front right (-45°), front, front left, left, back.
    # right: wall y=0 at 0.5 - r; front: x=3 at 2 - r; left: y=2 at 1.5 - r; back: x=0
    assert ranges[0] == round((0.5 - r) * 1000)
    assert ranges[2] == round((2.0 - r) * 1000)
    assert ranges[4] == round((1.5 - r) * 1000)
    assert ranges[5] == round((1.0 - r) * 1000)
    # front right (-45°) from the sensor at (1 + r/√2, 0.5 - r/√2) hits y = 0 first, front
    # left (+45°) from (1 + r/√2, 0.5 + r/√2) hits y = 2 first (at x = 2.5)
    assert ranges[1] == round((0.5 - r / math.sqrt(2)) * math.sqrt(2) * 1000)
    assert ranges[3] == round((1.5 - r / math.sqrt(2)) * math.sqrt(2) * 1000)
    assert ray_to_walls(5.0, 5.0, 0.0, 3.0, 2.0) == math.inf  # outside, pointing away
    far, _ = make_bot(**QUIET, arena_width=10.0, arena_height=10.0, x=5.0, y=5.0)
    assert far.stream_line(0.0).split(b";")[7:13] == [b"2500"] * 6  # nothing within 2.5 m


def test_noise_is_seeded(make_bot) -> None:
    a, _ = make_bot(seed=4)
    b, _ = make_bot(seed=4)
    c, _ = make_bot(seed=5)
    la = [a.stream_line(0.05 * i) for i in range(5)]
    assert la == [b.stream_line(0.05 * i) for i in range(5)]
    assert la != [c.stream_line(0.05 * i) for i in range(5)]


def test_firmware_time_follows_the_speedup() -> None:
    bot = EmulatedEbot(FirmwareOptions(), Clock(speedup=20.0))
    try:
        t0, r0 = bot.now(), time.monotonic()
        time.sleep(0.05)
        rate = (bot.now() - t0) / (time.monotonic() - r0)
        assert 15 < rate <= 20.0 + 1e-6
        assert bot.real_delay(1.0) == pytest.approx(0.05)
    finally:
        bot.close()


def _handshake(port: str) -> serial.Serial:
    s = serial.serial_for_url(port, baudrate=115200, timeout=5)
    s.write(b"<<1?")
    assert s.readline().startswith(b"eBot-emu-")
    s.write(b"<<1E")
    assert s.readline() == b">>1B\n"
    s.write(b"<<1OF")
    return s


@pytest.mark.slow
def test_process_mode_serves_several_ptys_and_drops_links_on_signal(tmp_path: Path) -> None:
    links = [tmp_path / "ebot-a", tmp_path / "ebot-b"]
    cmd = [sys.executable, "-m", "marabunta.emulators.ebot", "--speedup", "2"]
    cmd += ["--fault-duration", "1.0", "--robot-id", "7"]
    for link in links:
        cmd += ["--pty-link", str(link)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().split() == ["ready", *map(str, links)]
        ports = [_handshake(str(link)) for link in links]
        lines = [p.readline() for p in ports]
        assert all(len(line.split(b";")) == 20 for line in lines)
        assert os.readlink(links[0]) != os.readlink(links[1])
        proc.send_signal(signal.SIGUSR1)  # hang up both links for 1 s of firmware time
        with pytest.raises(serial.SerialException):
            while True:
                ports[0].read(4096)
        deadline = time.monotonic() + 30
        while not links[0].exists() and time.monotonic() < deadline:
            time.sleep(0.02)
        again = _handshake(str(links[0]))  # a fresh pty behind the same path
        assert len(again.readline().split(b";")) == 20
        for p in (*ports, again):
            p.close()
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10) == 0
    assert not any(link.is_symlink() for link in links)


def test_a_late_host_sends_the_lines_it_owes_at_their_own_times(make_bot) -> None:
    bot, _ = make_bot(**QUIET)
    bot.feed(b"<<1E<<1O", 0.0)
    bot.feed(b"8w300;300", 0.0)
    bot.feed(b"F", 0.0)
    read_output(bot)
    bot.service(0.32)  # the host woke late: lines were due at 0, 0.05, ..., 0.30
    lines = read_output(bot).splitlines()
    assert [int(line.split(b";")[0]) for line in lines] == [0, 50, 100, 150, 200, 250, 300]
    # each carries the state at its own time: v(t) = v_max (1 - e^{-(t - d)/τ}) for t > d
    for line in lines:
        t = int(line.split(b";")[0]) / 1000
        v = 0.0 if t < 0.03 else 0.3 * (1 - math.exp(-(t - 0.03) / 0.05))
        assert int(line.split(b";")[13]) == round(v * 1000)
    bot.service(10.0)  # far behind: at most 20 lines, the rest skipped and counted
    assert len(read_output(bot).splitlines()) == 20
    assert bot.stats["lines_skipped"] == 200 - 6 - 20
