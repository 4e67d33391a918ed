"""One robot's YAML configuration, loaded into typed objects and validated in one place.

Example (``marabunta/examples/follower.yaml`` ships a commented one)::

    robot:   {id: 3, role: follower}          # role: follower | leader
    swarm:   {size: 11, key_file: swarm.key}  # robot ids 0..size-1 (or swarm.ids)
    leader:  {frequency: 0.04, initial_heading: 0}   # Hz, degrees; required for the leader
             # or {schedule: [{frequency: 0.02, duration: 50}, ...], schedule_end: repeat}
    control: {period: 0.1, cruise_speed: 0.05}       # ΔT (s), m/s
    network: {kind: ring, k: 2, ttl: 1.5}            # ring | all | explicit (+ neighbours)
                                                     # clock_window: 1.0 (s, frame timestamps)
    comms:   {backend: udp, settings: {}}
    body:    {backend: sim, settings: {}}
    behaviour: {name: marching, settings: {}}  # default: heading_consensus, or
                                               # leader_rotation for the leader
    log:     {dir: logs}                      # default: $LOGS_DIRECTORY (systemd), else logs

Every error is a :class:`~marabunta.errors.ConfigError` naming the file, the
key path and what was expected, e.g.
``robot3.yaml: network.k: must be an even integer from 2 to 10, got 3``.
Unknown keys are errors.  Relative paths are relative to the config file.  A section
left out gets its defaults; one written as ``null`` (``control:`` with nothing under it)
is an error, as for any mapping, except ``leader``, where null means no leader section.

The file itself is untrusted input: it is read with a size bound and only if it
is a regular file (:mod:`marabunta.files`), must be UTF-8, and is parsed by a
YAML loader with depth, alias-expansion and duplicate-key limits
(:mod:`marabunta.yamlsafe`).  Every number has a range: a value that validates
must also run (no hang from a microscopic step, no crash from a huge one, no start-up
wait of days).  What the config names is untrusted too: a backend's files are read the
same way (the eBot's ``gains_file``), a symbolic-link loop as ``swarm.key_file`` or
``log.dir`` is an error naming the key, and rules over the whole swarm (per-sender UDP
groups of every robot id) are checked here, so ``check`` refuses what ``run`` would.
"""

from __future__ import annotations

import copy
import dataclasses
import errno
import functools
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, TypeVar

import yaml

from marabunta import defaults, files, schema, yamlsafe
from marabunta.comms.freshness import DEFAULT_WINDOW
from marabunta.errors import ConfigError, UserError
from marabunta.plugins import BackendOptions
from marabunta.schema import Invalid

if TYPE_CHECKING:
    from marabunta.behaviour.context import BehaviourContext
    from marabunta.behaviour.leader import LeaderSchedule
    from marabunta.logs.segments import SegmentPolicy


@dataclass(frozen=True)
class RobotSection:
    id: int
    role: Literal["follower", "leader"] = "follower"

    def check(self) -> None:
        if not 0 <= self.id <= 0xFFFF:
            raise Invalid("id", f"must be an integer from 0 to 65535, got {self.id}")


@dataclass(frozen=True)
class SwarmSection:
    size: int = defaults.SWARM_SIZE
    ids: list[int] | None = None  # default: 0 .. size-1
    key_file: str = "swarm.key"
    # the lab's command key, public half (the base64 line of lab.pub); `serve` needs it
    lab_public_key: str | None = None

    def check(self) -> None:
        if self.lab_public_key is not None:
            from marabunta.comms.labkey import parse_public_key

            try:
                parse_public_key(self.lab_public_key)
            except ValueError as err:
                raise Invalid("lab_public_key", str(err)) from None
        if self.ids is None:
            if not 2 <= self.size <= 0xFFFF:
                raise Invalid("size", f"must be an integer from 2 to 65535, got {self.size}")
            return
        if len(set(self.ids)) != len(self.ids):
            raise Invalid("ids", "must not repeat a robot id")
        if len(self.ids) < 2:
            raise Invalid("ids", f"must list at least 2 robots, got {len(self.ids)}")
        for i, rid in enumerate(self.ids):
            if not 0 <= rid <= 0xFFFF:
                raise Invalid(f"ids[{i}]", f"must be an integer from 0 to 65535, got {rid}")

    @property
    def robot_ids(self) -> list[int]:
        return sorted(self.ids) if self.ids is not None else list(range(self.size))


