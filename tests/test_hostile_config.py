"""Hostile input through the real CLI: every class is one line naming the file and key, exit 2.

Each case writes a config (and what it names: a key, a gains file, a serial port, a log
folder) as an attacker or a careless user would, then runs
``python -m marabunta check`` and ``run`` as a user does.  What must hold for each
(README "Bad input"): exit status 2, nothing on stdout, exactly one line on stderr
that starts ``marabunta: error: FILE: KEY: `` and says what is wrong, no traceback,
and no hang: the process must end well inside the subprocess timeout (a FIFO key or
an alias bomb used to block for ever) under a 1 GiB address-space limit (an alias
bomb or ``/dev/zero`` used to eat memory until MemoryError).  How fast it ends
(under a second) is measured by ``bench/bench_bad_input.py``, not asserted here.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import resource
import subprocess
import sys
import time
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import yaml
from conftest import base_config

from marabunta import config, schema
from marabunta.body import registry as body_registry
from marabunta.comms import keys
from marabunta.comms import registry as comms_registry
from marabunta.errors import ConfigError

HANG_TIMEOUT = 60.0
"""A hang is a process still running after this: start-up takes ~0.3 s idle, a few s
with two CPU hogs; the hangs this file guards against never end at all."""

MEMORY_LIMIT = 1 << 30
"""RLIMIT_AS of each child: Python with numpy needs ~0.4 GiB of address space; an alias
bomb expanded or /dev/zero slurped needs far more and dies with MemoryError."""


def _limit_memory() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (MEMORY_LIMIT, MEMORY_LIMIT))


def marabunta(*args: str, cwd: Path) -> tuple[subprocess.CompletedProcess, float]:
    """Run the CLI as a user does, in ``cwd``, bounded in time and memory."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONWARNINGS"}
    t0 = time.monotonic()
    proc = subprocess.run(
        [sys.executable, "-m", "marabunta", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=HANG_TIMEOUT,
        env=env,
        stdin=subprocess.DEVNULL,
        preexec_fn=_limit_memory,
    )
    return proc, time.monotonic() - t0


def assert_one_line(proc: subprocess.CompletedProcess, prefix: str, fragment: str) -> str:
    """Exit 2, empty stdout, one stderr line starting with ``prefix`` and holding ``fragment``."""
    lines = proc.stderr.splitlines()
    assert proc.returncode == 2, proc.stderr
    assert proc.stdout == ""
    assert len(lines) == 1, proc.stderr
    line = lines[0]
    assert line.startswith(prefix), line
    assert fragment in line, line
    assert "Traceback" not in proc.stderr
    return line


# -- the hostile cases ------------------------------------------------------------------
# Each writes files into a folder and returns (config path, expected key path, fragment).
Case = Callable[[Path], tuple[Path, str, str]]


def _valid(folder: Path) -> dict[str, Any]:
    if not (folder / "swarm.key").exists():
        keys.generate_key(folder / "swarm.key")
    return base_config(3)


def _write(folder: Path, data: dict[str, Any] | str | bytes, name: str = "robot.yaml") -> Path:
    path = folder / name
    if isinstance(data, dict):
        data = yaml.safe_dump(data, sort_keys=False)
    if isinstance(data, str):
        data = data.encode()
    path.write_bytes(data)
    return path


def _yaml_text(folder: Path) -> str:
    return yaml.safe_dump(_valid(folder), sort_keys=False)


def not_utf8(folder: Path) -> tuple[Path, str, str]:
    text = _yaml_text(folder).replace("role: follower", "role: f\udcffllower")
    data = text.encode("utf-8", "surrogateescape")  # a lone 0xff byte, as Latin-1 would write
    return _write(folder, data), "robot.role", "is not UTF-8 text (byte 0xff at line 3"


def nested_1000_flow(folder: Path) -> tuple[Path, str, str]:
    text = _yaml_text(folder) + "extra: " + "[" * 1000 + "]" * 1000 + "\n"
    # libyaml stops at its own limit of 1000 levels while the composer stands at "extra";
    # the pure-Python parser reaches the loader's limit of 32 first
    key = "extra" if yaml.__with_libyaml__ else "extra" + "[0]" * 31
    return _write(folder, text), key, "nests deeper than 32 levels"


def nested_1000_block(folder: Path) -> tuple[Path, str, str]:
    lines = [f"{' ' * i}k{i}:" for i in range(1000)]  # one-space indents: 0.5 MB
    text = _yaml_text(folder) + "extra:\n" + "\n".join(" " + line for line in lines) + " 1\n"
    key = "extra." + ".".join(f"k{i}" for i in range(30))  # k30 is the key too deep
    return _write(folder, text), key, "nests deeper than 32 levels"


def alias_bomb(folder: Path) -> tuple[Path, str, str]:
    rows = ['a: &a ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]']
    for prev, name in zip("abcdefgh", "bcdefghi", strict=True):
        rows.append(f"{name}: &{name} [{','.join([f'*{prev}'] * 9)}]")
    text = "\n".join(rows) + "\n"
    assert len(text) < 400  # "a few hundred bytes" that expand to 9^9 = 387 million strings
    return _write(folder, _yaml_text(folder) + text), "f[0]", "expands to more than 100000"


def alias_loop(folder: Path) -> tuple[Path, str, str]:
    text = _yaml_text(folder) + "extra: &x {loop: [*x]}\n"
    return _write(folder, text), "extra.loop[0]", "alias *x is inside the node it names"


def duplicate_section(folder: Path) -> tuple[Path, str, str]:
    text = _yaml_text(folder) + "robot: {id: 4}\n"
    return _write(folder, text), "robot", "is a duplicate key"


def duplicate_nested(folder: Path) -> tuple[Path, str, str]:
    text = _yaml_text(folder).replace("  k: 2\n", "  k: 2\n  k: 4\n")
    return _write(folder, text), "network.k", "is a duplicate key"


def huge_integer(folder: Path) -> tuple[Path, str, str]:
    text = _yaml_text(folder).replace("id: 3", "id: " + "7" * 5000)
    return _write(folder, text), "robot.id", "no option takes more than 64 bits"


def impossible_date(folder: Path) -> tuple[Path, str, str]:
    text = _yaml_text(folder).replace("key_file: swarm.key", "key_file: 2001-13-45")
    return _write(folder, text), "swarm.key_file", "month must be in 1..12"


def _setting(section: str, key: str, value: Any, **settings: Any) -> Case:
    def case(folder: Path) -> tuple[Path, str, str]:
        data = _valid(folder)
        if section in ("comms", "body"):
            data[section]["settings"].update(settings)
            data[section]["settings"][key] = value
            path = f"{section}.settings.{key}"
        else:
            data[section][key] = value
            path = f"{section}.{key}"
        return _write(folder, data), path, ""

    return case


def _udp(key: str, value: Any) -> Case:
    def case(folder: Path) -> tuple[Path, str, str]:
        data = _valid(folder)
        data["comms"] = {"backend": "udp", "settings": {key: value}}
        return _write(folder, data), f"comms.settings.{key}", ""

    return case


def _key_file(make: Callable[[Path], str], fragment: str) -> Case:
    def case(folder: Path) -> tuple[Path, str, str]:
        data = _valid(folder)
        data["swarm"]["key_file"] = make(folder)
        return _write(folder, data), "swarm.key_file", fragment

    return case


def _fifo(folder: Path) -> str:
    os.mkfifo(folder / "fifo.key")
    return "fifo.key"


def _big_key(folder: Path) -> str:
    path = folder / "big.key"
    path.write_text(keys.generate_key(folder / "tmp.key").hex() * 10_000)
    path.chmod(0o600)
    return "big.key"


def _open_key(mode: int) -> Callable[[Path], str]:
    def make(folder: Path) -> str:
        path = folder / "open.key"
        keys.generate_key(path)
        path.chmod(mode)
        return "open.key"

    return make


CASES: dict[str, tuple[Case, str]] = {
    # name: (case, fragment for cases whose fragment is generic)
    "not-utf8": (not_utf8, ""),
    "nested-1000-flow": (nested_1000_flow, ""),
    "nested-1000-block": (nested_1000_block, ""),
    "alias-bomb": (alias_bomb, ""),
    "alias-loop": (alias_loop, ""),
    "duplicate-section": (duplicate_section, ""),
    "duplicate-nested": (duplicate_nested, ""),
    "huge-integer": (huge_integer, ""),
    "impossible-date": (impossible_date, ""),
    "nan-frequency": (_setting("leader", "frequency", math.nan), "must be a finite number"),
    "inf-initial-heading": (_setting("leader", "initial_heading", math.inf), "finite"),
    "nan-period": (_setting("control", "period", math.nan), "must be a finite number, got nan"),
    "inf-ttl": (_setting("network", "ttl", math.inf), "must be a finite number, got inf"),
    "nan-fsync": (_setting("log", "fsync_interval", math.nan), "finite"),
    "nan-time-constant": (_setting("body", "time_constant", math.nan), "finite"),
    "inf-start-x": (_setting("body", "x", -math.inf), "finite"),
    "nan-drop-rate": (_setting("comms", "drop_rate", math.nan), "finite"),
    "overflowing-float": (_setting("control", "cruise_speed", 10**400), "64 bits"),
    "tiny-substep": (_setting("body", "substep", 1e-9, time_constant=0.15), "from 0.001 to 1 s"),
    "infinite-spread": (_setting("body", "spread", 1e308), "from 0.001 to 10000 m"),
    "far-start": (_setting("body", "y", 1e300), "from -100000 to 100000 m"),
    "microscopic-wheel-base": (_setting("body", "wheel_base", 1e-300), "from 0.001 to 10 m"),
    "negative-seed": (_setting("body", "seed", -1), "from 0 to 9223372036854775807, got -1"),
    "negative-virtual-seed": (_setting("comms", "seed", -5), "got -5"),
    "huge-queue": (_setting("comms", "max_queue", 10**15), "from 1 to 1000000"),
    "huge-socket-buffer": (_udp("rcvbuf", 2**40), "to 268435456, got 1099511627776"),
    "huge-ttl": (_setting("network", "ttl", 1e9), "positive number of seconds"),
    "huge-omega0": (_setting("network", "omega0", 1e300), "in (0, 1000]"),
    "fifo-key": (_key_file(_fifo, "is a FIFO (named pipe), not a regular file"), ""),
    "device-key": (_key_file(lambda f: "/dev/zero", "is a character device"), ""),
    "huge-key": (_key_file(_big_key, "more than the 4096 allowed"), ""),
    "world-readable-key": (_key_file(_open_key(0o644), "(mode 0644)"), ""),
    "group-readable-key": (_key_file(_open_key(0o640), "(mode 0640)"), ""),
    "missing-key": (_key_file(lambda f: "absent.key", "marabunta keygen "), ""),
}


# -- input reached from a config: the files and values it names (issue 21, items 12-17) ----


def _ebot(key: str, value: Any, **settings: Any) -> Case:
    """An emulated eBot body with ``key: value`` (emulated: a start-up wait really runs)."""

    def case(folder: Path) -> tuple[Path, str, str]:
        data = _valid(folder)
        data["body"] = {"backend": "ebot", "settings": {"emulate": True, **settings, key: value}}
        return _write(folder, data), f"body.settings.{key}", ""

    return case


def _xbee(key: str, value: Any) -> Case:
    def case(folder: Path) -> tuple[Path, str, str]:
        data = _valid(folder)
        data["comms"] = {"backend": "xbee", "settings": {key: value}}
        return _write(folder, data), f"comms.settings.{key}", ""

    return case


def _gains_file(make: Callable[[Path], str], fragment: str) -> Case:
    """``gains_file`` naming what ``make`` puts in the folder (an emulated eBot)."""

    def case(folder: Path) -> tuple[Path, str, str]:
        data = _valid(folder)
        settings = {"emulate": True, "gains_file": make(folder)}
        data["body"] = {"backend": "ebot", "settings": settings}
        return _write(folder, data), "body.settings.gains_file", fragment

    return case


def _gains_text(data: bytes | str) -> Callable[[Path], str]:
    def make(folder: Path) -> str:
        _write(folder, data, "gains.yaml")
        return "gains.yaml"

    return make


def _gains_fifo(folder: Path) -> str:
    os.mkfifo(folder / "gains.yaml")
    return "gains.yaml"


GAINS = "kp: 2.0\nti: 9.0\ntd: 0.1\n"
_BOMB_ROWS = ['a: &a ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]'] + [
    f"{name}: &{name} [{','.join([f'*{prev}'] * 9)}]"
    for prev, name in zip("abcdefgh", "bcdefghi", strict=True)
]


def _symlink_loop(name: str) -> Callable[[Path], str]:
    def make(folder: Path) -> str:
        (folder / name).symlink_to(folder / f"{name}.2")
        (folder / f"{name}.2").symlink_to(folder / name)
        return name

    return make


def _log_dir_loop(folder: Path) -> tuple[Path, str, str]:
    data = _valid(folder)
    data["log"]["dir"] = _symlink_loop("logs.loop")(folder)
    return _write(folder, data), "log.dir", "is a loop of symbolic links"


def _per_sender_past_the_range(folder: Path) -> tuple[Path, str, str]:
    """Robot 3's own group (…253) exists, robot 10's (…260) would not: the whole swarm's."""
    data = _valid(folder)
    settings = {"groups": "per_sender", "group": "239.255.255.250"}
    data["comms"] = {"backend": "udp", "settings": settings}
    return _write(folder, data), "comms.settings.group", "robot id 10 is past 239.255.255.255"


def _port(section: str, make: Callable[[Path], str]) -> Case:
    """A serial port (eBot body or XBee radio) that names something no restart makes a device."""

    def case(folder: Path) -> tuple[Path, str, str]:
        data = _valid(folder)
        backend = "ebot" if section == "body" else "xbee"
        data[section] = {"backend": backend, "settings": {"port": make(folder)}}
        return _write(folder, data), f"{section}.settings.port", "not a serial device"

    return case


def _port_fifo(folder: Path) -> str:
    os.mkfifo(folder / "port")
    return str(folder / "port")


PORTS: dict[str, Callable[[Path], str]] = {
    "directory": lambda f: str(f),
    "regular-file": lambda f: str(f / "swarm.key"),
    "fifo": _port_fifo,
    "dev-null": lambda f: "/dev/null",
}


def _null_section(folder: Path) -> tuple[Path, str, str]:
    data = _valid(folder)
    data["control"] = None
    return _write(folder, data), "control", "must be a mapping, got null"


CASES.update(
    {
        # 12: the eBot's gains file is read as the config file is
        "gains-file-fifo": (_gains_file(_gains_fifo, "is a FIFO (named pipe)"), ""),
        "gains-file-dev-zero": (_gains_file(lambda f: "/dev/zero", "is a character device"), ""),
        "gains-file-alias-bomb": (
            _gains_file(_gains_text("\n".join(_BOMB_ROWS) + "\n" + GAINS), "expands to more"),
            "",
        ),
        "gains-file-nested-1000": (
            _gains_file(_gains_text("kp: " + "[" * 1000 + "]" * 1000 + "\n"), "nests deeper"),
            "",
        ),
        "gains-file-not-utf8": (
            _gains_file(_gains_text(GAINS.encode() + b"# caf\xe9\n"), "is not UTF-8 text"),
            "",
        ),
        "gains-file-huge-ti": (
            _gains_file(_gains_text("kp: 2\nti: 1.0e+9\ntd: 0\n"), "ti: must be"),
            "",
        ),
        # 13: every wait has an upper bound (the census test below covers every option)
        "ebot-open-wait": (_ebot("open_wait", 1e9), "in [0, 10], got 1000000000.0"),
        "ebot-flush-wait": (_ebot("flush_wait", 1e9), "in [0, 10]"),
        "ebot-calibration-timeout": (_ebot("calibration_timeout", 1e9), "in (0, 600]"),
        "ebot-handshake-too-long": (
            _ebot("handshake_attempts", 1000, handshake_interval=10),
            "must be at most 600 s, got 10000 s",
        ),
        "xbee-timeout": (_xbee("timeout", 1e9), "in (0, 60]"),
        # 14: symbolic link loops
        "key-file-symlink-loop": (
            _key_file(_symlink_loop("swarm.key.loop"), "is a loop of symbolic links"),
            "",
        ),
        "log-dir-symlink-loop": (_log_dir_loop, ""),
        # 15: what check passed and run refused
        "sim-start-beyond-the-wire": (
            _setting("body", "x", 2e5),
            "from -100000 to 100000 m, got 200000.0",
        ),
        "ebot-start-beyond-the-wire": (_ebot("y", -2e5), "from -100000 to 100000 m"),
        "per-sender-groups-past-the-range": (_per_sender_past_the_range, ""),
        # 16: the emulated eBot that does not start
        "ebot-emulator-fails": (
            _ebot("emulator_args", ["--no-such-option"]),
            "the emulated eBot did not start (exit 2)",
        ),
        # 17: a port that is no serial device, and a section written as null
        **{f"ebot-port-{k}": (_port("body", make), "") for k, make in PORTS.items()},
        **{f"xbee-port-{k}": (_port("comms", make), "") for k, make in PORTS.items()},
        "null-section": (_null_section, ""),
    }
)


def _k_auto_huge(folder: Path) -> tuple[Path, str, str]:
    data = _valid(folder)
    data["swarm"]["size"] = 200
    data["network"] = {"kind": "ring", "k": "auto", "omega0": 3.9, "auto_metric": "phase"}
    return _write(folder, data), "network.k", "at most 32 robots"


CASES["k-auto-200-robots"] = (_k_auto_huge, "")


@pytest.mark.parametrize("command", ["check", "run"])
@pytest.mark.parametrize("name", sorted(CASES))
def test_hostile_config_is_one_line_exit_2(tmp_path: Path, name: str, command: str) -> None:
    case, generic = CASES[name]
    path, key, fragment = case(tmp_path)
    extra = ("--duration", "1") if command == "run" else ()
    proc, elapsed = marabunta(command, "--config", str(path), *extra, cwd=tmp_path)
    line = assert_one_line(proc, f"marabunta: error: {path}: {key}: ", fragment or generic)
    assert len(line) < 400
    assert elapsed < HANG_TIMEOUT
    assert not (tmp_path / "logs").exists()  # refused before anything was written


@pytest.mark.parametrize("command", ["check", "run"])
@pytest.mark.parametrize(("section", "backend"), [("body", "ebot"), ("comms", "xbee")])
def test_a_device_not_there_yet_is_75_naming_its_port(
    tmp_path: Path, section: str, backend: str, command: str
) -> None:
    """The one port case a restart can fix (an RFCOMM link or a USB radio that appears
    later): exit 75, still one line, and it names ``.port``, not the whole settings."""
    data = _valid(tmp_path)
    port = tmp_path / "rfcomm7"  # not there (yet)
    data[section] = {"backend": backend, "settings": {"port": str(port)}}
    path = _write(tmp_path, data)
    extra = ("--duration", "1") if command == "run" else ()
    proc, _ = marabunta(command, "--config", str(path), *extra, cwd=tmp_path)
    assert proc.returncode == 75, proc.stderr
    lines = proc.stderr.splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert lines[0].startswith(f"marabunta: {path}: {section}.settings.port: "), lines[0]
    assert str(port) in lines[0] and lines[0].endswith("(temporary; retry)")


@pytest.mark.parametrize(
    ("make", "fragment"),
    [
        (lambda f: os.mkfifo(f / "robot.yaml"), "is a FIFO (named pipe), not a regular file"),
        (lambda f: (f / "robot.yaml").write_bytes(b"#" * (2 << 20)), "more than the 1048576"),
        (lambda f: (f / "robot.yaml").mkdir(), "is a directory, not a regular file"),
    ],
    ids=["fifo", "too-large", "directory"],
)
def test_hostile_config_file_itself(tmp_path: Path, make: Callable[[Path], Any], fragment: str):
    """A config that is not a small regular file is refused before it is read."""
    make(tmp_path)
    path = tmp_path / "robot.yaml"
    proc, _ = marabunta("check", "--config", str(path), cwd=tmp_path)
    assert_one_line(proc, f"marabunta: error: {path}: cannot use the config file: it ", fragment)


def test_a_character_device_as_the_config_is_refused(tmp_path: Path) -> None:
    """/dev/zero, which never ends: refused before it is read (once, not in each case above)."""
    proc, _ = marabunta("check", "--config", "/dev/zero", cwd=tmp_path)
    assert_one_line(proc, "marabunta: error: /dev/zero: ", "is a character device")


# -- NaN and infinity are refused in *every* float field --------------------------------


def _float_fields(cls: type) -> list[str]:
    """Names of the fields of dataclass ``cls`` whose type admits a float (from the
    declared annotations, independently of how the schema converts them)."""
    hints = typing.get_type_hints(cls)
    names = []
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        if f.init and (tp is float or float in typing.get_args(tp)):
            names.append(f.name)
    return names


def _sections() -> list[tuple[str, type]]:
    hints = typing.get_type_hints(config.RobotConfig)
    out = []
    for f in dataclasses.fields(config.RobotConfig):
        tp = hints[f.name]
        args = [a for a in typing.get_args(tp) if a is not type(None)] or [tp]
        if f.init and dataclasses.is_dataclass(args[0]):
            out.append((f.name, args[0]))
    return out


def _every_float_setting() -> list[tuple[str, str, str]]:
    cases = [(section, "", name) for section, cls in _sections() for name in _float_fields(cls)]
    for section, reg in (("comms", comms_registry), ("body", body_registry)):
        for backend in reg.names():
            for name in _float_fields(reg.options_class(backend)):
                cases.append((section, backend, name))
    return cases


FLOAT_SETTINGS = _every_float_setting()


def test_the_float_census_is_complete() -> None:
    """The census below covers the sections and backends that declare floats."""
    found = {(s, b) for s, b, _ in FLOAT_SETTINGS}
    assert {("leader", ""), ("control", ""), ("network", ""), ("log", "")} <= found
    assert {("body", "sim"), ("comms", "virtual")} <= found
    assert len(FLOAT_SETTINGS) >= 18


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize(("section", "backend", "name"), FLOAT_SETTINGS)
def test_nan_and_infinity_refused_in_every_float_field(
    tmp_path: Path, section: str, backend: str, name: str, bad: float
) -> None:
    data = base_config(3)
    data["network"]["omega0"] = 3.9
    if backend:
        data[section] = {"backend": backend, "settings": {name: bad}}
        key = f"{section}.settings.{name}"
    else:
        data[section][name] = bad
        key = f"{section}.{name}"
    path = tmp_path / "robot.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match=r"must be a finite number, got -?(nan|inf)$") as info:
        config.load(path)
    assert info.value.key == key


# -- every duration has an upper bound ------------------------------------------------------

DURATION = re.compile(r"wait|timeout|interval|period|delay|keepalive|reconnect|time_constant"
                      r"|substep|hours|ttl|window|^ti$|^td$")  # fmt: skip
"""Names of the options that are seconds (or hours) to wait, sleep or integrate over."""


def _nested_float_fields(cls: type, prefix: str = "") -> list[str]:
    """:func:`_float_fields` of ``cls`` and of the dataclasses nested in it (the eBot's
    ``localiser``), as key paths."""
    hints = typing.get_type_hints(cls)
    names = [prefix + name for name in _float_fields(cls)]
    for f in dataclasses.fields(cls):
        if f.init and dataclasses.is_dataclass(hints[f.name]):
            names += _nested_float_fields(hints[f.name], f"{prefix}{f.name}.")
    return names


def _every_duration() -> list[tuple[str, str, str]]:
    cases = [
        (section, "", name)
        for section, cls in _sections()
        for name in _float_fields(cls)
        if DURATION.search(name)
    ]
    for section, reg in (("comms", comms_registry), ("body", body_registry)):
        for backend in reg.names():
            for name in _nested_float_fields(reg.options_class(backend)):
                if DURATION.search(name.rsplit(".", 1)[-1]):
                    cases.append((section, backend, name))
    return cases


DURATIONS = _every_duration()


def test_the_duration_census_is_complete() -> None:
    names = {(b, n) for _s, b, n in DURATIONS}
    assert {("ebot", "open_wait"), ("ebot", "flush_wait"), ("ebot", "calibration_timeout")} <= names
    assert {("ebot", "localiser.command_delay"), ("xbee", "timeout")} <= names
    assert {("", "period"), ("", "ttl"), ("", "fsync_interval"), ("sim", "substep")} <= names
    assert len(DURATIONS) >= 24


@pytest.mark.parametrize(("section", "backend", "name"), DURATIONS)
def test_every_duration_has_an_upper_bound(
    tmp_path: Path, section: str, backend: str, name: str
) -> None:
    """A billion seconds validates nowhere: no start-up sleeps or waits that long."""
    data = base_config(3)
    if backend:
        settings: dict[str, Any] = {}
        head, _, leaf = name.rpartition(".")
        (settings.setdefault(head, {}) if head else settings)[leaf] = 1e9
        data[section] = {"backend": backend, "settings": settings}
        key = f"{section}.settings.{name}"
    else:
        data[section][name] = 1e9
        key = f"{section}.{name}"
    path = tmp_path / "robot.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError) as info:
        config.load(path)
    assert info.value.key == key, str(info.value)
    assert "1000000000" in str(info.value) or "1e+09" in str(info.value)


def test_null_is_not_a_section(tmp_path: Path) -> None:
    """``SECTION:`` with nothing under it is refused for every section (a section left out
    gives the defaults); only ``leader``, whose absence is its meaning, may be null."""
    names = [name for name, _cls in _sections()]
    assert {"swarm", "control", "network", "log", "leader"} <= set(names)
    for section in [*names, "comms", "body"]:
        data = base_config(3)
        data[section] = None
        if section == "leader":
            data["leader"] = None  # a follower needs none: null is the same as absent
        path = tmp_path / "robot.yaml"
        path.write_text(yaml.safe_dump(data))
        if section == "leader":
            assert config.load(path).leader is None
            continue
        with pytest.raises(ConfigError, match=r"must be a mapping, got null") as info:
            config.load(path)
        assert info.value.key == section
    data = base_config(3, body={"backend": "ebot", "settings": {"localiser": None}})
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match=r"got null") as info:
        config.load(path)
    assert info.value.key == "body.settings.localiser"


