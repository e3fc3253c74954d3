"""One transport interface over both wire protocols and every link kind.

A :class:`Transport` is a byte link (UDP, TCP, a serial device or a pty) plus a codec (MAVLink 2 or
the framed serial protocol). The bridge node, the board emulator and the tests only call
``send(msg)`` / ``receive(timeout)`` and read ``stats``; which protocol and link run is a setting.

Link URLs (``open_link``):

| URL | meaning |
|---|---|
| ``udpin:HOST:PORT[?peer=H:P]`` (``udp:``) | bind HOST:PORT; talk to the pinned peer (below) |
| ``udpout:HOST:PORT[?bind=IP]`` | to HOST:PORT only, from an ephemeral port on IP (*) |
| ``tcp:HOST:PORT`` | TCP client, reconnects every 0.5 s while the server is away |
| ``tcpin:HOST:PORT`` | TCP server, one client at a time (a new client replaces the old) |
| ``serial:DEV[:BAUD]``, ``DEV[:BAUD]`` | serial device / pty slave, raw 8N1, 921600 default |
| ``fd:N`` | an already-open file descriptor (e.g. a pty master) |

(*) default: the one local address that routes to HOST (never 0.0.0.0); datagrams from any
address but HOST:PORT are dropped.

Serial devices are reopened every 1 s while absent. A device is locked (``flock``) for the link
that opened it: a second link on it is a LinkError at its start (two bridges on one board would
split its frames and interleave their commands), and a reopen waits while another process holds
it (each write meanwhile a ``tx_errors``). :class:`PtyLink` makes a pty (the emulator's
serial end) and :class:`MemoryLink` an in-process pair without sockets.

UDP peer pinning: a datagram link talks to one peer. ``udpout`` and ``udpin ... ?peer=`` have a
configured peer; a plain ``udpin`` pins the first address whose datagram decodes (by a separate
probe codec, so strangers never touch the real codec's sequence or signing state) to a heartbeat
of the other end's role (one frame per datagram, at most 64 bytes), and answers it (the
heartbeat exchange). Datagrams from any other
address are dropped unread and counted (``foreign_peer``). A heartbeat-pinned peer silent for
``repin_after`` s (3 s) may be replaced by the next one that sends a heartbeat (a restarted
bridge has a new port); a configured peer never is.

Clocks: links and transports are I/O and run on an injected monotonic clock (``clock``, default
``time.monotonic``) for reconnect back-off, write deadlines, idle flushes and re-pinning; the
codecs get their clocks injected too (:func:`make_codec`). Nothing here feeds a core's time.

Every protocol runs over any link (the node maps a protocol whose codec has ``serial_link`` to
``serial_port`` + ``serial_baud``, the others to ``mavlink_url``; the codecs by name:
:mod:`halo_ros.hardware.protocols.registry`). Nothing here imports rclpy.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import select
import socket
import termios
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from halo_ros.hardware.protocols.base import Codec, CodecStats
from halo_ros.hardware.protocols.messages import ROLE_BOARD, ROLE_BRIDGE, Heartbeat, Message
from halo_ros.hardware.protocols.registry import DEFAULT_PROTOCOL, UnknownProtocol, codec_class

DEFAULT_BAUD = 921600
#: A datagram that may pin a peer holds one heartbeat frame (MAVLink 2 signed: 34 bytes).
_PIN_MAX_BYTES = 64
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

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self.tx_errors = 0
        self.closed = False
        self.clock = clock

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


def route_address(host: str, port: int) -> str:
    """The local IP address the kernel would send from to reach ``host`` (no packet sent)."""
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        probe.connect((host, port))
        return probe.getsockname()[0]
    except OSError:
        return "127.0.0.1"
    finally:
        probe.close()


Address = tuple[str, int]


class UdpLink(Link):
    """UDP with one peer: ``bind`` (udpin; ``peer`` configured, or pinned by the transport on a
    heartbeat) or ``connect_to`` (udpout: that peer, from an ephemeral port on ``source``, by
    default the address that routes to it)."""

    datagram = True

    def __init__(self, bind: Address | None = None, connect_to: Address | None = None,
                 peer: Address | None = None, source: str | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        super().__init__(clock)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        if bind is not None:
            self.sock.bind(bind)
        else:
            assert connect_to is not None
            self.sock.bind((source or route_address(*connect_to), 0))
        self.sock.setblocking(False)
        fixed = connect_to if connect_to is not None else peer
        self.peer: Address | None = _resolve(fixed) if fixed is not None else None
        self.fixed_peer = fixed is not None
        self.last_peer_rx = -float("inf")   # I/O clock s of the pinned peer's last datagram
        self.pins = 0

    @property
    def address(self) -> Address:
        """The bound (host, port)."""
        return self.sock.getsockname()

    def fds(self) -> list[int]:
        return [] if self.closed else [self.sock.fileno()]

    def read(self, timeout: float) -> list[bytes]:
        return [data for data, _ in self.read_from(timeout)]

    def read_from(self, timeout: float) -> list[tuple[bytes, Address]]:
        """Datagrams received within ``timeout`` s, with their sender."""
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
            out.append((data, (addr[0], addr[1])))
        return out

    def from_peer(self, addr: Address) -> bool:
        """Is ``addr`` the pinned peer (noting when it was last heard)?"""
        if self.peer is not None and addr == self.peer:
            self.last_peer_rx = self.clock()
            return True
        return False

    def may_pin(self, repin_after: float) -> bool:
        """May a new peer be pinned now (none yet, or a heartbeat-pinned one gone silent)?"""
        if self.fixed_peer:
            return False
        return self.peer is None or self.clock() - self.last_peer_rx > repin_after

    def pin(self, addr: Address) -> None:
        self.peer = addr
        self.last_peer_rx = self.clock()
        self.pins += 1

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
        pinned = "configured" if self.fixed_peer else "pinned"
        return f"udp {self.address[0]}:{self.address[1]} -> {self.peer} ({pinned})"


def _resolve(addr: Address) -> Address:
    host, port = addr
    if host == "localhost":
        host = "127.0.0.1"
    try:
        host = socket.gethostbyname(host)
    except OSError:
        pass
    return host, int(port)


class TcpLink(Link):
    """TCP client (``server=False``, reconnecting) or single-client server (``server=True``)."""

    def __init__(self, addr: tuple[str, int], server: bool = False,
                 clock: Callable[[], float] = time.monotonic) -> None:
        super().__init__(clock)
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
        now = self.clock()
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


def lock_device(fd: int) -> bool:
    """Lock the serial device open at ``fd`` for this process (``flock``, exclusive, released
    when the descriptor closes); False when another process holds it."""
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return False
    return True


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
                 baud: int | None = DEFAULT_BAUD, owns_fd: bool = True,
                 clock: Callable[[], float] = time.monotonic) -> None:
        super().__init__(clock)
        self.fd, self.path, self.baud, self.owns_fd = fd, path, baud, owns_fd
        self._next_try = 0.0
        self.busy = ""  # why the device is held by another process ('' = it is not)
        if baud:
            self.idle_flush = max(0.05, 20 * 300 * 10 / baud)
        if fd is None:
            self._open()
            if self.busy:
                raise LinkError(self.busy)

    def _open(self) -> None:
        now = self.clock()
        if self.path is None or self.closed or now < self._next_try:
            return
        self._next_try = now + 1.0
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        except OSError:
            return
        if not lock_device(fd):
            os.close(fd)
            self.busy = (f"{self.path}: already open by another link (flock): one link per "
                         f"serial port")
            return
        self.busy = ""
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
            deadline = self.clock() + 0.05
            while view:
                try:
                    k = os.write(self.fd, view)
                    view = view[k:]
                except BlockingIOError:
                    if self.clock() > deadline:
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
        self._lock = threading.Lock()  # held directly (C) by push and read; _cv waits on it
        self._cv = threading.Condition(self._lock)
        self._waiting = 0  # readers waiting on _cv (a push notifies only when there are)

    @classmethod
    def pair(cls) -> tuple[MemoryLink, MemoryLink]:
        a, b = cls(), cls()
        a.peer, b.peer = b, a
        return a, b

    def _push(self, data: bytes) -> None:
        with self._lock:
            self._queue.append(bytes(data))
            if self._waiting:
                self._cv.notify()

    def read(self, timeout: float) -> list[bytes]:
        if timeout <= 0.0 and not self._queue:
            return []  # a poll of an empty queue (a datagram pushed meanwhile: the next poll)
        with self._lock:
            if not self._queue and not self.closed and timeout > 0.0:
                self._waiting += 1
                try:
                    self._cv.wait(timeout)
                finally:
                    self._waiting -= 1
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


def _query(rest: str, url: str, allowed: str) -> tuple[str, str | None]:
    head, sep, tail = rest.partition("?")
    if not sep:
        return head, None
    key, eq, value = tail.partition("=")
    if key != allowed or not eq or not value:
        raise LinkError(f"{url!r}: the only option here is ?{allowed}=...")
    return head, value


def open_link(url: str, clock: Callable[[], float] = time.monotonic) -> Link:
    """A :class:`Link` for ``url`` (see the module docstring)."""
    scheme, sep, rest = url.partition(":")
    if sep and scheme in ("udpin", "udp"):
        rest, peer = _query(rest, url, "peer")
        return UdpLink(bind=_host_port(rest, url),
                       peer=_host_port(peer, url) if peer is not None else None, clock=clock)
    if sep and scheme == "udpout":
        rest, source = _query(rest, url, "bind")
        return UdpLink(connect_to=_host_port(rest, url), source=source, clock=clock)
    if sep and scheme in ("tcp", "tcpin"):
        return TcpLink(_host_port(rest, url), server=scheme == "tcpin", clock=clock)
    if sep and scheme == "fd":
        if not rest.isdigit():
            raise LinkError(f"{url!r}: expected fd:N")
        return FdLink(fd=int(rest), baud=None, owns_fd=False, clock=clock)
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
    return FdLink(path=path, baud=baud, clock=clock)


class Transport:
    """A link plus a codec: thread-safe ``send``, ``receive`` for one reader thread.

    ``peer_role``: the heartbeat role that pins an unpinned UDP peer; ``probe``: makes the
    throw-away codec that decodes datagrams from unpinned senders (both from
    :func:`open_transport`). ``clock``: the I/O clock (monotonic s).
    """

    def __init__(self, link: Link, codec: Codec, protocol: str = "",
                 clock: Callable[[], float] = time.monotonic, peer_role: int | None = None,
                 probe: Callable[[], Codec] | None = None, repin_after: float = 3.0) -> None:
        self.link, self.codec, self.protocol = link, codec, protocol
        self.clock = clock
        self.peer_role, self.probe, self.repin_after = peer_role, probe, repin_after
        self._lock = threading.Lock()
        self._last_rx = clock()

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

    def _from_unpinned(self, data: bytes, addr: Address) -> bool:
        """May a datagram from ``addr`` (not the pinned peer) be decoded? Yes only when it is
        a heartbeat of ``peer_role`` and a new peer may be pinned; then ``addr`` is pinned."""
        link = self.link
        if not isinstance(link, UdpLink) or self.probe is None or self.peer_role is None \
                or len(data) > _PIN_MAX_BYTES or not link.may_pin(self.repin_after):
            return False
        probe = self.probe()
        msgs = probe.decode(data) + probe.flush()
        if any(isinstance(m, Heartbeat) and m.role == self.peer_role for m in msgs):
            link.pin(addr)
            return True
        return False

    def _read(self, timeout: float) -> list[bytes]:
        link = self.link
        if not isinstance(link, UdpLink):
            return link.read(timeout)
        chunks = []
        for data, addr in link.read_from(timeout):
            if link.from_peer(addr) or self._from_unpinned(data, addr):
                chunks.append(data)
            else:
                self.codec.stats.foreign_peer += 1
        return chunks

    def receive(self, timeout: float) -> list[Message]:
        """Wait up to ``timeout`` s for input; return every good message decoded."""
        chunks = self._read(timeout)
        link, codec = self.link, self.codec
        if not chunks and link.datagram:  # nothing came: nothing pending either
            return []
        now = self.clock()
        if not chunks:
            if now - self._last_rx > link.idle_flush:
                self._last_rx = now
                return codec.flush()
            return []
        out: list[Message] = []
        datagram = link.datagram
        for chunk in chunks:
            out += codec.decode(chunk)
            if datagram:
                out += codec.flush()
        self._last_rx = now
        return out

    def close(self) -> None:
        self.link.close()

    def describe(self) -> str:
        return f"{self.protocol} over {self.link.describe()}"


@dataclass(frozen=True)
class TransportSettings:
    """What :func:`open_transport` needs. ``protocol``: a name of the codec registry
    (:data:`~halo_ros.hardware.protocols.registry.PROTOCOLS`). ``role``: which
    end this is (ROLE_BRIDGE / ROLE_BOARD). ids and ``signing_key`` only matter for MAVLink."""

    protocol: str = DEFAULT_PROTOCOL
    url: str = "udpout:127.0.0.1:14600"
    role: int = ROLE_BRIDGE
    n: int = 8
    system_id: int = 1
    component_id: int = 191
    peer_system: int | None = 1
    peer_component: int | None = 140
    signing_key: str = ""
    actuator_group: int = 0


def make_codec(s: TransportSettings, clock: Callable[[], float] = time.monotonic,
               wall_clock: Callable[[], float] = time.time) -> Codec:
    """The codec of ``s.protocol`` (:data:`~halo_ros.hardware.protocols.registry.CODECS`);
    ``clock`` (monotonic s) and ``wall_clock`` (Unix s, for MAVLink signing timestamps) are the
    I/O clocks it uses."""
    try:
        cls = codec_class(s.protocol)
    except UnknownProtocol as exc:
        raise LinkError(str(exc)) from None
    return cls.from_settings(s, clock, wall_clock)


def open_transport(s: TransportSettings, link: Link | None = None,
                   clock: Callable[[], float] = time.monotonic,
                   wall_clock: Callable[[], float] = time.time) -> Transport:
    """Open the link (unless given) and pair it with the protocol's codec (I/O clocks
    injected: ``clock`` monotonic s, ``wall_clock`` Unix s)."""
    codec = make_codec(s, clock, wall_clock)
    peer_role = ROLE_BOARD if s.role == ROLE_BRIDGE else ROLE_BRIDGE
    return Transport(link if link is not None else open_link(s.url, clock), codec, s.protocol,
                     clock=clock, peer_role=peer_role,
                     probe=lambda: make_codec(s, clock, wall_clock))


__all__ = ["ROLE_BOARD", "ROLE_BRIDGE", "FdLink", "Link", "LinkError", "MemoryLink", "PtyLink",
           "TcpLink", "Transport", "TransportSettings", "UdpLink", "make_codec", "open_link",
           "open_transport"]
