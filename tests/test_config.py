"""Config loading: typed objects, strict validation, one-line errors that name file and key."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from conftest import base_config, run_cli

from marabunta import config
from marabunta.errors import ConfigError

EXAMPLES = Path(config.__file__).parent / "examples"


@pytest.mark.parametrize("name", ["follower.yaml", "leader.yaml"])
def test_shipped_examples_load(name: str, tmp_path: Path) -> None:
    copy = tmp_path / name  # as a user would: copied out of the package first
    copy.write_text((EXAMPLES / name).read_text())
    cfg = config.load(copy)
    assert cfg.key_path == tmp_path / "swarm.key"
    assert cfg.ids == list(range(11))
    assert cfg.control.period == 0.1
    assert cfg.comms_options.mode == "multicast"
    if name == "leader.yaml":
        assert cfg.is_leader and cfg.leader is not None and cfg.leader.frequency == 0.04
    else:
        assert cfg.neighbours == frozenset({2, 4})
        assert cfg.body_options.time_constant == 0.15


@pytest.mark.parametrize("name", ["follower.yaml", "leader.yaml"])
def test_an_example_run_in_place_writes_nothing_into_the_package(name: str) -> None:
    before = sorted(p.name for p in EXAMPLES.iterdir())
    proc = run_cli("run", "--config", str(EXAMPLES / name), "--duration", "0.2")
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1
    assert re.search(r"swarm\.key_file: resolves to .*inside the marabunta package; copy", lines[0])
    assert sorted(p.name for p in EXAMPLES.iterdir()) == before  # no key, no logs/


def test_typed_objects_and_relative_paths(write_config) -> None:
    path = write_config(base_config(3, network={"kind": "ring", "k": 4}))
    cfg = config.load(path)
    assert cfg.robot.id == 3 and cfg.robot.role == "follower"
    assert cfg.neighbours == frozenset({1, 2, 4, 5})
    assert cfg.k_resolved == 4
    assert cfg.key_path == path.parent / "swarm.key"
    assert cfg.log_dir == path.parent / "logs"
    assert cfg.comms_options.channel == "test"
    assert cfg.to_dict()["network"]["k"] == 4


def test_paper_example_message(write_config) -> None:
    path = write_config(base_config(3, network={"kind": "ring", "k": 3}))
    with pytest.raises(ConfigError) as info:
        config.load(path)
    assert str(info.value) == f"{path}: network.k: must be an even integer from 2 to 10, got 3"


@pytest.mark.parametrize(
    ("mutate", "key", "fragment"),
    [
        (lambda c: c["network"].update(colour="red"), "network.colour", "unknown key"),
        (lambda c: c.update(extra={}), "extra", "unknown key"),
        (lambda c: c["robot"].update(role="boss"), "robot.role", "'follower', 'leader'"),
        (lambda c: c["robot"].update(id=42), "robot.id", "one of the swarm's robot ids"),
        (lambda c: c["robot"].update(id="three"), "robot.id", "must be an integer"),
        (lambda c: c["control"].update(period=-1), "control.period", "from 0.001 to 10"),
        (lambda c: c["network"].update(k=12), "network.k", "from 2 to 10, got 12"),
        (lambda c: c["network"].update(ttl=0.05), "network.ttl", "longer than control.period"),
        (lambda c: c["network"].update(kind="explicit"), "network.neighbours", "must list"),
        (
            lambda c: c["network"].update(kind="explicit", neighbours=[1, 99]),
            "network.neighbours[1]",
            "another robot id",
        ),
        (lambda c: c["comms"].update(backend="carrier-pigeon"), "comms.backend", "must be one of"),
        (
            lambda c: c["comms"]["settings"].update(chanel="x"),
            "comms.settings.chanel",
            "unknown key",
        ),
        (
            lambda c: c["body"]["settings"].update(time_constant=-2),
            "body.settings.time_constant",
            "from 0.001 to 100 s, got -2",
        ),
        (lambda c: c.pop("robot"), "robot", "is required"),
        (lambda c: c["swarm"].update(ids=[0, 1, 1]), "swarm.ids", "must not repeat"),
        (lambda c: c["leader"].update(frequency="fast"), "leader.frequency", "must be a number"),
    ],
)
def test_errors_name_the_key(write_config, mutate, key: str, fragment: str) -> None:
    data = base_config()
    mutate(data)
    path = write_config(data)
    with pytest.raises(ConfigError) as info:
        config.load(path)
    err = info.value
    assert err.file == str(path)
    assert err.key == key, str(err)
    assert fragment in str(err)
    assert "\n" not in str(err)


def test_leader_needs_its_section(write_config) -> None:
    data = base_config(0, robot={"id": 0, "role": "leader"})
    del data["leader"]
    with pytest.raises(ConfigError, match=r"leader: is required for robot.role: leader"):
        config.load(write_config(data))


def test_yaml_syntax_error_names_the_line(write_config, tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("robot:\n  id: [1, 2\n")
    with pytest.raises(ConfigError, match=r"bad.yaml: .*line \d+"):
        config.load(bad)


def test_cli_exits_2_with_one_line_naming_the_key(write_config) -> None:
    path = write_config(base_config(3, network={"kind": "ring", "k": 3}))
    proc = run_cli("run", "--config", str(path))
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert lines == [
        f"marabunta: error: {path}: network.k: must be an even integer from 2 to 10, got 3"
    ]


def test_cli_missing_file_and_bad_flag(tmp_path: Path) -> None:
    proc = run_cli("run", "--config", str(tmp_path / "nope.yaml"))
    assert proc.returncode == 2 and "nope.yaml" in proc.stderr and "Traceback" not in proc.stderr
    proc = run_cli("swarm", "--k", "3")
    assert proc.returncode == 2 and "--k must be an even integer" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    proc = run_cli("run", "--config")
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1


def test_k_auto_picks_k_star_from_the_theory(write_config) -> None:
    from marabunta.lab.theory import response

    slow = base_config(3, network={"kind": "ring", "k": "auto", "omega0": 3.0})
    slow["leader"]["frequency"] = 0.005
    cfg = config.load(write_config(slow))
    assert cfg.k_resolved == 10 and cfg.neighbours == frozenset(set(range(11)) - {3})
    fast = base_config(3, network={"kind": "ring", "k": "auto", "omega0": 3.0})
    fast["leader"]["frequency"] = 0.5
    cfg = config.load(write_config(fast))
    assert cfg.k_resolved == 2 and cfg.neighbours == frozenset({2, 4})
    # the choice is the argmax of the linear response over the even ring degrees
    choice = cfg.k_auto
    # ω = 2πf (1/ω0 + τ), τ = control.period = 0.1 s (the information age, docs section 5)
    assert choice is not None
    assert choice["omega_model"] == pytest.approx(2 * 3.14159265 * 0.5 * (1 / 3 + 0.1))
    import numpy as np

    h2 = response.h2_ring_sweep(10, np.arange(2, 11, 2), np.array([choice["omega_model"]]))
    assert int(np.arange(2, 11, 2)[np.argmax(h2[:, 0])]) == 2
    assert set(choice["H2_over_N"]) == {2, 4, 6, 8, 10}


def test_k_auto_needs_omega0_and_a_leader_frequency(write_config) -> None:
    data = base_config(3, network={"kind": "ring", "k": "auto"})
    with pytest.raises(ConfigError) as info:
        config.load(write_config(data))
    assert info.value.key == "network.omega0"
    del data["leader"]
    data["network"]["omega0"] = 3.0
    with pytest.raises(ConfigError) as info:
        config.load(write_config(data))
    assert info.value.key == "leader.frequency"
    data["network"]["k"] = "many"
    with pytest.raises(ConfigError, match=r"network.k: must be an integer or one of 'auto'"):
        config.load(write_config(data))


def test_k_auto_phase_metric_follows_the_heading_experiment(write_config) -> None:
    # ω0 = 5.9 rad/s with ΔT = 0.1 s: the effective rate 1/(1/5.9 + 0.1) = 3.7 rad/s
    data = base_config(3, network={"kind": "ring", "k": "auto", "omega0": 5.9})
    data["leader"]["frequency"] = 0.08
    assert config.load(write_config(data)).k_resolved == 10  # the paper's linear H²
    data["network"]["auto_metric"] = "phase"
    cfg = config.load(write_config(data))
    assert cfg.k_resolved == 2  # the nonlinear followers slip at k = 10
    assert cfg.k_auto is not None and cfg.k_auto["metric"] == "phase"
    assert cfg.k_auto["H2_over_N"][2] > cfg.k_auto["H2_over_N"][10] + 0.3


def test_unwritable_log_dir_names_the_key(write_config, tmp_path: Path) -> None:
    blocker = tmp_path / "not-a-dir"
    blocker.write_text("a file where the log folder should be")
    path = write_config(base_config(3, log={"dir": str(blocker)}))
    proc = run_cli("run", "--config", str(path), "--duration", "1")
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert f"{path}: log.dir: cannot open log file" in proc.stderr


def test_derived_values_follow_the_sections_they_come_from(write_config) -> None:
    """Neighbours and k are computed from ``network`` and ``swarm`` where they are asked for,
    not stored beside them: the same config with another ring k has that k's neighbours
    (a ring of k links each robot to the k/2 nearest ids on each side, modulo 11)."""
    import dataclasses

    cfg = config.load(write_config(base_config(3, network={"kind": "ring", "k": 4})))
    other = dataclasses.replace(cfg, network=dataclasses.replace(cfg.network, k=6))
    assert other.k_resolved == 6
    assert other.neighbours == frozenset({0, 1, 2, 4, 5, 6})
    assert cfg.k_resolved == 4 and cfg.neighbours == frozenset({1, 2, 4, 5})
    wide = dataclasses.replace(other, robot=dataclasses.replace(cfg.robot, id=0))
    assert wide.neighbours == frozenset({8, 9, 10, 1, 2, 3})  # the ring wraps round
    assert other.source == cfg.source and other.body_options == cfg.body_options


def test_k_auto_gives_each_caller_its_own_copy(write_config) -> None:
    """The choice behind ``k: auto`` is computed once per set of inputs, but a caller that
    edits what it got (a log header being built) does not change what the next one reads."""
    cfg = config.load(
        write_config(base_config(3, network={"kind": "ring", "k": "auto", "omega0": 1.0}))
    )
    first = cfg.k_auto
    assert first is not None and first["k"] == cfg.k_resolved
    first["k"] = -1
    first.clear()
    again = config.load(
        write_config(base_config(3, network={"kind": "ring", "k": "auto", "omega0": 1.0}))
    )
    assert cfg.k_auto is not None and cfg.k_auto["k"] == cfg.k_resolved == again.k_resolved


def test_backend_options_are_each_backends_own_class(write_config) -> None:
    """``options_of`` hands a backend's settings over as its registry's Options class, and
    a backend with another class is a one-line ConfigError naming the file and the key."""
    from marabunta.body.ebot.body import EbotOptions
    from marabunta.body.sim import SimOptions
    from marabunta.comms.virtual import VirtualOptions

    path = write_config(base_config(3))
    cfg = config.load(path)
    assert cfg.options_of("comms", VirtualOptions) == VirtualOptions(channel="test")
    assert cfg.options_of("body", SimOptions).seed == 3
    with pytest.raises(ConfigError, match=r"robot3\.yaml: body\.backend: 'sim' has SimOptions"):
        cfg.options_of("body", EbotOptions)
