"""The mock swarm: N robots on one machine (or a few), over UDP multicast or radios.

Robot 0 is the leader.  The launcher writes one YAML config per robot and a
fresh swarm key into the output folder, starts the robots with a shared clock
origin and speed-up, shows progress, and afterwards reads the logs back for the
collective response.  Only the body is simulated: with ``body="sim"`` inside each
robot; with ``body="ebot"`` every robot runs the real eBot driver, Kalman
localiser and heading PID against its own emulated eBot firmware on a pty, all
hosted by one selector loop in this process on the swarm's accelerated clock.

How robots map to OS processes (``workers``):

* by default, up to :data:`PROCESS_PER_ROBOT_MAX` robots, one ``marabunta run``
  process per robot, as on real robots (and on a machine shared with other jobs
  eleven processes keep eleven shares of the CPU, where two workers get two);
* by default for larger swarms, one worker process per core, each hosting a contiguous share of
  the robots (``python -m marabunta.lab.swarm.worker``): every robot is what
  ``marabunta run`` builds from its config, and one scheduler (the one
  ``marabunta run`` uses) drives them all;
* ``workers=0``: one ``marabunta run`` process per robot, as on real robots (the
  default with ``body="ebot"`` or ``backend="xbee"``: each robot runs a driver's or
  the radio library's threads).

Robots send to per-sender multicast groups (``comms.settings.groups:
per_sender``) and join only their neighbours' groups, so nobody receives, let
alone authenticates, a frame it does not use.  That costs a socket per
neighbour, so beyond :data:`PER_SENDER_MAX_K` neighbours (all-to-all, say) the
swarm uses one shared group and each robot drops others' frames by sender id
before any MAC.  ``hosts`` spreads a swarm over
several machines (network namespaces in the tests), each with its own workers.

With ``backend="xbee"`` the launcher also hosts an XBee emulator
(:mod:`marabunta.lab.swarm.xbee_radio`): one virtual module per robot on its own
pty, and each robot process opens its port with the real digi-xbee code.  The
emulated links run on the swarm's clock (``time_scale`` = speed-up), so an
accelerated run sees the serial and air capacity of a real-time one.

Layout of ``out``::

    swarm.key  configs/robot-<id>.yaml  logs/<run_id>/robot-<id>.*jsonl*
    logs/<run_id>/{worker-<w>,robot-<id>}.stderr  logs/<run_id>/radio.json (xbee)
    radio/xbee<id> (xbee)  response.json  headings.png  ptys/ebot-<id> (ebot)
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import math
import os
import random
import select
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Literal

from marabunta import config as config_mod
from marabunta import defaults
from marabunta.comms import keys, labkey
from marabunta.errors import SwarmError, UsageError
from marabunta.lab.analysis.validity import LIMITS

log = logging.getLogger(__name__)

XBEE_BAUD = 115200
"""Serial rate of the emulated radios unless ``radio["baud"]`` says otherwise."""
_MODULE_KEYS = frozenset(
    ("protocol", "api_mode", "baud", "max_payload", "multi_transmit", "status_delay",
     "answer_delay", "serial_buffer", "tx_buffer")
)  # fmt: skip
_CHANNEL_KEYS = frozenset(("loss", "latency", "seed"))


PROCESS_PER_ROBOT_MAX = 32
"""Swarms up to this size run one process per robot by default (``workers=None``)."""

ALIGNED_HEADING = 0.0
"""The leader's initial heading (degrees), where ``start="aligned"`` puts every robot."""

LATE_TICKS = LIMITS.late_ticks
LATE_REAL = LIMITS.late_real
"""Every robot must have ticked by the measured window's start plus LATE_TICKS control
periods or LATE_REAL s of real time, whichever is longer (a busy machine's hiccup)."""

BEHAVIOUR_DURATION = 120.0
"""Clock seconds a ``--behaviour`` run lasts unless ``--duration`` says otherwise."""

START_SPACING = 0.4
"""A behaviour run on the unbounded ground (sim body): the robots start seeded uniform in
a square centred on the origin with this many metres of side per √robot (1.3 m for 11)."""

PER_SENDER_MAX_K = 64
"""Most neighbours for which the mock swarm gives every sender its own group (a socket each)."""

ADAPTIVE = "adaptive"
"""``--k adaptive``: every follower rewires its ring online (``network.k: adaptive``)."""
OMEGA0 = {"sim": 6.49, "ebot": 22.4}
"""rad/s: each body's response rate as ``marabunta analyse`` fitted it on the 11-robot grid
(docs/benchmarks.md: 6.49 ± 0.10 for ``sim``, whose own 1/time_constant is 6.67; 22.4 ± 0.76
for ``ebot``, which has no such constant).  The one table: the ``k: adaptive`` band table
the followers compute and the prediction ``marabunta swarm --schedule`` prints both use it,
so the robots decide on the ω0 the run is compared against."""


@dataclass(frozen=True)
class Host:
    """Where a share of the robots runs: the address their buses use and a command prefix
    that runs a process there (e.g. ``("ip", "netns", "exec", "a")``).  A host reached
    over ssh is a :class:`marabunta.lab.swarm.hosts.RemoteHost`."""

    interface: str = "127.0.0.1"
    prefix: tuple[str, ...] = ()
    workers: int | None = None  # worker processes on this host (None: the spec's)
    robots: int | None = None  # robots on this host (None: an even share of the rest)

    remote: ClassVar[bool] = False

    def command(self, argv: Sequence[str], *, out: Path, run_id: str, name: str) -> list[str]:
        """The command line that runs ``argv`` (a robot or worker process) on this host."""
        return [*self.prefix, *argv]