@dataclass(frozen=True)
class ScheduleStep:
    frequency: float  # Hz
    duration: float  # s

    def check(self) -> None:
        if not 0 < self.frequency <= 10:
            raise Invalid("frequency", f"must be a number of Hz in (0, 10], got {self.frequency}")
        if not 0 < self.duration <= MAX_STEP_SECONDS:
            raise Invalid(
                "duration",
                f"must be a number of seconds in (0, {MAX_STEP_SECONDS:g}], got {self.duration}",
            )


MAX_STEP_SECONDS = 1e7
"""Longest step of a leader schedule (s): about four months."""
MAX_SCHEDULE_STEPS = 10_000


@dataclass(frozen=True)
class LeaderSection:
    """``frequency`` (one pace for ever) or ``schedule`` (steps of a piecewise-constant
    pace, docs/schedule.md), never both; ``schedule_end`` only with a schedule."""

    frequency: float | None = None  # Hz
    initial_heading: float = 0.0  # degrees
    schedule: list[ScheduleStep] | None = None
    # after the last step: start again from the first ("repeat", the default) or stay
    # at the last step's frequency ("hold")
    schedule_end: Literal["repeat", "hold"] | None = None

    def check(self) -> None:
        if self.schedule is None:
            if self.frequency is None:
                raise Invalid("frequency", "is required (Hz), or give leader.schedule")
            if self.schedule_end is not None:
                raise Invalid("schedule_end", "is only allowed with leader.schedule")
        else:
            if self.frequency is not None:
                raise Invalid(
                    "frequency",
                    "must be left out when leader.schedule is given (the schedule's first "
                    "step sets the starting pace)",
                )
            if not 1 <= len(self.schedule) <= MAX_SCHEDULE_STEPS:
                raise Invalid(
                    "schedule",
                    f"must list 1 to {MAX_SCHEDULE_STEPS} steps "
                    f"({{frequency: HZ, duration: S}}), got {len(self.schedule)}",
                )
        if self.frequency is not None and not 0 <= self.frequency <= 10:
            raise Invalid("frequency", f"must be a number of Hz from 0 to 10, got {self.frequency}")
        if not -360 <= self.initial_heading <= 360:
            raise Invalid(
                "initial_heading", f"must be degrees from -360 to 360, got {self.initial_heading}"
            )

    @property
    def start_frequency(self) -> float:
        """The pace at t = 0: ``frequency``, or the schedule's first step's."""
        if self.schedule is not None:
            return self.schedule[0].frequency
        assert self.frequency is not None  # check() requires one of the two
        return self.frequency

    def leader_schedule(self) -> LeaderSchedule | None:
        """The schedule as the leader behaviour runs it; None for a constant ``frequency``."""
        if self.schedule is None:
            return None
        from marabunta.behaviour.leader import LeaderSchedule

        steps = tuple((s.frequency, s.duration) for s in self.schedule)
        return LeaderSchedule(steps, self.schedule_end or "repeat")


@dataclass(frozen=True)
class ControlSection:
    period: float = defaults.PERIOD  # ΔT (s)
    cruise_speed: float = defaults.CRUISE_SPEED  # m/s

    def check(self) -> None:
        if not 0.001 <= self.period <= 10:
            raise Invalid(
                "period", f"must be a number of seconds from 0.001 to 10, got {self.period}"
            )
        if not 0 <= self.cruise_speed <= 5:
            raise Invalid(
                "cruise_speed", f"must be a speed from 0 to 5 m/s, got {self.cruise_speed}"
            )


