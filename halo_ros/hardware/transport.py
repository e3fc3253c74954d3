"""One transport interface over both wire protocols and every link kind.

A :class:`Transport` is a byte link (UDP, TCP, a serial device or a pty) plus a codec (MAVLink 2 or
the framed serial protocol). The bridge node, the board emulator and the tests only call
``send(msg)`` / ``receive(timeout)`` and read ``stats``; which protocol and link run is a setting.

Link URLs (``open_link``):

| URL | meaning |
|---|---|
| ``udpin:HOST:PORT`` (``udp:``) | bind; reply to the latest sender (port 0 = any free port) |
| ``udpout:HOST:PORT`` | send to HOST:PORT from an ephemeral port, replies come back there |
| ``tcp:HOST:PORT`` | TCP client, reconnects every 0.5 s while the server is away |
| ``tcpin:HOST:PORT`` | TCP server, one client at a time (a new client replaces the old) |
| ``serial:DEV[:BAUD]``, ``DEV[:BAUD]`` | serial device / pty slave, raw 8N1, 921600 default |
| ``fd:N`` | an already-open file descriptor (e.g. a pty master) |

Serial devices are reopened every 1 s while absent; :class:`PtyLink` makes a pty (the emulator's
serial end) and :class:`MemoryLink` an in-process pair without sockets.

Either protocol runs over any link (the node maps ``transport: mavlink`` to ``mavlink_url`` and
``transport: serial`` to ``serial_port`` + ``serial_baud``). Nothing here imports rclpy.
"""

from __future__ import annotations

import contextlib
import errno
import os
import select
import socket
import termios
import threading
import time
import tty
from dataclasses import dataclass
from pathlib import Path

from halo_ros.hardware.protocols.base import Codec, CodecStats
from halo_ros.hardware.protocols.mavlink import MavlinkCodec, signing_key
from halo_ros.hardware.protocols.messages import ROLE_BOARD, ROLE_BRIDGE, Message
from halo_ros.hardware.protocols.serialframe import SerialCodec

DEFAULT_BAUD = 921600
_READ_SIZE = 65536


class LinkError(ValueError):
    """A link URL is malformed."""


def _host_port(rest: str, url: str) -> tuple[str, int]:
    host, sep, port = rest.rpartition(":")
    if not sep or not port.isdigit():
        raise LinkError(f"{url!r}: expected HOST:PORT")
    return host or "127.0.0.1", int(port)


class Link:
    """A byte link. ``read`` waits up to ``timeout`` s and returns the chunks received
    (one per datagram for UDP); ``write`` returns False when the bytes could not be sent."""

    datagram = False
    #: Seconds without input after which a pending partial frame is dropped (stream links).
    idle_flush = 0.05

    def __init__(self) -> None:
        self.tx_errors = 0
        self.closed = False

    def fds(self) -> list[int]:
        return []

    def read(self, timeout: float) -> list[bytes]:
        raise NotImplementedError

    def write(self, data: bytes) -> bool:
        raise NotImplementedError

    def close(self) -> None:
        self.closed = True

    def describe(self) -> str:
        return type(self).__name__

    def _wait(self, timeout: float) -> list[int]:
        fds = self.fds()
        if not fds:
            time.sleep(max(0.0, min(timeout, 0.05)))
            return []
        try:
            ready, _, _ = select.select(fds, [], [], max(0.0, timeout))
        except (OSError, ValueError):  # closed underneath us
            return []
        return ready


class UdpLink(Link):
    """UDP: ``bind`` (udpin, replies go to the latest sender) or ``connect_to`` (udpout)."""

    datagram = True

    def __init__(self, bind: tuple[str, int] | None = None,
                 connect_to: tuple[str, int] | None = None) -> None:
        super().__init__()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        if bind is not None:
            self.sock.bind(bind)
        else:
            self.sock.bind(("0.0.0.0" if connect_to and connect_to[0] not in ("127.0.0.1",
                            "localhost") else "127.0.0.1", 0))
        self.sock.setblocking(False)
        self.peer = connect_to
        self.fixed_peer = connect_to is not None

    @property
    def address(self) -> tuple[str, int]:
        """The bound (host, port)."""
        return self.sock.getsockname()

    def fds(self) -> list[int]:
        return [] if self.closed else [self.sock.fileno()]

    def read(self, timeout: float) -> list[bytes]:
        if not self._wait(timeout):
            return []
        out = []
        while True:
            try:
                data, addr = self.sock.recvfrom(_READ_SIZE)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break
            if not self.fixed_peer:
                self.peer = addr
            out.append(data)
        return out

    def write(self, data: bytes) -> bool:
        if self.peer is None or self.closed:
            self.tx_errors += 1
            return False
        try:
            self.sock.sendto(data, self.peer)
            return True
        except OSError:
            self.tx_errors += 1
            return False

    def close(self) -> None:
        super().close()
        self.sock.close()

    def describe(self) -> str:
        return f"udp {self.address[0]}:{self.address[1]} -> {self.peer}"


