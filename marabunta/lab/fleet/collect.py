"""Log collection: pull every robot's logs of a run, verify them, merge them onto one timeline.

1. **Pull** ``<logs>/<run>/robot-<id>.*`` from each robot with rsync over ssh
   (``--partial --append-verify``: an interrupted pull resumes where it stopped, and
   the whole file is checksummed at the end), into ``<out>/<run>/robot-<id>/``.
2. **Verify** each log against the manifest of sha256 sums the robot wrote when its run
   ended (:mod:`marabunta.logs.manifest`): *ok*, *truncated* (no manifest: the robot
   died mid-run; its log is used up to where it ends), *corrupt*, *missing*; a robot
   that cannot be reached is *unreachable*.  Every robot of the run is reported.
3. **Clocks**: each robot's offset and drift from the reference (the leader) are
   estimated from the logged send and receive times of its frames
   (:func:`marabunta.lab.analysis.clocks.estimate_clock_models`) and removed.
4. **Response**: H_i and H² over the run's window (from the start command's T and
   duration), a Figure-3-like heading plot and ``report.md``.

A robot restarted mid-run rejoins it (:mod:`marabunta.runtime.rejoin`): its log then
has a *gap* between its two incarnations' ticks.  Every gap is reported (robot, from
and to as seconds after T, length), and that robot's H_i is taken over the time it
ran (:func:`marabunta.lab.analysis.experiment.gaps`).
"""

from __future__ import annotations

import json
import logging
import re
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from marabunta.errors import LogFormatError
from marabunta.lab.analysis.clocks import Offsets, estimate_clock_models
from marabunta.lab.analysis.experiment import (
    RobotTrack,
    RunData,
    gaps,
    header_origin,
    leader_pace,
    load_track,
    response,
)
from marabunta.lab.analysis.validity import Verdict, judge
from marabunta.lab.fleet import ssh
from marabunta.lab.fleet.inventory import Robot
from marabunta.lab.fleet.runner import Outcome
from marabunta.logs.manifest import log_files, verify
from marabunta.logs.segments import find_logs

log = logging.getLogger(__name__)

PULL_TIMEOUT = 3600.0
_PERCENT = re.compile(r"\s(\d{1,3})%\s")


def robot_dir(out: Path, run_id: str, robot_id: int) -> Path:
    return out / run_id / f"robot-{robot_id}"


def pull_one(robot: Robot, say: Callable[[str], None], *, run_id: str, out: Path) -> Outcome:
    """rsync one robot's files of ``run_id`` (resumable), then verify them."""
    dest = robot_dir(out, run_id, robot.id)
    dest.mkdir(parents=True, exist_ok=True)
    last = [-1.0, -1]

    def progress(line: str) -> None:
        m = _PERCENT.search(f" {line} ")
        if m:
            pct = int(m.group(1))
            now = time.monotonic()
            if pct != last[1] and (now - last[0] >= 1.0 or pct == 100):
                last[0], last[1] = now, pct
                say(f"pulling {run_id}: {pct}%")

    argv = ssh.rsync_argv(
        robot, "-rt", "--partial", "--append-verify", "--info=progress2", "--no-inc-recursive",
        # the log's segments (robot-3.000001.jsonl.gz, ...), its current file and the manifest
        "--include", f"robot-{robot.id}.jsonl", "--include", f"robot-{robot.id}.*.jsonl",
        "--include", f"robot-{robot.id}.*.jsonl.gz", "--include", f"robot-{robot.id}.manifest.json",
        "--exclude", "*",
        ssh.rsync_remote(robot, f"{robot.logs_dir}/{run_id}/"), f"{dest}/",
    )  # fmt: skip
    res = ssh.run(argv, PULL_TIMEOUT, on_line=progress, split="\r")
    if not res.ok:
        gone = "No such file or directory" in res.err
        if res.rc == ssh.SSH_FAILED or res.timed_out:
            status, why = "unreachable", res.why()
        elif gone:
            status, why = "missing", f"no run {run_id} on this robot"
        else:
            status, why = "failed", f"rsync: {res.why()}"
        if log_files(dest / f"robot-{robot.id}.jsonl") and status != "missing":
            check = verify(dest, robot.id)
            why += f"; an earlier pull is here ({check.status}: {check.detail})"
        return Outcome(robot.id, robot.label(), status, why)
    return check_one(robot.id, robot.label(), dest)


