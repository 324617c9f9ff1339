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
