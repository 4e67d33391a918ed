"""The mock swarm over emulated XBee radios: every robot process runs digi-xbee on its own pty."""

from __future__ import annotations

import collections
import json
import math
from pathlib import Path

import pytest
from conftest import run_cli

from marabunta.lab.swarm.launcher import SwarmSpec, run_swarm
from marabunta.logs.jsonl import read_records

pytestmark = pytest.mark.slow


def radio_report(swarm) -> dict:
    return json.loads((swarm.log_dir / "radio.json").read_text())


def heard(records) -> dict[int, tuple[int, int, int]]:
    """Per sender: (first seq, last seq, frames received), from per-frame ``rx`` records or
    their ``rxs`` summaries (docs/log-format.md; the decoder never accepts a seq twice)."""
    out: dict[int, tuple[int, int, int]] = {}
    for r in records:
        if r["type"] not in ("rx", "rxs"):
            continue
        lo, hi, n = (r["seq"], r["seq"], 1) if r["type"] == "rx" else (r["seq0"], r["seq1"], r["n"])
        if r["from"] in out:
            lo0, hi0, n0 = out[r["from"]]
            lo, hi, n = min(lo, lo0), max(hi, hi0), n + n0
        out[r["from"]] = (lo, hi, n)
    return out


def sequence_gaps(swarm, rid: int) -> dict[int, int]:
    """Frames missing from each sender between the first and the last heard by ``rid``."""
    got = heard(read_records(swarm.log_dir / f"robot-{rid}.jsonl"))
    return {s: hi - lo + 1 - n for s, (lo, hi, n) in got.items()}


def test_eleven_robots_over_radio_show_the_slow_fast_leader_contrast(tmp_path: Path) -> None:
    runs = {}
    # digi-xbee costs a robot ~0.5 ms of CPU per frame received (10x UDP): in real time the
    # 11 robots and the emulator need about two thirds of a core.  At speed-up 1.5 they
    # needed a whole one, and beside two CPU hogs and the fleet test (three services, ssh,
    # pip) they got less: frames queued for over the clock window (1 s of swarm time) and
    # two thirds were refused as late (hog run of 2026-12-21, H²/N 0.001).
    for name, frequency, periods in (("slow", 0.02, 1), ("fast", 0.1, 2)):
        spec = SwarmSpec(
            out=tmp_path / name,
            robots=11,
            k=10,
            frequency=frequency,
            periods=periods,
            settle=10,
            speedup=1.0,
            backend="xbee",
        )
        runs[name] = run_swarm(spec)
    for swarm, run, _resp in runs.values():
        assert sorted(run.tracks) == list(range(11))
        report = radio_report(swarm)
        modules = report["modules"]
        assert len(modules) == 11 and report["config"]["baud"] == 115200
        # frames a sender never got on the air: its bus queue or its module's buffer was full
        # (a robot or the emulator starved of CPU); none is lost on the air at 115200 baud
        unsent = {
            rid: tr.footer["bus"]["tx_dropped"] + modules[str(rid)].get("tx_overflow", 0)
            for rid, tr in run.tracks.items()
        }
        for rid, tr in run.tracks.items():
            assert tr.header["config"]["comms"]["backend"] == "xbee"
            bus = tr.footer["bus"]
            assert modules[str(rid)].get("serial_overflow", 0) == 0
            assert bus["rx_bad_frames"] == 0 and bus["tx_failed"] == 0
            assert bus["tx_confirmed"] > 0.9 * bus["sent"]
            # every frame missing at a receiver is one its sender did not send, or one the
            # receiver's decoder refused as late: a replay (a callback later than
            # RELEASE_HOLD) or outside the clock window (a frame delayed more than 1 s of
            # swarm time: seen with two CPU hogs on a slow host)
            gaps = sequence_gaps(swarm, rid)
            assert sorted(gaps) == sorted(set(run.tracks) - {rid})
            late = tr.footer["decoder"]["replay"] + tr.footer["decoder"]["clock_skew"]
            assert all(gaps[s] <= unsent[s] + late for s in gaps), (gaps, unsent, late)
    slow, fast = runs["slow"][2], runs["fast"][2]
    print(f"H2/N over xbee: slow {slow.H2_over_N:.3f}, fast {fast.H2_over_N:.3f}")
    # README, over UDP: 0.898 at 0.02 Hz with k = 10 (4 periods), 0.188 at 0.06 Hz
    # theory (phase mapping, ω0 = 6.49, one period's latency): 0.899; measured 0.78 (load
    # average 25) to 0.885 (load average 22).  The 0.7 this once was had no run below 0.78
    assert slow.H2_over_N > 0.75, slow.H_i
    assert fast.H2_over_N < 0.3
    assert fast.H2_over_N < slow.H2_over_N / 3


