#!/usr/bin/env python3
"""Write one YAML config per robot of a real swarm (ring network, robot ids in ring order).

    marabunta keygen --lab lab.key      # once: the lab's command key pair
    tools/make_configs.py --robots 11 --k 2 --frequency 0.04 --out configs/ \
        --backend udp --interface 192.0.2.10 --lab-key lab.pub

Paths default to the layout of deploy/install-robot.sh: the key beside the config
(/etc/marabunta/swarm.key) and no log.dir, so the service logs to its LogsDirectory
(/var/log/marabunta/<id>).  ``--lab-key`` (lab.pub, or the private lab.key it is read
from) puts the public half of the lab's command key into every config as
``swarm.lab_public_key``: without it a robot's service refuses to start.  Each file is
validated exactly as the robot will load it.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from marabunta import config
from marabunta.comms import labkey
from marabunta.errors import UserError
from marabunta.lab.swarm.launcher import SwarmSpec, robot_config


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--robots", type=int, default=11)
    p.add_argument("--k", type=int, default=2)
    p.add_argument("--frequency", type=float, default=0.04, help="leader frequency (Hz)")
    p.add_argument("--backend", default="udp")
    p.add_argument("--interface", help="udp: the LAN address to use (same subnet for all)")
    p.add_argument("--body", default="sim", help="body backend")
    p.add_argument("--key-file", default="swarm.key", help="relative to the config file")
    p.add_argument("--log-dir", help="default: the service's LogsDirectory")
    p.add_argument(
        "--lab-key",
        type=Path,
        required=True,
        metavar="FILE",
        help="the lab's command key: lab.pub (or lab.key) from 'marabunta keygen --lab lab.key'",
    )
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    try:
        lab_public = labkey.public_text(labkey.load_public_key(args.lab_key))
        spec = SwarmSpec(out=args.out, robots=args.robots, k=args.k, frequency=args.frequency)
        spec.backend = args.backend
        if args.interface:
            spec.comms_settings = {"interface": args.interface, "ttl": 1}
        spec.check()
        args.out.mkdir(parents=True, exist_ok=True)
        for rid in range(args.robots):
            data = robot_config(spec, rid)
            data["swarm"]["key_file"] = args.key_file
            data["swarm"]["lab_public_key"] = lab_public
            if args.log_dir:
                data["log"]["dir"] = args.log_dir
            else:
                data["log"].pop("dir", None)
            data["body"] = {"backend": args.body, "settings": {}}
            path = args.out / f"robot-{rid}.yaml"
            config.dump(data, path)
            config.load(path)
            print(path)
    except UserError as err:
        print(f"make_configs: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
