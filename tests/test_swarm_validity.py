"""Real mock swarms judged: a run that overran or whose radios dropped frames says so and
exits 3; a modest one is valid and exits 0; ``--speedup auto`` settles on a speed-up whose
run is valid.  The references are the raw logs (footers, ``radio.json``), read here."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import pytest
from conftest import run_cli

from marabunta.lab.analysis.validity import Limits, judge
from marabunta.lab.swarm import launcher
from marabunta.lab.swarm.launcher import AUTO_LADDER, SwarmSpec, run_swarm_auto
from marabunta.logs.jsonl import read_records
from marabunta.logs.segments import find_logs

pytestmark = pytest.mark.slow


def footers(log_dir: Path) -> dict[int, dict]:
    out = {}
    for log in find_logs(log_dir):
        recs = list(read_records(log))
        assert recs[-1]["type"] == "footer"
        out[int(recs[0]["robot_id"])] = recs[-1]
    return out


def overrun_shares(log_dir: Path) -> dict[int, float]:
    return {
        rid: f["overruns"] / (f["ticks"] + f["overruns"]) for rid, f in footers(log_dir).items()
    }


def test_a_swarm_that_cannot_keep_its_clock_exits_3_naming_the_overruns(tmp_path: Path) -> None:
    # a 1 ms control period at x100: 10 µs of real time a tick, which no robot can keep
    proc = run_cli(
        "swarm", "--robots", "3", "--k", "2", "--frequency", "0.5", "--periods", "2",
        "--settle", "1", "--period", "0.001", "--speedup", "100", "--out", str(tmp_path),
        "--json",
    )  # fmt: skip
    assert proc.returncode == 3, proc.stderr
    result = json.loads(proc.stdout)
    assert result["valid"] is False
    shares = overrun_shares(Path(result["logs"]))
    worst = max(shares, key=shares.__getitem__)
    assert shares[worst] > 0.5
    assert result["checks"]["overrun_share"] == {"worst": round(shares[worst], 4), "robot": worst}
    assert result["problems"][0] == (
        f"overruns: robot {worst} skipped {shares[worst]:.1%} of its deadlines (limit 2%)"
    )
    # response.json says the same; the warning names the problem and the fix
    saved = json.loads((tmp_path / "response.json").read_text())
    assert saved["valid"] is False and saved["problems"] == result["problems"]
    warning = [line for line in proc.stderr.splitlines() if "is not valid" in line]
    assert len(warning) == 1
    assert "overruns: robot" in warning[0] and "lower --speedup" in warning[0]
    assert "--speedup 50" in warning[0] and "--speedup auto" in warning[0]


def test_a_modest_swarm_is_valid_and_exits_0(tmp_path: Path) -> None:
    proc = run_cli(
        "swarm", "--robots", "3", "--k", "2", "--frequency", "0.2", "--periods", "1",
        "--settle", "2", "--speedup", "2", "--out", str(tmp_path),
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "valid: the robots held their clock" in proc.stdout
    assert "is not valid" not in proc.stderr
    result = json.loads((tmp_path / "response.json").read_text())
    assert result["valid"] is True and result["problems"] == []
    assert max(overrun_shares(Path(result["logs"])).values()) <= 0.02
    assert min(result["checks"]["coverage_by_robot"].values()) >= 0.95


def test_radios_that_drop_frames_make_the_run_not_valid(tmp_path: Path) -> None:
    # at 4800 baud a module's serial line cannot carry its neighbours' frames at 10 Hz
    proc = run_cli(
        "swarm", "--comms", "xbee", "--xbee-baud", "4800", "--robots", "3", "--k", "2",
        "--frequency", "0.2", "--periods", "1", "--settle", "2", "--speedup", "1",
        "--out", str(tmp_path), "--json",
    )  # fmt: skip
    assert proc.returncode == 3, proc.stderr
    result = json.loads(proc.stdout)
    radio = json.loads((Path(result["logs"]) / "radio.json").read_text())
    drops = {}
    for rid, stats in radio["modules"].items():
        dropped = sum(stats.get(k, 0) for k in ("tx_overflow", "too_large", "serial_overflow"))
        dropped += stats.get("host_overrun", 0)
        drops[int(rid)] = dropped / stats["tx_requests"]
    for rid, f in footers(Path(result["logs"])).items():
        drops[rid] = max(
            drops[rid], (f["bus"]["tx_dropped"] + f["bus"]["send_errors"]) / f["bus"]["sent"]
        )
    worst = max(drops, key=drops.__getitem__)
    assert drops[worst] > 0.02
    assert result["checks"]["radio_drop_share"] == {"worst": round(drops[worst], 4), "robot": worst}
    assert f"radio drops: robot {worst}'s radio dropped {drops[worst]:.1%}" in " ".join(
        result["problems"]
    )
    # at x1 a lower speed-up cannot help: the fix names the radios
    assert "a higher --xbee-baud" in result["fix"] and "lower --speedup" not in result["fix"]


def test_speedup_auto_backs_off_to_a_speedup_whose_run_is_valid(tmp_path: Path) -> None:
    # x1000 (0.1 ms of real time a tick for three robots) cannot be held; x1 can
    spec = SwarmSpec(out=tmp_path, robots=3, k=2, frequency=0.5, periods=1, settle=1)
    said: list[str] = []
    swarm, _run, _resp, attempts = run_swarm_auto(spec, say=said.append, ladder=[1000.0, 1.0])
    assert [(a.kind, a.speedup, a.valid) for a in attempts] == [
        ("probe", 1000.0, False),
        ("run", 1.0, True),
    ]
    assert any(p.startswith("overruns: ") for p in attempts[0].problems)
    assert swarm.spec.speedup == 1.0 and swarm.verdict.valid
    assert max(overrun_shares(swarm.log_dir).values()) <= 0.02
    assert said[0].startswith("speedup auto: probe at x1000: not valid: overruns")
    # the probe ran elsewhere: the output folder holds the measurement only
    assert [p.name for p in (tmp_path / "logs").iterdir()] == [swarm.run_id]


def test_speedup_auto_from_the_command_line_reports_the_speedup_it_used(tmp_path: Path) -> None:
    proc = run_cli(
        "swarm", "--robots", "3", "--k", "2", "--frequency", "0.2", "--periods", "1",
        "--settle", "2", "--speedup", "auto", "--out", str(tmp_path), "--json",
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    auto = result["speedup_auto"]
    assert result["valid"] is True and result["speedup"] == auto["chosen"]
    tried = auto["attempts"]
    assert tried[-1] == {"speedup": result["speedup"], "kind": "run", "valid": True, "problems": []}
    # fastest first, each step down only after an attempt that was not valid
    assert [a["kind"] for a in tried] == sorted(a["kind"] for a in tried)  # probes, then runs
    for a, b in itertools.pairwise(tried):
        if b["speedup"] < a["speedup"]:  # a step down only after an attempt not valid
            assert not a["valid"], tried
        else:  # the measurement, at the speed-up of the probe that was valid
            assert (a["kind"], a["valid"], b["kind"], b["speedup"]) == (
                "probe",
                True,
                "run",
                a["speedup"],
            ), tried
    assert tried[0]["speedup"] == 50.0 and set(a["speedup"] for a in tried) <= set(AUTO_LADDER)
    # the logs agree: every robot ran at the speed-up reported, and held it
    headers = [next(read_records(log)) for log in find_logs(Path(result["logs"]))]
    assert {h["speedup"] for h in headers} == {result["speedup"]}
    assert max(overrun_shares(Path(result["logs"])).values()) <= 0.02


def test_speedup_auto_reruns_slower_when_the_measurement_itself_is_not_valid(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # a probe can pass where the longer measurement then fails (the machine got busier):
    # here the first measurement is judged with a limit no run meets (overruns < 0), so
    # auto must rerun it one step down and report both; every run is a real swarm
    real = launcher.run_swarm
    measured = []

    def run(spec, progress=None):  # type: ignore[no-untyped-def]
        swarm, run_data, resp = real(spec, progress)
        if Path(spec.out) == tmp_path:
            measured.append(spec.speedup)
            if len(measured) == 1:
                swarm.verdict = judge(run_data, *swarm.window(), limits=Limits(overrun_share=-1))
        return swarm, run_data, resp

    monkeypatch.setattr(launcher, "run_swarm", run)
    spec = SwarmSpec(out=tmp_path, robots=3, k=2, frequency=0.5, periods=1, settle=1)
    swarm, _run, _resp, attempts = run_swarm_auto(spec, ladder=[1.0, 1.0])
    assert [(a.kind, a.speedup, a.valid) for a in attempts] == [
        ("probe", 1.0, True),
        ("run", 1.0, False),
        ("run", 1.0, True),
    ]
    assert measured == [1.0, 1.0] and swarm.verdict.valid
    assert attempts[1].problems[0].startswith("overruns: ")
    # the rejected measurement keeps its logs beside the one that counts
    assert len(list((tmp_path / "logs").iterdir())) == 2


def test_a_grid_flags_each_cell_that_did_not_hold_its_clock(tmp_path: Path) -> None:
    proc = run_cli(
        "swarm", "--robots", "3", "--k", "2", "--frequency", "0.5", "1", "--periods", "1",
        "--settle", "1", "--period", "0.001", "--speedup", "100", "--out", str(tmp_path),
    )  # fmt: skip
    assert proc.returncode == 3, proc.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["valid"] is False and [r["valid"] for r in summary["runs"]] == [False, False]
    lines = proc.stdout.splitlines()
    for r in summary["runs"]:
        shares = overrun_shares(Path(r["logs"]))
        row = next(line for line in lines if line.startswith(f"{r['frequency_hz']:>7g} Hz"))
        assert f"{r['H2_over_N']:.3f} NOT VALID {max(shares.values()):.0%}/" in row, row
    assert "2 of 2 runs NOT VALID" in proc.stdout
    assert sum("is not valid" in line for line in proc.stderr.splitlines()) == 2
