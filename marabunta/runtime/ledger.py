"""The service's record of the lab's commands, kept across restarts in ``<log dir>/commands.json``.

Why: a robot that forgets, when it restarts, which commands it obeyed can be made
to obey one again: a START recorded off the air and replayed after a STOP and a
restart would start a cancelled run on that robot alone.  The record holds the
stamps of the command frames accepted per issuer (:class:`CommandReplay`) and the
runs that ended here (cancelled or stopped by a STOP, or run to their duration):
a START of one of those is refused, whenever it was issued.

The file lives in the log folder because that is the one place the systemd unit
lets the service write.  It is written after each accepted command frame and each
ended run, to a temporary name that is fsynced, renamed over the old file, and
the folder fsynced: after a kill -9 or a power loss it is the old record or the
new one, never half of one.

A record that cannot be read (garbage, truncated, wrong fields, too large, not a
regular file) is logged as a warning, counted (``stats["corrupt"]``) and replaced
by an empty one.  That errs on the safe side: the service refuses every command
issued before it started (``CommandReplay.floor_ns``), so no command from before
the damage is obeyed; what is lost is only the list of ended runs, for commands
that the lab signs anew.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from marabunta import files
from marabunta.comms.codec import CommandReplay
from marabunta.comms.ratelimit import WarnLimiter

if TYPE_CHECKING:
    from marabunta.runtime.clock import Clock

log = logging.getLogger(__name__)

STATE_FILE = "commands.json"
FORMAT_VERSION = 1
MAX_STATE_BYTES = 1 << 20
"""Largest record read: 256 stamps per issuer and :data:`ENDED_MAX` run ids fit easily."""
ENDED_MAX = 2000
"""Ended runs remembered (the oldest forgotten first; a START of one of those issued
before the service started is refused anyway)."""
ENDED_HOW = frozenset({"cancelled", "stopped", "finished"})


class CommandLedger:
    """The replay record and the ended runs of one robot, persisted in ``path``."""

    def __init__(self, path: Path, replay: CommandReplay) -> None:
        self.path = Path(path)
        self.replay = replay
        self.ended_runs: dict[str, str] = {}  # run id -> how it ended, oldest first
        self.stats: dict[str, int] = {"corrupt": 0, "writes": 0, "write_failed": 0}
        self._warn = WarnLimiter()
        replay.on_accept = self.save

    @classmethod
    def open(cls, path: Path, replay: CommandReplay) -> CommandLedger:
        """The ledger of ``path``, loaded if the file is there (see the module docstring)."""
        ledger = cls(path, replay)
        ledger.load()
        return ledger

    # -- runs ---------------------------------------------------------------------------------
    def ended(self, run_id: str) -> str | None:
        """How run ``run_id`` ended here ("cancelled", "stopped", "finished"), if it did."""
        return self.ended_runs.get(run_id)

    def end_run(self, run_id: str, how: str) -> None:
        """Record that ``run_id`` ended (the first reason sticks) and save."""
        if not run_id or run_id in self.ended_runs:
            return
        self.ended_runs[run_id] = how
        while len(self.ended_runs) > ENDED_MAX:
            del self.ended_runs[next(iter(self.ended_runs))]
        self.save()

    # -- the file -----------------------------------------------------------------------------
    def to_json(self) -> dict[str, Any]:
        return {
            "version": FORMAT_VERSION,
            "issuers": self.replay.to_json(),
            "ended": dict(self.ended_runs),
        }

    def load(self) -> None:
        """Read the file; a missing one is an empty record, a bad one is counted and logged."""
        try:
            found = files.read_small_file(self.path, MAX_STATE_BYTES)
        except files.FileProblem as err:
            if str(err) != "not found":
                self._corrupt(f"it {err}")
            return
        try:
            data = json.loads(found.data.decode("utf-8"))
            if not isinstance(data, dict) or data.get("version") != FORMAT_VERSION:
                raise ValueError(f"not a version {FORMAT_VERSION} record")
            if set(data) != {"version", "issuers", "ended"}:
                raise ValueError("unexpected fields")
            ended = data["ended"]
            if not isinstance(ended, dict) or len(ended) > ENDED_MAX:
                raise ValueError("ended: not a mapping of run ids")
            for run_id, how in ended.items():
                if not isinstance(run_id, str) or how not in ENDED_HOW:
                    raise ValueError(f"ended: bad entry {run_id!r}")
            self.replay.load_json(data["issuers"])
        except (ValueError, UnicodeDecodeError, RecursionError) as err:
            self._corrupt(str(err) or type(err).__name__)
            return
        self.ended_runs = dict(ended)

    def _corrupt(self, why: str) -> None:
        self.stats["corrupt"] += 1
        log.warning(
            "%s: command record unreadable (%s): starting a new one; commands issued before "
            "this start are refused",
            self.path,
            why[:200],
        )

    def save(self) -> None:
        """Replace the file atomically and durably; a failure is logged (rate-limited) and
        counted, and the record in memory still protects this process."""
        path = self.path
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        data = (json.dumps(self.to_json(), sort_keys=True) + "\n").encode("utf-8")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC, 0o600)
            try:
                os.write(fd, data)
                os.fsync(fd)
            finally:
                os.close(fd)
            os.replace(tmp, path)
            dir_fd = os.open(path.parent, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
            try:
                os.fsync(dir_fd)
            finally:
                os.close(dir_fd)
        except OSError as err:
            self.stats["write_failed"] += 1
            held = self._warn.allow("write", time.monotonic())
            if held is not None:
                log.warning("cannot write %s: %s", path, err.strerror or err)
            with contextlib.suppress(OSError):
                tmp.unlink()
            return
        self.stats["writes"] += 1


def started_floor(clock: Clock) -> Callable[[], int]:
    """Now, as a wall-clock stamp (ns) that follows later steps of the wall clock: a
    command issued before it was issued before this service started."""
    mono0 = clock.monotonic()

    def floor_ns() -> int:
        # the monotonic clock is never stepped: now minus the time since the start
        return int((clock.wall() - (clock.monotonic() - mono0)) * 1e9)

    return floor_ns


__all__ = ["ENDED_MAX", "STATE_FILE", "CommandLedger", "started_floor"]