class TcpLink(Link):
    """TCP client (``server=False``, reconnecting) or single-client server (``server=True``)."""

    def __init__(self, addr: tuple[str, int], server: bool = False) -> None:
        super().__init__()
        self.addr, self.server = addr, server
        self.conn: socket.socket | None = None
        self.listener: socket.socket | None = None
        self._next_try = 0.0
        self.disconnects = 0
        if server:
            self.listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self.listener.bind(addr)
            self.listener.listen(1)
            self.listener.setblocking(False)

    @property
    def address(self) -> tuple[str, int]:
        return self.listener.getsockname() if self.listener else self.addr

    def _drop(self) -> None:
        if self.conn is not None:
            with contextlib.suppress(OSError):
                self.conn.close()
            self.conn = None
            self.disconnects += 1

    def _ensure(self) -> None:
        if self.conn is not None or self.server or self.closed:
            return
        now = time.monotonic()
        if now < self._next_try:
            return
        self._next_try = now + 0.5
        try:
            conn = socket.create_connection(self.addr, timeout=0.2)
        except OSError:
            return
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        conn.setblocking(False)
        self.conn = conn

    def fds(self) -> list[int]:
        if self.closed:
            return []
        out = [self.conn.fileno()] if self.conn is not None else []
        if self.listener is not None:
            out.append(self.listener.fileno())
        return out

    def read(self, timeout: float) -> list[bytes]:
        self._ensure()
        ready = self._wait(timeout)
        if self.listener is not None and self.listener.fileno() in ready:
            try:
                conn, _ = self.listener.accept()
                self._drop()
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                conn.setblocking(False)
                self.conn = conn
            except OSError:
                pass
            return []
        if self.conn is None or self.conn.fileno() not in ready:
            return []
        try:
            data = self.conn.recv(_READ_SIZE)
        except (BlockingIOError, InterruptedError):
            return []
        except OSError:
            self._drop()
            return []
        if not data:
            self._drop()
            return []
        return [data]

    def write(self, data: bytes) -> bool:
        self._ensure()
        if self.conn is None:
            self.tx_errors += 1
            return False
        try:
            self.conn.sendall(data)
            return True
        except BlockingIOError:
            self.tx_errors += 1  # kernel buffer full: drop rather than block the caller
            return False
        except OSError:
            self._drop()
            self.tx_errors += 1
            return False

    def close(self) -> None:
        super().close()
        self._drop()
        if self.listener is not None:
            self.listener.close()

    def describe(self) -> str:
        kind = "tcpin" if self.server else "tcp"
        return f"{kind} {self.address[0]}:{self.address[1]}"


_BAUDS = {b: getattr(termios, f"B{b}") for b in (9600, 19200, 38400, 57600, 115200, 230400,
                                                 460800, 500000, 576000, 921600, 1000000,
                                                 1500000, 2000000, 3000000)
          if hasattr(termios, f"B{b}")}


def configure_raw(fd: int, baud: int | None = None) -> None:
    """Raw 8N1, no flow control, non-blocking reads; set the speed when ``baud`` is given."""
    tty.setraw(fd)
    attrs = termios.tcgetattr(fd)
    attrs[0] &= ~(termios.IXON | termios.IXOFF | termios.IXANY | termios.ICRNL)
    attrs[2] |= termios.CLOCAL | termios.CREAD
    attrs[2] &= ~termios.CRTSCTS
    attrs[3] &= ~(termios.ECHO | termios.ICANON | termios.ISIG | termios.IEXTEN)
    if baud is not None:
        speed = _BAUDS.get(baud)
        if speed is None:
            raise LinkError(f"unsupported baud rate {baud}")
        attrs[4] = attrs[5] = speed
    termios.tcsetattr(fd, termios.TCSANOW, attrs)


