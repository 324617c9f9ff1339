"""MavlinkLink over memory and UDP: system-id filtering, learning, tlogs pymavlink reads, exclusive ports."""

from __future__ import annotations

import socket
import time
from pathlib import Path
from typing import Any

import pytest

from swarmctl.errors import LinkError
from swarmctl.link import commands as cmds
from swarmctl.link.base import VehicleAddress
from swarmctl.link.mavlink_link import MavlinkLink, memory_link_pair, open_link
from swarmctl.link.transport import MemoryTransport
from swarmctl.mavlink import dialect
from tests.mavlink.conftest import free_udp_port

HB_PX4 = (
    "HEARTBEAT",
    {
        "type": 2,
        "autopilot": 12,
        "base_mode": 29,
        "custom_mode": 0x03040000,
        "system_status": 3,
        "mavlink_version": 3,
    },
)
HB_GCS = (
    "HEARTBEAT",
    {"type": 6, "autopilot": 8, "base_mode": 0, "custom_mode": 0, "system_status": 4, "mavlink_version": 3},
)


def test_only_the_vehicles_own_messages_come_through() -> None:
    swarm, vehicle = memory_link_pair(3)
    a, b = MemoryTransport.pair()
    intruder = MavlinkLink(a, source=(9, 1))
    intruder.transport.peer = swarm.transport  # another simulator sending to our port, same link
    vehicle.send([HB_PX4, cmds.step_ack(VehicleAddress(245), 1)])
    intruder.send([HB_PX4])
    got = swarm.drain()
    assert [m.get_type() for m in got] == ["HEARTBEAT", "SWARM_STEP_ACK"]
    assert {m.get_srcSystem() for m in got} == {3}
    assert swarm.stats.packets_in == 2 and swarm.stats.foreign == 1


def test_without_a_sysid_the_first_autopilot_heartbeat_names_the_vehicle() -> None:
    a, b = MemoryTransport.pair()
    swarm = MavlinkLink(a)  # no sysid given
    gcs = MavlinkLink(b, source=(250, 190))
    gcs.send([HB_GCS])  # another ground station is not a vehicle
    assert swarm.drain() == [] and swarm.sysid is None
    px4 = MavlinkLink(b, source=(7, 1))
    px4.send(
        [
            (
                "UWB_RANGE",
                {
                    "time_usec": 1,
                    "peer_sysid": 2,
                    "peer_node_id": 1,
                    "range": 1.0,
                    "range_std": 0.1,
                    "rssi": 127,
                    "flags": 1,
                },
            ),
            HB_PX4,
        ]
    )
    got = swarm.drain()
    assert swarm.sysid == 7 and [m.get_type() for m in got] == ["HEARTBEAT"]  # nothing before the heartbeat


def test_tlog_holds_both_directions_and_pymavlink_reads_it(tmp_path: Path) -> None:
    clock = iter(1.7e9 + k * 0.01 for k in range(1000))
    swarm, vehicle = memory_link_pair(2, tlog=tmp_path / "v.tlog", wall_clock=lambda: next(clock))
    swarm.send([cmds.gcs_heartbeat(), cmds.command_long(VehicleAddress(2), cmds.arm())])
    vehicle.send(
        [
            HB_PX4,
            (
                "COMMAND_ACK",
                {
                    "command": 400,
                    "result": 0,
                    "progress": 0,
                    "result_param2": 0,
                    "target_system": 245,
                    "target_component": 190,
                },
            ),
        ]
    )
    swarm.drain()
    swarm.close()
    log = dialect.mavlink_connection(str(tmp_path / "v.tlog"))
    seen: list[tuple[str, int, float]] = []
    while (m := log.recv_match()) is not None:
        seen.append((m.get_type(), m.get_srcSystem(), m._timestamp))
    log.close()
    assert [(t, s) for t, s, _ in seen] == [
        ("HEARTBEAT", 245),
        ("COMMAND_LONG", 245),
        ("HEARTBEAT", 2),
        ("COMMAND_ACK", 2),
    ]
    assert all(1.7e9 <= ts < 1.7e9 + 10 for _, _, ts in seen)


def test_udp_ports_are_exclusive_and_udpin_answers_whoever_the_vehicle_is() -> None:
    port = free_udp_port()
    link = open_link(f"udpin:127.0.0.1:{port}", sysid=5)
    try:
        with pytest.raises(LinkError, match="cannot open the UDP socket"):
            open_link(f"udpin:127.0.0.1:{port}")  # mavutil would have shared the port (SO_REUSEADDR)
        link.send([cmds.gcs_heartbeat()])  # nobody to send to yet: dropped, like mavutil
        vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        vehicle.bind(("127.0.0.1", 0))
        vehicle.settimeout(2.0)
        px4 = MavlinkLink(MemoryTransport(), source=(5, 1))
        vehicle.sendto(px4.encode(HB_PX4), ("127.0.0.1", port))
        deadline = time.monotonic() + 2.0
        got: list[Any] = []
        while not got and time.monotonic() < deadline:
            got = link.drain()
        assert [m.get_type() for m in got] == ["HEARTBEAT"]
        link.send([cmds.step_ack(VehicleAddress(5), 3)])
        data = vehicle.recv(1024)
        answer = dialect.load().MAVLink(None).parse_buffer(data)
        assert [m.get_type() for m in answer] == ["SWARM_STEP_ACK"] and answer[0].step == 3
        vehicle.close()
    finally:
        link.close()


def test_udpout_sends_from_an_ephemeral_loopback_port() -> None:
    server = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    server.bind(("127.0.0.1", 0))
    server.settimeout(2.0)
    link = open_link(f"udpout:127.0.0.1:{server.getsockname()[1]}", sysid=1)
    try:
        link.send([cmds.gcs_heartbeat()])
        data, addr = server.recvfrom(1024)
        assert addr[0] == "127.0.0.1" and addr[1] != server.getsockname()[1]
        assert dialect.load().MAVLink(None).parse_buffer(data)[0].get_type() == "HEARTBEAT"
    finally:
        link.close()
        server.close()


def test_serial_without_pyserial_is_a_clear_link_error() -> None:
    try:
        import serial  # noqa: F401
    except ImportError:
        with pytest.raises(LinkError, match="pyserial"):
            open_link("serial:/dev/ttyUSB-nonexistent:57600")
    else:
        with pytest.raises(LinkError, match="cannot connect"):
            open_link("serial:/dev/ttyUSB-nonexistent:57600")
