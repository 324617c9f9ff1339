"""The histories in one array (swarmctl.link.history): rings, the compiled intake's writes, the swarm sampling."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from swarmctl import mavlink as swarm_mavlink
from swarmctl.link import history as hist
from swarmctl.link import intake
from swarmctl.link.mavlink_link import MavlinkLink
from swarmctl.link.telemetry import VehicleTelemetry
from swarmctl.link.transport import MemoryTransport
from tests.mavlink.test_link_intake import SYSID, _datagrams

OWN = (245, 190)


def test_a_ring_keeps_the_newest_samples_drops_a_repeat_and_empties_on_a_reboot() -> None:
    h = hist.History(2)
    n = hist.LENGTHS[hist.POS]
    for k in range(n + 5):
        assert hist.put_position(h.f, 1, 1000.0 * k, k, 0, 0, 0, 0, 0) == hist.KEPT
    ring = hist.Ring(h.f, 1, hist.POS)
    assert len(ring) == n and [s.t_us for s in ring] == [1000 * k for k in range(5, n + 5)]
    assert ring[-1].ned == (n + 4.0, 0.0, 0.0) and ring[0].t_us == 5000
    assert hist.put_position(h.f, 1, 1000.0 * (n + 4), 9, 9, 9, 0, 0, 0) == hist.SAME
    assert hist.put_position(h.f, 1, 1.0, math.nan, 0, 0, 0, 0, 0) == hist.REJECTED
    assert hist.put_position(h.f, 1, 1.0, 0, 0, 0, 2e3, 0, 0) == hist.REJECTED  # 2 km/s
    assert len(ring) == n
    assert hist.put_position(h.f, 1, 500.0, 1, 2, 3, 0, 0, 0) == hist.KEPT  # the clock went back
    assert [tuple(s) for s in ring] == [(500, (1.0, 2.0, 3.0), (0.0, 0.0, 0.0))]
    assert not hist.Ring(h.f, 0, hist.POS) and len(hist.Ring(h.f, 0, hist.RNG)) == 0  # the other row


def _routed(datagrams: list[bytes], compiled: bool, tlog: Path) -> tuple[VehicleTelemetry, MavlinkLink]:
    """The datagrams through a link into a telemetry: the compiled intake into the history, or the Python
    codec and the handlers."""
    ours, theirs = MemoryTransport.pair()
    link = MavlinkLink(ours, sysid=SYSID, tlog=tlog, wall_clock=lambda: 1_765_000_000.25)
    tel = VehicleTelemetry("v", OWN, history=hist.History(3), row=2)
    if compiled:
        link.route_hot(tel)
    else:
        link._scanner = None
    for k, data in enumerate(datagrams):
        theirs.write(data)
        tel.ingest(link.drain(), 0.1 * k)
    link.close()
    return tel, link


def _mixed() -> list[bytes]:
    """Clean datagrams, a few damaged ones (the resynchronising parser) and other systems' packets."""
    d = swarm_mavlink.load()
    other = d.MAVLink(None, srcSystem=SYSID + 1, srcComponent=1)
    dgs = _datagrams(80)
    dgs[7] = b"\x00\x13" + dgs[7]
    dgs[11] = dgs[11] + d.MAVLink_swarm_step_message(step=99, time_usec=5).pack(other)
    dgs[12] = dgs[12][:-3]
    return dgs


@pytest.mark.skipif(not intake.AVAILABLE, reason="the compiled intake needs numba (swarmctl[fast])")
def test_the_compiled_intake_leaves_the_history_the_python_handlers_leave(tmp_path: Path) -> None:
    fast, fast_link = _routed(_mixed(), True, tmp_path / "fast.tlog")
    slow, slow_link = _routed(_mixed(), False, tmp_path / "slow.tlog")
    ff, sf = fast.history.f[2], slow.history.f[2]
    rings = slice(hist.META, None)
    assert np.array_equal(ff[rings], sf[rings], equal_nan=True)  # bit for bit: every ring, every slot
    kept = [hist.CNT, hist.CNT + 1, hist.CNT + 2, hist.CNT + 3, hist.LEN, hist.LEN + 1, hist.LEN + 2, hist.LEN + 3,
            hist.STEP, hist.STEP_T, hist.REPEATS]
    assert ff[kept].tolist() == sf[kept].tolist()
    assert fast.counts == slow.counts and fast.rejected == slow.rejected
    assert fast.rejected["OBSTACLE_DISTANCE"] > 0 and fast.heartbeat == slow.heartbeat is not None
    assert fast.clock_offset_us == slow.clock_offset_us and fast.last_wall == slow.last_wall
    assert (fast_link.stats.packets_in, fast_link.stats.bytes_in, fast_link.stats.foreign) == (
        slow_link.stats.packets_in, slow_link.stats.bytes_in, slow_link.stats.foreign)
    assert fast_link.stats.foreign == 1 and fast.step is not None and fast.step.step == 79
    assert np.array_equal(fast.history.f[:2], hist.History(2).f)  # the other rows are untouched
    logged = (tmp_path / "fast.tlog").read_bytes()
    assert logged == (tmp_path / "slow.tlog").read_bytes() and len(logged) > 80 * 400  # the same records


