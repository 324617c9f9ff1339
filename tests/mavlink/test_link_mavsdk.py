"""The MAVSDK link backend (swarmctl/link/mavsdk_backend.py) against the emulator in this process: MAVSDK's
calls answered within the lockstep step they were made in, refusals as swarmctl's errors, MAVSDK's own
setpoints kept off the wire, the real-time path, and the configuration that selects the backend."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml

from sitl.mavlink import ClockMode, Emulator, EmulatorConfig, Mode, PortLayout
from swarmctl import mavlink as swarm_mavlink
from swarmctl.config import load_mission
from swarmctl.errors import CommandRejected, LinkTimeout
from swarmctl.link import commands as cmds
from swarmctl.link import setpoints as sp
from swarmctl.link.base import VehicleAddress
from swarmctl.link.mavlink_link import memory_link_pair, open_link
from swarmctl.link.signing import SigningConfig
from swarmctl.link.telemetry import VehicleTelemetry
from tests.conftest import MISSIONS, free_port_block

pytest.importorskip("mavsdk")

from swarmctl.link import mavsdk_backend as mb  # noqa: E402

VEHICLE = VehicleAddress(1)


class Rig:
    """One emulated vehicle, its pymavlink link wrapped by MAVSDK, and the telemetry of the link."""

    def __init__(self, emu: Emulator, link: mb.MavsdkLink, tlog: Path) -> None:
        self.emu, self.link, self.tlog = emu, link, tlog
        self.tel = VehicleTelemetry("vehicle 1", (245, 190))
        self.step = -1

    def pump(self, timeout_s: float = 0.01) -> None:
        self.link.pump(timeout_s)
        msgs = self.link.drain()
        if msgs:
            self.tel.ingest(msgs, time.monotonic())

    def tick(self, specs: list[Any] | None = None) -> int:
        """Lockstep: send ``specs`` and the acknowledgement of the current step, wait for the next step."""
        self.link.send([*(specs or []), cmds.step_ack(VEHICLE, max(self.step, 0))])
        deadline = time.monotonic() + 5.0
        while self.tel.step is None or self.tel.step.step <= self.step:
            assert time.monotonic() < deadline, "no SWARM_STEP"
            self.pump()
        self.step = self.tel.step.step
        return self.step


@pytest.fixture
def rig(tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[Callable[..., Rig]]:
    """rig(lockstep=True, **config): an emulator (served in a thread) and a connected MavsdkLink."""
    made: list[tuple[threading.Event, threading.Thread, Emulator, mb.MavsdkLink, mb.MavsdkService]] = []

    def make(lockstep: bool = True, **kw: Any) -> Rig:
        base = free_port_block(1)
        ports = PortLayout.from_base(base, vehicles=1)
        kw.setdefault("ack_timeout_s", 1.0)  # the teardown waits that long for the last step
        emu = Emulator(
            EmulatorConfig(
                spawn_world=((0.0, 0.0),),
                ports=ports,
                clock=ClockMode.LOCKSTEP if lockstep else ClockMode.REALTIME,
                **kw,
            )
        )
        stop = threading.Event()

        def serve() -> None:
            while not stop.is_set():
                if lockstep and emu.registered_clients():
                    emu.step()
                else:
                    emu.poll(0.01)  # lockstep: time stands still until a client registers

        if lockstep:
            thread = threading.Thread(target=serve, daemon=True)
            thread.start()
        else:
            emu.start()
            thread = threading.Thread(target=lambda: None)
        tlog = tmp_path / f"vehicle{len(made)}.tlog"
        inner = open_link(f"udpin:127.0.0.1:{base}", sysid=1, tlog=tlog)
        if kw.get("signing_key") is not None:
            inner.set_signing(SigningConfig(kw["signing_key"], require=bool(kw.get("require_signing"))))
        service = mb.MavsdkService()
        link = mb.MavsdkLink(inner, service, lockstep=lockstep)
        made.append((stop, thread, emu, link, service))
        inner.send([cmds.gcs_heartbeat()])  # udpin: the emulator sends to our port; hello anyway
        mb.connect_all([link], timeout_s=10.0)
        r = Rig(emu, link, tlog)
        if lockstep:
            r.tick()  # registers: from here the world waits for this client
        return r

    yield make
    for stop, thread, emu, link, service in made:
        service.close()
        link.close()
        stop.set()
        if thread.ident is not None:
            thread.join(timeout=5.0)
        if emu.config.clock is ClockMode.REALTIME:
            emu.stop()
        emu.close()


def _sent_by(tlog: Path, compid: int) -> dict[str, int]:
    log = swarm_mavlink.mavlink_connection(str(tlog))
    out: dict[str, int] = {}
    while (m := log.recv_match()) is not None:
        if m.get_srcSystem() == 245 and m.get_srcComponent() == compid:
            key = m.get_type() if m.get_type() != "COMMAND_LONG" else f"COMMAND_LONG {m.command}"
            out[key] = out.get(key, 0) + 1
    log.close()
    return out


def test_a_lockstep_call_is_answered_before_its_step_is_acknowledged(rig: Callable[..., Rig]) -> None:
    r = rig()
    assert r.link.discovered() and r.link.settled() and r.link.sysid == 1
    call = r.link.arm()
    r.link.send([cmds.step_ack(VEHICLE, r.step)])
    # The acknowledgement waited for MAVSDK: the arm took effect at frozen time, like a COMMAND_LONG sent
    # before the acknowledgement on the pymavlink path.
    assert call.done() and call.error(1) is None
    assert r.emu.vehicle(0).armed
    # The sequence's wait sees it at the first check after its first yield, as it sees a COMMAND_ACK.
    wait = mb.wait_call(call, 1, time.monotonic, lambda: "")
    next(wait)
    with pytest.raises(StopIteration):
        next(wait)


def test_takeoff_and_offboard_through_mavsdk_keep_its_own_setpoints_off_the_wire(rig: Callable[..., Rig]) -> None:
    r = rig(params={"MPC_TKO_SPEED": 3.0})
    for start in (r.link.arm, lambda: r.link.takeoff(2.0)):
        call = start()
        r.tick()
        assert call.done() and call.error(1) is None
    assert r.emu.params.get(0, "MIS_TAKEOFF_ALT") == pytest.approx(2.0)
    while r.emu.vehicle(0).mode != Mode.HOLD or r.emu.vehicle(0).position_local[2] > -1.95:
        r.tick()
    hold = (0.0, 0.0, -2.0)
    for _ in range(6):  # PX4 wants a live stream before the switch: swarmctl's, over pymavlink
        r.tick([sp.position_setpoint(hold, 0, VEHICLE)])
    call = r.link.start_offboard(hold)
    r.tick([sp.position_setpoint(hold, 0, VEHICLE)])
    assert call.done() and call.error(1) is None and r.emu.vehicle(0).mode == Mode.OFFBOARD
    for _ in range(3):  # wall time passes: MAVSDK's Offboard plugin re-sends its setpoint at 20 Hz
        time.sleep(0.12)
        r.tick([sp.velocity_setpoint((0.5, 0.0), -2.0, 0, VEHICLE)])
    assert r.link.mavsdk_stats["setpoints_dropped"] >= 3
    # As a ground station MAVSDK starts its 1 Hz HEARTBEAT once it has discovered the vehicle, on its own
    # timer thread: CI once saw none by this point, so wait up to 2.5 s for one.
    deadline = time.monotonic() + 2.5
    while True:
        r.link.flush()
        mavsdk = _sent_by(r.tlog, mb.MAVSDK_COMPID)
        if "HEARTBEAT" in mavsdk or time.monotonic() > deadline:
            break
        r.pump(0.05)
    assert "SET_POSITION_TARGET_LOCAL_NED" not in mavsdk
    assert mavsdk["COMMAND_LONG 400"] == mavsdk["COMMAND_LONG 22"] == mavsdk["COMMAND_LONG 176"] == 1
    assert mavsdk["PARAM_SET"] == 1 and mavsdk["HEARTBEAT"] >= 1
    assert _sent_by(r.tlog, 190)["SET_POSITION_TARGET_LOCAL_NED"] == 10
    assert r.emu.vehicle(0).velocity[0] > 0.2  # the vehicle follows swarmctl's velocity setpoints


def test_a_refused_arm_is_a_command_rejected_naming_the_command_and_the_reason(rig: Callable[..., Rig]) -> None:
    r = rig()
    r.tick([cmds.command_long(VEHICLE, cmds.set_mode("LAND"))])  # Land prevents arming
    call = r.link.arm()
    r.tick()
    texts = [t.text for _, t in r.tel.statustexts]
    err = call.error(1, f" ({texts[-1]})")
    assert isinstance(err, CommandRejected)
    assert (err.command, err.result, err.vehicle) == ("COMPONENT_ARM_DISARM", "COMMAND_DENIED", 1)
    assert str(err) == (
        "vehicle 1: COMPONENT_ARM_DISARM refused: COMMAND_DENIED (MAVSDK Action.arm()) "
        "(Arming denied: mode LAND prevents arming)"
    )
    wait = mb.wait_call(call, 1, time.monotonic, lambda: "")
    next(wait)
    with pytest.raises(CommandRejected):
        next(wait)
    assert not r.emu.vehicle(0).armed


@pytest.mark.realtime
def test_in_real_time_calls_are_polled_while_the_link_is_drained(rig: Callable[..., Rig]) -> None:
    r = rig(lockstep=False)
    call = r.link.arm()
    r.link.send([])  # not lockstep: nothing waits
    deadline = time.monotonic() + 3.0
    while not call.done():
        assert time.monotonic() < deadline
        r.pump()
    assert call.error(1) is None and r.emu.vehicle(0).armed
    call = r.link.disarm()
    while not call.done():
        r.pump()
    assert call.error(1) is None and not r.emu.vehicle(0).armed


def test_mavsdk_flies_a_vehicle_that_requires_signing(rig: Callable[..., Rig]) -> None:
    r = rig(lockstep=False, signing_key=bytes(range(32)), require_signing=True)
    call = r.link.arm()
    deadline = time.monotonic() + 3.0
    while not call.done():
        assert time.monotonic() < deadline
        r.pump()
    assert call.error(1) is None and r.emu.vehicle(0).armed  # MAVSDK's packets went out signed by the link
    assert r.emu.stats.rejected_unsigned == r.emu.stats.rejected_bad_signature == 0


def test_connect_times_out_when_no_autopilot_is_heard() -> None:
    base = free_port_block(1)
    service = mb.MavsdkService()
    link = mb.MavsdkLink(open_link(f"udpin:127.0.0.1:{base}", sysid=1), service, lockstep=True)
    try:
        with pytest.raises(LinkTimeout, match="vehicle 3: MAVSDK did not discover the autopilot within 0.3 s"):
            mb.connect_all([link], 0.3, vehicle_ids=[3])
    finally:
        service.close()
        link.close()


def test_mavsdk_packets_are_signed_by_a_signing_link_and_split_into_frames() -> None:
    d = swarm_mavlink.load()
    mav = d.MAVLink(None, srcSystem=245, srcComponent=mb.MAVSDK_COMPID)
    hb = mav.heartbeat_encode(6, 8, 0, 0, 4).pack(mav)
    cmd = mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(mav)
    assert [msgid for msgid, _ in mb.split_frames(hb + cmd)] == [0, 76]
    assert b"".join(p for _, p in mb.split_frames(hb + cmd)) == hb + cmd
    swarm, vehicle = memory_link_pair(1)
    key = SigningConfig(bytes(range(32)), require=True)
    swarm.set_signing(key)
    vehicle.set_signing(key)
    swarm.send_packets([hb, cmd])
    got = vehicle.drain()
    assert [(m.get_type(), m.get_srcComponent()) for m in got] == [("HEARTBEAT", 25), ("COMMAND_LONG", 25)]
    assert vehicle.stats.rejected == 0 and all(m.get_msgbuf()[2] & 1 for m in got)


def test_the_backend_comes_from_the_fleet_entry_the_mission_or_the_profile(tmp_path: Path) -> None:
    doc = yaml.safe_load((MISSIONS / "track.yaml").read_text())
    profile = yaml.safe_load((MISSIONS.parent / "vehicles" / "generic_quad.yaml").read_text())
    (tmp_path / "vehicles").mkdir()
    (tmp_path / "vehicles" / "mavsdk_quad.yaml").write_text(yaml.safe_dump({**profile, "link": "mavsdk"}))
    doc["vehicles"]["profile"] = "mavsdk_quad"
    path = tmp_path / "m.yaml"
    path.write_text(yaml.safe_dump(doc))
    assert [mb.link_backend(load_mission(path), i) for i in range(4)] == ["mavsdk"] * 4
    doc["vehicles"]["link"] = "pymavlink"
    doc["vehicles"]["fleet"] = [{"id": 2, "link": "mavsdk"}]
    path.write_text(yaml.safe_dump(doc))
    assert [mb.link_backend(load_mission(path), i) for i in range(4)] == [
        "pymavlink",
        "mavsdk",
        "pymavlink",
        "pymavlink",
    ]
    assert mb.link_backend(load_mission(MISSIONS / "track.yaml"), 0) == "pymavlink"
