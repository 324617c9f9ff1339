"""The pymavlink implementation of :class:`~swarmctl.link.base.Link`.

pymavlink's generated dialect (swarmctl, MAVLink 2) defines every packet: datagrams are framed by
:mod:`.frames` from its layouts, which also resynchronises after garbage inside a datagram
(pymavlink's parser handles byte streams only); the byte transport below is UDP, TCP, a serial port
or memory (:mod:`.transport`). The link keeps only the traffic of its vehicle: the system id is
given, or learnt from the first autopilot HEARTBEAT (compid 1, a real autopilot type), and packets
of any other system are counted and dropped, so other simulators or vehicles on a shared port cannot
leak in (notes G9, G15).

With a :class:`~.signing.SigningConfig` every packet sent is signed (MAVLink 2 signing), signed packets
of the vehicle are verified (bad signatures and replays dropped and counted in ``stats.rejected``), and
with ``require`` unsigned ones are dropped too. The key stays in memory only.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from .. import mavlink as swarm_mavlink
from . import intake
from .base import AUTOPILOT_COMPID, GROUND_COMPID, GROUND_SYSID, LinkStats, MessageSpec
from .frames import FrameCodec
from .signing import Signer, SigningConfig, Verifier, crc_extras, now_timestamp
from .tlog import TlogWriter, tlog_writer
from .transport import MAX_DATAGRAM, MemoryTransport, StreamTransport, Transport, datagrams, open_transport
from .url import LinkUrl, parse_url

MAV_AUTOPILOT_INVALID = 8
MAV_TYPE_GCS = 6
MAX_TAILS = 16
"""Senders whose cut packet a link keeps for their next datagram (the oldest is forgotten first)."""


class MavlinkLink:
    """One vehicle over MAVLink 2 (pymavlink codec).

    Parameters
    ----------
    transport
        The byte transport (see :func:`open_link` to build one from a URL).
    sysid
        The vehicle's system id; None learns it from the first autopilot HEARTBEAT.
    source
        (sysid, compid) this side sends as.
    tlog
        Path of a ``.tlog`` that receives every packet sent and every packet of the vehicle.
    wall_clock
        Unix time in s for the tlog stamps.
    name
        For messages (the URL).
    signing
        Sign everything sent and check what arrives (None: no signing, signed packets are accepted unchecked).
    """

    def __init__(
        self,
        transport: Transport,
        *,
        sysid: int | None = None,
        source: tuple[int, int] = (GROUND_SYSID, GROUND_COMPID),
        tlog: Path | TlogWriter | None = None,
        wall_clock: Callable[[], float] = time.time,
        name: str = "link",
        signing: SigningConfig | None = None,
    ) -> None:
        self.transport = transport
        self.sysid = sysid
        self.source = source
        self.name = name
        self.stats = LinkStats()
        self._dialect = swarm_mavlink.load()
        self._mav = self._dialect.MAVLink(None, srcSystem=source[0], srcComponent=source[1])
        self._mav.robust_parsing = True
        self._frames = FrameCodec(self._dialect, source[0], source[1])
        self._wall_clock = wall_clock
        self.signing = False
        if signing is not None:
            self.set_signing(signing)
        # Datagrams hold whole packets, so they take the fast path (FrameCodec.split) and, when a datagram
        # holds anything else, FrameCodec.scan, which resynchronises after garbage inside the datagram and
        # hands back a cut packet at its end (a serial-to-UDP bridge splits packets anywhere), put before
        # the same sender's next datagram; byte streams need pymavlink's parser, which keeps partial
        # packets between reads.
        self._datagrams = not isinstance(transport, StreamTransport)
        self._tails: dict[Any, bytes] = {}
        """Per sender: the end of its last datagram that may be a packet continued in the next one."""
        self.tlog = tlog_writer(tlog, wall_clock)
        self._crc_extras: dict[int, int] | None = None
        """{msgid: CRC extra}, made when a packet encoded elsewhere must be signed."""
        self._scanner = intake.Scanner(intake.tables(self._dialect)) if intake.AVAILABLE and self._datagrams else None
        """The compiled intake (None: the Python path only)."""
        self._hot_row: tuple[Any, int] | None = None
        """(history array, row) of :meth:`route_hot`."""

    def set_signing(self, signing: SigningConfig) -> None:
        """Sign from now on, and verify (``signing.require``: require) signatures of what arrives."""
        self.signing = True
        self._frames.signer = Signer(signing.key, signing.link_id, self._wall_clock)
        self._frames.verifier = Verifier(signing.key, self._wall_clock)
        self._frames.require_signed = signing.require
        # pymavlink's parser (byte streams, unusual datagrams) checks signatures the same way.
        mav_signing = self._mav.signing
        mav_signing.secret_key = signing.key
        mav_signing.sign_outgoing = False  # the frame codec signs what this link sends
        mav_signing.timestamp = now_timestamp(self._wall_clock)
        mav_signing.link_id = signing.link_id
        require = signing.require
        mav_signing.allow_unsigned_callback = lambda _mav, _msgid: not require

    # ------------------------------------------------------------------ sending

    def encode(self, spec: MessageSpec) -> bytes:
        """One MAVLink 2 packet for ``spec`` with this link's source ids and next sequence number."""
        return self._frames.encode(*spec)

    def send(self, specs: Sequence[MessageSpec]) -> None:
        self.send_packets([self.encode(spec) for spec in specs])

    def send_packets(self, packets: Sequence[bytes]) -> None:
        """Send packets as they are, in order, with this link's tlog and counters: :meth:`send`'s own, or
        those of another component of this process (MAVSDK's, :mod:`.mavsdk_backend`), which are signed
        here when the link signs."""
        if not packets:
            return
        signer = self._frames.signer
        if signer is not None:
            if self._crc_extras is None:
                self._crc_extras = crc_extras(self._dialect)
            extras = self._crc_extras
            packets = [
                p if p[0] != 0xFD or p[2] & 1 else signer.sign(p, extras.get(p[7] | p[8] << 8 | p[9] << 16, 0))
                for p in packets
            ]
        if self.tlog is not None:
            self.tlog.write_many(packets)
        size = sum(map(len, packets))
        self.stats.packets_out += len(packets)
        self.stats.bytes_out += size
        if size <= MAX_DATAGRAM:  # what a tick sends a vehicle: one datagram
            self.transport.write(b"".join(packets))
            return
        for data in datagrams(packets):
            self.transport.write(data)

    # ------------------------------------------------------------------ receiving

    def _is_vehicle(self, msg: Any) -> bool:
        src = msg.get_srcSystem()
        if self.sysid is None:
            if (
                msg.get_type() == "HEARTBEAT"
                and msg.get_srcComponent() == AUTOPILOT_COMPID
                and msg.autopilot != MAV_AUTOPILOT_INVALID
                and msg.type != MAV_TYPE_GCS
            ):
                self.sysid = src
                return True
            return False
        return bool(src == self.sysid)

    def drain(self) -> list[Any]:
        out: list[Any] = []
        parse = self._mav.parse_buffer
        split = self._frames.split
        datagrams = self._datagrams
        tails = self._tails
        fast = self._scanner if not self.signing and self.sysid is not None else None
        for data, sender in self.transport.read():
            if datagrams:
                if tails and sender in tails:
                    msgs = None
                elif fast is not None:
                    if self._into(fast, data, sender, out):  # the vehicle's messages, checked and counted
                        continue
                    msgs = None
                else:
                    msgs = split(data)
                if msgs is None:  # not clean packets only: resynchronise around the garbage
                    msgs, tail = self._frames.scan(tails.pop(sender, b"") + data if tails else data)
                    if tail:
                        if len(tails) >= MAX_TAILS:
                            tails.pop(next(iter(tails)))
                        tails[sender] = tail
            else:
                msgs = parse(data)
            if not msgs:
                continue
            kept: list[bytes] = []
            sysid = self.sysid
            for msg in msgs:
                # The common case first: a known vehicle's own message (one comparison).
                if sysid is None or msg.get_srcSystem() != sysid:
                    if msg.get_type() == "BAD_DATA" or not self._is_vehicle(msg):
                        self.stats.foreign += 1
                        continue
                    sysid = self.sysid
                packet = msg.get_msgbuf()
                kept.append(packet if isinstance(packet, bytes) else bytes(packet))
                out.append(msg)
            if kept:
                self._count_in(kept, sender)
        if self.signing:
            rejected = self._frames.rejected
            self.stats.rejected = sum(rejected) + int(self._mav.signing.reject_count)
        return out

    def _count_in(self, kept: list[bytes], sender: Any) -> None:
        """Packets of the vehicle arrived from ``sender``: counters, answer address, tlog."""
        self.stats.packets_in += len(kept)
        self.stats.bytes_in += sum(map(len, kept))
        self.transport.accept_from(sender)
        if self.tlog is not None:
            self.tlog.write_many(kept)

    def route_hot(self, telemetry: Any) -> None:
        """Let the compiled intake put the hot messages (:data:`.intake.HOT`) of clean datagrams straight into
        ``telemetry``'s history (:class:`~.telemetry.VehicleTelemetry`) instead of returning them: its
        ``ingest`` must then follow every drain, with or without messages."""
        self._hot_row = (telemetry.history.f, telemetry.row)

    def _into(self, scanner: intake.Scanner, data: bytes, sender: Any, out: list[Any]) -> bool:
        """A clean datagram by the compiled intake: the vehicle's messages into ``out`` (hot ones as
        HotFrames, or into the history of :meth:`route_hot`) and counted, other systems' counted as
        foreign; False when it needs the resynchronising parser. Needs the vehicle's sysid."""
        if self._hot_row is not None:
            return self._into_history(scanner, data, sender, out)
        got = scanner.scan(data)
        if got is None:
            return False
        rows, values, pts = got
        own = self.sysid
        kept: list[bytes] = []
        layouts = scanner.tables.layouts
        frames = self._frames
        row_len = scanner.tables.row_len
        for k, (start, end, msgid, plen, sysid, compid, seq, kind, good, at) in enumerate(rows):
            if sysid != own:
                self.stats.foreign += 1
                continue
            packet = data[start:end]
            kept.append(packet)
            if kind < 0:
                layout = frames._layout(msgid)
                assert layout is not None  # the scan knows only the dialect's ids
                out.append(frames._frame(layout, msgid, sysid, compid, seq, data[start + 10 : start + 10 + plen],
                                         packet))
                continue
            extra = None
            if kind == intake.OBSTACLE and good:
                extra = pts[k].copy()  # the scanner's buffer is reused
                extra.flags.writeable = False
            out.append(intake.HotFrame(layouts[kind], msgid, sysid, compid, seq, packet,
                                       values[at : at + row_len[kind]], extra))
        if kept:
            self._count_in(kept, sender)
        return True

    def _into_history(self, scanner: intake.Scanner, data: bytes, sender: Any, out: list[Any]) -> bool:
        """:meth:`_into` with the hot messages put into the history (and the tlog written) by the compiled
        pass: only the other messages of the vehicle become objects."""
        own = self.sysid
        assert own is not None and self._hot_row is not None
        tlog = self.tlog
        summary = scanner.scan_into(data, own, *self._hot_row, -1 if tlog is None else tlog.stamp())
        if summary is None:
            return False
        k, foreign, left, nbytes, records = summary
        stats = self.stats
        stats.packets_in += k - foreign
        stats.bytes_in += nbytes
        stats.foreign += foreign
        if k > foreign:
            self.transport.accept_from(sender)
            if tlog is not None:
                tlog.write_records(scanner.tlog(records), k - foreign)
        if left:
            frames = self._frames
            for start, end, msgid, plen, sysid, compid, seq, kind, _, _ in scanner.frames():
                if kind == -1 and sysid == own:  # not hot: decoded as the Python path does
                    layout = frames._layout(msgid)
                    assert layout is not None  # the scan knows only the dialect's ids
                    out.append(frames._frame(layout, msgid, sysid, compid, seq, data[start + 10 : start + 10 + plen],
                                             data[start:end]))
        return True

    @property
    def garbage(self) -> dict[str, int]:
        """What the datagram parser skipped: candidates with a bad CRC, unknown ids or flags, cut short."""
        f = self._frames
        return {"bad_crc": f.bad_crc, "unknown": f.unknown, "truncated": f.truncated}

    def fileno(self) -> int | None:
        return self.transport.fileno()

    def flush(self) -> None:
        if self.tlog is not None:
            self.tlog.flush()

    def close(self) -> None:
        self.transport.close()
        if self.tlog is not None:
            self.tlog.close()