def _filled(rng: np.random.Generator, n: int) -> tuple[hist.History, list[VehicleTelemetry]]:
    h = hist.History(n)
    tels = [VehicleTelemetry(f"v{i}", OWN, history=h, row=i) for i in range(n)]
    for i in range(n):
        for k in range(int(rng.integers(0, 40))):
            t = 100_000.0 * k + float(rng.integers(-3, 3)) * 1000
            hist.put_position(h.f, i, t, *rng.normal(0, 20, 6))
            if rng.random() < 0.8:
                peers = rng.choice(np.arange(1, 12), 6, replace=False).astype(float)
                ranges = rng.uniform(0, 30, 6)
                ranges[rng.random(6) < 0.2] = np.nan
                hist.put_ranges(h.f, i, t, peers, ranges, 6, 0.1, bool(rng.random() < 0.9))
            if rng.random() < 0.7:
                hist.put_target(h.f, i, t, *rng.normal(0, 5, 3), 0.2, bool(rng.random() < 0.8))
            if rng.random() < 0.5:
                pts = rng.normal(0, 3, (hist.SECTORS, 2))
                pts[rng.random(hist.SECTORS) < 0.5] = np.nan
                hist.put_proximity(h.f, i, t, pts, 10.0)
    return h, tels


def test_sampling_the_swarm_at_once_gives_each_vehicles_own_queries() -> None:
    rng = np.random.default_rng(11)
    n, d, period = 9, 4, 100_000
    h, tels = _filled(rng, n)
    peers = rng.integers(1, 12, (n, d))
    peers[rng.random((n, d)) < 0.25] = -1
    found = np.zeros(5)
    for _ in range(20):
        epochs = rng.integers(0, 4_000_000, n)
        active = rng.random(n) < 0.9
        delta, ranges, target, valid, prox, state, missing = hist.sample(
            h.f, np.arange(n), epochs, float(period), peers, active, True)
        lost = [0, 0]
        for i, tel in enumerate(tels):
            t = int(epochs[i])
            if not active[i]:
                assert np.isnan(delta[i]).all() and np.isnan(state[i]).all() and not valid[i]
                continue
            a, b = tel.position_at(t), tel.position_at(t - period)
            if a is None or b is None:
                lost[0] += 1
                assert np.isnan(delta[i]).all()
            else:
                assert delta[i].tolist() == [a.ned[0] - b.ned[0], a.ned[1] - b.ned[1]]
            assert (a is None and np.isnan(state[i]).all()) or state[i].tolist() == [*a.ned, *a.vel]
            got = tel.ranges_at(t, period)
            for j in range(d):
                if peers[i, j] >= 0:
                    r = got.get(int(peers[i, j]))
                    lost[1] += r is None
                    assert (r is None and math.isnan(ranges[i, j])) or ranges[i, j] == r.range_m
            det = tel.detection_at(t, period)
            assert valid[i] == (det is not None)
            if det is not None:
                assert target[i].tolist() == [-det.ned[0], -det.ned[1]]
            seen = tel.proximity_at(t, period)
            if seen is None:
                assert np.isnan(prox[i]).all()
            else:
                assert np.array_equal(prox[i], seen, equal_nan=True)
        assert missing.tolist() == lost
        found += [np.isfinite(delta).any(), np.isfinite(ranges).any(), valid.any(), np.isfinite(prox).any(),
                  lost[0] + lost[1]]
    assert found.min() >= 5  # every kind of measurement was there, and missing, several times
