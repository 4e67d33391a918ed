"""The experimental collective response from run logs (paper Eqs. experimental_performance/gain).

H_i = (1/T) ∫ cos(θ_i − θ_L) dt over the analysis window, H² = Σ_i H_i², and
H²/N with N the number of followers.  Robots are aligned on the logs' wall
clock (``t_wall``); the leader's unwrapped heading is interpolated at each
follower's tick times and the integral is the trapezoid rule over those ticks.

The default window is the longest stretch that every robot covers, cut to a
whole number of leader periods and ending at the end of that stretch (so the
start-up transient is what gets dropped).

A robot restarted mid-run that rejoined it (a later header in its log) has a
*gap* between its last tick before the restart and its first after: the process
that commanded it was gone, so nothing is known of its heading there.  Its H_i
integrates only over the stretches it ran and divides by their total length, and
:func:`gaps` says where the gaps are.  Follower times inside a gap of the leader's
are left out too (the leader's heading is not interpolated across it).  A stall of
one process (ticks missing, no restart) is still integrated across by the trapezoid.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from marabunta.behaviour.leader import LeaderSchedule, leader_schedule
from marabunta.errors import LogFormatError
from marabunta.lab.analysis.clocks import Offsets, estimate_offsets
from marabunta.logs.jsonl import read_records
from marabunta.logs.segments import family, find_logs

log = logging.getLogger(__name__)


@dataclass
class RobotTrack:
    """One robot's logged ticks: wall time (s) and heading (rad, unwrapped)."""

    robot_id: int
    role: str
    t: np.ndarray
    heading: np.ndarray
    header: dict[str, Any]
    footer: dict[str, Any] | None = None
    rx_count: int = 0
    path: Path | None = None
    #: per sender: (t_sent, t_wall at arrival) of every logged frame, for clock offsets
    rx: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    #: per sender: how many frames each of those entries stands for (an ``rxs`` summary: n)
    rx_frames: dict[int, np.ndarray] = field(default_factory=dict)
    #: per tick (aligned with ``t``): the first tick after a restart (a later header)
    restarted: np.ndarray | None = None
    #: per sender: (epoch, first seq, last seq, frames) of every logged rx/rxs record
    rx_seq: dict[int, list[tuple[int, int, int, int]]] = field(default_factory=dict)
    #: every ``event`` record: (t_wall, event, robot it concerns or None)
    events: list[tuple[float, str, int | None]] = field(default_factory=list)
    #: per tick (aligned with ``t``): the logged position estimate (m)
    x: np.ndarray | None = None
    y: np.ndarray | None = None
    #: every ``ring_switched`` event (``k: adaptive``): (t_wall, f_hat Hz, old k, new k)
    switches: list[tuple[float, float, int, int]] = field(default_factory=list)

    @property
    def span(self) -> tuple[float, float]:
        return (float(self.t[0]), float(self.t[-1])) if len(self.t) else (math.nan, math.nan)


@dataclass
class RunData:
    """Every robot's track of one run, with the leader's parameters from its header."""

    tracks: dict[int, RobotTrack]
    leader_id: int
    frequency: float
    run_id: str
    k: int | None = None
    network: str = ""
    manifest: dict[str, Any] = field(default_factory=dict)
    #: clock offsets removed from the tracks (None: the logs' wall clocks were used as is)
    offsets: Offsets | None = None
    #: the followers' control period ΔT (s) and the clock's speed-up, from their headers
    period: float | None = None
    speedup: float | None = None
    #: the leader's schedule (its header's leader.schedule), None at one frequency
    schedule: LeaderSchedule | None = None
    #: the wall time of the leader's t = 0 (its header's clock_origin_wall)
    leader_origin: float | None = None

    def leader_turns(self, t_start: float, t_end: float) -> float:
        """Leader turns between two wall times: f·Δt, or the schedule's integral."""
        if self.schedule is None or self.leader_origin is None:
            return (t_end - t_start) * self.frequency if self.frequency > 0 else math.nan
        o = self.leader_origin
        return self.schedule.turns_at(t_end - o) - self.schedule.turns_at(t_start - o)

    @property
    def window(self) -> tuple[float, float] | None:
        """The measured window a run manifest (``run.json``) declares, if any."""
        w = self.manifest.get("window")
        return (float(w["t_start"]), float(w["t_end"])) if w else None

    @property
    def followers(self) -> list[int]:
        return sorted(i for i in self.tracks if i != self.leader_id)

    @property
    def n_followers(self) -> int:
        return len(self.followers)


