"""Log segments: rotation, gzip of closed segments, a retention bound, and their names.

A robot's log ``robot-3.jsonl`` is a *family* of files in its run folder::

    robot-3.000001.jsonl.gz   closed segments, oldest first (gzip)
    robot-3.000002.jsonl      a closed segment not compressed yet
    robot-3.jsonl             the current segment: plain append, survives kill -9

Rotation renames the current segment to the next number and opens a new one
(whose first record repeats the header).  A background thread gzips closed
segments (``.gz.tmp``, fsync, rename, then the plain file is removed: at every
instant one complete copy exists), then enforces the retention bound: while a
robot's files under the log folder (every run of it) exceed ``max_bytes`` or
hold more than ``max_segments`` compressed segments, the oldest compressed
segments are deleted.  The current segment and a segment waiting for
compression are never deleted, and a writer does not rotate again before its
previous segment is compressed (normally long done: gzip runs at tens of MB/s,
a robot writes a few kB/s), so a robot's logs never exceed
``max_bytes + 3·segment_bytes``: the bound, the current segment, the closed one
and its gzip copy while it is written (in practice ``max_bytes`` plus the
current segment).

The writer holds an ``flock`` on its current segment; a new writer of the same
robot compresses segments left plain by a killed run, skipping any file still
locked by a live writer.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import logging
import os
import queue
import re
import threading
import zlib
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

MiB = 1024 * 1024
SEGMENT_DIGITS = 6
_SEGMENT = re.compile(r"^(?P<stem>.+)\.(?P<n>\d{6})\.jsonl(?P<gz>\.gz)?$")
_CHUNK = 1 << 20


@dataclasses.dataclass(frozen=True)
class SegmentPolicy:
    """When to rotate, whether to compress, and how much of a robot's logs to keep."""

    segment_bytes: int = 16 * MiB  # rotate when the current segment reaches this size
    segment_seconds: float = 3600.0  # ... or is this old (s of real time; 0 = never)
    compress: bool = True  # gzip closed segments (and the last one on a clean close)
    max_bytes: int = 1024 * MiB  # retention: a robot's files under ``root``, all runs
    max_segments: int = 5000  # retention: compressed segments kept under ``root``
    #: folder whose runs count towards the bound (the log's own folder if None)
    root: Path | None = None


def _stem(base: Path) -> str:
    name = base.name
    return name[: -len(".jsonl")] if name.endswith(".jsonl") else name


def segment_path(base: Path, n: int, gz: bool = False) -> Path:
    """The path of closed segment ``n`` of the log ``base``."""
    return base.with_name(f"{_stem(base)}.{n:0{SEGMENT_DIGITS}d}.jsonl" + (".gz" if gz else ""))


def parse_segment(path: Path) -> tuple[Path, int, bool] | None:
    """``(base, n, compressed)`` if ``path`` names a closed segment, else ``None``."""
    m = _SEGMENT.match(path.name)
    if m is None:
        return None
    return path.with_name(m["stem"] + ".jsonl"), int(m["n"]), bool(m["gz"])


def closed_segments(base: Path) -> list[tuple[int, Path]]:
    """Closed segments of ``base`` in order; where both a plain and a ``.gz`` copy exist
    (compression under way) the plain one, which is complete."""
    found: dict[int, Path] = {}
    stem = _stem(base)
    try:
        names = os.listdir(base.parent)
    except FileNotFoundError:
        return []
    for name in names:
        if not name.startswith(stem + "."):
            continue
        parsed = parse_segment(base.parent / name)
        if parsed is None or parsed[0].name != base.name:
            continue
        _b, n, gz = parsed
        if n not in found or not gz:
            found[n] = base.parent / name
    return sorted(found.items())


def family(base: Path) -> list[Path]:
    """Every file of the log ``base``, oldest first: closed segments, then the current one."""
    files = [p for _n, p in closed_segments(base)]
    if base.exists():
        files.append(base)
    return files


def logical_logs(files: Iterable[Path]) -> list[Path]:
    """The logs (``…/robot-3.jsonl``) that the given segment and log files belong to."""
    out: set[Path] = set()
    for f in files:
        parsed = parse_segment(f)
        if parsed is not None:
            out.add(parsed[0])
        elif f.name.endswith(".jsonl"):
            out.add(f)
    return sorted(out)


def find_logs(folder: Path) -> list[Path]:
    """Every log below ``folder`` (any depth), each once however many segments it has."""
    return logical_logs([*folder.rglob("*.jsonl"), *folder.rglob("*.jsonl.gz")])


def read_bytes(path: Path) -> bytes:
    """The content of a log file; a ``.gz`` segment is decompressed (a truncated one as far
    as it goes)."""
    data = path.read_bytes()
    if path.name.endswith(".gz"):
        d = zlib.decompressobj(wbits=31)
        out = d.decompress(data)
        if not d.eof:
            log.warning("%s: truncated gzip segment, read %d bytes of it", path, len(out))
        return out
    return data


def try_lock(fd: int) -> bool:
    """Take the writer's exclusive lock on an open log file; False if someone holds it."""
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return False
    return True