@dataclass
class SwarmSpec:
    """Parameters of one mock-swarm run."""

    out: Path
    robots: int = defaults.SWARM_SIZE
    k: int | Literal["adaptive"] = defaults.SWARM_SIZE - 1
    frequency: float = defaults.FREQUENCY  # Hz
    periods: float = defaults.PERIODS  # measured leader periods
    settle: float = defaults.SETTLE  # s (clock time) run before the measured window
    speedup: float = defaults.SWARM_SPEEDUP
    period: float = defaults.PERIOD  # ΔT
    cruise_speed: float = defaults.CRUISE_SPEED
    ttl: float = defaults.TTL
    backend: str = "udp"
    comms_settings: dict[str, Any] = field(default_factory=dict)
    body_settings: dict[str, Any] = field(default_factory=dict)
    radio: dict[str, Any] = field(default_factory=dict)
    """xbee only: emulator settings, ``ModuleConfig`` and ``ChannelConfig`` fields
    (``baud``, ``loss``, ``latency``, ``status_delay``, ...)."""
    seed: int = 0
    run_id: str = ""
    #: worker processes per host (None: one per core; 0: one ``marabunta run`` per robot)
    workers: int | None = None
    hosts: tuple[Host, ...] = (Host(),)
    #: udp multicast groups: "per_sender" (joined by the sender's neighbours), "shared",
    #: or "auto": per_sender up to PER_SENDER_MAX_K neighbours, else shared
    groups: str = "auto"
    log_settings: dict[str, Any] = field(default_factory=dict)
    body: Literal["sim", "ebot"] = "sim"
    arena: float = 4.5  # initial positions uniform in [0, arena]² (m)
    #: an arena file (marabunta.arena): every body senses it and collides with it, and the
    #: robots start in its free area; None: unbounded free ground
    arena_file: Path | None = None
    #: headings at the start: "random" (seeded, uniform on the circle) or "aligned" (every
    #: robot at the leader's initial heading, 0: the phase-locking theory's own start)
    start: Literal["random", "aligned"] = "random"
    #: the lab's operator commands during the run (:mod:`marabunta.lab.swarm.orders`)
    orders: tuple[Any, ...] = ()
    #: the behaviour every robot runs (None: the paper's run, robot 0 leading the rest in
    #: heading consensus; see :attr:`consensus`) and its ``behaviour.settings``
    behaviour: str | None = None
    behaviour_settings: dict[str, Any] = field(default_factory=dict)
    #: clock seconds a behaviour run lasts (None: the consensus run's settle + periods)
    run_duration: float | None = None

    @property
    def consensus(self) -> bool:
        """The paper's run: robot 0 rotates as the leader, the others follow by heading
        consensus, measured as H_i and H².  Any other behaviour runs on every robot,
        with no leader (and no collective response to measure)."""
        return self.behaviour in (None, "heading_consensus", "leader_rotation")

    #: the leader's schedule, (frequency Hz, duration s) steps; None: ``frequency`` for ever.
    #: With one, ``periods`` counts whole passes of it and the settle runs at its first
    #: step's frequency (docs/schedule.md)
    schedule: tuple[tuple[float, float], ...] | None = None

    def check(self) -> None:
        n = self.robots
        if not 2 <= n <= 1000:
            raise UsageError(f"--robots must be from 2 to 1000, got {n}")
        if self.k == ADAPTIVE:
            if n > config_mod.AUTO_K_MAX_ROBOTS["phase"]:
                limit = config_mod.AUTO_K_MAX_ROBOTS["phase"]
                raise UsageError(f"--k adaptive needs at most {limit} robots, got {n}")
        elif not isinstance(self.k, int) or self.k % 2 or not 2 <= self.k <= n - 1:
            raise UsageError(f"--k must be an even integer from 2 to {n - 1}, got {self.k}")
        if self.schedule is not None:
            self._check_schedule()
        elif not 0 < self.frequency <= 10:
            raise UsageError(f"--frequency must be in (0, 10] Hz, got {self.frequency}")
        if not self.periods > 0:
            raise UsageError(f"--periods must be positive, got {self.periods}")
        if not 0 < self.speedup <= 1000:
            raise UsageError(f"--speedup must be in (0, 1000], got {self.speedup}")
        if self.settle < 0:
            raise UsageError(f"--settle must be >= 0, got {self.settle}")
        if self.workers is not None and not 0 <= self.workers <= n:
            raise UsageError(f"--workers must be from 0 to {n}, got {self.workers}")
        if self.groups not in ("auto", "per_sender", "shared"):
            raise UsageError(f"groups must be auto, per_sender or shared, got {self.groups!r}")
        if not self.hosts:
            raise UsageError("a swarm needs at least one host")
        fixed = [h.robots for h in self.hosts if h.robots is not None]
        if sum(fixed) > n or (len(fixed) == len(self.hosts) and sum(fixed) != n):
            raise UsageError(f"the hosts take {sum(fixed)} robots; --robots is {n}")
        if any(h.remote for h in self.hosts) and (self.body, self.backend) != ("sim", "udp"):
            raise UsageError("--hosts runs --body sim over --comms udp only")
        if self.body not in ("sim", "ebot"):
            raise UsageError(f"--body must be sim or ebot, got {self.body!r}")
        if self.backend not in ("udp", "xbee"):
            raise UsageError(f"--comms must be udp or xbee, got {self.backend!r}")
        if self.start not in ("random", "aligned"):
            raise UsageError(f"--start must be random or aligned, got {self.start!r}")
        loss = self.radio.get("loss", 0.0)
        if not 0.0 <= loss <= 1.0:
            raise UsageError(f"--xbee-loss must be in [0, 1], got {loss}")
        baud = self.radio.get("baud", XBEE_BAUD)
        if not 1200 <= baud <= 1_000_000:
            raise UsageError(f"--xbee-baud must be from 1200 to 1000000, got {baud}")
        if self.run_duration is not None and not 0 < self.run_duration <= 1e6:
            raise UsageError(f"--duration must be in (0, 1e6] s, got {self.run_duration}")
        if self.run_duration is not None and self.consensus:
            raise UsageError(
                "--duration is for a --behaviour run; a consensus run lasts "
                "--settle plus --periods leader periods"
            )
        if self.behaviour is not None:
            from marabunta.behaviour.registry import BEHAVIOURS

            if not BEHAVIOURS.has(self.behaviour):
                raise UsageError(
                    f"--behaviour must be one of {', '.join(BEHAVIOURS.names())}, "
                    f"got {self.behaviour!r}"
                )
        if not 0.001 <= self.period < self.ttl:
            raise UsageError(
                f"--period must be from 0.001 s to below the TTL ({self.ttl} s), got {self.period}"
            )
        if self.arena_file is not None:
            self.starts()  # the file read and the robots placed, or one line naming it
        from marabunta.lab.swarm.orders import check_orders

        check_orders(self)

    def _check_schedule(self) -> None:
        assert self.schedule is not None
        if not self.schedule:
            raise UsageError("--schedule needs at least one HZ:S step")
        for i, (f, d) in enumerate(self.schedule):
            if not 0 < f <= 10:
                raise UsageError(
                    f"--schedule step {i + 1}: frequency must be in (0, 10] Hz, got {f}"
                )
            if not 0 < d <= 1e7:
                raise UsageError(
                    f"--schedule step {i + 1}: duration must be in (0, 1e7] s, got {d}"
                )
        if self.periods != int(self.periods):
            raise UsageError(
                f"--periods counts whole passes of the schedule with --schedule, got {self.periods}"
            )

    @property
    def measured(self) -> float:
        """Clock seconds of the measured window: the periods, or the schedule's passes."""
        if self.schedule is not None:
            return self.periods * sum(d for _, d in self.schedule)
        return self.periods / self.frequency

    def leader_section(self) -> dict[str, Any]:
        """The leader's config section: its frequency, or the settle at the schedule's first
        frequency followed by ``periods`` passes of the schedule (held at its end)."""
        if self.schedule is None:
            return {"frequency": self.frequency, "initial_heading": ALIGNED_HEADING}
        steps = [{"frequency": f, "duration": d} for f, d in self.schedule] * int(self.periods)
        if self.settle > 0:
            steps.insert(0, {"frequency": self.schedule[0][0], "duration": self.settle})
        return {"schedule": steps, "schedule_end": "hold", "initial_heading": ALIGNED_HEADING}

    def step_windows(self) -> list[tuple[float, float, float]]:
        """(clock s from the origin where it starts, where it ends, frequency) of every
        step of the measured window (one per step and pass; the whole window without a
        schedule)."""
        if self.schedule is None:
            return [(self.settle, self.settle + self.measured, self.frequency)]
        out, t = [], self.settle
        for _ in range(int(self.periods)):
            for f, d in self.schedule:
                out.append((t, t + d, f))
                t += d
        return out

    def starts(self) -> list[tuple[float, float]] | None:
        """Every robot's seeded start position in the arena's free area (None: no arena)."""
        if self.arena_file is None:
            return None
        return _starts(str(self.arena_file), self.robots, self.seed)

    @property
    def group_mode(self) -> str:
        """The multicast groups the robots use (``auto`` resolved)."""
        if self.groups != "auto":
            return self.groups
        k = self.robots - 1 if isinstance(self.k, str) else self.k  # adaptive: at most N-1
        return "per_sender" if k <= PER_SENDER_MAX_K else "shared"

    def workers_on(self, host: Host) -> int:
        """Worker processes on ``host`` (0: one process per robot)."""
        w = host.workers if host.workers is not None else self.workers
        if w is None:
            one_each = self.body == "ebot" or self.backend == "xbee"
            one_each = one_each or self.robots <= PROCESS_PER_ROBOT_MAX
            return 0 if one_each else (os.cpu_count() or 1)
        return w

    def placement(self) -> list[tuple[Host, list[int]]]:
        """(host, robot ids) of every process: contiguous blocks of ids, hosts first."""
        out: list[tuple[Host, list[int]]] = []
        for host, share in zip(self.hosts, self.shares(), strict=True):
            w = self.workers_on(host)
            if w == 0:
                out.extend((host, [rid]) for rid in share)
            else:
                out.extend((host, part) for part in _split(share, min(w, len(share))) if part)
        return out

    def shares(self) -> list[list[int]]:
        """The robot ids of each host: contiguous blocks, a host's ``robots`` if it says,
        the rest split evenly among the others."""
        fixed = sum(h.robots for h in self.hosts if h.robots is not None)
        free = [h for h in self.hosts if h.robots is None]
        even = iter(_split(list(range(self.robots - fixed)), len(free)))
        out, i = [], 0
        for h in self.hosts:
            size = h.robots if h.robots is not None else len(next(even))
            out.append(list(range(i, i + size)))
            i += size
        return out

    def host_of(self, rid: int) -> Host:
        for host, share in zip(self.hosts, self.shares(), strict=True):
            if rid in share:
                return host
        raise ValueError(f"robot {rid} is not in the swarm")

    @property
    def duration(self) -> float:
        """Clock seconds each robot runs: settle plus the measured window (a behaviour
        run: ``run_duration``, 120 s by default)."""
        if not self.consensus:
            return BEHAVIOUR_DURATION if self.run_duration is None else self.run_duration
        return self.settle + self.measured