def gaps(tr: RobotTrack) -> list[tuple[float, float]]:
    """The (from, to) tick times that bound each restart of a track (its log's later
    headers): the last tick before it and the first after."""
    t, restarted = tr.t, tr.restarted
    if len(t) < 2 or restarted is None or len(restarted) != len(t):
        return []
    return [(float(t[i]), float(t[i + 1])) for i in np.flatnonzero(restarted[1:])]


def _pieces(t: np.ndarray, holes: list[tuple[float, float]]) -> list[np.ndarray]:
    """Index arrays of the stretches of ``t`` (sorted) left between the ``holes`` (from, to):
    the times strictly inside a hole are dropped, and a new stretch begins at its end."""
    keep = np.ones(len(t), dtype=bool)
    labels = np.zeros(len(t), dtype=int)
    for a, b in holes:
        keep &= ~((t > a) & (t < b))
        labels += t >= b
    return [np.flatnonzero(keep & (labels == v)) for v in np.unique(labels[keep])]


@dataclass
class Response:
    """H_i per follower, H² and H²/N over a window [t_start, t_end] (wall seconds)."""

    H_i: dict[int, float]
    H2: float
    H2_over_N: float
    t_start: float
    t_end: float
    periods: float
    coverage: dict[int, float] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {
            "H2": self.H2,
            "H2_over_N": self.H2_over_N,
            "H_i": {str(k): v for k, v in sorted(self.H_i.items())},
            "N": len(self.H_i),
            "window": {"t_start": self.t_start, "t_end": self.t_end, "periods": self.periods},
            "coverage": {str(k): v for k, v in sorted(self.coverage.items())},
        }


