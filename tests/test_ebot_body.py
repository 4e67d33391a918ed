"""The ``ebot`` body (driver + Kalman localiser + heading PID) against the emulated firmware
on real ptys, and through the command line."""

from __future__ import annotations

import math
import os
import time
from pathlib import Path

import pytest
import yaml
from conftest import base_config, run_cli, run_python

from marabunta import config, schema
from marabunta.body import open_body
from marabunta.body.ebot import EbotBody, EbotOptions
from marabunta.emulators.ebot import FirmwareHost, FirmwareOptions
from marabunta.errors import BodyError, ConfigError
from marabunta.geometry import wrap
from marabunta.logs.jsonl import read_records
from marabunta.runtime.clock import Clock

SPEEDUP = 4.0  # firmware and body share an accelerated clock: shorter start-ups


@pytest.fixture
def host():
    h = FirmwareHost(clock=Clock(SPEEDUP)).start()
    yield h
    h.stop()


@pytest.fixture
def body(host, tmp_path: Path):
    made: list[EbotBody] = []

    def make(fw: dict | None = None, **settings) -> tuple[EbotBody, object]:
        pose = {"x": 5.0, "y": 5.0, "heading": 30.0}
        bot = host.add(FirmwareOptions(**{**pose, **(fw or {})}), tmp_path / f"ebot{len(made)}")
        b = open_body("ebot", 2, {"port": bot.port, **pose, **settings}, host.clock.monotonic)
        made.append(b)
        return b, bot

    yield make
    for b in made:
        b.close()


def drive(b: EbotBody, clock: Clock, heading: float, speed: float, seconds: float) -> None:
    """Run the robot loop at 10 Hz of clock time for ``seconds``."""
    end = clock.monotonic() + seconds
    while clock.monotonic() < end:
        b.pose()
        b.command(heading, speed)
        clock.sleep(0.1)


def test_starts_at_its_configured_pose_with_the_gyro_bias_known(body) -> None:
    b, _bot = body(fw={"gyro_bias": 1.5})
    p = b.pose()
    assert (p.x, p.y) == pytest.approx((5.0, 5.0), abs=1e-3)
    assert p.heading == pytest.approx(math.radians(30.0), abs=0.01)
    # bias estimated from the stationary start (20 samples, noise 0.3 °/s): ±0.2 °/s
    assert math.degrees(b.localiser.ekf.bias) == pytest.approx(1.5, abs=0.2)
    assert b.identity == "eBot-emu-0"


@pytest.mark.parametrize("engine", ["filterpy", "structured"])
def test_steers_to_the_commanded_heading_and_drives(body, host, engine: str) -> None:
    b, bot = body(**({} if engine == "structured" else {"localiser": {"engine": engine}}))
    assert type(b.localiser.ekf).__name__ == {"filterpy": "DiffDriveEKF"}.get(
        engine, "StructuredEKF"
    )
    target = wrap(math.radians(30.0) + 2.5)  # a turn across +π
    drive(b, host.clock, target, 0.05, 6.0)
    truth = bot.truth()
    b.stop()
    assert abs(wrap(truth.heading - target)) < 0.1, b.stats  # the PID got there
    est = b.pose()
    assert abs(wrap(est.heading - truth.heading)) < 0.05  # and the localiser knows it
    assert math.hypot(est.x - truth.x, est.y - truth.y) < 0.05
    moved = math.hypot(truth.x - 5.0, truth.y - 5.0)
    assert 0.15 < moved < 0.35  # about 6 s at 0.05 m/s, less the turn
    # every sample after the 20 stationary ones (and any rejected as moving) was fused
    calibrating = 20 + b.localiser.calibration.rejected
    assert b.stats["kalman_updates"] == b.stats["samples_used"] - calibrating
    assert b.stats["pid_updates"] >= 50 and b.stats["wheel_commands"] >= 50


