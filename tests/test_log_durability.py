"""Power loss loses less than one fsync interval of log, and a short ``write(2)`` loses nothing.

docs/log-format.md: the lines of a tick reach the kernel with one ``write`` (so they survive
kill -9), and an ``fsync`` every ``log.fsync_interval`` seconds (1 s by default) puts them
on the disk (so a power loss loses at most that interval).  The writer under test is the
real one; only the OS boundary is observed: ``os.fsync`` is wrapped to note, on a virtual
clock, how much of the file each sync covered (what a power cut at that instant would keep),
and ``os.write`` is cut short the way a full pipe or a signal can cut it.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from marabunta import defaults
from marabunta.logs.jsonl import JsonlWriter, read_records, wait_for_compression
from marabunta.logs.segments import SegmentPolicy

TICK = 0.1  # s between flushes: the default control period
RUN = 30.0  # s of virtual time


class VirtualClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def _is_file(fd: int, path: Path) -> bool:
    try:
        return os.path.samefile(f"/proc/self/fd/{fd}", path)
    except OSError:
        return False


def watch_fsyncs(monkeypatch: pytest.MonkeyPatch, clock: VirtualClock, path: Path) -> list:
    """(virtual time, bytes of ``path`` on disk) at every fsync of ``path``."""
    synced: list[tuple[float, int]] = []
    real = os.fsync

    def fsync(fd: int) -> None:
        real(fd)
        if _is_file(fd, path):
            synced.append((clock(), os.fstat(fd).st_size))

    monkeypatch.setattr(os, "fsync", fsync)
    return synced


def drive(w: JsonlWriter, clock: VirtualClock, path: Path, background: bool) -> list:
    """One tick's record per TICK for RUN s; (time, file size) after each flush."""
    written = []
    for n in range(round(RUN / TICK) + 1):
        clock.t = n * TICK
        w.write({"type": "tick", "n": n, "pad": "x" * (50 + n % 97)})
        w.flush()
        if background:
            wait_for_compression()  # the background fsync has run (or was never asked)
        written.append((clock.t, path.stat().st_size))
    return written


def assert_loses_under_one_interval(written: list, synced: list, interval: float) -> None:
    assert synced, "never synced"
    for t, size in written:
        if t > RUN - interval - TICK:
            break  # the run's last second: synced by close, checked below
        first = next((ts for ts, s in synced if s >= size), None)
        assert first is not None, f"bytes written at t={t} s were never synced"
        # a power cut at any instant keeps everything written interval + one tick before it
        assert first - t <= interval + TICK + 1e-9, (t, first)
    # syncing every tick would cost a disk flush per tick: once per interval, no more
    assert len(synced) <= RUN / interval + 2, len(synced)


@pytest.mark.parametrize("kind", ["plain", "segmented"])
def test_power_loss_loses_less_than_one_fsync_interval(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, kind: str
) -> None:
    path = tmp_path / "run" / "robot-1.jsonl"
    clock = VirtualClock()
    synced = watch_fsyncs(monkeypatch, clock, path)
    policy = SegmentPolicy(root=tmp_path) if kind == "segmented" else None
    interval = defaults.FSYNC_INTERVAL
    assert interval == 1.0  # the figure docs/log-format.md states
    w = JsonlWriter(path, fsync_interval=interval, segments=policy, clock=clock)
    written = drive(w, clock, path, background=policy is not None)
    assert_loses_under_one_interval(written, synced, interval)
    w.close()
    wait_for_compression()
    assert len(list(read_records(path))) == len(written)


def test_fsync_interval_zero_never_syncs_while_running(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The mock swarm's setting (README: no fsync in mock robots) really syncs nothing."""
    path = tmp_path / "robot-1.jsonl"
    clock = VirtualClock()
    synced = watch_fsyncs(monkeypatch, clock, path)
    w = JsonlWriter(path, fsync_interval=0, clock=clock)
    drive(w, clock, path, background=False)
    assert synced == []
    w.close()


@pytest.mark.parametrize("kind", ["plain", "segmented"])
def test_a_short_write_is_completed_not_lost(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, kind: str
) -> None:
    """``write(2)`` may write fewer bytes than asked (a signal, a full disk quota's edge):
    every tick must still reach the file whole and in order."""
    path = tmp_path / "run" / "robot-2.jsonl"
    real = os.write
    calls = {"short": 0}

    def short_write(fd: int, data) -> int:  # type: ignore[no-untyped-def]
        if _is_file(fd, path) and len(data) > 7:
            calls["short"] += 1
            return real(fd, bytes(data[:7]))
        return real(fd, data)

    monkeypatch.setattr(os, "write", short_write)
    policy = SegmentPolicy(root=tmp_path, compress=False) if kind == "segmented" else None
    records = [{"type": "tick", "n": n, "heading": n / 7, "pad": "y" * (n % 41)} for n in range(60)]
    w = JsonlWriter(path, fsync_interval=0, segments=policy)
    for rec in records:
        w.write(rec)
        w.flush()
        # each flush is on the file by the time it returns (kill -9 keeps it)
        assert path.read_bytes().endswith(json.dumps(rec, separators=(",", ":")).encode() + b"\n")
    w.close()
    assert calls["short"] >= len(records)
    assert list(read_records(path)) == records
