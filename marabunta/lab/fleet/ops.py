"""``fleet status``, ``fleet start`` and ``fleet stop``: what each robot's service is doing, and the
synchronous start and stop of a run.

Start and stop travel over the swarm's own comms (:mod:`marabunta.lab.fleet.command`),
so every robot hears the same command at the same moment and starts its run at the
same wall time T.  ssh is only used afterwards, to confirm on each robot that the
run was scheduled (and if not, why: the robot's command counters show a wrong key
as ``tag``, a clock that is off as ``stale``).
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from typing import Any

from marabunta.lab.fleet import ssh
from marabunta.lab.fleet.inventory import Robot
from marabunta.lab.fleet.runner import Outcome

log = logging.getLogger(__name__)


def remote_status(robot: Robot, timeout: float = 30.0) -> tuple[dict[str, Any] | None, ssh.Result]:
    """The robot's ``marabunta status --json`` (run with the unit's $LOGS_DIRECTORY)."""
    cmd = ["env", f"LOGS_DIRECTORY={robot.logs_dir}", robot.exe, "status", "--json",
           "--config", robot.remote_config]  # fmt: skip
    res = ssh.remote(robot, cmd, timeout=timeout + robot.entry.connect_timeout)
    if not res.ok:
        return None, res
    try:
        return json.loads(res.out.strip().splitlines()[-1]), res
    except (ValueError, IndexError):
        return None, res


def _fail(robot: Robot, res: ssh.Result) -> Outcome:
    if res.unreachable:
        return Outcome(robot.id, robot.label(), "unreachable", res.why())
    return Outcome(robot.id, robot.label(), "failed", res.why())


def _summary(st: dict[str, Any]) -> dict[str, Any]:
    svc = st.get("service") or {}
    unit = st.get("unit") or {}
    offset = st.get("clock_offset")
    last = svc.get("last_run") or {}
    return {
        "state": svc.get("state", "never started"),
        "run": svc.get("run_id") or "-",
        "last run": last.get("run_id", "-"),
        "unit": unit.get("ActiveState", "-"),
        "clock": "-" if offset is None else f"{offset * 1e3:+.1f}ms",
        "version": st.get("version", "?"),
    }


def status_one(robot: Robot, say: Callable[[str], None]) -> Outcome:
    st, res = remote_status(robot)
    if st is None:
        return _fail(robot, res)
    data = _summary(st)
    svc = st.get("service") or {}
    ok = svc.get("alive") is not False and data["state"] in ("idle", "scheduled", "running")
    unit = st.get("unit") or {}
    detail = unit.get("StatusText") or f"{len(st.get('runs', []))} runs in {st.get('log_dir')}"
    return Outcome(robot.id, robot.label(), "ok" if ok else "down", detail, data=data)


def confirm_run(
    robot: Robot, say: Callable[[str], None], *, run_id: str, want: str, wait: float = 10.0
) -> Outcome:
    """Poll the robot's status until it shows ``want`` for ``run_id``: "started" (scheduled,
    running, or already done) or "stopped" (not running it)."""
    end = time.monotonic() + wait
    st: dict[str, Any] | None = None
    while True:
        st, res = remote_status(robot)
        if st is None:
            return _fail(robot, res)
        svc = st.get("service") or {}
        state, current = svc.get("state"), svc.get("run_id")
        last_run = svc.get("last_run") or {}
        last = last_run.get("run_id")
        refusal = svc.get("refusal") or {}
        # a START of this run refused after its last run of that id ended: not started now
        refused = refusal.get("run_id") == run_id and (
            last != run_id or float(refusal.get("t") or 0) >= float(last_run.get("t_end") or 0)
        )
        if want == "started" and current != run_id and refused:
            break
        if want == "started" and (current == run_id or last == run_id):
            data = _summary(st)
            return Outcome(robot.id, robot.label(), "ok", f"{state} {run_id}", data=data)
        if want == "stopped" and current != run_id and state in ("idle", "stopped"):
            data = _summary(st)
            return Outcome(robot.id, robot.label(), "ok", f"{state}", data=data)
        if time.monotonic() >= end:
            break
        time.sleep(0.5)
    return Outcome(robot.id, robot.label(), "failed", why_not(st or {}, run_id, want),
                   data=_summary(st or {}))  # fmt: skip


_DROPS = {
    "tag": "with a wrong tag (another swarm key?)",
    "stale": "stale (issued too far from the robot's clock)",
    "replay": "replayed",
}


def why_not(st: dict[str, Any], run_id: str | None, want: str) -> str:
    """Why a robot's status does not show ``run_id`` ``want`` ("started"/"stopped"): what
    it heard of the commands, the START it refused and why, and its clock."""
    svc = st.get("service") or {}
    parts = [f"state {svc.get('state', 'unknown')}"]
    last = svc.get("last_command")
    if not last or (run_id and last.get("run_id") != run_id):
        heard = f"; last heard: {last['op']} {last['run_id'] or '(any run)'}" if last else ""
        parts.append(f"no command for run {run_id or '(any)'} heard{heard}")
    cmds = svc.get("commands") or {}
    drops = [f"{n} {_DROPS.get(k, k)}" for k, n in sorted(cmds.items()) if n and k != "accepted"]
    if drops:
        parts.append("commands dropped: " + ", ".join(drops))
    clock = svc.get("clock") or {}
    if clock.get("stale_offset") is not None:
        parts.append(f"the robot's clock is {clock['stale_offset']:+.1f} s from the lab's")
    if clock.get("synchronised") is False:
        parts.append(f"its clock is not synchronised ({clock.get('source')})")
    refusal = svc.get("refusal")
    if want == "started" and refusal and refusal.get("run_id") == run_id:
        parts.append(f"refused ({refusal.get('reason')}): {refusal.get('why')}")
    if not svc:
        parts.append("no service status (is marabunta@ running?)")
    return "; ".join(parts)


__all__ = ["confirm_run", "remote_status", "status_one", "why_not"]
