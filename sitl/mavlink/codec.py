"""MAVLink 2 framing for the emulator: batch encoding with numpy and a small datagram parser.

pymavlink builds one Python object per message, which costs tens of microseconds each; the
emulator sends hundreds of messages per vehicle and second, so it encodes a whole stream (one
message type for many vehicles) at once: the payloads are a numpy structured array in wire order,
headers are filled column-wise, and only the CRC is computed per message (in C, by fastcrc).
Message layouts and CRC extras come from the generated swarmctl dialect, so the wire format is
exactly pymavlink's.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass
from types import ModuleType
from typing import Any, NamedTuple

import numpy as np

try:  # one compiled pass frames a whole batch (numba); else the Python paths below
    from sitl.mavlink.codec_kernel import frame_counted as _frame_counted
    from sitl.mavlink.codec_kernel import frame_rows as _frame_rows
except ImportError:  # pragma: no cover - numba is optional
    _frame_rows = _frame_counted = None

MAGIC_V2 = 0xFD
MAGIC_V1 = 0xFE
HEADER_LEN = 10  # magic .. msgid
SIGNATURE_LEN = 13
SMALL_BATCH = 32  # rows up to which frame_batch frames message by message (faster than the array path)
COMPILED_BATCH = 2  # rows from which frame_batch uses the compiled kernel when numba is there
IFLAG_SIGNED = 0x01
_V2_HEADER = struct.Struct("<BBBBBBBHB")
"""MAVLink 2 header: magic, length, incompat and compat flags, seq, sysid, compid, msgid (low 16, high 8 bits)."""

_NUMPY_TYPES = {
    "B": "u1",
    "b": "i1",
    "H": "<u2",
    "h": "<i2",
    "I": "<u4",
    "i": "<i4",
    "Q": "<u8",
    "q": "<i8",
    "f": "<f4",
    "d": "<f8",
}


def _crc_function(dialect: ModuleType) -> Callable[[Any], int]:
    try:
        from fastcrc import crc16  # pymavlink's own dependency; C implementation of CRC-16/MCRF4XX

        return crc16.mcrf4xx  # type: ignore[no-any-return]
    except ImportError:  # pragma: no cover - pymavlink falls back the same way
        return lambda data: int(dialect.x25crc(bytes(data)).crc)


@dataclass(frozen=True)
class MessageSpec:
    """Wire layout of one message type (payload fields in wire order)."""

    msgid: int
    name: str
    crc_extra: int
    length: int
    """Full (untruncated) payload length in bytes."""
    dtype: np.dtype[Any]
    """Packed numpy structured dtype of the payload, field names as in the XML."""
    unpacker: struct.Struct
    plan: tuple[tuple[str, int, bool], ...]
    """(field name, number of struct values, is a char array) in wire order, for decoding."""


def _spec_from_class(cls: Any) -> MessageSpec:
    fmt = bytes(cls.native_format).decode()[1:]
    fields: list[tuple[str, Any] | tuple[str, Any, tuple[int, ...]]] = []
    plan: list[tuple[str, int, bool]] = []
    for name, code, alen in zip(cls.ordered_fieldnames, fmt, cls.array_lengths, strict=True):
        if code == "c":
            fields.append((name, f"S{max(alen, 1)}"))
            plan.append((name, 1, True))
        elif alen:
            fields.append((name, _NUMPY_TYPES[code], (alen,)))
            plan.append((name, alen, False))
        else:
            fields.append((name, _NUMPY_TYPES[code]))
            plan.append((name, 1, False))
    dtype = np.dtype(fields)
    if dtype.itemsize != cls.unpacker.size:
        raise ValueError(f"layout mismatch for {cls.msgname}: {dtype.itemsize} != {cls.unpacker.size}")
    return MessageSpec(
        msgid=int(cls.id),
        name=str(cls.msgname),
        crc_extra=int(cls.crc_extra),
        length=int(cls.unpacker.size),
        dtype=dtype,
        unpacker=cls.unpacker,
        plan=tuple(plan),
    )


def _cut(raw: bytes, ends: np.ndarray) -> list[bytes]:
    """The packets of a kernel's buffer: ``raw[ends[r-1]:ends[r]]``."""
    stops = ends.tolist()
    return [raw[a:b] for a, b in zip([0, *stops[:-1]], stops, strict=True)]


def _as_int64(x: Any, m: int) -> np.ndarray:
    """Per-row integers (m,) int64 from a scalar or an (m,) array, for the compiled kernel."""
    if isinstance(x, np.ndarray) and x.ndim == 1:
        return x if x.dtype == np.int64 else x.astype(np.int64)
    return np.full(m, int(x), dtype=np.int64)


