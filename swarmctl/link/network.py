"""One UDP port for a whole swarm: every vehicle's MAVLink on one socket, told apart by system id.

This is how a swarm radio network looks from the ground (a mesh of telemetry radios, a WiFi network
with one MAVLink endpoint, a MAVLink router): one address carries every vehicle. Compared with a port
per vehicle (PX4 SITL's layout) it moves the same packets in far fewer datagrams, which is most of
what a link costs: at 64 vehicles a control step is a handful of datagrams each way instead of 64+.

:class:`NetworkHub` owns the socket. Each vehicle's :class:`~.mavlink_link.MavlinkLink` gets a
:class:`NetworkTransport` of the hub: reading routes the packets of each arriving datagram by source
system id (MAVLink 2 and 1 headers) to their vehicle's transport; writing sends at once, or, inside
:meth:`NetworkHub.batch`, packs every vehicle's packets together into datagrams of at most
``MAX_DATAGRAM`` bytes. Bytes that are not whole packets (garbage, a packet cut at the end of a
datagram) go to every vehicle's transport: its link's scanner resynchronises and keeps only its own
vehicle's packets. The built-in emulator's side is ``PortLayout.shared`` (:mod:`sitl.mavlink.config`).
"""

from __future__ import annotations

import contextlib
import errno
import socket
from collections.abc import Iterator
from typing import Any

from .. import mavlink as swarm_mavlink
from ..errors import LinkError
from . import intake
from .transport import UDP_BUFFER, datagrams, send_datagram

MAGIC_V2, MAGIC_V1 = 0xFD, 0xFE
SIGNED = 0x01
"""MAVLink 2 incompat flag: a 13-byte signature follows the checksum."""


def packet_ends(data: bytes, start: int) -> tuple[int, int] | None:
    """(end, sysid) of the whole packet at ``data[start]``, from its header alone; None if the bytes
    there are not the start of a whole packet."""
    n = len(data)
    if start + 6 > n:
        return None
    magic = data[start]
    if magic == MAGIC_V2:
        if start + 10 > n:
            return None
        end = start + 12 + data[start + 1] + (13 if data[start + 2] & SIGNED else 0)
        sysid = data[start + 5]
    elif magic == MAGIC_V1:
        end = start + 8 + data[start + 1]
        sysid = data[start + 3]
    else:
        return None
    return (end, sysid) if end <= n else None


class NetworkHub:
    """The shared socket: binds ``host:port`` (udpin) and answers whoever sent last.

    Parameters
    ----------
    host, port
        Where to bind (loopback by default everywhere in swarmctl).
    """

    def __init__(self, host: str, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, UDP_BUFFER)
            self.sock.bind((host, port))
        except OSError as exc:
            self.sock.close()
            raise LinkError(f"udpin:{host}:{port}: cannot open the swarm's UDP socket: {exc.strerror or exc}") from None
        self.sock.setblocking(False)
        self.address = f"udpin:{host}:{port}"
        self.remote: tuple[str, int] | None = None
        self._queues: dict[int, list[tuple[bytes, Any]]] = {}
        self._all: list[list[tuple[bytes, Any]]] = []
        self._pending: list[bytes] | None = None
        self._open = 0
        self._scanner = intake.Scanner(intake.tables(swarm_mavlink.load())) if intake.AVAILABLE else None
        """Finds the packets of clean datagrams in one compiled pass (None: header by header in Python)."""
        self.foreign = 0
        """Packets from a system id no vehicle of the hub has (another program on the network)."""

    def transport(self, sysid: int) -> NetworkTransport:
        """The transport of vehicle ``sysid``."""
        if sysid in self._queues:
            raise ValueError(f"sysid {sysid} already has a transport on {self.address}")
        queue: list[tuple[bytes, Any]] = []
        self._queues[sysid] = queue
        self._all.append(queue)
        self._open += 1
        return NetworkTransport(self, sysid, queue)

    # ------------------------------------------------------------------ receiving

    def poll(self) -> None:
        """Read every waiting datagram and route its packets to their vehicles' queues."""
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # ICMP port unreachable from an earlier send: nobody listens yet
                if exc.errno == errno.ECONNREFUSED:
                    continue
                raise
            self._route(data, addr)

    def _route(self, data: bytes, addr: Any) -> None:
        queues = self._queues
        parts: dict[int, list[bytes]] = {}
        scanned = self._scanner.scan(data) if self._scanner is not None else None
        if scanned is not None:  # clean MAVLink 2: the compiled pass found the packets and their senders
            for start, end, _msgid, _plen, sysid, *_ in scanned[0]:
                if sysid in queues:
                    parts.setdefault(sysid, []).append(data[start:end])
                else:
                    self.foreign += 1
            for sysid, chunks in parts.items():
                queues[sysid].append((chunks[0] if len(chunks) == 1 else b"".join(chunks), addr))
            return
        pos, n = 0, len(data)
        while pos < n:
            whole = packet_ends(data, pos)
            if whole is None:  # not packets from here on: every vehicle's scanner looks at the rest
                rest = data[pos:]
                for q in self._all:
                    q.append((rest, addr))
                break
            end, sysid = whole
            if sysid in queues:
                parts.setdefault(sysid, []).append(data[pos:end])
            else:
                self.foreign += 1
            pos = end
        for sysid, chunks in parts.items():
            queues[sysid].append((chunks[0] if len(chunks) == 1 else b"".join(chunks), addr))

    # ------------------------------------------------------------------ sending

    def accept_from(self, sender: Any) -> None:
        if sender is not None:
            self.remote = sender

    def write(self, data: bytes) -> None:
        if self._pending is not None:
            self._pending.append(data)
        else:
            self._send(data)

    @contextlib.contextmanager
    def batch(self) -> Iterator[None]:
        """Hold every write until the block ends, then send them packed into few datagrams."""
        if self._pending is not None:  # nested: the outer block sends
            yield
            return
        self._pending = []
        try:
            yield
        finally:
            pending, self._pending = self._pending, None
            for data in datagrams(pending):
                self._send(data)

    def _send(self, data: bytes) -> None:
        if self.remote is not None:  # else nobody has spoken yet: nobody to send to (as udpin)
            send_datagram(self.sock, data, self.remote)

    def fileno(self) -> int:
        return self.sock.fileno()

    def release(self) -> None:
        """One transport closed; the socket closes with the last."""
        self._open -= 1
        if self._open <= 0:
            self.sock.close()


class NetworkTransport:
    """Vehicle ``sysid``'s view of a :class:`NetworkHub` (a :class:`~.transport.Transport`)."""

    def __init__(self, hub: NetworkHub, sysid: int, queue: list[tuple[bytes, Any]]) -> None:
        self.hub, self.sysid = hub, sysid
        self._queue = queue
        self.closed = False

    def read(self) -> list[tuple[bytes, Any]]:
        self.hub.poll()
        if not self._queue:
            return []
        out = self._queue[:]
        self._queue.clear()
        return out

    def accept_from(self, sender: Any) -> None:
        self.hub.accept_from(sender)

    def write(self, data: bytes) -> None:
        self.hub.write(data)

    def fileno(self) -> int | None:
        return self.hub.fileno()

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self.hub.release()