@functools.lru_cache(maxsize=8)
def _starts(path: str, robots: int, seed: int) -> list[tuple[float, float]]:
    """Seeded start positions of ``robots`` robots in the arena file ``path``."""
    from marabunta.arena import load_arena

    return load_arena(path).place(robots, seed)


def _split(items: list[int], parts: int) -> list[list[int]]:
    """``items`` in ``parts`` contiguous blocks whose sizes differ by at most one."""
    parts = max(1, parts)
    q, r = divmod(len(items), parts)
    out, i = [], 0
    for p in range(parts):
        size = q + (p < r)
        out.append(items[i : i + size])
        i += size
    return out


def initial_pose(spec: SwarmSpec, rid: int) -> tuple[float, float, float]:
    """Robot ``rid``'s seeded start (x, y in m; heading in degrees) for an eBot swarm.

    The robots start inside the middle of the emulated arena (2·arena wide) so its
    walls are seen but never reached in a run.  With ``start="aligned"`` every heading is
    the leader's initial heading (0); the positions are drawn the same either way."""
    rng = random.Random(spec.seed * 1000 + rid)
    margin = spec.arena / 2
    x = margin + rng.uniform(0.0, spec.arena)
    y = margin + rng.uniform(0.0, spec.arena)
    heading = rng.uniform(-180.0, 180.0)
    starts = spec.starts()
    if starts is not None:  # in the arena's free area instead
        x, y = starts[rid]
    return x, y, ALIGNED_HEADING if spec.start == "aligned" else heading