@dataclass(frozen=True)
class AdaptiveSection:
    """``network.adaptive``: how a ``k: adaptive`` follower estimates and switches
    (:mod:`marabunta.behaviour.adaptive`, docs/adaptive.md)."""

    window: float = 8.0  # s of observed headings the frequency is fitted over
    margin: float = 0.1  # relative widening of the current degree's band (hysteresis)
    hold: float = 2.0  # s the estimate must stay outside the widened band before a switch
    dwell: float = 20.0  # s after a switch before the next one (the rewired ring settles)
    k0: int | None = None  # the degree before the first estimate (default: the densest)
    metric: Literal["lti", "phase"] = "phase"  # what k* maximises (as network.auto_metric)
    # rad/s the robots turn at most: a faster change of a heading heard is a jump of its
    # estimate, left out of the fit (None: the body's own limit, runtime/rewire.py)
    max_rate: float | None = None
    # the leader's id: its own track, when heard, is the estimate (None: the fastest track)
    leader: int | None = None

    def check(self) -> None:
        if not 0.5 <= self.window <= 3600:
            raise Invalid(
                "window", f"must be a number of seconds from 0.5 to 3600, got {self.window}"
            )
        if not 0 <= self.margin <= 1:
            raise Invalid("margin", f"must be a number from 0 to 1, got {self.margin}")
        if not 0 <= self.hold <= 3600:
            raise Invalid("hold", f"must be a number of seconds from 0 to 3600, got {self.hold}")
        if not 0 <= self.dwell <= 3600:
            raise Invalid("dwell", f"must be a number of seconds from 0 to 3600, got {self.dwell}")
        if self.max_rate is not None and not 0 < self.max_rate <= 1000:
            raise Invalid("max_rate", f"must be a rate in (0, 1000] rad/s, got {self.max_rate}")


@dataclass(frozen=True)
class NetworkSection:
    kind: Literal["ring", "all", "explicit"] = "ring"
    k: int | Literal["auto", "adaptive"] = defaults.RING_K
    neighbours: list[int] | None = None
    ttl: float = defaults.TTL  # s without news before a neighbour leaves the consensus
    omega0: float | None = None  # the agents' response rate (rad/s), for k: auto
    # what k: auto maximises: the paper's linear H² ("lti") or the predicted heading
    # metric Σ cos²(lag) of the nonlinear protocol ("phase"; docs/experiment-vs-theory.md)
    auto_metric: Literal["lti", "phase"] = "lti"
    # s a frame's timestamp may differ from our clock (robots synced by NTP/chrony;
    # docs/wire-format.md, "Freshness")
    clock_window: float = DEFAULT_WINDOW
    # k: adaptive: the online estimator and its hysteresis
    adaptive: AdaptiveSection = field(default_factory=AdaptiveSection)

    def check(self) -> None:
        if not 0 < self.ttl <= 3600:
            raise Invalid("ttl", f"must be a positive number of seconds, got {self.ttl}")
        if not 0.001 <= self.clock_window <= 86400:
            raise Invalid(
                "clock_window",
                f"must be a number of seconds from 0.001 to 86400, got {self.clock_window}",
            )
        if self.omega0 is not None and not 0 < self.omega0 <= 1000:
            raise Invalid("omega0", f"must be a number of rad/s in (0, 1000], got {self.omega0}")


@dataclass(frozen=True)
class BackendSection:
    backend: str
    settings: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class BehaviourSection:
    """``behaviour``: which behaviour runs (docs/behaviours.md) and its settings; no name:
    ``heading_consensus`` for a follower, ``leader_rotation`` for the leader."""

    name: str | None = None
    settings: dict[str, Any] = field(default_factory=dict)


def _comms_default() -> BackendSection:
    return BackendSection("udp")


def _body_default() -> BackendSection:
    return BackendSection("sim")


LOGS_ENV = "LOGS_DIRECTORY"
"""Set by systemd from the unit's ``LogsDirectory=``; the default ``log.dir`` when present."""


