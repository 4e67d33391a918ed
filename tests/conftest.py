"""Shared fixtures: configs in temporary folders, swarm keys, subprocess helpers."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
import yaml

from marabunta.comms import keys

# fixtures for installing marabunta as on a robot (wheel, wheelhouse, staging roots), and
# real sshd processes on loopback standing in for the robots' computers
pytest_plugins = ["robot_install", "sshd_robots"]

#: The suite runs on two xdist workers (README: ``-n 2 --dist loadgroup``).  Each module is
#: one group, so its module-scoped fixtures (swarm runs, emulators) are built once; the
#: modules that install marabunta as on a robot share one group, so their session fixtures
#: (the wheel, the wheelhouse in the user's cache) are built once and never raced.
SHARED_GROUPS = {
    "test_deploy": "robot-install",
    "test_fleet": "robot-install",
    # the robot under a real systemd (systemd-nspawn): the same wheel and wheelhouse; not
    # real-time, so it runs on the other worker beside the real-time group
    "test_boot": "robot-install",
}
#: Modules handed out first, longest first (seconds measured on 2 cores, idle): a long module
#: started last would leave one worker idle while the other finishes it.  Only an order.
LONGEST_FIRST = [
    "test_deploy", "test_fleet", "test_boot",  # one group: 114 s, + 135 s (boot, tree cached)
    "test_swarm_xbee",  # 80
    "test_compare",  # 72
    "test_swarm",  # 61
    "test_swarm_ebot",  # 49
    "test_comms_xbee",  # 35
    "test_ebot_body",  # 28
    "test_ebot_driver",  # 20
    "test_tune_cli",  # 20
    "test_localiser_emulator",  # 20
    "test_hostile_config",  # 20
]  # fmt: skip


#: Modules whose assertions depend on wall-clock timing: robots, radios and firmware
#: emulated in real time (or a few times faster).  They form one xdist group, so they run
#: one after another on one worker, never beside each other (measured with every module
#: spread over both workers and two CPU hogs: the relay tuning, the 60 s drive and both
#: eleven-robot radio tests failed); the other worker runs everything else meanwhile.
#: The group is handed out first: it is the longest.
REALTIME = {
    "test_adaptive_swarm", "test_arena_ebot", "test_arena_swarm", "test_clock_drift",
    "test_comms_xbee", "test_ebot_body", "test_ebot_driver", "test_ebot_firmware",
    "test_flood", "test_localiser_emulator", "test_main_job", "test_notify", "test_scale",
    "test_schedule_swarm", "test_swarm", "test_swarm_ebot", "test_swarm_xbee",
    "test_tune_cli", "test_watch_browser", "test_xbee_emulator",
}  # fmt: skip
#: Real-time modules of the lab's side: robots reached over real sshd, hosts in network
#: namespaces, a page's snapshot rate.  Their timing is seconds of ssh and network slack,
#: not a robot's control period, so they form a second group that runs on the other
#: worker beside the first (one real-time group held the suite's critical path).
REALTIME_LAB = {
    "test_fleet_recipe", "test_hosts", "test_lan", "test_opcmds_live", "test_service",
    "test_watch",
}  # fmt: skip


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Mark the real-time modules, group the tests by module for xdist and start the
    longest modules first."""
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}

    def module(item: pytest.Item) -> str:
        return item.module.__name__ if getattr(item, "module", None) else item.nodeid

    def realtime(item: pytest.Item) -> str | None:
        # an ``offclock`` test of a real-time module (a usage error, a parse: nothing timed)
        # runs in its module's own group, on whichever worker is free, beside anything
        if item.get_closest_marker("offclock") is not None:
            return None
        name = module(item)
        return "realtime" if name in REALTIME else "realtime-lab" if name in REALTIME_LAB else None

    grouped = config.pluginmanager.hasplugin("xdist")  # its marker exists only with it
    for item in items:
        name = module(item)
        timed = realtime(item)
        if timed:
            item.add_marker(pytest.mark.realtime)
        if grouped:
            group = timed or SHARED_GROUPS.get(name, name)
            item.add_marker(pytest.mark.xdist_group(group))
    # stable: file order kept within a rank
    items.sort(key=lambda item: (not realtime(item), rank.get(module(item), len(rank))))


def base_config(rid: int = 3, **over: Any) -> dict[str, Any]:
    """A valid follower config mapping on the virtual backend; ``over`` replaces sections."""
    cfg: dict[str, Any] = {
        "robot": {"id": rid, "role": "follower"},
        "swarm": {"size": 11, "key_file": "swarm.key"},
        "leader": {"frequency": 0.04, "initial_heading": 0.0},
        "control": {"period": 0.1, "cruise_speed": 0.05},
        "network": {"kind": "ring", "k": 2, "ttl": 1.5},
        "comms": {"backend": "virtual", "settings": {"channel": "test"}},
        "body": {"backend": "sim", "settings": {"seed": rid}},
        "log": {"dir": "logs"},
    }
    cfg.update(over)
    return cfg


@pytest.fixture
def write_config(tmp_path: Path):
    """write_config(mapping, name="robot3.yaml") -> path, with a swarm key beside it."""
    key = tmp_path / "swarm.key"
    if not key.exists():
        keys.generate_key(key)

    def write(data: dict[str, Any], name: str = "robot3.yaml") -> Path:
        path = tmp_path / name
        path.write_text(yaml.safe_dump(data, sort_keys=False))
        return path

    return write


def run_cli(
    *args: str, cwd: Path | None = None, timeout: float = 120
) -> subprocess.CompletedProcess:
    """Run ``python -m marabunta ARGS`` as a user would."""
    env = dict(os.environ)
    env.pop("PYTHONWARNINGS", None)
    return subprocess.run(
        [sys.executable, "-m", "marabunta", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
        stdin=subprocess.DEVNULL,
    )


def run_python(code: str, timeout: float = 120) -> subprocess.CompletedProcess:
    """Run ``code`` in a fresh interpreter that imports this checkout's marabunta."""
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parent.parent)}
    return subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=timeout
    )


def wait_for(pred, timeout: float = 60.0, what: str = "condition") -> None:  # type: ignore[no-untyped-def]
    """Poll ``pred`` every 50 ms until it is true; fail naming ``what`` after ``timeout`` s."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def table_row(table: str, rid: int) -> str:
    """The row of robot ``rid`` in a ``marabunta fleet`` table."""
    for line in table.splitlines():
        if line.split()[:1] == [str(rid)]:
            return line
    raise AssertionError(f"no row for robot {rid} in:\n{table}")