def check_one(robot_id: int, host: str, folder: Path) -> Outcome:
    """Verify one robot's pulled files and say how far its log goes."""
    check = verify(folder, robot_id)
    data: dict[str, Any] = {}
    lp = folder / f"robot-{robot_id}.jsonl"
    files = log_files(lp)
    if files:
        data["bytes"] = sum(f.stat().st_size for f in files)
        data["log"] = str(lp)
    return Outcome(robot_id, host, check.status, check.detail, data=data)


@dataclass
class Analysis:
    """The merged run: aligned tracks, clocks, response, and every robot's verdict."""

    run_id: str
    outcomes: dict[int, Outcome]
    run: RunData | None = None
    offsets: Offsets | None = None
    response: Any = None
    window: tuple[float, float] | None = None
    command: dict[str, Any] | None = None
    problems: list[str] = field(default_factory=list)
    ends: dict[int, float] = field(default_factory=dict)  # last tick, reference clock
    #: per robot: (from, to) reference-clock times of each gap in its ticks, in the window
    gaps: dict[int, list[tuple[float, float]]] = field(default_factory=dict)
    #: did the robots hold their clock over the window (validity.judge), once measured
    verdict: Verdict | None = None


def _command(tracks: Iterable[RobotTrack]) -> dict[str, Any] | None:
    for tr in tracks:
        cmd = tr.header.get("command")
        if cmd:
            return cmd
    return None


