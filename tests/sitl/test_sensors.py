"""The swarm sensor hook: UWB_RANGE and TARGET_DETECTION on each vehicle's API link."""

from __future__ import annotations

import socket
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from sitl.mavlink import ClockMode, Emulator, ExactSensors, PortLayout, SwarmSensorFrame
from swarmctl.mavlink import dialect

MakeEmu = Callable[..., Emulator]


def pymavlink_receive(sock: socket.socket) -> list[Any]:
    """Decode everything queued on ``sock`` with pymavlink's generated parser (not the emulator's)."""
    mav = dialect.load().MAVLink(None)
    mav.robust_parsing = True
    out: list[Any] = []
    sock.setblocking(False)
    while True:
        try:
            data = sock.recv(65535)
        except BlockingIOError:
            return out
        out.extend(mav.parse_buffer(data) or [])


@pytest.fixture
def listeners(ports: PortLayout) -> Any:
    socks = []
    for i in range(3):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        s.bind(("127.0.0.1", ports.api_remote(i)))
        socks.append(s)
    yield socks
    for s in socks:
        s.close()


def test_uwb_ranges_and_target_detections_decode_with_the_dialect(
    make_emulator: MakeEmu, listeners: list[socket.socket]
) -> None:
    spawn = ((0.0, 0.0), (3.0, 0.0), (0.0, 4.0))
    # Target 10 m north, 5 m up; only vehicle 1 is within 9.5 m of it.
    sensors = ExactSensors(target_world=(10.0, 0.0, -5.0), max_range=9.5, range_std=0.05, target_std=0.25)
    emu = make_emulator(spawn, sensors, clock=ClockMode.LOCKSTEP, sysid_start=11)
    emu.advance(0.3)
    received = [pymavlink_receive(s) for s in listeners]
    for i, msgs in enumerate(received):
        assert {m.get_srcSystem() for m in msgs} == {11 + i}
        assert not any(m.get_type().startswith("UNKNOWN") for m in msgs)
    uwb0 = [m for m in received[0] if m.get_type() == "UWB_RANGE"]
    assert len(uwb0) == 6  # two peers, three periods
    assert {m.time_usec for m in uwb0} == {100_000, 200_000, 300_000}
    by_peer = {m.peer_sysid: m for m in uwb0}
    assert by_peer[12].range == pytest.approx(3.0) and by_peer[13].range == pytest.approx(4.0)
    assert by_peer[12].peer_node_id == 1 and by_peer[12].flags == 1
    assert by_peer[12].range_std == pytest.approx(0.05)
    ranges2 = sorted(m.range for m in received[2] if m.get_type() == "UWB_RANGE" and m.time_usec == 300_000)
    assert ranges2 == pytest.approx([4.0, 5.0])
    assert not any(m.get_type() == "TARGET_DETECTION" for m in received[0] + received[2])
    det = [m for m in received[1] if m.get_type() == "TARGET_DETECTION"]
    assert len(det) == 3
    assert (det[-1].x, det[-1].y, det[-1].z) == pytest.approx((7.0, 0.0, -5.0))
    assert det[-1].position_std == pytest.approx(0.25) and det[-1].flags == 1


class _CountingSensors:
    """Provider that records what it was given and reports one fixed, valid detection."""

    def __init__(self, n: int) -> None:
        self.calls: list[tuple[int, np.ndarray]] = []
        self.n = n

    def sense(self, step: int, positions_world: np.ndarray) -> SwarmSensorFrame:
        self.calls.append((step, positions_world.copy()))
        return SwarmSensorFrame(
            ranges=[[] for _ in range(self.n)],
            target_ned=np.tile([1.0, 2.0, 3.0], (self.n, 1)),
            target_valid=np.ones(self.n, dtype=bool),
            target_std=np.full(self.n, np.nan),
        )


def test_provider_sees_world_positions_once_per_period(make_emulator: MakeEmu) -> None:
    sensors = _CountingSensors(2)
    emu = make_emulator(((5.0, -2.0), (0.0, 7.0)), sensors, clock=ClockMode.LOCKSTEP, step_period_s=0.05)
    emu.advance(0.5)
    assert [c[0] for c in sensors.calls] == list(range(1, 11))
    np.testing.assert_allclose(sensors.calls[-1][1], [[5.0, -2.0, 0.0], [0.0, 7.0, 0.0]])


def test_sensor_frame_validates_shapes() -> None:
    with pytest.raises(ValueError):
        SwarmSensorFrame(
            ranges=[[], []], target_ned=np.zeros((3, 3)), target_valid=np.zeros(2), target_std=np.zeros(2)
        )
    frame = SwarmSensorFrame.empty(4)
    assert frame.target_ned.shape == (4, 3) and not frame.target_valid.any()
