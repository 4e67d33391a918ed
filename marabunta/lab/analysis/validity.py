"""Did a run hold its clock?  One judgement of a run from what its robots logged.

A measured H²/N is only the swarm's response if every robot ticked on time, heard
its neighbours and covered the measured window.  :func:`judge` reads the logs of a
run (tracks, footers, events, the emulated radios' counters when there are any)
and returns a :class:`Verdict`: ``valid`` and the named ``problems``, with the
counters each check used.  The mock swarm (``marabunta swarm``), ``marabunta
analyse`` and ``marabunta fleet collect`` all call it, so a real run is judged the
way a mock one is.  The limits (:class:`Limits`) and how they were chosen are in
docs/experiment-vs-theory.md, section "Valid runs".
"""

from __future__ import annotations

import itertools
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from marabunta.comms.codec import REASONS
from marabunta.lab.analysis.experiment import RobotTrack, RunData, _header_period

#: footer ``bus`` counters of frames a robot's own radio driver dropped before the air
_BUS_DROPS = ("tx_dropped", "send_errors")
#: emulated-module counters of transmit requests or frames the module dropped
_RADIO_DROPS = ("tx_overflow", "too_large", "serial_overflow", "host_overrun")


@dataclass(frozen=True)
class Limits:
    """What a valid run may show at worst (each for the worst robot of the run)."""

    overrun_share: float = 0.02
    """Deadlines skipped (footer ``overruns``) over the deadlines the robot had."""
    stall_periods: float = 10.0
    """Longest gap between two ticks inside the window, in control periods."""
    rejected_share: float = 0.02
    """Frames the decoder rejected (any reason but ``own``) over frames it was handed."""
    lost_share: float = 0.05
    """Frames of its neighbours that never arrived (``seq`` gaps), beyond the loss the
    emulated channel was configured with."""
    radio_drop_share: float = 0.02
    """Transmit requests a radio (the robot's driver or the emulated module) dropped."""
    coverage: float = 0.95
    """Ticks logged inside the window over the window's length / ΔT."""
    late_ticks: float = 10.0
    late_real: float = 0.5
    """A robot's first tick may come at most this many control periods, or real seconds
    (whichever is longer), after the measured window's start."""


LIMITS = Limits()


@dataclass
class Verdict:
    """The judgement of one run: ``valid`` unless some check named a problem."""

    problems: list[str] = field(default_factory=list)
    #: check name -> (worst value, robot it came from) as a JSON-able mapping
    checks: dict[str, Any] = field(default_factory=dict)
    #: the problems' check names, in order (``overruns``, ``stall``, ...)
    kinds: list[str] = field(default_factory=list)
    #: what could not be checked (no footer: a robot killed mid-run, or synthetic logs)
    notes: list[str] = field(default_factory=list)

    @property
    def valid(self) -> bool:
        return not self.problems

    def add(self, kind: str, message: str) -> None:
        self.kinds.append(kind)
        self.problems.append(message)

    def to_json(self) -> dict[str, Any]:
        return {
            "valid": self.valid,
            "problems": list(self.problems),
            "notes": list(self.notes),
            "checks": self.checks,
        }


def read_radio_report(log_dir: Path) -> dict[str, Any] | None:
    """``radio.json`` of a mock XBee run (the emulated modules' counters), if present."""
    path = Path(log_dir) / "radio.json"
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text())
    except ValueError:
        return None


def _worst(values: dict[int, float], high: bool = True) -> tuple[float, int | None]:
    if not values:
        return (0.0 if high else 1.0), None
    rid = max(values, key=values.get) if high else min(values, key=values.get)  # type: ignore[arg-type]
    return float(values[rid]), rid


def _period(tr: RobotTrack, run: RunData) -> float:
    p = _header_period(tr.header)
    if p is None:
        p = run.period
    return float(p) if p else math.nan


def _speedup(tr: RobotTrack) -> float:
    s = tr.header.get("speedup")
    return float(s) if s else 1.0


def late_starts(run: RunData, t_start: float, limits: Limits = LIMITS) -> dict[int, float]:
    """Robots whose first tick came after ``t_start`` plus :attr:`Limits.late_ticks`
    periods or :attr:`Limits.late_real` real seconds: each with its first tick's time."""
    out = {}
    for rid, tr in sorted(run.tracks.items()):
        if not len(tr.t):
            continue
        slack = max(limits.late_ticks * _period(tr, run), limits.late_real * _speedup(tr))
        if float(tr.t[0]) > t_start + slack:
            out[rid] = float(tr.t[0])
    return out


