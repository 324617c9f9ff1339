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


def _crc_tables() -> np.ndarray:
    """CRC-16/MCRF4XX (MAVLink's X.25: reflected polynomial 0x8408) tables for slicing by 8: row 0 is the
    bytewise table (``crc = (crc >> 8) ^ t[0][(crc ^ byte) & 0xFF]``), row k the effect of a byte followed
    by k zero bytes, so eight bytes take one step of eight independent lookups."""
    tables = np.zeros((8, 256), dtype=np.int64)
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0x8408 if crc & 1 else crc >> 1
        tables[0, byte] = crc
    for k in range(1, 8):
        for byte in range(256):
            prev = tables[k - 1, byte]
            tables[k, byte] = (prev >> 8) ^ tables[0, prev & 0xFF]
    return tables


_CRC_TABLES = _crc_tables()


@njit(cache=True, inline="always")
def _crc16(buf: np.ndarray, start: int, end: int, crc: int) -> int:  # pragma: no cover - compiled
    """CRC-16/MCRF4XX of ``buf[start:end]`` continuing from ``crc``: eight bytes a step (the per-byte
    dependency chain of the bytewise update is what costs), the rest byte by byte."""
    t = _CRC_TABLES
    k = start
    while k + 8 <= end:
        crc ^= buf[k] | (buf[k + 1] << 8)
        crc = (t[7, crc & 0xFF] ^ t[6, crc >> 8] ^ t[5, buf[k + 2]] ^ t[4, buf[k + 3]]
               ^ t[3, buf[k + 4]] ^ t[2, buf[k + 5]] ^ t[1, buf[k + 6]] ^ t[0, buf[k + 7]])
        k += 8
    while k < end:
        crc = (crc >> 8) ^ t[0, (crc ^ buf[k]) & 0xFF]
        k += 1
    return crc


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
        end = pos + HEADER_LEN + length
        crc = _crc16(out, pos + 1, end, 0xFFFF)
        crc = (crc >> 8) ^ _CRC_TABLES[0, (crc ^ crc_extra) & 0xFF]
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
    of them, their ``peer_sysid[r, :count]`` and ``range_m[r, :count]``, the rest of the row 0 and NaN (as
    the message leaves unused entries). A vehicle without a range has no row. The outputs need
    n * ceil(K / set_size) rows; returns the number of rows written.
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
            for f in range(e, set_size):
                peer_sysid[r, f] = 0
                range_m[r, f] = np.nan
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


@njit(cache=True)
def frame_staged(
    flat: np.ndarray,
    jobs: np.ndarray,
    links: np.ndarray,
    sysid: np.ndarray,
    counter: np.ndarray,
    compid: int,
    out: np.ndarray,
    link_start: np.ndarray,
    link_end: np.ndarray,
    packet_end: np.ndarray,
    link_first: np.ndarray,
    used: np.ndarray,
) -> tuple[int, int]:  # pragma: no cover - compiled
    """Frame several batches of payloads at once, the packets of each link together (a link's datagram is
    then one slice of ``out``).

    ``jobs`` (K, 5): per batch, in the order they were queued: offset of its payload rows in ``flat``
    (uint8), number of rows, payload length, message id, CRC extra. Row r of all batches together is sent
    on link ``links[r]`` with ``sysid[r]``; sequence numbers come from ``counter`` (one per link,
    incremented batch by batch, row by row: the order the packets were queued in).

    Out: link l's packets, in queued order, are ``out[link_start[l]:link_end[l]]`` (links in index order);
    packet k in ``out`` ends at ``packet_end[k]``, link l's first one being ``link_first[l]`` (one entry more
    than links: the number of packets); ``used`` lists the links with packets. ``link_start``, ``link_end``
    and ``used`` are as long as ``counter``. Returns (bytes in ``out``, links used).
    """
    n_links = counter.shape[0]
    n_rows = links.shape[0]
    size = np.zeros(n_links, dtype=np.int64)
    packets = np.zeros(n_links, dtype=np.int64)
    lengths = np.empty(n_rows, dtype=np.int64)
    r = 0
    for j in range(jobs.shape[0]):
        base, rows, plen = jobs[j, 0], jobs[j, 1], jobs[j, 2]
        for q in range(rows):
            row = base + q * plen
            length = plen
            while length > 1 and flat[row + length - 1] == 0:
                length -= 1
            lengths[r] = length
            li = links[r]
            size[li] += length + HEADER_LEN + 2
            packets[li] += 1
            r += 1
    pos = 0
    k = 0
    n_used = 0
    for li in range(n_links):
        link_start[li] = pos
        link_first[li] = k
        pos += size[li]
        link_end[li] = pos
        k += packets[li]
        if packets[li] > 0:
            used[n_used] = li
            n_used += 1
    if link_first.shape[0] > n_links:
        link_first[n_links] = k  # so that link l has link_first[l + 1] - link_first[l] packets
    cursor = link_start.copy()
    slot = link_first.copy()
    r = 0
    for j in range(jobs.shape[0]):
        base, rows, plen, msgid, crc_extra = jobs[j, 0], jobs[j, 1], jobs[j, 2], jobs[j, 3], jobs[j, 4]
        for q in range(rows):
            li = links[r]
            row = base + q * plen
            length = lengths[r]
            p = cursor[li]
            out[p] = MAGIC_V2
            out[p + 1] = length
            out[p + 2] = 0
            out[p + 3] = 0
            out[p + 4] = counter[li] & 0xFF
            counter[li] += 1
            out[p + 5] = sysid[r] & 0xFF
            out[p + 6] = compid & 0xFF
            out[p + 7] = msgid & 0xFF
            out[p + 8] = (msgid >> 8) & 0xFF
            out[p + 9] = (msgid >> 16) & 0xFF
            for b in range(length):
                out[p + HEADER_LEN + b] = flat[row + b]
            end = p + HEADER_LEN + length
            crc = _crc16(out, p + 1, end, 0xFFFF)
            crc = (crc >> 8) ^ _CRC_TABLES[0, (crc ^ crc_extra) & 0xFF]
            out[end] = crc & 0xFF
            out[end + 1] = crc >> 8
            cursor[li] = end + 2
            packet_end[slot[li]] = end + 2
            slot[li] += 1
            r += 1
    return pos, n_used


@njit(cache=True)
def pack_bounds(
    ends: np.ndarray, lo: int, hi: int, start: int, limit: int, bounds: np.ndarray
) -> int:  # pragma: no cover - compiled
    """Datagram boundaries for the packets ``ends[lo:hi]`` (their end offsets; the first starts at ``start``),
    greedily, as ``_pack`` joins packets: as many consecutive packets as fit in ``limit`` bytes (a longer one
    alone). ``bounds`` (at least hi - lo + 1) receives the start of each datagram and the end of the last;
    returns the number of datagrams."""
    bounds[0] = start
    count = 0
    chunk_start = start
    prev = start
    for k in range(lo, hi):
        end = ends[k]
        if prev > chunk_start and end - chunk_start > limit:
            count += 1
            bounds[count] = prev
            chunk_start = prev
        prev = end
    count += 1
    bounds[count] = prev
    return count
