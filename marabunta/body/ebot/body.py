"""The ``ebot`` body: the serial driver, the Kalman localiser and the heading PID, composed.

Per stream sample (every ~50 ms, in the driver's reader thread)::

    localiser:  predict over the sample's dt from the robot's t_ms (with the wheel
                command in force, from when it was sent: the send placed on the
                robot's clock by LinkClock), update from gyro z and the encoders
    heading loop (once command() has set a target θ*, v):
                ω = PID(wrap(θ* − θ̂), dt) limited to ±max_turn_rate,
                (u_L, u_R) = wheel_fractions(v, ω) (rotation first), sent as ``8w``

The runtime's tick only reads :meth:`pose` and sets the target with :meth:`command`: the
heading loop runs at the stream's rate, the loop ``marabunta tune`` tunes (it drives
the same body through :meth:`turn` and :meth:`wait_sample`), so tuned gains hold
whatever the runtime's control period.

Start-up: open the port (or start the emulated firmware first, ``emulate: true``), do
the handshake, then hold the wheels still until the localiser has the gyro bias.
filterpy (with scipy) is imported here, by the localiser, and nowhere else on the robot
side, and only for ``localiser: {engine: filterpy}``.  PID gains are
``kp``, ``ti``, ``td`` of ``body.settings``, or the file ``gains_file`` names once it
exists (YAML
written by ``marabunta tune``: a mapping with at least kp, ti, td).
"""

from __future__ import annotations

import logging
import math
import select
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Literal

from marabunta import files, yamlsafe
from marabunta.arena import readings
from marabunta.body.base import Body
from marabunta.body.ebot import protocol
from marabunta.body.ebot.driver import DriverConfig, EbotDriver
from marabunta.body.ebot.protocol import Sample, StreamFormat
from marabunta.control.pid import Gains, HeadingPID
from marabunta.errors import BodyError, DeviceUnavailable
from marabunta.geometry import POSITION_LIMIT, Pose, RangeReading
from marabunta.localisation.localiser import KalmanOptions, Localiser, engine_class
from marabunta.schema import Invalid, check_seconds

log = logging.getLogger(__name__)

EMULATOR_MODULE = "marabunta.emulators.ebot"  # started as a process, never imported
# s between samples beyond which the localiser re-synchronises its time (the robot
# rebooted, or a long outage): shorter gaps (samples a busy link or host dropped) are
# predicted through with the wheel command in force
MAX_GAP = 5.0


class LinkClock:
    """The robot's clock seen from ours: offset = local time − robot time of the fastest
    recent sample (the least of t_rx − t_ms over the last two blocks of ``block``
    samples), so a late-read sample does not move it and slow drift renews it.

    It places a command's send on the robot's clock, where the localiser needs it."""

    def __init__(self, block: int = 40) -> None:
        self.block = block
        self._prev = math.inf  # least of the last full block
        self._cur = math.inf  # least of the block being filled
        self._n = 0

    def add(self, t_robot: float, t_local: float) -> None:
        self._cur = min(self._cur, t_local - t_robot)
        self._n += 1
        if self._n >= self.block:
            self._prev, self._cur, self._n = self._cur, math.inf, 0

    def reset(self) -> None:
        """Forget the offset (the robot rebooted: its clock started again)."""
        self._prev = self._cur = math.inf
        self._n = 0

    def robot_time(self, t_local: float) -> float | None:
        """Robot time (s) at local time ``t_local``, or None before any sample."""
        offset = min(self._prev, self._cur)
        return None if offset == math.inf else t_local - offset