class FdLink(Link):
    """A byte stream on a file descriptor (serial device, pty master or slave)."""

    def __init__(self, fd: int | None = None, path: str | None = None,
                 baud: int | None = DEFAULT_BAUD, owns_fd: bool = True) -> None:
        super().__init__()
        self.fd, self.path, self.baud, self.owns_fd = fd, path, baud, owns_fd
        self._next_try = 0.0
        if baud:
            self.idle_flush = max(0.05, 20 * 300 * 10 / baud)
        if fd is None:
            self._open()

    def _open(self) -> None:
        now = time.monotonic()
        if self.path is None or self.closed or now < self._next_try:
            return
        self._next_try = now + 1.0
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        except OSError:
            return
        try:
            if os.isatty(fd):
                configure_raw(fd, self.baud)
        except (termios.error, LinkError):
            os.close(fd)
            raise
        self.fd = fd

    def _lost(self) -> None:
        if self.fd is not None and self.owns_fd and self.path is not None:
            with contextlib.suppress(OSError):
                os.close(self.fd)
            self.fd = None

    def fds(self) -> list[int]:
        if self.fd is None:
            self._open()
        return [] if self.fd is None or self.closed else [self.fd]

    def read(self, timeout: float) -> list[bytes]:
        if not self._wait(timeout) or self.fd is None:
            return []
        try:
            data = os.read(self.fd, _READ_SIZE)
        except (BlockingIOError, InterruptedError):
            return []
        except OSError as exc:
            if exc.errno == errno.EIO:  # pty peer closed: wait for it to come back
                self._lost()
                time.sleep(min(timeout, 0.05))
            return []
        if not data:  # hang-up (the other end of a pty closed)
            self._lost()
            time.sleep(min(timeout, 0.05))
            return []
        return [data]

    def write(self, data: bytes) -> bool:
        if self.fd is None:
            self._open()
        if self.fd is None or self.closed:
            self.tx_errors += 1
            return False
        try:
            view = memoryview(data)
            deadline = time.monotonic() + 0.05
            while view:
                try:
                    k = os.write(self.fd, view)
                    view = view[k:]
                except BlockingIOError:
                    if time.monotonic() > deadline:
                        self.tx_errors += 1
                        return False
                    select.select([], [self.fd], [], 0.005)
            return True
        except OSError:
            self.tx_errors += 1
            self._lost()
            return False

    def close(self) -> None:
        super().close()
        if self.fd is not None and self.owns_fd:
            with contextlib.suppress(OSError):
                os.close(self.fd)
        self.fd = None

    def describe(self) -> str:
        return f"serial {self.path or f'fd {self.fd}'} @ {self.baud or '-'} baud"


class PtyLink(FdLink):
    """The master side of a new pseudo-terminal; the peer opens ``slave_path``.

    The slave is kept open (raw mode) so reading the master never fails while the peer is away;
    with ``symlink`` a symbolic link to the slave is (re)created at that path.
    """

    def __init__(self, symlink: str | None = None) -> None:
        master, slave = os.openpty()
        configure_raw(slave)
        configure_raw(master)
        os.set_blocking(master, False)
        self.slave_fd = slave
        self.slave_path = os.ttyname(slave)
        self.symlink = symlink
        if symlink:
            link = Path(symlink)
            with contextlib.suppress(FileNotFoundError):
                if link.is_symlink() or link.exists():
                    link.unlink()
            link.symlink_to(self.slave_path)
        super().__init__(fd=master, baud=None)

    def close(self) -> None:
        super().close()
        with contextlib.suppress(OSError):
            os.close(self.slave_fd)
        if self.symlink:
            with contextlib.suppress(OSError):
                if os.readlink(self.symlink) == self.slave_path:
                    os.unlink(self.symlink)

    def describe(self) -> str:
        return f"pty {self.slave_path}" + (f" (link {self.symlink})" if self.symlink else "")


class MemoryLink(Link):
    """In-process datagram link; :meth:`pair` returns two connected ends (no sockets)."""

    datagram = True

    def __init__(self) -> None:
        super().__init__()
        self.peer: MemoryLink | None = None
        self._queue: list[bytes] = []
        self._cv = threading.Condition()

    @classmethod
    def pair(cls) -> tuple[MemoryLink, MemoryLink]:
        a, b = cls(), cls()
        a.peer, b.peer = b, a
        return a, b

    def _push(self, data: bytes) -> None:
        with self._cv:
            self._queue.append(bytes(data))
            self._cv.notify()

    def read(self, timeout: float) -> list[bytes]:
        with self._cv:
            if not self._queue and not self.closed:
                self._cv.wait(max(0.0, timeout))
            out, self._queue = self._queue, []
        return out

    def write(self, data: bytes) -> bool:
        if self.closed or self.peer is None or self.peer.closed:
            self.tx_errors += 1
            return False
        self.peer._push(data)
        return True

    def close(self) -> None:
        super().close()
        with self._cv:
            self._cv.notify_all()

    def describe(self) -> str:
        return "memory"


