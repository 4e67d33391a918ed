"""Robots on two hosts: network namespaces joined by a veth link, UDP multicast over the LAN,
one robot per process or many per worker process.

The hosts are this test's own: two namespaces made here with documentation-range
addresses (192.0.2.0/24, RFC 5737) on a private veth pair; nothing leaves the machine.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml

from marabunta.comms import keys
from marabunta.lab.analysis.experiment import load_run
from marabunta.lab.swarm.launcher import Host, SwarmSpec, run_swarm
from marabunta.logs.jsonl import read_records

pytestmark = pytest.mark.slow


def sh(*cmd: str) -> None:
    subprocess.run(cmd, check=True, capture_output=True, timeout=30)


@pytest.fixture
def two_hosts() -> Iterator[dict[str, str]]:
    tag = f"{os.getpid() % 10000}"
    a, b = f"mar-a{tag}", f"mar-b{tag}"
    hosts = {a: "192.0.2.1", b: "192.0.2.2"}
    try:
        sh("ip", "netns", "add", a)
        sh("ip", "netns", "add", b)
        sh("ip", "link", "add", f"va{tag}", "type", "veth", "peer", "name", f"vb{tag}")
        for ns, dev in ((a, f"va{tag}"), (b, f"vb{tag}")):
            sh("ip", "link", "set", dev, "netns", ns)
            sh("ip", "-n", ns, "addr", "add", f"{hosts[ns]}/24", "dev", dev)
            sh("ip", "-n", ns, "link", "set", dev, "up", "multicast", "on")
            sh("ip", "-n", ns, "link", "set", "lo", "up")
        yield hosts
    finally:
        for ns in (a, b):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=30)


def test_robots_on_two_hosts_form_one_swarm(two_hosts: dict[str, str], tmp_path: Path) -> None:
    keys.generate_key(tmp_path / "swarm.key")
    (ns_a, addr_a), (ns_b, addr_b) = two_hosts.items()
    placement = {0: (ns_a, addr_a), 1: (ns_a, addr_a), 2: (ns_b, addr_b), 3: (ns_b, addr_b)}
    start_at = time.time() + 3.0
    procs = []
    for rid, (ns, addr) in placement.items():
        cfg = {
            "robot": {"id": rid, "role": "leader" if rid == 0 else "follower"},
            "swarm": {"size": 4, "key_file": "swarm.key"},
            "leader": {"frequency": 0.05},
            "network": {"kind": "all"},
            "comms": {"backend": "udp", "settings": {"interface": addr, "ttl": 1}},
            "body": {"backend": "sim", "settings": {"seed": rid}},
            "log": {"dir": "logs"},
        }
        path = tmp_path / f"robot-{rid}.yaml"
        path.write_text(yaml.safe_dump(cfg))
        procs.append(
            subprocess.Popen(
                [
                    "ip",
                    "netns",
                    "exec",
                    ns,
                    sys.executable,
                    "-m",
                    "marabunta",
                    "run",
                    "--config",
                    str(path),
                    "--run-id",
                    "lan",
                    "--duration",
                    "4",
                    "--start-at",
                    repr(start_at),
                ],
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
            )
        )
    for p in procs:
        _out, err = p.communicate(timeout=60)
        assert p.returncode == 0, err
    for rid, (ns, _addr) in placement.items():
        recs = list(read_records(tmp_path / "logs" / "lan" / f"robot-{rid}.jsonl"))
        rx = [r for r in recs if r["type"] in ("rx", "rxs")]  # frames or their summaries
        heard = {r["from"] for r in rx}
        assert heard == set(placement) - {rid}, (rid, ns, heard)
        assert recs[0]["host"] and recs[-1]["type"] == "footer"
        # frames from the other host really crossed the link
        other = {i for i, (n, _) in placement.items() if n != ns}
        assert sum(r.get("n", 1) for r in rx if r["from"] in other) > 40
    # followers on host B used the leader on host A
    ticks = [
        r for r in read_records(tmp_path / "logs" / "lan" / "robot-3.jsonl") if r["type"] == "tick"
    ]
    assert any(0 in r["nbrs"] for r in ticks)


def test_one_swarm_spans_two_hosts_with_multi_robot_workers(
    two_hosts: dict[str, str], tmp_path: Path
) -> None:
    """12 robots on a ring (k = 4), six per host, each host running two worker processes:
    per-sender multicast groups cross the link, every robot hears exactly its neighbours
    (those on the other host included), and the clock offsets resolve over the two-way pairs."""
    (ns_a, addr_a), (ns_b, addr_b) = two_hosts.items()
    hosts = (
        Host(addr_a, ("ip", "netns", "exec", ns_a), workers=2),
        Host(addr_b, ("ip", "netns", "exec", ns_b), workers=2),
    )
    spec = SwarmSpec(
        out=tmp_path, robots=12, k=4, frequency=0.1, periods=1, settle=4, speedup=5, hosts=hosts
    )
    swarm, run, _resp = run_swarm(spec)
    assert len(swarm.procs) == 4
    on_a = set(range(6))
    for rid, tr in run.tracks.items():
        ring = sorted({(rid + d) % 12 for d in (-2, -1, 1, 2)})
        assert tr.header["config"]["comms"]["settings"]["interface"] == (
            addr_a if rid in on_a else addr_b
        )
        assert tr.header["config"]["comms"]["settings"]["groups"] == "per_sender"
        assert sorted(tr.rx) == ring, rid
        assert tr.footer is not None and tr.footer["rx"]["not_a_neighbour"] == 0
    # frames crossed the link both ways, and the consensus used them: 5 and 6 are on
    # different hosts, as are 0 and 11 (the leader's frames reach host B)
    for rid, other in ((5, 6), (6, 5), (4, 6), (6, 4), (10, 0), (11, 0)):
        ticks = [
            r for r in read_records(swarm.log_dir / f"robot-{rid}.jsonl") if r["type"] == "tick"
        ]
        assert sum(other in r["nbrs"] for r in ticks) > 0.8 * len(ticks), (rid, other)
    aligned = load_run(swarm.log_dir, align="clocks")
    assert aligned.offsets is not None
    assert aligned.offsets.pairs == 12 * 4 // 2 and aligned.offsets.unresolved == ()
