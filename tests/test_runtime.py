"""The robot runtime: in-process swarms on the virtual bus, logs, signals and kill -9."""

from __future__ import annotations

import json
import math
import os
import signal
import struct
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest
from conftest import base_config

from marabunta import config
from marabunta.body import open_body
from marabunta.comms import keys, registry
from marabunta.lab.analysis.experiment import load_run, response
from marabunta.logs.jsonl import JsonlWriter, read_records
from marabunta.runtime.clock import Clock, ManualClock
from marabunta.runtime.robot import RobotRuntime


def make_swarm(
    tmp_path: Path,
    n: int,
    k: int,
    frequency: float,
    channel: str,
    rx: str = "all",
    rx_records: str = "summary",
):
    """n runtimes on one virtual channel sharing a manual clock (lock-step, no sleeps)."""
    clock = ManualClock()
    key = keys.generate_key(tmp_path / "swarm.key", overwrite=True)
    rts = []
    for rid in range(n):
        data = base_config(
            rid,
            robot={"id": rid, "role": "leader" if rid == 0 else "follower"},
            swarm={"size": n, "key_file": "swarm.key"},
            leader={"frequency": frequency, "initial_heading": 0.0},
            network={"kind": "ring", "k": k},
            comms={"backend": "virtual", "settings": {"channel": channel}},
            log={"dir": "logs", "rx": rx, "rx_records": rx_records},
        )
        cfg = config.from_mapping(data, source=f"robot{rid}.yaml", base_dir=tmp_path)
        bus = registry.open_bus("virtual", rid, cfg.comms_options)
        body = open_body("sim", rid, cfg.body_options, clock=clock.monotonic)
        rts.append(RobotRuntime(cfg, clock=clock, bus=bus, body=body, key=key, run_id="lockstep"))
    return clock, rts


def step_all(clock: ManualClock, rts, seconds: float, period: float = 0.1) -> None:
    for _ in range(round(seconds / period)):
        for rt in rts:
            rt.poll()
            rt.tick(clock.monotonic(), 0.0)
        clock.advance(period)


def close_all(rts) -> None:
    for rt in rts:
        rt._shutdown()


def test_lockstep_swarm_follows_a_slow_leader(tmp_path: Path) -> None:
    clock, rts = make_swarm(tmp_path, n=11, k=10, frequency=0.01, channel=uuid.uuid4().hex)
    for rt in rts:
        rt.writer.write(rt._header())
    step_all(clock, rts, 120.0)
    close_all(rts)
    run = load_run(tmp_path / "logs" / "lockstep")
    resp = response(run, t_start=run.tracks[0].t[0] + 20.0)
    assert resp.H2_over_N > 0.9
    assert len(resp.H_i) == 10
    leader_ticks = [r for r in read_records(rts[0].writer.path) if r["type"] == "tick"]
    # the leader listens to nobody and rotates at 0.01 Hz
    assert all(r["nbrs"] == [] for r in leader_ticks)
    t = leader_ticks[-1]["t"]
    # to the log's resolution: angles to 1 µrad, times to 1 µs (docs/log-format.md)
    assert math.isclose(
        math.cos(leader_ticks[-1]["target"]), math.cos(2 * math.pi * 0.01 * t), abs_tol=1e-6
    )


def test_malformed_frames_are_counted_and_dropped(tmp_path: Path) -> None:
    channel = uuid.uuid4().hex
    clock, rts = make_swarm(tmp_path, n=3, k=2, frequency=0.05, channel=channel)
    noise = registry.open_bus("virtual", 99, {"channel": channel})
    step_all(clock, rts, 1.0)
    # garbage of every kind, including a replay of a real frame captured off the channel
    spy = registry.open_bus("virtual", 98, {"channel": channel})
    step_all(clock, rts, 0.1)
    captured = spy.recv(0.0)
    assert captured is not None
    # a forgery: the captured frame restamped 0.5 s later (fresh, so its tag is checked)
    (t_sent,) = struct.unpack_from("<q", captured, 12)
    forged = captured[:12] + struct.pack("<q", t_sent + 500_000_000) + captured[20:]
    for junk in (b"", b"\x01", b"\xff" * 40, b"\x00" * 200, forged, captured):
        noise.send(junk)
    step_all(clock, rts, 1.0)
    stats = rts[1].decoder.stats
    assert stats["truncated"] >= 2 and stats["oversized"] >= 1 and stats["tag"] >= 1
    assert stats["replay"] >= 1 and stats["version"] >= 1
    assert stats["accepted"] >= 20  # the loop kept going and still hears both neighbours
    assert rts[1].summary.ticks == 21
    assert not rts[1].writer._pending  # every tick's records were written
    close_all(rts)
    noise.close()
    spy.close()