def lost_frames(tr: RobotTrack) -> tuple[int, int]:
    """(frames of its senders that never arrived, frames they numbered) from ``seq`` gaps.

    Per sender and epoch, the frames numbered are ``last seq − first seq + 1`` over the
    records, those that arrived the sum of their ``n``; a rejected frame is lost too.
    A robot that rewired its ring (``k: adaptive``: ``ring_switched`` events) stopped
    hearing some senders for a while: per sender, as many of the longest gaps between
    its records as the robot made switches are time it did not listen, not frames lost.
    """
    switches = sum(1 for _, name, _ in tr.events if name == "ring_switched")
    lost = numbered = 0
    for entries in tr.rx_seq.values():
        by_epoch: dict[int, list[tuple[int, int, int]]] = {}
        for epoch, s0, s1, n in entries:
            by_epoch.setdefault(epoch, []).append((s0, s1, n))
        for items in by_epoch.values():
            span = max(s1 for _, s1, _ in items) - min(s0 for s0, _, _ in items) + 1
            if switches:
                items.sort()
                gaps = [b[0] - a[1] - 1 for a, b in itertools.pairwise(items)]
                span -= sum(sorted((g for g in gaps if g > 0), reverse=True)[:switches])
            got = sum(n for _, _, n in items)
            numbered += span
            lost += max(0, span - got)
    return lost, numbered


def judge(
    run: RunData,
    t_start: float,
    t_end: float,
    *,
    radio: dict[str, Any] | None = None,
    limits: Limits = LIMITS,
) -> Verdict:
    """Judge a run over its measured window [t_start, t_end] (the tracks' clock).

    ``radio``: the emulated XBee modules' report (:func:`read_radio_report`); without
    it, only what the robots logged is used.  A robot without a footer (killed, crashed,
    or a log not written by a robot) is judged on its ticks alone (coverage, stalls, late
    start) and named in :attr:`Verdict.notes`: its overruns and frame counts are unknown.
    """
    v = Verdict()
    checks = v.checks
    overrun: dict[int, float] = {}
    stall: dict[int, float] = {}
    rejected: dict[int, float] = {}
    lost: dict[int, float] = {}
    bus_drop: dict[int, float] = {}
    coverage: dict[int, float] = {}
    skew: dict[int, int] = {}
    no_footer = []
    totals = {"ticks": 0, "overruns": 0, "rejected": 0, "lost": 0, "kernel_drops": 0}
    for rid, tr in sorted(run.tracks.items()):
        period = _period(tr, run)
        t = tr.t
        inside = t[(t >= t_start) & (t <= t_end)]
        expected = (t_end - t_start) / period if period > 0 else math.nan
        coverage[rid] = len(inside) / expected if expected > 0 else 0.0
        # the worst gap inside the window, its edges included (a robot that stopped)
        edges = np.concatenate(([t_start], inside, [t_end]))
        stall[rid] = float(np.max(np.diff(edges))) / period if period > 0 else math.inf
        f = tr.footer
        if f is None:
            no_footer.append(rid)
        else:
            ticks, over = int(f.get("ticks", 0)), int(f.get("overruns", 0))
            overrun[rid] = over / (ticks + over) if ticks + over else 0.0
            dec = f.get("decoder") or {}
            bad = sum(int(dec.get(r, 0)) for r in REASONS if r != "own")
            handed = bad + int(dec.get("accepted", 0))
            rejected[rid] = bad / handed if handed else 0.0
            bus = f.get("bus") or {}
            drops = sum(int(bus.get(k, 0)) for k in _BUS_DROPS)
            sent = int(bus.get("sent", 0))
            bus_drop[rid] = drops / sent if sent else 0.0
            totals["ticks"] += ticks
            totals["overruns"] += over
            totals["rejected"] += bad
            totals["kernel_drops"] += int(bus.get("kernel_drops", 0))
        gone, numbered = lost_frames(tr)
        lost[rid] = gone / numbered if numbered else 0.0
        totals["lost"] += gone
        n_skew = sum(1 for tw, ev, _ in tr.events if ev == "clock_skew" and t_start <= tw <= t_end)
        if n_skew:
            skew[rid] = n_skew
    late = late_starts(run, t_start, limits)
    checks["totals"] = totals

    def record(name: str, values: dict[int, float], high: bool = True) -> tuple[float, int | None]:
        worst, who = _worst(values, high)
        checks[name] = {"worst": round(worst, 4), "robot": who}
        return worst, who

    worst, who = record("overrun_share", overrun)
    if worst > limits.overrun_share:
        v.add(
            "overruns",
            f"overruns: robot {who} skipped {worst:.1%} of its deadlines "
            f"(limit {limits.overrun_share:.0%})",
        )
    worst, who = record("stall_periods", stall)
    if worst > limits.stall_periods:
        v.add(
            "stall",
            f"stall: robot {who} went {worst:.0f} control periods without a tick in the "
            f"window (limit {limits.stall_periods:g})",
        )
    worst, who = record("rejected_share", rejected)
    if worst > limits.rejected_share:
        v.add(
            "rejected",
            f"rejected frames: robot {who}'s decoder rejected {worst:.1%} of the frames it "
            f"got (limit {limits.rejected_share:.0%})",
        )
    channel_loss = float(((radio or {}).get("channel") or {}).get("loss", 0.0) or 0.0)
    worst, who = record("lost_share", lost)
    if worst > channel_loss + limits.lost_share:
        beyond = f" beyond the channel's {channel_loss:.0%}" if channel_loss else ""
        v.add(
            "lost",
            f"lost frames: robot {who} never got {worst:.1%} of its neighbours' frames"
            f"{beyond} (limit {limits.lost_share:.0%})",
        )
    radio_drop = dict(bus_drop)
    modules = (radio or {}).get("modules") or {}
    for key, stats in modules.items():
        asked = int(stats.get("tx_requests", 0))
        dropped = sum(int(stats.get(k, 0)) for k in _RADIO_DROPS)
        if asked:
            radio_drop[int(key)] = max(radio_drop.get(int(key), 0.0), dropped / asked)
    worst, who = record("radio_drop_share", radio_drop)
    if worst > limits.radio_drop_share:
        v.add(
            "radio_drops",
            f"radio drops: robot {who}'s radio dropped {worst:.1%} of its transmit requests "
            f"(limit {limits.radio_drop_share:.0%})",
        )
    worst, who = record("coverage", coverage, high=False)
    if worst < limits.coverage:
        v.add(
            "coverage",
            f"coverage: robot {who} ticked {worst:.0%} of the window's control periods "
            f"(limit {limits.coverage:.0%})",
        )
    checks["clock_skew_events"] = {str(k): n for k, n in sorted(skew.items())}
    if skew:
        rid = max(skew, key=skew.__getitem__)
        v.add(
            "clock",
            f"clock warnings: {len(skew)} robot(s) logged clock_skew in the window (robot "
            f"{rid}: {skew[rid]}): frames arrived too late for the clock window",
        )
    checks["late_starts"] = {str(k): round(t - t_start, 3) for k, t in late.items()}
    if late:
        rid = max(late, key=late.__getitem__)
        v.add(
            "late_start",
            f"late start: {len(late)} robot(s) began inside the measured window (robot {rid} "
            f"{late[rid] - t_start:.1f} s of clock time after its start)",
        )
    checks["coverage_by_robot"] = {str(k): round(c, 4) for k, c in sorted(coverage.items())}
    checks["no_footer"] = no_footer
    if no_footer:
        v.notes.append(
            f"no footer: robot(s) {', '.join(map(str, no_footer))} did not end cleanly; "
            "their overruns and frame counts are unknown (judged on their ticks alone)"
        )
    return v


