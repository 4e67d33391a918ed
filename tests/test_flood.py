"""A follower under a datagram flood, over real loopback UDP with real robot processes.

Three ``marabunta run`` processes (unicast, 127.0.0.1) and a flooder process that
sends junk to follower 1's port: a known mix of every kind at 4,000/s for 3 s, and the
README's two floods, 20,000 forged-tag frames/s and 100,000 random datagrams/s.  The
reference is the flooder's own count of what it sent, by kind.  Timing is not asserted
here: ``bench/bench_flood.py`` measures lateness and overruns at those rates.
"""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import pytest
from conftest import base_config

from marabunta.comms.codec import REASONS
from marabunta.logs.jsonl import log_exists, read_records

RATE = 4000
SECONDS = 3.0

FLOODER = textwrap.dedent(
    """
    import json, random, struct, sys, time
    from marabunta.comms.codec import VERSION
    port, rate, seconds = int(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3])
    mix = sys.argv[4].split(",")
    rng = random.Random(7)
    pool = [rng.randbytes(40) for _ in range(4096)]  # fast enough for 100,000/s
    head = struct.Struct("<BBHIIqfff")

    def frame(version=VERSION, kind=1, sender=0, t_ns=None):
        t_ns = time.time_ns() + 300_000_000 if t_ns is None else t_ns
        return head.pack(version, kind, sender, 5, 6, t_ns, 0.0, 1.0, 2.0) + rng.randbytes(8)

    kinds = {  # what the decoder must call each one
        "truncated": lambda: rng.randbytes(10),
        "oversized": lambda: rng.randbytes(60),
        "version": lambda: frame(version=1),
        "type": lambda: frame(kind=9),
        "unknown_sender": lambda: frame(sender=77),
        "clock_skew": lambda: frame(sender=2, t_ns=time.time_ns() - 3600 * 10**9),
        "tag": lambda: frame(sender=rng.choice((0, 2))),  # plausible header, forged tag
        "random": None,  # 40 random bytes from the pool
    }
    names = [k for k in kinds if k in mix]
    sock = __import__("socket").socket(2, 2)
    sock.connect(("127.0.0.1", port))  # loopback only
    sent = dict.fromkeys(names, 0)
    makers = [kinds[name] for name in names]
    send, total = sock.send, round(rate * seconds)
    t0 = time.monotonic()
    n = 0
    while n < total:  # every datagram is sent, paced at the rate (late only if starved)
        due = min(total, (time.monotonic() - t0) * rate)
        if len(makers) == 1 and names[0] == "random":
            while n < due:
                send(pool[n & 4095])
                n += 1
        else:
            while n < due:
                send(makers[n % len(makers)]())
                n += 1
        time.sleep(0.002)
    elapsed = time.monotonic() - t0
    for i, name in enumerate(names):
        sent[name] = len(range(i, total, len(names)))
    print(json.dumps({"sent": sent, "seconds": elapsed}), flush=True)
    """
)


def free_ports(n: int) -> list[int]:
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(n)]
    for s in socks:
        s.bind(("127.0.0.1", 0))
    ports = [int(s.getsockname()[1]) for s in socks]
    for s in socks:
        s.close()
    return ports


def start_robot(write_config, rid: int, ports: list[int], run: str, **udp: Any) -> subprocess.Popen:
    settings = {
        "mode": "unicast",
        "port": ports[rid],
        "peers": [f"127.0.0.1:{p}" for p in ports],
        **udp,
    }
    data = base_config(
        rid,
        robot={"id": rid, "role": "leader" if rid == 0 else "follower"},
        swarm={"size": 3, "key_file": "swarm.key"},
        network={"kind": "all", "ttl": 1.5},
        comms={"backend": "udp", "settings": settings},
    )
    path = write_config(data, f"robot{rid}.yaml")
    cmd = [sys.executable, "-m", "marabunta", "run", "--config", str(path), "--run-id", run]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def wait_for(what: str, predicate, timeout: float = 60.0) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def records(path: Path) -> list[dict[str, Any]]:
    return list(read_records(path)) if log_exists(path) else []


def stop(procs: list[subprocess.Popen]) -> list[str]:
    for p in procs:
        p.send_signal(signal.SIGTERM)
    outs = []
    for p in procs:
        out, err = p.communicate(timeout=30)
        assert p.returncode == 0, err
        assert "Traceback" not in err
        outs.append(out)
    return outs


MIX = "truncated,oversized,version,type,unknown_sender,clock_skew,tag"


