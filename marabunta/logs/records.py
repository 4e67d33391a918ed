"""Every record a robot log holds: ``header``, ``tick``, ``rx``/``rxs``, ``event``, ``footer``.

The header, event and footer records are built here as dicts from the values the
runtime hands over (docs/log-format.md names their fields); the hot records,
``tick``, ``rx`` and ``rxs``, are formatted compactly as lines.

Why: a robot writes a tick record ten times a second and, per received frame,
an ``rx`` record; in format 1 these were ~95 % of a log.  Format 2 writes

* numbers to a fixed resolution: times to 1 µs, angles to 1 µrad, positions to
  1 µm (far below what any analysis resolves; docs/log-format.md);
* by default one ``rxs`` summary per sender and interval instead of one ``rx``
  per frame.  It keeps what the analysis uses: how many frames arrived, the
  first and last ``seq`` and arrival times, and the frame with the smallest
  ``t_wall − t_sent`` (send and arrival time), which is all that the clock-offset
  estimate (NTP-style minimum delay) needs: the minimum over the summaries is
  the minimum over the frames.

The lines are formatted directly (same JSON as ``json.dumps``); a non-finite
value raises ``ValueError`` as ``json.dumps(allow_nan=False)`` would.
"""

from __future__ import annotations

import os
import platform
import resource
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol

from marabunta import __version__
from marabunta.logs.jsonl import LOG_FORMAT, JsonlWriter, wait_for_compression
from marabunta.logs.manifest import write_manifest


class LineSink(Protocol):
    def write_line(self, line: str) -> None: ...


def _finite(line: str) -> str:
    if "nan" in line or "inf" in line:  # no key of these records contains either
        raise ValueError(f"non-finite value in a log record: {line}")
    return line


class RunClock(Protocol):
    """The run's clock as the header records it (:class:`marabunta.runtime.clock.Clock`)."""

    speedup: float
    origin_wall: float

    def monotonic(self) -> float: ...

    def wall(self) -> float: ...


def header_record(
    run: Mapping[str, Any], clock: RunClock, extra: Mapping[str, Any]
) -> dict[str, Any]:
    """The ``header`` record: the ``run``'s fields (run id, robot, config, network), the
    clock's readings, the process's (version, host, pid, real clocks), then ``extra``."""
    return {
        "type": "header",
        "format": LOG_FORMAT,
        "run_id": run["run_id"],
        "robot_id": run["robot_id"],
        "role": run["role"],
        "version": __version__,
        **{k: v for k, v in run.items() if k not in ("run_id", "robot_id", "role")},
        "t_mono": clock.monotonic(),
        "t_wall": clock.wall(),
        "speedup": clock.speedup,
        "clock_origin_wall": clock.origin_wall,
        "real_t_wall": time.time(),
        "real_t_mono": time.monotonic(),
        "host": platform.node(),
        "pid": os.getpid(),
        "python": platform.python_version(),
        **extra,
    }


def event_record(name: str, t_mono: float, t_wall: float, fields: Mapping[str, Any]) -> dict:
    """An ``event`` record (a neighbour joined or lost, the motors stopped, a clock warning)."""
    return {
        "type": "event",
        "event": name,
        # to the tick records' resolution (1 µs), so that times compare across them
        "t_mono": round(t_mono, 6),
        "t_wall": round(t_wall, 6),
        **fields,
    }


def footer_record(
    clock: RunClock,
    counts: Mapping[str, Any],
    process: Mapping[str, Any],
    *,
    vm_hwm_kb: int,
    stats: Mapping[str, Mapping[str, Any]],
) -> dict[str, Any]:
    """The ``footer`` record: the run's ``counts`` (ticks, overruns, CPU s, lateness, stop
    reason, in that order), the process's robots and CPU time, its peak memory
    ``vm_hwm_kb`` (its own VmHWM) and the parts' ``stats``."""
    cpu_s = counts["cpu_s"]
    return {
        "type": "footer",
        "t_mono": clock.monotonic(),
        "t_wall": clock.wall(),
        "ticks": counts["ticks"],
        "overruns": counts["overruns"],
        "cpu_s": cpu_s,
        # ru_maxrss includes the parent's peak (Linux keeps it across fork and exec)
        "maxrss_kb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
        "vm_hwm_kb": vm_hwm_kb,
        "process": {"robots": 1, "cpu_s": cpu_s, **process},
        "lateness_real_s": counts["lateness_real_s"],
        "stop_reason": counts["stop_reason"],
        **{name: dict(values) for name, values in stats.items()},
    }