def start_near_origin(spec: SwarmSpec, rid: int) -> tuple[float, float]:
    """Robot ``rid``'s seeded start (x, y in m) of a behaviour run on the sim body: close
    together around the origin (:data:`START_SPACING`)."""
    rng = random.Random(spec.seed * 1000 + rid + 7_000_000)
    half = 0.5 * START_SPACING * math.sqrt(spec.robots)
    return rng.uniform(-half, half), rng.uniform(-half, half)


def pty_link(out: Path, rid: int) -> Path:
    """Where the launcher links robot ``rid``'s emulated eBot."""
    return Path(out).resolve() / "ptys" / f"ebot-{rid}"


def robot_config(spec: SwarmSpec, rid: int) -> dict[str, Any]:
    """The YAML mapping of robot ``rid`` of a mock swarm."""
    settings = dict(spec.comms_settings)
    if spec.backend == "udp":
        host = spec.host_of(rid)
        settings.setdefault("groups", spec.group_mode)
        if host.interface != "127.0.0.1" or "interface" not in settings:
            settings["interface"] = host.interface
    comms = {"backend": spec.backend, "settings": settings}
    seed = spec.seed * 1000 + rid
    if spec.body == "ebot":
        x, y, heading = initial_pose(spec, rid)
        ebot = {
            "port": str(pty_link(spec.out, rid)),
            "x": x,
            "y": y,
            "heading": heading,
            # a stall of this busy machine is not a dropped link: at least 0.5 s of real time
            "stale_timeout": max(1.0, 0.5 * spec.speedup),
        }
        body = {"backend": "ebot", "settings": {**ebot, **spec.body_settings}}
    else:
        sim: dict[str, Any] = {"seed": seed}
        if spec.start == "aligned":
            sim["heading"] = ALIGNED_HEADING
        if spec.arena_file is not None:  # in the arena's free area
            x, y, heading = initial_pose(spec, rid)
            sim.update(arena=str(Path(spec.arena_file).resolve()), x=x, y=y)
            sim.setdefault("heading", heading)
        elif not spec.consensus:
            sim["x"], sim["y"] = start_near_origin(spec, rid)
        body = {"backend": "sim", "settings": {**sim, **spec.body_settings}}
    extra: dict[str, Any] = {}
    if not spec.consensus:
        extra["behaviour"] = {"name": spec.behaviour, "settings": spec.behaviour_settings}
    return {
        "robot": {"id": rid, "role": "leader" if rid == 0 and spec.consensus else "follower"},
        "swarm": {"size": spec.robots, "key_file": "../swarm.key"},
        "leader": spec.leader_section(),
        "control": {"period": spec.period, "cruise_speed": spec.cruise_speed},
        "network": _network(spec),
        "comms": comms,
        "body": body,
        # the robots' own network only: what the consensus and the clock offsets use.
        # No fsync: every tick's lines still reach the kernel at once (they survive kill -9
        # of a robot, a worker or the launcher), but a laptop's power loss ends the run
        # anyway, and hundreds of robots syncing once a second on one disk block the
        # workers' writes (bench/bench_capacity.py shows the lateness it costs).  A
        # robot's service keeps them.
        "log": {"dir": "../logs", "rx": "neighbours", "fsync_interval": 0, **spec.log_settings},
        **extra,
    }


def _network(spec: SwarmSpec) -> dict[str, Any]:
    """The ``network`` section of every robot (``k: adaptive`` with the body's ω0)."""
    net: dict[str, Any] = {"kind": "ring", "k": spec.k, "ttl": spec.ttl}
    if spec.k == ADAPTIVE:  # robot 0 leads: its track, heard by all, is their estimate
        net["omega0"] = OMEGA0[spec.body]
        net["adaptive"] = {"leader": 0}
    return net


