"""Is this robot's clock synchronised?  And saying so in the journal, once, when it matters.

A robot checks every command's issue time against its own wall clock (``max_age``,
10 s by default) and logs wall times that the lab aligns across robots, so a clock
that no time server set is worth a journal line at the default level: at start-up
and when a START is accepted, if the clock is not synchronised.  Commands dropped as
stale are warned about by the command decoder (rate-limited, with the offset); this
module keeps their count and the last offset for ``status.json``, where ``fleet
start`` reads why a robot did not start.

:func:`clock_state` asks, in order, what works inside the unit's sandbox:

1. ``chronyc -n tracking`` (chrony, the installer's time service; it answers an
   unprivileged client on 127.0.0.1, which the unit allows): "Leap status : Not
   synchronised" or a normal status, with the offset from its source;
2. ``/run/systemd/timesync/synchronized`` (systemd-timesyncd touches it once it has
   set the clock);
3. the kernel's own flag (``adjtimex`` read-only: ``TIME_ERROR`` while no time
   service has disciplined the clock).  ``ProtectClock=`` denies that system call in
   the unit (EPERM), so there it is simply unknown.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import shutil
import struct
import subprocess
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger(__name__)

TIMESYNCD_FLAG = Path("/run/systemd/timesync/synchronized")
_ISSUED = struct.Struct("<q")  # a COMMAND frame's t_wall_ns, at offset 8 (docs/wire-format.md)
_TIME_ERROR = 5  # adjtimex(2): the clock is not synchronised (STA_UNSYNC)


@dataclass(frozen=True)
class ClockState:
    """``synchronised``: True, False or None (nobody could tell); ``source``: who said so;
    ``offset``: the time service's estimate of this clock's error (s, + = fast), if known."""

    synchronised: bool | None
    source: str
    offset: float | None = None

    def describe(self) -> str:
        off = "" if self.offset is None else f", {self.offset * 1e3:+.1f} ms from its source"
        state = {True: "synchronised", False: "NOT synchronised", None: "of unknown state"}
        return f"clock {state[self.synchronised]} ({self.source}{off})"


def _chrony() -> ClockState | None:
    if shutil.which("chronyc") is None:
        return None
    try:
        proc = subprocess.run(
            ["chronyc", "-n", "tracking"], capture_output=True, text=True, timeout=2.0, check=False
        )
    except (OSError, subprocess.TimeoutExpired):
        return None
    if proc.returncode != 0:
        return None
    fields = {}
    for line in proc.stdout.splitlines():
        name, sep, value = line.partition(":")
        if sep:
            fields[name.strip()] = value.strip()
    leap = fields.get("Leap status")
    if leap is None:
        return None
    offset = None
    parts = fields.get("System time", "").split()
    try:
        offset = float(parts[0]) * (1 if "fast" in parts else -1)
    except (IndexError, ValueError):
        offset = None
    return ClockState(leap != "Not synchronised", "chrony", offset)


def _kernel() -> ClockState | None:
    name = ctypes.util.find_library("c")
    if name is None:
        return None
    try:
        libc = ctypes.CDLL(name, use_errno=True)
        timex = ctypes.create_string_buffer(512)  # struct timex, modes = 0: read only
        state = libc.adjtimex(timex)
    except (OSError, AttributeError):
        return None
    if state < 0:
        return None  # EPERM under ProtectClock=
    return ClockState(state != _TIME_ERROR, "kernel")


def clock_state() -> ClockState:
    """What this machine knows of its clock's synchronisation (module docstring)."""
    chrony = _chrony()
    if chrony is not None:
        return chrony
    if TIMESYNCD_FLAG.exists():
        return ClockState(True, "systemd-timesyncd")
    kernel = _kernel()
    if kernel is not None:
        return kernel
    return ClockState(None, "no chrony, timesyncd or kernel answer")


class ClockWatch:
    """The journal lines about this robot's clock (see the module docstring)."""

    def __init__(
        self,
        robot_id: int,
        probe: Callable[[], ClockState] = clock_state,
    ) -> None:
        self.robot_id = robot_id
        self.probe = probe
        self.state: ClockState | None = None
        self.stale = 0
        #: s, our clock minus the lab's (transit included), from the last stale command
        self.stale_offset: float | None = None

    def check(self, when: str) -> ClockState:
        """Ask the probe; warn if the clock is not synchronised (``when``: "at start-up")."""
        self.state = state = self.probe()
        if state.synchronised is False:
            log.warning(
                "robot %d: %s %s: commands are checked against this clock and the logs' "
                "wall times depend on it",
                self.robot_id,
                when,
                state.describe(),
            )
        return state

    def stale_frame(self, data: bytes, now: float) -> None:
        """A COMMAND frame ``data`` was dropped as stale at our wall time ``now``: its issue
        time (the swarm key's tag checked out; the lab's signature is not checked on a stale
        frame) gives the offset of our clock from the issuer's."""
        if len(data) >= 16:
            self.stale += 1
            self.stale_offset = now - _ISSUED.unpack_from(data, 8)[0] * 1e-9

    def status(self) -> dict[str, object]:
        """For ``status.json``: the last probe and the stale commands."""
        st = self.state
        return {
            "synchronised": None if st is None else st.synchronised,
            "source": None if st is None else st.source,
            "offset": None if st is None else st.offset,
            "stale_commands": self.stale,
            "stale_offset": self.stale_offset,
        }


__all__ = ["ClockState", "ClockWatch", "clock_state"]
