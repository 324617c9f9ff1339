"""The compiled intake of a datagram: frame boundaries, CRCs and the hot messages' fields in one pass.

Every control step brings each vehicle's sensor and clock messages (LOCAL_POSITION_NED, UWB_RANGE_SET,
TARGET_DETECTION, OBSTACLE_DISTANCE, SWARM_STEP): at 64 vehicles some 450 packets a step. Split and
decoded one Python object at a time they cost about 20 µs each, most of a lockstep step's time on the
ground side. :func:`scan` walks a whole datagram in one numba call: it checks every packet's header and
CRC (MAVLink 2 with the dialect's CRC extras) and decodes the fields of the hot messages into one row of
doubles each, MAVLink 2 zero truncation undone; OBSTACLE_DISTANCE also gets its obstacle vectors, as
:func:`~.decode.decode_obstacle_distance` computes them. The link turns a hot row into a :class:`HotFrame`
(a message that reads its fields from the row) and unpacks the rest with the generic codec. A link whose
telemetry keeps its histories in a :class:`~.history.History` (``MavlinkLink.route_hot``, what ``fly``
does) skips the objects: :func:`_scan_into` puts the hot messages straight into the history with the
telemetry's own checks (``history.put_*``) and writes the datagram's tlog records, so only the other
messages (HEARTBEAT, SYS_STATUS, ...) become Python objects.

A datagram that is not clean MAVLink 2 of known ids with good CRCs (garbage, MAVLink 1, a cut packet) is
refused whole and takes the resynchronising parser (:meth:`~.frames.FrameCodec.scan`), as before.
numba is optional (``swarmctl[fast]``): without it :data:`AVAILABLE` is False and the links keep the
Python path, which gives the same messages.
"""

from __future__ import annotations

import functools
import math
import struct
from dataclasses import dataclass
from types import ModuleType
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import history
from .frames import Packet

try:
    from numba import njit
except ImportError:  # pragma: no cover - the fast extra is not installed
    njit = None

AVAILABLE = njit is not None
"""Whether the compiled intake can run (numba importable)."""

HOT = history.HOT
"""The messages decoded in the compiled pass, in kind order (kind k is HOT[k]): the history's hot messages."""
OBSTACLE = HOT.index("OBSTACLE_DISTANCE")
ELEMENTS = 72
"""OBSTACLE_DISTANCE.distances."""
UINT16_MAX = 0xFFFF
MAX_IDS = 1 << 16
"""Message ids below this are looked up in tables (every id of the dialect is)."""
_CODES = {"B": 0, "b": 1, "H": 2, "h": 3, "I": 4, "i": 5, "Q": 6, "q": 7, "f": 8, "d": 9, "c": 0}
"""struct codes -> the scanner's type codes (a char is read as a byte)."""
# Fields of OBSTACLE_DISTANCE by their index in its row (wire order, arrays flattened).
_OB_TIME, _OB_DIST, _OB_MIN, _OB_MAX, _OB_INC, _OB_INC_F, _OB_OFFSET, _OB_FRAME = 0, 1, 73, 74, 76, 77, 78, 79
_NORTH_ALIGNED = (0, 1)
"""MAV_FRAME_GLOBAL, MAV_FRAME_LOCAL_NED (decode._NORTH_ALIGNED_FRAMES)."""


@dataclass(frozen=True, slots=True)
class HotLayout:
    """A hot message's row: field name -> (first index, count, is an integer)."""

    name: str
    index: dict[str, tuple[int, int, bool]]


