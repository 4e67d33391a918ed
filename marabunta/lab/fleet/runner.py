"""Run one step on every robot in parallel; one robot's failure neither hides nor blocks others.

Each robot's step runs in its own thread and returns an :class:`Outcome`; an
exception becomes a failed outcome for that robot only.  Progress lines
(``[3] installing ...``) are printed as they come, and the result is one table.
"""

from __future__ import annotations

import logging
import sys
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, TextIO

from marabunta.errors import MarabuntaError
from marabunta.lab.fleet.inventory import Robot

log = logging.getLogger(__name__)


@dataclass
class Outcome:
    """What one step did on one robot."""

    robot: int
    host: str
    status: str  # ok | failed | unreachable | missing | truncated | corrupt ...
    detail: str = ""
    seconds: float = 0.0
    data: dict[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.status == "ok"


class Progress:
    """Thread-safe progress lines on a stream (stderr), prefixed with the robot id."""

    def __init__(self, stream: TextIO | None = None, quiet: bool = False) -> None:
        self.stream = stream or sys.stderr
        self.quiet = quiet
        self._lock = threading.Lock()

    def __call__(self, robot: int, text: str) -> None:
        if self.quiet:
            return
        with self._lock:
            print(f"[{robot}] {text}", file=self.stream, flush=True)

    def for_robot(self, robot: int) -> Callable[[str], None]:
        return lambda text: self(robot, text)


def for_each(
    robots: Sequence[Robot],
    step: Callable[[Robot, Callable[[str], None]], Outcome],
    progress: Progress,
    jobs: int = 16,
) -> list[Outcome]:
    """``step(robot, say)`` for every robot, ``jobs`` at a time; outcomes in robot order."""

    def one(robot: Robot) -> Outcome:
        t0 = time.monotonic()
        try:
            out = step(robot, progress.for_robot(robot.id))
        except MarabuntaError as err:
            out = Outcome(robot.id, robot.label(), "failed", str(err))
        except Exception as err:  # a bug must not hide the other robots' results
            log.exception("robot %d: step failed", robot.id)
            out = Outcome(robot.id, robot.label(), "failed", f"{type(err).__name__}: {err}")
        out.seconds = out.seconds or time.monotonic() - t0
        return out

    if not robots:
        return []
    with ThreadPoolExecutor(max_workers=max(1, min(jobs, len(robots)))) as pool:
        return list(pool.map(one, robots))


def table(outcomes: Sequence[Outcome], extra: Sequence[str] = ()) -> str:
    """A plain-text table: robot, host, result, time, then ``extra`` data columns, detail."""
    head = ["robot", "host", "result", "time", *extra, "detail"]
    rows = [
        [str(o.robot), o.host, o.status.upper() if not o.ok else "ok", f"{o.seconds:.1f}s",
         *(str(o.data.get(c, "")) for c in extra), o.detail]
        for o in outcomes
    ]  # fmt: skip
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(head)]
    widths[-1] = 0  # the detail column is free length
    lines = ["  ".join(h.ljust(w) for h, w in zip(head, widths, strict=True)).rstrip()]
    lines.append("  ".join("-" * max(w, len(h)) for h, w in zip(head, widths, strict=True)))
    for r in rows:
        lines.append("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip())
    ok = sum(o.ok for o in outcomes)
    lines.append(f"{ok}/{len(outcomes)} robots ok")
    return "\n".join(lines)


__all__ = ["Outcome", "Progress", "for_each", "table"]
