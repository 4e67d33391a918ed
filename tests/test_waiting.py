"""The service waits for a device that is not there yet (marabunta/runtime/waiting.py),
on a virtual clock: READY with a waiting status, the watchdog fed, status.json, then up."""

from __future__ import annotations

import json
from pathlib import Path

from conftest import base_config

from marabunta import config
from marabunta.errors import ConfigError, DeviceUnavailable
from marabunta.runtime.notify import Notifier
from marabunta.runtime.waiting import RETRY_INTERVAL, open_when_available


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def monotonic(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        self.t += dt


class Recorder(Notifier):
    def __init__(self, clock: Clock) -> None:
        super().__init__("@unused", 10_000_000, clock=clock.monotonic)
        self.messages: list[dict[str, str]] = []

    def send(self, **fields: str | int) -> bool:
        self.messages.append({k: str(v) for k, v in fields.items()})
        return True


def test_a_missing_device_is_waited_for_feeding_the_watchdog(write_config, tmp_path: Path) -> None:
    cfg = config.load(write_config(base_config(log={"dir": str(tmp_path / "logs")})))
    clock = Clock()
    notifier = Recorder(clock)
    appears_at = 300.0  # five minutes after boot
    states: list[str] = []

    def open_parts() -> str:
        if clock.t < appears_at:
            raise DeviceUnavailable("eBot port /dev/rfcomm0 cannot be opened: no such file")
        return "parts"

    def stopped() -> bool:
        path = cfg.log_dir / "status.json"
        if path.exists():
            states.append(json.loads(path.read_text())["state"])
        return False

    got = open_when_available(cfg, open_parts, notifier, stopped, monotonic=clock.monotonic,
                              sleep=clock.sleep)  # fmt: skip
    assert got == "parts"
    assert appears_at <= clock.t <= appears_at + RETRY_INTERVAL + 0.01
    ready = [m for m in notifier.messages if "READY" in m]
    assert len(ready) == 1 and ready[0]["STATUS"].startswith("waiting: eBot port /dev/rfcomm0")
    pings = [i for i, m in enumerate(notifier.messages) if "WATCHDOG" in m]
    # at least one ping per half watchdog period (5 s) over the whole wait
    assert len(pings) >= appears_at / 5 - 1, len(pings)
    assert "waiting" in states


def test_a_config_mistake_is_not_waited_for(write_config) -> None:
    cfg = config.load(write_config(base_config()))
    clock = Clock()

    def open_parts() -> str:
        raise ConfigError("robot3.yaml", "body.settings.port", "not a serial device")

    try:
        open_when_available(cfg, open_parts, Recorder(clock), lambda: False,
                            monotonic=clock.monotonic, sleep=clock.sleep)  # fmt: skip
    except ConfigError:
        pass
    else:
        raise AssertionError("a config mistake must not be waited for")
    assert clock.t == 0.0
