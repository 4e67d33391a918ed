"""The fleet inventory: which robot is where, and how the lab reaches it.

Example (``docs/fleet.md`` has a commented one)::

    swarm:
      key: swarm.key                    # the swarm key (pushed to every robot, 0600)
      lab_key: lab.key                  # the lab's private command key: never leaves the lab
      comms: {backend: udp, settings: {interface: 192.168.50.1, port: 47800}}
    lab:
      chrony_server: 192.168.50.1       # the laptop, the robots' time source
    defaults:                           # for every robot, each may override
      user: pi
      key: ~/.ssh/marabunta             # ssh identity; default: ssh's own choice
    robots:
      0: {host: 192.168.50.100, role: leader}
      1: {host: 192.168.50.101}         # config: configs/robot-1.yaml by default

Relative paths are relative to the inventory file.  Every mistake is one
:class:`~marabunta.errors.ConfigError` naming the file and the key, e.g.
``fleet.yaml: robots.3.port: must be an integer from 1 to 65535, got 0``.
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml

from marabunta import schema
from marabunta.errors import ConfigError
from marabunta.schema import Invalid

_HOST = re.compile(r"^[A-Za-z0-9]([A-Za-z0-9.:_-]*[A-Za-z0-9])?$")
_USER = re.compile(r"^[A-Za-z_][A-Za-z0-9_.-]*$")


@dataclass(frozen=True)
class RobotDefaults:
    """Per-robot settings; ``defaults:`` gives them to every robot."""

    user: str | None = None  # ssh user (default: ssh's, i.e. yours)
    port: int = 22
    key: str | None = None  # ssh identity file
    known_hosts: str | None = None  # default: ssh's own (~/.ssh/known_hosts)
    host_key_checking: Literal["yes", "accept-new"] = "accept-new"
    connect_timeout: float = 5.0  # s: an unreachable robot fails this fast
    sudo: bool = True  # install with sudo (ignored when user is root)
    root: str | None = None  # a staging prefix on the robot (tests: several robots per host)
    python: str = "/usr/bin/python3"
    config: str | None = None  # default: configs/robot-{id}.yaml
    rfcomm: str | None = None  # the eBot's Bluetooth address[,channel[,device]]

    def check(self) -> None:
        if self.user is not None and not _USER.match(self.user):
            raise Invalid("user", f"must be a user name, got {self.user!r}")
        if not 1 <= self.port <= 65535:
            raise Invalid("port", f"must be an integer from 1 to 65535, got {self.port}")
        if not 0.5 <= self.connect_timeout <= 120:
            raise Invalid(
                "connect_timeout", f"must be 0.5 to 120 seconds, got {self.connect_timeout}"
            )
        if self.root is not None and not self.root.startswith("/"):
            raise Invalid("root", f"must be an absolute path on the robot, got {self.root!r}")


@dataclass(frozen=True)
class RobotEntry(RobotDefaults):
    host: str = ""
    role: Literal["leader", "follower"] | None = None

    def check(self) -> None:
        if not self.host or not _HOST.match(self.host):
            raise Invalid("host", f"must be a host name or address, got {self.host!r}")
        super().check()


@dataclass(frozen=True)
class CommsSection:
    backend: str = "udp"
    settings: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class SwarmSection:
    key: str = "swarm.key"
    lab_key: str = "lab.key"  # private half of the lab's command key (robots: its public half)
    comms: CommsSection = field(default_factory=CommsSection)
    issuer: int = 0xFFFE  # id of the lab in command frames (not a robot id)

    def check(self) -> None:
        if not 0 <= self.issuer <= 0xFFFF:
            raise Invalid("issuer", f"must be an integer from 0 to 65535, got {self.issuer}")


@dataclass(frozen=True)
class LabSection:
    chrony_server: str | None = None
    wheelhouse: str | None = None  # offline install: wheels for the robots' platform
    jobs: int = 16  # robots handled at once

    def check(self) -> None:
        if self.chrony_server is not None and not _HOST.match(self.chrony_server):
            raise Invalid("chrony_server", f"must be a host or address, got {self.chrony_server!r}")
        if not 1 <= self.jobs <= 256:
            raise Invalid("jobs", f"must be from 1 to 256, got {self.jobs}")


@dataclass(frozen=True)
class Robot:
    """One robot of the inventory, with its paths resolved."""

    id: int
    entry: RobotEntry
    config_path: Path

    @property
    def host(self) -> str:
        return self.entry.host

    @property
    def prefix(self) -> str:
        """The robot's install prefix ("" on a real robot)."""
        return (self.entry.root or "").rstrip("/")

    @property
    def exe(self) -> str:
        return f"{self.prefix}/opt/marabunta/venv/bin/marabunta"

    @property
    def remote_config(self) -> str:
        return f"{self.prefix}/etc/marabunta/{self.id}.yaml"

    @property
    def logs_dir(self) -> str:
        """The unit's LogsDirectory on the robot (the default log.dir)."""
        return f"{self.prefix}/var/log/marabunta/{self.id}"

    def label(self) -> str:
        port = f":{self.entry.port}" if self.entry.port != 22 else ""
        return f"{self.entry.user + '@' if self.entry.user else ''}{self.host}{port}"