def swarm_fix(kinds: list[str], speedup: float, backend: str = "udp") -> str:
    """What to try when a mock-swarm run is not valid (its problems' ``kinds``)."""
    radio = backend == "xbee" and bool({"rejected", "lost", "radio_drops"} & set(kinds))
    if speedup > 1:
        lower = max(1.0, speedup / 2)
        fix = (
            f"rerun with a lower --speedup (this run: {speedup:g}; try --speedup {lower:g} or "
            "--speedup auto) or on a less loaded machine"
        )
    else:
        fix = "this machine cannot run this swarm in real time: fewer robots, a smaller --k "
        fix += "or a less loaded machine"
    if radio:
        when = "; " if speedup <= 1 else "; if frames still go missing at --speedup 1, "
        fix += f"{when}the radios lack capacity: a higher --xbee-baud or a smaller --k"
    if "late_start" in kinds:
        fix += "; or a longer --settle"
    return fix


def judge_run_dir(run: RunData, t_start: float, t_end: float, log_dir: Path | None) -> Verdict:
    """:func:`judge` with the radio report of ``log_dir`` (a mock XBee run), if any."""
    radio = read_radio_report(log_dir) if log_dir is not None else None
    return judge(run, t_start, t_end, radio=radio)


__all__ = ["LIMITS", "Limits", "Verdict", "judge", "judge_run_dir", "late_starts", "lost_frames"]