@dataclass(frozen=True)
class LogSection:
    # None: $LOGS_DIRECTORY (the unit's LogsDirectory, writable under ProtectSystem=strict)
    # when systemd sets it, else "logs" beside the config file
    dir: str | None = None
    # s between fsyncs (0 = never); flushes happen every tick
    fsync_interval: float = defaults.FSYNC_INTERVAL
    # rx records for every accepted frame ("all": clock offsets between every pair of
    # robots) or only for the configured neighbours' frames (smaller logs in big swarms)
    rx: Literal["all", "neighbours"] = "all"
    # one rx record per frame ("frames") or one summary per sender every rx_interval s
    # ("summary": a tenth of the bytes, still all the analysis and clock offsets need)
    rx_records: Literal["summary", "frames"] = "summary"
    rx_interval: float = 2.0
    # rotation, gzip of closed segments and the retention bound (docs/log-format.md):
    # this robot's logs under log.dir, every run, stay below max_mb + 3 * segment_mb
    segment_mb: float = 16.0
    segment_hours: float = 1.0  # 0 = rotate by size only
    compress: bool = True
    max_mb: float = 1024.0
    max_segments: int = 5000

    def check(self) -> None:
        if not 0 <= self.fsync_interval <= 3600:
            raise Invalid(
                "fsync_interval", f"must be seconds from 0 to 3600, got {self.fsync_interval}"
            )
        if self.dir is not None and not self.dir:
            raise Invalid("dir", "must name a folder (or be left out: the service's logs folder)")
        if not 0.01 <= self.rx_interval <= 3600:
            raise Invalid("rx_interval", f"must be from 0.01 to 3600 s, got {self.rx_interval}")
        if not 0.0625 <= self.segment_mb <= 4096:
            raise Invalid("segment_mb", f"must be from 0.0625 to 4096 MB, got {self.segment_mb}")
        if not 0 <= self.segment_hours <= 8760:
            raise Invalid(
                "segment_hours", f"must be hours from 0 to 8760, got {self.segment_hours}"
            )
        if not 2 * self.segment_mb <= self.max_mb <= 1e7:
            raise Invalid(
                "max_mb",
                f"must be from twice segment_mb ({self.segment_mb}) to 1e7 MB, got {self.max_mb}",
            )
        if not 1 <= self.max_segments <= 10_000_000:
            raise Invalid("max_segments", f"must be from 1 to 10000000, got {self.max_segments}")

    def segment_policy(self, root: Path) -> SegmentPolicy:
        """The rotation and retention of this robot's logs under ``root`` (log.dir)."""
        from marabunta.logs.segments import MiB, SegmentPolicy

        return SegmentPolicy(
            segment_bytes=int(self.segment_mb * MiB),
            segment_seconds=self.segment_hours * 3600.0,
            compress=self.compress,
            max_bytes=int(self.max_mb * MiB),
            max_segments=self.max_segments,
            root=root,
        )


@dataclass(frozen=True)
class ConfigFile:
    """The sections of a robot's YAML file, validated, as written.

    What follows from them (the neighbour set, the ring's k when it is ``auto``) is
    computed from these sections where it is asked for, by the properties below.
    """

    robot: RobotSection
    swarm: SwarmSection = field(default_factory=SwarmSection)
    leader: LeaderSection | None = None
    control: ControlSection = field(default_factory=ControlSection)
    network: NetworkSection = field(default_factory=NetworkSection)
    comms: BackendSection = field(default_factory=_comms_default)
    body: BackendSection = field(default_factory=_body_default)
    log: LogSection = field(default_factory=LogSection)
    behaviour: BehaviourSection = field(default_factory=BehaviourSection)

    @property
    def behaviour_name(self) -> str:
        """The behaviour this robot runs (``behaviour.name``, or its role's default)."""
        from marabunta.behaviour.registry import default_name

        return self.behaviour.name or default_name(self.robot.role)

    @property
    def ids(self) -> list[int]:
        return self.swarm.robot_ids

    @property
    def is_leader(self) -> bool:
        return self.robot.role == "leader"

    @property
    def k_auto(self) -> dict[str, Any] | None:
        """What ``network.k: auto`` chose and why (:func:`auto_k_choice`); None otherwise."""
        if self.network.kind != "ring" or self.network.k != "auto":
            return None
        return auto_k_choice(self)

    @property
    def k_resolved(self) -> int | None:
        """The ring's k (``network.k``, or what ``auto`` chose); None off a ring."""
        net = self.network
        if net.kind != "ring":
            return None
        if net.k == "auto":
            return int(auto_k_choice(self)["k"])
        if net.k == "adaptive":
            return None  # it changes during the run: k_adaptive and the switch events say
        return net.k

    @property
    def k_adaptive(self) -> dict[str, Any] | None:
        """What ``network.k: adaptive`` starts from and switches by (:func:`adaptive_plan`);
        None otherwise."""
        if self.network.kind != "ring" or self.network.k != "adaptive":
            return None
        return adaptive_plan(self)

    @property
    def neighbours(self) -> frozenset[int]:
        """The robots whose headings this robot follows (``network``)."""
        return network_neighbours(self)

    def to_dict(self) -> dict[str, Any]:
        """The file-level config as plain data (what the log header records)."""
        names = [f.name for f in dataclasses.fields(ConfigFile)]
        return {n: schema.to_plain(getattr(self, n)) for n in names}


