"""MAVLink 2 framing on the hot path of a datagram link, from pymavlink's generated message definitions.

pymavlink builds a message object through a byte-by-byte parser state machine (about 18 µs per
message here); a lockstep swarm receives some twenty messages per step, so the framing alone would cost
a third of a millisecond per step. :class:`FrameCodec` splits a datagram on the packet lengths, checks
each CRC (with the dialect's CRC extras, in C), and unpacks the payload with the generated class's own
``struct`` layout into a :class:`Frame`, which has the accessors and attributes of a pymavlink message
(about 4 µs). A datagram it does not handle as a whole (MAVLink 1, unknown ids, a bad CRC, garbage)
goes to :meth:`FrameCodec.scan`, which resynchronises like the emulator's parser
(:mod:`sitl.mavlink.codec`): at every magic byte it tries a packet, takes it if its CRC holds and
otherwise moves on by one byte, so a valid packet behind garbage in the same datagram is never lost
(pymavlink's byte-stream parser skips a whole claimed length after a bad candidate and keeps its state
across datagrams, which lost many of them). A packet cut at the end of a datagram is handed back, for
the caller to put before the sender's next datagram: a bridge that forwards a serial byte stream over
UDP splits packets anywhere. Signed packets (MAVLink 2 signing, :mod:`.signing`) are split and scanned
too; with a :class:`~.signing.Verifier` set, packets whose
signature is missing (when ``require_signed``), wrong or replayed are dropped and counted in
``rejected``. Encoding is the reverse: the generated layout, MAVLink 2 zero truncation, header and CRC
(and the signature with a :class:`~.signing.Signer` set). tests/mavlink/test_link_codec.py checks both
byte for byte and field for field against pymavlink.
"""

from __future__ import annotations

import inspect
import struct
from dataclasses import dataclass
from types import ModuleType
from typing import Any

from .signing import OK, SIGNATURE_LEN, UNSIGNED, Signer, Verifier

MAGIC_V2 = 0xFD
MAGIC_V1 = 0xFE
HEADER = 10
"""Bytes before the payload (magic .. msgid)."""
HEADER_V1 = 6
"""MAVLink 1: bytes before the payload (magic, length, seq, sysid, compid, msgid)."""


_HEAD = struct.Struct("<BBBBBBHB")
"""A MAVLink 2 header after the magic byte: length, flags, seq, sysid, compid, msgid (24 bit)."""
_CRC = struct.Struct("<H")


def _crc16() -> Any:
    try:
        from fastcrc import crc16  # pymavlink's own (optional) dependency

        return crc16.mcrf4xx
    except ImportError:  # pragma: no cover - pymavlink falls back the same way
        from pymavlink.generator.mavcrc import x25crc_slow

        return lambda data: x25crc_slow(bytes(data)).crc


class Packet:
    """pymavlink's accessors of a received message (the header fields and the raw packet), shared by
    :class:`Frame` and :class:`~.intake.HotFrame`."""

    __slots__ = ("_buf", "_comp", "_id", "_seq", "_sys")

    def get_msgId(self) -> int:  # noqa: N802 - pymavlink's name
        return self._id

    def get_srcSystem(self) -> int:  # noqa: N802
        return self._sys

    def get_srcComponent(self) -> int:  # noqa: N802
        return self._comp

    def get_seq(self) -> int:
        return self._seq

    def get_msgbuf(self) -> bytes:
        return self._buf


class Frame(Packet):
    """A decoded message: ``get_type()``, ``get_srcSystem()``, ``get_srcComponent()``, ``get_msgId()``,
    ``get_seq()``, ``get_msgbuf()`` as in pymavlink; fields are attributes in the dialect's units
    (arrays as tuples, char arrays as str)."""

    __slots__ = ("__dict__", "_type")

    def __init__(self, name: str, msgid: int, sysid: int, compid: int, seq: int, buf: bytes) -> None:
        self._type, self._id, self._sys, self._comp, self._seq, self._buf = (
            name,
            msgid,
            sysid,
            compid,
            seq,
            buf,
        )

    def get_type(self) -> str:
        return self._type

    def to_dict(self) -> dict[str, Any]:
        return {"mavpackettype": self._type, **self.__dict__}

    def __repr__(self) -> str:
        return f"{self._type} {self.__dict__}"


@dataclass(frozen=True, slots=True)
class _Layout:
    name: str
    crc_extra: int
    extra: bytes
    """``crc_extra`` as the byte the CRC ends with."""
    size: int
    unpack: Any
    pack: Any
    fields: tuple[tuple[str, int, bool], ...]
    """(name, values in the struct, is a char array), wire order."""
    defaults: dict[str, Any]
    """Values of the fields that may be left out (MAVLink 2 extensions), from the generated constructor."""
    flat: tuple[str, ...] | None
    """The field names in wire order when every field is one plain value (most messages), else None."""
    flat_defaults: tuple[tuple[str, Any, bool], ...] | None
    """With ``flat``: (name, default, required) in wire order, for :meth:`FrameCodec.encode`."""