class Tables:
    """The scanner's lookup tables for one pymavlink dialect module."""

    def __init__(self, dialect: ModuleType) -> None:
        self.extra = np.full(MAX_IDS, -1, np.int16)
        """CRC extra per message id (-1: not in the dialect)."""
        self.kind = np.full(MAX_IDS, -1, np.int8)
        """Hot kind per message id (-1: decoded by the generic codec)."""
        for msgid, cls in dialect.mavlink_map.items():
            if msgid < MAX_IDS:
                self.extra[msgid] = int(cls.crc_extra)
        width = 0
        row_len: list[int] = []
        specs = []
        self.layouts: list[HotLayout] = []
        for k, name in enumerate(HOT):
            cls = next(c for c in dialect.mavlink_map.values() if c.msgname == name)
            self.kind[int(cls.id)] = k
            codes = bytes(cls.native_format).decode()[1:]
            fields, index, off, col = [], {}, 0, 0
            for fname, code, n in zip(cls.ordered_fieldnames, codes, cls.array_lengths, strict=True):
                count = max(1, n)
                fields.append((off, _CODES[code], count))
                index[fname] = (col, count, code not in "fd")
                off += struct.calcsize("<" + code) * count
                col += count
            width = max(width, col)
            row_len.append(col)
            specs.append((fields, int(cls.unpacker.size)))
            self.layouts.append(HotLayout(name, index))
        ob = self.layouts[OBSTACLE].index
        # the compiled pass reads OBSTACLE_DISTANCE's fields at fixed columns
        assert (ob["time_usec"][0], ob["distances"][0], ob["min_distance"][0], ob["max_distance"][0],
                ob["increment"][0], ob["increment_f"][0], ob["angle_offset"][0], ob["frame"][0]) == (
            _OB_TIME, _OB_DIST, _OB_MIN, _OB_MAX, _OB_INC, _OB_INC_F, _OB_OFFSET, _OB_FRAME)
        uwb, tgt, lpn, step = (self.layouts[HOT.index(m)].index for m in
                               ("UWB_RANGE_SET", "TARGET_DETECTION", "LOCAL_POSITION_NED", "SWARM_STEP"))
        assert (uwb["time_usec"][0], uwb["range"][0], uwb["range_std"][0], uwb["count"][0], uwb["peer_sysid"][0],
                uwb["flags"][0], uwb["range"][1]) == (0, 1, _UWB_STD, _UWB_COUNT, _UWB_PEERS, _UWB_FLAGS, history.PEERS)
        assert [tgt[k][0] for k in ("time_usec", "x", "y", "z", "position_std", "flags")] == list(range(6))
        assert [lpn[k][0] for k in ("time_boot_ms", "x", "y", "z", "vx", "vy", "vz")] == list(range(7))
        assert (step["time_usec"][0], step["step"][0]) == (0, 1)
        nf = max(len(f) for f, _ in specs)
        self.width = width
        """Values of the widest hot message."""
        self.row_len = tuple(row_len)
        """Values per hot kind."""
        self.ids = np.stack([self.extra, self.kind.astype(np.int16)])
        """(2, MAX_IDS): CRC extra and hot kind per message id."""
        self.fields = np.zeros((3, len(HOT), nf), np.int64)
        """(3, kinds, fields): byte offset, type code and count of each hot kind's fields, wire order."""
        self.kinds = np.zeros((2, len(HOT)), np.int64)
        """(2, kinds): number of fields and full payload size of each hot kind."""
        for k, (fields, size) in enumerate(specs):
            self.kinds[:, k] = len(fields), size
            for j, (off, code, count) in enumerate(fields):
                self.fields[:, k, j] = off, code, count


