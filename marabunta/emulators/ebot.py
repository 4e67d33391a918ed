"""An emulated eBot: its firmware's serial protocol on a pseudo-terminal, over simulated physics.

A hardware double (:mod:`marabunta.emulators`): robot-side code never imports this
module (an import-linter contract); a robot whose config says
``body.settings.emulate: true`` starts it as a subprocess
(``python -m marabunta.emulators.ebot --pty-link PATH``) and opens PATH.
One :class:`FirmwareHost` serves any number of emulated robots from one selector
loop (one thread), each on its own pty, so the mock swarm hosts all of its eBots
in the launcher.

Protocol (what the eBot Python API speaks; commands carry no terminator):

- ``<<1?`` -> ``eBot-emu-<id>\\n``; ``<<1E`` -> ``>>1B\\n``; ``<<1O`` then ``F`` start the
  sensor stream (answered at any time, also while streaming, so a driver can redo the
  handshake after reconnecting).
- ``8w{L};{R}``: wheels, L and R = int((u + 2)·100) for u in [-1, 1] (200 = stop).
  ``2H`` halt (wheels to 0, LED off), ``2L``/``2l`` LED on/off, ``{n}B{ms};{Hz}``
  buzzer where chr(48 + n) is the first byte and n the length of the rest.
  Framing as this firmware reads it: ``<<1x`` is 4 bytes, ``F`` is 1, a leading
  ``2`` is followed by one command letter, any other leading byte c with
  1 <= ord(c) - 48 <= 64 by ord(c) - 48 bytes; any other byte is skipped (counted).
- every T_s = ``stream_period`` (firmware time) once started, one line (a host that
  ran late sends the lines it owes, each sampled at its own time, up to 20; it skips
  and counts older ones)
  ``t_ms;Ax;Ay;Az;Gx;Gy;Gz;US_rr;US_r;US_f;US_l;US_rl;US_b;enc_R;enc_L;LDR_top;LDR_front;
  temp;V;I\\n`` (see :meth:`EmulatedEbot.stream_line`).

Dynamics (exact; the heading loop of a tuner can be derived from it analytically):

- A wheel command received at firmware time t is applied at t + d (d = ``latency``,
  the link and motor-driver delay, a pure delay).  The applied fractions u_R, u_L set
  the wheel speed targets v*_i = u_i · v_max (v_max = ``top_speed``).
- Each wheel is a first-order lag with time constant τ_w (``wheel_tau``):
  dv_i/dt = (v*_i - v_i)/τ_w, integrated exactly (targets are piecewise constant).
- Kinematics: θ' = (v_R - v_L)/L, x' = ½(v_R + v_L) cos θ, y' = ½(v_R + v_L) sin θ
  (L = ``wheel_base``); θ exactly, x and y by the midpoint rule in steps of at most
  ``substep``.  So the turn rate r = (v_R - v_L)/L obeys dr/dt = (r* - r)/τ_w with
  r* = v_max (u_R - u_L)/L: from a commanded turn rate to the heading the plant is

      G(s) = e^{-s d} / (s (τ_w s + 1))     (d = 0.03 s, τ_w = 0.05 s by default)

  up to the wheel-command quantisation (steps of 0.01 in u) and the stream's sampling:
  the heading is only seen through the gyro line every T_s (= 0.05 s by default),
  a sample of the state at the instant the line is sent.
- Dead-man: if no wheel command (``8w``) arrives for ``deadman`` = 0.5 s, both targets
  drop to 0 at exactly t_last + 0.5 (the wheels then decay with τ_w).
- Without ``arena`` there is no collision: the walls of the arena [0, W] x [0, H] are
  only seen.  With ``arena: FILE`` (:mod:`marabunta.arena`, the ``sim`` body's physics)
  the robot is a disc of ``radius`` m: a sub-step that would make it overlap a wall or
  an obstacle leaves x, y where they are (the treads slip: wheel speeds, encoders and
  heading go on), and each new contact counts one ``collisions``.

Sensors (seeded Gaussian noise, ``random.Random(seed)``):

- gyro: Gz = (r·180/π + b_z + n)·130.5 counts, b_z = ``gyro_bias`` (°/s), n ~ N(0,
  ``gyro_noise``²); Gx, Gy are bias-free noise; clipped to int16.  Counterclockwise is
  positive (z up).
- accelerometer (16384 counts per g): Ax = forward acceleration, Ay = centripetal
  v·r, Az = 1 g, each plus noise ``accel_noise`` (g).
- encoders: v_i in mm/s plus noise ``encoder_noise`` (mm/s), rounded to integers.
- rangefinders at -90°, -45°, 0°, 45°, 90°, 180° from the heading (right, front right,
  front, front left, left, back: :data:`marabunta.arena.SONAR_BEARINGS`),
  ``sensor_radius`` from the centre: distance to the first wall (or, with an arena, wall
  or obstacle) along the ray in mm plus noise ``range_noise``; ``range_max`` (2500 mm)
  when nothing is within range.
- light: LDR_top = ambient + noise; LDR_front = ambient·(0.5 + 0.5 cos β) + noise with β
  the angle between the heading and the bearing to the lamp at (``lamp_x``, ``lamp_y``).
- temperature 25 °C, battery 7.4 V sagging 0.2 V at full draw, current 0.12 A plus
  0.5 A at full speed on both wheels.

Time: firmware time is a :class:`~marabunta.runtime.clock.Clock`'s monotonic time
minus the boot instant, so it runs ``speedup`` times faster than real time, like the
mock swarm's robots.  Faults (:meth:`EmulatedEbot.drop_link`): ``hangup`` closes the
pty (the device node disappears; a fresh pty and the same symlink come back after
the outage), ``mute`` keeps the pty but reads and answers nothing, and ``quiet``
still obeys commands but sends nothing (a half-broken link).
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import logging
import math
import os
import random
import selectors
import signal
import sys
import threading
import time
import tty
from collections import deque
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Literal

from marabunta.arena import EBOT_RADIUS, SONAR_BEARINGS, Arena, load_arena
from marabunta.errors import ConfigError
from marabunta.runtime.clock import Clock

log = logging.getLogger(__name__)

G = 9.80665  # m/s² per g
INT16 = 32767
#: rangefinder directions relative to the heading, in the stream's order
RANGE_ANGLES = SONAR_BEARINGS
MAX_INPUT = 4096  # bytes of unframed input kept (a flood of garbage cannot grow memory)
MAX_OUTPUT = 8192  # bytes queued towards the pty before lines are dropped
MAX_BACKLOG = 20  # stream lines a late host still sends (older ones are skipped)
WHEEL_RX_KEPT = 4096  # wheel command receipt times kept (at 20 Hz, the last 200 s)
CONTACT_RELEASE = 0.01  # m clear of contact that ends a contact (as the sim body's)
LINE_TRUTH_KEPT = 1200  # true states kept at the stream lines' instants (at 20 Hz, 60 s)

Fault = Literal["hangup", "mute", "quiet"]


@dataclass(frozen=True)
class FirmwareOptions:
    """One emulated eBot (SI units unless the name says otherwise)."""

    wheel_base: float = 0.1  # L (m)
    top_speed: float = 0.3  # v_max, wheel speed at |u| = 1 (m/s)
    wheel_tau: float = 0.05  # τ_w, wheel speed first-order lag (s)
    latency: float = 0.03  # d, command -> motors pure delay (s)
    stream_period: float = 0.05  # T_s (s)
    deadman: float = 0.5  # s without a wheel command before the wheels stop
    substep: float = 0.01  # largest integration step for x, y (s)
    gyro_scale: float = 130.5  # counts per °/s
    gyro_bias: float = 1.2  # b_z (°/s)
    gyro_noise: float = 0.3  # °/s
    accel_scale: float = 16384.0  # counts per g
    accel_noise: float = 0.01  # g
    encoder_noise: float = 4.0  # mm/s
    range_noise: float = 5.0  # mm
    range_max: float = 2500.0  # mm reported when no echo
    sensor_radius: float = 0.05  # m from the centre to a rangefinder
    arena_width: float = 10.0  # W (m)
    arena_height: float = 10.0  # H (m)
    arena: str = ""  # arena file: walls and obstacles seen and solid ("": the W x H walls)
    radius: float = EBOT_RADIUS  # the robot as a disc among the arena's obstacles (m)
    lamp_x: float = 5.0
    lamp_y: float = 5.0
    ambient: float = 0.6  # light level 0..1
    light_noise: float = 0.01
    x: float = 5.0  # initial pose (m, m, degrees)
    y: float = 5.0
    heading: float = 0.0
    seed: int = 0
    robot_id: int = 0
    silent: bool = False  # never answer anything (a dead or wrong device)

    def check(self) -> None:
        for name in ("wheel_base", "top_speed", "wheel_tau", "stream_period", "deadman"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)!r}")
        if not 0 <= self.latency < self.deadman:
            raise ValueError(f"latency must be in [0, deadman), got {self.latency}")
        if not 0 < self.substep <= self.stream_period:
            raise ValueError(f"substep must be in (0, stream_period], got {self.substep}")
        if not self.radius > 0:
            raise ValueError(f"radius must be positive, got {self.radius}")


@dataclass
class Truth:
    """The emulated robot's true state (what tests compare the driver's estimates with)."""

    t: float = 0.0  # firmware time (s)
    x: float = 0.0
    y: float = 0.0
    theta: float = 0.0  # unwrapped heading (rad)
    v_r: float = 0.0  # wheel speeds (m/s)
    v_l: float = 0.0
    u_r: float = 0.0  # applied wheel fractions
    u_l: float = 0.0

    @property
    def heading(self) -> float:
        """θ wrapped to [-π, π)."""
        return (self.theta + math.pi) % (2.0 * math.pi) - math.pi


class DiffDrive:
    """Differential-drive physics, exact for piecewise-constant wheel targets."""

    def __init__(self, o: FirmwareOptions, arena: Arena | None = None) -> None:
        self.o = o
        self.s = Truth(x=o.x, y=o.y, theta=math.radians(o.heading))
        self._a_sub = math.exp(-o.substep / o.wheel_tau)
        self.arena = arena
        self.touching = False
        self.collisions = 0
        self.min_clearance = math.inf  # true clearance of the robot's edge (m)
        if arena is not None:
            clear = arena.clearance(o.x, o.y) - o.radius
            if clear < 0:
                raise ValueError(
                    f"the start ({o.x:g}, {o.y:g}) is inside an obstacle or a "
                    f"wall of {arena.source}"
                )
            self.min_clearance = clear

    def integrate(self, t_end: float) -> None:
        """Advance the state to firmware time ``t_end`` with the current targets."""
        s, o = self.s, self.o
        tau, vmax, base, sub = o.wheel_tau, o.top_speed, o.wheel_base, o.substep
        tr, tl = vmax * s.u_r, vmax * s.u_l
        v_r, v_l, theta, x, y, t = s.v_r, s.v_l, s.theta, s.x, s.y, s.t
        cos, sin = math.cos, math.sin
        arena = self.arena
        guard = arena is not None and (
            self.touching or arena.clearance(x, y) - o.radius <= vmax * (t_end - t) + 1e-9
        )
        while t_end - t > 1e-12:
            h = min(sub, t_end - t)
            a = self._a_sub if h == sub else math.exp(-h / tau)
            # ∫v dt over the step for v' = (v* - v)/τ:  v* h + (v - v*) τ (1 - e^{-h/τ})
            s_r = tr * h + (v_r - tr) * tau * (1.0 - a)
            s_l = tl * h + (v_l - tl) * tau * (1.0 - a)
            v_r = tr + (v_r - tr) * a
            v_l = tl + (v_l - tl) * a
            d_theta = (s_r - s_l) / base
            mid = theta + 0.5 * d_theta
            ds = 0.5 * (s_r + s_l)
            if guard:
                x, y = self._guarded(x, y, x + ds * cos(mid), y + ds * sin(mid))
            else:
                x += ds * cos(mid)
                y += ds * sin(mid)
            theta += d_theta
            t += h
        s.v_r, s.v_l, s.theta, s.x, s.y, s.t = v_r, v_l, theta, x, y, max(t, t_end)
        if arena is not None and not guard:
            self.min_clearance = min(self.min_clearance, arena.clearance(x, y) - o.radius)

    def _guarded(self, x: float, y: float, nx: float, ny: float) -> tuple[float, float]:
        """One sub-step's move, refused if the disc would overlap the arena (a new
        contact is a collision); as the ``sim`` body's."""
        assert self.arena is not None
        clear = self.arena.clearance(nx, ny) - self.o.radius
        if clear < 0:
            if not self.touching:
                self.touching = True
                self.collisions += 1
                log.info("eBot %d: collision at (%.3f, %.3f)", self.o.robot_id, x, y)
            self.min_clearance = min(self.min_clearance, 0.0)
            return x, y
        self.min_clearance = min(self.min_clearance, clear)
        if self.touching and clear > CONTACT_RELEASE:
            self.touching = False
        return nx, ny

    def accel(self) -> float:
        """Forward acceleration now (m/s²)."""
        s, o = self.s, self.o
        return 0.5 * ((o.top_speed * s.u_r - s.v_r) + (o.top_speed * s.u_l - s.v_l)) / o.wheel_tau