def rx_counts(recs) -> dict[int, int]:
    """Frames logged per sender, from per-frame ``rx`` records or ``rxs`` summaries."""
    out: dict[int, int] = {}
    for r in recs:
        if r["type"] in ("rx", "rxs"):
            out[r["from"]] = out.get(r["from"], 0) + r.get("n", 1)
    return out


@pytest.mark.parametrize("rx_records", ["frames", "summary"])
def test_log_records_carry_both_clocks(tmp_path: Path, rx_records: str) -> None:
    clock, rts = make_swarm(
        tmp_path, n=3, k=2, frequency=0.05, channel=uuid.uuid4().hex, rx_records=rx_records
    )
    for rt in rts:
        rt.writer.write(rt._header())
    step_all(clock, rts, 1.0)
    close_all(rts)
    recs = list(read_records(rts[1].writer.path))
    kinds = [r["type"] for r in recs]
    assert kinds[0] == "header" and kinds[-1] == "footer"
    head = recs[0]
    assert head["robot_id"] == 1 and head["run_id"] == "lockstep"
    assert head["config"]["network"] == {
        "kind": "ring",
        "k": 2,
        "neighbours": None,
        "ttl": 1.5,
        "omega0": None,
        "auto_metric": "lti",
        "clock_window": 1.0,
        "adaptive": {
            "window": 8.0,
            "margin": 0.1,
            "hold": 2.0,
            "dwell": 20.0,
            "k0": None,
            "metric": "phase",
            "max_rate": None,
            "leader": None,
        },
    }
    assert head["version"] and "t_mono" in head and "t_wall" in head
    ticks = [r for r in recs if r["type"] == "tick"]
    rx = [r for r in recs if r["type"] == "rx"]
    assert len(ticks) == 10
    for r in ticks:
        assert {"t_wall", "t_mono", "heading", "x", "y", "target", "nbrs"} <= set(r)
        assert math.isclose(r["t_wall"] - r["t_mono"], 1.7e9, abs_tol=1e-3)
    assert ticks[-1]["nbrs"] == [0, 2]
    assert rx_counts(recs).keys() == {0, 2}
    if rx_records == "frames":
        for r in rx:
            assert {"seq", "t_sent", "t_wall", "t_mono"} <= set(r)
            assert r["t_wall"] >= r["t_sent"] - 1e-6  # 1 µs resolution
    else:
        assert not rx
        for r in (r for r in recs if r["type"] == "rxs"):
            # no loss on this channel: every seq of the window arrived
            assert r["n"] == r["seq1"] - r["seq0"] + 1 and r["t0"] <= r["t1"]
            assert r["t_wall"] >= r["t_sent"] - 1e-6
    events = [r for r in recs if r["type"] == "event"]
    assert {e["robot"] for e in events if e["event"] == "neighbour_joined"} == {0, 2}
    assert recs[-1]["decoder"]["accepted"] == sum(rx_counts(recs).values())


def test_silent_neighbour_expires_from_the_table(tmp_path: Path) -> None:
    clock, rts = make_swarm(tmp_path, n=5, k=2, frequency=0.05, channel=uuid.uuid4().hex)
    step_all(clock, rts, 2.0)
    assert 2 in rts[1].table
    dead = rts.pop(2)
    t_silent = clock.monotonic()
    dead._shutdown()
    step_all(clock, rts, 1.4)
    assert 2 in rts[1].table.fresh()
    step_all(clock, rts, 0.3)  # past the 1.5 s TTL
    assert 2 not in rts[1].table.fresh() and 2 not in rts[3].table
    recs = [r for r in rts[1].writer._pending] + list(read_records(rts[1].writer.path))
    lost = [r for r in recs if r.get("event") == "neighbour_lost"]
    assert lost and lost[0]["robot"] == 2 and lost[0]["t_mono"] - t_silent <= 1.5 + 0.1 + 1e-9
    close_all(rts)