def _as_list(x: Any, m: int) -> list[int]:
    """Per-row integers from a scalar or an (m,) array (np.broadcast_to costs microseconds)."""
    if isinstance(x, np.ndarray) and x.ndim == 1:
        return [int(v) for v in x.tolist()]
    return [int(x)] * m


class _Decoder(NamedTuple):
    """What :meth:`Codec.parse` needs of one message id, looked up once per packet."""

    spec: MessageSpec
    extra: bytes
    """The CRC extra byte, appended to the checked span."""
    length: int
    """Full payload length, bytes (a truncated payload is padded with zeros to it)."""
    unpack: Callable[[bytes], tuple[Any, ...]]
    unpack_from: Callable[[bytes, int], tuple[Any, ...]]
    names: tuple[str, ...] | None
    """Field names in wire order when every field is a scalar number (the dict is built in one call);
    None: arrays or strings, decoded field by field."""


@dataclass(slots=True)
class Inbound:
    """One decoded incoming message."""

    msgid: int
    name: str
    sysid: int
    compid: int
    fields: dict[str, Any]


class Codec:
    """Encoder/decoder bound to a generated pymavlink dialect module."""

    def __init__(self, dialect: ModuleType) -> None:
        self.dialect = dialect
        self._crc = _crc_function(dialect)
        self._specs: dict[int, MessageSpec] = {}
        self._by_name: dict[str, int] = {}
        self._decoders: dict[int, _Decoder] = {}
        # Parse rejects (error paths only, so counting costs the valid path nothing).
        self.bad_crc = 0
        """Candidate packets (a magic byte) whose CRC did not match: resynchronised on the next byte."""
        self.unknown_ids = 0
        """Candidate packets of a message id the dialect does not define."""
        self.truncated = 0
        """Datagrams that ended inside a packet."""
        for msgid, cls in dialect.mavlink_map.items():
            self._by_name[str(cls.msgname)] = int(msgid)

    def spec(self, key: int | str) -> MessageSpec:
        """Layout of a message, by id or name."""
        msgid = self._by_name[key] if isinstance(key, str) else key
        spec = self._specs.get(msgid)
        if spec is None:
            spec = _spec_from_class(self.dialect.mavlink_map[msgid])
            self._specs[msgid] = spec
        return spec

    def known(self, msgid: int) -> bool:
        return msgid in self.dialect.mavlink_map

    # ------------------------------------------------------------------ encoding

    def frame_batch(
        self,
        spec: MessageSpec,
        payload: np.ndarray,
        seq: np.ndarray,
        sysid: np.ndarray,
        compid: int | np.ndarray,
    ) -> list[bytes]:
        """Frame ``m`` payloads (structured array of ``spec.dtype``) as MAVLink 2 packets.

        Trailing zero bytes are truncated as MAVLink 2 requires; ``seq``/``sysid`` are per row.
        """
        m = payload.shape[0]
        if m == 0:
            return []
        if _frame_rows is not None and m >= COMPILED_BATCH:
            return self._frame_compiled(spec, payload, seq, sysid, compid)
        if m <= SMALL_BATCH:
            return self._frame_small(spec, payload, seq, sysid, compid)
        plen = spec.length
        body = payload.view(np.uint8).reshape(m, plen)
        nonzero = body != 0
        last = plen - np.argmax(nonzero[:, ::-1], axis=1)
        lens = np.where(nonzero.any(axis=1), last, 1)
        width = HEADER_LEN + plen + 1
        buf = np.zeros((m, width), dtype=np.uint8)
        buf[:, 0] = MAGIC_V2
        buf[:, 1] = lens
        buf[:, 4] = seq
        buf[:, 5] = sysid
        buf[:, 6] = compid
        buf[:, 7] = spec.msgid & 0xFF
        buf[:, 8] = (spec.msgid >> 8) & 0xFF
        buf[:, 9] = spec.msgid >> 16
        buf[:, HEADER_LEN : HEADER_LEN + plen] = body
        # The CRC covers header (without magic), payload and the CRC extra byte: put the extra right
        # after each truncated payload so one contiguous slice feeds the CRC.
        buf[np.arange(m), HEADER_LEN + lens] = spec.crc_extra
        raw = buf.tobytes()
        view = memoryview(raw)
        crc = self._crc
        out: list[bytes] = []
        append = out.append
        offset = 0
        for length in lens.tolist():
            end = offset + HEADER_LEN + length
            append(raw[offset:end] + crc(view[offset + 1 : end + 1]).to_bytes(2, "little"))
            offset += width
        return out

    def frame_counted(
        self,
        spec: MessageSpec,
        payload: np.ndarray,
        counter: np.ndarray,
        links: np.ndarray,
        sysid: np.ndarray,
        compid: int = 1,
    ) -> list[bytes]:
        """:meth:`frame_batch` with the sequence numbers of the sending links: row r goes out on link
        ``links[r]`` with sequence ``counter[links[r]] & 0xFF`` (``counter``: int64, one per link, incremented
        row by row, so several rows on one link are numbered in row order)."""
        m = payload.shape[0]
        if m == 0:
            return []
        if _frame_counted is None:  # pragma: no cover - numba is optional
            seq = np.empty(m, dtype=np.int64)
            for r, li in enumerate(links.tolist()):
                seq[r] = counter[li] & 0xFF
                counter[li] += 1
            return self.frame_batch(spec, payload, seq, sysid, compid)
        plen = spec.length
        body = np.ascontiguousarray(payload).view(np.uint8).reshape(m, plen)
        out = np.empty(m * (plen + HEADER_LEN + 2), dtype=np.uint8)
        ends = np.empty(m, dtype=np.int64)
        total = _frame_counted(body, counter, links, sysid, compid, spec.msgid, spec.crc_extra, out, ends)
        return _cut(out[:total].tobytes(), ends)

    def _frame_compiled(
        self,
        spec: MessageSpec,
        payload: np.ndarray,
        seq: np.ndarray,
        sysid: np.ndarray,
        compid: int | np.ndarray,
    ) -> list[bytes]:
        """:meth:`frame_batch` in one compiled pass (:mod:`sitl.mavlink.codec_kernel`); Python only cuts the
        packets out of the kernel's buffer."""
        assert _frame_rows is not None
        m = payload.shape[0]
        plen = spec.length
        body = np.ascontiguousarray(payload).view(np.uint8).reshape(m, plen)
        out = np.empty(m * (plen + HEADER_LEN + 2), dtype=np.uint8)
        ends = np.empty(m, dtype=np.int64)
        total = _frame_rows(body, _as_int64(seq, m), _as_int64(sysid, m), _as_int64(compid, m), spec.msgid,
                            spec.crc_extra, out, ends)
        return _cut(out[:total].tobytes(), ends)

    def _frame_small(
        self,
        spec: MessageSpec,
        payload: np.ndarray,
        seq: np.ndarray,
        sysid: np.ndarray,
        compid: int | np.ndarray,
    ) -> list[bytes]:
        """:meth:`frame_batch` message by message (for a few rows the arrays cost more than they save)."""
        plen = spec.length
        raw = payload.tobytes()
        ids = bytes((spec.msgid & 0xFF, (spec.msgid >> 8) & 0xFF, spec.msgid >> 16))
        extra = bytes((spec.crc_extra,))
        m = len(payload)
        seqs, sysids, compids = (_as_list(x, m) for x in (seq, sysid, compid))
        crc = self._crc
        out: list[bytes] = []
        for r in range(m):
            body = raw[r * plen : (r + 1) * plen].rstrip(b"\0") or b"\0"  # MAVLink 2 truncation, >= 1 byte
            head = bytes((len(body), 0, 0, seqs[r] & 0xFF, sysids[r] & 0xFF, compids[r] & 0xFF)) + ids
            out.append(b"\xfd" + head + body + crc(head + body + extra).to_bytes(2, "little"))
        return out

    def payload(self, key: int | str, /, **values: Any) -> np.ndarray:
        """A one-row payload array with the given fields set (others zero)."""
        spec = self.spec(key)
        row = np.zeros(1, dtype=spec.dtype)
        for name, value in values.items():
            row[name] = value
        return row

    def frame_one(self, key: int | str, seq: int, sysid: int, compid: int, /, **values: Any) -> bytes:
        """Frame a single message given by field values."""
        spec = self.spec(key)
        row = self.payload(spec.msgid, **values)
        return self.frame_batch(spec, row, np.array([seq]), np.array([sysid]), compid)[0]

    # ------------------------------------------------------------------ decoding

    def _decoder(self, msgid: int) -> _Decoder:
        """How to decode one message id (cached: the parser looks it up once per packet)."""
        dec = self._decoders.get(msgid)
        if dec is None:
            spec = self.spec(msgid)
            simple = all(count == 1 and not is_str for _, count, is_str in spec.plan)
            names = tuple(name for name, _, _ in spec.plan) if simple else None
            dec = _Decoder(spec, bytes((spec.crc_extra,)), spec.length, spec.unpacker.unpack,
                           spec.unpacker.unpack_from, names)
            self._decoders[msgid] = dec
        return dec

    def unpack_all(
        self, data: bytes, check: Callable[[bytes, int, int, int, int], bool] | None = None
    ) -> list[tuple[int, int, int, tuple[Any, ...]]]:
        """Every valid MAVLink 1/2 packet of a datagram as (msgid, sysid, compid, field values in wire order,
        as ``struct`` unpacks them: char arrays as bytes, arrays flattened); bad CRCs and unknown ids are
        skipped (and counted). :meth:`parse` builds the messages from these; a receiver that knows a hot
        message's layout reads its values directly (no dictionary per packet).

        ``check(data, start, end, sysid, compid)`` (MAVLink signing) sees every packet with a valid CRC
        (``end`` after its signature, if any) and drops it by returning False.
        """
        out: list[tuple[int, int, int, tuple[Any, ...]]] = []
        n = len(data)
        i = 0
        crc = self._crc
        mavmap = self.dialect.mavlink_map
        decoders = self._decoders
        head = _V2_HEADER.unpack_from
        while i < n:
            magic = data[i]
            if magic == MAGIC_V2:
                if i + 12 > n:
                    self.truncated += 1
                    break
                _, plen, incompat, _, _, sysid, compid, msgid, msgid_hi = head(data, i)
                end = i + HEADER_LEN + plen + 2
                if incompat & IFLAG_SIGNED:
                    end += SIGNATURE_LEN
                if end > n:
                    # A cut packet, or a stray magic byte whose "length" runs past the end: resynchronise
                    # rather than give up, so whole packets after it in the datagram still count.
                    self.truncated += 1
                    i += 1
                    continue
                msgid |= msgid_hi << 16
                body_start = i + HEADER_LEN
            elif magic == MAGIC_V1:
                if i + 8 > n:
                    self.truncated += 1
                    break
                plen = data[i + 1]
                end = i + 6 + plen + 2
                if end > n:
                    self.truncated += 1
                    i += 1
                    continue
                msgid = data[i + 5]
                sysid = data[i + 3]
                compid = data[i + 4]
                body_start = i + 6
            else:
                i += 1
                continue
            dec = decoders.get(msgid)
            if dec is None:
                if msgid not in mavmap:
                    # Its CRC cannot be checked, so its length cannot be trusted either (a stray magic byte
                    # would swallow the packets after it): resynchronise on the next magic byte.
                    self.unknown_ids += 1
                    i += 1
                    continue
                dec = self._decoder(msgid)
            crc_pos = body_start + plen
            if crc(data[i + 1 : crc_pos] + dec.extra) != data[crc_pos] | data[crc_pos + 1] << 8:
                self.bad_crc += 1
                i += 1  # not a packet boundary after all: resynchronise on the next magic byte
                continue
            if check is not None and not check(data, i, end, sysid, compid):
                i = end
                continue
            length = dec.length
            if plen >= length:
                values = dec.unpack_from(data, body_start)  # whole (longer: extension fields, ignored)
            else:  # MAVLink 2 truncated the trailing zero bytes
                values = dec.unpack(data[body_start:crc_pos] + bytes(length - plen))
            out.append((msgid, sysid, compid, values))
            i = end
        return out

    def fields(self, msgid: int, values: tuple[Any, ...]) -> dict[str, Any]:
        """Field name -> value of a message from :meth:`unpack_all`'s values (char arrays decoded to str,
        arrays as tuples)."""
        dec = self._decoders.get(msgid) or self._decoder(msgid)
        names = dec.names
        if names is not None:  # scalar fields only: one C-level dict build
            return dict(zip(names, values, strict=True))
        fields: dict[str, Any] = {}
        k = 0
        for name, count, is_str in dec.spec.plan:
            if count == 1:
                value = values[k]
                fields[name] = value.rstrip(b"\0").decode("ascii", "replace") if is_str else value
            else:
                fields[name] = values[k : k + count]
            k += count
        return fields

    def inbound(self, msgid: int, sysid: int, compid: int, values: tuple[Any, ...]) -> Inbound:
        """The :class:`Inbound` of one packet from :meth:`unpack_all`."""
        return Inbound(msgid, self.spec(msgid).name, sysid, compid, self.fields(msgid, values))

    def parse(self, data: bytes, check: Callable[[bytes, int, int, int, int], bool] | None = None) -> list[Inbound]:
        """Decode every valid MAVLink 1/2 packet of a datagram; bad CRCs and unknown ids are skipped.

        ``check(data, start, end, sysid, compid)`` (MAVLink signing) sees every packet with a valid CRC
        (``end`` after its signature, if any) and drops it by returning False.
        """
        inbound = self.inbound
        return [inbound(msgid, sysid, compid, values) for msgid, sysid, compid, values in self.unpack_all(data, check)]
