"""MAVLink 2 framing on the hot path of a datagram link, from pymavlink's generated message definitions.

pymavlink builds a message object through a byte-by-byte parser state machine (about 18 µs per
message here); a lockstep swarm receives some twenty messages per step, so the framing alone would cost
a third of a millisecond per step. :class:`FrameCodec` splits a datagram on the packet lengths, checks
each CRC (with the dialect's CRC extras, in C), and unpacks the payload with the generated class's own
``struct`` layout into a :class:`Frame`, which has the accessors and attributes of a pymavlink message
(about 4 µs). Packets it does not handle (MAVLink 1, unknown ids, a bad CRC) make the caller
fall back to pymavlink's parser for that datagram. Signed packets (MAVLink 2 signing, :mod:`.signing`)
are split too; with a :class:`~.signing.Verifier` set, packets whose signature is missing (when
``require_signed``), wrong or replayed are dropped and counted in ``rejected``. Encoding is the
reverse: the generated layout, MAVLink 2 zero truncation, header and CRC (and the signature with a
:class:`~.signing.Signer` set). tests/mavlink/test_frames.py checks both byte for byte and
field for field against pymavlink.
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass
from types import ModuleType
from typing import Any

from .signing import OK, SIGNATURE_LEN, Signer, Verifier

MAGIC_V2 = 0xFD
HEADER = 10
"""Bytes before the payload (magic .. msgid)."""


def _crc16() -> Any:
    try:
        from fastcrc import crc16  # pymavlink's own (optional) dependency

        return crc16.mcrf4xx
    except ImportError:  # pragma: no cover - pymavlink falls back the same way
        from pymavlink.generator.mavcrc import x25crc_slow

        return lambda data: x25crc_slow(bytes(data)).crc


class Frame:
    """A decoded message: ``get_type()``, ``get_srcSystem()``, ``get_srcComponent()``, ``get_msgId()``,
    ``get_seq()``, ``get_msgbuf()`` as in pymavlink; fields are attributes in the dialect's units
    (arrays as tuples, char arrays as str)."""

    __slots__ = ("__dict__", "_buf", "_comp", "_id", "_seq", "_sys", "_type")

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

    def to_dict(self) -> dict[str, Any]:
        return {"mavpackettype": self._type, **self.__dict__}

    def __repr__(self) -> str:
        return f"{self._type} {self.__dict__}"


@dataclass(frozen=True, slots=True)
class _Layout:
    name: str
    crc_extra: int
    size: int
    unpack: Any
    pack: Any
    fields: tuple[tuple[str, int, bool], ...]
    """(name, values in the struct, is a char array), wire order."""
    defaults: dict[str, Any]
    """Values of the fields that may be left out (MAVLink 2 extensions), from the generated constructor."""
    flat: tuple[str, ...] | None
    """The field names in wire order when every field is one plain value (most messages), else None."""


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
            layout = _Layout(
                str(cls.msgname),
                int(cls.crc_extra),
                int(cls.unpacker.size),
                cls.unpacker.unpack,
                cls.unpacker.pack,
                fields,
                defaults,
                flat,
            )
            self._layouts[msgid] = layout
        return layout

    def encode(self, name: str, fields: dict[str, Any]) -> bytes:
        """One packet of ``name`` (arrays as sequences, chars as str or bytes; extensions may be left out)."""
        msgid = self._ids[name]
        layout = self._layout(msgid)
        assert layout is not None
        values: list[Any] = []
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
        head = bytes(
            (
                len(payload),
                0 if signer is None else 1,
                0,
                self.seq,
                self.sysid,
                self.compid,
                msgid & 0xFF,
                (msgid >> 8) & 0xFF,
                msgid >> 16,
            )
        )
        self.seq = (self.seq + 1) & 0xFF
        crc = self._crc(head + payload + bytes((layout.crc_extra,)))
        frame = b"\xfd" + head + payload + crc.to_bytes(2, "little")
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
            if crc(data[i + 1 : body_end] + bytes((layout.crc_extra,))) != (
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