def analyse(
    out: Path, run_id: str, outcomes: dict[int, Outcome], *, transient: float = 0.0,
    window: float = 10.0,
) -> Analysis:  # fmt: skip
    """Merge the usable logs (ok and truncated) of ``run_id`` in ``out`` and measure them."""
    an = Analysis(run_id, outcomes)
    tracks: dict[int, RobotTrack] = {}
    for rid, o in sorted(outcomes.items()):
        lp = Path(o.data.get("log") or robot_dir(out, run_id, rid) / f"robot-{rid}.jsonl")
        if o.status not in ("ok", "truncated") or not log_files(lp):
            an.problems.append(f"robot {rid}: {o.status} ({o.detail}); not in the analysis")
            continue
        try:
            tr = load_track(lp)
        except LogFormatError as err:
            o.status, o.detail = "corrupt", str(err)
            an.problems.append(f"robot {rid}: unreadable log ({err}); not in the analysis")
            continue
        tracks[rid] = tr
        o.data["ticks"] = len(tr.t)
        if o.status == "truncated":
            an.problems.append(
                f"robot {rid}: log truncated (no manifest, no footer: the robot stopped "
                f"mid-run); used up to its last tick"
            )
    if not tracks:
        an.problems.append("no usable log: nothing to analyse")
        return an
    leaders = [i for i, tr in tracks.items() if tr.role == "leader"]
    reference = leaders[0] if leaders else min(tracks)
    an.offsets = estimate_clock_models(
        {i: tr.rx for i, tr in tracks.items()},
        sorted(tracks),
        reference,
        window=window,
        frames={i: tr.rx_frames for i, tr in tracks.items()},
    )
    for rid, tr in tracks.items():
        tr.t = an.offsets.to_reference(rid, tr.t)
        an.ends[rid] = float(tr.t[-1])
        outcomes[rid].data["offset_ms"] = round(an.offsets.offsets[rid] * 1e3, 3)
        outcomes[rid].data["drift_ppm"] = round(an.offsets.drift.get(rid, 0.0) * 1e6, 1)
    for rid in an.offsets.unresolved:
        an.problems.append(f"robot {rid}: no two-way frames with the others: clock not aligned")
    an.command = _command(tracks.values())
    if not leaders:
        an.problems.append("no leader log: H_i cannot be computed")
        return an
    lead = tracks[reference]
    freq, schedule = leader_pace(lead.header)
    follower_hdr = next((tr.header for i, tr in tracks.items() if i != reference), lead.header)
    an.run = RunData(
        tracks=tracks,
        leader_id=reference,
        frequency=freq,
        run_id=run_id,
        k=follower_hdr.get("k"),
        network=str((follower_hdr.get("config") or {}).get("network", {}).get("kind", "")),
        offsets=an.offsets,
        schedule=schedule,
        leader_origin=header_origin(lead.header),
    )
    t0, t1 = float(lead.t[0]), float(lead.t[-1])
    if an.command and an.command.get("t_at"):
        t0 = float(an.command["t_at"])
        if an.command.get("duration"):
            t1 = min(t1, t0 + float(an.command["duration"]))
    t0 += transient
    if not t1 > t0 + 1e-9:
        an.problems.append(f"empty analysis window [{t0:.3f}, {t1:.3f}]")
        return an
    an.window = (t0, t1)
    an.response = response(an.run, t0, t1)
    origin = float(an.command["t_at"]) if an.command and an.command.get("t_at") else t0
    for rid, tr in sorted(tracks.items()):
        holes = [(a, b) for a, b in gaps(tr) if b > t0 and a < t1]
        if holes:
            an.gaps[rid] = holes
            outcomes[rid].data["gaps"] = len(holes)
        for a, b in holes:
            an.problems.append(
                f"robot {rid}: gap from T+{a - origin:.1f} s to T+{b - origin:.1f} s "
                f"({b - a:.1f} s without a tick: restarted mid-run); its H_i is over the "
                f"time it ran"
            )
    an.verdict = judge(an.run, t0, t1)
    for rid, h in an.response.H_i.items():
        outcomes[rid].data["H_i"] = round(h, 4)
        cov = an.response.coverage.get(rid, 0.0)
        outcomes[rid].data["coverage"] = round(cov, 3)
        if cov < 0.95:
            an.problems.append(f"robot {rid}: covers {cov:.0%} of the window")
    return an


