"""The sensor bridge: truth in, each vehicle's swarm sensors out on its feed, stamped on its own clock."""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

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
