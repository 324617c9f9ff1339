"""Numba-compiled MAVLink 2 framing of many packets at once (optional: needs numba).

:meth:`sitl.mavlink.codec.Codec.frame_batch` frames one message type for many vehicles. In Python each
packet costs a truncation, a header, a CRC call and a few byte concatenations (microseconds apiece);
a lockstep step of 64 vehicles frames several hundred. This kernel writes every packet of a batch into
one buffer in a single compiled pass (zero-byte truncation, header, payload, CRC-16/MCRF4XX with the
CRC extra byte), and Python only cuts the buffer into the packets. The bytes are exactly those of the
Python paths (tests/sitl/test_codec_kernel.py compares them for every message of the dialect).
"""

from __future__ import annotations

import numpy as np
from numba import njit

HEADER_LEN = 10  # magic .. msgid
MAGIC_V2 = 0xFD


def _crc_table() -> np.ndarray:
    """CRC-16/MCRF4XX (MAVLink's X.25: reflected polynomial 0x8408) of every byte value, for the bytewise
    table update ``crc = (crc >> 8) ^ table[(crc ^ byte) & 0xFF]``."""
    table = np.zeros(256, dtype=np.int64)
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0x8408 if crc & 1 else crc >> 1
        table[byte] = crc
    return table


_CRC_TABLE = _crc_table()


@njit(cache=True)
def frame_rows(
    body: np.ndarray,
    seq: np.ndarray,
    sysid: np.ndarray,
    compid: np.ndarray,
    msgid: int,
    crc_extra: int,
    out: np.ndarray,
    ends: np.ndarray,
) -> int:  # pragma: no cover - compiled
    """Frame the payloads ``body`` (m, L) uint8 as MAVLink 2 packets, one after another in ``out`` (uint8,
    at least m * (L + 12) bytes); ``seq``, ``sysid``, ``compid`` (m,) int64 per row (low byte used).

    ``ends[r]`` receives the offset just past packet r (packet r spans ``ends[r-1]:ends[r]``, the first
    from 0); returns the total length. Payloads lose their trailing zero bytes (at least one byte stays),
    as MAVLink 2 requires.
    """
    m, plen = body.shape
    pos = 0
    for r in range(m):
        length = plen
        while length > 1 and body[r, length - 1] == 0:
            length -= 1
        out[pos] = MAGIC_V2
        out[pos + 1] = length
        out[pos + 2] = 0
        out[pos + 3] = 0
        out[pos + 4] = seq[r] & 0xFF
        out[pos + 5] = sysid[r] & 0xFF
        out[pos + 6] = compid[r] & 0xFF
        out[pos + 7] = msgid & 0xFF
        out[pos + 8] = (msgid >> 8) & 0xFF
        out[pos + 9] = (msgid >> 16) & 0xFF
        for k in range(length):
            out[pos + HEADER_LEN + k] = body[r, k]
        # CRC-16/MCRF4XX (MAVLink's X.25) over the header without the magic, the payload and the extra byte.
        table = _CRC_TABLE
        crc = 0xFFFF
        end = pos + HEADER_LEN + length
        for k in range(pos + 1, end):
            crc = (crc >> 8) ^ table[(crc ^ out[k]) & 0xFF]
        crc = (crc >> 8) ^ table[(crc ^ crc_extra) & 0xFF]
        out[end] = crc & 0xFF
        out[end + 1] = crc >> 8
        pos = end + 2
        ends[r] = pos
    return pos


@njit(cache=True)
def range_set_rows(
    ranges: np.ndarray,
    peers: np.ndarray,
    sysids: np.ndarray,
    set_size: int,
    vehicle: np.ndarray,
    count: np.ndarray,
    peer_sysid: np.ndarray,
    range_m: np.ndarray,
) -> int:  # pragma: no cover - compiled
    """UWB_RANGE_SET rows of one period from a range table: ``ranges`` (n, K) m (NaN: no range in that
    slot) to the vehicles ``peers`` (n, K), whose system ids are ``sysids``.

    Row r gets the next ``set_size`` (or fewer) ranges of vehicle ``vehicle[r]`` in slot order: ``count[r]``
    of them, their ``peer_sysid[r, :count]`` and ``range_m[r, :count]`` (the rest left as the caller
    filled them). A vehicle without a range has no row. The outputs need n * ceil(K / set_size) rows;
    returns the number of rows written.
    """
    n, slots = ranges.shape
    r = 0
    for i in range(n):
        e = 0
        for k in range(slots):
            x = ranges[i, k]
            if x == x:
                peer_sysid[r, e] = sysids[peers[i, k]]
                range_m[r, e] = x
                e += 1
                if e == set_size:
                    vehicle[r] = i
                    count[r] = e
                    r += 1
                    e = 0
        if e > 0:
            vehicle[r] = i
            count[r] = e
            r += 1
    return r


@njit(cache=True)
def frame_counted(
    body: np.ndarray,
    counter: np.ndarray,
    links: np.ndarray,
    sysid: np.ndarray,
    compid: int,
    msgid: int,
    crc_extra: int,
    out: np.ndarray,
    ends: np.ndarray,
) -> int:  # pragma: no cover - compiled
    """:func:`frame_rows` with the sequence numbers taken from ``counter`` (int64, one per link): row r is
    sent on link ``links[r]`` with sequence ``counter[links[r]] & 0xFF``, and that counter is incremented
    (row by row: several rows on one link get consecutive numbers). ``sysid`` (m,), one ``compid``."""
    m = body.shape[0]
    seq = np.empty(m, dtype=np.int64)
    comp = np.empty(m, dtype=np.int64)
    for r in range(m):
        li = links[r]
        seq[r] = counter[li] & 0xFF
        counter[li] += 1
        comp[r] = compid
    return frame_rows(body, seq, sysid, comp, msgid, crc_extra, out, ends)


@njit(cache=True)
def due_streams(
    due_at: np.ndarray, next_due: np.ndarray, interval: np.ndarray, now: int, streams: np.ndarray, links: np.ndarray
) -> tuple[int, int]:  # pragma: no cover - compiled
    """The stream schedule at sim time ``now`` (µs): every (stream s, link l) with ``due_at[s, l] <= now`` is
    due; its next due time becomes ``due_at + interval`` (``now + interval`` when that is already past: a
    rate above the tick rate, or a new interval, does not burst), in ``due_at`` and ``next_due``.

    The due pairs go to ``streams``/``links`` (each at least S * L long), stream by stream, links in order;
    returns (number of due pairs, earliest due time left).
    """
    n_streams, n_links = due_at.shape
    k = 0
    for s in range(n_streams):
        for li in range(n_links):
            t = due_at[s, li]
            if t <= now:
                step = interval[s, li]
                nxt = t + step
                if nxt <= now:
                    nxt = now + step
                due_at[s, li] = nxt
                next_due[s, li] = nxt
                streams[k] = s
                links[k] = li
                k += 1
    earliest = due_at[0, 0]
    for s in range(n_streams):
        for li in range(n_links):
            if due_at[s, li] < earliest:
                earliest = due_at[s, li]
    return k, earliest
