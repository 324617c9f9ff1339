"""Protocol details of the emulator, driven in lockstep mode (no wall-clock waiting).

On loopback a datagram is in the receiver's socket buffer when ``sendto`` returns, so the pattern
"client sends, ``emu.poll(0)``, client drains" is deterministic.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace

import numpy as np
import pytest

from sitl.mavlink import ClockMode, Emulator, Mode, PortLayout
from sitl.mavlink.client import MavClient
from sitl.mavlink.codec import Inbound
from sitl.mavlink.params import PARAM_DEFS, int_to_wire, wire_to_int
from sitl.mavlink.px4 import custom_mode
from sitl.mavlink.sensing import SwarmSensorFrame
from swarmctl.mavlink import dialect

NAN = math.nan
ACCEPTED, TEMP_REJECTED, DENIED, UNSUPPORTED = 0, 1, 2, 3
TM_VEL_ONLY = 3527  # vx, vy, vz used; position, acceleration, yaw, yaw rate ignored
TM_VEL_YAWRATE = 1479  # vx, vy, vz, yaw rate (MAVSDK set_velocity_body)

MakeEmu = Callable[..., Emulator]
MakeClient = Callable[..., MavClient]


def lockstep(make_emulator: MakeEmu, spawn: object = ((0.0, 0.0),), **kw: object) -> Emulator:
    return make_emulator(spawn, clock=ClockMode.LOCKSTEP, **kw)


def exchange(emu: Emulator, client: MavClient) -> list[Inbound]:
    """Let the emulator handle what the client sent, return everything the client got back."""
    emu.poll(0.0)
    return client.drain()


def command(
    emu: Emulator,
    client: MavClient,
    cmd: int,
    *params: float,
    target: int = 1,
    comp: int = 1,
    confirmation: int = 0,
) -> list[Inbound]:
    """Send COMMAND_LONG, return the COMMAND_ACKs received for it."""
    client.drain()
    client.command_long(target, cmd, *params, target_component=comp, confirmation=confirmation)
    return [m for m in exchange(emu, client) if m.name == "COMMAND_ACK"]


def one_ack(emu: Emulator, client: MavClient, cmd: int, *params: float, target: int = 1) -> int:
    acks = command(emu, client, cmd, *params, target=target)
    assert len(acks) == 1, acks
    assert acks[0].fields["command"] == cmd
    return int(acks[0].fields["result"])


def set_mode(emu: Emulator, client: MavClient, mode: Mode, target: int = 1) -> int:
    return one_ack(emu, client, 176, 1.0, float(mode.main), float(mode.sub), target=target)


def setpoint(
    client: MavClient, target: int = 1, frame: int = 1, type_mask: int = TM_VEL_ONLY, **values: float
) -> None:
    client.send(
        "SET_POSITION_TARGET_LOCAL_NED",
        target_system=target,
        target_component=1,
        coordinate_frame=frame,
        type_mask=type_mask,
        **values,
    )


def take_off(emu: Emulator, client: MavClient, target: int = 1) -> None:
    assert one_ack(emu, client, 400, 1.0, target=target) == ACCEPTED
    assert one_ack(emu, client, 22, target=target) == ACCEPTED
    emu.advance(6.0)
    state = emu.vehicle(target - emu.config.sysid_start)
    assert state.mode == Mode.HOLD and not state.landed
    assert state.position_local[2] == pytest.approx(-2.5, abs=0.1)


def fly_offboard(emu: Emulator, clients: list[MavClient], seconds: float, **sp: float) -> None:
    """Stream the same setpoint from each client (to its own vehicle) once per step for ``seconds``."""
    for _ in range(int(round(seconds / emu.config.step_period_s))):
        for c in clients:
            setpoint(
                c, target=int(c.vehicle[1] - emu.config.ports.api_bind_base) + emu.config.sysid_start, **sp
            )
        emu.poll(0.0)
        emu.step()


def statustexts(msgs: list[Inbound]) -> list[str]:
    return [m.fields["text"] for m in msgs if m.name == "STATUSTEXT"]


# ---------------------------------------------------------------------------------------------- commands


def test_every_command_gets_exactly_one_ack_addressed_to_the_sender(
    make_emulator: MakeEmu, make_client: MakeClient
) -> None:
    emu = lockstep(make_emulator)
    client = make_client(sysid=201, compid=42)
    cases: list[tuple[int, tuple[float, ...], int]] = [
        (512, (148.0,), ACCEPTED),  # REQUEST_MESSAGE AUTOPILOT_VERSION
        (512, (242.0,), ACCEPTED),  # REQUEST_MESSAGE HOME_POSITION
        (512, (331.0,), ACCEPTED),  # a streamed id (ODOMETRY)
        (512, (397.0,), UNSUPPORTED),  # COMPONENT_METADATA: not implemented
        (511, (32.0, 200000.0), ACCEPTED),  # SET_MESSAGE_INTERVAL
        (511, (397.0, 200000.0), UNSUPPORTED),
        (520, (1.0,), ACCEPTED),  # REQUEST_AUTOPILOT_CAPABILITIES
        (519, (), UNSUPPORTED),  # REQUEST_PROTOCOL_VERSION
        (246, (1.0,), UNSUPPORTED),  # PREFLIGHT_REBOOT_SHUTDOWN
        (192, (), UNSUPPORTED),  # DO_REPOSITION
        (400, (1.0,), ACCEPTED),  # arm
        (176, (1.0, 4.0, 2.0), ACCEPTED),  # DO_SET_MODE Takeoff (armed: climbs)
        (20, (), ACCEPTED),  # RTL
        (21, (), ACCEPTED),  # NAV_LAND
        (400, (0.0, 21196.0), ACCEPTED),  # forced disarm in the air
    ]
    for cmd, params, expected in cases:
        acks = command(emu, client, cmd, *params)
        assert len(acks) == 1, (cmd, acks)
        f = acks[0].fields
        assert (f["command"], f["result"]) == (cmd, expected)
        assert (f["target_system"], f["target_component"]) == (201, 42)
        assert acks[0].sysid == 1 and acks[0].compid == 1
        if cmd == 400 and params[0] == 1.0:
            emu.advance(1.0)  # leave the ground so the mode changes below happen in the air


def test_requested_messages_follow_their_ack(make_emulator: MakeEmu, make_client: MakeClient) -> None:
    emu = lockstep(make_emulator)
    client = make_client()
    client.command_long(1, 512, 148.0)
    msgs = [m.name for m in exchange(emu, client)]
    assert msgs.index("COMMAND_ACK") < msgs.index("AUTOPILOT_VERSION")
    client.command_long(1, 520, 1.0)
    version = next(m for m in exchange(emu, client) if m.name == "AUTOPILOT_VERSION")
    assert version.fields["capabilities"] & 8192  # MAVLINK2
    assert version.fields["capabilities"] & 16  # PARAM_ENCODE_BYTEWISE
    assert version.fields["flight_sw_version"] >> 24 == 1
    client.command_long(1, 512, 242.0)
    home = next(m for m in exchange(emu, client) if m.name == "HOME_POSITION")
    assert home.fields["latitude"] == round(emu.config.ref_lat_deg * 1e7)


def test_command_int_and_retries_are_idempotent(make_emulator: MakeEmu, make_client: MakeClient) -> None:
    emu = lockstep(make_emulator)
    client = make_client()
    for confirmation in range(3):  # MAVSDK resends with confirmation++ when an ACK is late
        acks = command(emu, client, 400, 1.0, confirmation=confirmation)
        assert [a.fields["result"] for a in acks] == [ACCEPTED]
    assert emu.vehicle(0).armed
    for _ in range(2):
        client.send(
            "COMMAND_INT",
            target_system=1,
            target_component=1,
            frame=6,  # GLOBAL_RELATIVE_ALT_INT: z is relative to home
            command=22,
            param1=0.0,
            param2=0.0,
            param3=0.0,
            param4=NAN,
            x=0,
            y=0,
            z=4.0,
        )
        acks = [m for m in exchange(emu, client) if m.name == "COMMAND_ACK"]
        assert [(a.fields["command"], a.fields["result"]) for a in acks] == [(22, ACCEPTED)]
    emu.advance(8.0)
    state = emu.vehicle(0)
    assert state.mode == Mode.HOLD
    assert state.position_local[2] == pytest.approx(-4.0, abs=0.1)


def test_wrong_target_is_ignored_and_zero_targets_accepted(
    make_emulator: MakeEmu, make_client: MakeClient
) -> None:
    emu = lockstep(make_emulator, ((0.0, 0.0), (0.0, 4.0)))
    client = make_client(0)
    assert command(emu, client, 400, 1.0, target=2) == []  # vehicle 2's sysid on vehicle 1's link
    assert command(emu, client, 400, 1.0, target=7) == []
    assert command(emu, client, 400, 1.0, target=1, comp=5) == []
    assert not emu.vehicle(0).armed and not emu.vehicle(1).armed
    acks = command(emu, client, 400, 1.0, target=0, comp=0)  # mavutil sends target_component 0
    assert [a.fields["result"] for a in acks] == [ACCEPTED]
    assert emu.vehicle(0).armed and not emu.vehicle(1).armed
    # Setpoints for another system do not count as proof of life (armed, Offboard needs them).
    setpoint(client, target=9, vx=1.0, vy=0.0, vz=0.0)
    exchange(emu, client)
    assert set_mode(emu, client, Mode.OFFBOARD) == TEMP_REJECTED


def test_foreign_autopilot_traffic_is_ignored(make_emulator: MakeEmu, make_client: MakeClient) -> None:
    emu = lockstep(make_emulator)
    foreign = make_client(listen_default=False, sysid=4, compid=1)
    foreign.send(
        "HEARTBEAT", type=2, autopilot=12, base_mode=29, custom_mode=0, system_status=3, mavlink_version=3
    )
    foreign.command_long(1, 400, 1.0)
    assert [m for m in exchange(emu, foreign) if m.name == "COMMAND_ACK"] == []
    assert not emu.vehicle(0).armed
    # A GCS heartbeat (type 6, autopilot INVALID) is a client: it gets answered.
    gcs = make_client(listen_default=False, sysid=255, compid=190)
    gcs.send("HEARTBEAT", type=6, autopilot=8, base_mode=0, custom_mode=0, system_status=4, mavlink_version=3)
    assert one_ack(emu, gcs, 400, 1.0) == ACCEPTED


def test_legacy_set_mode(make_emulator: MakeEmu, make_client: MakeClient) -> None:
    emu = lockstep(make_emulator)
    client = make_client()
    client.send("SET_MODE", target_system=1, base_mode=1, custom_mode=custom_mode(4, 6))
    assert [m for m in exchange(emu, client) if m.name == "COMMAND_ACK"] == []  # SET_MODE has no ACK
    assert emu.vehicle(0).mode == Mode.LAND
    client.send("SET_MODE", target_system=3, base_mode=1, custom_mode=custom_mode(4, 3))  # not us
    exchange(emu, client)
    assert emu.vehicle(0).mode == Mode.LAND


# ---------------------------------------------------------------------------------------------- state machine


def test_boot_state_and_heartbeat_encoding(make_emulator: MakeEmu, make_client: MakeClient) -> None:
    emu = lockstep(make_emulator)
    client = make_client()
    emu.advance(1.0)
    msgs = client.drain()
    hb = next(m for m in msgs if m.name == "HEARTBEAT")
    assert hb.fields["custom_mode"] == 50593792  # Hold
    assert (hb.fields["type"], hb.fields["autopilot"]) == (2, 12)
    assert (hb.fields["base_mode"], hb.fields["system_status"], hb.fields["mavlink_version"]) == (29, 3, 3)
    ext = next(m for m in msgs if m.name == "EXTENDED_SYS_STATE")
    assert ext.fields["landed_state"] == 1  # ON_GROUND
    one_ack(emu, client, 400, 1.0)
    emu.advance(1.0)
    hb = [m for m in client.drain() if m.name == "HEARTBEAT"][-1]
    assert (hb.fields["base_mode"], hb.fields["system_status"]) == (157, 4)


def test_takeoff_ends_in_hold_and_landing_disarms_and_restores_hold(
    make_emulator: MakeEmu, make_client: MakeClient
) -> None:
    emu = lockstep(make_emulator, params={"COM_DISARM_LAND": 1.5})
    client = make_client()
    assert one_ack(emu, client, 22) == ACCEPTED  # takeoff while disarmed: a mode change (PX4)
    assert emu.vehicle(0).mode == Mode.TAKEOFF and emu.vehicle(0).landed
    emu.advance(1.0)
    assert emu.vehicle(0).position_local[2] == 0.0  # waits for arming
    landed_states = []
    assert one_ack(emu, client, 400, 1.0) == ACCEPTED
    for _ in range(60):
        emu.step()
        landed_states.append(emu.vehicle(0).landed_state)
    assert 3 in landed_states  # TAKEOFF while climbing
    assert emu.vehicle(0).mode == Mode.HOLD
    assert one_ack(emu, client, 21) == ACCEPTED
    assert one_ack(emu, client, 400, 0.0) == TEMP_REJECTED  # not landed: no disarm without force
    texts: list[str] = []
    t_landed = None
    for _ in range(80):
        emu.step()
        texts += statustexts(client.drain())
        state = emu.vehicle(0)
        if t_landed is None and state.landed:
            t_landed = emu.time_s
        if not state.armed:
            break
    assert t_landed is not None
    assert "Landing detected\t" in texts and "Disarmed by landing\t" in texts  # PX4's texts end in a tab
    assert emu.time_s - t_landed == pytest.approx(1.5, abs=0.15)  # COM_DISARM_LAND
    state = emu.vehicle(0)
    assert state.mode == Mode.HOLD  # Land prevents arming: the user's Hold comes back on disarm
    assert one_ack(emu, client, 400, 1.0) == ACCEPTED  # and re-arming works without a mode change


def test_preflight_auto_disarm(make_emulator: MakeEmu, make_client: MakeClient) -> None:
    emu = lockstep(make_emulator)
    client = make_client()
    assert one_ack(emu, client, 400, 1.0) == ACCEPTED
    emu.advance(9.8)
    assert emu.vehicle(0).armed
    emu.advance(0.4)  # COM_DISARM_PRFLT = 10 s
    assert not emu.vehicle(0).armed
    assert "Disarmed by auto preflight disarming\t" in statustexts(client.drain())


def test_prevent_arming_modes(make_emulator: MakeEmu, make_client: MakeClient) -> None:
    emu = lockstep(make_emulator)
    client = make_client()
    for mode in (Mode.LAND, Mode.RTL):
        assert set_mode(emu, client, mode) == ACCEPTED  # mode changes while disarmed are allowed
        assert one_ack(emu, client, 400, 1.0) == TEMP_REJECTED
        assert not emu.vehicle(0).armed
    assert one_ack(emu, client, 400, 1.0, 21196.0) == ACCEPTED  # force skips the checks
    assert set_mode(emu, client, Mode.POSCTL) == TEMP_REJECTED  # needs RC, which there is none
    assert set_mode(emu, client, Mode.MISSION) == TEMP_REJECTED


# ---------------------------------------------------------------------------------------------- offboard


def test_offboard_requires_a_fresh_setpoint_stream(make_emulator: MakeEmu, make_client: MakeClient) -> None:
    """As PX4 c7e78c92ee: disarmed, Offboard is taken without setpoints, but arming in it is refused (and
    HEARTBEAT says UNINIT: the pre-flight checks fail); armed, Offboard needs a setpoint younger than
    COM_OF_LOSS_T."""
    emu = lockstep(make_emulator)
    client = make_client()
    assert set_mode(emu, client, Mode.OFFBOARD) == ACCEPTED
    assert emu.vehicle(0).mode == Mode.OFFBOARD
    client.drain()
    client.command_long(1, 400, 1.0)
    msgs = exchange(emu, client)
    assert [m.fields["result"] for m in msgs if m.name == "COMMAND_ACK"] == [TEMP_REJECTED]
    # 52 characters: two chunks of one id, as PX4 sends it.
    chunks = [m.fields for m in msgs if m.name == "STATUSTEXT"]
    assert [(c["severity"], c["chunk_seq"]) for c in chunks] == [(2, 0), (2, 1)] and chunks[0]["id"] != 0
    assert chunks[0]["id"] == chunks[1]["id"]
    assert "".join(c["text"] for c in chunks) == "Arming denied: Resolve system health failures first\t"
    emu.advance(1.0)
    hb = [m for m in client.drain() if m.name == "HEARTBEAT"][-1].fields
    assert (hb["custom_mode"], hb["base_mode"], hb["system_status"]) == (Mode.OFFBOARD.value, 17, 0)  # UNINIT
    assert set_mode(emu, client, Mode.HOLD) == ACCEPTED
    emu.advance(1.0)
    assert [m for m in client.drain() if m.name == "HEARTBEAT"][-1].fields["system_status"] == 3  # STANDBY
    take_off(emu, client)
    client.drain()
    client.command_long(1, 176, 1.0, 6.0, 0.0)  # armed, in the air, no setpoints
    msgs = exchange(emu, client)
    assert [m.fields["result"] for m in msgs if m.name == "COMMAND_ACK"] == [TEMP_REJECTED]
    assert emu.vehicle(0).mode == Mode.HOLD
    texts = [(m.fields["severity"], m.fields["text"]) for m in msgs if m.name == "STATUSTEXT"]
    assert texts == [(2, "Switching to Offboard is currently not available\t")]  # CRITICAL, as PX4
    setpoint(client, vx=0.0, vy=0.0, vz=0.0)
    exchange(emu, client)
    emu.advance(0.9)
    assert set_mode(emu, client, Mode.OFFBOARD) == ACCEPTED
    assert emu.vehicle(0).mode == Mode.OFFBOARD
    assert set_mode(emu, client, Mode.HOLD) == ACCEPTED
    emu.advance(0.3)  # now 1.2 s > COM_OF_LOSS_T since the only setpoint
    assert set_mode(emu, client, Mode.OFFBOARD) == TEMP_REJECTED


def test_velocity_then_acceleration_offboard_and_speed_clamp(
    make_emulator: MakeEmu, make_client: MakeClient
) -> None:
    emu = lockstep(make_emulator)
    client = make_client()
    take_off(emu, client)
    setpoint(client, vx=0.0, vy=2.0, vz=0.0)
    exchange(emu, client)
    assert set_mode(emu, client, Mode.OFFBOARD) == ACCEPTED
    fly_offboard(emu, [client], 3.0, vx=0.0, vy=2.0, vz=0.0)
    v = emu.vehicle(0).velocity
    assert v == pytest.approx((0.0, 2.0, 0.0), abs=0.05)
    # Acceleration only (MAVSDK set_acceleration_ned: type_mask 3135): no velocity damping.
    fly_offboard(emu, [client], 1.0, type_mask=3135, afx=1.0, afy=0.0, afz=0.0)
    v = emu.vehicle(0).velocity
    assert v[0] == pytest.approx(1.0, abs=0.1) and v[1] == pytest.approx(2.0, abs=0.05)
    # A finite but too fast setpoint is clamped to MPC_XY_VEL_MAX (12 m/s).
    fly_offboard(emu, [client], 6.0, vx=50.0, vy=0.0, vz=0.0)
    speed = math.hypot(*emu.vehicle(0).velocity[:2])
    assert speed == pytest.approx(12.0, abs=0.05)
    echo = [m for m in client.drain() if m.name == "POSITION_TARGET_LOCAL_NED"][-1]
    assert echo.fields["vx"] == pytest.approx(12.0, abs=0.01) and echo.fields["coordinate_frame"] == 1
    assert echo.fields["type_mask"] & 0b111 == 0b111  # position ignored


def test_non_finite_and_absurd_setpoints_are_rejected(
    make_emulator: MakeEmu, make_client: MakeClient
) -> None:
    emu = lockstep(make_emulator)
    client = make_client()
    setpoint(client, vx=NAN, vy=0.0, vz=0.0)  # NaN in a used field
    setpoint(client, vx=1.0e6, vy=0.0, vz=0.0)
    setpoint(client, type_mask=0b111111111, vx=1.0)  # everything ignored
    setpoint(client, frame=7, vx=1.0, vy=0.0, vz=0.0)  # LOCAL_OFFSET_NED: unsupported
    setpoint(client, type_mask=3135 | 512, afx=1.0, afy=0.0, afz=0.0)  # force
    texts = statustexts(exchange(emu, client))
    assert any("non-finite" in t for t in texts)
    assert any("absurd velocity" in t for t in texts)
    assert any("invalid" in t for t in texts)
    assert any("frame unsupported" in t for t in texts)
    assert any("force" in t for t in texts)
    assert set_mode(emu, client, Mode.OFFBOARD) == ACCEPTED  # disarmed: PX4 takes the mode without setpoints
    assert one_ack(emu, client, 400, 1.0) == TEMP_REJECTED  # but none of them was proof of life
    setpoint(client, vx=NAN, vy=0.0, vz=0.0, type_mask=TM_VEL_ONLY | 8)  # NaN but ignored: fine
    exchange(emu, client)
    assert one_ack(emu, client, 400, 1.0) == ACCEPTED


def test_body_ned_velocity_rotates_with_yaw(make_emulator: MakeEmu, make_client: MakeClient) -> None:
    emu = lockstep(make_emulator, ((0.0, 0.0), (0.0, 10.0)), spawn_yaw_deg=(0.0, 90.0))
    clients = [make_client(0), make_client(1)]
    for i, c in enumerate(clients):
        take_off(emu, c, target=i + 1)
    for i, c in enumerate(clients):
        setpoint(c, target=i + 1, frame=8, type_mask=TM_VEL_YAWRATE, vx=1.5, vy=0.0, vz=0.0, yaw_rate=0.0)
        exchange(emu, c)
        assert set_mode(emu, c, Mode.OFFBOARD, target=i + 1) == ACCEPTED
    fly_offboard(emu, clients, 3.0, frame=8, type_mask=TM_VEL_YAWRATE, vx=1.5, vy=0.0, vz=0.0, yaw_rate=0.0)
    v0, v1 = emu.vehicle(0).velocity, emu.vehicle(1).velocity
    assert v0 == pytest.approx((1.5, 0.0, 0.0), abs=0.05)  # heading north: forward is north
    assert v1 == pytest.approx((0.0, 1.5, 0.0), abs=0.05)  # heading east: forward is east
    assert emu.vehicle(1).yaw_deg == pytest.approx(90.0, abs=0.5)


def test_offboard_loss_failsafe_and_param_changes_it(make_emulator: MakeEmu, make_client: MakeClient) -> None:
    emu = lockstep(make_emulator, ((0.0, 0.0), (0.0, 5.0)))
    clients = [make_client(0), make_client(1)]
    # Over MAVLink: vehicle 1 waits 3 s and lands (COM_OBL_RC_ACT 4, an INT32 sent bytewise).
    for name, wire in (("COM_OF_LOSS_T", 3.0), ("COM_OBL_RC_ACT", int_to_wire(4))):
        clients[1].send(
            "PARAM_SET", target_system=2, target_component=1, param_id=name.encode(), param_value=wire
        )
        echo = next(m for m in exchange(emu, clients[1]) if m.name == "PARAM_VALUE")
        assert echo.fields["param_id"] == name and echo.fields["param_value"] == wire
    assert emu.params.get(1, "COM_OBL_RC_ACT") == 4.0
    for i, c in enumerate(clients):
        take_off(emu, c, target=i + 1)
    for i, c in enumerate(clients):
        setpoint(c, target=i + 1, vx=0.0, vy=0.0, vz=0.0)
        exchange(emu, c)
        assert set_mode(emu, c, Mode.OFFBOARD, target=i + 1) == ACCEPTED
    fly_offboard(emu, clients, 1.0, vx=0.0, vy=0.0, vz=0.0)
    for c in clients:
        c.drain()
    t_last = emu.time_s - emu.config.step_period_s  # the last setpoint arrived before the last step
    lost_at: dict[int, float] = {}
    for _ in range(50):
        emu.step()
        for i in range(2):
            if i not in lost_at and emu.vehicle(i).mode != Mode.OFFBOARD:
                lost_at[i] = emu.time_s
    assert lost_at[0] - t_last == pytest.approx(1.0, abs=0.11)
    assert lost_at[1] - t_last == pytest.approx(3.0, abs=0.11)
    s0, s1 = emu.vehicle(0), emu.vehicle(1)
    # COM_OBL_RC_ACT 0 (PX4's default): Position mode, which holds without sticks, as PX4 SIH does.
    assert (s0.mode, s0.failsafe) == (Mode.POSCTL, True)
    assert s1.mode == Mode.LAND
    msgs = clients[0].drain()
    hb = [m for m in msgs if m.name == "HEARTBEAT"][-1]
    assert (hb.fields["custom_mode"], hb.fields["base_mode"], hb.fields["system_status"]) == (
        custom_mode(3, 0), 209, 5)  # armed in Position mode, CRITICAL
    assert [(m.fields["severity"], m.fields["text"]) for m in msgs if m.name == "STATUSTEXT"] == [
        (2, "Failsafe activated\t")]
    assert emu.vehicle(0).position_local[2] == pytest.approx(-2.5, abs=0.1)  # it held where it was


# ---------------------------------------------------------------------------------------------- parameters


def test_parameter_protocol(make_emulator: MakeEmu, make_client: MakeClient) -> None:
    emu = lockstep(make_emulator, ((0.0, 0.0), (3.0, 0.0)))
    client = make_client(1)
    client.send("PARAM_REQUEST_LIST", target_system=2, target_component=1)
    values: dict[int, Inbound] = {}
    for _ in range(40):
        emu.poll(0.021)  # the list is paced: 5 values per 20 ms
        for m in client.drain():
            if m.name == "PARAM_VALUE":
                values[m.fields["param_index"]] = m
        if len(values) == len(PARAM_DEFS):
            break
    assert sorted(values) == list(range(len(PARAM_DEFS)))
    assert {m.fields["param_count"] for m in values.values()} == {len(PARAM_DEFS)}
    by_name = {m.fields["param_id"]: m for m in values.values()}
    assert wire_to_int(by_name["MAV_SYS_ID"].fields["param_value"]) == 2
    assert by_name["MAV_SYS_ID"].fields["param_type"] == 6
    assert by_name["MIS_TAKEOFF_ALT"].fields["param_value"] == pytest.approx(2.5)
    client.send(
        "PARAM_REQUEST_READ", target_system=2, target_component=1, param_id=b"COM_OF_LOSS_T", param_index=-1
    )
    (reply,) = [m for m in exchange(emu, client) if m.name == "PARAM_VALUE"]
    assert reply.fields["param_value"] == pytest.approx(1.0)
    index = reply.fields["param_index"]
    client.send("PARAM_REQUEST_READ", target_system=2, target_component=1, param_id=b"", param_index=index)
    (reply,) = [m for m in exchange(emu, client) if m.name == "PARAM_VALUE"]
    assert reply.fields["param_id"] == "COM_OF_LOSS_T"
    client.send(
        "PARAM_REQUEST_READ", target_system=2, target_component=1, param_id=b"NO_SUCH_PARAM", param_index=-1
    )
    assert [m for m in exchange(emu, client) if m.name == "PARAM_VALUE"] == []


def test_acceleration_parameter_changes_the_physics(make_emulator: MakeEmu, make_client: MakeClient) -> None:
    emu = lockstep(make_emulator, ((0.0, 0.0), (0.0, 5.0)))
    clients = [make_client(0), make_client(1)]
    clients[0].send(
        "PARAM_SET", target_system=1, target_component=1, param_id=b"MPC_ACC_HOR_MAX", param_value=1.0
    )
    echo = next(m for m in exchange(emu, clients[0]) if m.name == "PARAM_VALUE")
    assert echo.fields["param_value"] == pytest.approx(1.0)
    for i, c in enumerate(clients):
        take_off(emu, c, target=i + 1)
    for i, c in enumerate(clients):
        setpoint(c, target=i + 1, vx=5.0, vy=0.0, vz=0.0)
        exchange(emu, c)
        assert set_mode(emu, c, Mode.OFFBOARD, target=i + 1) == ACCEPTED
    fly_offboard(emu, clients, 1.0, vx=5.0, vy=0.0, vz=0.0)
    slow, fast = emu.vehicle(0).velocity[0], emu.vehicle(1).velocity[0]
    assert slow == pytest.approx(1.0, abs=0.05)  # 1 s at 1 m/s^2
    assert fast > 3.0  # 5 m/s^2 limit: already close to 5 m/s


def test_profile_caps_speed_and_acceleration(make_emulator: MakeEmu, make_client: MakeClient) -> None:
    from sitl.mavlink import VehicleProfile

    emu = lockstep(make_emulator, profiles=(VehicleProfile(max_speed_xy=2.0, max_acc_xy=0.5),))
    client = make_client()
    take_off(emu, client)
    setpoint(client, vx=0.0, vy=5.0, vz=0.0)
    exchange(emu, client)
    assert set_mode(emu, client, Mode.OFFBOARD) == ACCEPTED
    fly_offboard(emu, [client], 2.0, vx=0.0, vy=5.0, vz=0.0)
    assert emu.vehicle(0).velocity[1] == pytest.approx(1.0, abs=0.05)  # 2 s at 0.5 m/s^2
    fly_offboard(emu, [client], 6.0, vx=0.0, vy=5.0, vz=0.0)
    assert emu.vehicle(0).velocity[1] == pytest.approx(2.0, abs=0.01)


# ---------------------------------------------------------------------------------------------- streams


def test_set_message_interval_changes_one_stream_on_one_link(
    make_emulator: MakeEmu, make_client: MakeClient
) -> None:
    emu = lockstep(make_emulator)
    client = make_client()

    def rate(name: str) -> float:
        client.drain()
        emu.advance(2.0)
        return sum(m.name == name for m in client.drain()) / 2.0

    assert rate("LOCAL_POSITION_NED") == pytest.approx(30.0, abs=1.0)
    assert one_ack(emu, client, 511, 32.0, 100000.0) == ACCEPTED
    assert rate("LOCAL_POSITION_NED") == pytest.approx(10.0, abs=1.0)
    assert rate("ATTITUDE") == pytest.approx(100.0, abs=1.0)  # others unchanged
    assert one_ack(emu, client, 511, 32.0, -1.0) == ACCEPTED
    assert rate("LOCAL_POSITION_NED") == 0.0
    assert one_ack(emu, client, 511, 32.0, 0.0) == ACCEPTED  # back to the default
    assert rate("LOCAL_POSITION_NED") == pytest.approx(30.0, abs=1.0)


def test_default_stream_rates(make_emulator: MakeEmu, make_client: MakeClient) -> None:
    emu = lockstep(make_emulator)
    client = make_client()
    emu.advance(4.0)
    counts: dict[str, int] = {}
    for m in client.drain():
        counts[m.name] = counts.get(m.name, 0) + 1
    expected = {
        "HEARTBEAT": 1,
        "SYS_STATUS": 5,
        "EXTENDED_SYS_STATE": 5,
        "LOCAL_POSITION_NED": 30,
        "ODOMETRY": 30,
        "GLOBAL_POSITION_INT": 50,
        "ATTITUDE": 100,
        "ALTITUDE": 10,
        "SYSTEM_TIME": 1,
        "HOME_POSITION": 0.5,
        "BATTERY_STATUS": 0.5,
    }
    for name, hz in expected.items():
        assert counts.get(name, 0) / 4.0 == pytest.approx(hz, abs=0.5), name
    assert "POSITION_TARGET_LOCAL_NED" not in counts  # only while armed


def test_each_vehicle_has_its_own_local_origin(make_emulator: MakeEmu, make_client: MakeClient) -> None:
    emu = lockstep(make_emulator, ((0.0, 0.0), (100.0, -50.0)))
    clients = [make_client(0), make_client(1)]
    emu.advance(2.5)
    homes = []
    for c in clients:
        msgs = c.drain()
        lpn = next(m for m in msgs if m.name == "LOCAL_POSITION_NED")
        assert (lpn.fields["x"], lpn.fields["y"], lpn.fields["z"]) == (0.0, 0.0, 0.0)
        homes.append(next(m for m in msgs if m.name == "HOME_POSITION").fields)
        assert {m.sysid for m in msgs} == {c.vehicle[1] - emu.config.ports.api_bind_base + 1}
    dlat = (homes[1]["latitude"] - homes[0]["latitude"]) / 1e7
    dlon = (homes[1]["longitude"] - homes[0]["longitude"]) / 1e7
    assert dlat * math.radians(1.0) * 6378137.0 == pytest.approx(100.0, abs=0.02)
    cos_lat = math.cos(math.radians(emu.config.ref_lat_deg))
    assert dlon * math.radians(1.0) * 6378137.0 * cos_lat == pytest.approx(-50.0, abs=0.02)
    take_off(emu, clients[1], target=2)
    world = emu.positions_world()
    assert world[1] == pytest.approx((100.0, -50.0, -2.5), abs=0.1)
    msgs = clients[1].drain()
    local = [m for m in msgs if m.name == "LOCAL_POSITION_NED"][-1]
    assert (local.fields["x"], local.fields["y"]) == pytest.approx((0.0, 0.0), abs=1e-3)
    assert local.fields["z"] == pytest.approx(-2.5, abs=0.1)
    gpi = [m for m in msgs if m.name == "GLOBAL_POSITION_INT"][-1]
    assert (gpi.fields["lat"], gpi.fields["lon"]) == (homes[1]["latitude"], homes[1]["longitude"])
    assert not any(m.name == "LOCAL_POSITION_NED" and m.sysid != 2 for m in msgs)


def test_global_position_and_odometry_fields(make_emulator: MakeEmu, make_client: MakeClient) -> None:
    emu = lockstep(make_emulator)
    client = make_client()
    take_off(emu, client)
    setpoint(client, vx=1.0, vy=-2.0, vz=0.0)
    exchange(emu, client)
    assert set_mode(emu, client, Mode.OFFBOARD) == ACCEPTED
    fly_offboard(emu, [client], 4.0, vx=1.0, vy=-2.0, vz=0.0)
    msgs = client.drain()
    gpi = [m for m in msgs if m.name == "GLOBAL_POSITION_INT"][-1].fields
    assert (gpi["vx"], gpi["vy"], gpi["vz"]) == pytest.approx((100, -200, 0), abs=3)  # cm/s
    assert gpi["relative_alt"] == pytest.approx(2500, abs=100)
    assert gpi["alt"] == pytest.approx(488000 + 2500, abs=100)
    odo = [m for m in msgs if m.name == "ODOMETRY"][-1].fields
    assert (odo["frame_id"], odo["child_frame_id"], odo["estimator_type"]) == (1, 1, 8)
    assert (odo["vx"], odo["vy"]) == pytest.approx((1.0, -2.0), abs=0.03)
    assert np.isnan(odo["pose_covariance"][1]) and odo["pose_covariance"][0] > 0
    att = [m for m in msgs if m.name == "ATTITUDE"][-1].fields
    assert att["roll"] == pytest.approx(0.0, abs=0.01) and att["pitch"] == pytest.approx(0.0, abs=0.01)


def test_gcs_link_serves_every_vehicle_on_one_port(make_emulator: MakeEmu, ports: PortLayout) -> None:
    emu = lockstep(make_emulator, ((0.0, 0.0), (0.0, 4.0)), ports=replace(ports, gcs=True))
    with MavClient((ports.bind_host, ports.gcs_bind(1)), listen=("127.0.0.1", ports.gcs_remote_port)) as gcs:
        emu.advance(2.0)
        msgs = gcs.drain()
        assert {m.sysid for m in msgs if m.name == "HEARTBEAT"} == {1, 2}
        lpn = [m for m in msgs if m.name == "LOCAL_POSITION_NED" and m.sysid == 2]
        assert len(lpn) / 2.0 == pytest.approx(50.0, abs=1.0)  # PX4 SITL's GCS rate
        assert not any(m.name == "ODOMETRY" for m in msgs)  # not streamed on the GCS link
        assert one_ack(emu, gcs, 400, 1.0, target=2) == ACCEPTED
    assert emu.vehicle(1).armed and not emu.vehicle(0).armed


# ---------------------------------------------------------------------------------------------- as real PX4


def test_heartbeat_rate_is_refused_and_get_message_interval_answers(
    make_emulator: MakeEmu, make_client: MakeClient
) -> None:
    """PX4 c7e78c92ee answers SET_MESSAGE_INTERVAL of HEARTBEAT with FAILED (and keeps its 1 Hz), and
    GET_MESSAGE_INTERVAL with ACCEPTED and a MESSAGE_INTERVAL (µs; 0 for what it does not stream)."""
    emu = lockstep(make_emulator)
    client = make_client()
    assert one_ack(emu, client, 511, 0.0, 100000.0) == 4  # FAILED
    emu.advance(3.0)
    assert sum(m.name == "HEARTBEAT" for m in client.drain()) in (3, 4)  # still 1 Hz
    assert one_ack(emu, client, 511, 32.0, 100000.0) == ACCEPTED
    assert one_ack(emu, client, 511, 30.0, -1.0) == ACCEPTED

    def interval(msgid: int) -> int:
        client.drain()
        client.command_long(1, 510, float(msgid))
        msgs = exchange(emu, client)
        names = [m.name for m in msgs if m.name in ("COMMAND_ACK", "MESSAGE_INTERVAL")]
        assert names == ["COMMAND_ACK", "MESSAGE_INTERVAL"]
        ack, answer = (next(m for m in msgs if m.name == name) for name in names)
        assert (ack.fields["command"], ack.fields["result"]) == (510, ACCEPTED)
        assert answer.fields["message_id"] == msgid
        return int(answer.fields["interval_us"])

    assert interval(0) == 1_000_000
    assert interval(32) == 100_000
    assert interval(331) == round(1e6 / 30)  # ODOMETRY at PX4's onboard rate
    assert interval(30) == 0  # switched off
    assert interval(397) == 0  # not a stream


def test_after_a_landing_from_offboard_it_is_disarmed_in_offboard_and_uninit(
    make_emulator: MakeEmu, make_client: MakeClient
) -> None:
    """PX4 c7e78c92ee: NAV_LAND says "Landing at current position"; after the auto-disarm the vehicle is back
    in the Offboard it landed from (base_mode 17) and, without a setpoint stream, HEARTBEAT system_status is
    UNINIT (0): its pre-flight checks fail there."""
    emu = lockstep(make_emulator, params={"COM_DISARM_LAND": 1.0})
    client = make_client()
    take_off(emu, client)
    setpoint(client, vx=0.0, vy=0.0, vz=0.0)
    exchange(emu, client)
    assert set_mode(emu, client, Mode.OFFBOARD) == ACCEPTED
    client.drain()
    client.command_long(1, 21)
    msgs = exchange(emu, client)
    assert [m.fields["result"] for m in msgs if m.name == "COMMAND_ACK"] == [ACCEPTED]
    assert ("Landing at current position\t", 6) in [(m.fields["text"], m.fields["severity"])
                                                   for m in msgs if m.name == "STATUSTEXT"]
    for _ in range(100):  # the setpoints stop: 2.5 m at 0.7 m/s, land detection, COM_DISARM_LAND
        emu.step()
        if not emu.vehicle(0).armed:
            break
    emu.advance(1.0)
    state = emu.vehicle(0)
    assert not state.armed and state.landed and state.mode == Mode.OFFBOARD
    hb = [m for m in client.drain() if m.name == "HEARTBEAT"][-1].fields
    assert (hb["custom_mode"], hb["base_mode"], hb["system_status"]) == (Mode.OFFBOARD.value, 17, 0)
    setpoint(client, vx=0.0, vy=0.0, vz=0.0)  # a setpoint stream again: the checks pass
    exchange(emu, client)
    emu.advance(1.0)
    assert [m for m in client.drain() if m.name == "HEARTBEAT"][-1].fields["system_status"] == 3  # STANDBY


@pytest.mark.parametrize("shared", [False, True], ids=["own ports", "shared port"])
def test_sequence_numbers_go_out_in_order(make_emulator: MakeEmu, ports: PortLayout, shared: bool) -> None:
    """Every packet of a vehicle leaves in the order of its sequence number: over an arm, a refused command
    (its STATUSTEXT used to go out after the COMMAND_ACK with an earlier number: MAVProxy then counts 255
    lost packets), a takeoff and a landing, pymavlink sees each vehicle's numbers go up by 1 (mod 256)."""
    layout = replace(ports, shared=True) if shared else ports
    emu = lockstep(make_emulator, ((0.0, 0.0), (0.0, 4.0)), ports=layout, params={"COM_DISARM_LAND": 1.0})
    masters = [dialect.mavlink_connection(f"udpin:127.0.0.1:{layout.api_remote(i)}", source_system=245)
               for i in range(1 if shared else 2)]
    seqs: dict[int, list[tuple[int, str]]] = {1: [], 2: []}
    acks: dict[int, list[int]] = {1: [], 2: []}

    def pump() -> None:
        for master in masters:
            while (m := master.recv_match(blocking=False)) is not None:
                assert m.get_type() != "BAD_DATA", m
                seqs[m.get_srcSystem()].append((m.get_seq(), m.get_type()))
                if m.get_type() == "COMMAND_ACK":
                    acks[m.get_srcSystem()].append(m.result)

    def command(sysid: int, cmd: int, *params: float) -> int:
        master = masters[0 if shared else sysid - 1]
        p = list(params) + [0.0] * (7 - len(params))
        master.mav.command_long_send(sysid, 1, cmd, 0, *p)
        emu.poll(0.0)
        before = len(acks[sysid])
        pump()
        assert len(acks[sysid]) == before + 1
        return acks[sysid][-1]

    try:
        emu.advance(1.0)
        pump()
        for sysid in (1, 2):
            assert command(sysid, 400, 1.0) == ACCEPTED
            assert command(sysid, 176, 1.0, 6.0, 0.0) == TEMP_REJECTED  # armed, no setpoints: refused + text
            assert command(sysid, 22, 0.0, 0.0, 0.0, NAN, NAN, NAN, NAN) == ACCEPTED
        for _ in range(60):
            emu.step()
            pump()
        for sysid in (1, 2):
            assert command(sysid, 400, 0.0) == TEMP_REJECTED  # not landed: refused + text
            assert command(sysid, 21) == ACCEPTED
        for _ in range(80):
            emu.step()
            pump()
            if not (emu.vehicle(0).armed or emu.vehicle(1).armed):
                break
        emu.advance(1.0)
        pump()
    finally:
        for master in masters:
            master.close()
    assert not emu.vehicle(0).armed and not emu.vehicle(1).armed
    for sysid, got in seqs.items():
        kinds = {name for _, name in got}
        assert {"STATUSTEXT", "COMMAND_ACK", "HEARTBEAT", "ATTITUDE", "SWARM_STEP"} <= kinds
        gaps = [(a, b) for (a, _), (b, _) in zip(got, got[1:], strict=False) if b != (a + 1) % 256]
        assert len(got) > 1000 and gaps == [], (sysid, gaps[:5])
    assert all(master.mav_loss == 0 for master in masters)