def test_writer_is_line_complete_after_kill_9(tmp_path: Path) -> None:
    path = tmp_path / "crash.jsonl"
    code = (
        "import sys, os\n"
        "from marabunta.logs.jsonl import JsonlWriter\n"
        f"w = JsonlWriter({str(path)!r}, fsync_interval=0)\n"
        "for i in range(200):\n"
        "    w.write({'type': 'tick', 'n': i, 'pad': 'x' * 500})\n"
        "    w.flush()\n"
        "w.write({'type': 'tick', 'n': 'never flushed'})\n"
        "print('ready', flush=True)\n"
        "import time; time.sleep(60)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
    proc.send_signal(signal.SIGKILL)
    proc.wait(10)
    recs = list(read_records(path))
    assert [r["n"] for r in recs] == list(range(200))
    # a torn last line (a writer killed mid-write) is skipped, the rest is kept
    with open(path, "ab") as f:
        f.write(b'{"type": "tick", "n": 2')
    assert len(list(read_records(path))) == 200


def test_jsonl_writer_close_twice(tmp_path: Path) -> None:
    w = JsonlWriter(tmp_path / "a.jsonl")
    w.write({"type": "x"})
    w.close()
    w.close()
    assert json.loads((tmp_path / "a.jsonl").read_text()) == {"type": "x"}


def _start_robot(cfg_path: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "marabunta", "run", "--config", str(cfg_path), *extra],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _wait_for_ticks(log_dir: Path, n: int, timeout: float = 30.0) -> Path:
    end = time.time() + timeout
    while time.time() < end:
        files = list(log_dir.rglob("*.jsonl"))
        if files and sum(1 for r in read_records(files[0]) if r["type"] == "tick") >= n:
            return files[0]
        time.sleep(0.05)
    raise AssertionError("robot produced no ticks")


def udp_config(rid: int = 1) -> dict:
    port = 20000 + (os.getpid() * 7 + rid) % 30000
    return base_config(rid, comms={"backend": "udp", "settings": {"port": port}})


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_robot_process_stops_cleanly_on_signal(write_config, tmp_path: Path, sig) -> None:
    cfg_path = write_config(udp_config(), "robot1.yaml")
    proc = _start_robot(cfg_path, "--run-id", "sig")
    log = _wait_for_ticks(tmp_path / "logs" / "sig", 5)
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    assert "Traceback" not in err
    recs = list(read_records(log))
    assert recs[-1]["type"] == "footer"
    assert recs[-1]["stop_reason"] == signal.Signals(sig).name
    assert "robot 1:" in out


def test_robot_log_survives_kill_9(write_config, tmp_path: Path) -> None:
    cfg_path = write_config(udp_config(2), "robot2.yaml")
    proc = _start_robot(cfg_path, "--run-id", "k9")
    log = _wait_for_ticks(tmp_path / "logs" / "k9", 10)
    proc.kill()
    proc.wait(10)
    recs = list(read_records(log))
    assert recs[0]["type"] == "header"
    ticks = [r for r in recs if r["type"] == "tick"]
    assert len(ticks) >= 10
    assert [r["n"] for r in ticks] == list(range(len(ticks)))  # nothing lost in between
    assert recs[-1]["type"] != "footer"


def _drift_runtime(write_config, clock: Clock, period: float) -> RobotRuntime:
    cfg = config.load(write_config(base_config(1, control={"period": period})))
    bus = registry.open_bus("virtual", 1, {"channel": uuid.uuid4().hex})
    body = open_body("sim", 1, cfg.body_options, clock=clock.monotonic)
    return RobotRuntime(
        cfg, clock=clock, bus=bus, body=body, key=keys.load_key(cfg.key_path), run_id="drift"
    )


def test_fixed_rate_loop_does_not_drift(write_config) -> None:
    """Real clock, whatever the machine's load: every tick starts at t0 + j·ΔT plus its own
    lateness, for an integer j.  A loop that scheduled each tick ΔT after the previous one
    would put its deadlines off that grid by the sum of all earlier latenesses."""
    period = 0.02
    rt = _drift_runtime(write_config, Clock(), period)
    summary = rt.run(duration=1.0)
    recs = list(read_records(summary.log_path))
    ticks = [r for r in recs if r["type"] == "tick"]
    t0 = ticks[0]["t_mono"] - ticks[0]["late"]
    # the first tick's own deadline: the first one of the run, unless a busy machine made
    # the loop miss it (the run starts at the header's time, to within a few µs)
    first = round((t0 - recs[0]["t_mono"]) / period)
    slots = [(r["t_mono"] - r["late"] - t0) / period for r in ticks]
    for j in slots:
        # on the grid to the log's 1 µs resolution (three rounded times), where a drifting
        # loop would be off by the sum of the earlier latenesses (ms)
        assert j * period == pytest.approx(round(j) * period, abs=2e-6)
    slots_i = [round(j) for j in slots]
    assert slots_i == sorted(set(slots_i))  # each deadline at most once, in order
    # every deadline of the 1 s run was either ticked or counted as an overrun
    assert len(ticks) + summary.overruns == first + slots_i[-1] + 1 == 51  # deadlines 0 .. 1 s
    assert rt.bus.closed


class StallingClock(ManualClock):
    """A manual clock on which the tick numbered ``stall_at`` takes ``stall`` seconds."""

    def __init__(self, stall_at: int, stall: float) -> None:
        super().__init__(start=10.0)
        self.stall_at, self.stall, self.calls = stall_at, stall, 0


def test_a_stall_skips_deadlines_and_the_loop_returns_to_its_grid(write_config) -> None:
    """Explicit time: tick 9 (t = 0.18 s) stalls 50 ms at ΔT = 20 ms, so the loop wakes at
    0.23 s.  Deadline 10 (0.20 s) is more than a period late: it is counted as an overrun,
    not burst through.  Deadline 11 (0.22 s) runs at once, 10 ms late, and from deadline 12
    on the ticks sit on the original grid."""
    period, stall = 0.02, 0.05
    clock = StallingClock(stall_at=10, stall=stall)
    rt = _drift_runtime(write_config, clock, period)
    real_tick = rt.tick

    def tick(now: float, lateness: float) -> None:
        real_tick(now, lateness)
        if rt.summary.ticks == clock.stall_at:
            clock.advance(stall)

    rt.tick = tick  # type: ignore[method-assign]
    summary = rt.run(duration=1.0)
    ticks = [r for r in read_records(summary.log_path) if r["type"] == "tick"]
    times = [r["t_mono"] - 10.0 for r in ticks]
    grid = [j * period for j in range(10)] + [0.18 + stall] + [j * period for j in range(12, 51)]
    assert times == pytest.approx(grid, abs=1e-9)
    assert summary.overruns == 1
    assert ticks[10]["late"] == pytest.approx(0.18 + stall - 11 * period, abs=1e-9)


@pytest.mark.parametrize("rx", ["all", "neighbours"])
def test_only_configured_neighbours_enter_the_table(tmp_path: Path, rx: str) -> None:
    clock, rts = make_swarm(tmp_path, n=7, k=2, frequency=0.05, channel=uuid.uuid4().hex, rx=rx)
    step_all(clock, rts, 1.0)
    close_all(rts)
    assert set(rts[3].table.fresh(clock.monotonic())) <= {2, 4}
    recs = list(read_records(rts[3].writer.path))
    counts = rx_counts(recs)
    assert counts.keys() == ({0, 1, 2, 4, 5, 6} if rx == "all" else {2, 4})
    footer = recs[-1]
    from_neighbours = counts[2] + counts[4]
    assert from_neighbours >= 18
    if rx == "all":
        assert footer["rx"]["not_a_neighbour"] == footer["decoder"]["accepted"] - from_neighbours
    else:
        # others' frames are dropped by sender id before any MAC: none was authenticated,
        # and every one robot 3 read is counted (those of 5 and 6 sent after its last poll
        # were never read)
        assert footer["decoder"]["accepted"] == from_neighbours
        sent = sum(rts[j].bus.stats["sent"] for j in (0, 1, 5, 6))
        assert footer["rx"]["not_a_neighbour"] == sent - 2
    assert rts[0].table.fresh(clock.monotonic()) == {}  # the leader listens to nobody
