"""``marabunta watch``: the swarm live in a browser, from the lab machine (lab side).

Joins the swarm's comms as a passive listener (it never sends) with the swarm key,
and serves the page on 127.0.0.1:8080 by default.  See docs/watch.md.
"""

from __future__ import annotations

import argparse
import errno
import math
import signal
import sys
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from marabunta import defaults
from marabunta.errors import UsageError, UserError

DEFAULT_PORT = 8080


def add_parser(sub: argparse._SubParsersAction) -> None:
    w = sub.add_parser(
        "watch",
        help="watch a swarm live in a browser (a passive listener on its comms)",
        description="Listen to the swarm's frames (never sending), authenticated with the "
        "swarm key, and serve a live page of the arena, each follower's heading relative to "
        "the leader, H_i and H^2/N over one leader period, frame rates and ages "
        "(docs/watch.md).",
    )
    w.add_argument("--key", type=Path, default=None, help="the swarm key file")
    w.add_argument(
        "--config",
        type=Path,
        default=None,
        metavar="ROBOT.yaml",
        help="a robot's config: its comms settings, swarm size, TTL and key file",
    )
    w.add_argument(
        "--inventory",
        type=Path,
        default=None,
        metavar="FLEET.yaml",
        help="a fleet inventory: its key and comms, and each robot's service state "
        "(fleet status, polled in the background)",
    )
    w.add_argument("--interface", default=None, metavar="ADDR", help="udp: the local address")
    w.add_argument("--group", default=None, help="udp: the multicast group")
    w.add_argument("--comms-port", type=int, default=None, metavar="N", help="udp: the port")
    w.add_argument("--robots", type=int, default=None, metavar="N", help="swarm size")
    w.add_argument("--leader", type=int, default=0, metavar="ID", help="the leader's id")
    w.add_argument("--ttl", type=float, default=None, metavar="S", help="silent after S s")
    w.add_argument(
        "--window",
        type=float,
        default=None,
        metavar="S",
        help="H_i over the last S s (default: one leader period, from its rotation rate)",
    )
    w.add_argument(
        "--run-id", default=None, help="frames tagged with this run's key (marabunta serve)"
    )
    w.add_argument("--speedup", type=float, default=1.0, help=argparse.SUPPRESS)
    w.add_argument("--origin", type=float, default=None, help=argparse.SUPPRESS)
    w.add_argument("--host", default="127.0.0.1", help="address the page is served on")
    w.add_argument("--port", type=int, default=DEFAULT_PORT, help="port of the page")
    w.add_argument("--rate", type=float, default=10.0, help="snapshots pushed per second")
    w.set_defaults(handler=cmd_watch)


@dataclass
class Source:
    """Where the frames come from and how to read them."""

    key: bytes
    backend: str
    settings: dict[str, Any]
    robots: int
    ttl: float


def _source(args: argparse.Namespace) -> tuple[Source, Any]:
    """The key, bus settings, size and TTL the arguments name; and the inventory, if any."""
    from marabunta.comms import keys

    backend, settings = "udp", {}
    robots, ttl, key_path = None, defaults.TTL, args.key
    inv = None
    if args.inventory is not None:
        from marabunta.lab.fleet import inventory

        inv = inventory.load(args.inventory)
        backend, settings = inv.swarm.comms.backend, dict(inv.swarm.comms.settings)
        robots = max(inv.robots) + 1
        key_path = key_path or inv.key_path
    if args.config is not None:
        from marabunta import config

        cfg = config.load(args.config)
        backend, settings = cfg.comms.backend, dict(cfg.comms.settings)
        robots, ttl = cfg.swarm.size, cfg.network.ttl
        key_path = key_path or cfg.key_path
    if key_path is None:
        raise UsageError("watch: --key is required (or --config / --inventory naming one)")
    for name, value in (("interface", args.interface), ("group", args.group),
                        ("port", args.comms_port)):  # fmt: skip
        if value is not None:
            if backend != "udp":
                raise UsageError(f"watch: --{name} is a udp setting; the comms are {backend}")
            settings[name] = value
    if args.robots is not None:
        robots = args.robots
    if args.ttl is not None:
        ttl = args.ttl
    robots = robots or 2000
    if not 1 <= robots <= 0xFFFF:
        raise UsageError(f"watch: --robots must be from 1 to 65535, got {robots}")
    if not (math.isfinite(ttl) and ttl > 0):
        raise UsageError(f"watch: --ttl must be a positive number of seconds, got {ttl}")
    if args.window is not None and not args.window > 0:
        raise UsageError(f"watch: --window must be positive, got {args.window}")
    if not 0 < args.rate <= 50:
        raise UsageError(f"watch: --rate must be in (0, 50] snapshots a second, got {args.rate}")
    if not 1 <= args.port <= 65535:
        raise UsageError(f"watch: --port must be from 1 to 65535, got {args.port}")
    key = keys.load_key(key_path)
    if args.run_id:
        key = keys.run_key(key, args.run_id)
    return Source(key, backend, settings, robots, ttl), inv


