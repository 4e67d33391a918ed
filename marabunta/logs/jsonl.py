"""JSON-Lines run logs that survive kill -9, rotate, compress and stay within a bound.

Each record is one JSON object on one line.  Records are buffered for one
control tick and written with a single ``os.write`` on an ``O_APPEND`` file
descriptor, so once a tick's lines are written they sit in the kernel and
survive the process being killed; ``fsync`` runs every ``fsync_interval`` s
for power loss.  A reader ignores a torn last line.

With a :class:`~marabunta.logs.segments.SegmentPolicy` the log rotates by size
and age, closed segments are gzipped in the background and old ones deleted
beyond the retention bound (see :mod:`marabunta.logs.segments`); the current
segment is always plain append.  :func:`read_records` reads a log's segments
back in order as if they were one file.

Record types (field ``type``): ``header``, ``tick``, ``rx``, ``rxs``, ``event``,
``footer``; see docs/log-format.md.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from marabunta.errors import LogFormatError, LogWriteError
from marabunta.logs import segments
from marabunta.logs.segments import COMPRESSOR, SegmentPolicy

log = logging.getLogger(__name__)

LOG_FORMAT = 2
"""Version of the record layout, written in every header (docs/log-format.md)."""

READABLE_FORMATS = (1, 2)
"""Layouts :func:`read_records` and the analysis understand."""

RECORD_TYPES = ("header", "tick", "rx", "rxs", "event", "footer")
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


def dumps(record: dict[str, Any]) -> str:
    """One record as compact JSON (no NaN or infinity)."""
    return json.dumps(record, separators=(",", ":"), default=_default, allow_nan=False)


class JsonlWriter:
    """Append-only JSON-Lines writer; one syscall per :meth:`flush`.

    ``segments``: rotate, compress and bound the log (None: one plain file, as is).
    ``clock``: monotonic seconds that time the fsync interval and segment age.
    """

    def __init__(
        self,
        path: str | Path,
        fsync_interval: float = 1.0,
        segments: SegmentPolicy | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.path = Path(path)
        self._clock = clock
        self.policy = segments
        self._fd: int | None = None
        self._pending: list[str] = []
        self.fsync_interval = fsync_interval
        self._last_sync = self._clock()
        self.lines = 0
        self.bytes_written = 0
        self._header: dict[str, Any] | None = None
        self._syncing = False
        self._compressing: threading.Event | None = None
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._open()
        except OSError as err:
            raise LogWriteError(f"cannot open log file {self.path}: {err.strerror}") from err
        if segments is not None:
            self._next_segment = 1 + max((n for n, _p in segments_of(self.path)), default=0)
            self._recover()

    def _open(self) -> None:
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND | os.O_CLOEXEC, 0o644)
        self._size = os.fstat(self._fd).st_size
        self._opened = self._clock()
        if self.policy is not None and not segments.try_lock(self._fd):
            os.close(self._fd)
            self._fd = None
            raise OSError(0, "another live writer holds this log")

    def _recover(self) -> None:
        """Compress what earlier, killed runs of this robot left plain."""
        assert self.policy is not None
        for p in segments.leftovers(self.path, self.policy):
            try:
                fd = os.open(p, os.O_RDONLY | os.O_CLOEXEC)
            except OSError:
                continue
            if not segments.try_lock(fd):  # a live writer: not a leftover
                os.close(fd)
                continue
            target = p
            if segments.parse_segment(p) is None:  # a killed run's current segment
                n = 1 + max((n for n, _q in segments_of(p)), default=0)
                target = segments.segment_path(p, n)
                os.rename(p, target)
            log.info("compressing %s, left plain by an earlier run", target)
            COMPRESSOR.submit(target, self.path, self.policy, locked_fd=fd)

    def write(self, record: dict[str, Any]) -> None:
        """Queue one record; it reaches the file at the next :meth:`flush`."""
        self._pending.append(dumps(record))

    def write_header(self, record: dict[str, Any]) -> None:
        """Queue the log's header; every later segment starts with a copy of it."""
        self._header = record
        self.write(record)

    def write_line(self, line: str) -> None:
        """Queue one pre-serialised JSON object (no newline); for hot paths."""
        self._pending.append(line)

    def flush(self) -> None:
        if self._fd is None or not self._pending:
            return
        pending = self._pending
        n_lines = len(pending)
        if n_lines == 1:  # a tick's one line
            data = (pending[0] + "\n").encode()
        else:
            pending.append("")  # (the last line's newline)
            data = "\n".join(pending).encode()
        pending.clear()
        n = os.write(self._fd, data)
        if n < len(data):  # a short write (a full disk, a signal): the rest, in order
            view = memoryview(data)[n:]
            while view:
                view = view[os.write(self._fd, view) :]
        self.lines += n_lines
        self._size += len(data)
        self.bytes_written += len(data)
        now = self._clock()
        if self.fsync_interval and now - self._last_sync >= self.fsync_interval:
            self._last_sync = now
            if self.policy is None:
                _fsync(self._fd)
            elif not self._syncing:  # in the background: never stalls the loop
                self._syncing = True
                COMPRESSOR.fsync(self._fileno, self._synced)
        p = self.policy
        if p is not None and (
            self._size >= p.segment_bytes
            or (p.segment_seconds and now - self._opened >= p.segment_seconds)
        ):
            self.rotate()

    def _fileno(self) -> int | None:
        return self._fd

    def _synced(self) -> None:
        self._syncing = False

    def _close_segment(self) -> None:
        """Close the current segment under its number and queue it for compression (or,
        uncompressed, for its fsync): in the background either way."""
        assert self._fd is not None and self.policy is not None
        if self._compressing is not None:
            # back-pressure: never more than one segment of ours waiting (the disk bound)
            self._compressing.wait()
        closed = segments.segment_path(self.path, self._next_segment)
        self._next_segment += 1
        os.rename(self.path, closed)
        fd, self._fd = self._fd, None
        # the lock goes with the descriptor: held until the segment is compressed
        self._compressing = COMPRESSOR.submit(closed, self.path, self.policy, locked_fd=fd)

    def rotate(self) -> None:
        """Start a new segment now (the header is repeated at its top)."""
        if self._fd is None or self.policy is None:
            return
        self._close_segment()
        self._open()
        if self._header is not None:
            self.write({**self._header, "segment": self._next_segment})
            self.flush()

    def close(self) -> None:
        """Flush, fsync and close (a rotating log closes its last segment); safe twice."""
        if self._fd is None:
            return
        try:
            self.flush()
            if self._fd is None:
                return
            if self.policy is not None and self.policy.compress:
                self._close_segment()
                return
            _fsync(self._fd)
        finally:
            if self._fd is not None:
                os.close(self._fd)
                self._fd = None

    def __enter__(self) -> JsonlWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def segments_of(base: Path) -> list[tuple[int, Path]]:
    """Closed segments of the log ``base``, in order."""
    return segments.closed_segments(base)


