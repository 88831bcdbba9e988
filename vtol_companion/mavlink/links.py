"""Connection strings and the non-blocking byte pipes to the vehicle: UDP in/out, TCP, serial.

They are written on plain sockets / termios rather than ``mavutil.mavlink_connection`` because the loop
needs a non-blocking read that returns *everything* pending, a file descriptor to wait on, and kernel
receive timestamps. No MAVLink here: the links carry bytes, ``vtol_companion.mavlink.codec`` parses them.
"""

from __future__ import annotations

import errno
import fcntl
import os
import re
import socket
import struct
import termios
from dataclasses import dataclass
from typing import Any, Protocol

from vtol_companion.errors import LinkError


class Link(Protocol):
    """A non-blocking byte pipe to the vehicle."""

    url: str

    def fileno(self) -> int: ...

    def read_available(self) -> list[tuple[bytes, int | None, Any]]:
        """Every pending chunk: (bytes, kernel receive time in Unix ns or None, source address or None)."""
        ...

    def write(self, data: bytes) -> bool: ...

    def close(self) -> None: ...


@dataclass(frozen=True)
class ConnectionSpec:
    kind: str  # "udpin" | "udpout" | "tcp" | "serial"
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 0


_BAUDS = {
    9600: termios.B9600,
    19200: termios.B19200,
    38400: termios.B38400,
    57600: termios.B57600,
    115200: termios.B115200,
    230400: termios.B230400,
    460800: getattr(termios, "B460800", 0),
    500000: getattr(termios, "B500000", 0),
    921600: getattr(termios, "B921600", 0),
    1000000: getattr(termios, "B1000000", 0),
    1500000: getattr(termios, "B1500000", 0),
    2000000: getattr(termios, "B2000000", 0),
    3000000: getattr(termios, "B3000000", 0),
}
DEFAULT_SERIAL_BAUD = 921600  # PX4 TELEM2 for a companion (SER_TEL2_BAUD), see docs/deploy.md
_HOSTPORT = re.compile(r"^(?P<host>[A-Za-z0-9_.\-]+|\[[0-9a-fA-F:]+\]):(?P<port>\d{1,5})$")


def parse_connection(url: str) -> ConnectionSpec:
    """pymavlink-style connection string -> ConnectionSpec, or LinkError naming what is wrong.

    ``udpin:HOST:PORT`` (listen; ``udp:`` is the same, as in pymavlink), ``udpout:HOST:PORT``,
    ``tcp:HOST:PORT``, and serial devices ``/dev/ttyAMA0,921600`` / ``/dev/ttyACM0`` (default 921600 baud)
    / ``serial:/dev/ttyAMA0:921600``.
    """
    if not isinstance(url, str) or not url.strip():
        raise LinkError("--connect: empty connection string")
    url = url.strip()
    for prefix, kind in (("udpin:", "udpin"), ("udp:", "udpin"), ("udpout:", "udpout"), ("tcp:", "tcp")):
        if url.startswith(prefix):
            m = _HOSTPORT.match(url[len(prefix) :])
            if not m:
                raise LinkError(f"--connect {url!r}: expected {prefix}HOST:PORT")
            port = int(m.group("port"))
            if port > 65535 or (port == 0 and kind != "udpin"):
                raise LinkError(f"--connect {url!r}: port {port} out of range")
            return ConnectionSpec(kind, host=m.group("host").strip("[]"), port=port)
    device, baud_s = url, ""
    if url.startswith("serial:"):
        device, _, baud_s = url[len("serial:") :].rpartition(":") if url.count(":") > 1 else (url[7:], "", "")
    elif "," in url:
        device, _, baud_s = url.partition(",")
    if device.startswith("/dev/") or device.startswith("/"):
        baud = DEFAULT_SERIAL_BAUD
        if baud_s:
            if not baud_s.isdigit() or int(baud_s) not in _BAUDS or not _BAUDS[int(baud_s)]:
                raise LinkError(f"--connect {url!r}: unsupported baud rate {baud_s!r}")
            baud = int(baud_s)
        return ConnectionSpec("serial", device=device, baud=baud)
    raise LinkError(
        f"--connect {url!r}: unknown connection string (use udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT "
        "or /dev/DEVICE[,BAUD])"
    )


_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)  # Linux value; not exported by Python's socket
_TIMESPEC = struct.Struct("@qq")
_FIONREAD = termios.FIONREAD  # UDP (Linux): the size of the next pending datagram, 0 when there is none