def write_report(an: Analysis, out: Path, plot: bool = True) -> Path:
    """``<out>/<run>/report.md`` (+ ``headings.png``, ``response.json``)."""
    folder = out / an.run_id
    folder.mkdir(parents=True, exist_ok=True)
    lines = [f"# Run {an.run_id}", ""]
    if an.command:
        c = an.command
        when = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(float(c["t_at"])))
        dur = f"{c['duration']:g} s" if c.get("duration") else "until stopped"
        extra = "".join(f", {k} {c[k]}" for k in ("frequency", "k") if c.get(k) not in (None, 0))
        lines += [f"Started by command at T = {c['t_at']:.3f} ({when}), duration {dur}{extra}.", ""]
    if an.response is not None and an.run is not None:
        r = an.response
        lines += [
            f"Leader {an.run.leader_id} at {an.run.frequency:g} Hz, network {an.run.network} "
            f"k = {an.run.k}; window {r.t_end - r.t_start:.1f} s ({r.periods:.2f} leader periods).",
            "",
            f"**H² = {r.H2:.4f}, H²/N = {r.H2_over_N:.4f}** (N = {len(r.H_i)} followers)",
            "",
        ]
    head = "| robot | log | detail | ticks | clock offset (ms) | drift (ppm) | coverage | H_i |"
    lines += ["## Robots", "", head, "|" + " --- |" * 8]
    for rid, o in sorted(an.outcomes.items()):
        d = o.data
        lines.append(
            f"| {rid} | {o.status} | {o.detail} | {d.get('ticks', '')} | {d.get('offset_ms', '')} "
            f"| {d.get('drift_ppm', '')} | {d.get('coverage', '')} | {d.get('H_i', '')} |"
        )
    lines.append("")
    if an.offsets is not None:
        off = an.offsets
        lines += [
            f"Clocks: reference robot {off.reference}; {off.pairs} robot pairs heard each other, "
            f"{off.windows} pair-windows, rms residual {off.rms_residual * 1e3:.3f} ms.",
            "",
        ]
    if an.gaps:
        origin = float(an.command["t_at"]) if an.command else (an.window or (0.0, 0.0))[0]
        lines += ["## Gaps", "", "| robot | from (s after T) | to (s after T) | seconds |",
                  "|" + " --- |" * 4]  # fmt: skip
        for rid, holes in sorted(an.gaps.items()):
            lines += [f"| {rid} | {a - origin:.2f} | {b - origin:.2f} | {b - a:.2f} |"
                      for a, b in holes]  # fmt: skip
        lines.append("")
    if an.problems:
        lines += ["## Problems", ""] + [f"- {p}" for p in an.problems] + [""]
    else:
        lines += ["No problems: every robot's log is complete and verified.", ""]
    if an.verdict is not None:
        v = an.verdict
        if v.valid:
            lines += ["Valid: every robot held its clock over the window.", ""]
        else:
            lines += ["## NOT VALID: the robots did not hold their clock", ""]
            lines += [f"- {p}" for p in v.problems] + [""]
        lines += [f"Note: {n}" for n in v.notes] + ([""] if v.notes else [])
    if plot and an.response is not None and an.run is not None:
        from marabunta.lab.analysis.metrics import summary_lines
        from marabunta.lab.analysis.plots import plot_headings
        from marabunta.lab.analysis.trajectories import motion_report

        plot_headings(an.run, an.response, folder / "headings.png")
        motion = motion_report(an.run, folder)
        lines += ["![headings](headings.png)", "", "## Motion", ""]
        lines += [f"- {line}" for line in summary_lines(motion["metrics"])] + [""]
        lines += ["![paths](trajectories.png)", "", "![the run](run.gif)", ""]
        (folder / "response.json").write_text(
            json.dumps(
                {
                    **an.response.to_json(),
                    **(an.verdict.to_json() if an.verdict else {}),
                    "run_id": an.run_id,
                    "clock_offsets": {str(k): v for k, v in sorted(an.offsets.offsets.items())}
                    if an.offsets
                    else {},
                    "robots": {str(k): v.status for k, v in sorted(an.outcomes.items())},
                    "metrics": motion["metrics"],
                },
                indent=2,
            )
            + "\n"
        )
    path = folder / "report.md"
    path.write_text("\n".join(lines))
    return path


def local_outcomes(out: Path, run_id: str, ids: Iterable[int] | None = None) -> dict[int, Outcome]:
    """Verdicts on logs already in ``out/<run>`` (``robot-<id>/`` folders, or a flat run folder
    as the mock swarm writes it)."""
    folder = out / run_id
    found: dict[int, Path] = {}
    for p in find_logs(folder):  # robot-<id>/ folders or flat, segments counted once
        m = re.fullmatch(r"robot-(\d+)\.jsonl", p.name)
        if m:
            found.setdefault(int(m.group(1)), p.parent)
    wanted = sorted(set(ids) if ids is not None else set(found))
    outcomes = {}
    for rid in wanted:
        if rid in found:
            outcomes[rid] = check_one(rid, "local", found[rid])
        else:
            outcomes[rid] = Outcome(rid, "local", "missing", f"no robot-{rid}.jsonl in {folder}")
    return outcomes


__all__ = ["Analysis", "analyse", "check_one", "local_outcomes", "pull_one", "write_report"]