def test_stop_stops_the_wheels_and_close_is_idempotent(body, host) -> None:
    b, bot = body()
    drive(b, host.clock, 0.0, 0.1, 1.0)
    assert bot.truth().u_l != 0.0
    b.stop()
    t = host.clock.monotonic()
    while bot.truth().u_l != 0.0 and host.clock.monotonic() < t + 20:
        time.sleep(0.01)
    assert bot.truth().u_l == bot.truth().u_r == 0.0
    assert bot.firmware().halts
    b.close()
    b.close()
    with pytest.raises(BodyError, match="closed"):
        b.pose()
    with pytest.raises(BodyError, match="closed"):
        b.command(0.0, 0.0)
    b.stop()  # safe after close


def wheels_stop(bot, clock: Clock) -> None:
    """The firmware's applied wheel commands reach 0 within 5 s of clock time."""
    t = clock.monotonic()
    while bot.truth().u_l != 0.0 and clock.monotonic() < t + 5:
        time.sleep(0.01)
    assert bot.truth().u_l == bot.truth().u_r == 0.0


def test_hostile_bytes_never_reach_the_localiser(body, host) -> None:
    b, bot = body()
    junk = [b"\nnan;" * 19 + b"\n", b"\n" + b"7" * 4000, b"\n1;2;3\n", os.urandom(200)]
    end = host.clock.monotonic() + 3.0
    i = 0
    while host.clock.monotonic() < end:
        with bot.lock:
            os.write(bot.master, junk[i % len(junk)])
        i += 1
        b.pose()
        b.command(1.0, 0.05)
        host.clock.sleep(0.05)
    b.stop()
    s = b.stats
    assert s["rejected_not_finite"] + s["rejected_overlong"] + s["rejected_field_count"] > 10
    # only accepted samples were fused (the first ones calibrated the gyro)
    calibrating = 20 + b.localiser.calibration.rejected
    assert s["kalman_updates"] == s["samples_used"] - calibrating
    assert s["samples"] - 2 <= s["samples_used"] <= s["samples"]  # (one may still be queued)
    assert s["time_resyncs"] == 0
    p = b.pose()
    assert all(math.isfinite(v) for v in (p.x, p.y, p.heading))
    assert abs(wrap(p.heading - bot.truth().heading)) < 0.1


def test_light_ranges_led_and_buzzer(body) -> None:
    b, bot = body(fw={"arena_width": 6.0, "arena_height": 6.0})
    top, front = b.light()
    assert 0 <= top <= 1 and 0 <= front <= 1
    ranges = b.sonar_mm()
    assert ranges is not None and len(ranges) == 6
    # at (5, 5) heading 30° in a 6 m arena: the front wall x = 6 is 1/cos 30° m away
    assert ranges[2] == pytest.approx((1 / math.cos(math.radians(30)) - 0.05) * 1000, abs=30)
    b.led(True)
    b.buzzer(100, 440)
    t = time.monotonic()
    while not (bot.firmware().led and bot.firmware().buzzer) and time.monotonic() < t + 20:
        time.sleep(0.01)
    assert bot.firmware().led and bot.firmware().buzzer == (100, 440)
    with pytest.raises(BodyError, match="buzzer frequency"):
        b.buzzer(100, 0)


def test_gains_come_from_settings_or_the_gains_file(body, tmp_path: Path) -> None:
    b, _ = body(kp=2.0, ti=4.0, td=0.5)
    assert (b.pid.gains.kp, b.pid.gains.ki, b.pid.gains.kd) == pytest.approx((2.0, 0.5, 1.0))
    gains = tmp_path / "gains.yaml"
    gains.write_text(yaml.safe_dump({"kp": 1.2, "ti": 2.0, "td": 0.25, "Ku": 2.0, "Tu": 4.0}))
    b2, _ = body(gains_file=str(gains))
    assert (b2.pid.gains.kp, b2.pid.gains.ti, b2.pid.gains.td) == pytest.approx((1.2, 2.0, 0.25))


