"""The leader schedule: its heading against hand integrals, its config keys and its CLI errors."""

from __future__ import annotations

import math
from fractions import Fraction
from pathlib import Path

import pytest
from conftest import base_config, run_cli

from marabunta import config
from marabunta.errors import ConfigError
from marabunta.geometry import wrap
from marabunta.runtime.robot import make_behaviour

TWO_STEPS = [{"frequency": 0.05, "duration": 10.0}, {"frequency": 0.2, "duration": 5.0}]


def leader_config(write_config, leader: dict) -> config.RobotConfig:
    """A leader's config as a user writes it, loaded from its YAML file."""
    data = base_config(0, robot={"id": 0, "role": "leader"}, leader=leader)
    return config.load(write_config(data, "leader.yaml"))


def hand_turns_repeat(t: float) -> float:
    """∫ f by hand for 0.05 Hz × 10 s then 0.2 Hz × 5 s, repeated (1.5 turns a 15 s pass)."""
    passes, r = divmod(t, 15.0)
    inside = 0.05 * r if r <= 10.0 else 0.5 + 0.2 * (r - 10.0)
    return 1.5 * passes + inside


def hand_turns_hold(t: float) -> float:
    """The same steps, then 0.2 Hz for ever."""
    if t <= 10.0:
        return 0.05 * t
    return 0.5 + 0.2 * (t - 10.0)


def angle_gap(a: float, b: float) -> float:
    return abs(math.remainder(a - b, 2.0 * math.pi))


@pytest.mark.parametrize(
    ("end", "hand"), [("repeat", hand_turns_repeat), ("hold", hand_turns_hold)]
)
def test_leader_heading_is_the_integral_of_its_schedule(write_config, end, hand) -> None:
    cfg = leader_config(
        write_config, {"schedule": TWO_STEPS, "schedule_end": end, "initial_heading": 30}
    )
    leader = make_behaviour(cfg)
    theta0 = math.radians(30)
    for t in [0.0, 3.0, 9.99, 10.0, 12.5, 14.999, 15.0, 17.0, 26.0, 31.0, 44.2, 100.0]:
        want = wrap(theta0 + 2.0 * math.pi * hand(t))
        assert angle_gap(leader.heading_at(t), want) < 1e-9, (end, t)


def test_leader_heading_is_continuous_across_every_switch(write_config) -> None:
    leader = make_behaviour(leader_config(write_config, {"schedule": TWO_STEPS}))
    for t in (10.0, 15.0, 25.0, 30.0, 150.0):
        before, after = leader.heading_at(t - 1e-7), leader.heading_at(t + 1e-7)
        # the fastest step turns 2π·0.2·1e-7 rad in 1e-7 s: nothing jumps
        assert angle_gap(before, after) < 2e-6, t


def test_leader_heading_keeps_its_precision_after_months(write_config) -> None:
    """An exact rational integral at t = 10⁷ s (666,666 passes and 10 s): no drift."""
    leader = make_behaviour(leader_config(write_config, {"schedule": TWO_STEPS}))
    t = Fraction(10_000_000)
    passes, r = divmod(t, 15)
    turns = Fraction(3, 2) * passes + Fraction(1, 20) * r  # r = 10: the end of step one
    want = wrap(2.0 * math.pi * float(turns % 1))
    assert angle_gap(leader.heading_at(float(t)), want) < 1e-6


def test_leader_frequency_alone_still_turns_at_that_frequency(write_config) -> None:
    leader = make_behaviour(leader_config(write_config, {"frequency": 0.04}))
    assert angle_gap(leader.heading_at(12.5), wrap(2.0 * math.pi * 0.04 * 12.5)) < 1e-12


def test_the_schedule_is_in_the_log_header_config(write_config) -> None:
    cfg = leader_config(write_config, {"schedule": TWO_STEPS, "schedule_end": "hold"})
    leader = cfg.to_dict()["leader"]
    assert leader["schedule"] == TWO_STEPS and leader["schedule_end"] == "hold"
    # what the analysis reads back from a header
    from marabunta.lab.analysis.experiment import leader_pace

    freq, schedule = leader_pace({"config": cfg.to_dict()})
    assert schedule is not None and schedule.steps == ((0.05, 10.0), (0.2, 5.0))
    assert freq == pytest.approx(hand_turns_hold(15.0) / 15.0)