def _scan(data, ids, fields, kinds, rows, vals, pts):  # pragma: no cover - compiled
    """The frames of a datagram into the caller's buffers: ``rows`` (start, end, msgid, payload length, sysid,
    compid, seq, kind, OBSTACLE_DISTANCE verdict (1: good, 0: impossible content or a body frame), where its
    fields start in ``vals``), the hot frames' fields one after the other in ``vals`` (1-D) and
    OBSTACLE_DISTANCE vectors in ``pts`` by frame; returns the number of frames, or -1 when the datagram
    is not clean MAVLink 2. ``ids``, ``fields``, ``kinds``: see
    :class:`Tables`. (Only the count is returned, and the arguments are few: numba boxes every array it
    returns and unboxes every argument, about a microsecond per array.)"""
    n = data.shape[0]
    extra, kind = ids[0], ids[1]
    field_off, field_code, field_count = fields[0], fields[1], fields[2]
    n_fields, size = kinds[0], kinds[1]
    scratch = np.zeros(256, np.uint8)
    u32 = np.zeros(1, np.uint32)
    u64 = np.zeros(1, np.uint64)
    as_f32 = u32.view(np.float32)
    as_f64 = u64.view(np.float64)
    used = 0
    k = 0
    i = 0
    while i < n:
        if data[i] != 0xFD or i + 12 > n or (data[i + 2] & 0xFE) != 0:
            return -1
        plen = np.int64(data[i + 1])
        end = i + 12 + plen + (13 if data[i + 2] & 1 else 0)
        if end > n:
            return -1
        msgid = np.int64(data[i + 7]) | (np.int64(data[i + 8]) << 8) | (np.int64(data[i + 9]) << 16)
        if msgid >= 65536 or extra[msgid] < 0:
            return -1
        body_end = i + 10 + plen
        crc = 0xFFFF
        for j in range(i + 1, body_end + 1):
            b = np.int64(data[j]) if j < body_end else np.int64(extra[msgid])
            t = (b ^ (crc & 0xFF)) & 0xFF
            t = (t ^ (t << 4)) & 0xFF
            crc = ((crc >> 8) ^ (t << 8) ^ (t << 3) ^ (t >> 4)) & 0xFFFF
        if crc != (np.int64(data[body_end]) | (np.int64(data[body_end + 1]) << 8)):
            return -1
        hk = np.int64(kind[msgid])
        rows[k, 0], rows[k, 1], rows[k, 2], rows[k, 3] = i, end, msgid, plen
        rows[k, 4], rows[k, 5], rows[k, 6], rows[k, 7] = data[i + 5], data[i + 6], data[i + 4], hk
        if hk >= 0:
            # the payload, zero-filled past its (truncated) length
            full = size[hk]
            for j in range(full):
                scratch[j] = data[i + 10 + j] if j < plen else 0
            rows[k, 9] = used
            col = used
            for f in range(n_fields[hk]):
                off, code = field_off[hk, f], field_code[hk, f]
                width_b = 1 if code < 2 else (2 if code < 4 else (4 if code < 6 or code == 8 else 8))
                for c in range(field_count[hk, f]):
                    o = off + c * width_b
                    u = np.uint64(0)
                    for byte in range(width_b):
                        u |= np.uint64(scratch[o + byte]) << np.uint64(8 * byte)
                    if code == 0 or code == 2 or code == 4 or code == 6:
                        v = float(u)
                    elif code == 1:
                        v = float(np.int8(np.uint8(u)))
                    elif code == 3:
                        v = float(np.int16(np.uint16(u)))
                    elif code == 5:
                        v = float(np.int32(np.uint32(u)))
                    elif code == 7:
                        v = float(np.int64(u))
                    elif code == 8:
                        u32[0] = np.uint32(u)
                        v = float(as_f32[0])
                    else:
                        u64[0] = u
                        v = as_f64[0]
                    vals[col] = v
                    col += 1
            used = col
        k += 1
        i = end
    # OBSTACLE_DISTANCE: the vectors to the obstacles (decode.decode_obstacle_distance, the same arithmetic)
    for f in range(k):
        if rows[f, 7] != OBSTACLE:
            continue
        o = rows[f, 9]
        frame = vals[o + _OB_FRAME]
        inc_f = vals[o + _OB_INC_F]
        inc = inc_f if inc_f != 0.0 else vals[o + _OB_INC]
        offset = vals[o + _OB_OFFSET]
        lo, hi = vals[o + _OB_MIN], vals[o + _OB_MAX]
        ok = (frame == 0 or frame == 1) and 0.0 < abs(inc) <= 360.0 and -360.0 <= offset <= 360.0
        ok = ok and hi != 0 and lo <= hi
        if ok:
            none = hi + 1
            for j in range(ELEMENTS):
                v = vals[o + _OB_DIST + j]
                if v != none and v != UINT16_MAX and v > hi:
                    ok = False
        if ok:
            for j in range(ELEMENTS):
                v = vals[o + _OB_DIST + j]
                if v != hi + 1 and v != UINT16_MAX:
                    a = math.radians(offset + inc * j)
                    r = 0.01 * v
                    pts[f, j, 0] = r * math.cos(a)
                    pts[f, j, 1] = r * math.sin(a)
                else:
                    pts[f, j, 0] = np.nan
                    pts[f, j, 1] = np.nan
        rows[f, 8] = 1 if ok else 0
    rows[rows.shape[0] - 1, 0] = used
    return k


_scan_compiled = njit(cache=True, nogil=True)(_scan) if njit is not None else None

TAKEN = -2
"""A row's kind once :func:`_scan_into` put its message into the history."""
# Hot fields by their index in a row (wire order; Tables checks them).
_UWB_STD, _UWB_COUNT, _UWB_PEERS, _UWB_FLAGS = 21, 22, 23, 43
_LPN, _UWB, _TGT, _STEP = 0, 1, 2, 4