def test_yaml_float_literals_of_nan_and_infinity(tmp_path: Path) -> None:
    """Every YAML spelling of NaN and infinity, and a literal that overflows to inf."""
    for literal in (".nan", ".NaN", ".inf", "-.Inf", "+.INF", "1.0e+400"):
        text = yaml.safe_dump(base_config(3)).replace("period: 0.1", f"period: {literal}")
        path = tmp_path / "robot.yaml"
        path.write_text(text)
        with pytest.raises(ConfigError, match=r"control.period: must be a finite number"):
            config.load(path)


def test_schema_float_conversion_is_the_single_gate() -> None:
    """A dataclass a future backend declares gets the same rule with no code of its own."""

    @dataclasses.dataclass(frozen=True)
    class Future:
        gain: float = 1.0
        limits: tuple[float, ...] = ()
        scale: float | None = None

    assert schema.build(Future, {"gain": 2, "limits": [1, 2.5]}) == Future(2.0, (1.0, 2.5))
    for data, key in (
        ({"gain": math.nan}, "x.gain"),
        ({"limits": [0.0, math.inf]}, "x.limits[1]"),
        ({"scale": -math.inf}, "x.scale"),
    ):
        with pytest.raises(schema.Invalid, match=r"must be a finite number") as info:
            schema.build(Future, data, "x")
        assert info.value.key == key