#: every wait and timeout of the eBot's settings: (upper bound in clock s, 0 allowed).
#: The sleeps of a (re)connect (enable, open, flush) are short; the others bound how long
#: start-up or a dead link may take before it is reported.
WAITS: dict[str, tuple[float, bool]] = {
    "handshake_interval": (10.0, False),
    "enable_wait": (10.0, False),
    "open_wait": (10.0, True),
    "flush_wait": (10.0, True),
    "keepalive": (0.5, False),  # and under the firmware's 0.5 s dead-man: check() below
    "stale_timeout": (600.0, False),
    "reconnect_min": (600.0, False),
    "reconnect_max": (600.0, False),
    "calibration_timeout": (600.0, False),
}
MAX_HANDSHAKE = 600.0
"""Longest the handshake may wait for an answer, ``handshake_interval × handshake_attempts``."""
MAX_TI = 1e4
"""Largest integral time Ti (s): beyond, the integral term is nil at any eBot's time scale."""
MAX_TD = 100.0
"""Largest derivative time Td (s)."""


def check_gains(ti: float, td: float) -> None:
    """Ti in (0, MAX_TI] and Td in [0, MAX_TD] s, from the settings or a gains file."""
    check_seconds("ti", ti, MAX_TI)
    check_seconds("td", td, MAX_TD, zero=True)


@dataclass(frozen=True)
class EbotOptions:
    """``body.settings`` of an eBot (SI units and radians unless the name says otherwise)."""

    port: str = "/dev/rfcomm0"  # device path or pyserial URL (loop://, socket://host:port)
    baudrate: int = 115200
    # start the emulated firmware as a subprocess on a pty and drive it (port is ignored)
    emulate: bool = False
    emulator_args: list[str] = field(default_factory=list)  # extra emulator command-line args
    handshake_interval: float = 0.5  # s between <<1? queries
    handshake_attempts: int = 40
    enable_wait: float = 1.0
    open_wait: float = 0.4
    flush_wait: float = 0.2
    keepalive: float = 0.2  # s; the firmware's dead-man fires after 0.5 s
    stale_timeout: float = 1.0
    reconnect_min: float = 0.25
    reconnect_max: float = 5.0
    max_line: int = 256
    gyro_scale: float = 130.5  # counts per °/s
    gyro_sign: Literal[1, -1] = 1  # +1: counter-clockwise yaw reads positive
    accel_scale: float = 16384.0  # counts per g
    no_echo_mm: float = 2450.0
    wheel_base: float = 0.1  # L (m); also the localiser's
    top_speed: float = 0.3  # wheel speed at a command of ±1 (m/s)
    max_turn_rate: float = 4.0  # PID output limit (rad/s); the gyro reads up to 4.36
    kp: float = 3.0  # PID, standard form Kp (e + ∫e/Ti + Td de/dt); the original eBot's
    ti: float = 11.0
    td: float = 0.01
    gains_file: str | None = None  # YAML from `marabunta tune`; overrides kp, ti, td if there
    localiser: KalmanOptions = field(default_factory=KalmanOptions)
    calibration_timeout: float = 10.0  # s to collect the stationary gyro samples
    x: float = 0.0  # initial pose (m, m, degrees)
    y: float = 0.0
    heading: float = 0.0

    def check(self) -> None:
        positive = (
            "gyro_scale", "accel_scale", "wheel_base", "top_speed", "max_turn_rate", "kp",
        )  # fmt: skip
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise Invalid(name, f"must be a positive number, got {value!r}")
        for name, (high, zero) in WAITS.items():
            check_seconds(name, getattr(self, name), high, zero=zero)
        check_gains(self.ti, self.td)
        for name in ("x", "y"):  # a start the wire format cannot carry
            value = getattr(self, name)
            if not -POSITION_LIMIT <= value <= POSITION_LIMIT:
                span = f"{-POSITION_LIMIT:g} to {POSITION_LIMIT:g} m"
                raise Invalid(name, f"must be from {span}, got {value!r}")
        if not 1 <= self.handshake_attempts <= 1000:
            raise Invalid(
                "handshake_attempts", f"must be from 1 to 1000, got {self.handshake_attempts}"
            )
        limit = self.handshake_interval * self.handshake_attempts
        if limit > MAX_HANDSHAKE:
            raise Invalid(
                "handshake_attempts",
                f"times handshake_interval must be at most {MAX_HANDSHAKE:g} s, got {limit:g} s",
            )
        if self.reconnect_min > self.reconnect_max:
            raise Invalid(
                "reconnect_min",
                f"must not exceed reconnect_max ({self.reconnect_max:g} s), "
                f"got {self.reconnect_min!r}",
            )
        if self.max_line < 32:
            raise Invalid("max_line", f"must be at least 32 bytes, got {self.max_line}")
        if not self.keepalive < 0.5:
            raise Invalid("keepalive", f"must be under the 0.5 s dead-man, got {self.keepalive}")
        if self.localiser.wheel_base not in (KalmanOptions.wheel_base, self.wheel_base):
            raise Invalid("localiser.wheel_base", "is taken from body.settings.wheel_base")
        if self.gains_file is not None and Path(self.gains_file).is_absolute():
            read_gains(Path(self.gains_file))  # a relative one once resolve() has placed it

    def resolve(self, base_dir: Path) -> EbotOptions:
        """Paths relative to the config file's folder (config.py calls this)."""
        if self.gains_file is None or Path(self.gains_file).is_absolute():
            return self
        resolved = replace(self, gains_file=str(base_dir / Path(self.gains_file).expanduser()))
        resolved.check()
        return resolved

    def gains(self) -> tuple[float, float, float]:
        """(Kp, Ti, Td): the gains file's if one is named and exists, else the settings'."""
        if self.gains_file is not None:
            tuned = read_gains(Path(self.gains_file))
            if tuned is not None:
                return tuned
            log.warning("gains file %s not found (not tuned yet?): using kp %g, ti %g, td %g",
                        self.gains_file, self.kp, self.ti, self.td)  # fmt: skip
        return self.kp, self.ti, self.td

    def driver_config(self, port: str) -> DriverConfig:
        """The driver's link settings on ``port``: every :class:`DriverConfig` field these
        options also have (:data:`LINK_SETTINGS`), the driver's defaults for the rest."""
        return DriverConfig(port=port, **{name: getattr(self, name) for name in LINK_SETTINGS})

    def stream_format(self) -> StreamFormat:
        return StreamFormat(
            gyro_scale=self.gyro_scale,
            accel_scale=self.accel_scale,
            no_echo_mm=self.no_echo_mm,
            max_wheel_mm_s=max(2000.0, 4000.0 * self.top_speed),
        )