def _local_address_towards(family: int, addr: Any) -> Any:
    """The local address (port 0) the kernel's routing picks for datagrams to ``addr``; connecting a UDP
    socket sends nothing, it only selects the route and the source address."""
    probe = socket.socket(family, socket.SOCK_DGRAM)
    try:
        probe.connect(addr)
        name = probe.getsockname()
    finally:
        probe.close()
    return (name[0], 0, *name[2:])


class UdpLink:
    """UDP socket. udpin listens and sends to the peer the adapter locked onto (:meth:`set_peer`: the source
    of the autopilot's HEARTBEAT), never to whoever sent the last datagram.

    udpout sends to a fixed peer and accepts datagrams from that address only: it binds to the local address
    of the interface that routes to the peer (not 0.0.0.0, which anyone on any network of the host can
    reach) and drops and counts (``foreign_dropped``) a datagram from any other source, so a sender that
    knows the port can still not inject telemetry.
    """

    def __init__(self, spec: ConnectionSpec, url: str) -> None:
        self.url = url
        self.listen = spec.kind == "udpin"
        self.peer: tuple[str, int] | None = None
        self.dropped_no_peer = 0
        self._pending = bytearray(4)  # FIONREAD's int, written in place (no allocation per tick)
        self.foreign_dropped = 0
        try:
            infos = socket.getaddrinfo(spec.host, spec.port, type=socket.SOCK_DGRAM)
        except socket.gaierror as exc:
            raise LinkError(f"--connect {url!r}: cannot resolve host {spec.host!r} ({exc.strerror})") from None
        family, _, _, _, addr = infos[0]
        self.sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            self._timestamps = True
            try:
                self.sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
            except OSError:
                self._timestamps = False
            # A deep receive buffer so a scheduling hiccup of the loop never drops telemetry.
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            if self.listen:
                self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                self.sock.bind(addr)
            else:
                self.peer = addr[:2]
                self.sock.bind(_local_address_towards(family, addr))
            self.sock.setblocking(False)
        except OSError as exc:
            self.sock.close()
            raise LinkError(f"--connect {url!r}: {exc.strerror or exc}") from None

    @classmethod
    def adopt(cls, sock: socket.socket, url: str) -> UdpLink:
        """A link over a socket another process opened for ``url`` (the hand-back watchdog inherits the
        controller's socket: same local port, so the autopilot's replies reach it). udpout's peer comes from
        the URL; udpin's must be set (:meth:`set_peer`)."""
        spec = parse_connection(url)
        link = cls.__new__(cls)
        link.url, link.listen, link.dropped_no_peer = url, spec.kind == "udpin", 0
        link._pending = bytearray(4)
        link.sock = sock
        link._timestamps = True
        link.peer = None
        if not link.listen:
            link.peer = socket.getaddrinfo(spec.host, spec.port, type=socket.SOCK_DGRAM)[0][4][:2]
        sock.setblocking(False)
        return link

    @property
    def local_port(self) -> int:
        return int(self.sock.getsockname()[1])

    def fileno(self) -> int:
        return self.sock.fileno()

    def set_peer(self, addr: tuple[str, int]) -> None:
        self.peer = (addr[0], addr[1])

    def read_available(self) -> list[tuple[bytes, int | None, Any]]:
        """Every pending datagram: (bytes, kernel receive stamp in Unix ns or None, source address).

        One ``recvmsg`` per datagram and no final failing one: after each datagram ``FIONREAD`` (one ioctl,
        ~2 us) says whether another is queued, where a last ``recvmsg`` would raise BlockingIOError (~5 us: the
        syscall plus the exception), every tick. FIONREAD reports 0 for a queued *empty* datagram too, so after
        an empty one the loop asks ``recvmsg`` itself: empty datagrams cannot hide the ones behind them."""
        out: list[tuple[bytes, int | None, Any]] = []
        sock = self.sock
        pending = self._pending
        while True:
            try:
                data, anc, _flags, addr = sock.recvmsg(65535, 64)
            except (BlockingIOError, InterruptedError):
                return out
            except ConnectionRefusedError:  # ICMP port unreachable from an earlier send: nobody listens yet
                continue
            if not self.listen and addr[:2] != self.peer:
                self.foreign_dropped += 1
                continue
            stamp = None
            for level, typ, cdata in anc:
                if level == socket.SOL_SOCKET and typ == _SO_TIMESTAMPNS and len(cdata) >= _TIMESPEC.size:
                    sec, nsec = _TIMESPEC.unpack_from(cdata)
                    stamp = sec * 1_000_000_000 + nsec
            out.append((data, stamp, addr[:2]))
            if data:
                try:
                    fcntl.ioctl(sock, _FIONREAD, pending)
                except OSError:
                    continue  # no FIONREAD here: recvmsg until it would block
                if not pending[0] and not pending[1] and not pending[2] and not pending[3]:
                    return out

    def write(self, data: bytes) -> bool:
        if self.peer is None:
            self.dropped_no_peer += 1
            return False
        try:
            self.sock.sendto(data, self.peer)
            return True
        except (BlockingIOError, ConnectionRefusedError, InterruptedError):
            return False
        except OSError as exc:
            if exc.errno in (errno.ENETUNREACH, errno.EHOSTUNREACH, errno.ENOBUFS):
                return False
            raise LinkError(f"{self.url}: send failed: {exc.strerror or exc}") from None

    def close(self) -> None:
        self.sock.close()