class Watch:
    """The listener, the state and the page, running; :meth:`stop` ends all three."""

    def __init__(
        self,
        source: Source,
        *,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        leader: int = 0,
        window: float | None = None,
        speedup: float = 1.0,
        origin: float | None = None,
        rate: float = 10.0,
        inventory: Any = None,
    ) -> None:
        from marabunta.lab.watch.listener import Listener, open_passive_bus
        from marabunta.lab.watch.server import Served, WatchServer
        from marabunta.lab.watch.services import ServicePoller
        from marabunta.lab.watch.state import SwarmState
        from marabunta.runtime.clock import Clock

        self.clock = Clock(speedup, origin)
        self.state = SwarmState(ttl=source.ttl, leader=leader, window=window)
        self.poller = None if inventory is None else ServicePoller(inventory)
        self.server = WatchServer(self._snapshot, rate)
        self.served = Served(self.server, host, port)
        self.meta = {"speedup": speedup, "backend": source.backend, "swarm_size": source.robots}
        try:
            self.served.start()
        except OSError as err:
            what = "is in use" if err.errno == errno.EADDRINUSE else f"cannot be used: {err}"
            raise UserError(f"watch: --port {port} on {host} {what}") from None
        try:
            bus = open_passive_bus(source.backend, source.settings, source.robots)
        except BaseException:
            self.served.stop()
            raise
        self.listener = Listener(
            bus, source.key, self.state, robots=source.robots, clock=self.clock
        )
        self.listener.start()
        if self.poller is not None:
            self.poller.start()

    @property
    def url(self) -> str:
        return self.served.url

    def _snapshot(self) -> dict[str, Any]:
        snap = self.state.snapshot(self.clock.monotonic())
        snap.update(self.meta)
        snap.update(self.listener.stats() if hasattr(self, "listener") else {})
        if self.poller is not None:
            services = self.poller.states()
            for robot in snap["robots"]:
                robot["service"] = services.get(robot["id"])
            snap["services"] = {str(k): v for k, v in sorted(services.items())}
        return snap

    def stop(self) -> None:
        if self.poller is not None:
            self.poller.stop()
        self.listener.stop()
        self.served.stop()


def check_port(port: int, host: str = "127.0.0.1") -> None:
    """UserError now if the page could not be served on ``host:port`` (before a swarm starts)."""
    import socket

    if not 1 <= port <= 65535:
        raise UsageError(f"--watch: the port must be from 1 to 65535, got {port}")
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        try:
            sock.bind((host, port))
        except OSError as err:
            what = "is in use" if err.errno == errno.EADDRINUSE else f"cannot be used: {err}"
            raise UserError(f"--watch: port {port} on {host} {what}") from None


def start_for_swarm(swarm: Any, port: int, host: str = "127.0.0.1") -> Watch:
    """The page of a mock swarm that has just started (``marabunta swarm --watch``): its key
    and run id, its comms settings, its clock (origin and speed-up)."""
    from marabunta.comms import keys

    spec = swarm.spec
    key = keys.run_key(keys.load_key(swarm.out / "swarm.key"), swarm.run_id)
    from marabunta.lab.swarm.launcher import robot_config

    settings = robot_config(spec, 0)["comms"]["settings"]
    source = Source(key, spec.backend, settings, spec.robots, spec.ttl)
    return Watch(source, host=host, port=port, speedup=spec.speedup, origin=swarm.start_at)


def cmd_watch(args: argparse.Namespace) -> int:
    source, inv = _source(args)
    watch = Watch(
        source,
        host=args.host,
        port=args.port,
        leader=args.leader,
        window=args.window,
        speedup=args.speedup,
        origin=args.origin,
        rate=args.rate,
        inventory=inv,
    )
    print(f"watch: {watch.url} ({source.backend}, up to {source.robots} robots)", flush=True)
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    try:
        while not done.wait(0.5):
            if watch.listener.error is not None:
                print(f"watch: the bus failed: {watch.listener.error}", file=sys.stderr)
                watch.stop()
                return 1
    except KeyboardInterrupt:
        pass
    watch.stop()
    return 0


__all__ = [
    "DEFAULT_PORT",
    "Source",
    "Watch",
    "add_parser",
    "check_port",
    "cmd_watch",
    "start_for_swarm",
]