#: the DriverConfig fields that body.settings sets (the others keep the driver's defaults)
LINK_SETTINGS = tuple(
    f.name
    for f in fields(DriverConfig)
    if f.name != "port" and f.name in EbotOptions.__dataclass_fields__
)

MAX_GAINS_BYTES = 64 << 10
"""A gains file ``marabunta tune`` writes is a few hundred bytes."""


def read_gains(path: Path) -> tuple[float, float, float] | None:
    """(Kp, Ti, Td) from a gains file, None if it does not exist (yet: ``marabunta tune``
    writes it); Invalid("gains_file", ...) when it exists but is unusable.

    Read as the config file is (:func:`marabunta.yamlsafe.load_file`): a FIFO, a device,
    a huge file, an alias bomb or deep nesting is refused, never read or walked."""
    try:
        data = yamlsafe.load_file(path, MAX_GAINS_BYTES)
    except files.FileMissing:
        return None
    except files.FileProblem as err:
        raise Invalid("gains_file", f"cannot use {path}: it {err}") from None
    except yamlsafe.YamlError as err:
        raise Invalid("gains_file", f"{path} is not valid YAML: {err}") from None
    if not isinstance(data, dict):
        raise Invalid("gains_file", f"{path} must hold a mapping with kp, ti and td")
    values = []
    for key in ("kp", "ti", "td"):
        v = data.get(key)
        if (
            not isinstance(v, (int, float))
            or isinstance(v, bool)
            or not math.isfinite(v)
            or v < 0
            or (key != "td" and v == 0)
        ):
            raise Invalid("gains_file", f"{path}: {key} must be a positive number, got {v!r}")
        values.append(float(v))
    try:
        check_gains(values[1], values[2])
    except Invalid as err:
        raise Invalid("gains_file", f"{path}: {err}") from None
    return values[0], values[1], values[2]


