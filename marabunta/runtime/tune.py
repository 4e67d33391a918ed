"""Tuning a robot's heading loop: the relay experiment through its body, and the gains file.

The body must offer the open-loop hooks of the ``ebot`` body: ``turn(omega)`` (a turn
rate with the heading loop off) and ``wait_sample(timeout)`` (the next localised stream
sample); ``marabunta tune`` runs :func:`relay_experiment` over them (:class:`BodyPlant`),
at the stream's rate through the real driver and localiser.  Its commands leave from
this thread, after a hand-over from the driver's reader thread: on a busy machine a few
ms later than the PID's, so the lag is measured (:class:`BodyPlant`) and recorded.

The gains go to the file ``body.settings.gains_file`` names (YAML: kp, ti, td and what
they came from), never into the robot's own config file, whose comments and layout
stay as the user wrote them; an existing gains file is kept as ``<name>.bak`` first.
"""

from __future__ import annotations

import datetime as _dt
import logging
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import yaml

from marabunta.control.autotune import (
    RelayResult,
    StepMetrics,
    step_metrics,
)
from marabunta.control.pid import Gains, HeadingPID
from marabunta.errors import TuningError
from marabunta.geometry import Pose, wrap

log = logging.getLogger(__name__)


@runtime_checkable
class TunableBody(Protocol):
    """What tuning needs from a body (the ``ebot`` body has it)."""

    pid: HeadingPID

    def turn(self, omega: float, speed: float = 0.0) -> None: ...

    def wait_sample(self, timeout: float) -> tuple[float, Pose] | None: ...

    @property
    def sent_at(self) -> float | None: ...

    def command(self, heading: float, speed: float) -> None: ...

    def stop(self) -> None: ...


class BodyPlant:
    """The relay experiment's :class:`~marabunta.control.autotune.Plant` over a body:
    ``apply`` is a turn-rate command, ``measure`` the next sample's (robot time, heading).

    ``lags`` keeps, for every command that changed the wheels, how long after its sample
    it was sent (robot clock, s).  Ku depends on the loop's whole delay, so the gains
    file records it: a busy computer answers late and measures a lower Ku."""

    def __init__(self, body: TunableBody, timeout: float = 2.0) -> None:
        self.body = body
        self.timeout = timeout
        self.lags: list[float] = []
        self._t: float | None = None

    def apply(self, u: float) -> None:
        before = self.body.sent_at
        self.body.turn(u)
        after = self.body.sent_at
        if after is not None and after != before and self._t is not None:
            self.lags.append(after - self._t)

    def measure(self) -> tuple[float, float]:
        got = self.body.wait_sample(self.timeout)
        if got is None:
            raise TuningError(f"no sensor sample from the robot within {self.timeout:g} s")
        t, pose = got
        self._t = t
        return t, pose.heading

    def lag(self) -> float | None:
        """The median lag (s) of the commands sent, None if none was placed in time."""
        return float(np.median(self.lags)) if self.lags else None


@dataclass(frozen=True)
class StepResponse:
    """A heading step through the body's own heading loop."""

    t: np.ndarray  # robot time since the step (s)
    heading: np.ndarray  # estimated heading (rad)
    y0: float
    target: float
    metrics: StepMetrics


def step_response(
    body: TunableBody,
    gains: Gains,
    step: float,
    duration: float,
    *,
    band: float = 0.02,
    timeout: float = 2.0,
) -> StepResponse:
    """Turn the heading loop's target by ``step`` rad with ``gains`` and record ``duration`` s.

    The body's PID is replaced by one with ``gains`` (same limits); the robot turns on the
    spot (speed 0) and is stopped at the end.
    """
    old = body.pid
    body.pid = HeadingPID(
        gains,
        output_limits=(old.lo, old.hi),
        anti_windup=old.anti_windup,
        reset_threshold=old.reset_threshold,
        derivative_filter=old.derivative_filter,
    )
    first = body.wait_sample(timeout)
    if first is None:
        raise TuningError(f"no sensor sample from the robot within {timeout:g} s")
    t0, pose = first
    y0 = pose.heading
    target = wrap(y0 + step)
    ts, ys = [0.0], [y0]
    try:
        body.command(target, 0.0)
        while ts[-1] < duration:
            got = body.wait_sample(timeout)
            if got is None:
                raise TuningError(f"no sensor sample from the robot within {timeout:g} s")
            ts.append(got[0] - t0)
            ys.append(got[1].heading)
    finally:
        body.stop()
    t, y = np.array(ts), np.array(ys)
    return StepResponse(t, y, y0, target, step_metrics(t, y, target, y0, band))