@dataclass(frozen=True)
class Inventory:
    path: Path
    robots: dict[int, Robot]
    swarm: SwarmSection
    lab: LabSection

    def file(self, value: str) -> Path:
        p = Path(value).expanduser()
        return p if p.is_absolute() else self.path.parent / p

    @property
    def key_path(self) -> Path:
        return self.file(self.swarm.key)

    @property
    def lab_key_path(self) -> Path:
        return self.file(self.swarm.lab_key)

    def select(self, ids: list[int] | None) -> list[Robot]:
        """The robots named by ``ids`` (all if None), in id order."""
        if not ids:
            return [self.robots[i] for i in sorted(self.robots)]
        unknown = sorted(set(ids) - set(self.robots))
        if unknown:
            from marabunta.errors import UsageError

            raise UsageError(
                f"--robots: {unknown} not in {self.path} (robots {sorted(self.robots)})"
            )
        return [self.robots[i] for i in sorted(set(ids))]


def load(path: str | Path) -> Inventory:
    """Read and validate a fleet inventory."""
    p = Path(path)
    name = str(path)
    try:
        data = yaml.safe_load(p.read_text(encoding="utf-8"))
    except OSError as err:
        raise ConfigError(name, "", f"cannot read the inventory ({err.strerror or err})") from err
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark else ""
        raise ConfigError(name, "", f"invalid YAML{where}") from err
    try:
        if not isinstance(data, dict):
            raise Invalid("", f"must be a mapping with robots:, got {schema.describe(data)}")
        unknown = sorted(set(data) - {"swarm", "lab", "defaults", "robots"})
        if unknown:
            raise Invalid(unknown[0], "is not a known section (swarm, lab, defaults, robots)")
        swarm = schema.build(SwarmSection, data.get("swarm") or {}, "swarm")
        lab = schema.build(LabSection, data.get("lab") or {}, "lab")
        defaults = data.get("defaults") or {}
        if not isinstance(defaults, dict):
            raise Invalid("defaults", f"must be a mapping, got {schema.describe(defaults)}")
        schema.build(RobotDefaults, defaults, "defaults")
        robots_data = data.get("robots")
        if not isinstance(robots_data, dict) or not robots_data:
            raise Invalid("robots", "must map robot ids to {host: ...}")
        robots: dict[int, Robot] = {}
        for raw_id, entry in robots_data.items():
            key = f"robots.{raw_id}"
            if isinstance(raw_id, bool) or not isinstance(raw_id, int) or not 0 <= raw_id <= 0xFFFF:
                raise Invalid(key, "robot ids must be integers from 0 to 65535")
            if isinstance(entry, str):
                entry = {"host": entry}
            if not isinstance(entry, dict):
                raise Invalid(key, f"must be a mapping with host:, got {schema.describe(entry)}")
            merged = {**defaults, **entry}
            robot_entry = schema.build(RobotEntry, merged, key)
            cfg = robot_entry.config or f"configs/robot-{raw_id}.yaml"
            cfg_path = Path(cfg).expanduser()
            if not cfg_path.is_absolute():
                cfg_path = p.parent / cfg_path
            robots[raw_id] = Robot(raw_id, robot_entry, cfg_path)
        seen: dict[tuple[str, int, str | None], int] = {}
        for rid, r in robots.items():
            machine = (r.host, r.entry.port, r.entry.root)
            if machine in seen:
                raise Invalid(f"robots.{rid}.host", f"is the same machine as robot {seen[machine]}")
            seen[machine] = rid
    except Invalid as err:
        raise ConfigError(name, err.key, err.message) from None
    return Inventory(p, robots, swarm, lab)


def replace_robot(inv: Inventory, rid: int, **changes: Any) -> Inventory:
    """A copy of ``inv`` with robot ``rid``'s entry changed (tests, tools)."""
    r = inv.robots[rid]
    robots = {
        **inv.robots,
        rid: dataclasses.replace(r, entry=dataclasses.replace(r.entry, **changes)),
    }
    return dataclasses.replace(inv, robots=robots)


__all__ = ["Inventory", "Robot", "RobotEntry", "load"]