def test_options_are_validated() -> None:
    with pytest.raises(schema.Invalid, match="keepalive"):
        schema.build(EbotOptions, {"keepalive": 0.5})
    with pytest.raises(schema.Invalid, match="unknown key"):
        schema.build(EbotOptions, {"baud": 9600})
    with pytest.raises(schema.Invalid, match=r"localiser\.wheel_base"):
        schema.build(EbotOptions, {"wheel_base": 0.12, "localiser": {"wheel_base": 0.2}})
    with pytest.raises(schema.Invalid, match=r"localiser\.q_xy"):
        schema.build(EbotOptions, {"localiser": {"q_xy": -1}})


def test_driver_config_carries_every_link_setting_of_the_body_settings() -> None:
    import dataclasses

    from marabunta.body.ebot.driver import DriverConfig

    link = (  # what docs/ebot.md lists as the link's settings, besides port
        "baudrate", "handshake_interval", "handshake_attempts", "enable_wait", "open_wait",
        "flush_wait", "keepalive", "stale_timeout", "reconnect_min", "reconnect_max", "max_line",
    )  # fmt: skip
    defaults = EbotOptions()
    changed = {
        n: getattr(defaults, n)
        + (7 if n in ("baudrate", "handshake_attempts", "max_line") else 0.125)
        for n in link
    }
    cfg = EbotOptions(**changed).driver_config("loop://")
    assert cfg.port == "loop://"
    assert {n: getattr(cfg, n) for n in link} == changed
    for f in dataclasses.fields(DriverConfig):  # the rest keep the driver's defaults
        if f.name not in (*link, "port"):
            assert getattr(cfg, f.name) == f.default, f.name


def test_gains_file_is_relative_to_the_config_and_checked(write_config, tmp_path) -> None:
    settings = {"gains_file": "tuned.yaml", "kp": 2.0, "ti": 9.0, "td": 0.0}
    path = write_config(base_config(body={"backend": "ebot", "settings": settings}))
    # not tuned yet: the settings' gains
    assert config.load(path).body_options.gains() == (2.0, 9.0, 0.0)
    (tmp_path / "tuned.yaml").write_text("kp: 2.5\nti: 3.0\ntd: 0.4\n")
    loaded = config.load(path)
    assert loaded.body_options.gains_file == str(tmp_path / "tuned.yaml")
    assert loaded.body_options.gains() == (2.5, 3.0, 0.4)
    (tmp_path / "tuned.yaml").write_text("kp: -1\nti: 3.0\ntd: 0.4\n")
    with pytest.raises(ConfigError, match=r"body\.settings\.gains_file: .*kp must be a positive"):
        config.load(path)
    proc = run_cli("check", "--config", str(path))
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "gains_file" in proc.stderr and "kp" in proc.stderr
    (tmp_path / "tuned.yaml").write_text("kp: [1\n")
    with pytest.raises(ConfigError, match=r"gains_file: .*tuned.yaml is not valid YAML"):
        config.load(path)


def _ebot_config(write_config, **settings) -> Path:
    cfg = base_config(body={"backend": "ebot", "settings": settings})
    return write_config(cfg)


@pytest.mark.slow
@pytest.mark.parametrize("command", ["check", "run"])
@pytest.mark.offclock
def test_a_missing_port_is_one_line_exit_75(write_config, tmp_path, command: str) -> None:
    path = _ebot_config(write_config, port=str(tmp_path / "rfcomm0"))
    extra = ["--duration", "1"] if command == "run" else []
    proc = run_cli(command, "--config", str(path), *extra)
    assert proc.returncode == 75, proc.stderr
    assert proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr
    assert "rfcomm0 cannot be opened: No such file or directory" in proc.stderr


@pytest.mark.slow
@pytest.mark.parametrize("command", ["check", "run"])
def test_a_silent_emulator_fails_within_the_handshake_limit(write_config, command: str) -> None:
    path = _ebot_config(
        write_config,
        emulate=True,
        emulator_args=["--silent"],
        handshake_interval=0.5,
        handshake_attempts=4,
    )
    extra = ["--duration", "1"] if command == "run" else []
    t0 = time.monotonic()
    proc = run_cli(command, "--config", str(path), *extra)
    elapsed = time.monotonic() - t0
    assert proc.returncode == 75, proc.stderr
    assert proc.stderr.count("\n") == 1
    assert "did not answer the handshake within 2 s (4 queries)" in proc.stderr
    # 2 s of handshake; the rest is interpreter start-up (slack for a loaded machine)
    assert elapsed < 2.0 + 30.0


