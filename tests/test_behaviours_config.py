"""Behaviours chosen by name in a robot's config: defaults that keep every existing config
running the paper's two behaviours, one-line errors for bad names and settings, and
behaviours (and bodies) that other packages add through entry points."""

from __future__ import annotations

import math
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import yaml

from marabunta import config
from marabunta.behaviour.consensus import HeadingConsensus
from marabunta.behaviour.coverage import AreaCoverage
from marabunta.behaviour.leader import LeaderRotation
from marabunta.behaviour.marching import Marching, MarchingOptions
from marabunta.comms import keys
from marabunta.errors import ConfigError
from marabunta.geometry import Pose
from marabunta.runtime.robot import behaviour_record, make_behaviour

REPO = Path(__file__).resolve().parents[1]
EXAMPLES = REPO / "marabunta" / "examples"


def _run(
    *args: str, cwd: Path | None = None, env: dict | None = None
) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, *args], capture_output=True, text=True, timeout=120, cwd=cwd, env=env
    )


@pytest.fixture(scope="module")
def made_configs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """tools/make_configs.py's output, as a user makes it (README), unmodified."""
    out = tmp_path_factory.mktemp("configs")
    lab = _run("-m", "marabunta", "keygen", "--lab", str(out / "lab.key"))
    assert lab.returncode == 0, lab.stderr
    made = _run(
        str(REPO / "tools/make_configs.py"), "--robots", "3", "--k", "2", "--frequency", "0.04",
        "--out", str(out), "--lab-key", str(out / "lab.pub"),
    )  # fmt: skip
    assert made.returncode == 0, made.stderr
    keys.generate_key(out / "swarm.key")
    return out


def test_make_configs_output_runs_the_paper_behaviours(made_configs: Path) -> None:
    """The twin of every test below that writes a behaviour section: make_configs' files
    name none, and still run the leader's rotation and the followers' consensus."""
    for rid in range(3):
        assert "behaviour" not in yaml.safe_load((made_configs / f"robot-{rid}.yaml").read_text())
    lead = config.load(made_configs / "robot-0.yaml")
    b0 = make_behaviour(lead)
    assert type(b0) is LeaderRotation and lead.behaviour_name == "leader_rotation"
    # θ_L(5 s) = 0 + 2π·0.04·5 = 0.4π
    assert b0.step(5.0, Pose(0, 0, 0), {}).heading == pytest.approx(0.4 * math.pi)
    assert behaviour_record(lead) == {"name": "leader_rotation", "settings": {}}
    follower = config.load(made_configs / "robot-1.yaml")
    b1 = make_behaviour(follower)
    assert type(b1) is HeadingConsensus and b1.neighbours == {0, 2}
    # the mean of 0 and 90° is 45°; at the config's cruise speed
    cmd = b1.step(1.0, Pose(0, 0, 1.0), {0: Pose(0, 0, 0.0), 2: Pose(0, 0, math.pi / 2)})
    assert cmd.heading == pytest.approx(math.pi / 4) and cmd.speed == follower.control.cruise_speed


@pytest.mark.parametrize(
    ("name", "cls"), [("follower.yaml", HeadingConsensus), ("leader.yaml", LeaderRotation)]
)
def test_shipped_examples_keep_their_behaviour(name: str, cls: type, tmp_path: Path) -> None:
    copy = tmp_path / name  # as a user would: copied out of the package first
    copy.write_text((EXAMPLES / name).read_text())
    assert type(make_behaviour(config.load(copy))) is cls


def _config(tmp_path: Path, behaviour: object, **extra: object) -> Path:
    keys.generate_key(tmp_path / "swarm.key", overwrite=True)
    data = {"robot": {"id": 1}, "swarm": {"size": 4}, "behaviour": behaviour, **extra}
    path = tmp_path / "robot.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_a_named_behaviour_is_built_with_its_settings(tmp_path: Path) -> None:
    path = _config(
        tmp_path, {"name": "marching", "settings": {"w_group": 0.5, "avoidance": {"near": 0.4}}}
    )
    cfg = config.load(path)
    b = make_behaviour(cfg)
    assert type(b) is Marching and b.neighbours == {0, 2}  # the ring's k = 2 around robot 1
    assert b.options.w_group == 0.5 and b.options.avoidance.near == 0.4
    assert b.options.w_spread == MarchingOptions.w_spread  # the rest: defaults
    record = behaviour_record(cfg)
    assert record["name"] == "marching" and record["settings"]["w_group"] == 0.5
    assert record["settings"]["radius"] == 0.35  # every setting it ran with
    # a leader may run another behaviour too
    lead = _config(tmp_path, {"name": "area_coverage"}, leader={"frequency": 0.1})
    data = yaml.safe_load(lead.read_text())
    data["robot"]["role"] = "leader"
    lead.write_text(yaml.safe_dump(data))
    assert type(make_behaviour(config.load(lead))) is AreaCoverage


