"""JSON-Lines run logs that survive kill -9.

Each record is one JSON object on one line.  Records are buffered for one
control tick and written with a single ``os.write`` on an ``O_APPEND`` file
descriptor, so once a tick's lines are written they sit in the kernel and
survive the process being killed; ``fsync`` runs every ``fsync_interval`` s
for power loss.  A reader ignores a torn last line.

Record types (field ``type``): ``header``, ``tick``, ``rx``, ``event``, ``footer``;
see docs/log-format.md.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from marabunta.errors import LogFormatError, LogWriteError

log = logging.getLogger(__name__)

LOG_FORMAT = 1
"""Version of the record layout, written in every header (docs/log-format.md)."""

RECORD_TYPES = ("header", "tick", "rx", "event", "footer")
"""The ``type`` of every record a robot writes."""


def _default(obj: Any) -> Any:
    if isinstance(obj, (set, frozenset)):
        return sorted(obj)
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "item"):  # numpy scalar
        return obj.item()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def _fsync(fd: int) -> None:
    """fsync, except where the file cannot be synced (a pipe, some special files)."""
    try:
        os.fsync(fd)
    except OSError as err:
        if err.errno not in (errno.EINVAL, errno.EROFS, errno.ENOTSUP):
            raise


class JsonlWriter:
    """Append-only JSON-Lines writer; one syscall per :meth:`flush`."""

    def __init__(self, path: str | Path, fsync_interval: float = 1.0) -> None:
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fd: int | None = os.open(
                self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND | os.O_CLOEXEC, 0o644
            )
        except OSError as err:
            raise LogWriteError(f"cannot open log file {self.path}: {err.strerror}") from err
        self._pending: list[str] = []
        self.fsync_interval = fsync_interval
        self._last_sync = time.monotonic()
        self.lines = 0

    def write(self, record: dict[str, Any]) -> None:
        """Queue one record; it reaches the file at the next :meth:`flush`."""
        self._pending.append(
            json.dumps(record, separators=(",", ":"), default=_default, allow_nan=False)
        )

    def write_line(self, line: str) -> None:
        """Queue one pre-serialised JSON object (no newline); for hot paths."""
        self._pending.append(line)

    def flush(self) -> None:
        if self._fd is None or not self._pending:
            return
        data = ("\n".join(self._pending) + "\n").encode()
        self._pending.clear()
        view = memoryview(data)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]
        self.lines += data.count(b"\n")
        if self.fsync_interval and time.monotonic() - self._last_sync >= self.fsync_interval:
            _fsync(self._fd)
            self._last_sync = time.monotonic()

    def close(self) -> None:
        """Flush, fsync and close; safe to call twice."""
        if self._fd is None:
            return
        try:
            self.flush()
            _fsync(self._fd)
        finally:
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> JsonlWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_records(path: str | Path) -> Iterator[dict[str, Any]]:
    """Yield the records of a log, skipping a torn final line (a killed writer)."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as err:
        raise LogFormatError(f"{p}: cannot read ({err.strerror})") from err
    lines = data.split(b"\n")
    torn = lines.pop()  # b"" when the file ends with a newline
    if torn:
        log.warning("%s: ignoring a torn last line (%d bytes)", p, len(torn))
    for n, line in enumerate(lines, 1):
        if not line:
            continue
        try:
            rec = json.loads(line)
        except ValueError as err:
            raise LogFormatError(f"{p}:{n}: not a JSON record ({err})") from err
        if not isinstance(rec, dict) or "type" not in rec:
            raise LogFormatError(f"{p}:{n}: a record must be an object with a 'type'")
        yield rec
