#!/usr/bin/env python3
"""Config validation: the hand-written ``marabunta.schema`` beside msgspec and pydantic.

Prints, and asserts nothing:

1. import time of each (median over fresh interpreters), and for pydantic also the time to
   build a validator for ``RobotConfig`` (pydantic compiles one per type);
2. installed size of each, with its dependencies (what a robot's install would carry);
3. time to validate one robot config in-process;
4. what each does, out of the box, with the project's dataclasses: a NaN float, an unknown
   key, and the error it gives for ``robot.id: "three"``;
5. a robot's start-up to its first tick (``marabunta run``, median), the budget the
   import times above are compared with.

A library that is not installed in this interpreter is measured with another one given
by ``--python`` (a scratch venv with pydantic, say); the project's own package is found
through PYTHONPATH there.

    python3 bench/bench_config_validation.py [--python /tmp/venv-pydantic/bin/python]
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

REPO = Path(__file__).resolve().parent.parent
RUN = [sys.executable, "-m", "marabunta", "run"]

PROBE = r"""
import dataclasses, json, sys, time
from importlib import metadata
import importlib

lib = sys.argv[1]
t0 = time.perf_counter()
importlib.import_module({"schema": "marabunta.schema"}.get(lib, lib))
out = {"import_s": time.perf_counter() - t0}

def closure(dist):
    seen, todo, total = set(), [dist], 0
    while todo:
        name = todo.pop().lower().replace("_", "-")
        if name in seen:
            continue
        seen.add(name)
        try:
            d = metadata.distribution(name)
        except metadata.PackageNotFoundError:
            continue
        total += sum((f.size or 0) for f in (d.files or ()))
        for req in d.requires or ():
            if "extra ==" in req:
                continue
            todo.append(req.split(";")[0].split("[")[0].split("<")[0].split(">")[0]
                        .split("=")[0].split("!")[0].split("~")[0].strip())
    return total, sorted(seen)

if lib == "schema":
    import marabunta.schema as s
    out["size_bytes"] = Path_size = __import__("os").path.getsize(s.__file__)
    out["dists"] = ["marabunta/schema.py (stdlib only)"]
else:
    out["size_bytes"], out["dists"] = closure(lib)

from marabunta import config
data = {
    "robot": {"id": 3, "role": "follower"},
    "swarm": {"size": 11, "key_file": "swarm.key"},
    "leader": {"frequency": 0.04, "initial_heading": 0.0},
    "control": {"period": 0.1, "cruise_speed": 0.05},
    "network": {"kind": "ring", "k": 2, "ttl": 1.5},
    "comms": {"backend": "udp", "settings": {}},
    "body": {"backend": "sim", "settings": {"seed": 3}},
    "log": {"dir": "logs"},
}
nan = {**data, "control": {"period": float("nan")}}
unknown = {**data, "control": {"period": 0.1, "colour": "red"}}
wrong = {**data, "robot": {"id": "three"}}

if lib == "schema":
    from marabunta import schema
    def validate(d):
        return schema.build(config.RobotConfig, d)
elif lib == "msgspec":
    import msgspec
    def validate(d):
        return msgspec.convert(d, config.RobotConfig)
else:
    from pydantic import ConfigDict, TypeAdapter
    for cls in (config.RobotConfig, config.RobotSection, config.SwarmSection,
                config.LeaderSection, config.ControlSection, config.NetworkSection,
                config.BackendSection, config.LogSection):
        # strict=True would refuse a dict for a dataclass; lax mode also turns "3" into 3
        cls.__pydantic_config__ = ConfigDict(allow_inf_nan=False, extra="forbid")
    t0 = time.perf_counter()
    adapter = TypeAdapter(config.RobotConfig)
    out["build_validator_s"] = time.perf_counter() - t0
    def validate(d):
        return adapter.validate_python(d)

validate(data)
n = 2000
t0 = time.perf_counter()
for _ in range(n):
    validate(data)
out["validate_s"] = (time.perf_counter() - t0) / n

def outcome(d):
    try:
        validate(d)
        return "accepted"
    except Exception as err:
        return type(err).__name__ + ": " + " ".join(str(err).split())[:110]

out["nan"] = outcome(nan)
out["unknown_key"] = outcome(unknown)
out["wrong_type"] = outcome(wrong)
print(json.dumps(out))
"""


def probe(python: str, lib: str) -> dict | None:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.run(
        [python, "-c", PROBE, lib], capture_output=True, text=True, env=env, timeout=300
    )
    if proc.returncode != 0:
        return None
    return json.loads(proc.stdout)


def can_import(python: str, lib: str) -> bool:
    cmd = [python, "-c", f"import {lib}"]
    return subprocess.run(cmd, capture_output=True, timeout=120).returncode == 0


def startup_to_first_tick(repeats: int) -> list[float]:
    from marabunta.comms import keys
    from marabunta.logs.jsonl import read_records

    out = []
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        keys.generate_key(folder / "swarm.key")
        cfg = folder / "robot.yaml"
        cfg.write_text(
            "robot: {id: 3}\nleader: {frequency: 0.04}\n"
            "comms: {backend: udp, settings: {port: 47871}}\nbody: {backend: sim}\n"
        )
        for i in range(repeats):
            log = folder / f"run-{i}.jsonl"
            t_spawn = time.time()
            subprocess.run(
                [*RUN, "--config", str(cfg), "--duration", "0.3", "--log", str(log)],
                check=True,
                stdout=subprocess.DEVNULL,
            )
            first = next(r for r in read_records(log) if r["type"] == "tick")
            out.append(first["t_wall"] - t_spawn)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--python", action="append", default=[], help="another interpreter")
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    pythons = [sys.executable, *args.python]
    rows = {}
    for lib in ("schema", "msgspec", "pydantic"):
        python = next(
            (p for p in pythons if can_import(p, lib if lib != "schema" else "yaml")), None
        )
        if python is None:
            print(f"{lib}: not installed in {pythons} (pip install {lib} in a scratch venv)")
            continue
        runs = [r for r in (probe(python, lib) for _ in range(args.repeats)) if r]
        if not runs:
            print(f"{lib}: probe failed under {python}")
            continue
        row = dict(runs[-1])
        for k in ("import_s", "validate_s", "build_validator_s"):
            if k in row:
                row[k] = statistics.median(r[k] for r in runs)
        row["python"] = python
        rows[lib] = row
    first_tick = statistics.median(startup_to_first_tick(5))
    print(
        f"robot start-up to first tick (marabunta run, udp + sim, median of 5): "
        f"{first_tick * 1e3:.0f} ms"
    )
    print()
    print(
        f"{'':10} {'import':>9} {'+build':>9} {'validate':>10} {'installed':>10}  share of start-up"
    )
    for lib, r in rows.items():
        build = r.get("build_validator_s", 0.0)
        share = (r["import_s"] + build) / first_tick
        print(
            f"{lib:10} {r['import_s'] * 1e3:7.1f}ms {build * 1e3:7.1f}ms "
            f"{r['validate_s'] * 1e6:8.1f}us {r['size_bytes'] / 1e6:8.2f}MB  {share:6.1%}"
        )
    print()
    for lib, r in rows.items():
        print(f"{lib}: packages {', '.join(r['dists'])}")
        print(f"  NaN period:        {r['nan']}")
        print(f"  unknown key:       {r['unknown_key']}")
        print(f"  robot.id 'three':  {r['wrong_type']}")


if __name__ == "__main__":
    main()
