"""Byte transports under a MAVLink link: UDP (udpin/udpout), pymavlink's TCP and serial ports, memory.

A transport moves raw bytes only; framing, filtering and logging are the link's
(:class:`swarmctl.link.mavlink_link.MavlinkLink`).
"""

from __future__ import annotations

import errno
import socket
from collections import deque
from typing import Any, Protocol

from ..errors import LinkError
from .url import LinkUrl

UDP_BUFFER = 1 << 22
"""Receive buffer, bytes: a lockstep burst of a few hundred packets must not overflow it."""
MAX_DATAGRAM = 1400
"""Bytes per datagram when several packets go out together (below a typical MTU)."""


class Transport(Protocol):
    """Raw byte pipe."""

    def read(self) -> list[tuple[bytes, Any]]:
        """Every chunk (datagram) that arrived with its sender (None for streams); never blocks."""
        ...

    def accept_from(self, sender: Any) -> None:
        """The link recognised the vehicle in a chunk from ``sender``: answer there from now on."""
        ...

    def write(self, data: bytes) -> None: ...

    def fileno(self) -> int | None: ...

    def close(self) -> None: ...


def datagrams(packets: list[bytes], limit: int = MAX_DATAGRAM) -> list[bytes]:
    """``packets`` joined into as few datagrams of at most ``limit`` bytes as their order allows (a
    longer packet goes alone), as PX4 packs its UDP output (the emulator packs with it too)."""
    if sum(map(len, packets)) <= limit:
        return [b"".join(packets)] if packets else []
    out: list[bytes] = []
    chunk: list[bytes] = []
    size = 0
    for pkt in packets:
        if chunk and size + len(pkt) > limit:
            out.append(b"".join(chunk))
            chunk, size = [], 0
        chunk.append(pkt)
        size += len(pkt)
    if chunk:
        out.append(b"".join(chunk))
    return out


def send_datagram(sock: socket.socket, data: bytes, addr: tuple[str, int]) -> None:
    """UDP send with a radio's semantics: a full buffer or nobody listening drops the datagram."""
    try:
        sock.sendto(data, addr)
    except (BlockingIOError, InterruptedError):
        pass  # socket buffer full: a lossy radio drops too
    except OSError as exc:
        if exc.errno not in (errno.ECONNREFUSED, errno.EHOSTUNREACH, errno.ENETUNREACH):
            raise


def _loopback(host: str) -> bool:
    return host in ("localhost", "::1") or host.startswith("127.")


class UdpTransport:
    """``udpin``: bind HOST:PORT and answer whoever the vehicle is (the sender of the first datagram);
    ``udpout``: send to HOST:PORT from an ephemeral port and receive the answers there.

    The socket is bound without SO_REUSEADDR, unlike mavutil's: a port another program holds is an
    error here instead of a link that silently shares (and loses) the vehicle's traffic.
    """

    def __init__(self, url: LinkUrl) -> None:
        self.url = url
        self.remote: tuple[str, int] | None = None
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, UDP_BUFFER)
            if url.kind == "udpin":
                self.sock.bind((url.host, url.port))
            else:
                self.remote = (socket.gethostbyname(url.host), url.port)
                self.sock.bind(("127.0.0.1" if _loopback(url.host) else "0.0.0.0", 0))
        except OSError as exc:
            self.sock.close()
            raise LinkError(f"{url}: cannot open the UDP socket: {exc.strerror or exc}") from None
        self.sock.setblocking(False)
        self._learn = url.kind == "udpin"

    def read(self) -> list[tuple[bytes, Any]]:
        out: list[tuple[bytes, Any]] = []
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return out
            except OSError as exc:  # ICMP port unreachable from an earlier send: the vehicle is not up yet
                if exc.errno == errno.ECONNREFUSED:
                    continue
                raise
            out.append((data, addr))

    def accept_from(self, sender: Any) -> None:
        if self._learn and sender is not None:
            self.remote = sender

    def write(self, data: bytes) -> None:
        if self.remote is None:
            return  # udpin before the vehicle spoke: nobody to send to yet (as mavutil)
        send_datagram(self.sock, data, self.remote)

    def fileno(self) -> int | None:
        return self.sock.fileno()

    def close(self) -> None:
        self.sock.close()


class StreamTransport:
    """TCP client or serial port through pymavlink's mavutil (which needs pyserial for serial)."""

    def __init__(self, url: LinkUrl) -> None:
        from .. import mavlink as swarm_mavlink

        device = f"tcp:{url.host}:{url.port}" if url.kind == "tcp" else url.host
        kw: dict[str, Any] = {"autoreconnect": True} if url.kind == "tcp" else {"baud": url.port}
        try:
            self.conn = swarm_mavlink.mavlink_connection(device, **kw)
        except ImportError as exc:
            raise LinkError(f"{url}: serial links need pyserial (pip install pyserial): {exc}") from None
        except OSError as exc:
            raise LinkError(f"{url}: cannot connect: {exc.strerror or exc}") from None
        self.url = url

    def read(self) -> list[tuple[bytes, Any]]:
        out: list[tuple[bytes, Any]] = []
        while True:
            data = self.conn.recv(65536)
            if not data:
                return out
            out.append((bytes(data), None))

    def accept_from(self, sender: Any) -> None:
        pass

    def write(self, data: bytes) -> None:
        self.conn.write(data)

    def fileno(self) -> int | None:
        fd = getattr(self.conn, "fd", None)
        return int(fd) if fd is not None else None

    def close(self) -> None:
        self.conn.close()


class MemoryTransport:
    """One end of an in-memory pipe (tests): what one end writes, the other reads, one chunk per write."""

    def __init__(self) -> None:
        self.inbox: deque[bytes] = deque()
        self.peer: MemoryTransport | None = None
        self.closed = False

    @staticmethod
    def pair() -> tuple[MemoryTransport, MemoryTransport]:
        a, b = MemoryTransport(), MemoryTransport()
        a.peer, b.peer = b, a
        return a, b

    def read(self) -> list[tuple[bytes, Any]]:
        out = [(chunk, None) for chunk in self.inbox]
        self.inbox.clear()
        return out

    def accept_from(self, sender: Any) -> None:
        pass

    def write(self, data: bytes) -> None:
        if self.peer is not None and not self.peer.closed:
            self.peer.inbox.append(bytes(data))

    def fileno(self) -> int | None:
        return None

    def close(self) -> None:
        self.closed = True


def open_transport(url: LinkUrl) -> Transport:
    """The transport for a parsed URL."""
    if url.kind in ("udpin", "udpout"):
        return UdpTransport(url)
    return StreamTransport(url)