def load_track(path: str | Path) -> RobotTrack:
    """Read one robot's JSON-Lines log."""
    p = Path(path)
    header: dict[str, Any] | None = None
    footer = None
    t: list[float] = []
    h: list[float] = []
    xs: list[float] = []
    ys: list[float] = []
    rx = 0
    rx_times: dict[int, tuple[list[float], list[float]]] = {}
    rx_n: dict[int, list[int]] = {}
    restarts: list[int] = []  # tick indices that follow a later header (a rejoin)
    rx_seq: dict[int, list[tuple[int, int, int, int]]] = {}
    events: list[tuple[float, str, int | None]] = []
    switches: list[tuple[float, float, int, int]] = []
    for rec in read_records(p):
        kind = rec["type"]
        if kind == "tick":
            t.append(rec["t_wall"])
            h.append(rec["heading"])
            xs.append(rec.get("x", math.nan))
            ys.append(rec.get("y", math.nan))
        elif kind == "rx":
            rx += 1
            sent, arrived = rx_times.setdefault(int(rec["from"]), ([], []))
            sent.append(rec["t_sent"])
            arrived.append(rec["t_wall"])
            rx_n.setdefault(int(rec["from"]), []).append(1)
            if "seq" in rec:  # loss is counted only over frames that say their number
                seq = int(rec["seq"])
                rx_seq.setdefault(int(rec["from"]), []).append(
                    (int(rec.get("epoch", 0)), seq, seq, 1)
                )
        elif kind == "rxs":  # a summary: its frame of least delay is all the clocks need
            rx += int(rec["n"])
            sent, arrived = rx_times.setdefault(int(rec["from"]), ([], []))
            sent.append(rec["t_sent"])
            arrived.append(rec["t_wall"])
            rx_n.setdefault(int(rec["from"]), []).append(int(rec["n"]))
            if "seq0" in rec and "seq1" in rec:
                rx_seq.setdefault(int(rec["from"]), []).append(
                    (int(rec.get("epoch", 0)), int(rec["seq0"]), int(rec["seq1"]), int(rec["n"]))
                )
        elif kind == "event":
            who = rec.get("robot")
            who = who if isinstance(who, int) else None
            events.append((float(rec.get("t_wall", math.nan)), str(rec.get("event")), who))
            if rec.get("event") == "ring_switched":
                f_hat = rec.get("f_hat")
                switches.append((
                    float(rec.get("t_wall", math.nan)),
                    math.nan if f_hat is None else float(f_hat),
                    int(rec.get("k_old", 0)),
                    int(rec.get("k_new", 0)),
                ))  # fmt: skip
        elif kind == "header":
            if header is not None and t:
                restarts.append(len(t))
            header = rec
        elif kind == "footer":
            footer = rec
    if header is None:
        raise LogFormatError(f"{p}: no header record")
    if not t:
        raise LogFormatError(f"{p}: no tick records")
    ta = np.asarray(t, dtype=float)
    order = np.argsort(ta, kind="stable")
    restarted = np.zeros(len(ta), dtype=bool)
    restarted[[i for i in restarts if i < len(ta)]] = True
    return RobotTrack(
        robot_id=int(header["robot_id"]),
        role=str(header["role"]),
        t=ta[order],
        heading=np.unwrap(np.asarray(h, dtype=float)[order]),
        header=header,
        footer=footer,
        rx_count=rx,
        path=p,
        rx={j: (np.asarray(a), np.asarray(b)) for j, (a, b) in rx_times.items()},
        rx_frames={j: np.asarray(n, dtype=float) for j, n in rx_n.items()},
        restarted=restarted[order],
        rx_seq=rx_seq,
        events=events,
        x=np.asarray(xs, dtype=float)[order],
        y=np.asarray(ys, dtype=float)[order],
        switches=switches,
    )


def log_files(paths: Iterable[str | Path]) -> list[Path]:
    """Expand run directories to their logs (each once, whatever its segments)."""
    out: list[Path] = []
    for item in paths:
        p = Path(item)
        if p.is_dir():
            out.extend(find_logs(p))
        elif p.exists() or family(p):
            out.append(p)
        else:
            raise LogFormatError(f"{p}: no such log file or directory")
    if not out:
        raise LogFormatError("no *.jsonl logs found in " + ", ".join(str(p) for p in paths))
    return out


def load_run(paths: Sequence[str | Path] | str | Path, align: str = "auto") -> RunData:
    """Load the logs of one run (a directory, or the robots' files).

    ``align``: "clocks" estimates each robot's clock offset from its rx records
    (:mod:`marabunta.lab.analysis.clocks`, the leader as reference) and removes it from
    its tick times; "none" trusts the logs' wall clocks; "auto" aligns when the
    robots ran on more than one host (one machine shares one clock).
    """
    if align not in ("auto", "clocks", "none"):
        raise ValueError(f"align must be auto, clocks or none, got {align!r}")
    items = [paths] if isinstance(paths, (str, Path)) else list(paths)
    tracks: dict[int, RobotTrack] = {}
    files = log_files(items)
    for f in files:
        tr = load_track(f)
        if tr.robot_id in tracks:
            raise LogFormatError(f"{f}: robot {tr.robot_id} appears twice in this run")
        tracks[tr.robot_id] = tr
    leaders = [i for i, tr in tracks.items() if tr.role == "leader"]
    if not leaders and tracks and all(_leaderless(tr.header) for tr in tracks.values()):
        leaders = [min(tracks)]  # a behaviour run: the lowest id is only the clock reference
    if len(leaders) != 1:
        raise LogFormatError(f"a run needs exactly one leader log, found {len(leaders)}")
    lead = tracks[leaders[0]]
    freq, schedule = leader_pace(lead.header)
    follower_hdr = next((tr.header for i, tr in tracks.items() if i != leaders[0]), lead.header)
    net = (follower_hdr.get("config") or {}).get("network", {})
    manifest: dict[str, Any] = {}
    folders = {f.parent for f in files}
    if len(folders) == 1 and (m := next(iter(folders)) / "run.json").exists():
        try:
            manifest = json.loads(m.read_text())
        except ValueError as err:
            raise LogFormatError(f"{m}: not JSON ({err})") from err
    offsets = None
    hosts = {tr.header.get("host") for tr in tracks.values()}
    if align == "clocks" or (align == "auto" and len(hosts) > 1):
        offsets = estimate_offsets(
            {i: tr.rx for i, tr in tracks.items()}, sorted(tracks), reference=leaders[0]
        )
        for i, tr in tracks.items():
            tr.t = tr.t - offsets.offsets[i]
        log.info(
            "clock offsets removed: %s (rms residual %.2g s)", offsets.offsets, offsets.rms_residual
        )
    period, speedup = _timing(tracks, leaders[0])
    return RunData(
        period=period,
        speedup=speedup,
        offsets=offsets,
        manifest=manifest,
        tracks=tracks,
        leader_id=leaders[0],
        frequency=freq,
        run_id=str(lead.header.get("run_id", "")),
        k=follower_hdr.get("k"),
        network=str(net.get("kind", "")),
        schedule=schedule,
        leader_origin=header_origin(lead.header),
    )