# -- the limits of the YAML loader, in-process ---------------------------------------------


def test_aliases_within_the_budget_still_work(tmp_path: Path) -> None:
    """Anchors, aliases and merge keys are YAML a user may write: allowed within the limits."""
    text = _yaml_text(tmp_path).replace(
        "  settings:\n    seed: 3\n", "  settings: &sim\n    seed: 3\n", 1
    )
    assert "&sim" in text
    cfg_path = _write(tmp_path, text + "x-spare: *sim\n")
    with pytest.raises(ConfigError, match=r"x-spare: unknown key"):  # the alias resolved
        config.load(cfg_path)
    from marabunta import yamlsafe

    merged = yamlsafe.load(b"base: &b {a: 1, b: 2}\nuse:\n  <<: *b\n  b: 3\n")
    assert merged["use"] == {"a": 1, "b": 3}


def test_the_node_budget_counts_aliases_as_what_they_expand_to() -> None:
    from marabunta import yamlsafe

    ten = "[" + ",".join(["1"] * 9) + "]"  # 10 nodes with its own
    under = f"a: &a {ten}\nb: [" + ",".join(["*a"] * 9_000) + "]\n"  # about 90,000 nodes
    assert len(yamlsafe.load(under.encode())["b"]) == 9_000
    over = f"a: &a {ten}\nb: [" + ",".join(["*a"] * 11_000) + "]\n"  # about 110,000 nodes
    with pytest.raises(yamlsafe.YamlError, match=r"expands to more than 100000") as info:
        yamlsafe.load(over.encode())
    assert re.fullmatch(r"b\[\d+\]", info.value.key)


