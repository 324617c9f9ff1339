"""The compiled framing (sitl/mavlink/codec_kernel.py) gives the bytes of the Python paths."""

from __future__ import annotations

import numpy as np
import pytest

from sitl.mavlink import codec as codec_module
from sitl.mavlink.codec import Codec
from swarmctl.mavlink import dialect as swarm_dialect

pytest.importorskip("numba")


def _random_rows(codec: Codec, msgid: int, m: int, rng: np.random.Generator) -> np.ndarray:
    """m payloads of random bytes, with runs of trailing zeros (truncation) and all-zero rows."""
    spec = codec.spec(msgid)
    raw = rng.integers(0, 256, size=(m, spec.length), dtype=np.uint8)
    for r in range(m):
        keep = int(rng.integers(0, spec.length + 1))
        raw[r, keep:] = 0
    return raw.view(spec.dtype).reshape(m)


def test_every_message_of_the_dialect_frames_as_in_python() -> None:
    codec = Codec(swarm_dialect.load())
    rng = np.random.default_rng(7)
    for msgid in sorted(codec.dialect.mavlink_map):
        spec = codec.spec(msgid)
        for m in (1, 2, 5, 40):
            rows = _random_rows(codec, msgid, m, rng)
            seq = rng.integers(0, 1000, size=m)
            sysid = rng.integers(1, 255, size=m)
            compiled = codec._frame_compiled(spec, rows, seq, sysid, 1)
            assert compiled == codec._frame_small(spec, rows, seq, sysid, 1), spec.name
            if m > codec_module.SMALL_BATCH:  # the numpy array path of large batches, too
                saved, codec_module._frame_rows = codec_module._frame_rows, None
                try:
                    assert compiled == codec.frame_batch(spec, rows, seq, sysid, 1), spec.name
                finally:
                    codec_module._frame_rows = saved
            for pkt in compiled:
                (msg,) = codec.parse(pkt)
                assert msg.msgid == msgid


def test_a_scalar_component_and_sequence_are_taken_for_every_row() -> None:
    codec = Codec(swarm_dialect.load())
    spec = codec.spec("HEARTBEAT")
    rows = np.zeros(3, dtype=spec.dtype)
    rows["type"] = 2
    sysid = np.array([1, 2, 3])
    assert codec._frame_compiled(spec, rows, np.array([4, 5, 6]), sysid, 7) == codec._frame_small(
        spec, rows, np.array([4, 5, 6]), sysid, 7)
    packets = codec._frame_compiled(spec, rows, np.array([300, 301, 302]), sysid, np.array([1, 2, 3]))
    assert [p[4] for p in packets] == [300 & 0xFF, 301 & 0xFF, 302 & 0xFF]
    assert [p[6] for p in packets] == [1, 2, 3]


def test_staged_batches_frame_each_links_packets_together_in_queued_order() -> None:
    from sitl.mavlink.codec_kernel import frame_staged

    codec = Codec(swarm_dialect.load())
    rng = np.random.default_rng(3)
    n_links = 7
    jobs, bodies, links, sysids, expected = [], [], [], [], {li: [] for li in range(n_links)}
    counter = rng.integers(0, 300, size=n_links).astype(np.int64)
    reference = counter.copy()
    offset = 0
    for msgid in (32, 59020, 59011, 330, 59012):  # a step's batches: a few links each, some twice
        spec = codec.spec(msgid)
        m = int(rng.integers(1, 9))
        rows = _random_rows(codec, msgid, m, rng)
        on = rng.integers(0, n_links, size=m)
        ids = rng.integers(1, 250, size=m)
        for packet, li in zip(codec.frame_counted(spec, rows, reference, on, ids), on.tolist(), strict=True):
            expected[li].append(packet)
        jobs.append((offset, m, spec.length, msgid, spec.crc_extra))
        bodies.append(rows.view(np.uint8).reshape(-1))
        links.append(on)
        sysids.append(ids)
        offset += m * spec.length
    n_rows = sum(len(x) for x in links)
    out = np.empty(offset + 12 * n_rows, dtype=np.uint8)
    start, end, used = (np.empty(n_links, dtype=np.int64) for _ in range(3))
    first, ends = np.empty(n_links + 1, dtype=np.int64), np.empty(n_rows, dtype=np.int64)
    total, n_used = frame_staged(np.concatenate(bodies), np.array(jobs, dtype=np.int64), np.concatenate(links),
                                 np.concatenate(sysids), counter, 1, out, start, end, ends, first, used)
    raw = out[:total].tobytes()
    np.testing.assert_array_equal(counter, reference)  # the same sequence numbers as batch by batch
    assert used[:n_used].tolist() == [li for li in range(n_links) if expected[li]]
    for li in range(n_links):
        assert raw[start[li]:end[li]] == b"".join(expected[li])
        stops = ends[first[li]:first[li + 1]].tolist()
        assert [raw[a:b] for a, b in zip([start[li], *stops[:-1]], stops, strict=True)] == expected[li]


def test_pack_bounds_joins_packets_as_pack_does() -> None:
    from sitl.mavlink.codec_kernel import pack_bounds
    from swarmctl.link.transport import datagrams as _pack

    rng = np.random.default_rng(11)
    for _ in range(300):
        sizes = rng.integers(12, 300, size=int(rng.integers(1, 60)))
        sizes[rng.random(len(sizes)) < 0.02] = 1500  # longer than a datagram: alone
        packets = [bytes([k % 251]) * int(s) for k, s in enumerate(sizes)]
        raw = b"".join(packets)
        start = int(rng.integers(0, 50))
        ends = start + np.cumsum(sizes)
        bounds = np.empty(len(sizes) + 1, dtype=np.int64)
        count = pack_bounds(ends, 0, len(sizes), start, 1400, bounds)
        cuts = (bounds[: count + 1] - start).tolist()
        assert [raw[a:b] for a, b in zip(cuts[:-1], cuts[1:], strict=True)] == _pack(packets)