OptionsT = TypeVar("OptionsT", bound=BackendOptions)


@dataclass(frozen=True)
class RobotConfig(ConfigFile):
    """A robot's whole configuration: its file's sections, where the file is, and each
    backend's settings as that backend's own options class (built by :func:`from_mapping`)."""

    source: str = field(default="<memory>", compare=False, kw_only=True)
    """The config file's name, for messages."""
    base_dir: Path = field(default=Path("."), compare=False, kw_only=True)
    """The config file's folder: relative paths in it are relative to this."""
    comms_options: BackendOptions = field(compare=False, kw_only=True)
    """``comms.settings`` as the comms backend's Options (its registry's class)."""
    body_options: BackendOptions = field(compare=False, kw_only=True)
    """``body.settings`` as the body backend's Options (its registry's class)."""
    behaviour_options: Any = field(default=None, compare=False, kw_only=True)
    """``behaviour.settings`` as the behaviour's Options (its registry's class)."""

    def options_of(self, section: Literal["comms", "body"], cls: type[OptionsT]) -> OptionsT:
        """``<section>.settings`` as ``cls``; ConfigError naming ``<section>.backend`` if the
        backend configured there has another options class (a plugin in its place)."""
        opts = self.comms_options if section == "comms" else self.body_options
        if not isinstance(opts, cls):
            backend = getattr(self, section).backend
            raise ConfigError(
                self.source,
                f"{section}.backend",
                f"{backend!r} has {type(opts).__name__} settings, not {cls.__name__}",
            )
        return opts

    def path(self, value: str) -> Path:
        """Resolve a path from the file relative to the config file's folder."""
        p = Path(value).expanduser()
        return p if p.is_absolute() else self.base_dir / p

    @property
    def key_path(self) -> Path:
        return self.path(self.swarm.key_file)

    @property
    def log_dir(self) -> Path:
        """``log.dir``; if unset, the service's ``$LOGS_DIRECTORY`` (first entry), else logs/."""
        if self.log.dir is not None:
            return self.path(self.log.dir)
        env = os.environ.get(LOGS_ENV, "").split(":")[0]
        return Path(env) if env else self.path("logs")

    def load_key(self) -> bytes:
        """The swarm key named by ``swarm.key_file``; errors name this config file and key."""
        from marabunta.comms import keys

        try:
            return keys.load_key(self.key_path)
        except UserError as err:
            raise ConfigError(self.source, "swarm.key_file", str(err)) from err