class Swarm:
    """Start, watch and stop the robot processes of one mock-swarm run."""

    #: stop every process as soon as one fails (a swarm across hosts: a lost host ends it)
    fail_fast: ClassVar[bool] = False

    def __init__(self, spec: SwarmSpec) -> None:
        spec.check()
        self.spec = spec
        self.out = Path(spec.out)
        self.run_id = spec.run_id or time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
        #: processes by key: the robot id (one process per robot) or the worker index
        self.procs: dict[int, subprocess.Popen[bytes]] = {}
        #: robot ids each process hosts, and its stderr file
        self.members: dict[int, list[int]] = {}
        self.proc_hosts: dict[int, Host] = {}  # the host each process runs on
        self.stderr_paths: dict[int, Path] = {}
        self.start_at = math.nan
        self.config_paths: dict[int, Path] = {}
        self.firmware: Any = None  # the FirmwareHost serving the emulated eBots (body ebot)
        #: per robot, the emulated eBot's true collisions and least clearance (with an arena)
        self.body_truth: dict[int, dict[str, Any]] = {}
        self.radios: Any = None  # the XBee emulator of an xbee run
        self.verdict: Any = None  # the run's validity.Verdict, once run_swarm has judged it
        self.orders_sent: list[dict[str, Any]] = []  # the lab's operator commands, as sent

    @property
    def log_dir(self) -> Path:
        return self.out / "logs" / self.run_id

    def prepare(self) -> None:
        """Write the key and every robot's config; validate each config as a robot would."""
        spec = self.spec
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / "configs").mkdir(exist_ok=True)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        keys.generate_key(self.out / "swarm.key", overwrite=True)
        # the lab's command key too, so that each config also serves (marabunta serve)
        lab = labkey.generate_lab_key(self.out / "lab.key", overwrite=True)
        if spec.backend == "udp":
            rng = random.Random(os.getpid() ^ time.time_ns())
            spec.comms_settings.setdefault("port", rng.randrange(20000, 60000))
            # per-sender groups need room for every id after the base address
            group = (
                f"239.{rng.randrange(1, 255)}.{rng.randrange(0, 252)}.0"
                if spec.group_mode == "per_sender"
                else f"239.255.{rng.randrange(1, 255)}.{rng.randrange(1, 255)}"
            )
            spec.comms_settings.setdefault("group", group)
        elif spec.backend == "xbee" and self.radios is None:
            self._start_radios()
        for rid in range(spec.robots):
            path = self.out / "configs" / f"robot-{rid}.yaml"
            cfg = robot_config(spec, rid)
            cfg["swarm"]["lab_public_key"] = lab.public_text
            if self.radios is not None:
                cfg["comms"]["settings"].setdefault("port", self.radios.path(rid))
            config_mod.dump(cfg, path)
            config_mod.load(path)  # fail here, with the file named, not in 11 processes
            self.config_paths[rid] = path

    def _start_radios(self) -> None:
        """Host one emulated XBee module per robot, on the swarm's clock."""
        from marabunta.emulators.xbee import ChannelConfig, ModuleConfig, XBeeEmulator

        spec = self.spec
        unknown = set(spec.radio) - _MODULE_KEYS - _CHANNEL_KEYS
        if unknown:
            raise UsageError(f"unknown radio setting(s): {', '.join(sorted(unknown))}")
        module = ModuleConfig(
            **{"baud": XBEE_BAUD, **{k: v for k, v in spec.radio.items() if k in _MODULE_KEYS}}
        )
        channel = ChannelConfig(
            time_scale=spec.speedup,
            **{"seed": spec.seed, **{k: v for k, v in spec.radio.items() if k in _CHANNEL_KEYS}},
        )
        settings = spec.comms_settings
        settings.setdefault("baud", module.baud)
        settings.setdefault("api_mode", module.api_mode)
        settings.setdefault("protocol", module.protocol)
        settings.setdefault("swarm_size", spec.robots)
        settings.setdefault("send_rate", 1.0 / spec.period)  # on the swarm's clock, as the links
        self.radios = XBeeEmulator(
            spec.robots, module, channel, directory=self.out / "radio"
        ).start()

    def close(self) -> None:
        """Stop the emulated hardware (after the robots have closed their ports)."""
        self._stop_firmware()
        if self.radios is not None:
            self.radios.stop()
            self.radios = None

    def radio_report(self) -> dict[str, Any]:
        """Counters of every emulated module and the channel's air time."""
        radios = self.radios
        if radios is None:
            return {}
        modules = {str(i): radios.stats(i) for i in range(len(radios.modules))}
        protocol = radios.modules[0].config.protocol if radios.modules else "digimesh"
        return {
            "modules": modules,
            "air_time_s": radios.air_time_used(protocol),
            "transmissions": radios.air_stats["transmissions"],
            "config": dataclasses.asdict(radios.modules[0].config) if radios.modules else {},
            "channel": dataclasses.asdict(radios.channel),
        }

    def start(self, ready_timeout: float = 120.0) -> None:
        """Start every robot process, wait until all are ready, then give them one clock origin.

        Each robot prints ``ready`` once it has imported everything and read its
        config, then reads the origin (unix time) from stdin; so a slow start of
        some processes (a loaded machine) never shortens anyone's run.
        """
        spec = self.spec
        if not self.config_paths:
            self.prepare()
        if spec.body == "ebot":
            self._start_firmware()
        common = ["--run-id", self.run_id, "--duration", repr(spec.duration)]
        common += ["--speedup", repr(spec.speedup), "--start-from-stdin"]
        for w, (host, rids) in enumerate(spec.placement()):
            if spec.workers_on(host) == 0:  # the robot service's own command
                key, name = rids[0], f"robot-{rids[0]}"
                cmd = [sys.executable, "-m", "marabunta", "run"]
                cmd += ["--config", str(self.config_paths[key])]
            else:
                key, name = w, f"worker-{w}"
                cmd = [sys.executable, "-m", "marabunta.lab.swarm.worker"]
                for rid in rids:
                    cmd += ["--config", str(self.config_paths[rid])]
            self.members[key] = rids
            self.proc_hosts[key] = host
            self.stderr_paths[key] = self.log_dir / f"{name}.stderr"
            argv = host.command([*cmd, *common], out=self.out, run_id=self.run_id, name=name)
            with open(self.stderr_paths[key], "wb") as err:
                self.procs[key] = subprocess.Popen(
                    argv,
                    stdout=subprocess.PIPE,
                    stderr=err,
                    stdin=subprocess.PIPE,
                )
        end = time.time() + ready_timeout
        for key, proc in self.procs.items():
            assert proc.stdout is not None
            ready, _, _ = select.select([proc.stdout], [], [], max(0.0, end - time.time()))
            line = proc.stdout.readline() if ready else b""
            if line.strip() != b"ready":
                self.terminate()
                raise SwarmError(f"{self._name(key)} did not start: {self._stderr_tail(key)}")
        # a moment for every process to open its robots' buses, bodies and logs (an eBot
        # needs its handshake, 0.6 s of clock time, and 1 s of stationary gyro samples; a
        # radio answers about ten AT queries first)
        most = max(len(r) for r in self.members.values())
        lead = 0.5 if spec.body == "sim" else 1.0 + 3.0 / spec.speedup
        if spec.backend == "xbee":
            lead = max(lead, 2.0 + 0.1 * spec.robots)
        self.start_at = time.time() + lead + 0.01 * most
        for proc in self.procs.values():
            assert proc.stdin is not None
            proc.stdin.write(f"{self.start_at!r}\n".encode())
            proc.stdin.close()
        log.info("started %d robots, run %s, origin %.3f", spec.robots, self.run_id, self.start_at)

    def _start_firmware(self) -> None:
        """One emulated eBot per robot on its own pty, served from a thread of this process."""
        from marabunta.emulators.ebot import FirmwareHost, FirmwareOptions
        from marabunta.runtime.clock import Clock

        spec = self.spec
        host = FirmwareHost(clock=Clock(spec.speedup))
        settings = spec.body_settings
        for rid in self.config_paths:
            x, y, heading = initial_pose(spec, rid)
            link = pty_link(self.out, rid)
            link.parent.mkdir(parents=True, exist_ok=True)
            opts = FirmwareOptions(
                x=x,
                y=y,
                heading=heading,
                seed=spec.seed * 1000 + rid,
                robot_id=rid,
                arena_width=2 * spec.arena,
                arena_height=2 * spec.arena,
                arena="" if spec.arena_file is None else str(Path(spec.arena_file).resolve()),
                wheel_base=settings.get("wheel_base", FirmwareOptions.wheel_base),
                top_speed=settings.get("top_speed", FirmwareOptions.top_speed),
            )
            host.add(opts, link)
        self.firmware = host.start()

    def _stop_firmware(self) -> None:
        if self.firmware is not None:
            for bot in self.firmware.robots:  # the true collisions and clearance, kept
                if stats := bot.arena_stats():
                    self.body_truth[bot.o.robot_id] = stats
            self.firmware.stop()
            self.firmware = None

    def _name(self, key: int) -> str:
        rids = self.members.get(key, [key])
        if self.stderr_paths.get(key, Path()).name.startswith("worker"):
            return f"worker {key} (robots {rids[0]}..{rids[-1]})"
        return f"robot {key}"

    def _stderr_tail(self, key: int) -> str:
        path = self.stderr_paths.get(key, self.log_dir / f"robot-{key}.stderr")
        text = path.read_text(errors="replace") if path.exists() else ""
        return text.strip()[-600:] or "(no output)"

    def elapsed(self) -> float:
        """Clock seconds since the common origin (negative before it)."""
        return (time.time() - self.start_at) * self.spec.speedup

    def running(self) -> int:
        """Robots whose process is still running."""
        return sum(
            len(self.members.get(key, [key])) for key, p in self.procs.items() if p.poll() is None
        )

    def wait(
        self,
        progress: Callable[[float, int], None] | None = None,
        poll: float = 0.25,
        expect_dead: Collection[int] = (),
    ) -> None:
        """Wait for every robot to finish; ``progress(fraction, running)`` is called meanwhile.

        A process that exits non-zero is an error unless every robot it hosts is in
        ``expect_dead``.  So is one that exits 0 before the run's duration: robots
        stopped from outside (SIGINT or SIGTERM end a robot cleanly, with status 0) leave
        logs shorter than the measured window, which is not a finished run.
        """
        deadline = (
            time.time()
            + self.spec.duration / self.spec.speedup
            + 30.0
            + 0.5 * len(self.procs)
            + 0.05 * self.spec.robots  # closing: every robot's last segment is compressed
        )
        ended: dict[int, float] = {}  # clock s from the origin at which each was seen done

        def expected(key: int) -> bool:
            return set(self.members.get(key, [key])) <= set(expect_dead)

        while True:
            now = self.elapsed()
            for key, p in self.procs.items():
                if key not in ended and p.poll() is not None:
                    ended[key] = now
                    if self.fail_fast and p.returncode != 0 and not expected(key):
                        self.terminate()
                        raise SwarmError(
                            f"{self._name(key)} failed (exit {p.returncode}); stopped the "
                            f"others: {self._stderr_tail(key)}"
                        )
            if len(ended) == len(self.procs):
                break
            if progress is not None:
                progress(min(1.0, max(0.0, now / self.spec.duration)), self.running())
            if time.time() > deadline:
                self.terminate()
                raise SwarmError("robots did not finish in time; terminated them")
            time.sleep(poll)
        self._stop_firmware()
        if progress is not None:
            progress(1.0, 0)
        failed = {
            key: p.returncode
            for key, p in self.procs.items()
            if p.returncode != 0 and not expected(key)
        }
        if failed:
            key, code = next(iter(failed.items()))
            raise SwarmError(
                f"{len(failed)} process(es) failed ({self._name(key)} exit {code}): "
                f"{self._stderr_tail(key)}"
            )
        # a robot ends at the origin + duration (clock time), and is seen done after that;
        # one seen done more than a control period earlier was stopped
        cut = self.spec.duration - self.spec.period
        early = {key: t for key, t in ended.items() if t < cut and not expected(key)}
        if early:
            key, t = min(early.items(), key=lambda kv: kv[1])
            raise SwarmError(
                f"{len(early)} process(es) ended before the run's end ({self._name(key)} "
                f"exited 0 at {max(0.0, t):.1f} s of {self.spec.duration:g} s: stopped from "
                "outside?); the run is incomplete"
            )

    def terminate(self, grace: float = 5.0) -> None:
        """SIGTERM every robot (they stop cleanly), then SIGKILL stragglers."""
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        end = time.time() + grace
        for p in self.procs.values():
            try:
                p.wait(max(0.0, end - time.time()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        self._stop_firmware()

    def collect(self) -> None:
        """Bring every robot's log into :attr:`log_dir` (here they are written there)."""

    def write_manifest(self) -> Path:
        """``run.json`` beside the logs: the run's parameters and its measured window."""
        t0, t1 = self.window()
        spec = self.spec
        manifest = {
            "run_id": self.run_id,
            "kind": "mock-swarm",
            "robots": spec.robots,
            "k": spec.k,
            "frequency_hz": spec.frequency,
            "periods": spec.periods,
            **({} if spec.schedule is None else {"schedule": [list(s) for s in spec.schedule]}),
            "settle": spec.settle,
            "speedup": spec.speedup,
            "period": spec.period,
            "seed": spec.seed,
            "body": spec.body,
            "start": spec.start,
            "behaviour": spec.behaviour,
            "behaviour_settings": spec.behaviour_settings,
            "duration": spec.duration,
            "processes": {str(k): v for k, v in self.members.items()},
            "comms": spec.backend,
            "clock_origin_wall": self.start_at,
            "window": {"t_start": t0, "t_end": t1},
            **({"orders": self.orders_sent} if spec.orders else {}),
        }
        if spec.arena_file is not None:
            manifest["arena"] = str(Path(spec.arena_file).resolve())
        if self.body_truth:
            manifest["body_truth"] = {str(k): v for k, v in sorted(self.body_truth.items())}
        path = self.log_dir / "run.json"
        path.write_text(json.dumps(manifest, indent=2) + "\n")
        if self.radios is not None:
            report = self.radio_report()
            (self.log_dir / "radio.json").write_text(json.dumps(report, indent=2) + "\n")
        return path

    def late_starts(self, run: Any) -> dict[int, float]:
        """Robots whose first tick came well after the measured window began (by more
        than :data:`LATE_TICKS` control periods and :data:`LATE_REAL` s of real time),
        each with its clock s after the origin (:func:`validity.late_starts`).

        Robots tick from the origin once ready, so only a process that needed longer than
        the lead plus the settle to open its parts (or was stopped meanwhile) is here.
        """
        from marabunta.lab.analysis.validity import late_starts

        t0, _ = self.window()
        return {rid: t - self.start_at for rid, t in late_starts(run, t0).items()}

    def check_starts(self, run: Any) -> None:
        """SwarmError if a robot began inside the measured window (:meth:`late_starts`):
        its start transient would be measured as its response to the leader."""
        late = self.late_starts(run)
        if late:
            rid, lag = max(late.items(), key=lambda kv: kv[1])
            raise SwarmError(
                f"{len(late)} robot(s) began inside the measured window (robot {rid} at "
                f"{lag:.1f} s of clock time; the settle is {self.spec.settle:g} s): their "
                f"start transient would bias the response; logs kept in {self.log_dir}"
            )

    def window(self) -> tuple[float, float]:
        """The measured window on the logs' (accelerated) wall clock (a behaviour run: all
        of it)."""
        if not self.spec.consensus:
            return self.start_at, self.start_at + self.spec.duration
        t0 = self.start_at + self.spec.settle
        return t0, t0 + self.spec.measured


def make_swarm(spec: SwarmSpec) -> Swarm:
    """The launcher for ``spec``: a :class:`~marabunta.lab.swarm.hosts.HostsSwarm` when a
    host is reached over ssh."""
    if any(h.remote for h in spec.hosts):
        from marabunta.lab.swarm.hosts import HostsSwarm

        return HostsSwarm(spec)
    return Swarm(spec)


def run_swarm(
    spec: SwarmSpec,
    progress: Callable[[float, int], None] | None = None,
    on_start: Callable[[Swarm], None] | None = None,
) -> tuple[Swarm, Any, Any]:
    """Run a whole mock swarm and return (swarm, run data, response).

    ``on_start(swarm)`` is called once the robots have their clock origin (``marabunta
    swarm --watch`` opens the page there: it needs the origin, the run id and the key).

    ``swarm.verdict`` is the run's :func:`~marabunta.lab.analysis.validity.judge`: a run
    that did not hold its clock (or began inside its window) is measured anyway, and
    the verdict names its problems.
    """
    from marabunta.lab.analysis.experiment import load_run, response
    from marabunta.lab.analysis.validity import judge_run_dir
    from marabunta.lab.swarm.orders import send_orders

    swarm = make_swarm(spec)
    try:
        swarm.prepare()
        swarm.start()
        with send_orders(swarm):  # the lab's operator commands, at their times
            try:
                if on_start is not None:
                    on_start(swarm)
                swarm.wait(progress)
            except BaseException:
                swarm.terminate()
                raise
        swarm.collect()
        t0, t1 = swarm.window()
        swarm.write_manifest()
    finally:
        swarm.close()
    run = load_run(swarm.log_dir)
    swarm.verdict = judge_run_dir(run, t0, t1, swarm.log_dir)
    # H_i and H² are the consensus run's response to its leader; other behaviours have none
    return swarm, run, response(run, t0, t1) if spec.consensus else None


AUTO_LADDER = (100.0, 50.0, 20.0, 10.0, 5.0, 2.0, 1.0)
"""Speed-ups ``--speedup auto`` tries, fastest first."""

AUTO_CEILING = {"sim": 50.0, "ebot": 20.0, "xbee": 20.0}
"""The fastest speed-up ``auto`` tries for a body or comms backend (the lower one applies):
an eBot's firmware and PID and an XBee radio's library cost a robot far more CPU a tick."""

PROBE_REAL = 3.0
"""Real seconds a probe of ``--speedup auto`` runs the swarm (its lead and start-up aside)."""


@dataclass
class Attempt:
    """One run ``--speedup auto`` made: a short probe or the measurement itself."""

    speedup: float
    kind: Literal["probe", "run"]
    valid: bool
    problems: list[str]

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def auto_ladder(spec: SwarmSpec) -> list[float]:
    """The speed-ups ``auto`` may use for ``spec``'s body and comms, fastest first."""
    top = min(AUTO_CEILING.get(spec.body, 50.0), AUTO_CEILING.get(spec.backend, 50.0))
    return [s for s in AUTO_LADDER if s <= top]


def probe_spec(spec: SwarmSpec, speedup: float, out: Path) -> SwarmSpec:
    """A short run of the same swarm (robots, k, body, comms, ΔT) at ``speedup`` into
    ``out``: :data:`PROBE_REAL` s of real time, a fifth of it settling."""
    duration = PROBE_REAL * speedup
    settle = min(spec.settle, 0.2 * duration)
    frequency = spec.frequency if spec.schedule is None else max(f for f, _ in spec.schedule)
    return dataclasses.replace(
        spec,
        schedule=None,
        frequency=frequency,
        out=out,
        speedup=speedup,
        settle=settle,
        periods=(duration - settle) * frequency,
        run_duration=None if spec.consensus else duration,
        run_id="",
        comms_settings=dict(spec.comms_settings),
        orders=(),  # a probe measures the pace only
    )


def run_swarm_auto(
    spec: SwarmSpec,
    progress: Callable[[float, int], None] | None = None,
    say: Callable[[str], None] | None = None,
    ladder: Sequence[float] | None = None,
) -> tuple[Swarm, Any, Any, list[Attempt]]:
    """:func:`run_swarm` at the fastest speed-up of ``ladder`` this machine holds.

    Short probes (:func:`probe_spec`) from the fastest speed-up down find the first
    whose run is valid; the measurement runs there, and if it is not valid either it
    backs off down the ladder and reruns.  Returns the last run (valid, unless even
    the slowest speed-up was not) and every attempt.  ``spec.speedup`` is ignored.
    The probes run in a temporary folder (their verdicts are in the attempts); a
    measurement that was not valid keeps its logs in ``spec.out``, where ``marabunta
    analyse`` names it and leaves it out of the fit.
    """
    import tempfile

    steps = list(ladder if ladder is not None else auto_ladder(spec))
    attempts: list[Attempt] = []

    def note(a: Attempt) -> None:
        attempts.append(a)
        if say is not None:
            state = "valid" if a.valid else "not valid: " + "; ".join(a.problems)
            say(f"speedup auto: {a.kind} at x{a.speedup:g}: {state}")

    i = 0
    while i < len(steps) - 1:  # the slowest step needs no probe: it is the last resort
        with tempfile.TemporaryDirectory(prefix="marabunta-probe-") as tmp:
            try:
                swarm, _run, _resp = run_swarm(probe_spec(spec, steps[i], Path(tmp)))
                ok, problems = swarm.verdict.valid, list(swarm.verdict.problems)
            except SwarmError as err:
                ok, problems = False, [f"the probe failed: {err}"]
        note(Attempt(steps[i], "probe", ok, problems))
        if ok:
            break
        i += 1
    while True:
        full = dataclasses.replace(spec, speedup=steps[i], comms_settings=dict(spec.comms_settings))
        swarm, run, resp = run_swarm(full, progress)
        note(Attempt(steps[i], "run", swarm.verdict.valid, list(swarm.verdict.problems)))
        if swarm.verdict.valid or i == len(steps) - 1:
            return swarm, run, resp, attempts
        i += 1