def _leaderless(header: dict[str, Any]) -> bool:
    """Whether a log's robot ran a behaviour other than the consensus pair (which every
    robot of a ``swarm --behaviour`` run does, with no leader)."""
    name = (header.get("behaviour") or {}).get("name")
    return name not in (None, "heading_consensus", "leader_rotation")


def leader_pace(header: dict[str, Any]) -> tuple[float, LeaderSchedule | None]:
    """The leader's frequency (Hz) and schedule from its log header's config.

    A scheduled leader's frequency is its schedule's mean (turns per second over one
    pass), which only counts the window's turns; the schedule itself is what the
    heading followed (docs/schedule.md).  No leader section: NaN and None.
    """
    leader = (header.get("config") or {}).get("leader") or {}
    schedule = leader_schedule(leader)
    if schedule is not None:
        return schedule.mean_frequency, schedule
    f = leader.get("frequency")
    return (math.nan if f is None else float(f)), None


def header_origin(header: dict[str, Any]) -> float | None:
    """The wall time of a log's t = 0 (its header's ``clock_origin_wall``), if recorded."""
    value = header.get("clock_origin_wall")
    return None if value is None else float(value)


def _header_period(header: dict[str, Any]) -> float | None:
    """ΔT of one log: the header's ``period``, else its config's ``control.period``."""
    value = header.get("period")
    if value is None:
        value = ((header.get("config") or {}).get("control") or {}).get("period")
    return None if value is None else float(value)


def _timing(tracks: dict[int, RobotTrack], leader: int) -> tuple[float | None, float | None]:
    """The followers' common ΔT and speed-up, read from their log headers.

    A run whose followers logged different periods gets their median, with a warning
    (the linear model assumes one ΔT); a log without either gives None.
    """
    followers = [tr for i, tr in tracks.items() if i != leader] or list(tracks.values())
    periods = [p for tr in followers if (p := _header_period(tr.header)) is not None]
    speedups = [float(s) for tr in followers if (s := tr.header.get("speedup")) is not None]
    period = float(np.median(periods)) if len(periods) == len(followers) else None
    if period is not None and max(periods) - min(periods) > 1e-9 * period:
        log.warning("followers logged different control periods %s; using %g s", periods, period)
    speedup = float(np.median(speedups)) if speedups else None
    return period, speedup