def log_exists(path: str | Path) -> bool:
    """Whether the log ``path`` has any file yet (its current segment or a closed one)."""
    p = Path(path)
    return p.exists() or bool(segments.closed_segments(p))


def wait_for_compression() -> None:
    """Block until this process's closed segments are compressed (end of a run)."""
    COMPRESSOR.wait()


def _files(p: Path) -> list[Path]:
    if segments.parse_segment(p) is not None or p.name.endswith(".gz"):
        return [p]  # one segment, read alone
    files = segments.family(p)
    if not files:
        raise LogFormatError(f"{p}: cannot read (no such log or segment)")
    return files


def _read(path: Path) -> bytes:
    try:
        return segments.read_bytes(path)
    except FileNotFoundError:
        # a plain closed segment compressed (and removed) since we listed it
        gz = path.with_name(path.name + ".gz")
        if segments.parse_segment(path) is not None and gz.exists():
            return segments.read_bytes(gz)
        raise LogFormatError(f"{path}: cannot read (no such file)") from None
    except (OSError, EOFError) as err:
        raise LogFormatError(f"{path}: cannot read ({err})") from err
    except Exception as err:  # zlib.error: a corrupt gzip segment
        raise LogFormatError(f"{path}: cannot read ({err})") from err


def read_records(path: str | Path) -> Iterator[dict[str, Any]]:
    """Yield the records of a log, all its segments in order, as if one file.

    ``path`` is the log (``robot-3.jsonl``, whether or not it still exists after
    rotation and compression) or one segment file (then only that one).  A torn
    final line (a killed writer) is skipped; the copies of the header that start
    later segments are not repeated.
    """
    p = Path(path)
    header_seen = False
    for f in _files(p):
        data = _read(f)
        lines = data.split(b"\n")
        torn = lines.pop()  # b"" when the file ends with a newline
        if torn:
            log.warning("%s: ignoring a torn last line (%d bytes)", f, len(torn))
        for n, line in enumerate(lines, 1):
            if not line:
                continue
            try:
                rec = json.loads(line)
            except ValueError as err:
                raise LogFormatError(f"{f}:{n}: not a JSON record ({err})") from err
            if not isinstance(rec, dict) or "type" not in rec:
                raise LogFormatError(f"{f}:{n}: a record must be an object with a 'type'")
            if rec["type"] == "header":
                if header_seen and "segment" in rec:
                    continue
                header_seen = True
            yield rec