def network_neighbours(cfg: ConfigFile) -> frozenset[int]:
    """The neighbour set ``cfg.network`` gives ``cfg.robot.id``; :class:`Invalid` naming the
    key if the network section does not fit the swarm (checked by :func:`from_mapping`)."""
    from marabunta.behaviour.network import neighbour_set

    net, ids = cfg.network, cfg.ids
    if cfg.robot.id not in ids:
        raise Invalid("robot.id", f"must be one of the swarm's robot ids {ids}, got {cfg.robot.id}")
    if net.kind == "ring":
        k = net.k
        if k == "auto":
            k = int(auto_k_choice(cfg)["k"])
        elif k == "adaptive":
            k = int(adaptive_plan(cfg)["k0"])
        n = len(ids)
        if not (isinstance(k, int) and k % 2 == 0 and 2 <= k <= n - 1):
            raise Invalid("network.k", f"must be an even integer from 2 to {n - 1}, got {k}")
        return neighbour_set("ring", ids, cfg.robot.id, k)
    if net.kind == "explicit":
        if not net.neighbours:
            raise Invalid("network.neighbours", "must list the neighbour ids for kind: explicit")
        for i, rid in enumerate(net.neighbours):
            if rid not in ids or rid == cfg.robot.id:
                raise Invalid(
                    f"network.neighbours[{i}]",
                    f"must be another robot id of the swarm {ids}, got {rid}",
                )
        return neighbour_set("explicit", ids, cfg.robot.id, explicit=net.neighbours)
    if net.neighbours is not None:
        raise Invalid("network.neighbours", f"is only allowed with kind: explicit, not {net.kind}")
    return neighbour_set("all", ids, cfg.robot.id)


AUTO_K_MAX_ROBOTS = {"lti": 1024, "phase": 32}
"""Largest swarm for which ``k: auto`` is computed at start-up, per metric.  The
"phase" prediction integrates the lags of every degree and grows steeply with N
(numpy only, :mod:`marabunta.behaviour.phase_lock`; measured on a loaded 2-core
machine: 0.03–0.1 s for 11 robots, 1–1.8 s for 33, 10–33 s for 41); "lti" costs
O(N²) (under a millisecond for 11 robots, 0.27 s for 1024, 2.8 s for 4096).  Beyond
these sizes a robot would hang before its first tick, so the config is refused and k
must be given (``marabunta theory optimal-k``)."""


def auto_k_choice(cfg: ConfigFile) -> dict[str, Any]:
    """k*(ω) for the configured leader frequency, swarm size, ω0 and ΔT (paper's conclusion),
    with what it was chosen from; :class:`Invalid` if ``k: auto`` cannot be computed here.

    Robot side and numpy only (:mod:`marabunta.behaviour.autok`): no scipy at start-up.
    """
    if cfg.leader is None:
        raise Invalid("leader.frequency", "is required when network.k is auto")
    limit = AUTO_K_MAX_ROBOTS[cfg.network.auto_metric]
    if len(cfg.ids) > limit:
        raise Invalid(
            "network.k",
            f"auto (auto_metric {cfg.network.auto_metric}) is computed at start-up only for "
            f"swarms of at most {limit} robots; set k to an even integer, got {len(cfg.ids)} "
            "robots",
        )
    choice = _ring_k_choice(
        len(cfg.ids) - 1,
        cfg.leader.start_frequency,
        cfg.network.omega0,
        cfg.network.auto_metric,
        cfg.control.period,
    )
    return copy.deepcopy(choice)  # the caller's own: the cached one stays as computed


@functools.lru_cache(maxsize=16)
def _ring_k_choice(
    n_followers: int, frequency: float, omega0: float | None, metric: str, period: float
) -> dict[str, Any]:
    """:func:`~marabunta.behaviour.autok.choose_ring_k`, computed once per set of inputs (the
    "phase" metric takes seconds for a few dozen robots; the config and the log header ask)."""
    from marabunta.behaviour.autok import choose_ring_k
    from marabunta.model.phase_lock import information_age

    return choose_ring_k(
        n_followers=n_followers,
        frequency_hz=frequency,
        omega0=omega0,
        metric=metric,
        latency=information_age(period),  # τ: the age of a neighbour's state, from ΔT
    )