class _Emulator:
    """The emulated firmware as a child process on a fresh pty (robot side: a subprocess)."""

    def __init__(self, robot_id: int, o: EbotOptions, timeout: float = 60.0) -> None:
        self.dir = Path(tempfile.mkdtemp(prefix="marabunta-ebot-"))
        self.port = str(self.dir / "ebot")
        cmd = [
            sys.executable, "-m", EMULATOR_MODULE, "--pty-link", self.port,
            "--robot-id", str(robot_id), "--seed", str(robot_id), "--exit-with-parent",
            "--x", repr(o.x), "--y", repr(o.y), "--heading", repr(o.heading),
            "--wheel-base", repr(o.wheel_base), "--top-speed", repr(o.top_speed),
            *o.emulator_args,
        ]  # fmt: skip
        self.proc = subprocess.Popen(
            cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE
        )
        assert self.proc.stdout is not None and self.proc.stderr is not None
        ready, _, _ = select.select([self.proc.stdout], [], [], timeout)
        line = self.proc.stdout.readline(256) if ready else b""
        if not line.startswith(b"ready"):
            self._stop()  # ended: its stderr is at EOF, read before the pipes are closed
            err = self.proc.stderr.read(1 << 16).decode(errors="replace")
            status = self.proc.returncode
            self.close()
            tail = (err.strip().splitlines() or ["no output"])[-1][:200]
            if not ready:
                raise DeviceUnavailable(
                    f"the emulated eBot did not start within {timeout:g} s", key="emulate"
                )
            # status 2: it refused its arguments (emulator_args, or the pose it was given)
            key = "emulator_args" if status == 2 and o.emulator_args else "emulate"
            raise BodyError(f"the emulated eBot did not start (exit {status}): {tail}", key=key)

    def _stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()

    def close(self) -> None:
        self._stop()
        for stream in (self.proc.stdout, self.proc.stderr):
            if stream is not None:
                stream.close()
        shutil.rmtree(self.dir, ignore_errors=True)