@pytest.mark.slow
def test_run_with_the_emulated_firmware_logs_ticks(write_config, tmp_path) -> None:
    path = _ebot_config(write_config, emulate=True, x=2.0, y=3.0, heading=90.0)
    log = tmp_path / "run.jsonl"
    proc = run_cli("run", "--config", str(path), "--duration", "3", "--log", str(log))
    assert proc.returncode == 0, proc.stderr
    recs = list(read_records(log))
    ticks = [r for r in recs if r["type"] == "tick"]
    assert len(ticks) >= 25
    assert ticks[0]["x"] == pytest.approx(2.0, abs=0.01)
    assert ticks[0]["heading"] == pytest.approx(math.pi / 2, abs=0.05)
    foot = recs[-1]
    assert foot["type"] == "footer" and foot["body"]["handshakes"] == 1
    assert foot["body"]["samples"] >= 50 and foot["body"]["link_drops"] == 0
    assert not list(Path("/tmp").glob(f"marabunta-ebot-*/{os.getpid()}"))


def test_the_shipped_example_checks(tmp_path: Path) -> None:
    example = Path(__file__).resolve().parent.parent / "marabunta/examples/ebot-emulated.yaml"
    cfg = tmp_path / "ebot-emulated.yaml"
    cfg.write_text(example.read_text())
    assert run_cli("keygen", str(tmp_path / "swarm.key")).returncode == 0
    proc = run_cli("check", "--config", str(cfg))
    assert proc.returncode == 0, proc.stderr
    assert "body ebot" in proc.stdout
    opts = config.load(cfg).body_options
    assert opts.emulate and opts.gains() == (3.0, 11.0, 0.01)  # not tuned yet


@pytest.mark.offclock
def test_filterpy_loads_only_with_the_ebot_bodys_filterpy_localiser() -> None:
    # the body's modules load no filterpy: its localiser imports the engine it is given
    # (tests/test_kalman_structured.py: the structured engine never loads it)
    code = (
        "import sys, marabunta.body.ebot.driver, marabunta.body.ebot.protocol\n"
        "from marabunta.body import get_body\n"
        "get_body('sim')\n"
        "get_body('ebot')\n"
        "from dataclasses import replace\n"
        "from marabunta.body.ebot.body import EbotOptions\n"
        "from marabunta.localisation.localiser import Localiser\n"
        "loc = EbotOptions().localiser\n"
        "assert loc.engine == 'structured', loc.engine  # the default\n"
        "Localiser(loc)\n"
        "bad = [m for m in ('filterpy', 'scipy') if m in sys.modules]\n"
        "assert not bad, bad\n"
        "Localiser(replace(loc, engine='filterpy'))\n"
        "assert 'filterpy' in sys.modules and 'scipy' in sys.modules\n"
    )
    proc = run_python(code)
    assert proc.returncode == 0, proc.stderr


def test_link_clock_keeps_the_fastest_recent_sample() -> None:
    from marabunta.body.ebot.body import LinkClock

    c = LinkClock(block=4)
    assert c.robot_time(10.0) is None
    for k, late in enumerate([0.004, 0.001, 0.030, 0.002]):  # local = robot + 100 + late
        c.add(0.05 * k, 100.0 + 0.05 * k + late)
    assert c.robot_time(101.0) == pytest.approx(0.999)  # the 1 ms sample, not the 30 ms one
    for k in range(4, 12):  # two blocks later the offset has drifted to +100.01
        c.add(0.05 * k, 100.01 + 0.05 * k + 0.003)
    assert c.robot_time(101.0) == pytest.approx(0.987)
    c.reset()
    assert c.robot_time(101.0) is None
