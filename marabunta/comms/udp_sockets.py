"""The UDP bus's sockets as the kernel sees them: opened, bound and configured per mode.

:class:`~marabunta.comms.udp.UdpBus` reads and writes frames; this module sets its
sockets up: the main socket per mode (unicast, multicast with a shared group or a
send-only one, broadcast), one socket per multicast group for per-sender groups, and
the Linux extras the receive path relies on (kernel arrival stamps, ``SO_MEMINFO``;
see the udp module's docstring).  The errors are ``OSError``: the bus turns them into
its own.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import select
import selectors
import socket
import struct
import sys
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from marabunta.comms.udp import UdpOptions

SIOCGSTAMPNS = 0x8907  # Linux SIOCGSTAMPNS_OLD: arrival time of the last datagram read
TIMESPEC = struct.Struct("@ll")  # the ioctl's struct timespec (time_t and long are native)
SO_MEMINFO = 55  # Linux <asm-generic/socket.h>; not exported by Python's socket module
MEMINFO = struct.Struct("9I")  # SK_MEMINFO_*: rmem_alloc, rcvbuf, ..., drops (index 8)


def _reuse(sock: socket.socket) -> None:
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    if hasattr(socket, "SO_REUSEPORT"):
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)


def configure(sock: socket.socket, opts: UdpOptions) -> None:
    """Make ``sock`` the bus's main socket for ``opts.mode``: non-blocking, its receive
    buffer, bound, and (multicast) joined to the shared group or bound send-only."""
    sock.setblocking(False)
    if opts.rcvbuf:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, opts.rcvbuf)
    if opts.mode == "unicast":
        sock.bind((opts.interface, opts.port))
    else:
        _reuse(sock)
    if opts.mode == "multicast":
        iface = socket.inet_aton(opts.interface)
        if opts.groups == "shared":
            sock.bind((opts.group, opts.port))
            mreq = struct.pack("4s4s", socket.inet_aton(opts.group), iface)
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
        else:  # a send-only socket; receiving sockets come with subscribe()
            sock.bind((opts.interface, 0))
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, iface)
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, opts.effective_ttl)
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
    elif opts.mode == "broadcast":
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
        sock.bind((opts.broadcast_address, opts.port))


def enable_timestamps(sock: socket.socket) -> bool:
    """Turn on kernel receive timestamps (Linux): exact arrival times even when the robot
    loop drains its socket only once per tick.  The first SIOCGSTAMPNS turns them on (and
    fails with ENOENT: nothing was received yet).  False where not available."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        fcntl.ioctl(sock.fileno(), SIOCGSTAMPNS, bytes(TIMESPEC.size))
    except OSError as err:
        return err.errno == errno.ENOENT
    return False


def has_meminfo(sock: socket.socket) -> bool:
    """Whether ``SO_MEMINFO`` tells this socket's queue fill and drops (Linux)."""
    if not sys.platform.startswith("linux"):
        return False
    with contextlib.suppress(OSError, struct.error):
        MEMINFO.unpack(sock.getsockopt(socket.SOL_SOCKET, SO_MEMINFO, MEMINFO.size))
        return True
    return False


def open_group_socket(opts: UdpOptions, group: str, *, timestamps: bool) -> socket.socket:
    """A socket bound to multicast ``group`` that receives only that group (with kernel
    stamps turned on when ``timestamps``)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
    try:
        sock.setblocking(False)
        if opts.rcvbuf:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, opts.rcvbuf)
        _reuse(sock)
        sock.bind((group, opts.port))
        mreq = struct.pack("4s4s", socket.inet_aton(group), socket.inet_aton(opts.interface))
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
        if timestamps:  # (the first SIOCGSTAMPNS turns them on)
            with contextlib.suppress(OSError):
                fcntl.ioctl(sock.fileno(), SIOCGSTAMPNS, bytes(TIMESPEC.size))
    except OSError:
        sock.close()
        raise
    return sock


class Poller:
    """The bus's receiving sockets and wake-up pipe, polled by descriptor.

    One ``epoll`` where the platform has one: a batch of the drain costs one system call
    and no per-event bookkeeping, and a blocking wait uses the same descriptor set.
    Elsewhere the :mod:`selectors` module's choice.
    """

    def __init__(self) -> None:
        self._epoll = select.epoll() if hasattr(select, "epoll") else None
        self._selector = selectors.DefaultSelector() if self._epoll is None else None

    def register(self, sock: socket.socket) -> None:
        if self._epoll is not None:
            self._epoll.register(sock.fileno(), select.EPOLLIN)
        else:
            assert self._selector is not None
            self._selector.register(sock, selectors.EVENT_READ)

    def unregister(self, sock: socket.socket) -> None:
        """(Before ``sock`` is closed.)"""
        if self._epoll is not None:
            self._epoll.unregister(sock.fileno())
        else:
            assert self._selector is not None
            self._selector.unregister(sock)

    def ready(self, timeout: float | None) -> list[int]:
        """The descriptors ready to read within ``timeout`` s (None: wait for one)."""
        if self._epoll is not None:
            return [fd for fd, _events in self._epoll.poll(timeout)]
        assert self._selector is not None
        return [key.fd for key, _events in self._selector.select(timeout)]

    def close(self) -> None:
        (self._epoll or self._selector).close()  # type: ignore[union-attr]


__all__ = [
    "MEMINFO",
    "SIOCGSTAMPNS",
    "SO_MEMINFO",
    "TIMESPEC",
    "Poller",
    "configure",
    "enable_timestamps",
    "has_meminfo",
    "open_group_socket",
]
