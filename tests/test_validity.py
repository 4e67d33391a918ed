"""Did a run hold its clock?  ``validity.judge`` on logs written with the robots' own log
writer (``JsonlWriter``, ``tick_line``, ``RxLog``), each edge case built so that the
expected share is known by construction, and ``marabunta analyse`` leaving runs that
are not valid out of its fit."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import pytest
from conftest import run_cli
from test_compare import GRID, write_sim_logs

from marabunta.lab.analysis.experiment import load_run
from marabunta.lab.analysis.validity import LIMITS, judge, read_radio_report
from marabunta.logs.jsonl import JsonlWriter
from marabunta.logs.records import RxLog, tick_line

T0 = 1.8e9  # the run's origin (wall clock, s)
PERIOD = 0.1
WINDOW = (T0 + 10.0, T0 + 70.0)  # 60 s measured after 10 s of settling: 600 ticks


def write_log(
    folder: Path,
    rid: int,
    *,
    robots: int = 3,
    start: float = 0.0,
    end: float = 70.0,
    gaps: tuple[tuple[float, float], ...] = (),
    overruns: int = 0,
    decoder: dict[str, int] | None = None,
    bus: dict[str, int] | None = None,
    every_nth_lost: int = 0,
    events: tuple[tuple[float, str], ...] = (),
    footer: bool = True,
    speedup: float = 1.0,
) -> int:
    """One robot's log as the runtime writes it: ticks every ΔT from ``start`` to ``end``
    (s after the origin, none inside ``gaps``), a frame from every other robot each tick
    (each sender's every ``every_nth_lost``-th seq never arrives), ``events``, a footer.
    Returns the ticks written."""
    folder.mkdir(parents=True, exist_ok=True)
    w = JsonlWriter(folder / f"robot-{rid}.jsonl", fsync_interval=0)
    w.write_header(
        {
            "type": "header",
            "format": 2,
            "run_id": "synthetic",
            "robot_id": rid,
            "role": "leader" if rid == 0 else "follower",
            "k": robots - 1,
            "period": PERIOD,
            "speedup": speedup,
            "config": {"leader": {"frequency": 0.05}, "network": {"kind": "ring", "k": 2}},
        }
    )
    rx = RxLog(w, "summary", 2.0)
    pending = sorted(events)
    n = ticks = 0
    while (t := start + n * PERIOD) <= end + 1e-9:
        n += 1
        if any(a < t < b for a, b in gaps):
            continue
        while pending and pending[0][0] <= t:
            te, name = pending.pop(0)
            w.write({"type": "event", "event": name, "robot": 1, "t_wall": T0 + te, "t_mono": te})
        for sender in range(robots):
            if sender != rid and not (every_nth_lost and n % every_nth_lost == 0):
                rx.frame(sender, n, 1, T0 + t - 0.002, T0 + t, t, 0.0)
        w.write_line(tick_line(n, T0 + t, t, t, 0.3 * t, 0.0, 0.0, 0.0, 0.1, [], 0.0))
        rx.tick(t)
        ticks += 1
        w.flush()
    rx.close()
    if footer:
        dec = {"accepted": ticks * (robots - 1), **(decoder or {})}
        w.write(
            {
                "type": "footer",
                "ticks": ticks,
                "overruns": overruns,
                "decoder": dec,
                "bus": {"sent": ticks, "received": ticks, **(bus or {})},
            }
        )
    w.close()
    return ticks


def judged(folder: Path, radio: dict | None = None):
    return judge(load_run(folder), *WINDOW, radio=radio)


def test_a_clean_run_is_valid(tmp_path: Path) -> None:
    for rid in range(3):
        write_log(tmp_path, rid)
    v = judged(tmp_path)
    assert v.valid and v.problems == [] and v.notes == []
    # every robot ticked each of the window's 600 periods (both edges are ticks: 601)
    assert v.checks["coverage"]["worst"] == pytest.approx(601 / 600, abs=1e-4)
    assert v.checks["stall_periods"]["worst"] == pytest.approx(1.0, abs=1e-6)
    assert v.checks["lost_share"]["worst"] == 0.0
    assert v.to_json()["valid"] is True


@pytest.mark.parametrize(("overruns", "valid"), [(12, True), (60, False)])
def test_overruns_over_two_percent_of_the_deadlines_make_the_run_not_valid(
    tmp_path: Path, overruns: int, valid: bool
) -> None:
    ticks = [write_log(tmp_path, rid, overruns=overruns if rid == 2 else 0) for rid in range(3)]
    v = judged(tmp_path)
    share = overruns / (ticks[2] + overruns)  # 12 of 713 deadlines: 1.7 %; 60: 7.8 %
    assert v.checks["overrun_share"] == {"worst": round(share, 4), "robot": 2}
    assert v.valid is valid
    if not valid:
        assert v.kinds == ["overruns"]
        assert v.problems == [f"overruns: robot 2 skipped {share:.1%} of its deadlines (limit 2%)"]


def test_a_stall_inside_the_window_is_named_with_its_length(tmp_path: Path) -> None:
    write_log(tmp_path, 0)
    write_log(tmp_path, 1, gaps=((30.0, 32.05),))  # ticks at 30.0 and 32.1: 2.1 s
    write_log(tmp_path, 2)
    v = judged(tmp_path)
    assert v.checks["stall_periods"]["robot"] == 1
    assert v.checks["stall_periods"]["worst"] == pytest.approx(21.0, abs=1e-3)
    assert "stall" in v.kinds and not v.valid
    # 20 ticks missing of 601: coverage 581/600 = 96.8 %, above its 95 % limit
    assert v.checks["coverage"]["worst"] == pytest.approx(581 / 600, abs=1e-4)
    assert "coverage" not in v.kinds


def test_a_stall_just_within_the_limit_passes(tmp_path: Path) -> None:
    write_log(tmp_path, 0, gaps=((30.0, 30.95),))  # 30.0 to 31.0: 10 periods
    write_log(tmp_path, 1)
    write_log(tmp_path, 2)
    v = judged(tmp_path)
    assert v.checks["stall_periods"]["worst"] == pytest.approx(10.0, abs=1e-3)
    assert v.valid


def test_a_robot_that_stopped_early_fails_coverage_and_stall(tmp_path: Path) -> None:
    write_log(tmp_path, 0)
    write_log(tmp_path, 1, end=50.0, footer=False)  # killed at 50 s: 401 ticks in the window
    write_log(tmp_path, 2)
    v = judged(tmp_path)
    assert v.checks["coverage"] == {"worst": round(401 / 600, 4), "robot": 1}
    assert v.checks["stall_periods"]["worst"] == pytest.approx(200.0, abs=1e-3)
    assert set(v.kinds) == {"coverage", "stall"}
    assert v.checks["no_footer"] == [1]
    assert len(v.notes) == 1 and "robot(s) 1 did not end cleanly" in v.notes[0]


def test_lost_frames_are_counted_from_sequence_gaps(tmp_path: Path) -> None:
    write_log(tmp_path, 0)
    write_log(tmp_path, 1, every_nth_lost=10)  # every 10th frame of both senders: 10 %
    write_log(tmp_path, 2, every_nth_lost=50)  # 2 %
    v = judged(tmp_path)
    # reference: seqs 1..701, the multiples of 10 (70 of them) never arrived
    assert v.checks["lost_share"] == {"worst": round(70 / 701, 4), "robot": 1}
    assert v.kinds == ["lost"]
    # the same loss is a valid run when the emulated channel was told to lose 8 %
    assert judged(tmp_path, radio={"channel": {"loss": 0.08}, "modules": {}}).valid
    assert not judged(tmp_path, radio={"channel": {"loss": 0.04}, "modules": {}}).valid


def test_rejected_frames_and_radio_drops_are_named(tmp_path: Path) -> None:
    write_log(tmp_path, 0)
    ticks = write_log(tmp_path, 1, decoder={"clock_skew": 50, "own": 10_000})
    write_log(tmp_path, 2, bus={"tx_dropped": 30})
    v = judged(tmp_path)
    handed = ticks * 2 + 50  # "own" (our own frames, echoed) is no rejection
    assert v.checks["rejected_share"] == {"worst": round(50 / handed, 4), "robot": 1}
    assert v.checks["radio_drop_share"] == {"worst": round(30 / ticks, 4), "robot": 2}
    assert v.kinds == ["rejected", "radio_drops"]  # 3.4 % and 4.3 %, limits 2 %
    # the emulated modules' counters (radio.json) count as the robot's radio drops
    modules = {"0": {"tx_requests": 700, "tx_overflow": 20, "too_large": 1}, "1": {}}
    v = judged(tmp_path, radio={"modules": modules})
    assert v.checks["radio_drop_share"] == {"worst": round(30 / ticks, 4), "robot": 2}
    modules["0"]["tx_overflow"] = 40  # 41 of 700: 5.9 %
    v = judged(tmp_path, radio={"modules": modules})
    assert v.checks["radio_drop_share"] == {"worst": round(41 / 700, 4), "robot": 0}


def test_a_radio_report_is_read_beside_the_logs(tmp_path: Path) -> None:
    report = {"modules": {"0": {"tx_requests": 10, "tx_overflow": 5}}, "channel": {"loss": 0}}
    (tmp_path / "radio.json").write_text(json.dumps(report))
    assert read_radio_report(tmp_path) == report
    assert read_radio_report(tmp_path / "nowhere") is None


def test_clock_warnings_inside_the_window_are_named(tmp_path: Path) -> None:
    write_log(tmp_path, 0, events=((5.0, "clock_skew"), (6.0, "clock_ok")))  # before: fine
    write_log(tmp_path, 1, events=((40.0, "clock_skew"),))
    write_log(tmp_path, 2)
    v = judged(tmp_path)
    assert v.checks["clock_skew_events"] == {"1": 1}
    assert v.kinds == ["clock"]
    assert v.problems[0].startswith("clock warnings: 1 robot(s) logged clock_skew in the window")


@pytest.mark.parametrize(("speedup", "late", "flagged"), [
    (1.0, 10.8, False),  # 0.8 s after the window's start: within 10 periods (1 s)
    (1.0, 11.2, True),   # 1.2 s
    (10.0, 14.5, False), # at x10 the slack is 0.5 s of real time, 5 s of clock time
    (10.0, 15.5, True),
])  # fmt: skip
def test_a_robot_that_began_inside_the_window_is_a_late_start(
    tmp_path: Path, speedup: float, late: float, flagged: bool
) -> None:
    write_log(tmp_path, 0, speedup=speedup)
    write_log(tmp_path, 1, start=late, speedup=speedup)
    write_log(tmp_path, 2, speedup=speedup)
    v = judged(tmp_path)
    assert ("late_start" in v.kinds) is flagged
    if flagged:
        assert v.checks["late_starts"] == {"1": pytest.approx(late - 10.0, abs=1e-6)}
        assert f"robot 1 {late - 10.0:.1f} s of clock time after its start" in " ".join(v.problems)
    else:
        assert v.checks["late_starts"] == {}


def test_the_documented_limits_are_the_ones_judged() -> None:
    # docs/experiment-vs-theory.md states these; a change of either must change both
    doc = (Path(__file__).resolve().parent.parent / "docs" / "experiment-vs-theory.md").read_text()
    section = doc[doc.index("## Valid runs") :]
    for text in (
        f"{LIMITS.overrun_share:.0%} of its deadlines",
        f"{LIMITS.stall_periods:g} control periods",
        f"{LIMITS.rejected_share:.0%} of the frames",
        f"{LIMITS.lost_share:.0%} of its neighbours' frames",
        f"{LIMITS.radio_drop_share:.0%} of its transmit requests",
        f"{LIMITS.coverage:.0%} of the window",
        f"{LIMITS.late_ticks:g} control periods or {LIMITS.late_real:g} s",
    ):
        assert text in section, text


def add_footer_overruns(folder: Path, share: float) -> None:
    """Give every log of ``folder`` a footer whose overruns are ``share`` of its deadlines."""
    for log in sorted(folder.glob("robot-*.jsonl")):
        ticks = sum(1 for line in log.read_text().splitlines() if '"tick"' in line)
        over = math.ceil(share * ticks / (1 - share))
        with JsonlWriter(log, fsync_interval=0) as w:
            w.write({"type": "footer", "ticks": ticks, "overruns": over, "decoder": {}, "bus": {}})


def test_analyse_leaves_runs_that_are_not_valid_out_of_the_fit(tmp_path: Path) -> None:
    good = tmp_path / "good"
    for k, f in GRID:
        write_sim_logs(good / f"k{k}-f{f:g}", k, f)
    both = tmp_path / "both"
    shutil.copytree(good, both)
    # a run that overran: its figure is far from the others' (a slower swarm's, k = 2 at
    # 0.06 Hz measured as the k = 10, 0.02 Hz one), and its footers say 20 % overruns
    bad = both / "k10-f0.02-overran"
    shutil.copytree(good / "k2-f0.06", bad)
    for log in bad.glob("robot-*.jsonl"):
        text = (
            log.read_text()
            .replace('"k":2,', '"k":10,')
            .replace('"frequency":0.06', '"frequency":0.02')
        )
        log.write_text(text)
    add_footer_overruns(bad, 0.2)
    reference = run_cli("analyse", str(good), "--json", "--out", str(tmp_path / "a"))
    assert reference.returncode == 0, reference.stderr
    ref = json.loads(reference.stdout)
    proc = run_cli("analyse", str(both), "--json", "--out", str(tmp_path / "b"))
    assert proc.returncode == 0, proc.stderr
    res = json.loads(proc.stdout)
    assert [r["path"] for r in res["left_out"]] == [str(bad)]
    assert res["left_out"][0]["valid"] is False
    assert res["left_out"][0]["problems"][0].startswith("overruns: robot ")
    assert f"{bad}) is not valid, left out of the fit: overruns" in proc.stderr
    # the fit is the valid runs' own
    assert res["fit"]["n_runs"] == len(GRID) == ref["fit"]["n_runs"]
    assert res["fit"]["omega0"] == pytest.approx(ref["fit"]["omega0"], rel=1e-9)
    assert all(r["valid"] for r in res["runs"])
    # asked to, it fits the bad run too, and the fit moves
    proc = run_cli(
        "analyse", str(both), "--json", "--include-invalid", "--out", str(tmp_path / "c")
    )
    assert proc.returncode == 0, proc.stderr
    res = json.loads(proc.stdout)
    assert res["fit"]["n_runs"] == len(GRID) + 1 and res["left_out"] == []
    assert [r["valid"] for r in res["runs"]].count(False) == 1
    assert abs(res["fit"]["omega0"] / ref["fit"]["omega0"] - 1) > 0.05
    # only runs that are not valid: nothing to fit, exit 3
    proc = run_cli("analyse", str(bad), "--out", str(tmp_path / "d"))
    assert proc.returncode == 3
    assert "none of the 1 run(s) is valid: nothing to fit" in proc.stderr


def test_fleet_collect_reports_the_same_verdict(tmp_path: Path) -> None:
    from marabunta.lab.fleet import collect

    folder = tmp_path / "r1"
    ticks = [write_log(folder, rid, overruns=100 if rid == 1 else 0) for rid in range(3)]
    outcomes = collect.local_outcomes(tmp_path, "r1")
    an = collect.analyse(tmp_path, "r1", outcomes)
    share = 100 / (ticks[1] + 100)
    assert an.verdict is not None and an.verdict.kinds == ["overruns"]
    assert an.verdict.problems == [
        f"overruns: robot 1 skipped {share:.1%} of its deadlines (limit 2%)"
    ]
    report = collect.write_report(an, tmp_path).read_text()
    assert "## NOT VALID: the robots did not hold their clock" in report
    assert f"- overruns: robot 1 skipped {share:.1%}" in report
    saved = json.loads((folder / "response.json").read_text())
    assert saved["valid"] is False and saved["problems"] == an.verdict.problems