class TcpLink:
    def __init__(self, spec: ConnectionSpec, url: str, connect_timeout_s: float = 3.0) -> None:
        self.url = url
        try:
            self.sock = socket.create_connection((spec.host, spec.port), timeout=connect_timeout_s)
        except OSError as exc:
            raise LinkError(f"--connect {url!r}: cannot connect ({exc.strerror or exc})") from None
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.sock.setblocking(False)

    def fileno(self) -> int:
        return self.sock.fileno()

    def read_available(self) -> list[tuple[bytes, int | None, Any]]:
        out: list[tuple[bytes, int | None, Any]] = []
        while True:
            try:
                data = self.sock.recv(65536)
            except (BlockingIOError, InterruptedError):
                return out
            except OSError as exc:
                raise LinkError(f"{self.url}: receive failed: {exc.strerror or exc}") from None
            if not data:
                raise LinkError(f"{self.url}: connection closed by the vehicle")
            out.append((data, None, None))

    def write(self, data: bytes) -> bool:
        try:
            self.sock.sendall(data)
            return True
        except (BlockingIOError, InterruptedError):
            return False
        except OSError as exc:
            raise LinkError(f"{self.url}: send failed: {exc.strerror or exc}") from None

    def close(self) -> None:
        self.sock.close()


class SerialLink:
    """Raw termios serial port (8N1, no flow control), non-blocking."""

    def __init__(self, spec: ConnectionSpec, url: str) -> None:
        self.url = url
        try:
            self.fd = os.open(spec.device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        except FileNotFoundError:
            raise LinkError(f"--connect {url!r}: serial device {spec.device} does not exist") from None
        except OSError as exc:
            raise LinkError(f"--connect {url!r}: cannot open serial device {spec.device} ({exc.strerror})") from None
        try:
            attrs = termios.tcgetattr(self.fd)
        except termios.error:
            os.close(self.fd)
            raise LinkError(f"--connect {url!r}: {spec.device} is not a serial device") from None
        speed = _BAUDS[spec.baud]
        attrs[0] = 0  # iflag: raw
        attrs[1] = 0  # oflag: raw
        attrs[2] = termios.CS8 | termios.CREAD | termios.CLOCAL  # cflag: 8N1, ignore modem lines
        attrs[3] = 0  # lflag: no echo, no canonical mode, no signals
        attrs[4] = attrs[5] = speed
        attrs[6][termios.VMIN] = 0
        attrs[6][termios.VTIME] = 0
        try:
            termios.tcsetattr(self.fd, termios.TCSANOW, attrs)
        except termios.error as exc:
            os.close(self.fd)
            raise LinkError(f"--connect {url!r}: cannot configure {spec.device} at {spec.baud} baud ({exc})") from None

    def fileno(self) -> int:
        return self.fd

    def read_available(self) -> list[tuple[bytes, int | None, Any]]:
        out: list[tuple[bytes, int | None, Any]] = []
        while True:
            try:
                data = os.read(self.fd, 4096)
            except (BlockingIOError, InterruptedError):
                return out
            except OSError as exc:
                raise LinkError(f"{self.url}: serial read failed: {exc.strerror}") from None
            if not data:
                return out
            out.append((data, None, None))

    def write(self, data: bytes) -> bool:
        try:
            return os.write(self.fd, data) == len(data)
        except (BlockingIOError, InterruptedError):
            return False
        except OSError as exc:
            raise LinkError(f"{self.url}: serial write failed: {exc.strerror}") from None

    def close(self) -> None:
        os.close(self.fd)


def open_link(url: str) -> Link:
    """Open a connection string (see :func:`parse_connection`). Raises LinkError with one clear line."""
    spec = parse_connection(url)
    if spec.kind in ("udpin", "udpout"):
        return UdpLink(spec, url)
    if spec.kind == "tcp":
        return TcpLink(spec, url)
    return SerialLink(spec, url)