def _fsync_dir(folder: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def compress(path: Path, level: int = 6) -> Path:
    """gzip the closed segment ``path`` into ``path.gz``, atomically; remove ``path``."""
    target = path.with_name(path.name + ".gz")
    tmp = path.with_name(path.name + ".gz.tmp")
    z = zlib.compressobj(level, zlib.DEFLATED, 31)
    with open(path, "rb") as src, open(tmp, "wb") as dst:
        while chunk := src.read(_CHUNK):
            dst.write(z.compress(chunk))  # deflate runs without the GIL
        dst.write(z.flush())
        dst.flush()
        os.fsync(dst.fileno())
    os.replace(tmp, target)
    _fsync_dir(path.parent)
    path.unlink()
    return target


def _belongs(name: str, stem: str) -> bool:
    """Whether file ``name`` is part of the log ``stem``: current, segment or gzip in progress."""
    if name == stem + ".jsonl":
        return True
    m = _SEGMENT.match(name[: -len(".tmp")] if name.endswith(".tmp") else name)
    return m is not None and m["stem"] == stem


def robot_files(base: Path, root: Path) -> list[Path]:
    """Files of the robot whose log is ``base``, in ``root`` and its run folders."""
    stem = _stem(base)
    folders = [root]
    with contextlib.suppress(OSError), os.scandir(root) as it:
        folders += [Path(e.path) for e in it if e.is_dir(follow_symlinks=False)]
    out: list[Path] = []
    for folder in folders:
        with contextlib.suppress(OSError), os.scandir(folder) as it:
            out += [
                Path(e.path)
                for e in it
                if e.name.startswith(stem) and _belongs(e.name, stem) and e.is_file()
            ]
    return sorted(out)


def enforce_retention(base: Path, policy: SegmentPolicy) -> list[Path]:
    """Delete the robot's oldest compressed segments beyond the bound; what was deleted."""
    root = policy.root or base.parent
    files = robot_files(base, root)
    sizes = {}
    for p in files:
        with contextlib.suppress(FileNotFoundError):
            sizes[p] = p.stat().st_size
    total = sum(sizes.values())
    old = sorted(
        (p for p in sizes if p.name.endswith(".jsonl.gz") and parse_segment(p)),
        key=lambda p: (p.stat().st_mtime, str(p)),
    )
    deleted = []
    while old and (total > policy.max_bytes or len(old) > policy.max_segments):
        p = old.pop(0)
        with contextlib.suppress(FileNotFoundError):
            p.unlink()
            deleted.append(p)
        total -= sizes[p]
    if deleted:
        log.info("log retention: deleted %d old segment(s) of %s", len(deleted), base.name)
    return deleted


def leftovers(base: Path, policy: SegmentPolicy) -> list[Path]:
    """Plain files of this robot left by earlier runs that were killed, not yet compressed."""
    root = policy.root or base.parent
    out = []
    for p in robot_files(base, root):
        if p == base or p.name.endswith((".gz", ".tmp")):
            continue
        out.append(p)
    return out


class Compressor:
    """One background thread per process for the slow log I/O: ``fsync``, gzip of closed
    segments, retention.  Why: an ``fsync`` takes milliseconds (tens on an SD card) and a
    segment's gzip longer; in the control loop's thread either would make ticks late, and
    a process hosting hundreds of robots would spend its whole period in them."""

    def __init__(self) -> None:
        self._q: queue.Queue[tuple[Any, ...]] = queue.Queue()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self.errors = 0

    def _put(self, job: tuple[Any, ...]) -> None:
        with self._lock:
            if self._thread is None or not self._thread.is_alive():
                self._thread = threading.Thread(
                    target=self._work, name="marabunta-log-io", daemon=True
                )
                self._thread.start()
        self._q.put(job)

    def submit(
        self, segment: Path, base: Path, policy: SegmentPolicy, locked_fd: int = -1
    ) -> threading.Event:
        """Queue ``segment`` (closed) of log ``base``; ``locked_fd`` is closed when done.
        The event is set once the segment is compressed and the bound enforced."""
        done = threading.Event()
        self._put(("segment", segment, base, policy, locked_fd, done))
        return done

    def fsync(self, fileno: Callable[[], int | None], done: Callable[[], None]) -> None:
        """``fsync`` the descriptor ``fileno()`` names then, in the background, and call
        ``done``.  (Should it be closed and its number reused meanwhile, the fsync falls on
        another file: harmless.)"""
        self._put(("fsync", fileno, done))

    def wait(self) -> None:
        """Block until every queued job is done."""
        with self._lock:
            if self._thread is None:
                return
        self._q.join()

    def _work(self) -> None:
        while True:
            job = self._q.get()
            try:
                if job[0] == "fsync":
                    _kind, fileno, done = job
                    try:
                        fd = fileno()
                        if fd is not None:
                            os.fsync(fd)
                    except OSError as err:  # closed meanwhile (EBADF), or a real failure
                        log.debug("log fsync: %s", err)
                    finally:
                        done()
                else:
                    self._segment(*job[1:])
            finally:
                self._q.task_done()

    def _segment(
        self, segment: Path, base: Path, policy: SegmentPolicy, fd: int, done: threading.Event
    ) -> None:
        try:
            if policy.compress and segment.exists():
                compress(segment)
            elif fd >= 0:
                os.fsync(fd)
            enforce_retention(base, policy)
        except OSError as err:
            self.errors += 1
            log.error("log segment %s: %s", segment, err)
        finally:
            if fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)
            done.set()


COMPRESSOR = Compressor()
"""The process's compressor (robots sharing a process share it)."""


__all__ = [
    "COMPRESSOR",
    "Compressor",
    "SegmentPolicy",
    "closed_segments",
    "compress",
    "enforce_retention",
    "family",
    "find_logs",
    "logical_logs",
    "parse_segment",
    "read_bytes",
    "segment_path",
]
