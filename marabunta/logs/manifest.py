"""Per-run manifests: the sha256 of every file a robot wrote for a run, written at its end.

A robot writes ``robot-<id>.manifest.json`` beside its log when a run ends cleanly
(duration reached, stop command, SIGTERM).  The collector checks the pulled files
against it: a log with no manifest is *truncated* (the robot died mid-run: kill -9,
power loss), a log whose sum differs is *corrupt* (or still being written), a
listed file that is absent is *missing*.

The manifest is written to a temporary name, fsynced and renamed, so it is either
whole or absent, never half-written.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import stat
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from marabunta.logs import segments

log = logging.getLogger(__name__)

MANIFEST_FORMAT = 1
SUFFIX = ".manifest.json"


def manifest_path(log_path: Path) -> Path:
    """``robot-3.jsonl`` -> ``robot-3.manifest.json`` in the same folder."""
    return log_path.with_name(log_path.stem + SUFFIX)


def sha256_file(path: Path, chunk: int = 1 << 20) -> tuple[str, int]:
    """(hex sha256, size in bytes) of a file, read in chunks."""
    h = hashlib.sha256()
    size = 0
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
            size += len(block)
    return h.hexdigest(), size


def log_files(log_path: Path) -> list[Path]:
    """The files of the log ``log_path``: its closed segments (plain or gzip) and the current
    segment, oldest first (:mod:`marabunta.logs.segments`)."""
    return segments.family(log_path)


def write_manifest(
    log_path: Path, *, run_id: str, robot_id: int, extra: dict[str, Any] | None = None
) -> Path | None:
    """Write the manifest of the log ``log_path`` (every segment of it, once the writer is
    closed and its segments compressed); None if there is nothing to list (a FIFO)."""
    listed: dict[str, dict[str, Any]] = {}
    try:
        for f in log_files(log_path):
            if not stat.S_ISREG(os.stat(f).st_mode):
                log.warning("%s is not a regular file: no manifest", f)
                return None
            digest, size = sha256_file(f)
            listed[f.name] = {"sha256": digest, "bytes": size}
    except OSError as err:
        log.error("cannot read %s for its manifest: %s", log_path, err)
        return None
    if not listed:
        log.warning("%s: no log file to list: no manifest", log_path)
        return None
    data = {
        "format": MANIFEST_FORMAT,
        "run_id": run_id,
        "robot_id": robot_id,
        "t_wall": time.time(),
        "files": listed,
        **(extra or {}),
    }
    out = manifest_path(log_path)
    tmp = out.with_name(f".{out.name}.tmp")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC, 0o644)
        with os.fdopen(fd, "w") as fh:
            json.dump(data, fh, indent=1, sort_keys=True)
            fh.write("\n")
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, out)
    except OSError as err:
        log.error("cannot write the manifest %s: %s", out, err)
        return None
    return out


@dataclass
class FileCheck:
    """The verdict on one robot's files for one run."""

    status: str  # ok | truncated | corrupt | missing
    detail: str = ""
    files: dict[str, dict[str, Any]] = field(default_factory=dict)
    manifest: dict[str, Any] | None = None


def verify(folder: Path, robot_id: int) -> FileCheck:
    """Check ``robot-<id>.jsonl`` in ``folder`` against its manifest."""
    log_path = folder / f"robot-{robot_id}.jsonl"
    mpath = manifest_path(log_path)
    if not log_files(log_path):
        return FileCheck("missing", f"no {log_path.name} (nor a segment of it)")
    if not mpath.exists():
        return FileCheck(
            "truncated", "no manifest: the run did not end cleanly (killed or lost power)"
        )
    try:
        manifest = json.loads(mpath.read_text())
        listed = manifest["files"]
    except (OSError, ValueError, KeyError, TypeError) as err:
        return FileCheck("corrupt", f"unreadable manifest {mpath.name}: {err}")
    files: dict[str, dict[str, Any]] = {}
    for name, want in sorted(listed.items()):
        p = folder / name
        if not p.exists():
            return FileCheck("missing", f"{name} listed in the manifest is absent", files, manifest)
        digest, size = sha256_file(p)
        files[name] = {"sha256": digest, "bytes": size, "ok": digest == want.get("sha256")}
        if digest != want.get("sha256"):
            return FileCheck(
                "corrupt",
                f"{name}: sha256 differs from the manifest ({size} bytes here, "
                f"{want.get('bytes')} listed)",
                files,
                manifest,
            )
    return FileCheck("ok", f"{len(files)} file(s) match the manifest", files, manifest)


__all__ = ["SUFFIX", "FileCheck", "manifest_path", "sha256_file", "verify", "write_manifest"]
