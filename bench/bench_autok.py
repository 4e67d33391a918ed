#!/usr/bin/env python3
"""Robot start-up with ``network: {k: auto}`` against a fixed k: it prints, asserts nothing.

For each variant (fixed k = 2, ``k: auto`` with ``auto_metric: lti``, ``k: auto``
with ``auto_metric: phase``) a follower of an 11-robot swarm is started as systemd
would start it, ``python -m marabunta run --config FILE --duration 1``, and we read:

- time to first tick: from spawning the process to the ``t_wall`` of its first
  ``tick`` record (real time, speed-up 1);
- peak RSS: the footer's ``maxrss_kb`` (``getrusage``);
- heavy modules: a second process runs the same ``run`` command in-process and
  prints which of scipy, matplotlib, networkx ended up in ``sys.modules``.

Medians of ``--repeat`` starts (default 5), runs interleaved so that machine load
hits every variant alike.

    python3 bench/bench_autok.py [--repeat 5] [--robots 11]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

from marabunta.comms import keys
from marabunta.logs.jsonl import read_records

HEAVY = ("scipy", "matplotlib", "networkx")

PROBE = f"""
import sys
from marabunta.cli import main
code = main(sys.argv[1:])
heavy = sorted({{m.split('.')[0] for m in sys.modules}} & set({HEAVY!r}))
print('HEAVY ' + ','.join(heavy))
"""


def follower_config(robots: int, network: dict) -> dict:
    return {
        "robot": {"id": 1, "role": "follower"},
        "swarm": {"size": robots, "key_file": "swarm.key"},
        "leader": {"frequency": 0.04, "initial_heading": 0.0},
        "control": {"period": 0.1, "cruise_speed": 0.05},
        "network": {"kind": "ring", "ttl": 1.5, **network},
        "comms": {"backend": "virtual", "settings": {"channel": f"bench-{os.getpid()}"}},
        "body": {"backend": "sim", "settings": {}},
        "log": {"dir": "logs"},
    }


VARIANTS = {
    "fixed k=2": {"k": 2},
    "k: auto (lti)": {"k": "auto", "omega0": 6.5, "auto_metric": "lti"},
    "k: auto (phase)": {"k": "auto", "omega0": 6.5, "auto_metric": "phase"},
}


def start_once(cfg: Path, log: Path) -> tuple[float, float]:
    """(seconds from spawn to the first tick, peak RSS in MB) of one robot start."""
    t_spawn = time.time()
    subprocess.run(
        [
            sys.executable,
            "-m",
            "marabunta",
            "run",
            "--config",
            str(cfg),
            "--duration",
            "1",
            "--log",
            str(log),
        ],
        check=True,
        stdout=subprocess.DEVNULL,
    )
    recs = list(read_records(log))
    first = next(r for r in recs if r["type"] == "tick")
    return first["t_wall"] - t_spawn, recs[-1]["maxrss_kb"] / 1024


def heavy_modules(cfg: Path, log: Path) -> str:
    proc = subprocess.run(
        [
            sys.executable,
            "-c",
            PROBE,
            "run",
            "--config",
            str(cfg),
            "--duration",
            "0.3",
            "--log",
            str(log),
        ],
        check=True,
        capture_output=True,
        text=True,
    )
    line = next(ln for ln in proc.stdout.splitlines() if ln.startswith("HEAVY"))
    return line[6:] or "none"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--robots", type=int, default=11)
    args = ap.parse_args()
    print(
        f"machine: {os.cpu_count()} cores, load {os.getloadavg()[0]:.2f}, python "
        f"{sys.version.split()[0]}; {args.robots} robots, follower 1, sim body, virtual bus"
    )
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        keys.generate_key(tmp / "swarm.key")
        paths = {}
        for i, (name, net) in enumerate(VARIANTS.items()):
            paths[name] = tmp / f"robot-{i}.yaml"
            paths[name].write_text(yaml.safe_dump(follower_config(args.robots, net)))
        times: dict[str, list[float]] = {n: [] for n in VARIANTS}
        rss: dict[str, list[float]] = {n: [] for n in VARIANTS}
        for r in range(args.repeat):
            for name, cfg in paths.items():
                t, m = start_once(cfg, tmp / f"{name}-{r}.jsonl".replace(" ", "_"))
                times[name].append(t)
                rss[name].append(m)
        print(
            f"{'variant':<18} {'first tick (s)':>15} {'min':>7} {'max':>7} "
            f"{'peak RSS (MB)':>14}  heavy modules loaded"
        )
        rows = {}
        for name, cfg in paths.items():
            heavy = heavy_modules(cfg, tmp / f"probe-{name}.jsonl".replace(" ", "_"))
            t = times[name]
            rows[name] = {"median_s": statistics.median(t), "rss_mb": statistics.median(rss[name])}
            print(
                f"{name:<18} {statistics.median(t):>15.3f} {min(t):>7.3f} {max(t):>7.3f} "
                f"{statistics.median(rss[name]):>14.1f}  {heavy}"
            )
        base = rows["fixed k=2"]["median_s"]
        for name in list(VARIANTS)[1:]:
            print(f"{name}: {rows[name]['median_s'] / base:.2f}x the fixed-k start-up")
        print(json.dumps(rows))


if __name__ == "__main__":
    main()