@pytest.mark.parametrize(
    ("leader", "key", "words"),
    [
        ({"schedule": []}, "leader.schedule", "must list 1 to"),
        (
            {"frequency": 0.1, "schedule": TWO_STEPS},
            "leader.frequency",
            "must be left out when leader.schedule is given",
        ),
        ({"schedule": [{"frequency": 0.1, "duration": 0}]}, "leader.schedule[0].duration", "(0,"),
        (
            {"schedule": [TWO_STEPS[0], {"frequency": -0.1, "duration": 3}]},
            "leader.schedule[1].frequency",
            "(0, 10]",
        ),
        (
            {"schedule": [{"frequency": 0.1, "duration": 3, "ramp": 1}]},
            "leader.schedule[0].ramp",
            "unknown key",
        ),
        ({"schedule": TWO_STEPS, "schedule_end": "loop"}, "leader.schedule_end", "must be one of"),
        ({"frequency": 0.1, "schedule_end": "hold"}, "leader.schedule_end", "only allowed"),
        ({"schedule": "0.1:10"}, "leader.schedule", "list"),
        ({"initial_heading": 0}, "leader.frequency", "is required"),
    ],
)
def test_a_bad_schedule_names_the_file_and_key(write_config, leader, key, words) -> None:
    with pytest.raises(ConfigError) as err:
        leader_config(write_config, leader)
    text = str(err.value)
    assert "leader.yaml" in text and f"{key}:" in text and words in text, text
    assert "\n" not in text


def test_check_refuses_a_bad_schedule_in_one_line_with_status_2(write_config) -> None:
    data = base_config(
        0, robot={"id": 0, "role": "leader"}, leader={"schedule": [{"frequency": 0.1}]}
    )
    path = write_config(data, "leader.yaml")
    proc = run_cli("check", "--config", str(path))
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "leader.yaml" in lines[0], proc.stderr
    assert "leader.schedule[0].duration: is required" in lines[0]
    assert "Traceback" not in proc.stderr


def in_process(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str]:
    """``marabunta ARGS`` through the same entry point, in this process: (status, stderr)."""
    from marabunta.cli import main

    capsys.readouterr()
    try:
        code = main(list(args))
    except SystemExit as stop:  # argparse's own errors
        code = int(stop.code or 0)
    return code, capsys.readouterr().err


SWARM_MISTAKES = [
    (["--schedule", "0.1:x"], "step 1: expected two numbers HZ:S"),
    (["--schedule", "0.1:10,0.2"], "step 2: expected HZ:S"),
    (["--schedule", "0.1:10,0:5"], "step 2: frequency must be in (0, 10]"),
    (["--schedule", "0.1:-3"], "step 1: duration must be in (0, 1e7]"),
    (["--schedule", "0.1:10", "--frequency", "0.1"], "not allowed with argument"),
    (["--schedule", "0.1:10", "--periods", "1.5"], "whole passes of the schedule"),
    (["--frequency", "0.1", "--omega0", "6"], "--omega0 needs --schedule"),
    (["--schedule", "0.1:10", "--omega0", "-1"], "--omega0 must be in (0, 1000]"),
]


def test_swarm_schedule_mistake_as_a_user_runs_it(tmp_path: Path) -> None:
    proc = run_cli("swarm", "--robots", "3", "--schedule", "0.1:10,0:5", "--out", str(tmp_path))
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "step 2: frequency must be in (0, 10]" in lines[0], proc.stderr


@pytest.mark.parametrize(("args", "words"), SWARM_MISTAKES)
def test_swarm_schedule_mistakes_are_one_line_and_status_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args, words
) -> None:
    out = tmp_path / "out"
    code, err = in_process(capsys, "swarm", "--robots", "3", *args, "--out", str(out))
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and words in lines[0], err
    assert not out.exists()  # refused before anything ran


