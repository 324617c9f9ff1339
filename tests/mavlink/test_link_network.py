"""One UDP port for the whole swarm: routing by system id on swarmctl's side and the emulator's, and a
flight over it with the same numbers as over a port per vehicle."""

from __future__ import annotations

import socket
import time
from pathlib import Path

import pytest

from sitl.mavlink import ClockMode, Emulator, EmulatorConfig, PortLayout
from swarmctl import mavlink as swarm_mavlink
from swarmctl.config import load_mission
from swarmctl.dashboard import DashboardOptions
from swarmctl.link.mavlink_link import MavlinkLink
from swarmctl.link.network import NetworkHub, packet_ends
from swarmctl.link.transport import MAX_DATAGRAM
from swarmctl.runtime.fly import run_fly
from tests.conftest import MISSIONS, free_port_block


def _packet(sysid: int, seq: int) -> bytes:
    mav = swarm_mavlink.load().MAVLink(None, srcSystem=sysid, srcComponent=1)
    mav.seq = seq
    return mav.heartbeat_encode(2, 12, 0, 0, 4).pack(mav)


def test_the_hub_routes_packets_by_system_id_and_batches_its_sends() -> None:
    base = free_port_block(1)
    hub = NetworkHub("127.0.0.1", base)
    links = {sysid: MavlinkLink(hub.transport(sysid), sysid=sysid) for sysid in (1, 2)}
    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    peer.bind(("127.0.0.1", 0))
    peer.settimeout(1.0)
    try:
        one, two, stranger = _packet(1, 7), _packet(2, 8), _packet(9, 9)
        assert packet_ends(one + two, 0) == (len(one), 1)
        # vehicle 1, vehicle 2 and a foreign system in one datagram; then garbage before a packet of 2
        peer.sendto(one + two + stranger, ("127.0.0.1", base))
        peer.sendto(b"\x00\x13junk" + _packet(2, 10), ("127.0.0.1", base))
        time.sleep(0.1)
        got = {sysid: [(m.get_srcSystem(), m.get_seq()) for m in link.drain()] for sysid, link in links.items()}
        assert got == {1: [(1, 7)], 2: [(2, 8), (2, 10)]}
        assert hub.foreign == 1
        # Answers go to whoever spoke; inside a batch every vehicle's packets share few datagrams.
        with hub.batch():
            for _ in range(40):
                for link in links.values():
                    link.send([("COMMAND_LONG", {"target_system": link.sysid, "target_component": 1,
                                                 "command": 400, "confirmation": 0, "param1": 1.0, "param2": 0.0,
                                                 "param3": 0.0, "param4": 0.0, "param5": 0.0, "param6": 0.0,
                                                 "param7": 0.0})])
        sizes = []
        while True:
            try:
                sizes.append(len(peer.recv(65535)))
            except TimeoutError:
                break
        size = sum(sizes) // 80  # 80 packets of one size, as many to a datagram as fit
        assert sum(sizes) == 80 * size and max(sizes) <= MAX_DATAGRAM, sizes
        assert len(sizes) == -(-80 // (MAX_DATAGRAM // size)), sizes
    finally:
        peer.close()
        for link in links.values():
            link.close()


def test_the_emulator_on_one_port_answers_each_vehicle_apart() -> None:
    base = free_port_block(1)
    ports = PortLayout.from_base(base, vehicles=3, shared=True)
    cfg = EmulatorConfig(spawn_world=((0, 0), (0, 3), (0, 6)), ports=ports, clock=ClockMode.REALTIME)
    hub = NetworkHub("127.0.0.1", base)
    links = [MavlinkLink(hub.transport(i + 1), sysid=i + 1) for i in range(3)]
    try:
        with Emulator(cfg) as emu:
            heard: dict[int, int] = {1: 0, 2: 0, 3: 0}
            end = time.monotonic() + 3.0
            while time.monotonic() < end and min(heard.values()) < 2:
                emu.run(duration_s=0.05)
                for i, link in enumerate(links):
                    heard[i + 1] += sum(m.get_type() == "HEARTBEAT" for m in link.drain())
            assert min(heard.values()) >= 2, heard  # every vehicle on the one port, each to its own link
            # A ground heartbeat (no target) reaches them all; a command to vehicle 2 reaches vehicle 2 only.
            links[1].send([("COMMAND_LONG", {"target_system": 2, "target_component": 1, "command": 511,
                                             "confirmation": 0, "param1": 31.0, "param2": 100000.0, "param3": 0.0,
                                             "param4": 0.0, "param5": 0.0, "param6": 0.0, "param7": 0.0})])
            acks: dict[int, int] = {1: 0, 2: 0, 3: 0}
            end = time.monotonic() + 2.0
            while time.monotonic() < end and not acks[2]:
                emu.run(duration_s=0.05)
                for i, link in enumerate(links):
                    acks[i + 1] += sum(m.get_type() == "COMMAND_ACK" for m in link.drain())
            assert acks == {1: 0, 2: 1, 3: 0}
    finally:
        for link in links:
            link.close()


@pytest.mark.slow
def test_a_lockstep_flight_on_one_port_has_the_numbers_of_a_port_per_vehicle(tmp_path: Path) -> None:
    lm = load_mission(MISSIONS / "track.yaml", {"duration": 30})
    runs = [run_fly(lm, tmp_path / str(shared), dashboard=DashboardOptions(record=False), shared_port=shared)
            for shared in (False, True)]
    assert all(r.error is None for r in runs)
    a, b = (r.metrics for r in runs)
    assert a["errors"] == b["errors"] and a["min_separation_m"] == b["min_separation_m"]
    # the same packets, in fewer datagrams
    assert a["mavlink"]["packets_in"] == pytest.approx(b["mavlink"]["packets_in"], rel=0.02)
    # one ground HEARTBEAT per second on the shared network (every vehicle hears it), not one per vehicle
    beats = {(shared, v): _ground_heartbeats(tmp_path / str(shared) / f"vehicle{v}.tlog")
             for shared in (False, True) for v in (1, 2)}
    assert beats[(True, 2)] == 0 and beats[(False, 2)] > 20
    assert beats[(True, 1)] == pytest.approx(beats[(False, 2)], abs=3)


def _ground_heartbeats(tlog: Path) -> int:
    """HEARTBEATs of swarmctl's ground ids (245/190) in a tlog (8-byte stamp, then the MAVLink 2 packet)."""
    data, i, count = tlog.read_bytes(), 0, 0
    while i < len(data):
        p = data[i + 8 :]
        end = 12 + p[1] + (13 if p[2] & 1 else 0)
        count += p[5] == 245 and p[6] == 190 and (p[7] | p[8] << 8 | p[9] << 16) == 0
        i += 8 + end
    return count