def open_link(url: str) -> Link:
    """A :class:`Link` for ``url`` (see the module docstring)."""
    scheme, sep, rest = url.partition(":")
    if sep and scheme in ("udpin", "udp"):
        return UdpLink(bind=_host_port(rest, url))
    if sep and scheme == "udpout":
        return UdpLink(connect_to=_host_port(rest, url))
    if sep and scheme in ("tcp", "tcpin"):
        return TcpLink(_host_port(rest, url), server=scheme == "tcpin")
    if sep and scheme == "fd":
        if not rest.isdigit():
            raise LinkError(f"{url!r}: expected fd:N")
        return FdLink(fd=int(rest), baud=None, owns_fd=False)
    if sep and scheme == "serial":
        url = rest
    if not url.startswith("/"):
        raise LinkError(f"{url!r}: unknown link (udpin:, udpout:, tcp:, tcpin:, serial:, fd:, "
                        f"or a /dev path)")
    path, baud = url, DEFAULT_BAUD
    for delim in (",", ":"):
        head, sep2, tail = url.rpartition(delim)
        if sep2 and tail.isdigit():
            path, baud = head, int(tail)
            break
    if baud not in _BAUDS:
        raise LinkError(f"{url!r}: unsupported baud rate {baud}")
    return FdLink(path=path, baud=baud)


class Transport:
    """A link plus a codec: thread-safe ``send``, ``receive`` for one reader thread."""

    def __init__(self, link: Link, codec: Codec, protocol: str = "") -> None:
        self.link, self.codec, self.protocol = link, codec, protocol
        self._lock = threading.Lock()
        self._last_rx = time.monotonic()

    @property
    def stats(self) -> CodecStats:
        return self.codec.stats

    @property
    def tx_errors(self) -> int:
        return self.link.tx_errors

    def send(self, msg: Message) -> bool:
        """Encode and write one message; False when the link could not take it."""
        with self._lock:
            return self.link.write(self.codec.encode(msg))

    def send_raw(self, data: bytes) -> bool:
        """Write bytes as they are, between whole frames (fault injection in tests)."""
        with self._lock:
            return self.link.write(data)

    def send_all(self, msgs: list[Message]) -> int:
        """Send several messages; returns how many were written."""
        return sum(1 for m in msgs if self.send(m))

    def receive(self, timeout: float) -> list[Message]:
        """Wait up to ``timeout`` s for input; return every good message decoded."""
        out: list[Message] = []
        chunks = self.link.read(timeout)
        now = time.monotonic()
        for chunk in chunks:
            out.extend(self.codec.decode(chunk))
            if self.link.datagram:
                out.extend(self.codec.flush())
        if chunks:
            self._last_rx = now
        elif not self.link.datagram and now - self._last_rx > self.link.idle_flush:
            out.extend(self.codec.flush())
            self._last_rx = now
        return out

    def close(self) -> None:
        self.link.close()

    def describe(self) -> str:
        return f"{self.protocol} over {self.link.describe()}"


@dataclass(frozen=True)
class TransportSettings:
    """What :func:`open_transport` needs. ``protocol``: 'mavlink' or 'serial'. ``role``: which
    end this is (ROLE_BRIDGE / ROLE_BOARD). ids and ``signing_key`` only matter for MAVLink."""

    protocol: str = "mavlink"
    url: str = "udpout:127.0.0.1:14600"
    role: int = ROLE_BRIDGE
    n: int = 8
    system_id: int = 1
    component_id: int = 191
    peer_system: int | None = 1
    peer_component: int | None = 140
    signing_key: str = ""
    actuator_group: int = 0


def make_codec(s: TransportSettings) -> Codec:
    """The codec of ``s.protocol``."""
    if s.protocol == "mavlink":
        return MavlinkCodec(s.system_id, s.component_id, s.peer_system, s.peer_component,
                            role=s.role, n=s.n, key=signing_key(s.signing_key),
                            actuator_group=s.actuator_group)
    if s.protocol == "serial":
        return SerialCodec()
    raise LinkError(f"unknown protocol {s.protocol!r} (mavlink | serial)")


def open_transport(s: TransportSettings, link: Link | None = None) -> Transport:
    """Open the link (unless given) and pair it with the protocol's codec."""
    codec = make_codec(s)
    return Transport(link if link is not None else open_link(s.url), codec, s.protocol)


__all__ = ["ROLE_BOARD", "ROLE_BRIDGE", "FdLink", "Link", "LinkError", "MemoryLink", "PtyLink",
           "TcpLink", "Transport", "TransportSettings", "UdpLink", "make_codec", "open_link",
           "open_transport"]
