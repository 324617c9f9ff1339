"""The sensor bridge: truth in, each vehicle's swarm sensors out on its feed, stamped on its own clock."""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import pytest

from swarmctl.link.mavlink_link import open_link
from swarmctl.link.telemetry import VehicleTelemetry
from swarmctl.truth.bridge import SensorBridge
from tests.conftest import free_port_block, mission


class StillTruth:
    """Four vehicles hovering at 15 m on a 4 m square, each with its own clock (boots 1, 2, 3, 4 s apart)."""

    n = 4

    def __init__(self) -> None:
        self.p = np.array([[4.0, 0.0, -15.0], [0.0, 4.0, -15.0], [-4.0, 0.0, -15.0], [0.0, -4.0, -15.0]])
        self.boot = [1.0, 2.0, 3.0, 4.0]

    def poll(self, wall: float) -> None:
        return None

    def at(self, wall: float) -> tuple[Any, Any, Any]:
        return self.p.copy(), np.zeros((4, 3)), np.ones(4, dtype=bool)

    def vehicle_us(self, i: int, wall: float) -> int | None:
        return int((wall - self.boot[i]) * 1e6)

    def close(self) -> None:
        return None


def test_the_bridge_sends_each_vehicle_its_sensors_on_its_own_clock() -> None:
    base = free_port_block(4)
    loaded = mission("track", vehicles={"count": 4, "initial_positions": [[4, 0], [0, 4], [-4, 0], [0, -4]],
                                        "profile": "generic_quad", "altitude": 15})
    readers = [open_link(f"udpin:127.0.0.1:{base + i}", sysid=i + 1) for i in range(4)]
    feeds = [open_link(f"udpout:127.0.0.1:{base + i}", sysid=i + 1, source=(i + 1, 191)) for i in range(4)]
    bridge = SensorBridge(loaded, StillTruth(), feeds, [1, 2, 3, 4])
    tels = [VehicleTelemetry(f"vehicle {i + 1}", (245, 190)) for i in range(4)]
    wall = 1000.0
    try:
        for _ in range(20):
            wall += 0.1
            assert bridge.step(wall)
            time.sleep(0.005)
            for tel, r in zip(tels, readers, strict=True):
                tel.ingest(r.drain(), wall)
    finally:
        bridge.close()
        for r in readers:
            r.close()
    # Each range is the true distance to that peer within the mission's noise (1 cm).
    for i, tel in enumerate(tels):
        assert len(tel.ranges) >= 15
        newest = tel.ranges[-1]
        assert newest.t_us == int((wall - (i + 1)) * 1e6)  # stamped on that vehicle's own clock
        ring = {1: {2, 4}, 2: {1, 3}, 3: {2, 4}, 4: {1, 3}}[i + 1]
        assert ring <= set(newest.peers)  # named by the peers' sysids (and the bypass edges' too)
        p = StillTruth().p
        for peer, r in zip(newest.peers, newest.ranges, strict=True):
            assert abs(r - float(np.linalg.norm(p[i] - p[peer - 1]))) < 0.05
    # The target at the origin is under every camera (15 m up, 90 deg): each sees it 4 m away.
    rel = tels[0].detections[-1]
    assert rel.valid and math.hypot(rel.ned[0] + 4.0, rel.ned[1]) < 0.05
    truth = bridge.truth()
    assert truth["p"].shape == (20, 4, 3) and truth["t_us"][-1] == int((wall - 1.0) * 1e6)
    assert (truth["mission_step"] == -1).all()  # the mission clock waits for fly's start_mission()


def test_a_px4_truth_sample_is_aged_on_the_vehicle_clock_from_when_it_was_taken() -> None:
    """The bridge reads once a tick; a 25 Hz HIL_STATE_QUATERNION read 40 ms after it was taken must be moved on
    by those 40 ms (here 8 cm at 2 m/s north), not by the time since it was read (0)."""
    from pymavlink import mavutil

    from swarmctl.config.mission import GeodeticOrigin
    from swarmctl.truth.sources import Px4SihTruth

    base = free_port_block(1)
    origin = GeodeticOrigin(lat=47.0, lon=8.0, alt=500.0)
    wall = [100.0]
    source = Px4SihTruth(base, [1], origin, lambda: wall[0])
    sim = mavutil.mavlink_connection(f"udpout:127.0.0.1:{base}", source_system=1, source_component=1)
    try:
        def actuators(t_s: float) -> None:
            sim.mav.hil_actuator_controls_send(int(t_s * 1e6), [0.0] * 16, 0, 0)

        actuators(1.000)
        sim.mav.hil_state_quaternion_send(0, [1, 0, 0, 0], 0, 0, 0, 470000000, 80000000, 515000, 200, 0, 0,
                                          0, 0, 0, 0, 0)  # 15 m up at the origin, 2 m/s north; time_usec 0
        for t in (1.008, 1.016, 1.024, 1.032, 1.040):
            actuators(t)
        time.sleep(0.05)
        source.poll(wall[0])  # all of it read at once, at vehicle time 1.040 s
        p, v, known = source.at(wall[0])
        assert known[0] and v[0, 0] == 2.0
        assert p[0, 0] == pytest.approx(0.08, abs=1e-6) and p[0, 2] == pytest.approx(-15.0, abs=1e-3)
        p_later, _, _ = source.at(wall[0] + 0.1)
        assert p_later[0, 0] == pytest.approx(0.28, abs=1e-6)
    finally:
        source.close()
        sim.close()