def _arena(path: str) -> Arena | None:
    """The arena file ``path`` names ("" for none); ValueError with its one-line problem."""
    if not path:
        return None
    try:
        return load_arena(path)
    except ConfigError as err:
        raise ValueError(str(err)) from None


def _i16(value: float) -> int:
    return max(-INT16 - 1, min(INT16, round(value)))


def ray_to_walls(x: float, y: float, angle: float, width: float, height: float) -> float:
    """Distance from (x, y) along ``angle`` to the first wall of [0, W] x [0, H] (inf if none)."""
    dx, dy = math.cos(angle), math.sin(angle)
    best = math.inf
    for pos, d, lo, hi, other, od, olo, ohi in (
        (x, dx, 0.0, width, y, dy, 0.0, height),
        (y, dy, 0.0, height, x, dx, 0.0, width),
    ):
        if abs(d) < 1e-12:
            continue
        for wall in (lo, hi):
            t = (wall - pos) / d
            if t > 1e-9 and t < best and olo <= other + t * od <= ohi:
                best = t
    return best


@dataclass
class FirmwareState:
    """Protocol state of one emulated firmware."""

    enabled: bool = False  # saw <<1E
    opened: bool = False  # saw <<1O
    streaming: bool = False  # saw F after <<1O
    led: bool = False
    buzzer: tuple[int, int] | None = None  # (ms, Hz) of the last buzzer command
    last_wheels_rx: float | None = None  # firmware time of the last 8w command
    deadman_at: float | None = None
    deadman_fired: list[float] = field(default_factory=list)  # firmware times it fired
    halts: list[float] = field(default_factory=list)  # firmware times 2H arrived


