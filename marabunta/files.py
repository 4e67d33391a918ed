"""Bounded reads of small input files (configs, keys) that cannot hang or exhaust memory.

Why: ``Path.read_bytes()`` blocks forever on a FIFO with no writer, reads a
device such as ``/dev/zero`` until memory runs out, and happily slurps a
multi-gigabyte file.  :func:`read_small_file` refuses all three: it checks the
path is a regular file *before* opening it (opening some devices has side
effects, e.g. a serial port toggles its DTR line), opens with ``O_NONBLOCK`` (a
FIFO swapped in between cannot block the open), checks the opened descriptor
again with ``fstat``, and reads at most ``limit + 1`` bytes.

:func:`check_serial_device` is the other half: a serial port a config names (an eBot's
``/dev/rfcomm0``, an XBee's ``/dev/ttyUSB0``) that exists but is no device, such as a
directory, a regular file or a FIFO, is a mistake no restart can fix, unlike a device
that does not exist yet; :func:`not_a_terminal` tells the same of a character device
that is no terminal (``/dev/null``), which only opening it shows.
"""

from __future__ import annotations

import errno
import os
import stat
from dataclasses import dataclass

_KINDS = (
    (stat.S_ISDIR, "a directory"),
    (stat.S_ISFIFO, "a FIFO (named pipe)"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
    (stat.S_ISSOCK, "a socket"),
)


class FileProblem(Exception):
    """The file cannot be used; ``str()`` is a short phrase without the path."""


class FileMissing(FileProblem):
    """There is no such file (``str()`` is "not found"): a caller may have a default."""


@dataclass(frozen=True)
class SmallFile:
    """What :func:`read_small_file` read: the bytes and the file's permission bits."""

    data: bytes
    mode: int  # st_mode of the opened file
    uid: int


def _kind(mode: int) -> str:
    for test, name in _KINDS:
        if test(mode):
            return name
    return "not a regular file"


def _require_regular(st: os.stat_result) -> None:
    if not stat.S_ISREG(st.st_mode):
        raise FileProblem(f"is {_kind(st.st_mode)}, not a regular file")


def read_small_file(path: str | os.PathLike[str], limit: int) -> SmallFile:
    """Read the regular file ``path`` if it holds at most ``limit`` bytes.

    Raises :class:`FileProblem` for a missing, unreadable or oversized file and
    for anything that is not a regular file (FIFO, device, directory, socket).
    """
    try:
        _require_regular(os.stat(path))
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY | os.O_CLOEXEC)
    except FileNotFoundError:
        raise FileMissing("not found") from None
    except PermissionError:
        raise FileProblem("permission denied") from None
    except OSError as err:
        if err.errno == errno.ELOOP:
            raise FileProblem("is a loop of symbolic links") from None
        raise FileProblem(f"cannot open it ({err.strerror or err})") from None
    try:
        st = os.fstat(fd)
        _require_regular(st)  # replaced between stat() and open()
        if st.st_size > limit:
            raise FileProblem(f"is {st.st_size} bytes, more than the {limit} allowed")
        chunks: list[bytes] = []
        size = 0
        while size <= limit:  # st_size can lie (a growing file, /proc): read at most limit + 1
            chunk = os.read(fd, limit + 1 - size)
            if not chunk:
                break
            chunks.append(chunk)
            size += len(chunk)
    except OSError as err:
        raise FileProblem(f"cannot read it ({err.strerror or err})") from None
    finally:
        os.close(fd)
    if size > limit:
        raise FileProblem(f"is more than the {limit} bytes allowed")
    return SmallFile(b"".join(chunks), st.st_mode, st.st_uid)


def check_serial_device(path: str) -> None:
    """Refuse an existing ``path`` that cannot be a serial port (stat only, never opened).

    A missing path passes (the caller's open reports it: a device may appear later), and so
    do paths stat() cannot look at for another reason (the open says why).  Raises
    :class:`FileProblem` for a loop of symbolic links and for anything but a character
    device."""
    try:
        st = os.stat(path)
    except OSError as err:
        if err.errno == errno.ELOOP:
            raise FileProblem("is a loop of symbolic links") from None
        return
    if not stat.S_ISCHR(st.st_mode):
        kind = "a regular file" if stat.S_ISREG(st.st_mode) else _kind(st.st_mode)
        raise FileProblem(f"is {kind}, not a serial device")


def not_a_terminal(err: BaseException) -> bool:
    """Whether ``err`` (or an error it came from) is ENOTTY: the port opened is a file or
    a device that is no terminal, such as ``/dev/null`` (pyserial wraps termios' error)."""
    seen: BaseException | None = err
    for _ in range(8):  # the cause/context chain is short; never loop on a cycle
        if seen is None:
            return False
        code = getattr(seen, "errno", None)
        if code is None and seen.args and isinstance(seen.args[0], int):
            code = seen.args[0]  # termios.error(errno, message)
        if code == errno.ENOTTY:
            return True
        seen = seen.__cause__ or seen.__context__
    return False


__all__ = [
    "FileMissing",
    "FileProblem",
    "SmallFile",
    "check_serial_device",
    "not_a_terminal",
    "read_small_file",
]