def test_twenty_percent_loss_shows_as_sequence_gaps_per_sender(tmp_path: Path) -> None:
    proc = run_cli(
        "swarm", "--comms", "xbee", "--xbee-loss", "0.2", "--robots", "5", "--k", "4",
        "--frequency", "0.05", "--periods", "1", "--settle", "2", "--speedup", "4",
        "--out", str(tmp_path), "--json",
    )  # fmt: skip
    # this test counts frames, not H²/N: a busy machine's overruns may make the run not
    # valid (exit 3), which changes nothing below
    assert proc.returncode == (0 if json.loads(proc.stdout)["valid"] else 3), proc.stderr
    log_dir = Path(json.loads(proc.stdout)["logs"])
    robots = range(5)
    missing = collections.Counter()
    expected = collections.Counter()
    dropped = late = 0
    sent: dict[int, int] = {}
    own_drops: dict[int, int] = {}
    spans: list[tuple[int, int]] = []  # (sender, frames of its seq span that a receiver heard)
    for rid in robots:
        records = list(read_records(log_dir / f"robot-{rid}.jsonl"))
        footer = records[-1]
        assert footer["type"] == "footer" and footer["stop_reason"] == "duration reached"
        dropped += footer["bus"]["tx_dropped"]
        own_drops[rid] = footer["bus"]["tx_dropped"]
        sent[rid] = footer["bus"]["sent"]
        late += footer["decoder"]["replay"] + footer["decoder"]["clock_skew"]
        got = heard(records)
        assert sorted(got) == sorted(set(robots) - {rid})
        for sender, (lo, hi, n) in got.items():
            span = hi - lo + 1
            expected[sender] += span
            missing[sender] += span - n
            spans.append((sender, span))
    for sender in robots:
        # 4 receivers x about 220 frames per sender: the rate is 0.2 within a few percent.
        # A loaded machine adds gaps that are not the channel's: frames the sender dropped
        # from its own queue (missed by all 4) and frames a receiver's decoder refused as
        # late (counted per receiver, so all of them may be this sender's).
        extra = 4 * own_drops[sender] + late
        assert missing[sender] / expected[sender] > 0.14, (missing, expected)
        assert (missing[sender] - extra) / expected[sender] < 0.26, (missing, expected, extra)
    # the gaps are the frames the emulator dropped on the air (it counts them per receiver),
    # plus any a starved sender dropped from its own queue (missed by all 4 receivers),
    # plus frames that arrived but their receiver's decoder refused as late (as in the
    # test above; the CI run of 2026-12-20 had 889 gaps for 858 lost and 7 dropped)
    report = json.loads((log_dir / "radio.json").read_text())
    assert report["channel"]["loss"] == 0.2
    lost = sum(m.get("lost", 0) for m in report["modules"].values())
    gaps = sum(missing.values())
    assert gaps <= lost + 4 * dropped + late, (gaps, lost, dropped, late)
    # Every frame lost within a receiver's span is a gap; the emulator also loses frames
    # sent before a receiver's first or after its last heard frame (start-up and shut-down,
    # which a loaded machine stretches).  Those are Binomial(outside, 0.2) at most, where
    # outside counts each sender's frames beyond each receiver's span: 4 sigma above it.
    outside = sum(sent[sender] - span for sender, span in spans)
    assert outside >= 0, (sent, spans)
    edge = 0.2 * outside + 4 * math.sqrt(0.2 * 0.8 * outside) + 1
    assert lost - gaps <= edge, (lost, gaps, outside)
    print(f"lost {lost}, gaps {gaps}, outside {outside}, edge bound {edge:.0f}")


@pytest.mark.offclock
def test_xbee_options_without_xbee_comms_are_a_usage_error(tmp_path: Path) -> None:
    proc = run_cli("swarm", "--xbee-loss", "0.2", "--out", str(tmp_path))
    assert proc.returncode == 2
    assert proc.stderr.strip() == "marabunta: error: --xbee-baud and --xbee-loss need --comms xbee"