def run_start(run: RunData) -> tuple[float, dict[int, float]]:
    """The run's origin (clock s) and each follower's lag θ_L − θ_i there (rad, wrapped).

    The origin is the manifest's ``clock_origin_wall`` (the mock swarm's common start)
    when there is one, else the earliest logged tick.  A follower's start heading is its
    first logged one (robots stand still until their first tick); the leader's heading
    at the origin is its first logged one turned back by 2πf over the gap.  A follower
    that logged no tick has no lag (the "run" mapping then refuses the run; the other
    measurements give it H_i = 0, as :func:`response` does).
    """
    lead = run.tracks[run.leader_id]
    if not len(lead.t):
        raise LogFormatError(f"run {run.run_id}: the leader logged no tick")
    origin = run.manifest.get("clock_origin_wall")
    first = min(float(tr.t[0]) for tr in run.tracks.values() if len(tr.t))
    t0 = first if origin is None else float(origin)
    theta_l = float(lead.heading[0]) - 2.0 * math.pi * run.leader_turns(t0, float(lead.t[0]))
    lags = {}
    for rid in run.followers:
        tr = run.tracks[rid]
        if len(tr.t):
            lags[rid] = math.remainder(theta_l - float(tr.heading[0]), 2.0 * math.pi)
    return t0, lags


def default_window(run: RunData, transient: float = 0.0) -> tuple[float, float]:
    """The common span of all tracks after ``transient`` s, cut to whole leader periods.

    A leader on a repeating schedule: cut to the whole passes of its schedule that the
    span holds, from the leader's origin (docs/schedule.md); one that holds its last
    step, or a span shorter than a pass: the span as is."""
    starts, ends = zip(*(tr.span for tr in run.tracks.values()), strict=True)
    t0, t1 = max(starts) + transient, min(ends)
    if not t1 > t0:
        raise LogFormatError("the robots' logs share no common time span to analyse")
    sched, origin = run.schedule, run.leader_origin
    if sched is not None:
        if sched.end == "repeat" and origin is not None:
            first = math.ceil((t0 - origin) / sched.cycle - 1e-9)
            last = math.floor((t1 - origin) / sched.cycle + 1e-9)
            if last > first:
                return origin + first * sched.cycle, origin + last * sched.cycle
        return t0, t1
    if run.frequency > 0:
        period = 1.0 / run.frequency
        whole = math.floor((t1 - t0) / period + 1e-9)
        if whole >= 1:
            t0 = t1 - whole * period
    return t0, t1


def response(
    run: RunData, t_start: float | None = None, t_end: float | None = None, transient: float = 0.0
) -> Response:
    """H_i, H² and H²/N of a run over [t_start, t_end].

    Defaults: the window of the run's manifest (``run.json``, written by the mock
    swarm) when there is one and no ``transient`` is asked for, else :func:`default_window`.
    """
    if (t_start is None or t_end is None) and run.window is not None and not transient:
        t_start, t_end = (
            run.window[0] if t_start is None else t_start,
            run.window[1] if t_end is None else t_end,
        )
    if t_start is None or t_end is None:
        w0, w1 = default_window(run, transient)
        t_start = w0 if t_start is None else t_start
        t_end = w1 if t_end is None else t_end
    if not t_end > t_start:
        raise LogFormatError(f"empty analysis window [{t_start}, {t_end}]")
    lead = run.tracks[run.leader_id]
    lead_gaps = gaps(lead)
    H_i: dict[int, float] = {}
    coverage: dict[int, float] = {}
    for rid in run.followers:
        tr = run.tracks[rid]
        sel = (tr.t >= t_start) & (tr.t <= t_end)
        t, heading = tr.t[sel], tr.heading[sel]
        # the stretches it ran (and the leader too): integrated apart, never across a gap
        integral = span = 0.0
        for piece in _pieces(t, gaps(tr) + lead_gaps):
            if len(piece) < 2:
                continue
            tp = t[piece]
            c = np.cos(heading[piece] - np.interp(tp, lead.t, lead.heading))
            integral += float(np.trapezoid(c, tp))
            span += float(tp[-1] - tp[0])
        H_i[rid] = integral / span if span > 0 else 0.0
        coverage[rid] = span / (t_end - t_start)
    h2 = float(sum(v * v for v in H_i.values()))
    n = len(H_i)
    periods = run.leader_turns(t_start, t_end)
    return Response(H_i, h2, h2 / n if n else math.nan, t_start, t_end, periods, coverage)