def test_strange_keys_stay_on_one_short_line(tmp_path: Path) -> None:
    data = _valid(tmp_path)
    data["network"]["a\nb" + "x" * 5000] = 1
    path = _write(tmp_path, data)
    with pytest.raises(ConfigError, match=r"unknown key") as info:
        config.load(path)
    assert "\n" not in str(info.value) and len(str(info.value)) < 400 + len(str(path))
    assert info.value.key.startswith("network['a\\nbxxx")


PURE_PYTHON_PROBE = r"""
import sys, yaml
del yaml.CSafeLoader  # as on a PyYAML built without libyaml
from marabunta import yamlsafe
assert yamlsafe.LimitedLoader.__mro__[1] is yaml.SafeLoader
for name, doc in [
    ("deep", b"a: " + b"[" * 1000 + b"]" * 1000),
    ("bomb", sys.stdin.buffer.read()),
    ("dup", b"a: {b: 1, b: 2}"),
    ("utf8", b"a: {b: \xff}"),
]:
    try:
        yamlsafe.load(doc)
    except yamlsafe.YamlError as err:
        print(name, err.key, err.message.split(" (")[0])
print(yamlsafe.load(b"x: &x {a: 1}\ny: *x"))
"""


def test_the_limits_hold_without_libyaml(tmp_path: Path) -> None:
    """The pure-Python SafeLoader fallback enforces the same limits with the same messages."""
    bomb = alias_bomb(tmp_path)[0].read_bytes()
    proc = subprocess.run(
        [sys.executable, "-c", PURE_PYTHON_PROBE],
        input=bomb,
        capture_output=True,
        timeout=HANG_TIMEOUT,
        preexec_fn=_limit_memory,
    )
    assert proc.returncode == 0, proc.stderr.decode()
    assert proc.stdout.decode().splitlines() == [
        "deep a[0][0][0][0][0][0][0][0][0][0][0][0][0][0][0][0][0][0][0][0][0][0][0][0][0][0]"
        "[0][0][0][0][0] nests deeper than 32 levels",
        "bomb f[0] expands to more than 100000 YAML nodes through aliases such as *e",
        "dup a.b is a duplicate key",
        "utf8 a.b is not UTF-8 text",
        "{'x': {'a': 1}, 'y': {'a': 1}}",
    ]