def _scan_into(data, ids, fields, kinds, rows, vals, pts, f, row, own, stamp, tlog):  # pragma: no cover - compiled
    """:func:`_scan`, then the hot messages of system ``own`` straight into row ``row`` of a history array
    ``f`` (:mod:`.history`; counted, implausible ones dropped and counted as the telemetry does): their rows'
    kind becomes TAKEN. With ``stamp`` >= 0, ``own``'s packets also go into ``tlog`` as tlog records (the
    8-byte big-endian stamp, then the packet). The last row gets (values used, frames of other systems,
    other frames of ``own``, bytes of ``own``'s frames, bytes of tlog records). Returns the number of
    frames, -1 when the datagram is not clean MAVLink 2."""
    k = _scan_compiled(data, ids, fields, kinds, rows, vals, pts)
    if k < 0:
        return k
    foreign = 0
    left = 0
    nbytes = 0
    for j in range(k):
        if rows[j, 4] != own:
            foreign += 1
            continue
        nbytes += rows[j, 1] - rows[j, 0]
        hk = rows[j, 7]
        if hk < 0:
            left += 1
            continue
        o = rows[j, 9]
        if hk == _LPN:
            got = history.put_position(f, row, vals[o] * 1000.0, vals[o + 1], vals[o + 2], vals[o + 3], vals[o + 4],
                                       vals[o + 5], vals[o + 6])
        elif hk == _UWB:
            got = history.put_ranges(f, row, vals[o], vals[o + _UWB_PEERS : o + _UWB_PEERS + 20], vals[o + 1 : o + 21],
                                     np.int64(vals[o + _UWB_COUNT]), vals[o + _UWB_STD],
                                     (np.int64(vals[o + _UWB_FLAGS]) & 1) != 0)
        elif hk == _TGT:
            got = history.put_target(f, row, vals[o], vals[o + 1], vals[o + 2], vals[o + 3], vals[o + 4],
                                     (np.int64(vals[o + 5]) & 1) != 0)
        elif hk == OBSTACLE:
            if rows[j, 8] == 1:
                got = history.put_proximity(f, row, vals[o + _OB_TIME], pts[j], 0.01 * vals[o + _OB_MAX])
            else:
                got = history.REJECTED
        else:
            got = history.put_step(f, row, vals[o + 1], vals[o])
        if got == history.REJECTED:
            f[row, history.REJECT + hk] += 1.0
            f[row, history.WARN] = 1.0
        f[row, history.COUNT + hk] += 1.0
        f[row, history.FRESH] += 1.0
        rows[j, 7] = TAKEN
    m = 0
    if stamp >= 0:
        for j in range(k):
            if rows[j, 4] != own:
                continue
            for b in range(8):
                tlog[m + b] = (stamp >> (8 * (7 - b))) & 0xFF
            m += 8
            start, end = rows[j, 0], rows[j, 1]
            tlog[m : m + end - start] = data[start:end]
            m += end - start
    last = rows.shape[0] - 1
    rows[last, 1], rows[last, 2], rows[last, 3], rows[last, 4] = foreign, left, nbytes, m
    return k


_scan_into_compiled = njit(cache=True, nogil=True)(_scan_into) if njit is not None else None


@functools.lru_cache(maxsize=4)
def tables(dialect: ModuleType) -> Tables:
    """The tables of a dialect module (built once), with the scan compiled: a link is built before its
    traffic, while a cold numba cache's 3-5 s compile cannot cost a real-time flight its setpoints."""
    t = Tables(dialect)
    if _scan_compiled is not None:
        Scanner(t).scan(b"\0")
        Scanner(t).scan_into(b"\0", 1, history.History(1).f, 0, 0)
    return t