# -- the gains file --------------------------------------------------------------------
def gains_record(result: RelayResult, source: str, lag: float | None = None) -> dict[str, Any]:
    """What a gains file holds: the PID gains (kp, ti, td: what the body reads) and their
    origin; ``lag``: the commands' median delay after their samples (s), if measured."""
    g = result.gains
    extra: dict[str, Any] = {}
    if result.bracketed:
        extra["relay_cycle"] = {"Ku": round(result.ku_relay, 6), "Tu": round(result.tu_relay, 6)}
        extra["bracketed_by"] = [round(tu, 6) for tu, _h in result.points]
    if lag is not None:
        extra["command_lag_ms"] = round(lag * 1e3, 2)
    return {
        "kp": round(g.kp, 6),
        "ti": round(g.ti, 6),
        "td": round(g.td, 6),
        "Ku": round(result.ku, 6),
        "Tu": round(result.tu, 6),
        "method": "relay feedback (Åström–Hägglund)"
        + (", crossover bracketed by two sampled cycles" if result.bracketed else "")
        + ", classic Ziegler–Nichols PID",
        "relay_amplitude": result.d,
        "relay_hysteresis": result.hysteresis,
        "oscillation_amplitude": round(result.a, 6),
        "cycles_measured": result.steady,
        **extra,
        "config": source,
        "tuned_at": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
    }


def write_gains(path: Path, record: dict[str, Any]) -> Path | None:
    """Write ``record`` to ``path`` atomically; an existing file is first kept as
    ``<path>.bak``.  Returns the backup's path, or None when there was no old file."""
    path = Path(path)
    backup = None
    text = (
        "# PID gains of the heading loop, written by `marabunta tune`; the body reads kp, ti\n"
        "# and td (standard form Kp·(e + ∫e/Ti + Td·de/dt)).  The rest records their origin.\n"
        + yaml.safe_dump(record, sort_keys=False, allow_unicode=True)
    )
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(text, encoding="utf-8")
        if path.exists():
            backup = path.with_name(path.name + ".bak")
            os.replace(path, backup)
        os.replace(tmp, path)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        raise TuningError(f"cannot write the gains file {path}: {err.strerror or err}") from err
    return backup


# -- showing the oscillation -------------------------------------------------------------
def sketch(
    t: Sequence[float], e: Sequence[float], u: Sequence[float], rows: int = 9, width: int = 3
) -> str:
    """An ASCII plot of the error (``*``) with the relay's sign below it, ``width`` columns
    per sample."""
    e_arr = np.repeat(np.asarray(e, dtype=float), width)
    u_arr = np.repeat(np.asarray(u, dtype=float), width)
    if not len(e_arr):
        return ""
    top = float(np.abs(e_arr).max()) or 1.0
    lines = []
    for r in range(rows):
        level = top * (1 - 2 * r / (rows - 1))  # from +top down to −top
        half = top / (rows - 1)
        row = "".join("*" if abs(v - level) <= half else ("-" if abs(level) < half else " ")
                      for v in e_arr)  # fmt: skip
        lines.append(f"{math.degrees(level):+6.2f}° |{row}")
    lines.append("  relay |" + "".join("+" if v > 0 else "-" for v in u_arr))
    lines.append(f"          {len(t)} samples over {t[-1] - t[0]:.2f} s")
    return "\n".join(lines)


__all__ = [
    "BodyPlant",
    "StepResponse",
    "TunableBody",
    "gains_record",
    "sketch",
    "step_response",
    "write_gains",
]