class FrameCodec:
    """Encoder/decoder of MAVLink 2 packets for one dialect module and one source identity."""

    def __init__(self, dialect: ModuleType, sysid: int, compid: int) -> None:
        self.dialect = dialect
        self.sysid, self.compid = sysid, compid
        self.seq = 0
        self._crc = _crc16()
        self._layouts: dict[int, _Layout] = {}
        self._ids = {str(cls.msgname): int(msgid) for msgid, cls in dialect.mavlink_map.items()}
        self.signer: Signer | None = None
        """Set: every encoded packet is signed."""
        self.verifier: Verifier | None = None
        """Set: signed packets are verified (bad and replayed ones dropped)."""
        self.require_signed = False
        """With a verifier: unsigned packets are dropped too."""
        self.rejected = [0, 0, 0, 0]
        """Dropped packets by :mod:`.signing` reason (index UNSIGNED, BAD_SIGNATURE, REPLAY)."""
        # What scan() skipped (counted on the garbage path only, so the clean path pays nothing):
        self.bad_crc = 0
        """Candidates (a magic byte) whose CRC did not match: resynchronised on the next byte."""
        self.unknown = 0
        """Candidates of a message id the dialect does not define, or with unknown incompatibility flags."""
        self.truncated = 0
        """Candidates whose claimed length runs past the end of the datagram."""

    def _layout(self, msgid: int) -> _Layout | None:
        layout = self._layouts.get(msgid)
        if layout is None:
            cls = self.dialect.mavlink_map.get(msgid)
            if cls is None:
                return None
            codes = bytes(cls.native_format).decode()[1:]
            fields = tuple(
                (name, 1 if code == "c" else max(1, n), code == "c")
                for name, code, n in zip(cls.ordered_fieldnames, codes, cls.array_lengths, strict=True)
            )
            defaults = {
                name: par.default
                for name, par in inspect.signature(cls.__init__).parameters.items()
                if par.default is not inspect.Parameter.empty
            }
            flat = None if any(n > 1 or is_char for _, n, is_char in fields) else tuple(f[0] for f in fields)
            flat_defaults = None if flat is None else tuple((f, defaults.get(f), f not in defaults) for f in flat)
            layout = _Layout(
                str(cls.msgname),
                int(cls.crc_extra),
                bytes((int(cls.crc_extra),)),
                int(cls.unpacker.size),
                cls.unpacker.unpack,
                cls.unpacker.pack,
                fields,
                defaults,
                flat,
                flat_defaults,
            )
            self._layouts[msgid] = layout
        return layout

    def encode(self, name: str, fields: dict[str, Any]) -> bytes:
        """One packet of ``name`` (arrays as sequences, chars as str or bytes; extensions may be left out)."""
        msgid = self._ids[name]
        layout = self._layouts.get(msgid) or self._layout(msgid)
        assert layout is not None
        values: list[Any]
        if layout.flat_defaults is not None:  # one plain value per field: most messages, all setpoints
            values = [fields[f] if required or f in fields else d for f, d, required in layout.flat_defaults]
        else:
            values = []
            for field, count, is_char in layout.fields:
                value = fields[field] if field in fields else layout.defaults[field]
                if is_char:
                    values.append(value.encode("ascii") if isinstance(value, str) else bytes(value))
                elif count > 1:
                    values.extend(value)
                else:
                    values.append(value)
        payload = layout.pack(*values).rstrip(b"\0") or b"\0"  # MAVLink 2 truncation keeps one byte
        signer = self.signer
        seq = self.seq
        self.seq = (seq + 1) & 0xFF
        body = _HEAD.pack(len(payload), 0 if signer is None else 1, 0, seq, self.sysid, self.compid, msgid & 0xFFFF,
                          msgid >> 16) + payload
        frame = b"\xfd" + body + _CRC.pack(self._crc(body + layout.extra))
        return frame if signer is None else frame + signer.signature(frame)

    def split(self, data: bytes) -> list[Frame] | None:
        """Every packet of a datagram as Frames, or None if any packet needs pymavlink's parser."""
        out: list[Frame] = []
        n = len(data)
        i = 0
        crc = self._crc
        verifier = self.verifier
        while i < n:
            if data[i] != MAGIC_V2 or i + HEADER + 2 > n or data[i + 2] & 0xFE:  # MAVLink 1, unknown flag, cut
                return None
            plen = data[i + 1]
            end = i + HEADER + plen + 2
            signed = data[i + 2]
            if signed:
                end += SIGNATURE_LEN
            if end > n:
                return None
            msgid = data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16
            layout = self._layout(msgid)
            if layout is None:
                return None
            body_end = i + HEADER + plen
            if crc(data[i + 1 : body_end] + layout.extra) != (
                data[body_end] | data[body_end + 1] << 8
            ):
                return None
            if verifier is not None and (signed or self.require_signed):
                verdict = verifier.check(data, i, end)
                if verdict != OK:
                    self.rejected[verdict] += 1
                    i = end
                    continue
            body = data[i + HEADER : body_end]
            if plen < layout.size:
                body += bytes(layout.size - plen)
            elif plen > layout.size:
                body = body[: layout.size]
            values = layout.unpack(body)
            frame = Frame(layout.name, msgid, data[i + 5], data[i + 6], data[i + 4], data[i:end])
            if layout.flat is not None:
                frame.__dict__.update(zip(layout.flat, values, strict=True))
                out.append(frame)
                i = end
                continue
            attrs = frame.__dict__
            k = 0
            for field, count, is_char in layout.fields:
                if count == 1:
                    value = values[k]
                    attrs[field] = value.split(b"\0", 1)[0].decode("ascii", "replace") if is_char else value
                else:
                    attrs[field] = values[k : k + count]
                k += count
            out.append(frame)
            i = end
        return out

    def scan(self, data: bytes) -> tuple[list[Frame], bytes]:
        """Every valid MAVLink 1/2 packet of a datagram, resynchronising after garbage, and the tail that may
        be the start of a packet continued in the next datagram (from the first candidate after the last
        packet that runs past the end; at most 279 bytes; empty if none).

        At each magic byte (0xFD, 0xFE) a packet is tried: a known message id, a length that fits the
        datagram and a matching CRC make it one, and the scan goes on after it; anything else (a stray
        magic byte, a cut or corrupted packet, an unknown id whose length cannot be trusted) moves on by
        one byte, so the packets after it still count. Signing as in :meth:`split`. Slower than
        :meth:`split` (it looks for the next magic byte instead of trusting lengths), so it is the
        fallback for datagrams :meth:`split` refuses. A tail put before the next datagram cannot hide a
        packet of that datagram either: the scan resynchronises in it like anywhere else.
        """
        out: list[Frame] = []
        tail = -1
        n = len(data)
        find = data.find
        crc = self._crc
        verifier = self.verifier
        i = 0
        v2, v1 = find(b"\xfd"), find(b"\xfe")  # the next magic bytes at or after i (-1: none left)
        while True:
            if 0 <= v2 < i:
                v2 = find(b"\xfd", i)
            if 0 <= v1 < i:
                v1 = find(b"\xfe", i)
            if v2 < 0 and v1 < 0:
                break
            i = v1 if v2 < 0 or 0 <= v1 < v2 else v2
            is_v2 = data[i] == MAGIC_V2
            # (past the end when not even the header is there)
            if is_v2:
                end = i + HEADER + 2 + (data[i + 1] + (SIGNATURE_LEN if data[i + 2] & 1 else 0) if i + 2 < n else 0)
            else:
                end = i + HEADER_V1 + 2 + (data[i + 1] if i + 1 < n else 0)
            if end > n:
                self.truncated += 1
                if tail < 0:
                    tail = i
                i += 1
                continue
            if is_v2:
                plen = data[i + 1]
                flags = data[i + 2]
                msgid = data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16
                layout = self._layout(msgid)
                if layout is None or flags & 0xFE:
                    self.unknown += 1
                    i += 1
                    continue
                start = i + HEADER
                seq, sysid, compid = data[i + 4], data[i + 5], data[i + 6]
            else:
                plen = data[i + 1]
                msgid = data[i + 5]
                layout = self._layout(msgid)
                if layout is None:
                    self.unknown += 1
                    i += 1
                    continue
                flags = 0
                start = i + HEADER_V1
                seq, sysid, compid = data[i + 2], data[i + 3], data[i + 4]
            body_end = start + plen
            if crc(data[i + 1 : body_end] + layout.extra) != data[body_end] | data[body_end + 1] << 8:
                self.bad_crc += 1
                i += 1
                continue
            if verifier is not None and (flags or self.require_signed):
                verdict = verifier.check(data, i, end) if flags else UNSIGNED  # MAVLink 1 is never signed
                if verdict != OK:
                    self.rejected[verdict] += 1
                    i, tail = end, -1  # a packet all the same: any tail starts after it
                    continue
            out.append(self._frame(layout, msgid, sysid, compid, seq, data[start:body_end], data[i:end]))
            i = end
            tail = -1
        return out, (data[tail:] if tail >= 0 else b"")

    @staticmethod
    def _frame(layout: _Layout, msgid: int, sysid: int, compid: int, seq: int, body: bytes, buf: bytes) -> Frame:
        """A Frame from a checked payload (MAVLink 2 truncation undone, extra bytes ignored)."""
        if len(body) < layout.size:
            body += bytes(layout.size - len(body))
        elif len(body) > layout.size:
            body = body[: layout.size]
        values = layout.unpack(body)
        frame = Frame(layout.name, msgid, sysid, compid, seq, buf)
        attrs = frame.__dict__
        if layout.flat is not None:
            attrs.update(zip(layout.flat, values, strict=True))
            return frame
        k = 0
        for field, count, is_char in layout.fields:
            if count == 1:
                value = values[k]
                attrs[field] = value.split(b"\0", 1)[0].decode("ascii", "replace") if is_char else value
            else:
                attrs[field] = values[k : k + count]
            k += count
        return frame