class EmulatedEbot:
    """One emulated eBot: firmware protocol, physics and sensors, served on a pty."""

    def __init__(
        self,
        options: FirmwareOptions,
        clock: Clock,
        link: Path | None = None,
        lock: threading.RLock | None = None,
    ) -> None:
        options.check()
        self.o = options
        self.lock = lock or threading.RLock()  # the host's: public methods are thread-safe
        self.clock = clock
        self.boot = clock.monotonic()
        self.link = Path(link) if link is not None else None
        self.rng = random.Random(options.seed)
        self.arena = _arena(options.arena)
        self.drive = DiffDrive(options, self.arena)
        self.fw = FirmwareState()
        self._wheel_rx: deque[float] = deque(maxlen=WHEEL_RX_KEPT)  # 8w receipt times
        # (t_ms, x, y, θ, v_R, v_L) at each stream line's instant, for truth_at_line
        self._line_truth: deque[tuple[int, float, float, float, float, float]] = deque(
            maxlen=LINE_TRUTH_KEPT
        )
        self.pending: deque[tuple[float, float, float]] = deque()  # (t_apply, u_l, u_r)
        self.stream_start = 0.0  # firmware time of F; line k is due at start + k·T_s
        self.stream_k = 0
        self.inbuf = bytearray()
        self.outbuf = bytearray()
        self.stats = {
            "rx_bytes": 0,
            "commands": 0,
            "wheel_commands": 0,
            "bad_commands": 0,
            "skipped_bytes": 0,
            "lines": 0,
            "lines_skipped": 0,
            "tx_dropped_bytes": 0,
            "hangups": 0,
        }
        self.master: int | None = None
        self.slave: int | None = None
        self.slave_path = ""
        self.fault: Fault | None = None
        self.fault_until = math.inf
        self._host: FirmwareHost | None = None
        self.open_pty()

    # -- time -------------------------------------------------------------------
    def now(self) -> float:
        """Firmware time (s since boot, accelerated by the clock's speed-up)."""
        return self.clock.monotonic() - self.boot

    def real_delay(self, fw_seconds: float) -> float:
        """Real seconds until ``fw_seconds`` of firmware time have passed."""
        return fw_seconds / self.clock.speedup

    # -- pty --------------------------------------------------------------------
    def open_pty(self) -> None:
        """A fresh pty; the emulator keeps its own slave fd so the master never sees EIO."""
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line discipline: bytes as the firmware sends them
        os.set_blocking(master, False)
        self.master, self.slave = master, slave
        self.slave_path = os.ttyname(slave)
        self.inbuf.clear()
        self.outbuf.clear()
        if self.link is not None:
            tmp = self.link.with_name(self.link.name + ".tmp")
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
            tmp.symlink_to(self.slave_path)
            tmp.replace(self.link)  # atomic: the link never points nowhere while up

    def close_pty(self) -> None:
        for fd in (self.master, self.slave):
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self.master = self.slave = None

    @property
    def port(self) -> str:
        """The path a driver opens: the symlink if there is one, else the slave device."""
        return str(self.link) if self.link is not None else self.slave_path

    # -- faults -----------------------------------------------------------------
    def drop_link(self, kind: Fault = "hangup", duration: float = 1.0) -> None:
        """Drop the link for ``duration`` firmware seconds (from any thread)."""
        with self.lock:
            self._drop_link(kind, duration)
        if self._host is not None:
            self._host.wake()

    def _drop_link(self, kind: Fault, duration: float) -> None:
        t = self.now()
        self._catch_up(t)
        self.advance(t)
        self.fault = kind
        self.fault_until = t + duration
        if kind != "quiet":
            self.fw.enabled = self.fw.opened = self.fw.streaming = False
        if kind == "hangup":
            self.stats["hangups"] += 1
            if self._host is not None:
                self._host.unregister(self)
            self.close_pty()
            if self.link is not None:
                with contextlib.suppress(FileNotFoundError):
                    self.link.unlink()
        log.info("eBot %d: link %s for %.2f s", self.o.robot_id, kind, duration)

    def _end_fault(self) -> None:
        self.outbuf.clear()
        if self.fault == "quiet":  # the stream resumes now: what was lost stays lost
            t = self.now()
            self.stream_k = math.floor((t - self.stream_start) / self.o.stream_period) + 1
        if self.fault == "hangup":
            self.open_pty()
            if self._host is not None:
                self._host.register(self)
        else:
            self.inbuf.clear()
        self.fault = None
        self.fault_until = math.inf
        log.info("eBot %d: link back on %s", self.o.robot_id, self.slave_path)

    # -- physics ----------------------------------------------------------------
    def advance(self, t: float) -> None:
        """Integrate to firmware time ``t``, applying delayed commands and the dead-man."""
        d, fw = self.drive, self.fw
        while True:
            t_cmd = self.pending[0][0] if self.pending else math.inf
            t_dead = fw.deadman_at if fw.deadman_at is not None else math.inf
            t_evt = min(t_cmd, t_dead)
            if t_evt > t:
                break
            d.integrate(t_evt)
            if t_cmd <= t_dead:
                _, d.s.u_l, d.s.u_r = self.pending.popleft()
            else:
                d.s.u_l = d.s.u_r = 0.0
                fw.deadman_fired.append(t_dead)
                fw.deadman_at = None
                log.debug("eBot %d: dead-man stop at %.3f", self.o.robot_id, t_dead)
        d.integrate(t)

    def truth(self) -> Truth:
        """A copy of the true state now (from any thread)."""
        with self.lock:
            t = self.now()
            self._catch_up(t)
            self.advance(t)
            return replace(self.drive.s)

    def arena_stats(self) -> dict[str, float | int]:
        """Collisions counted and the least true clearance of the robot's edge (m) so far
        (an empty mapping without an arena)."""
        with self.lock:
            if self.arena is None:
                return {}
            self.advance(self.now())
            return {"collisions": self.drive.collisions, "min_clearance": self.drive.min_clearance}

    def firmware(self) -> FirmwareState:
        """A copy of the protocol state (from any thread)."""
        with self.lock:
            t = self.now()
            self._catch_up(t)
            self.advance(t)
            fw = self.fw
            return replace(fw, deadman_fired=list(fw.deadman_fired), halts=list(fw.halts))

    def truth_at_line(self, t_ms: int) -> Truth | None:
        """The true state at the instant of the stream line stamped ``t_ms`` (one of the
        last ``LINE_TRUTH_KEPT``), or None: a test's reference for the estimate made from
        that line, exact however late the test reads it."""
        with self.lock:
            for k, x, y, theta, v_r, v_l in reversed(self._line_truth):
                if k == t_ms:
                    return Truth(t_ms * 1e-3, x, y, theta, v_r, v_l)
                if k < t_ms:
                    break
        return None

    def wheels_received(self, since: float = -math.inf) -> list[float]:
        """Firmware times at which wheel commands (``8w``) arrived, from ``since`` on (the
        last ``WHEEL_RX_KEPT``): a test's measure of the link delay, sample to command."""
        with self.lock:
            return [t for t in self._wheel_rx if t >= since]

    # -- firmware input ---------------------------------------------------------
    def feed(self, data: bytes, t: float) -> None:
        """Bytes received at firmware time ``t``: frame and execute complete commands."""
        self.stats["rx_bytes"] += len(data)
        buf = self.inbuf
        buf += data
        i, n = 0, len(buf)
        while i < n:
            c = buf[i]
            if c == 0x3C:  # '<'
                if n - i < 4:
                    break
                if buf[i + 1 : i + 3] == b"<1":
                    self._handshake(bytes(buf[i : i + 4]), t)
                    i += 4
                else:
                    self.stats["skipped_bytes"] += 1
                    i += 1
            elif c == 0x46:  # 'F'
                self.stats["commands"] += 1
                if self.fw.opened:
                    self.fw.streaming = True
                    self.stream_start, self.stream_k = t, 0
                i += 1
            elif c == 0x32:  # '2' + one command letter
                if n - i < 2:
                    break
                self._short(chr(buf[i + 1]), t)
                i += 2
            elif 1 <= c - 48 <= 64:
                length = c - 48
                if n - i < 1 + length:
                    break
                self._long(bytes(buf[i + 1 : i + 1 + length]), t)
                i += 1 + length
            else:
                self.stats["skipped_bytes"] += 1
                i += 1
        del buf[:i]
        if len(buf) > MAX_INPUT:
            self.stats["skipped_bytes"] += len(buf)
            buf.clear()

    def _handshake(self, cmd: bytes, t: float) -> None:
        self.stats["commands"] += 1
        if cmd == b"<<1?":
            self.send(f"eBot-emu-{self.o.robot_id}\n".encode())
        elif cmd == b"<<1E":
            self.fw.enabled = True
            self.send(b">>1B\n")
        elif cmd == b"<<1O":
            self.fw.opened = self.fw.enabled
        else:
            self.stats["bad_commands"] += 1

    def _short(self, letter: str, t: float) -> None:
        self.stats["commands"] += 1
        if letter == "H":
            self.pending.append((t + self.o.latency, 0.0, 0.0))
            self.fw.led = False
            self.fw.halts.append(t)
        elif letter == "L":
            self.fw.led = True
        elif letter == "l":
            self.fw.led = False
        else:
            self.stats["bad_commands"] += 1

    def _long(self, payload: bytes, t: float) -> None:
        self.stats["commands"] += 1
        kind, args = payload[:1], payload[1:].split(b";")
        try:
            values = [int(a) for a in args]
        except ValueError:
            values = []
        if kind == b"w" and len(values) == 2 and all(100 <= v <= 300 for v in values):
            u_l, u_r = ((v - 200) / 100.0 for v in values)
            self.advance(t)
            self.pending.append((t + self.o.latency, u_l, u_r))
            self.fw.last_wheels_rx = t
            self._wheel_rx.append(t)
            self.fw.deadman_at = t + self.o.deadman
            self.stats["wheel_commands"] += 1
        elif kind == b"B" and len(values) == 2 and all(v >= 0 for v in values):
            self.fw.buzzer = (values[0], values[1])
        else:
            self.stats["bad_commands"] += 1

    # -- firmware output --------------------------------------------------------
    def send(self, data: bytes) -> None:
        if len(self.outbuf) + len(data) > MAX_OUTPUT:
            self.stats["tx_dropped_bytes"] += len(data)
            return
        self.outbuf += data
        self.flush()

    def flush(self) -> None:
        """Write queued output; what the pty cannot take now stays queued (bounded)."""
        if self.master is None or not self.outbuf:
            return
        try:
            n = os.write(self.master, self.outbuf)
        except BlockingIOError:
            return
        except OSError as err:
            log.debug("eBot %d: write failed: %s", self.o.robot_id, err)
            self.stats["tx_dropped_bytes"] += len(self.outbuf)
            self.outbuf.clear()
            return
        del self.outbuf[:n]

    def stream_line(self, t: float) -> bytes:
        """The sensor line for firmware time ``t`` (the state is advanced to ``t`` first)."""
        self.advance(t)
        o, s, g = self.o, self.drive.s, self.rng.gauss
        t_ms = int(t * 1000.0)
        self._line_truth.append((t_ms, s.x, s.y, s.theta, s.v_r, s.v_l))
        r = (s.v_r - s.v_l) / o.wheel_base
        v = 0.5 * (s.v_r + s.v_l)
        ka, kg, i16 = o.accel_scale, o.gyro_scale, _i16
        ax = i16((self.drive.accel() / G + g(0.0, o.accel_noise)) * ka)
        ay = i16((v * r / G + g(0.0, o.accel_noise)) * ka)
        az = i16((1.0 + g(0.0, o.accel_noise)) * ka)
        gx = i16(g(0.0, o.gyro_noise) * kg)
        gy = i16(g(0.0, o.gyro_noise) * kg)
        gz = i16((math.degrees(r) + o.gyro_bias + g(0.0, o.gyro_noise)) * kg)
        ranges = []
        seen = None if self.arena is None else self.arena.sonar(s.x, s.y, s.theta, o.sensor_radius)
        for i, a in enumerate(RANGE_ANGLES):
            if seen is not None:
                dist = float(seen[i]) * 1000.0
            else:
                ang = s.theta + a
                sx = s.x + o.sensor_radius * math.cos(ang)
                sy = s.y + o.sensor_radius * math.sin(ang)
                dist = ray_to_walls(sx, sy, ang, o.arena_width, o.arena_height) * 1000.0
            mm = dist + g(0.0, o.range_noise)
            ranges.append(round(o.range_max) if not mm < o.range_max else max(0, round(mm)))
        enc_r = round(s.v_r * 1000.0 + g(0.0, o.encoder_noise))
        enc_l = round(s.v_l * 1000.0 + g(0.0, o.encoder_noise))
        bearing = math.atan2(o.lamp_y - s.y, o.lamp_x - s.x)
        top = min(1.0, max(0.0, o.ambient + g(0.0, o.light_noise)))
        front = o.ambient * (0.5 + 0.5 * math.cos(bearing - s.theta)) + g(0.0, o.light_noise)
        front = min(1.0, max(0.0, front))
        draw = (abs(s.v_r) + abs(s.v_l)) / (2.0 * o.top_speed)
        temp = 25.0 + g(0.0, 0.05)
        volts = 7.4 - 0.2 * draw + g(0.0, 0.005)
        amps = 0.12 + 0.5 * draw + g(0.0, 0.005)
        fields_ = (
            f"{t_ms};{ax};{ay};{az};{gx};{gy};{gz};"
            + ";".join(str(m) for m in ranges)
            + f";{enc_r};{enc_l};{top:.3f};{front:.3f};{temp:.2f};{volts:.3f};{amps:.3f}\n"
        )
        return fields_.encode()

    # -- host loop hooks --------------------------------------------------------
    def on_readable(self) -> None:
        if self.master is None:
            return
        try:
            data = os.read(self.master, 4096)
        except BlockingIOError:
            return
        except OSError as err:
            if err.errno != errno.EIO:
                log.warning("eBot %d: read failed: %s", self.o.robot_id, err)
            return
        if self.fault == "mute" or self.o.silent:
            return  # a stuck link: bytes vanish
        if self.fault == "quiet":
            self.outbuf.clear()  # it hears, but what it says is lost
            self.feed(data, self.now())
            self.outbuf.clear()
            return
        t = self.now()
        self._catch_up(t)
        self.feed(data, t)

    def _catch_up(self, t: float) -> None:
        """Send the stream lines due by firmware time ``t``, each sampled at its own time
        (so a line never carries a later state), before anything advances the state to t."""
        if not self.fw.streaming or self.o.silent or self.fault in ("hangup", "mute", "quiet"):
            return
        period = self.o.stream_period
        due = math.floor((t - self.stream_start) / period + 1e-9)  # index of the last due line
        if due - self.stream_k >= MAX_BACKLOG:  # a host far behind skips, and counts it
            skip = due - self.stream_k - MAX_BACKLOG + 1
            self.stream_k += skip
            self.stats["lines_skipped"] += skip
        while self.stream_k <= due:
            self.send(self.stream_line(self.stream_start + self.stream_k * period))
            self.stats["lines"] += 1
            self.stream_k += 1

    def service(self, t: float) -> float:
        """Do what is due at firmware time ``t``; return the next firmware time to wake."""
        if self.fault is not None:
            if t < self.fault_until:
                self.advance(t)
                return self.fault_until
            self._end_fault()
        if self.fw.streaming and not self.o.silent:
            self._catch_up(t)
            self.flush()
            return self.stream_start + self.stream_k * self.o.stream_period
        self.advance(t)
        self.flush()
        return t + self.o.stream_period

    def close(self) -> None:
        self.close_pty()
        if self.link is not None:
            with contextlib.suppress(FileNotFoundError):
                if self.link.is_symlink():
                    self.link.unlink()