class EbotBody(Body):
    """An eBot over Bluetooth serial (or the emulated firmware on a pty)."""

    Options = EbotOptions

    @classmethod
    def preload(cls, options: EbotOptions) -> None:
        """The localiser engine's module (filterpy's brings filterpy and scipy)."""
        engine_class(options.localiser.engine)

    def __init__(
        self, robot_id: int, options: EbotOptions, clock: Callable[[], float] = time.monotonic
    ) -> None:
        super().__init__(robot_id, options, clock)
        o = options
        # first, before any link or emulator: the engine's import (filterpy and scipy,
        # about a second) would otherwise stall the reader, holding the GIL mid-stream
        start = Pose(o.x, o.y, math.radians(o.heading))
        self.localiser = Localiser(replace(o.localiser, wheel_base=o.wheel_base), start)
        self._emulator = _Emulator(robot_id, o) if o.emulate else None
        port = self._emulator.port if self._emulator else o.port
        self.driver = EbotDriver(o.driver_config(port), clock, o.stream_format())
        try:
            self.identity = self.driver.connect()
            kp, ti, td = o.gains()
            self.pid = HeadingPID(
                Gains.standard(kp, ti, td),
                output_limits=(-o.max_turn_rate, o.max_turn_rate),
                clock=clock,
            )
            self._gyro = o.gyro_sign * math.pi / 180.0  # °/s -> rad/s, CCW positive
            self._last_t_ms: int | None = None
            self._wheel_speeds: tuple[float, float] = (0.0, 0.0)  # commanded (v_R, v_L) m/s
            self._sent_at: float | None = None  # robot time (s) _wheel_speeds was sent
            self._link_clock = LinkClock()
            self._pose = start
            self._target: tuple[float, float] | None = None  # (θ*, v) of the heading loop
            self._counts = {
                "samples_used": 0,
                "time_resyncs": 0,
                "wheel_commands": 0,
                "backlog_samples": 0,
            }
            self._pid_dt = 0.0  # robot time since the heading loop last acted
            self._lock = threading.Lock()
            self._sampled = threading.Condition(self._lock)
            self._waiting = 0  # threads in _wait_sampled: notify only when one is
            self.driver.on_sample = self._on_sample
            self.driver.start()
            self._calibrate()
        except BaseException:
            self.driver.close()
            if self._emulator is not None:
                self._emulator.close()
            raise
        self._refresh_stats()

    def _calibrate(self) -> None:
        """Hold still until the localiser has averaged the stationary gyro (its bias)."""
        timeout = self.options.calibration_timeout
        end = self.clock() + timeout
        with self._sampled:
            while not self.localiser.calibrated:
                if self.clock() > end:
                    got = self._counts["samples_used"]
                    raise DeviceUnavailable(
                        f"eBot on {self.driver.config.port}: no gyro bias after {timeout:g} s "
                        f"({got} stationary samples; is the robot standing still and streaming?)"
                    )
                self._wait_sampled(self.driver.config.poll)
        log.info("robot %d: %s, gyro bias %.4f rad/s", self.robot_id, self.identity,
                 self.localiser.ekf.bias)  # fmt: skip

    def _on_sample(self, sample: Sample, t_rx: float, newest: bool = True) -> None:
        """One stream sample (reader thread): localise, then one step of the heading loop.

        After a stall of this process the queued samples arrive together: each is
        localised, but only the newest drives the heading loop, so no command goes out
        late (the localiser predicts with each command from its send time, placed on the
        robot's clock by :class:`LinkClock`)."""
        with self._sampled:
            loc = self.localiser
            t_ms = sample.t_ms
            last, self._last_t_ms = self._last_t_ms, t_ms
            dt = 0.0 if last is None else (t_ms - last) * 1e-3
            if not 0.0 < dt <= MAX_GAP:
                if last is not None:
                    self._counts["time_resyncs"] += 1  # robot rebooted or a long outage
                    self._link_clock.reset()
                    self._sent_at = None
                if loc.calibrated:
                    self.pid.reset()  # no derivative or integral across the gap
                    self._pid_dt = 0.0
                    return
                dt = 1e-3
            t_robot = t_ms * 1e-3
            self._link_clock.add(t_robot, t_rx)
            # when the command in force was sent, from the previous sample (its interval's
            # start); unknown (never sent, or before a resync): long before
            sent = -MAX_GAP if self._sent_at is None else self._sent_at - (t_robot - dt)
            self._pose = loc.step(
                dt,
                sample.gyro[2] * self._gyro,
                sample.enc_right * 1e-3,
                sample.enc_left * 1e-3,
                command=self._wheel_speeds,
                lag=sent,
            )
            self._counts["samples_used"] += 1
            self._pid_dt += dt
            if self._target is not None and loc.calibrated:
                if newest:
                    heading, speed = self._target
                    omega = self.pid.update(heading, self._pose.heading, dt=self._pid_dt)
                    self._pid_dt = 0.0
                    self._drive(speed, omega)
                else:
                    self._counts["backlog_samples"] += 1
            else:
                self._pid_dt = 0.0
            if self._waiting:
                self._sampled.notify_all()

    def _wait_sampled(self, timeout: float) -> None:
        """Wait for the next sample's notify (the caller holds the lock)."""
        self._waiting += 1
        try:
            self._sampled.wait(timeout)
        finally:
            self._waiting -= 1

    def _drive(self, speed: float, omega: float) -> None:
        """Send (v, ω) as wheel fractions (rotation first); the caller holds the lock."""
        o = self.options
        u_l, u_r = protocol.wheel_fractions(speed, omega, o.wheel_base, o.top_speed)
        # the localiser predicts with what the firmware applies: the command's whole codes
        code_l, code_r = protocol.speed_code(u_l), protocol.speed_code(u_r)
        top = o.top_speed
        speeds = (protocol.decode_wheels(code_r) * top, protocol.decode_wheels(code_l) * top)
        self.driver.wheel_codes(code_l, code_r)
        self._commanded(speeds)
        self._counts["wheel_commands"] += 1

    def _commanded(self, speeds: tuple[float, float]) -> None:
        """Note the wheel speeds (v_R, v_L) just sent and, if they changed, their send
        time on the robot's clock (an unchanged command is not sent again by the driver)."""
        if speeds != self._wheel_speeds:
            self._wheel_speeds = speeds
            self._sent_at = self._link_clock.robot_time(self.clock())

    def _refresh_stats(self) -> None:
        self.stats = {
            **self.driver.stats,
            **self._counts,
            **{f"pid_{k}": v for k, v in self.pid.stats.items()},
            **{f"kalman_{k}": v for k, v in self.localiser.ekf.stats.items()},
        }

    # -- Body interface --------------------------------------------------------
    def pose(self) -> Pose:
        self._check_open()
        with self._lock:
            return self._pose

    def command(self, heading: float, speed: float) -> None:
        """Set the heading loop's target; the next stream sample acts on it."""
        self._check_open()
        with self._lock:
            self._target = (heading, speed)

    def stop(self) -> None:
        if self._closed:
            return
        with self._lock:
            self._target = None
            self.driver.halt()
            self._commanded((0.0, 0.0))
            self.pid.reset()
        self._refresh_stats()

    # -- tuning: the heading loop opened -------------------------------------------
    def turn(self, omega: float, speed: float = 0.0) -> None:
        """Drive at turn rate ``omega`` (rad/s) and ``speed`` directly, with no heading loop
        (until the next :meth:`command`): what the relay experiment of ``tune`` does."""
        self._check_open()
        with self._lock:
            self._target = None
            self.pid.reset()
            self._drive(speed, omega)

    def wait_sample(self, timeout: float) -> tuple[float, Pose] | None:
        """Wait up to ``timeout`` clock seconds for the next localised stream sample;
        return its robot time (s) and the pose estimate after it, or None."""
        self._check_open()
        end = self.clock() + timeout
        with self._sampled:
            seen = self._counts["samples_used"]
            while self._counts["samples_used"] == seen:
                left = end - self.clock()
                if left <= 0:
                    return None
                self._wait_sampled(min(left, self.driver.config.poll))
            assert self._last_t_ms is not None
            return self._last_t_ms * 1e-3, self._pose

    @property
    def sent_at(self) -> float | None:
        """Robot time (s) at which the wheel command now in force was sent (None: none
        yet, or not placed on the robot's clock): with a sample's time from
        :meth:`wait_sample`, how long the caller took to answer it."""
        with self._lock:
            return self._sent_at

    # -- the eBot's extras -------------------------------------------------------
    def light(self) -> tuple[float, float] | None:
        """(top, front) light sensor readings 0..1, None before the first sample."""
        return self.driver.light()

    def sonar_mm(self) -> tuple[float | None, ...] | None:
        """The six rangefinders' raw readings (mm; None = no echo) in the stream's order:
        right, front right, front, front left, left, back."""
        s = self.driver.latest
        return None if s is None else s.ranges

    def ranges(self) -> tuple[RangeReading, ...]:
        """The latest sample's sonar readings in metres at their bearings
        (:data:`marabunta.arena.SONAR_BEARINGS`), those in the kept range only."""
        raw = self.sonar_mm()
        if raw is None:
            return ()
        return readings([None if mm is None else mm * 1e-3 for mm in raw])

    def led(self, on: bool) -> None:
        self._check_open()
        self.driver.led(on)

    def buzzer(self, ms: int, hz: int) -> None:
        self._check_open()
        try:
            self.driver.buzzer(ms, hz)
        except ValueError as err:
            raise BodyError(str(err)) from err

    def _close(self) -> None:
        self._refresh_stats()
        self.driver.close()
        if self._emulator is not None:
            self._emulator.close()


__all__ = ["EbotBody", "EbotOptions", "read_gains"]