def close_log(
    writer: JsonlWriter, footer: dict[str, Any], path: Path | None, *, run_id: str, robot_id: int
) -> None:
    """End a robot log: its ``footer`` written, the writer closed and, for a log file at
    ``path``, its manifest (once compressed: it lists the segments as they will stay)."""
    writer.write(footer)
    writer.close()
    if path is not None:
        wait_for_compression()
        extra = {"ticks": footer["ticks"], "stop_reason": footer["stop_reason"]}
        write_manifest(path, run_id=run_id, robot_id=robot_id, extra=extra)


def tick_line(
    n: int,
    t_wall: float,
    t_mono: float,
    t: float,
    heading: float,
    x: float,
    y: float,
    target: float,
    speed: float,
    nbrs: Sequence[int],
    late: float,
) -> str:
    """One ``tick`` record (see docs/log-format.md)."""
    ids = ",".join(map(str, nbrs))
    return _finite(
        f'{{"type":"tick","n":{n},"t_wall":{t_wall:.6f},"t_mono":{t_mono:.6f},"t":{t:.6f},'
        f'"heading":{heading:.6f},"x":{x:.6f},"y":{y:.6f},"target":{target:.6f},'
        f'"speed":{speed!r},"nbrs":[{ids}],"late":{late:.6f}}}'
    )


def rx_line(
    sender: int, seq: int, epoch: int, t_sent: float, t_wall: float, t_mono: float, heading: float
) -> str:
    """One ``rx`` record: a single received frame."""
    return _finite(
        f'{{"type":"rx","from":{sender},"seq":{seq},"epoch":{epoch},"t_sent":{t_sent:.6f},'
        f'"t_wall":{t_wall:.6f},"t_mono":{t_mono:.6f},"heading":{heading:.6f}}}'
    )


class RxLog:
    """The ``rx`` records of one robot: one per frame, or one ``rxs`` per sender and window.

    ``mode`` "frames" writes every frame at once; "summary" accumulates per sender
    and writes at the first :meth:`tick` ``interval`` s after the window opened
    (and at :meth:`close`).  A sender's new epoch (a restart) closes its window.
    """

    def __init__(self, sink: LineSink, mode: str = "summary", interval: float = 2.0) -> None:
        if mode not in ("summary", "frames"):
            raise ValueError(f"rx records must be 'summary' or 'frames', got {mode!r}")
        self.sink = sink
        self.frames = mode == "frames"
        self.interval = interval
        self._window_end: float | None = None
        # sender -> [n, epoch, seq0, seq1, t0, t1, delay_min, t_sent, t_wall]
        self._acc: dict[int, list] = {}

    def frame(
        self,
        sender: int,
        seq: int,
        epoch: int,
        t_sent: float,
        t_wall: float,
        t_mono: float,
        heading: float,
    ) -> None:
        """Record one accepted frame that arrived at (``t_mono``, ``t_wall``)."""
        if self.frames:
            self.sink.write_line(rx_line(sender, seq, epoch, t_sent, t_wall, t_mono, heading))
            return
        a = self._acc.get(sender)
        if a is not None and a[1] != epoch:
            self._emit(sender, a)
            a = None
        delay = t_wall - t_sent
        if a is None:
            self._acc[sender] = [1, epoch, seq, seq, t_mono, t_mono, delay, t_sent, t_wall]
            if self._window_end is None:
                self._window_end = t_mono + self.interval
            return
        a[0] += 1
        a[3] = seq
        a[5] = t_mono
        if delay < a[6]:
            a[6], a[7], a[8] = delay, t_sent, t_wall

    def tick(self, now: float) -> None:
        """Write the summaries whose window has ended by ``now`` (monotonic clock)."""
        if self._window_end is not None and now >= self._window_end:
            self.flush()

    def flush(self) -> None:
        """Write every open summary now."""
        for sender, a in sorted(self._acc.items()):
            self._emit(sender, a)
        self._acc.clear()
        self._window_end = None

    close = flush

    def _emit(self, sender: int, a: list) -> None:
        n, epoch, seq0, seq1, t0, t1, _d, t_sent, t_wall = a
        self.sink.write_line(
            _finite(
                f'{{"type":"rxs","from":{sender},"n":{n},"epoch":{epoch},"seq0":{seq0},'
                f'"seq1":{seq1},"t0":{t0:.6f},"t1":{t1:.6f},"t_sent":{t_sent:.6f},'
                f'"t_wall":{t_wall:.6f}}}'
            )
        )
        if self._acc.get(sender) is a:
            del self._acc[sender]


__all__ = [
    "RunClock",
    "RxLog",
    "close_log",
    "event_record",
    "footer_record",
    "header_record",
    "rx_line",
    "tick_line",
]