def test_theory_schedule_mistakes_are_one_line_and_status_2(
    capsys: pytest.CaptureFixture[str],
) -> None:
    proc = run_cli("theory", "schedule", "--schedule", "0.1:10", "--omega0", "6", "--k", "3")
    assert proc.returncode == 2 and "--k must be even" in proc.stderr, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    for args, words in [
        (["--schedule", "0.1:10", "--omega0", "0"], "--omega0 must be in (0, 1000]"),
        (["--schedule", "0.1:10:3", "--omega0", "6"], "step 1: expected HZ:S"),
        (["--schedule", "0.1:10", "--omega0", "6", "--switch-delay", "-1"], "--switch-delay"),
        (["--schedule", "0.1:10", "--omega0", "6", "--cycles", "0"], "--cycles"),
    ]:
        code, err = in_process(capsys, "theory", "schedule", *args)
        assert code == 2, (args, err)
        lines = err.strip().splitlines()
        assert len(lines) == 1 and words in lines[0], err


def test_the_changes_of_pace_are_where_the_frequency_changes() -> None:
    """What the heading plot marks: a step to the same frequency is no change of pace."""
    from marabunta.behaviour.leader import LeaderSchedule

    repeat = LeaderSchedule(((0.05, 10.0), (0.2, 5.0)), "repeat")
    assert repeat.switch_times(46.0) == [10.0, 15.0, 25.0, 30.0, 40.0, 45.0]
    swarm = LeaderSchedule(((0.05, 3.0), (0.05, 10.0), (0.2, 5.0)), "hold")
    assert swarm.switch_times(100.0) == [13.0]


@pytest.mark.parametrize(("end", "window"), [("repeat", (15.0, 45.0)), ("hold", (7.0, 50.0))])
def test_logs_without_a_manifest_are_measured_over_whole_passes(end, window) -> None:
    """Real robots' logs (no run.json): the passes of a repeating schedule that the common
    span holds, counted from the leader's origin; a held schedule: the span as is."""
    import numpy as np

    from marabunta.behaviour.leader import LeaderSchedule
    from marabunta.lab.analysis.experiment import RobotTrack, RunData, default_window

    origin = 1000.0
    t = origin + np.arange(7.0, 50.0001, 0.1)
    tracks = {
        i: RobotTrack(i, "leader" if i == 0 else "follower", t, np.zeros(t.size), {})
        for i in (0, 1)
    }
    sched = LeaderSchedule(((0.05, 10.0), (0.2, 5.0)), end)
    run = RunData(tracks, 0, sched.mean_frequency, "r", schedule=sched, leader_origin=origin)
    t0, t1 = default_window(run)
    assert (t0 - origin, t1 - origin) == pytest.approx(window)


@pytest.mark.parametrize(
    ("end", "t", "turns"),
    [
        # 0.02 Hz × 100 s then 0.08 Hz × 50 s: 2 + 4 = 6 turns a 150 s pass
        ("repeat", 60.0, 1.2),  # 0.02 × 60
        ("repeat", 130.0, 2.0 + 0.08 * 30),
        ("repeat", 400.0, 2 * 6 + 0.02 * 100),  # two whole passes, then 100 s of the first step
        ("repeat", 575.0, 3 * 6 + 2.0 + 0.08 * 25),
        ("hold", 400.0, 6 + 0.08 * 250),  # the last step's 0.08 Hz from 150 s on
    ],
)  # fmt: skip
def test_the_leaders_turns_are_the_integral_of_its_schedule_over_passes(
    end: str, t: float, turns: float
) -> None:
    """∫_0^t f(s) ds by hand, across whole passes of a repeating schedule (what the
    analysis turns the leader's first heading back by)."""
    from marabunta.behaviour.leader import LeaderSchedule

    sched = LeaderSchedule(((0.02, 100.0), (0.08, 50.0)), end)  # type: ignore[arg-type]
    assert sched.turns_at(t) == pytest.approx(turns, abs=1e-9)
    assert sched.phase_at(t) == pytest.approx(2 * math.pi * (turns % 1.0), abs=1e-9)
