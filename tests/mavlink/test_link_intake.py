"""The compiled intake (swarmctl.link.intake) against the Python codec and pymavlink's encoder."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from swarmctl import mavlink as swarm_mavlink
from swarmctl.link import decode as dec
from swarmctl.link import intake
from swarmctl.link.mavlink_link import MavlinkLink
from swarmctl.link.telemetry import VehicleTelemetry
from swarmctl.link.transport import MemoryTransport

pytestmark = pytest.mark.skipif(not intake.AVAILABLE, reason="the compiled intake needs numba (swarmctl[fast])")

SYSID = 7


def _messages(d: Any, rng: np.random.Generator, k: int) -> list[Any]:
    """One of each hot message and a few others, with random fields; some zeros at the end of payloads
    (MAVLink 2 truncates them) and NaNs."""
    t = int(rng.integers(0, 2**40))
    count = int(rng.integers(0, 21))
    ranges = [float(np.float32(r)) for r in rng.uniform(0, 40, 20)]
    ranges[int(rng.integers(0, 20))] = math.nan
    peers = [int(p) for p in rng.integers(1, 250, 20)]
    hi = int(rng.integers(100, 2000))
    dist = [int(v) for v in rng.choice([hi + 1, 0xFFFF, *rng.integers(0, hi + 1, 6)], 72)]
    if k % 5 == 4:
        dist[3] = hi + 7  # impossible: beyond max_distance
    frame = [1, 0, 12][k % 3]  # LOCAL_NED, GLOBAL, BODY_FRD (refused: needs the attitude)
    return [
        d.MAVLink_local_position_ned_message(t // 1000 % 2**32, *map(float, rng.normal(0, 50, 6))),
        d.MAVLink_uwb_range_set_message(time_usec=t, count=count, peer_sysid=peers, range=ranges, range_std=0.05,
                                         flags=int(rng.integers(0, 2))),
        d.MAVLink_target_detection_message(t, *map(float, rng.normal(0, 20, 3)), 0.1, int(k % 2)),
        d.MAVLink_obstacle_distance_message(time_usec=t, sensor_type=0, distances=dist, increment=5, min_distance=20,
                                            max_distance=hi, increment_f=5.0 if k % 2 else 0.0,
                                            angle_offset=float(k % 3) * 2.5, frame=frame),
        d.MAVLink_swarm_step_message(step=k, time_usec=t),
        d.MAVLink_heartbeat_message(2, 12, 157, 0, 4, 3),
        d.MAVLink_local_position_ned_message(0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),  # all truncated to one byte
    ]


def _datagrams(n: int = 60) -> list[bytes]:
    d = swarm_mavlink.load()
    mav = d.MAVLink(None, srcSystem=SYSID, srcComponent=1)
    rng = np.random.default_rng(5)
    return [b"".join(m.pack(mav) for m in _messages(d, rng, k)) for k in range(n)]


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return bool(a == b or (isinstance(a, float) and math.isnan(a) and math.isnan(b)))


def _drained(datagrams: list[bytes], compiled: bool) -> tuple[list[Any], MavlinkLink]:
    """Every datagram through a real link's drain (its compiled intake on or off), one drain each."""
    ours, theirs = MemoryTransport.pair()
    link = MavlinkLink(ours, sysid=SYSID)
    if not compiled:
        link._scanner = None
    out = []
    for data in datagrams:
        theirs.write(data)
        out.append(link.drain())
    return out, link


def test_hot_frames_carry_the_fields_of_the_python_codec_and_the_same_obstacle_vectors() -> None:
    dgs = _datagrams()
    fast, _ = _drained(dgs, compiled=True)
    slow, _ = _drained(dgs, compiled=False)
    hot = 0
    for got, ref in zip(fast, slow, strict=True):
        assert [m.get_msgbuf() for m in got] == [m.get_msgbuf() for m in ref]
        for a, b in zip(got, ref, strict=True):
            assert (a.get_type(), a.get_msgId(), a.get_srcSystem(), a.get_srcComponent(), a.get_seq()) == (
                b.get_type(), b.get_msgId(), b.get_srcSystem(), b.get_srcComponent(), b.get_seq())
            if not isinstance(a, intake.HotFrame):
                continue
            hot += 1
            for name in a.to_dict():
                if name != "mavpackettype":
                    assert _same(getattr(a, name), getattr(b, name)), (a.get_type(), name)
            if a.get_type() == "OBSTACLE_DISTANCE":
                sample = dec.decode_obstacle_distance(b)
                if sample is None:
                    assert a.extra is None
                else:  # bit for bit: the same arithmetic in the same order
                    assert np.array_equal(a.extra, sample.points, equal_nan=True)
    assert hot == 60 * 6


def test_telemetry_ends_the_same_from_hot_frames_as_from_the_python_codec() -> None:
    dgs = _datagrams()
    tels = []
    for compiled in (True, False):
        tel = VehicleTelemetry("v", (245, 190))
        for k, msgs in enumerate(_drained(dgs, compiled)[0]):
            tel.ingest(msgs, k * 0.1)
        tels.append(tel)
    fast, slow = tels
    for name in ("positions", "ranges", "detections"):
        assert _same(tuple(map(tuple, getattr(fast, name))), tuple(map(tuple, getattr(slow, name))))
    assert len(fast.proximity) == len(slow.proximity) > 0
    for a, b in zip(fast.proximity, slow.proximity, strict=True):
        assert a.t_us == b.t_us and a.max_range_m == b.max_range_m
        assert np.array_equal(a.points, b.points, equal_nan=True)
    assert fast.step == slow.step and fast.rejected == slow.rejected and fast.rejected["OBSTACLE_DISTANCE"] > 0
    assert fast.counts == slow.counts and fast.clock_offset_us == slow.clock_offset_us


def test_other_systems_are_counted_and_dropped() -> None:
    d = swarm_mavlink.load()
    other = d.MAVLink(None, srcSystem=SYSID + 1, srcComponent=1)
    data = _datagrams(1)[0] + d.MAVLink_swarm_step_message(step=5, time_usec=5).pack(other)
    (msgs,), link = _drained([data], compiled=True)
    assert len(msgs) == 7 and all(m.get_srcSystem() == SYSID for m in msgs)
    assert link.stats.foreign == 1 and link.stats.packets_in == 7


@pytest.mark.parametrize("damage", ["garbage before", "bad crc", "cut", "mavlink 1", "unknown id"])
def test_a_datagram_that_is_not_clean_mavlink_2_is_refused_whole_and_parsed_as_before(damage: str) -> None:
    scanner = intake.Scanner(intake.tables(swarm_mavlink.load()))
    data = bytearray(_datagrams(1)[0])
    if damage == "garbage before":
        data[:0] = b"\x00\x13"
    elif damage == "bad crc":
        data[30] ^= 0x40
    elif damage == "cut":
        del data[-3:]
    elif damage == "mavlink 1":
        data[:0] = b"\xfe\x09\x00\x07\x01\x00" + bytes(11)  # a MAVLink 1 HEARTBEAT's shape
    else:
        data[7:10] = b"\xee\xee\x00"  # an id the dialect does not have
    assert scanner.scan(bytes(data)) is None
    fast, _ = _drained([bytes(data)], compiled=True)
    slow, _ = _drained([bytes(data)], compiled=False)
    assert [m.get_msgbuf() for m in fast[0]] == [m.get_msgbuf() for m in slow[0]] != []