def flood(port: int, rate: float, seconds: float, mix: str = MIX) -> dict[str, int]:
    proc = subprocess.run(
        [sys.executable, "-c", FLOODER, str(port), str(rate), str(seconds), mix],
        capture_output=True,
        text=True,
        timeout=seconds + 60,
        check=True,
    )
    out = json.loads(proc.stdout)
    # the flood ran at its rate or at half of it at least: on a loaded 2-core machine a
    # Python flooder starved of CPU sends 100,000 datagrams in up to 1.6 s (README: the
    # flooder then takes most of one core), every one of them still sent and counted
    assert out["seconds"] < 2.0 * seconds + 0.05, out
    return out["sent"]


@pytest.mark.parametrize(
    ("mix", "rate", "seconds"),
    [(MIX, RATE, SECONDS), ("tag", 20_000, 2.0), ("random", 100_000, 1.0)],
    ids=["every-kind-4k", "badtag-20k", "random-100k"],
)
def test_a_follower_keeps_its_neighbours_and_counts_every_kind_of_junk(
    write_config, tmp_path: Path, mix: str, rate: int, seconds: float
) -> None:
    ports = free_ports(3)
    procs = [start_robot(write_config, rid, ports, "flood") for rid in range(3)]
    log = tmp_path / "logs" / "flood" / "robot-1.jsonl"
    try:

        def both_heard() -> bool:
            ticks = [r for r in records(log) if r["type"] == "tick"]
            return len(ticks) >= 5 and ticks[-1]["nbrs"] == [0, 2]

        wait_for("robot 1 hears both neighbours", both_heard)
        t_flood = time.time()
        sent = flood(ports[1], rate, seconds, mix)
        time.sleep(0.5)
    finally:
        outs = stop(procs)
    recs = records(log)
    footer = recs[-1]
    assert footer["type"] == "footer"
    total = sum(sent.values())
    assert total == round(rate * seconds)
    decoder, drops = footer["decoder"], footer["bus"]["kernel_drops"]
    # README: no kernel drops on a quiet machine, up to 2.1 % at 100,000/s on a busy one
    # (how the reads keep pace with a flood: tests/test_flood_virtual.py, exactly)
    assert drops <= 0.025 * total, (drops, total)
    if "random" in sent:  # random bytes: whatever their reason, each one is counted once
        junk = sum(decoder[r] for r in REASONS if r != "own")
        assert total - drops <= junk <= total, (junk, drops, total)
    else:
        # every datagram sent is either counted under its reason or a kernel drop
        for reason, n in sent.items():
            assert n - drops <= decoder[reason] <= n, (reason, decoder[reason], n, drops)
        junk = sum(decoder[r] for r in sent)
        assert junk + drops == total
    for reason in ("replay", "value", "own", "duplicate_id", "internal"):
        assert decoder[reason] == 0, reason
    # the neighbour table never lost anyone: every tick from the flood on used both
    ticks = [r for r in recs if r["type"] == "tick" and r["t_wall"] >= t_flood]
    assert len(ticks) >= 10 * seconds
    assert all(r["nbrs"] == [0, 2] for r in ticks), [(r["n"], r["nbrs"]) for r in ticks]
    assert not [r for r in recs if r.get("event") == "neighbour_lost"]
    # forged skewed frames report no one's clock (their tags are wrong)
    assert not [r for r in recs if r.get("event") == "clock_skew"]
    # the run summary says what was refused and dropped
    rejected = sum(decoder[r] for r in REASONS if r != "own")
    assert f"{rejected} frames rejected" in outs[1]
    assert f"{drops} kernel drops" in outs[1]


def test_kernel_drops_of_a_tiny_buffer_appear_in_the_footer(write_config, tmp_path: Path) -> None:
    ports = free_ports(2)
    # robot 1 alone, with the smallest receive buffer Linux allows (a few datagrams)
    (proc,) = [start_robot(write_config, 1, ports, "tiny", rcvbuf=1)]
    log = tmp_path / "logs" / "tiny" / "robot-1.jsonl"
    try:
        wait_for("robot 1 runs", lambda: len(records(log)) > 3)
        sent = flood(ports[1], 20_000, 0.5)  # bursts of 100 every 5 ms
        time.sleep(0.5)
    finally:
        (out,) = stop([proc])
    footer = records(log)[-1]
    bus = footer["bus"]
    total = sum(sent.values())
    assert bus["kernel_drops"] > 0
    assert bus["kernel_drops"] == total - bus["received"]  # the kernel's count, and ours
    counted = footer["decoder"]["accepted"] + sum(footer["decoder"][r] for r in REASONS)
    assert counted == bus["received"]
    assert f"{bus['kernel_drops']} kernel drops" in out
