"""The swarm's shared frame-authentication key, kept in a small hex text file.

Why a file: every robot of a swarm needs the same secret to tag and check frames
(see ``codec``), and a hex text file is easy to copy to robots and to inspect.
Format: 32 bytes as 64 hexadecimal characters; whitespace and newlines are
ignored.  The file must be private to its owner (mode 0600): one that its group
or others can read is refused, as OpenSSH refuses such a private key.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import os
import secrets
import stat
import tempfile
from pathlib import Path

from marabunta import files
from marabunta.errors import UserError

log = logging.getLogger(__name__)

KEY_SIZE = 32
"""Key length in bytes (the BLAKE2s maximum)."""


MAX_KEY_FILE_BYTES = 4096
"""A key file is 65 bytes; anything much larger is not a key (or is /dev/zero)."""


def _check_private(path: str | os.PathLike[str], mode: int, what: str = "a swarm key") -> None:
    """Refuse a key its group or others may access, as OpenSSH refuses such a private key."""
    if os.name == "posix" and mode & 0o077:
        raise UserError(
            f"{path}: key file is accessible by group or others (mode "
            f"{stat.S_IMODE(mode):04o}); {what} must be private: run chmod 600 {path}"
        )


def load_key(path: str | os.PathLike[str]) -> bytes:
    """Read the key in ``path``; raise :class:`UserError` ``"<path>: ..."`` if it is unusable.

    The file must be a regular file of at most :data:`MAX_KEY_FILE_BYTES` (a FIFO or a
    device is refused, never read) and private to its owner (no group or other bits).
    """
    try:
        found = files.read_small_file(path, MAX_KEY_FILE_BYTES)
    except files.FileMissing:
        raise UserError(
            f"{path}: key file not found; create one with: marabunta keygen {path}"
        ) from None
    except files.FileProblem as err:
        raise UserError(f"{path}: cannot use the key file: it {err}") from None
    _check_private(path, found.mode)
    try:
        text = "".join(found.data.decode("ascii").split())
    except UnicodeDecodeError:
        raise UserError(f"{path}: key is not hexadecimal text") from None
    if len(text) != 2 * KEY_SIZE:
        raise UserError(
            f"{path}: key must be {2 * KEY_SIZE} hex characters ({KEY_SIZE} bytes), got {len(text)}"
        )
    try:
        return bytes.fromhex(text)
    except ValueError:
        raise UserError(f"{path}: key is not hexadecimal text") from None


def write_file(
    path: str | os.PathLike[str], data: bytes, *, overwrite: bool, mode: int, what: str = "file"
) -> None:
    """Write ``data`` to ``path`` with ``mode``, durably (fsync), never leaking an old mode.

    A new file is created exclusively (``O_EXCL``) unless ``overwrite`` is true; a
    replacement is written to a temporary name and renamed.  ``what`` names the file in
    the one-line errors (:class:`UserError`)."""
    target = Path(path)
    tmp: str | None = None
    try:
        if overwrite:
            fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", dir=target.parent)
        else:
            fd = os.open(target, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
        with os.fdopen(fd, "wb") as handle:
            os.fchmod(handle.fileno(), mode)
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        if tmp is not None:
            os.replace(tmp, target)
            tmp = None
    except FileExistsError:
        raise UserError(f"{path}: {what} exists; refusing to overwrite it") from None
    except FileNotFoundError:
        raise UserError(f"{path}: directory {target.parent} does not exist") from None
    except OSError as err:
        raise UserError(f"{path}: cannot write {what}: {err.strerror or err}") from None
    finally:
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)


def generate_key(path: str | os.PathLike[str], *, overwrite: bool = False) -> bytes:
    """Write a fresh random key to ``path`` with mode 0600 and return it.

    Refuses to replace an existing file unless ``overwrite`` is true (:func:`write_file`).
    """
    key = secrets.token_bytes(KEY_SIZE)
    write_file(
        path, (key.hex() + "\n").encode("ascii"), overwrite=overwrite, mode=0o600, what="key file"
    )
    log.info("wrote a new key to %s", path)
    return key


RUN_KEY_LABEL = b"marabunta run frame key v1\0"
"""Domain label of :func:`run_key` (a key for nothing else can collide with it)."""


def run_key(key: bytes, run_id: str) -> bytes:
    """The STATE-frame key of run ``run_id``: HMAC-SHA256(swarm key, label ‖ run id).

    Each run's frames carry a tag made with its own key, so a robot still in an
    earlier run (or a replay of one) fails the tag check of this run's robots: it is
    counted as ``tag`` and dropped, never a neighbour.  Every robot of a run derives
    the same key from the swarm key and the run id of the START command (the mock
    swarm: ``marabunta run --run-id``)."""
    return hmac.new(bytes(key), RUN_KEY_LABEL + run_id.encode("utf-8"), hashlib.sha256).digest()


__all__ = ["KEY_SIZE", "RUN_KEY_LABEL", "generate_key", "load_key", "run_key"]
