"""Log segments: rotation, gzip of closed segments, the reader across them, kill -9 in the middle
of a segment, the retention bound, and rx summaries against the frames they summarise."""

from __future__ import annotations

import contextlib
import gzip
import itertools
import json
import math
import os
import random
import re
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import base_config, run_cli

from marabunta.errors import LogFormatError, LogWriteError
from marabunta.lab.analysis.clocks import min_delays
from marabunta.logs import segments
from marabunta.logs.jsonl import JsonlWriter, read_records, wait_for_compression
from marabunta.logs.records import RxLog, tick_line
from marabunta.logs.segments import SegmentPolicy, find_logs

KiB = 1024


def write_ticks(w: JsonlWriter, n0: int, n1: int, pad: int = 200) -> None:
    for n in range(n0, n1):
        w.write({"type": "tick", "n": n, "pad": "x" * pad})
        w.flush()


def test_rotation_compression_and_the_reader_round_trip(tmp_path: Path) -> None:
    base = tmp_path / "run" / "robot-3.jsonl"
    policy = SegmentPolicy(segment_bytes=16 * KiB, max_bytes=100 * 1024 * KiB, root=tmp_path)
    w = JsonlWriter(base, fsync_interval=0, segments=policy)
    w.write_header({"type": "header", "robot_id": 3, "run_id": "run"})
    write_ticks(w, 0, 400)
    w.write({"type": "footer", "ticks": 400})
    w.close()
    wait_for_compression()
    files = sorted(p.name for p in base.parent.iterdir())
    # 400 lines of ~230 bytes in 16 KiB segments: 6 closed segments, all gzipped, no plain file
    assert files == [f"robot-3.{n:06d}.jsonl.gz" for n in range(1, 7)]
    for f in base.parent.iterdir():  # each segment is an ordinary gzip file that starts
        first = json.loads(gzip.decompress(f.read_bytes()).split(b"\n")[0])  # with a header
        assert first["type"] == "header" and first["robot_id"] == 3
    recs = list(read_records(base))
    assert [r["type"] for r in recs] == ["header"] + ["tick"] * 400 + ["footer"]
    assert [r["n"] for r in recs if r["type"] == "tick"] == list(range(400))
    assert find_logs(tmp_path) == [base]
    # one segment alone reads as itself
    second = list(read_records(base.parent / "robot-3.000002.jsonl.gz"))
    assert second[0]["segment"] == 2 and second[1]["type"] == "tick"
    # compression pays: far smaller than the plain bytes written
    on_disk = sum(f.stat().st_size for f in base.parent.iterdir())
    assert on_disk < w.bytes_written / 5