def adaptive_plan(cfg: ConfigFile) -> dict[str, Any]:
    """``k: adaptive``: the first degree k0 and, for a follower, the theory's band table
    k*(f) it switches by (computed here, at start-up, with numpy only), with the
    estimator's settings; :class:`Invalid` naming the key if it cannot be computed.

    Followers are told nothing of the leader's frequency: ``leader.frequency`` is not
    read.  The leader does not rewire (it listens to nobody): its plan has no bands.
    """
    net, ad = cfg.network, cfg.network.adaptive
    n = len(cfg.ids)
    if net.omega0 is None:
        raise Invalid(
            "network.omega0",
            "is required when network.k is adaptive (the agents' response rate in rad/s; "
            "marabunta analyse fits it from runs)",
        )
    if ad.window < 3 * cfg.control.period:
        raise Invalid(
            "network.adaptive.window",
            f"must be at least 3 control periods ({3 * cfg.control.period:g} s), got {ad.window}",
        )
    k0 = ad.k0 if ad.k0 is not None else (n - 1) // 2 * 2
    if not (k0 % 2 == 0 and 2 <= k0 <= n - 1):
        raise Invalid("network.adaptive.k0", f"must be an even integer from 2 to {n - 1}, got {k0}")
    limit = AUTO_K_MAX_ROBOTS[ad.metric]
    if n > limit:
        raise Invalid(
            "network.k",
            f"adaptive (adaptive.metric {ad.metric}) computes its band table at start-up only "
            f"for swarms of at most {limit} robots; set k to an even integer, got {n} robots",
        )
    if ad.leader is not None and ad.leader not in cfg.ids:
        raise Invalid(
            "network.adaptive.leader", f"must be a robot id of the swarm, got {ad.leader}"
        )
    plan: dict[str, Any] = {
        "k0": k0,
        "window": ad.window,
        "margin": ad.margin,
        "hold": ad.hold,
        "dwell": ad.dwell,
        "metric": ad.metric,
        "max_rate": ad.max_rate,
        "leader": ad.leader,
        "omega0": net.omega0,
        "bands": None,
    }
    if not cfg.is_leader:
        from marabunta.behaviour.adaptive import ring_k_bands
        from marabunta.model.phase_lock import information_age

        plan["latency"] = tau = information_age(cfg.control.period)
        bands = ring_k_bands(n - 1, net.omega0, tau, ad.metric)
        plan["bands"] = [b.to_json() for b in bands]
    return plan


def _backend_options(cfg: ConfigFile, base_dir: Path) -> tuple[BackendOptions, BackendOptions]:
    """``comms.settings`` and ``body.settings`` as each backend's options class (its
    registry's), with paths resolved against ``base_dir`` and swarm-wide rules checked."""
    from marabunta.body import registry as body_registry
    from marabunta.comms import registry as comms_registry

    built = []
    for section, reg in (("comms", comms_registry), ("body", body_registry)):
        sec: BackendSection = getattr(cfg, section)
        if not reg.has(sec.backend):
            known = ", ".join(reg.names())
            raise Invalid(f"{section}.backend", f"must be one of {known}, got {sec.backend!r}")
        try:
            opts_cls = reg.options_class(sec.backend)
        except UserError as err:
            raise Invalid(f"{section}.backend", str(err)) from err
        path = f"{section}.settings"
        opts = schema.build(opts_cls, sec.settings, path)
        resolve = getattr(opts, "resolve", None)  # backend paths relative to the config file
        if resolve is not None:
            try:
                opts = resolve(base_dir)
            except Invalid as err:
                raise Invalid(schema.join(path, err.key), err.message) from None
        check_swarm = getattr(opts, "check_swarm", None)  # rules over the swarm's robot ids
        if check_swarm is not None:
            try:
                check_swarm(cfg.ids)
            except Invalid as err:
                raise Invalid(schema.join(path, err.key), err.message) from None
        built.append(opts)
    return built[0], built[1]


def behaviour_context(cfg: ConfigFile) -> BehaviourContext:
    """What the behaviour of ``cfg``'s robot may know of its config."""
    from marabunta.behaviour.context import BehaviourContext, LeaderSettings

    lead = cfg.leader
    return BehaviourContext(
        robot_id=cfg.robot.id,
        role=cfg.robot.role,
        swarm_ids=tuple(cfg.ids),
        neighbours=cfg.neighbours,
        cruise_speed=cfg.control.cruise_speed,
        period=cfg.control.period,
        leader=None
        if lead is None
        else LeaderSettings(
            lead.start_frequency, math.radians(lead.initial_heading), lead.leader_schedule()
        ),
    )