class FirmwareHost:
    """Serves many emulated eBots from one selector loop in one thread."""

    def __init__(self, speedup: float = 1.0, clock: Clock | None = None) -> None:
        self.clock = clock or Clock(speedup)
        self.robots: list[EmulatedEbot] = []
        self.selector = selectors.DefaultSelector()
        self.lock = threading.RLock()
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self.selector.register(self._wake_r, selectors.EVENT_READ, None)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._faults: deque[tuple[Fault, float]] = deque()

    def add(self, options: FirmwareOptions, link: str | Path | None = None) -> EmulatedEbot:
        """A new emulated eBot on its own pty (``link``: a symlink to make to its slave)."""
        with self.lock:
            path = Path(link) if link is not None else None
            bot = EmulatedEbot(options, self.clock, path, self.lock)
            bot._host = self
            self.robots.append(bot)
            self.register(bot)
        self.wake()
        return bot

    def register(self, bot: EmulatedEbot) -> None:
        assert bot.master is not None
        self.selector.register(bot.master, selectors.EVENT_READ, bot)

    def unregister(self, bot: EmulatedEbot) -> None:
        if bot.master is not None:
            with contextlib.suppress(KeyError, ValueError):
                self.selector.unregister(bot.master)

    def request_fault(self, kind: Fault, duration: float) -> None:
        """Drop every robot's link at the next loop turn (safe from a signal handler)."""
        self._faults.append((kind, duration))
        self.wake()

    def wake(self) -> None:
        with contextlib.suppress(BlockingIOError, OSError):
            os.write(self._wake_w, b"x")

    def run(self, until: float | None = None, parent: int | None = None) -> None:
        """Serve until :meth:`stop`, ``until`` real seconds from now, or process ``parent``
        is no longer this process's parent (it died: orphans do not outlive robots)."""
        end = math.inf if until is None else time.monotonic() + until
        while not self._stop.is_set() and time.monotonic() < end:
            if parent is not None and os.getppid() != parent:
                log.warning("parent process %d is gone; stopping", parent)
                break
            with self.lock:
                while self._faults:
                    kind, duration = self._faults.popleft()
                    for bot in self.robots:
                        bot._drop_link(kind, duration)
                wake_real = math.inf
                for bot in self.robots:
                    t = bot.now()
                    nxt = bot.service(t)
                    wake_real = min(wake_real, bot.real_delay(nxt - t))
            timeout = max(0.0, min(wake_real, end - time.monotonic(), 0.5))
            for key, _ in self.selector.select(timeout):
                if key.data is None:
                    with contextlib.suppress(BlockingIOError):
                        os.read(self._wake_r, 4096)
                    continue
                with self.lock:
                    key.data.on_readable()

    def start(self) -> FirmwareHost:
        """Serve from a daemon thread."""
        self._thread = threading.Thread(target=self.run, name="ebot-firmware", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self.wake()
        if self._thread is not None:
            self._thread.join(5.0)
        with self.lock:
            for bot in self.robots:
                self.unregister(bot)
                bot.close()
        self.selector.close()
        for fd in (self._wake_r, self._wake_w):
            with contextlib.suppress(OSError):
                os.close(fd)

    def __enter__(self) -> FirmwareHost:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


# -- command line ---------------------------------------------------------------
def _option_args(ap: argparse.ArgumentParser) -> None:
    for f in fields(FirmwareOptions):
        if f.name == "robot_id":
            continue
        flag = "--" + f.name.replace("_", "-")
        if f.type in ("bool", bool):
            ap.add_argument(flag, action="store_true", help=f"(default {f.default})")
        elif f.type in ("str", str):
            ap.add_argument(flag, default=f.default, help=f"(default {f.default!r})")
        else:
            conv = int if f.type in ("int", int) else float
            ap.add_argument(flag, type=conv, default=f.default, help=f"(default {f.default})")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m marabunta.emulators.ebot",
        description="Emulated eBot firmware on pseudo-terminals (one per --pty-link). "
        "SIGUSR1 hangs the links up for --fault-duration s, SIGUSR2 mutes them.",
    )
    ap.add_argument("--pty-link", action="append", required=True, metavar="PATH",
                    help="symlink to create to a pty slave; repeat for several robots")  # fmt: skip
    ap.add_argument("--speedup", type=float, default=1.0, help="firmware clock speed-up")
    ap.add_argument("--origin", type=float, default=None, help="clock origin, unix time")
    ap.add_argument("--fault-duration", type=float, default=1.0, metavar="S",
                    help="firmware seconds a signalled fault lasts")  # fmt: skip
    ap.add_argument("--duration", type=float, default=None, help="real seconds to serve")
    ap.add_argument("--robot-id", type=int, default=0, help="id of the first robot")
    ap.add_argument("--exit-with-parent", action="store_true",
                    help="stop when the process that started this one dies")  # fmt: skip
    _option_args(ap)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="ebot-firmware %(levelname)s: %(message)s")
    base = {f.name: getattr(args, f.name) for f in fields(FirmwareOptions) if f.name != "robot_id"}
    host = FirmwareHost(clock=Clock(args.speedup, origin=args.origin))
    try:
        for i, link in enumerate(args.pty_link):
            opts = FirmwareOptions(**{**base, "seed": args.seed + i, "robot_id": args.robot_id + i})
            host.add(opts, link)
    except (OSError, ValueError) as err:
        print(f"ebot-firmware: error: {err}", file=sys.stderr)
        host.stop()
        return 2

    def on_fault(signum: int, _frame: object) -> None:
        host.request_fault("hangup" if signum == signal.SIGUSR1 else "mute", args.fault_duration)

    def on_stop(_signum: int, _frame: object) -> None:
        host._stop.set()
        host.wake()

    signal.signal(signal.SIGUSR1, on_fault)
    signal.signal(signal.SIGUSR2, on_fault)
    signal.signal(signal.SIGTERM, on_stop)
    signal.signal(signal.SIGINT, on_stop)
    print("ready " + " ".join(bot.port for bot in host.robots), flush=True)
    try:
        host.run(args.duration, parent=os.getppid() if args.exit_with_parent else None)
    finally:
        host.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