class _Estimator:
    """A sensor provider whose frames carry only what acts on the vehicles: a fixed odometry drift and a
    disturbance that can be changed (``SwarmSensorFrame.odometry_drift``, ``disturbance``)."""

    def __init__(self, drift: tuple[float, float]) -> None:
        self.drift = np.array([drift])
        self.disturbance: np.ndarray | None = None

    def sense(self, step: int, positions_world: np.ndarray) -> SwarmSensorFrame:
        return replace(SwarmSensorFrame.empty(1), odometry_drift=self.drift, disturbance=self.disturbance)


def test_the_reported_position_carries_the_odometry_drift_and_setpoints_are_taken_in_its_frame(
    make_emulator: MakeEmu, make_client: MakeClient
) -> None:
    provider = _Estimator((0.3, -0.2))
    emu = lockstep(make_emulator, sensors=provider)
    client = make_client()
    take_off(emu, client)  # the takeoff itself is judged on the truth
    msgs = client.drain()
    local = [m for m in msgs if m.name == "LOCAL_POSITION_NED"][-1].fields
    true = emu.vehicle(0).position_local
    assert (local["x"] - true[0], local["y"] - true[1], local["z"] - true[2]) == pytest.approx((0.3, -0.2, 0.0),
                                                                                            abs=1e-6)
    odo = [m for m in msgs if m.name == "ODOMETRY"][-1].fields
    assert (odo["x"] - true[0], odo["y"] - true[1]) == pytest.approx((0.3, -0.2), abs=1e-6)
    # A position setpoint means a point of the reported frame: the vehicle flies to it minus the drift.
    pos_only = 3576
    setpoint(client, type_mask=pos_only, x=1.0, y=1.0, z=-2.5)
    exchange(emu, client)
    assert set_mode(emu, client, Mode.OFFBOARD) == ACCEPTED
    fly_offboard(emu, [client], 8.0, type_mask=pos_only, x=1.0, y=1.0, z=-2.5)
    assert emu.vehicle(0).position_local[:2] == pytest.approx((0.7, 1.2), abs=0.02)
    echo = [m for m in client.drain() if m.name == "POSITION_TARGET_LOCAL_NED"][-1].fields
    assert (echo["x"], echo["y"]) == pytest.approx((1.0, 1.0), abs=1e-5)  # echoed as it was sent
    # A disturbance pushes a flying vehicle: against a zero velocity setpoint the velocity loop (gain 3 /s)
    # settles w / 3 downwind.
    provider.disturbance = np.array([[0.6, 0.0]])
    fly_offboard(emu, [client], 4.0, vx=0.0, vy=0.0, vz=0.0)
    assert emu.vehicle(0).velocity[:2] == pytest.approx((0.2, 0.0), abs=0.01)