def _behaviour_options(cfg: ConfigFile) -> Any:
    """``behaviour.settings`` as the named behaviour's Options, and the config checked
    against what the behaviour needs (:meth:`Behaviour.check_context`)."""
    from marabunta.behaviour.registry import BEHAVIOURS

    name = cfg.behaviour_name
    if not BEHAVIOURS.has(name):
        known = ", ".join(BEHAVIOURS.names())
        raise Invalid("behaviour.name", f"must be one of {known}, got {name!r}")
    try:
        cls = BEHAVIOURS.get(name)
        opts_cls = BEHAVIOURS.options_class(name)
    except (UserError, AttributeError) as err:
        raise Invalid("behaviour.name", str(err)) from err
    opts = schema.build(opts_cls, cfg.behaviour.settings, "behaviour.settings")
    cls.check_context(behaviour_context(cfg))
    return opts


PACKAGE_DIR = Path(__file__).resolve().parent
"""The installed package (and, in a checkout, the repo's ``marabunta/``): read-only reference."""


def _check_outside_package(cfg: RobotConfig, source: str) -> None:
    """Keys and logs never land inside the package, e.g. beside a shipped example, where a
    ``git add .`` would commit a swarm key or a pip upgrade would delete the logs."""
    for key, path in (("swarm.key_file", cfg.key_path), ("log.dir", cfg.log_dir)):
        try:
            resolved = path.expanduser().resolve()
        except (OSError, RuntimeError) as err:  # RuntimeError: a symlink loop before 3.13
            raise Invalid(key, f"cannot resolve {path}: {_resolve_problem(err)}") from None
        if resolved == PACKAGE_DIR or PACKAGE_DIR in resolved.parents:
            raise Invalid(
                key,
                f"resolves to {resolved}, inside the marabunta package; copy the example out "
                f"first (cp {source} robot.yaml) or give an absolute path",
            )


def _resolve_problem(err: OSError | RuntimeError) -> str:
    if isinstance(err, RuntimeError) or err.errno == errno.ELOOP:
        return "it is a loop of symbolic links"
    return err.strerror or str(err)


def from_mapping(data: Any, source: str = "<memory>", base_dir: Path | None = None) -> RobotConfig:
    """Validate plain data (parsed YAML) into a :class:`RobotConfig`."""
    try:
        if not isinstance(data, dict):
            raise Invalid("", f"must be a mapping of sections, got {schema.describe(data)}")
        sections = schema.build(ConfigFile, data)
        if sections.is_leader and sections.leader is None:
            raise Invalid("leader", "is required for robot.role: leader (frequency in Hz)")
        if sections.control.period >= sections.network.ttl:
            raise Invalid(
                "network.ttl",
                f"must be longer than control.period ({sections.control.period} s), "
                f"got {sections.network.ttl}",
            )
        network_neighbours(sections)  # the network fits the swarm (k: auto is computed here)
        base = base_dir or Path(".")
        comms_options, body_options = _backend_options(sections, base)
        behaviour_options = _behaviour_options(sections)
        cfg = RobotConfig(
            **{f.name: getattr(sections, f.name) for f in dataclasses.fields(ConfigFile)},
            source=source,
            base_dir=base,
            comms_options=comms_options,
            body_options=body_options,
            behaviour_options=behaviour_options,
        )
        _check_outside_package(cfg, source)
    except Invalid as err:
        raise ConfigError(source, err.key, err.message) from None
    return cfg


MAX_CONFIG_BYTES = 1 << 20
"""A robot config is about 1 kB; 1 MiB leaves room for 65,535 explicit ``swarm.ids``."""


def load(path: str | Path) -> RobotConfig:
    """Read and validate one robot's YAML file."""
    p = Path(path)
    name = str(path)
    try:
        data = yamlsafe.load_file(p, MAX_CONFIG_BYTES)
    except files.FileProblem as err:
        raise ConfigError(name, "", f"cannot use the config file: it {err}") from None
    except yamlsafe.YamlError as err:
        raise ConfigError(name, err.key, err.message) from None
    return from_mapping(data, source=name, base_dir=p.resolve().parent)


def dump(data: dict[str, Any], path: str | Path) -> None:
    """Write a config mapping as YAML (used by the swarm launcher)."""
    Path(path).write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
