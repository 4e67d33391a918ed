"""UDP bus: one datagram per frame, by multicast, broadcast or unicast fan-out.

Modes:

``multicast`` (default)
    Every robot joins ``group`` on the local address ``interface`` and sends to
    ``group:port``.  With the default ``interface`` 127.0.0.1 and TTL 0 all
    robot processes of a mock swarm share one host: Linux ``lo`` has no
    MULTICAST flag, but setting ``IP_MULTICAST_IF`` and the membership to
    127.0.0.1 routes group traffic over ``lo`` anyway (verified on the
    development machine; see ``docs/wire-format.md``).  Set ``interface`` to a
    LAN address (TTL then defaults to 1) to span machines.
``broadcast``
    Send to ``broadcast_address:port`` (127.255.255.255 stays on the host).
``unicast``
    Send one datagram to each ``peers`` entry ``"a.b.c.d:port"``; each robot
    listens on ``interface:port``.  For networks without multicast.

Per-sender groups (``groups: per_sender``, multicast only): robot *i* sends to
its own group ``group + 1 + i`` (e.g. 239.77.0.0 + 1 + 3 = 239.77.0.4), and a robot
joins only the groups of the robots it was told to hear (:meth:`UdpBus.subscribe`,
its configured neighbours): the kernel then delivers a robot only its
neighbours' frames, so a swarm's receive cost grows with N·k instead of N².
The base ``group`` itself is the swarm's command group: every robot joins it from
the moment its bus opens (idle or running), and the lab sends its START/STOP
commands there (:func:`command_options`), so a robot hears commands whatever its
``groups`` setting; no robot sends state frames to it.
Each subscribed sender gets its own socket bound to ``(group + j, port)``: one
membership per socket (far below ``net.ipv4.igmp_max_memberships``, 20 by
default, whatever k is), and the kernel finds a frame's few receivers by address
instead of testing every socket on the port (``bench/bench_groups.py``).  Robots
that need every sender (all-to-all) are better served by the shared group.

Multicast and broadcast sockets bind the group/broadcast address with
``SO_REUSEADDR``/``SO_REUSEPORT`` so many robot processes share one port, and
hear their own frames looped back (the decoder drops them as ``own``).

Receive path (Linux): a frame is read with a plain ``recv_into``, about half
the cost of a ``recvmsg`` that brings the kernel timestamp as ancillary data
(``bench/bench_flood.py --micro``), so junk costs little under a flood.  The
arrival time is fetched afterwards, only for frames that pass the decoder's
header checks, with the ``SIOCGSTAMPNS`` ioctl (the stamp of the last datagram
read).  ``SO_MEMINFO`` gives the bytes queued, the buffer size and the socket's
drop counter (the one ``SO_RXQ_OVFL`` would put in ancillary data on every
read): :meth:`UdpBus.rx_queue` and ``stats["kernel_drops"]``.  The receive
buffer defaults to 4 MiB asked (``rcvbuf``), which the kernel doubles and caps
at ``net.core.rmem_max``.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import errno
import fcntl
import ipaddress
import logging
import socket
import threading
import time
from collections.abc import Collection
from typing import Literal

from marabunta.comms import udp_sockets
from marabunta.comms.base import Bus, RxQueue, is_transient
from marabunta.comms.udp_sockets import MEMINFO as _MEMINFO
from marabunta.comms.udp_sockets import SIOCGSTAMPNS as _SIOCGSTAMPNS
from marabunta.comms.udp_sockets import SO_MEMINFO as _SO_MEMINFO
from marabunta.comms.udp_sockets import TIMESPEC as _TIMESPEC
from marabunta.errors import CommsError, DeviceUnavailable
from marabunta.schema import Invalid

log = logging.getLogger(__name__)

DEFAULT_GROUP = "239.255.77.77"
"""Administratively scoped (RFC 2365) group: never routed off a site."""
DEFAULT_PORT = 47800
MAX_DATAGRAM = 65535
DEFAULT_RCVBUF = 4 << 20
"""Receive buffer asked for by default (bytes); Linux doubles it, capped by rmem_max."""

Mode = Literal["multicast", "broadcast", "unicast"]
_LAST_MULTICAST = int(ipaddress.IPv4Address("239.255.255.255"))

MAX_RCVBUF = 1 << 28
"""Largest ``rcvbuf`` accepted (256 MiB); Linux caps the buffer at ``net.core.rmem_max``."""

#: errno at open -> (setting at fault, why a restart may fix it): exit 75, not 2
_RETRYABLE_OPEN_ERRNOS: dict[int, tuple[str, str]] = {
    errno.EADDRINUSE: ("port", "another process holds it: is this robot already running?"),
    errno.EADDRNOTAVAIL: ("interface", "no network interface has this address yet"),
    errno.ENODEV: ("interface", "no such network device yet"),
    errno.ENETDOWN: ("interface", "the network is down"),
    errno.ENETUNREACH: ("interface", "the network is unreachable"),
}
#: errno at open -> setting at fault, for failures a restart cannot fix (exit 2)
_OPEN_ERRNO_KEYS: dict[int, str] = {errno.EACCES: "port", errno.EPERM: "port"}


def _ipv4(text: str) -> ipaddress.IPv4Address | None:
    try:
        return ipaddress.IPv4Address(text)
    except ValueError:
        return None


def parse_peer(text: str) -> tuple[str, int]:
    """``"a.b.c.d:port"`` -> ``(host, port)``; raise ``ValueError`` if malformed."""
    host, sep, port_text = text.rpartition(":")
    if not sep or _ipv4(host) is None or not port_text.isdigit():
        raise ValueError(f"must look like 'a.b.c.d:port' (IPv4 literal), got {text!r}")
    port = int(port_text)
    if not 1 <= port <= 65535:
        raise ValueError(f"port must be in 1..65535, got {text!r}")
    return host, port


@dataclasses.dataclass(frozen=True)
class UdpOptions:
    """Options of the ``udp`` backend (``comms.settings``)."""

    mode: Mode = "multicast"
    group: str = DEFAULT_GROUP
    port: int = DEFAULT_PORT
    interface: str = "127.0.0.1"
    ttl: int | None = None
    broadcast_address: str = "127.255.255.255"
    peers: tuple[str, ...] = ()
    rcvbuf: int = DEFAULT_RCVBUF
    groups: Literal["shared", "per_sender"] = "shared"

    def check(self) -> None:
        if not 1 <= self.port <= 65535:
            raise Invalid("port", f"must be in 1..65535, got {self.port!r}")
        if _ipv4(self.interface) is None:
            raise Invalid("interface", f"must be an IPv4 address, got {self.interface!r}")
        group = _ipv4(self.group)
        if group is None or not group.is_multicast:
            raise Invalid("group", f"must be an IPv4 multicast address, got {self.group!r}")
        if _ipv4(self.broadcast_address) is None:
            raise Invalid(
                "broadcast_address", f"must be an IPv4 address, got {self.broadcast_address!r}"
            )
        if self.ttl is not None and not 0 <= self.ttl <= 255:
            raise Invalid("ttl", f"must be in 0..255, got {self.ttl!r}")
        if not 0 <= self.rcvbuf <= MAX_RCVBUF:
            raise Invalid(
                "rcvbuf",
                f"must be a byte count from 0 (OS default) to {MAX_RCVBUF}, got {self.rcvbuf!r}",
            )
        for i, peer in enumerate(self.peers):
            try:
                parse_peer(peer)
            except ValueError as err:
                raise Invalid(f"peers[{i}]", str(err)) from None
        if self.mode == "unicast" and not self.peers:
            raise Invalid("peers", "must list at least one 'host:port' in unicast mode")
        if self.groups == "per_sender" and self.mode != "multicast":
            raise Invalid("groups", f"per_sender needs mode: multicast, not {self.mode}")

    def check_swarm(self, robot_ids: Collection[int]) -> None:
        """What depends on the whole swarm (config.py calls this with its robot ids): with
        per-sender groups, every robot's group ``group + 1 + id`` must be a multicast address
        (:meth:`sender_group`)."""
        if self.groups != "per_sender" or not robot_ids:
            return
        top = max(robot_ids)
        last = int(ipaddress.IPv4Address(self.group)) + 1 + top
        if last > _LAST_MULTICAST:
            highest = ipaddress.IPv4Address(_LAST_MULTICAST - 1 - top)
            raise Invalid(
                "group",
                f"{self.group} + 1 + robot id {top} is past 239.255.255.255 (per_sender: robot i "
                f"sends to group + 1 + i, the group itself carries the lab's commands); choose "
                f"a group of at most {highest}",
            )

    def sender_group(self, robot_id: int) -> str:
        """The multicast group robot ``robot_id`` sends to with per-sender groups:
        ``group + 1 + robot_id`` (``group`` itself carries the lab's commands)."""
        address = int(ipaddress.IPv4Address(self.group)) + 1 + robot_id
        if address > _LAST_MULTICAST:
            raise CommsError(
                f"udp per_sender groups: group {self.group} + 1 + robot id {robot_id} "
                "is past 239.255.255.255; choose a lower group"
            )
        return str(ipaddress.IPv4Address(address))

    @property
    def effective_ttl(self) -> int:
        """Multicast TTL: ``ttl``, else 0 on a loopback interface (stay on host), else 1."""
        if self.ttl is not None:
            return self.ttl
        address = _ipv4(self.interface)
        return 0 if address is not None and address.is_loopback else 1


class UdpBus(Bus):
    """Bus over UDP sockets; see the module docstring for the modes."""

    Options = UdpOptions
    options: UdpOptions

    def __init__(self, robot_id: int, options: UdpOptions | None = None) -> None:
        super().__init__(robot_id, options)
        opts = self.options
        self._buf = bytearray(MAX_DATAGRAM)
        self._state_lock = threading.Lock()
        self._readers = 0
        self._released = False
        self._wake_r, self._wake_w = socket.socketpair()
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
        self._poller = udp_sockets.Poller()
        #: receiving sockets: [self._sock], or one per subscribed sender (per-sender groups)
        self._rx: list[socket.socket] = []
        self._by_sender: dict[int, socket.socket] = {}
        #: per-sender groups: the socket on the base group, where the lab's commands arrive
        self._command_sock: socket.socket | None = None
        #: frames read from several ready sockets at once, with the socket each came from
        self._ready: collections.deque[tuple[bytes, int]] = collections.deque()
        #: the receiving sockets by descriptor (the poller's answer)
        self._rx_by_fd: dict[int, socket.socket] = {}
        self._timestamps = self._meminfo = False
        try:
            self._setup(opts)
        except OSError as err:
            self._release()
            where = (
                f"udp {opts.mode} bus of robot {robot_id} cannot open port {opts.port} "
                f"on {opts.interface}: {err.strerror or err}"
            )
            retry = _RETRYABLE_OPEN_ERRNOS.get(err.errno or 0)
            if retry is not None:
                raise DeviceUnavailable(f"{where}; {retry[1]}", key=retry[0]) from err
            raise CommsError(where, key=_OPEN_ERRNO_KEYS.get(err.errno or 0, "")) from err
        try:
            self._destinations = self._compute_destinations(opts)
        except CommsError:
            self._release()
            raise
        log.debug("robot %d: udp %s bus on %s", robot_id, opts.mode, self.address)

    def _setup(self, opts: UdpOptions) -> None:
        sock = self._sock
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        udp_sockets.configure(sock, opts)
        self.rcvbuf = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        self._fd = sock.fileno()  # the socket of the frame read last (for its stamp)
        self._timespec = bytearray(_TIMESPEC.size)
        self._timestamps = udp_sockets.enable_timestamps(sock)
        self._meminfo = udp_sockets.has_meminfo(sock)
        if self._meminfo:
            self.stats["kernel_drops"] = 0
        if opts.groups == "shared":
            self._add_rx(sock)
        elif opts.mode == "multicast":  # per-sender groups: hear commands from the start
            self._command_sock = self._open_group_socket(opts.group)
            self._add_rx(self._command_sock)
        self._poller.register(self._wake_r)

    def _add_rx(self, sock: socket.socket) -> None:
        self._rx.append(sock)
        self._rx_by_fd[sock.fileno()] = sock
        self._poller.register(sock)

    def _remove_rx(self, sock: socket.socket) -> None:  # (before it is closed)
        self._poller.unregister(sock)
        self._rx.remove(sock)
        del self._rx_by_fd[sock.fileno()]

    def _open_sender_socket(self, sender: int) -> socket.socket:
        """A socket bound to ``sender``'s group that receives only that group."""
        return self._open_group_socket(self.options.sender_group(sender))

    def _open_group_socket(self, group: str) -> socket.socket:
        return udp_sockets.open_group_socket(self.options, group, timestamps=self._timestamps)

    def subscribe(self, senders: Collection[int]) -> bool:
        """Per-sender groups: receive exactly ``senders``' frames (True); shared: no-op (False)."""
        if self.options.groups != "per_sender":
            return False
        with self._state_lock:
            self._require_open()
            wanted = set(senders) - {self.robot_id}
            for sender in sorted(set(self._by_sender) - wanted):
                sock = self._by_sender.pop(sender)
                self._remove_rx(sock)
                sock.close()
            for sender in sorted(wanted - set(self._by_sender)):
                try:
                    sock = self._open_sender_socket(sender)
                except OSError as err:
                    raise CommsError(
                        f"udp bus of robot {self.robot_id}: cannot join the group of robot "
                        f"{sender} ({self.options.sender_group(sender)}): {err}"
                    ) from err
                self._by_sender[sender] = sock
                self._add_rx(sock)
            self._ready.clear()
        return True

    def _compute_destinations(self, opts: UdpOptions) -> list[tuple[str, int]]:
        if opts.mode == "multicast":
            if opts.groups == "per_sender":
                return [(opts.sender_group(self.robot_id), opts.port)]
            return [(opts.group, opts.port)]
        if opts.mode == "broadcast":
            return [(opts.broadcast_address, opts.port)]
        me = (opts.interface, opts.port)
        return [p for p in (parse_peer(text) for text in opts.peers) if p != me]

    @property
    def address(self) -> tuple[str, int]:
        """Local address the socket is bound to."""
        host, port = self._sock.getsockname()[:2]
        return str(host), int(port)

    def _transmit(self, data: bytes, destination: tuple[str, int]) -> None:
        self._sock.sendto(data, destination)

    def _send(self, data: bytes) -> None:
        """One datagram to each destination; the first failure is raised after all tried."""
        failure: OSError | None = None
        for destination in self._destinations:
            try:
                self._transmit(data, destination)
            except OSError as err:
                if failure is None:
                    host, port = destination
                    failure = OSError(err.errno, f"send to {host}:{port}: {err.strerror or err}")
        if failure is not None:
            raise failure

    def recv_timed(self, timeout: float | None = None) -> tuple[bytes, float | None] | None:
        """Next datagram with the kernel's arrival time (wall clock, s) where available."""
        with self._state_lock:
            self._require_open()
            self._readers += 1
        try:
            return super().recv_timed(timeout)
        finally:
            with self._state_lock:
                self._readers -= 1
                release = self._closed and self._readers == 0
            if release:
                self._release()

    def _read(self) -> tuple[bytes, float | None]:
        data = self._read_one()
        return data, self._stamp()

    def _read_one(self) -> bytes:
        """One queued datagram; ``BlockingIOError`` if none.  Remembers its socket."""
        data = self._take()
        if data is None:
            raise BlockingIOError
        return data

    def _take(self) -> bytes | None:
        """One queued datagram, or None if none (several sockets); a single socket's
        ``recv_into`` raises ``BlockingIOError`` instead.  Remembers its socket."""
        rx = self._rx
        if len(rx) == 1:
            sock = rx[0]
            n = sock.recv_into(self._buf)
            self._fd = sock.fileno()
            return bytes(self._buf[:n])
        # several sockets (per-sender groups): one datagram from each ready one, found by
        # one epoll call instead of a failing read on every socket.  Reading each socket
        # once per batch keeps its SIOCGSTAMPNS the arrival of the datagram taken from it.
        ready = self._ready
        if not ready:
            _read_each(self._poller.ready(0), self._rx_by_fd, self._buf, ready)
            if not ready:
                return None
        data, self._fd = ready.popleft()
        return data

    def _stamp(self) -> float | None:
        """Kernel arrival time of the last datagram read (real wall clock), if known."""
        if not self._timestamps or self._closed:
            return None
        try:  # into a reused buffer: half the cost of a new bytes object per call
            fcntl.ioctl(self._fd, _SIOCGSTAMPNS, self._timespec, True)
        except (OSError, ValueError):
            return None
        sec, nsec = _TIMESPEC.unpack(self._timespec)
        return sec + nsec * 1e-9

    def recv_nowait(self) -> bytes | None:
        """The next queued datagram or ``None``: one ``recv_into`` (see :meth:`Bus.recv_nowait`)."""
        if self._closed:
            self._require_open()
        try:
            data = self._take()
        except (BlockingIOError, InterruptedError):
            return None
        except OSError as err:
            self._require_open()
            if not is_transient(err):
                raise CommsError(f"udp bus of robot {self.robot_id}: recv: {err}") from err
            self.stats["recv_errors"] += 1
            return None
        if data is not None:
            self.stats["received"] += 1
        return data

    def arrival(self) -> float | None:
        """Kernel arrival time of the frame :meth:`recv_nowait` returned last (one ioctl)."""
        return self._stamp()

    def rx_queue(self) -> RxQueue | None:
        """Bytes queued / buffer size, and the kernel's drops (SO_MEMINFO); with several
        receiving sockets the fullest one's fill and the drops of all."""
        if not self._meminfo or self._closed or not self._rx:
            return None
        fill, drops = 0.0, 0
        try:
            for sock in self._rx:
                info = _MEMINFO.unpack(
                    sock.getsockopt(socket.SOL_SOCKET, _SO_MEMINFO, _MEMINFO.size)
                )
                fill = max(fill, info[0] / max(1, info[1]))
                drops += info[8]
        except (OSError, ValueError):
            return None
        self.stats["kernel_drops"] = drops
        return RxQueue(fill, drops)

    def _recv(self, timeout: float | None) -> tuple[bytes, float | None] | None:
        deadline = None if timeout is None else time.monotonic() + max(0.0, timeout)
        while True:
            try:
                got = self._read()
            except (BlockingIOError, InterruptedError):
                pass
            except OSError as err:
                self._require_open()
                if not is_transient(err):
                    raise CommsError(f"udp bus of robot {self.robot_id}: recv: {err}") from err
                self.stats["recv_errors"] += 1
                log.debug("robot %d: recv error ignored: %s", self.robot_id, err)
            else:
                return got
            wait = None if deadline is None else deadline - time.monotonic()
            if wait is not None and wait <= 0:
                return None
            try:
                self._poller.ready(wait)
            except (OSError, ValueError) as err:
                self._require_open()
                raise CommsError(f"udp bus of robot {self.robot_id}: select: {err}") from err
            self._require_open()

    def _release(self) -> None:
        with self._state_lock:
            if self._released:
                return
            self._released = True
        closers = [self._poller.close, self._sock.close, self._wake_r.close]
        closers += [sock.close for sock in self._by_sender.values()]
        if self._command_sock is not None:
            closers.append(self._command_sock.close)
        for closer in closers:
            with contextlib.suppress(OSError, ValueError, KeyError):
                closer()
        self._wake_w.close()

    def _close(self) -> None:
        # A recv() blocked in another thread is woken and releases the sockets on
        # its way out: closing them under it could leave it asleep in select().
        with contextlib.suppress(OSError):
            self._wake_w.send(b"x")
        with self._state_lock:
            busy = self._readers > 0
        if not busy:
            self._release()


def _read_each(
    fds: list[int],
    by_fd: dict[int, socket.socket],
    buf: bytearray,
    out: collections.deque[tuple[bytes, int]],
) -> None:
    """One datagram from each receiving socket of ``fds`` (others, the wake-up pipe, are
    skipped) into ``out``, with the descriptor it came from."""
    for fd in fds:
        sock = by_fd.get(fd)
        if sock is None:
            continue
        try:
            n = sock.recv_into(buf)
        except (BlockingIOError, InterruptedError):
            continue
        out.append((bytes(buf[:n]), fd))


def command_options(settings: dict[str, object]) -> dict[str, object]:
    """``comms.settings`` for the lab's command sender: with per-sender groups, a bus on
    the shared base group (where every robot listens for commands; the lab's issuer id
    has no group of its own), else the settings as they are."""
    if settings.get("groups") == "per_sender":
        return {**settings, "groups": "shared"}
    return dict(settings)


__all__ = [
    "DEFAULT_GROUP",
    "DEFAULT_PORT",
    "DEFAULT_RCVBUF",
    "MAX_RCVBUF",
    "UdpBus",
    "UdpOptions",
    "command_options",
    "parse_peer",
]