class HotFrame(Packet):
    """A hot message decoded by :func:`scan`: pymavlink's accessors, and its fields as attributes read
    from the row (integers as int, arrays as tuples). ``values`` is the row (a list of floats) for the
    telemetry's own handlers."""

    __slots__ = ("_layout", "extra", "values")

    def __init__(self, layout: HotLayout, msgid: int, sysid: int, compid: int, seq: int, buf: bytes,
                 values: list[float], extra: Any = None) -> None:
        self._layout, self._id, self._sys, self._comp, self._seq, self._buf = layout, msgid, sysid, compid, seq, buf
        self.values = values
        self.extra = extra
        """OBSTACLE_DISTANCE: the (72, 2) obstacle vectors, or None when the content is impossible."""

    def __getattr__(self, name: str) -> Any:
        try:
            col, count, is_int = self._layout.index[name]
        except KeyError:
            raise AttributeError(name) from None
        vals = self.values[col : col + count]
        if is_int:
            vals = [int(v) for v in vals]
        return vals[0] if count == 1 else tuple(vals)

    def has(self, name: str) -> bool:
        """Whether the message has a field ``name``."""
        return name in self._layout.index

    def set(self, name: str, value: float) -> None:
        """Change a field that holds one number (attributes cannot be assigned: the fields live in the row)."""
        col, count, _ = self._layout.index[name]
        if count != 1:
            raise ValueError(f"{self.get_type()}.{name} is an array")
        self.values[col] = float(value)

    def get_type(self) -> str:
        return self._layout.name

    def to_dict(self) -> dict[str, Any]:
        return {"mavpackettype": self.get_type(), **{name: getattr(self, name) for name in self._layout.index}}

    def __repr__(self) -> str:
        return f"{self.get_type()} {self.to_dict()}"


class Scanner:
    """The compiled intake of one link: the tables and the buffers the scan writes into (one per link, so
    links drained by different threads share nothing)."""

    def __init__(self, tables: Tables) -> None:
        self.tables = tables
        self._rows = np.empty((0, 10), np.int64)
        self._vals = np.empty(0)
        self._pts = np.empty((0, ELEMENTS, 2))
        self._tlog = np.empty(0, np.uint8)
        self._k = 0

    def _fit(self, size: int) -> None:
        cap = size // 12 + 2  # + the row that holds the number of values
        if cap > self._rows.shape[0]:
            self._rows = np.empty((cap, 10), np.int64)
            self._vals = np.empty(cap * self.tables.width)
            self._pts = np.empty((cap, ELEMENTS, 2))
            self._tlog = np.empty(cap * 20, np.uint8)  # a packet is at least 12 bytes, its stamp 8

    def scan(self, data: bytes) -> tuple[list[list[int]], list[float], NDArray[np.float64]] | None:
        """A clean datagram's frames: rows and the hot fields (one list; a frame's start at its row's
        last column) as lists, OBSTACLE_DISTANCE vectors (frames, 72, 2) (the scanner's buffer: copy what
        you keep); see :func:`_scan`. None when it needs the resynchronising parser."""
        assert _scan_compiled is not None
        self._fit(len(data))
        t = self.tables
        k = _scan_compiled(np.frombuffer(data, np.uint8), t.ids, t.fields, t.kinds, self._rows, self._vals, self._pts)
        if k < 0:
            return None
        return self._rows[:k].tolist(), self._vals[: self._rows[-1, 0]].tolist(), self._pts

    def scan_into(self, data: bytes, own: int, f: NDArray[np.float64], row: int, stamp: int = -1
                  ) -> tuple[int, int, int, int, int] | None:
        """A clean datagram, its hot messages of system ``own`` put into row ``row`` of the history ``f``
        (:func:`_scan_into`): (frames, frames of other systems, other frames of ``own``, bytes of ``own``'s
        frames, bytes of tlog records); :meth:`frames` then gives the frames and, with a ``stamp`` (Unix µs)
        >= 0, :meth:`tlog` ``own``'s packets as tlog records. None when it needs the resynchronising parser."""
        assert _scan_into_compiled is not None
        self._fit(len(data))
        t = self.tables
        k = _scan_into_compiled(np.frombuffer(data, np.uint8), t.ids, t.fields, t.kinds, self._rows, self._vals,
                                self._pts, f, row, own, stamp, self._tlog)
        if k < 0:
            return None
        _, foreign, left, nbytes, records = self._rows[-1, :5].tolist()
        self._k = k
        return k, foreign, left, nbytes, records

    def tlog(self, size: int) -> memoryview:
        """The last :meth:`scan_into`'s tlog records (``size`` bytes; the buffer is reused: write it now)."""
        return memoryview(self._tlog)[:size]

    def frames(self) -> list[list[int]]:
        """The rows of the last :meth:`scan_into`'s frames (see :func:`_scan`; a hot one of ``own`` is TAKEN)."""
        return self._rows[: self._k].tolist()  # type: ignore[no-any-return]
