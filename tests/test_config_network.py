"""Network settings a user can get wrong in ways that look harmless: a robot listed as its
own neighbour, and a neighbour ttl no longer than the control period (a neighbour heard
every tick would still expire between two ticks)."""

from __future__ import annotations

import re

import pytest
from conftest import base_config, run_cli

from marabunta import config
from marabunta.errors import ConfigError


def test_a_robot_listed_as_its_own_neighbour_is_one_error_line(write_config) -> None:
    path = write_config(base_config(3, network={"kind": "explicit", "neighbours": [3, 4]}))
    proc = run_cli("check", "--config", str(path))
    assert proc.returncode == 2
    assert re.fullmatch(
        rf"marabunta: error: {re.escape(str(path))}: network\.neighbours\[0\]: "
        r"must be another robot id of the swarm .*, got 3\n",
        proc.stderr,
    ), proc.stderr


def test_explicit_neighbours_without_self_load(write_config) -> None:
    path = write_config(base_config(3, network={"kind": "explicit", "neighbours": [4, 2]}))
    assert config.load(path).neighbours == frozenset({2, 4})


@pytest.mark.parametrize(("period", "ttl"), [(0.1, 0.1), (0.25, 0.25), (0.5, 0.2)])
def test_ttl_must_exceed_the_control_period(write_config, period: float, ttl: float) -> None:
    path = write_config(
        base_config(3, control={"period": period}, network={"kind": "ring", "k": 2, "ttl": ttl})
    )
    with pytest.raises(ConfigError) as info:
        config.load(path)
    assert str(info.value) == (
        f"{path}: network.ttl: must be longer than control.period ({period} s), got {ttl}"
    )


def test_a_ttl_just_above_the_period_loads(write_config) -> None:
    path = write_config(
        base_config(3, control={"period": 0.1}, network={"kind": "ring", "k": 2, "ttl": 0.11})
    )
    cfg = config.load(path)
    assert (cfg.control.period, cfg.network.ttl) == (0.1, 0.11)