@pytest.mark.parametrize(
    ("behaviour", "expected"),
    [
        (
            {"name": "nope"},
            "robot.yaml: behaviour.name: must be one of area_coverage, go_to, heading_consensus, "
            "leader_rotation, marching, perimeter_defence, got 'nope'",
        ),
        ({"name": "marching", "settings": {"radius": 0}}, "robot.yaml: behaviour.settings.radius:"),
        ({"name": "marching", "settings": {"sped": 1}}, "behaviour.settings.sped: unknown key"),
        ({"name": "go_to", "settings": {"x": 1}}, "robot.yaml: behaviour.settings.y: x and y"),
        ({"name": "go_to", "settings": {"path": [[1, 2, 3]]}}, "behaviour.settings.path[0]: must"),
        ({"name": "leader_rotation"}, "robot.yaml: leader: is required for behaviour leader_"),
        ({"nme": "marching"}, "robot.yaml: behaviour.nme: unknown key"),
        ("marching", "robot.yaml: behaviour: must be a mapping"),
    ],
)  # fmt: skip
def test_bad_behaviour_is_one_line_and_exit_2(
    tmp_path: Path,
    behaviour: object,
    expected: str,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    from marabunta.cli import main

    path = _config(tmp_path, behaviour)
    with pytest.raises(ConfigError):
        config.load(path)
    monkeypatch.chdir(tmp_path)
    assert main(["check", "--config", "robot.yaml"]) == 2  # what `marabunta check` runs
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1, lines
    assert expected in lines[0], lines[0]


PLUGIN = """
import math
from dataclasses import dataclass
from marabunta.behaviour import Behaviour, Command
from marabunta.body.base import Body

class Spin(Behaviour):
    @dataclass(frozen=True)
    class Options:
        rate: float = 1.0
    def __init__(self, ctx, options):
        self.rate = options.rate
    def step(self, t, own, neighbours, obstacles=()):
        return Command(self.rate * t, 0.0)

class NotABehaviour:
    pass
"""


def test_entry_points_add_behaviours_and_bodies(tmp_path: Path) -> None:
    """A package installed beside marabunta (a dist-info on the path, as pip leaves it)
    adds a behaviour and a body by entry point; a plug-in cannot take a built-in name."""
    (tmp_path / "spinplug.py").write_text(PLUGIN)
    info = tmp_path / "spinplug-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: spinplug\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(
        "[marabunta.behaviours]\nspin = spinplug:Spin\nmarching = spinplug:Spin\n"
        "broken = spinplug:NotABehaviour\n\n[marabunta.bodies]\nspinbody = spinplug:Body\n"
    )
    _config(tmp_path, {"name": "spin", "settings": {"rate": 2.0}})
    probe = textwrap.dedent(
        """
        import logging, sys
        logging.basicConfig(level=logging.WARNING, stream=sys.stdout)
        from marabunta import config, body
        from marabunta.behaviour.registry import BEHAVIOURS
        from marabunta.geometry import Pose
        from marabunta.runtime.robot import make_behaviour
        b = make_behaviour(config.load("robot.yaml"))
        print("spin", type(b).__name__, b.step(1.5, Pose(0, 0, 0), {}).heading)
        print("marching", BEHAVIOURS.get("marching").__module__)
        print("names", BEHAVIOURS.names())
        print("bodies", body.names())
        try:
            BEHAVIOURS.get("broken")
        except Exception as err:
            print("broken", type(err).__name__, err)
        """
    )
    env = {"PYTHONPATH": str(tmp_path), "PATH": "/usr/bin:/bin"}
    proc = _run("-c", probe, cwd=tmp_path, env=env)
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    assert "spin Spin 3.0" in out  # rate 2 rad/s · 1.5 s
    assert "marching marabunta.behaviour.marching" in out
    assert "behaviour 'marching' from entry point spinplug:Spin ignored" in out
    assert "'spin'" in out and "'broken'" in out
    assert "bodies ['ebot', 'sim', 'spinbody']" in out
    assert "broken UsageError behaviour 'broken': spinplug:NotABehaviour is not a Behaviour" in out


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["--behaviour", "nope"], "--behaviour must be one of area_coverage, go_to, "),
        (
            ["--behaviour", "marching", "--behaviour-setting", "radius=-1"],
            "--behaviour-setting: behaviour.settings.radius: must be from 0 to 100 m, got -1.0",
        ),
        (
            ["--behaviour", "go_to", "--behaviour-setting", "x=1", "--behaviour-setting", "y=1",
             "--behaviour-setting", "avoidance.near=3"],
            "--behaviour-setting: behaviour.settings.avoidance.near: must be from 0 to max_range",
        ),
        (["--behaviour", "marching", "--behaviour-setting", "radius"], "must look like KEY=VALUE"),
        (["--behaviour-setting", "radius=1"], "--behaviour-setting needs --behaviour"),
        (["--duration", "10"], "--duration is for a --behaviour run"),
        (["--behaviour", "marching", "--k", "2", "4"], "takes one --k and one --frequency"),
    ],
)  # fmt: skip
def test_swarm_behaviour_arguments_are_checked_before_running(
    args: list[str], expected: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from marabunta.cli import main

    assert main(["swarm", "--out", str(tmp_path / "out"), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and expected in err[0], err
    assert not (tmp_path / "out").exists()  # refused before anything was started


def test_a_plugin_that_fails_at_import_is_one_line_naming_it_and_exit_2(tmp_path: Path) -> None:
    """A user's plug-in with a bug at import (not a missing library) is named in one line
    by ``check``, exit 2, with no traceback; settings for a behaviour that takes none say so."""
    (tmp_path / "buggyplug.py").write_text("raise RuntimeError('half-written plug-in')\n")
    info = tmp_path / "buggyplug-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: buggyplug\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[marabunta.behaviours]\nbuggy = buggyplug:Buggy\n")
    env = {"PYTHONPATH": str(tmp_path), "PATH": "/usr/bin:/bin"}
    _config(tmp_path, {"name": "buggy"})
    proc = _run("-m", "marabunta", "check", "--config", "robot.yaml", cwd=tmp_path, env=env)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert "behaviour 'buggy'" in lines[0] and "RuntimeError: half-written plug-in" in lines[0]
    _config(tmp_path, {"name": "heading_consensus", "settings": {"gain": 1}})
    proc = _run("-m", "marabunta", "check", "--config", "robot.yaml", cwd=tmp_path, env=env)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert "behaviour.settings.gain: unknown key (it takes no keys)" in lines[0]