def open_link(
    url: str | LinkUrl,
    *,
    sysid: int | None = None,
    tlog: Path | TlogWriter | None = None,
    wall_clock: Callable[[], float] = time.time,
    source: tuple[int, int] = (GROUND_SYSID, GROUND_COMPID),
    signing: SigningConfig | None = None,
) -> MavlinkLink:
    """A link to the vehicle at ``url`` (see :mod:`.url`); raises LinkError if the port cannot be opened."""
    parsed = parse_url(url) if isinstance(url, str) else url
    return MavlinkLink(
        open_transport(parsed),
        sysid=sysid,
        source=source,
        tlog=tlog,
        wall_clock=wall_clock,
        name=str(parsed),
        signing=signing,
    )


def memory_link_pair(
    vehicle_sysid: int, *, tlog: Path | TlogWriter | None = None, wall_clock: Callable[[], float] = time.time
) -> tuple[MavlinkLink, MavlinkLink]:
    """An in-memory (swarm side, vehicle side) pair for tests: the swarm side filters on
    ``vehicle_sysid``, the vehicle side sends as (``vehicle_sysid``, 1) and hears the ground process."""
    a, b = MemoryTransport.pair()
    swarm = MavlinkLink(a, sysid=vehicle_sysid, tlog=tlog, wall_clock=wall_clock, name="memory")
    vehicle = MavlinkLink(
        b,
        sysid=GROUND_SYSID,
        source=(vehicle_sysid, AUTOPILOT_COMPID),
        wall_clock=wall_clock,
        name="memory-vehicle",
    )
    return swarm, vehicle