def test_kill_9_mid_segment_loses_nothing_written(tmp_path: Path) -> None:
    """A writer killed in the middle of its third segment: every flushed tick is read back,
    from the closed (compressed) segments and the plain current one."""
    base = tmp_path / "run" / "robot-1.jsonl"
    code = (
        "import sys\n"
        "from pathlib import Path\n"
        "from marabunta.logs.jsonl import JsonlWriter, wait_for_compression\n"
        "from marabunta.logs.segments import SegmentPolicy\n"
        f"p = SegmentPolicy(segment_bytes=16384, max_bytes=1 << 30, root=Path({str(tmp_path)!r}))\n"
        f"w = JsonlWriter({str(base)!r}, fsync_interval=0, segments=p)\n"
        "w.write_header({'type': 'header', 'robot_id': 1})\n"
        "for i in range(170):\n"
        "    w.write({'type': 'tick', 'n': i, 'pad': 'x' * 200})\n"
        "    w.flush()\n"
        "w.write({'type': 'tick', 'n': 'never flushed'})\n"
        "wait_for_compression()\n"
        "print('ready', flush=True)\n"
        "import time; time.sleep(60)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
    proc.send_signal(signal.SIGKILL)
    proc.wait(10)
    names = sorted(p.name for p in base.parent.iterdir())
    assert names == ["robot-1.000001.jsonl.gz", "robot-1.000002.jsonl.gz", "robot-1.jsonl"]
    recs = list(read_records(base))
    assert [r["n"] for r in recs if r["type"] == "tick"] == list(range(170))
    assert recs[-1]["type"] == "tick"  # no footer: killed
    # a torn last line in the current segment is skipped, the rest kept
    with open(base, "ab") as f:
        f.write(b'{"type": "tick", "n": 17')
    assert len([r for r in read_records(base) if r["type"] == "tick"]) == 170
    # the next writer of this robot (a restarted service) compresses what the killed one left
    nxt = JsonlWriter(tmp_path / "run2" / "robot-1.jsonl", fsync_interval=0, segments=SegmentPolicy(
        segment_bytes=16384, max_bytes=1 << 30, root=tmp_path))  # fmt: skip
    wait_for_compression()
    assert sorted(p.name for p in base.parent.iterdir()) == [
        f"robot-1.{n:06d}.jsonl.gz" for n in (1, 2, 3)
    ]
    assert len([r for r in read_records(base) if r["type"] == "tick"]) == 170
    nxt.close()


def test_a_live_writer_is_not_treated_as_a_leftover(tmp_path: Path) -> None:
    policy = SegmentPolicy(segment_bytes=16 * KiB, max_bytes=1 << 30, root=tmp_path)
    live = JsonlWriter(tmp_path / "a" / "robot-2.jsonl", fsync_interval=0, segments=policy)
    write_ticks(live, 0, 10)
    other = JsonlWriter(tmp_path / "b" / "robot-2.jsonl", fsync_interval=0, segments=policy)
    wait_for_compression()
    assert (tmp_path / "a" / "robot-2.jsonl").exists()  # untouched: it is locked
    write_ticks(live, 10, 20)
    assert [r["n"] for r in read_records(tmp_path / "a" / "robot-2.jsonl")] == list(range(20))
    with pytest.raises(LogWriteError, match="another live writer"):
        JsonlWriter(tmp_path / "a" / "robot-2.jsonl", segments=policy)
    live.close()
    other.close()


def disk_use(base: Path, root: Path) -> int:
    total = 0
    for p in segments.robot_files(base, root):
        with contextlib.suppress(FileNotFoundError):  # compressed away meanwhile
            total += p.stat().st_size
    return total


def test_retention_bound_holds_for_a_month_of_runs(tmp_path: Path) -> None:
    """Many runs of one robot (a service restarted daily), each rotating: the robot's files
    never exceed max_bytes + 3 segments (docs/log-format.md), the newest data survives, other
    robots' files are never touched."""
    seg, cap = 8 * KiB, 64 * KiB
    policy = SegmentPolicy(segment_bytes=seg, max_bytes=cap, root=tmp_path)
    neighbour = tmp_path / "day00" / "robot-9.jsonl"
    neighbour.parent.mkdir(parents=True)
    neighbour.write_text('{"type": "header"}\n')
    rng = random.Random(1)
    peak = 0
    for day in range(30):
        w = JsonlWriter(tmp_path / f"day{day:02d}" / "robot-4.jsonl", 0, segments=policy)
        w.write_header({"type": "header", "robot_id": 4, "day": day})
        for n in range(300):
            # incompressible padding, so the bound is tested on real bytes
            w.write({"type": "tick", "n": n, "day": day, "pad": rng.randbytes(40).hex()})
            w.flush()
            if n % 10 == 0:
                peak = max(peak, disk_use(w.path, tmp_path))
        w.close()
        wait_for_compression()
        assert disk_use(w.path, tmp_path) <= cap
    assert peak <= cap + 3 * seg + 4 * KiB  # + a flush in flight
    assert neighbour.exists()
    last = list(read_records(tmp_path / "day29" / "robot-4.jsonl"))
    assert [r["n"] for r in last if r["type"] == "tick"] == list(range(300))
    # the oldest days are gone, segment by segment
    assert not list((tmp_path / "day00").glob("robot-4.*"))
    # and max_segments bounds the count too
    few = SegmentPolicy(segment_bytes=seg, max_bytes=1 << 30, max_segments=3, root=tmp_path)
    w = JsonlWriter(tmp_path / "day30" / "robot-4.jsonl", 0, segments=few)
    write_ticks(w, 0, 200)
    w.close()
    wait_for_compression()
    gz = [p for p in segments.robot_files(w.path, tmp_path) if p.name.endswith(".gz")]
    assert len(gz) == 3


def test_reader_errors_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(LogFormatError, match=r"robot-7\.jsonl: cannot read"):
        list(read_records(tmp_path / "robot-7.jsonl"))
    bad = tmp_path / "robot-8.000001.jsonl.gz"
    bad.write_bytes(b"not gzip at all")
    with pytest.raises(LogFormatError, match=r"robot-8\.000001\.jsonl\.gz: cannot read"):
        list(read_records(tmp_path / "robot-8.jsonl"))


def test_tick_line_is_the_json_of_its_fields_to_the_stated_resolution() -> None:
    rng = np.random.default_rng(3)
    for _ in range(200):
        v = rng.uniform(-4, 4, size=8)
        t_wall = 1.7e9 + rng.uniform(0, 1e6)
        rec = json.loads(tick_line(7, t_wall, v[0] * 1e3, v[1], v[2], v[3], v[4], v[5], 0.05,
                                   [1, 5], v[6] * 1e-3))  # fmt: skip
        assert rec["type"] == "tick" and rec["n"] == 7 and rec["nbrs"] == [1, 5]
        assert rec["speed"] == 0.05
        assert abs(rec["t_wall"] - t_wall) <= 0.5e-6 + 1e-7  # µs, plus float64 at 1.7e9
        for key, want in (("t_mono", v[0] * 1e3), ("t", v[1]), ("heading", v[2]), ("x", v[3]),
                          ("y", v[4]), ("target", v[5]), ("late", v[6] * 1e-3)):  # fmt: skip
            assert abs(rec[key] - want) <= 0.5e-6 + 1e-12, key
    with pytest.raises(ValueError, match="non-finite"):
        tick_line(0, 1.0, 1.0, 0.0, math.nan, 0, 0, 0, 0.05, [], 0.0)


class Lines:
    def __init__(self) -> None:
        self.lines: list[str] = []

    def write_line(self, line: str) -> None:
        self.lines.append(line)


def test_rx_summaries_keep_counts_seq_range_and_the_minimum_delay() -> None:
    """Against the frames themselves: per sender, the summaries' counts add up, their seq
    ranges tile the frames, and the minimum t_wall − t_sent over the summaries (what the
    clock-offset estimate uses) equals the minimum over every frame."""
    rng = np.random.default_rng(11)
    frames = Lines()
    summary = Lines()
    per_frame, summed = RxLog(frames, "frames"), RxLog(summary, "summary", interval=2.0)
    t = 0.0
    seq = {1: 0, 2: 0, 5: 0}
    for _step in range(600):
        t += 0.1
        for s in seq:
            if rng.random() < 0.1:
                continue  # a lost frame
            seq[s] += 1
            t_sent = 1.7e9 + t - 0.01 * s
            t_wall = t_sent + 0.002 + rng.exponential(0.003) + 0.5 * s
            args = (s, seq[s], 100, t_sent, t_wall, t + rng.uniform(0, 0.05), 0.1)
            per_frame.frame(*args)
            summed.frame(*args)
        summed.tick(t)
    summed.close()
    rx_f = [json.loads(x) for x in frames.lines]
    rx_s = [json.loads(x) for x in summary.lines]
    assert {r["type"] for r in rx_s} == {"rxs"}
    for s in seq:
        mine_f = [r for r in rx_f if r["from"] == s]
        mine_s = [r for r in rx_s if r["from"] == s]
        assert sum(r["n"] for r in mine_s) == len(mine_f)
        assert mine_s[0]["seq0"] == mine_f[0]["seq"] and mine_s[-1]["seq1"] == mine_f[-1]["seq"]
        assert all(a["seq1"] < b["seq0"] for a, b in itertools.pairwise(mine_s))
        assert mine_s[-1]["t1"] == mine_f[-1]["t_mono"]
        assert len(mine_s) == pytest.approx(60 / 2.0, abs=2)  # one per 2 s window

    def as_rx(recs):
        out: dict[int, dict[int, tuple[np.ndarray, np.ndarray]]] = {0: {}}
        for s in seq:
            mine = [r for r in recs if r["from"] == s]
            sent, arrived = [r["t_sent"] for r in mine], [r["t_wall"] for r in mine]
            out[0][s] = (np.array(sent), np.array(arrived))
        return out

    assert min_delays(as_rx(rx_s)) == pytest.approx(min_delays(as_rx(rx_f)), abs=1e-9)


def test_a_restarted_sender_closes_its_summary(tmp_path: Path) -> None:
    out = Lines()
    rx = RxLog(out, "summary", interval=10.0)
    for n in range(1, 6):
        rx.frame(4, n, 100, 1.0 + n, 1.001 + n, float(n), 0.0)
    for n in range(1, 3):  # new epoch: the sender restarted, seq starts again
        rx.frame(4, n, 200, 10.0 + n, 10.001 + n, 10.0 + n, 0.0)
    rx.close()
    recs = [json.loads(x) for x in out.lines]
    assert [(r["epoch"], r["seq0"], r["seq1"], r["n"]) for r in recs] == [
        (100, 1, 5, 5),
        (200, 1, 2, 2),
    ]


def test_writer_without_a_policy_is_one_plain_file(tmp_path: Path) -> None:
    w = JsonlWriter(tmp_path / "plain.jsonl", fsync_interval=0)
    write_ticks(w, 0, 300)
    w.close()
    assert os.listdir(tmp_path) == ["plain.jsonl"]
    assert len(list(read_records(tmp_path / "plain.jsonl"))) == 300


@pytest.mark.parametrize(
    ("log", "message"),
    [
        ({"max_mb": 10}, r"log\.max_mb: must be from twice segment_mb \(16\.0\) to 1e7 MB, got 10"),
        ({"segment_mb": 0.01}, r"log\.segment_mb: must be from 0\.0625 to 4096 MB, got 0\.01"),
        ({"rx_interval": 0}, r"log\.rx_interval: must be from 0\.01 to 3600 s, got 0"),
        ({"max_segments": 0}, r"log\.max_segments: must be from 1 to 10000000, got 0"),
        ({"segment_hours": -1}, r"log\.segment_hours: must be hours from 0 to 8760, got -1"),
        ({"rx_records": "some"}, r"log\.rx_records: must be one of"),
    ],
)
def test_bad_log_settings_name_the_file_and_key(write_config, log, message) -> None:
    path = write_config(base_config(3, log={"dir": "logs", **log}))
    proc = run_cli("check", "--config", str(path))
    assert proc.returncode == 2
    assert re.fullmatch(f"marabunta: error: {re.escape(str(path))}: {message}.*\n", proc.stderr)


def test_runtime_logs_rotate_with_the_configured_policy(write_config, tmp_path: Path) -> None:
    """A robot process with tiny segments: its log rotates and compresses while it runs, the
    footer is in the last segment, and the whole run reads back in order."""
    path = write_config(base_config(1, log={"dir": "logs", "segment_mb": 0.0625}))
    proc = run_cli("run", "--config", str(path), "--run-id", "rot", "--duration", "40",
                   "--speedup", "20")  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    folder = tmp_path / "logs" / "rot"
    # the log's segments; beside them the run's sha256 manifest (docs/log-format.md)
    names = sorted(p.name for p in folder.iterdir() if not p.name.endswith(".manifest.json"))
    assert len(names) >= 2 and all(n.endswith(".jsonl.gz") for n in names), names
    assert (folder / "robot-1.manifest.json").exists()
    recs = list(read_records(folder / "robot-1.jsonl"))
    ticks = [r["n"] for r in recs if r["type"] == "tick"]
    assert ticks == list(range(len(ticks))) and recs[-1]["type"] == "footer"
    assert recs[-1]["ticks"] == len(ticks)
