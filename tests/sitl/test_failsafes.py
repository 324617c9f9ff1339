"""PX4's remaining failsafes in the emulator (data-link loss, geofence, battery) and the mission's MAVLink
faults (link cuts, lost vehicles, low batteries), driven in lockstep by real clients on loopback.

Lockstep with no registered client runs as fast as the CPU allows, so each test flies tens of simulated
seconds in well under a wall second; every time below is simulated time unless it says wall.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from sitl.faults import Faults, fault_rng
from sitl.mavlink import ClockMode, Emulator, Mode, PortLayout, px4
from sitl.mavlink.client import LockstepResponder, MavClient
from sitl.mavlink.codec import Inbound
from sitl.mavlink.config import Geofence
from sitl.mavlink.params import int_to_wire
from sitl.mavlink.world_sensors import WorldSensors, emulator_config, load_truth
from swarmctl.link import commands as cmds
from swarmctl.mavlink import mavlink_connection
from tests.conftest import mission

MakeEmu = Callable[..., Emulator]
MakeClient = Callable[..., MavClient]

ACCEPTED, TEMP_REJECTED = 0, 1
SEV_CRITICAL, SEV_WARNING = 2, 4
TM_VEL = 3527  # vx, vy, vz used; everything else ignored
TM_POS = 3576  # x, y, z used
PERIOD = 0.1  # s, the default step period


def lockstep(make_emulator: MakeEmu, spawn: Any = ((0.0, 0.0),), **kw: Any) -> Emulator:
    return make_emulator(spawn, clock=ClockMode.LOCKSTEP, **kw)


def command(emu: Emulator, client: MavClient, target: int, cmd: int, *params: float) -> tuple[int, list[Inbound]]:
    """COMMAND_LONG to ``target``; (result of its one ACK, everything received meanwhile)."""
    client.command_long(target, cmd, *params)
    emu.poll(0.0)
    msgs = client.drain()
    acks = [m for m in msgs if m.name == "COMMAND_ACK" and m.fields["command"] == cmd]
    assert len(acks) == 1, msgs
    return int(acks[0].fields["result"]), msgs


def set_param(emu: Emulator, client: MavClient, target: int, name: str, value: float, int32: bool) -> None:
    """PARAM_SET over the wire (INT32 bytewise, as PX4), checked through its PARAM_VALUE echo."""
    wire = int_to_wire(int(value)) if int32 else float(value)
    client.send("PARAM_SET", target_system=target, target_component=1, param_id=name.encode(),
                param_value=wire, param_type=6 if int32 else 9)
    emu.poll(0.0)
    echo = [m for m in client.drain() if m.name == "PARAM_VALUE" and m.fields["param_id"] == name]
    assert echo and echo[-1].fields["param_value"] == pytest.approx(wire)
    assert emu.params.get(target - 1, name) == pytest.approx(value)


def setpoint(client: MavClient, target: int, type_mask: int = TM_VEL, **values: float) -> None:
    client.send("SET_POSITION_TARGET_LOCAL_NED", target_system=target, target_component=1,
                coordinate_frame=1, type_mask=type_mask, **values)


def take_off(emu: Emulator, clients: list[MavClient]) -> None:
    """Arm every vehicle (client i talks to sysid i+1) and take off to MIS_TAKEOFF_ALT; ends in Hold."""
    for i, c in enumerate(clients):
        assert command(emu, c, i + 1, 400, 1.0)[0] == ACCEPTED
        assert command(emu, c, i + 1, 22)[0] == ACCEPTED
    emu.advance(6.0)
    for i in range(len(clients)):
        state = emu.vehicle(i)
        assert state.mode == Mode.HOLD and not state.landed and state.position_local[2] == pytest.approx(-2.5, abs=0.1)


def go_offboard(emu: Emulator, client: MavClient, target: int, **sp: float) -> None:
    setpoint(client, target, **sp)
    emu.poll(0.0)
    assert command(emu, client, target, 176, 1.0, 6.0, 0.0)[0] == ACCEPTED


def statustexts(msgs: list[Inbound], severity: int | None = None) -> list[str]:
    return [m.fields["text"] for m in msgs
            if m.name == "STATUSTEXT" and (severity is None or m.fields["severity"] == severity)]


def fly(emu: Emulator, client: MavClient, target: int, until: Callable[[], bool], max_s: float,
        log: list[Inbound], **sp: float) -> float:
    """Stream one velocity setpoint per step until ``until()`` holds; returns the sim time it held."""
    for _ in range(int(round(max_s / PERIOD))):
        setpoint(client, target, **sp)
        emu.poll(0.0)
        emu.step()
        log.extend(client.drain())
        if until():
            return emu.time_s
    raise AssertionError(f"condition not reached within {max_s} s; vehicle {emu.vehicle(target - 1)}")


# ---------------------------------------------------------------------------------------------- data link


def test_data_link_loss_lands_within_the_timeout_and_not_while_gcs_heartbeats_arrive(
    make_emulator: MakeEmu, ports: PortLayout
) -> None:
    assert cmds.gcs_heartbeat()[1]["type"] == 6  # swarmctl's ground heartbeat is a GCS's: it counts
    # pymavlink decodes slowly: only the low-rate streams (HEARTBEAT, SYS_STATUS, ...) are sent.
    quiet = {name: 0.0 for name in ("ATTITUDE", "ATTITUDE_QUATERNION", "GLOBAL_POSITION_INT", "ODOMETRY",
                                    "LOCAL_POSITION_NED", "ALTITUDE", "GPS_RAW_INT", "VFR_HUD",
                                    "POSITION_TARGET_LOCAL_NED")}
    emu = lockstep(make_emulator, api_rates_hz=quiet)
    master = mavlink_connection(f"udpin:127.0.0.1:{ports.api_remote(0)}", source_system=245, source_component=190)
    got: list[Any] = []
    last_hb = [-1.0]

    def pump(seconds: float, heartbeat_every: float | None = None) -> None:
        """Advance ``seconds``, a GCS HEARTBEAT from mavutil every ``heartbeat_every`` s (None: none)."""
        steps = int(round(seconds / PERIOD))
        every = None if heartbeat_every is None else int(round(heartbeat_every / PERIOD))
        for k in range(steps):
            if every is not None and k % every == 0:
                master.mav.heartbeat_send(6, 8, 0, 0, 4)  # MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID
                emu.poll(0.0)
                last_hb[0] = emu.time_s
            emu.step()
            while (msg := master.recv_match(blocking=False)) is not None:
                got.append((emu.time_s, msg))

    def mode() -> str:
        return emu.vehicle(0).mode.name

    try:
        emu.advance(0.5)  # telemetry reaches mavutil, which learns where to answer
        assert master.wait_heartbeat(timeout=2.0) is not None
        for name, value in (("NAV_DLL_ACT", 3), ("COM_DL_LOSS_T", 5)):  # Land, 5 s (PX4's minimum)
            master.mav.param_set_send(1, 1, name.encode(), int_to_wire(value), 6)
        emu.poll(0.0)
        assert emu.params.get(0, "NAV_DLL_ACT") == 3 and emu.params.get(0, "COM_DL_LOSS_T") == 5
        master.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
        master.mav.command_long_send(1, 1, 22, 0, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)
        emu.poll(0.0)
        pump(6.0)
        assert mode() == "HOLD" and not emu.vehicle(0).landed
        pump(8.0)  # no ground station was ever heard: PX4 has no link to lose
        assert mode() == "HOLD"
        pump(12.0, heartbeat_every=1.0)  # heartbeats every second: the link is alive
        assert mode() == "HOLD" and not emu.vehicle(0).failsafe
        assert emu.params.get(0, "COM_FAIL_ACT_T") == 5.0  # PX4's default failsafe-action delay
        got.clear()
        for _ in range(80):  # from now on silence
            pump(PERIOD)
            if emu.vehicle(0).failsafe:
                break
        held_at = emu.time_s
        delay = held_at - last_hb[0]
        assert 5.0 < delay <= 5.0 + 1.0, delay  # COM_DL_LOSS_T, checked once per step period
        assert mode() == "HOLD"  # PX4 holds for COM_FAIL_ACT_T first ...
        for _ in range(80):
            pump(PERIOD)
            if mode() == "LAND":
                break
        assert emu.time_s - held_at == pytest.approx(5.0, abs=PERIOD + 1e-6)  # ... then lands
        texts = [(m.severity, m.text) for _, m in got if m.get_type() == "STATUSTEXT"]
        assert texts == [(SEV_CRITICAL, "Failsafe activated: entering Hold for 5 seconds\t"),
                         (SEV_CRITICAL, "Failsafe activated\t")]  # PX4's texts, each once
        pump(8.0)  # 2.5 m at MPC_LAND_SPEED 0.7 m/s, land detection, COM_DISARM_LAND 2 s
        assert emu.vehicle(0).landed and not emu.vehicle(0).armed  # landed and disarmed itself
        master.mav.heartbeat_send(6, 8, 0, 0, 4)
        pump(PERIOD)
        assert any(m.get_type() == "STATUSTEXT" and "regained" in m.text for _, m in got)
    finally:
        master.close()


def test_gcs_heartbeats_through_a_cut_uplink_do_not_keep_the_link_alive(
    make_emulator: MakeEmu, make_client: MakeClient
) -> None:
    emu = lockstep(make_emulator, vehicle_params=({"NAV_DLL_ACT": 1, "COM_DL_LOSS_T": 5},))
    client = make_client()
    take_off(emu, [client])
    log: list[Inbound] = []
    cut_at = emu.time_s + 3.0
    last_delivered = -1.0
    fired_at = None
    for k in range(int(round(12.0 / PERIOD))):
        t = emu.time_s
        if abs(t - cut_at) < 1e-6:
            emu.cut_link(0, up=True, down=False)
            assert emu.link_cut(0) == (True, False)
        if k % 10 == 0:  # a GCS HEARTBEAT every second, before and during the cut
            client.send("HEARTBEAT", type=6, autopilot=8, base_mode=0, custom_mode=0, system_status=4,
                        mavlink_version=3)
            if t < cut_at - 1e-6:
                last_delivered = t
        emu.poll(0.0)
        emu.step()
        log.extend(client.drain())
        if fired_at is None and emu.vehicle(0).failsafe:
            fired_at = emu.time_s
    assert emu.stats.cut_in >= 8 and emu.stats.cut_out == 0
    assert fired_at is not None and 5.0 < fired_at - last_delivered <= 5.0 + 1.0, (fired_at, last_delivered)
    assert emu.vehicle(0).mode == Mode.HOLD  # NAV_DLL_ACT 1: Hold (COM_FAIL_ACT_T's Hold is the action itself)
    assert statustexts(log, SEV_CRITICAL) == ["Failsafe activated: entering Hold for 5 seconds\t"]


@pytest.mark.parametrize("fail_act_t", [0.0, 5.0, 3.0])
def test_data_link_loss_holds_for_com_fail_act_t_then_acts_unless_the_user_takes_over(
    make_emulator: MakeEmu, make_client: MakeClient, fail_act_t: float
) -> None:
    """PX4's failsafe-action delay: a data-link loss (NAV_DLL_ACT 2, Return) holds for COM_FAIL_ACT_T, saying
    so, then returns; without a delay it returns at once; a mode change during the delay (of 3 s here: the
    user, or swarmctl, takes over) cancels the action."""
    emu = lockstep(make_emulator, vehicle_params=({"NAV_DLL_ACT": 2, "COM_DL_LOSS_T": 5,
                                                   "COM_FAIL_ACT_T": fail_act_t},))
    client = make_client()
    take_off(emu, [client])
    client.send("HEARTBEAT", type=6, autopilot=8, base_mode=0, custom_mode=0, system_status=4, mavlink_version=3)
    emu.poll(0.0)
    heard = emu.time_s  # the only GCS HEARTBEAT: silence from here on
    log: list[Inbound] = []
    fired = returned = None
    for _ in range(int(round(14.0 / PERIOD))):
        emu.step()
        log.extend(client.drain())
        state = emu.vehicle(0)
        if fired is None and state.failsafe:
            fired = emu.time_s
            assert state.mode == (Mode.RTL if fail_act_t == 0.0 else Mode.HOLD)
            if fail_act_t == 3.0:
                result, msgs = command(emu, client, 1, 176, 1.0, 4.0, 3.0)  # Hold, selected by the user
                assert result == ACCEPTED
                log.extend(msgs)
        if returned is None and state.mode == Mode.RTL:
            returned = emu.time_s
    assert fired is not None and 5.0 < fired - heard <= 5.0 + PERIOD + 1e-6  # COM_DL_LOSS_T, per step period
    texts = statustexts(log, SEV_CRITICAL)
    if fail_act_t == 0.0:
        assert returned == fired and texts == ["Failsafe activated\t"]
    elif fail_act_t == 5.0:
        assert texts == ["Failsafe activated: entering Hold for 5 seconds\t", "Failsafe activated\t"]
        assert returned is not None and returned - fired == pytest.approx(5.0, abs=PERIOD + 1e-6)
    else:
        assert texts == ["Failsafe activated: entering Hold for 3 seconds\t"]
        state = emu.vehicle(0)
        assert returned is None and state.mode == Mode.HOLD and not state.failsafe  # the action was cancelled


# ---------------------------------------------------------------------------------------------- geofence


@pytest.mark.parametrize(("gf_action", "expected"), [(2, Mode.HOLD), (5, Mode.LAND)])
def test_a_circle_breach_holds_or_lands_once_per_breach(
    make_emulator: MakeEmu, make_client: MakeClient, gf_action: int, expected: Mode
) -> None:
    # Home at world (5, -3); the circle is centred 3 m north of it, in the world frame.
    fence = Geofence(circle_center=(8.0, -3.0), circle_radius=6.0)
    emu = lockstep(make_emulator, ((5.0, -3.0),), geofence=fence)
    client = make_client()
    set_param(emu, client, 1, "GF_ACTION", gf_action, int32=True)
    take_off(emu, [client])
    go_offboard(emu, client, 1, vx=2.0)
    log: list[Inbound] = []
    fly(emu, client, 1, lambda: emu.vehicle(0).mode != Mode.OFFBOARD, 10.0, log, vx=2.0)
    state = emu.vehicle(0)
    assert state.mode == expected and state.failsafe
    dist = math.hypot(state.position_world[0] - 8.0, state.position_world[1] + 3.0)
    assert 6.0 < dist <= 6.0 + 2.0 * PERIOD + 0.05, dist  # caught in the step period it left the circle
    name = px4.FAILSAFE_NAMES[px4.geofence_action(gf_action)]
    assert statustexts(log, SEV_CRITICAL) == [f"Geofence breached, {name}"]
    for _ in range(20):  # outside for 2 s more: no second action
        emu.step()
        log.extend(client.drain())
    assert statustexts(log, SEV_CRITICAL) == [f"Geofence breached, {name}"]
    if expected == Mode.LAND:
        assert emu.vehicle(0).position_local[2] > -2.5 + 0.7 * 2.0 - 0.3  # descending at MPC_LAND_SPEED
        return
    # Back inside, then out again: a new breach, a new Hold.
    go_offboard(emu, client, 1, vx=-2.0)
    fly(emu, client, 1, lambda: emu.vehicle(0).position_world[0] < 10.0, 5.0, log, vx=-2.0)
    assert emu.vehicle(0).mode == Mode.OFFBOARD  # inside again: re-armed, nothing fired
    fly(emu, client, 1, lambda: emu.vehicle(0).mode != Mode.OFFBOARD, 5.0, log, vx=2.0)
    assert emu.vehicle(0).mode == Mode.HOLD
    assert statustexts(log, SEV_CRITICAL) == ["Geofence breached, Hold"] * 2


def test_a_polygon_breach_holds_and_the_notch_of_a_concave_fence_is_outside(
    make_emulator: MakeEmu, make_client: MakeClient
) -> None:
    # An "L": the square x in [-5, 10], y in [-5, 10] without its north-east quarter x > 0, y > 0.
    fence = Geofence(polygon=((-5, -5), (10, -5), (10, 0), (0, 0), (0, 10), (-5, 10)))
    emu = lockstep(make_emulator, ((-2.0, -2.0), (5.0, -2.0)), geofence=fence)  # GF_ACTION default 2: Hold
    clients = [make_client(0), make_client(1)]
    take_off(emu, clients)
    for i, c in enumerate(clients):
        go_offboard(emu, c, i + 1, vy=2.0)
    breach: dict[int, float] = {}
    logs: list[list[Inbound]] = [[], []]
    for _ in range(80):  # both fly east at 2 m/s
        for i, c in enumerate(clients):
            setpoint(c, i + 1, vy=2.0)
        emu.poll(0.0)
        emu.step()
        for i, c in enumerate(clients):
            logs[i].extend(c.drain())
        for i in range(2):
            if i not in breach and emu.vehicle(i).mode == Mode.HOLD:
                breach[i] = emu.vehicle(i).position_world[1]
        if len(breach) == 2:
            break
    # Vehicle 1 (x = -2) flies up the L's western arm to its end at y = 10; vehicle 2 (x = 5) enters the
    # notch at y = 0.
    assert 10.0 < breach[0] <= 10.0 + 2.0 * PERIOD + 0.05, breach
    assert 0.0 < breach[1] <= 2.0 * PERIOD + 0.05, breach
    assert [statustexts(log, SEV_CRITICAL) for log in logs] == [["Geofence breached, Hold"]] * 2


def test_altitude_limits_and_gf_max_distances(make_emulator: MakeEmu, make_client: MakeClient) -> None:
    fence = Geofence(min_altitude=1.5, max_altitude=6.0)
    emu = lockstep(make_emulator, ((0.0, 0.0), (0.0, 4.0), (0.0, 8.0)), geofence=fence,
                   vehicle_params=(None, None, {"GF_MAX_HOR_DIST": 4.0, "GF_ACTION": 3}))
    clients = [make_client(i) for i in range(3)]
    take_off(emu, clients)  # climbing through min_altitude is no breach
    assert all(emu.vehicle(i).mode == Mode.HOLD and not emu.vehicle(i).failsafe for i in range(3))
    sps = ({"vz": -1.0}, {"vz": 0.5}, {"vx": 2.0})  # climb through 6 m; sink below 1.5 m; 4 m north
    for i, c in enumerate(clients):
        go_offboard(emu, c, i + 1, **sps[i])
    at: dict[int, tuple[float, float, float]] = {}
    for _ in range(60):
        for i, c in enumerate(clients):
            setpoint(c, i + 1, **sps[i])
        emu.poll(0.0)
        emu.step()
        for i in range(3):
            if i not in at and emu.vehicle(i).mode != Mode.OFFBOARD:
                at[i] = emu.vehicle(i).position_local
        if len(at) == 3:
            break
    assert emu.vehicle(0).mode == Mode.HOLD and 6.0 < -at[0][2] <= 6.0 + 1.0 * 2 * PERIOD + 0.02, at
    assert emu.vehicle(1).mode == Mode.HOLD and 1.5 - 0.5 * 2 * PERIOD - 0.02 <= -at[1][2] < 1.5, at
    assert emu.vehicle(2).mode == Mode.RTL and 4.0 < math.hypot(*at[2][:2]) <= 4.0 + 2 * 2 * PERIOD + 0.05, at


# ---------------------------------------------------------------------------------------------- battery


def test_low_battery_lands_at_critical_and_a_critical_battery_refuses_to_arm(
    make_emulator: MakeEmu, make_client: MakeClient
) -> None:
    emu = lockstep(make_emulator)
    client = make_client()
    set_param(emu, client, 1, "COM_LOW_BAT_ACT", 2, int32=True)  # Land at critical
    take_off(emu, [client])
    log: list[Inbound] = []
    emu.set_battery(0, 14.0)  # below BAT_LOW_THR 0.15: a warning only
    emu.advance(2.0)
    log.extend(client.drain())
    assert emu.vehicle(0).mode == Mode.HOLD
    assert statustexts(log, SEV_WARNING) == ["Low battery level"]
    sys_status = [m for m in log if m.name == "SYS_STATUS"][-1].fields
    battery = [m for m in log if m.name == "BATTERY_STATUS"][-1].fields
    assert sys_status["battery_remaining"] == 14 and battery["battery_remaining"] == 14
    assert sys_status["voltage_battery"] == battery["voltages"][0] == round(4 * (3600 + 450 * 0.14))
    assert battery["charge_state"] == 2  # LOW
    emu.set_battery(0, 6.0)  # below BAT_CRIT_THR 0.07
    emu.step()
    log.extend(client.drain())
    assert emu.vehicle(0).mode == Mode.LAND  # at the first step period after the level was reached
    assert "Failsafe: battery critical, Land" in statustexts(log, SEV_CRITICAL)
    emu.advance(8.0)  # 2.5 m at 0.7 m/s, land detection, COM_DISARM_LAND 2 s
    log = client.drain()
    assert emu.vehicle(0).landed and not emu.vehicle(0).armed
    health = [m for m in log if m.name == "SYS_STATUS"][-1].fields["onboard_control_sensors_health"]
    assert not health & px4.SENSOR_BATTERY and not health & px4.SENSOR_PREARM_CHECK
    result, msgs = command(emu, client, 1, 400, 1.0)
    assert result == TEMP_REJECTED and "Arming denied: battery critically low" in statustexts(msgs)
    emu.set_battery(0, 80.0)  # a fresh battery
    assert command(emu, client, 1, 400, 1.0)[0] == ACCEPTED


@pytest.mark.parametrize(("act", "critical", "emergency"), [(3, Mode.RTL, Mode.LAND), (0, Mode.HOLD, Mode.HOLD)])
def test_com_low_bat_act_return_then_land_or_warn_only(
    make_emulator: MakeEmu, make_client: MakeClient, act: int, critical: Mode, emergency: Mode
) -> None:
    emu = lockstep(make_emulator, vehicle_params=({"COM_LOW_BAT_ACT": act},))
    client = make_client()
    take_off(emu, [client])
    emu.set_battery(0, 6.0)
    emu.step()
    assert emu.vehicle(0).mode == critical
    emu.set_battery(0, 4.0)  # below BAT_EMERGEN_THR 0.05
    emu.step()
    assert emu.vehicle(0).mode == emergency
    texts = statustexts(client.drain(), SEV_CRITICAL)
    if act == 0:
        assert texts == ["Critical battery level", "Emergency battery level"]
    else:
        assert "Failsafe: battery critical, Return" in texts and "Failsafe: battery emergency, Land" in texts


# ---------------------------------------------------------------------------------------------- link cuts


@pytest.mark.parametrize("direction", ["up", "down", "both"])
def test_a_cut_link_holds_that_vehicle_only_and_offboard_resumes_after_it(
    make_emulator: MakeEmu, make_client: MakeClient, direction: str
) -> None:
    # COM_OBL_RC_ACT 5 is Hold (the value swarmctl's profile sets).
    emu = lockstep(make_emulator, ((0.0, 0.0), (0.0, 4.0)), vehicle_params=({"COM_OBL_RC_ACT": 5}, None))
    clients = [make_client(0), make_client(1)]
    take_off(emu, clients)
    for i, c in enumerate(clients):
        go_offboard(emu, c, i + 1, vx=0.0)
    up, down = direction in ("up", "both"), direction in ("down", "both")
    heard = [emu.time_s, emu.time_s]  # sim time each client last heard its vehicle's HEARTBEAT
    last_delivered = emu.time_s  # last setpoint that reached vehicle 1
    held_at: float | None = None
    during: list[Inbound] = []
    cut_at = emu.time_s + 1.0
    for k in range(int(round(7.0 / PERIOD))):
        t = emu.time_s
        if abs(t - cut_at) < 1e-6:
            emu.cut_link(0, up, down)
        if abs(t - (cut_at + 3.0)) < 1e-6:
            emu.restore_link(0)
        cut = cut_at - 1e-6 < t < cut_at + 3.0 - 1e-6
        for i, c in enumerate(clients):
            # A client streams while it hears its vehicle (1.5 s: swarmctl's heartbeat timeout).
            if t - heard[i] <= 1.5:
                setpoint(c, i + 1, vx=0.0)
                if i == 0 and not (cut and up) and held_at is None:
                    last_delivered = t
        emu.poll(0.0)
        emu.step()
        for i, c in enumerate(clients):
            msgs = c.drain()
            if any(m.name == "HEARTBEAT" for m in msgs):
                heard[i] = emu.time_s
            if i == 0 and cut:
                during.extend(msgs)
        if held_at is None and emu.vehicle(0).mode == Mode.HOLD:
            held_at = emu.time_s
        assert emu.vehicle(1).mode == Mode.OFFBOARD, k  # the other vehicle never notices
        if held_at is not None and heard[0] > cut_at + 3.0:
            break  # the client hears its vehicle again
    assert held_at is not None and cut_at < held_at < cut_at + 3.0
    assert 1.0 < held_at - last_delivered <= 1.0 + 0.5, (held_at, last_delivered)  # COM_OF_LOSS_T + 0.5
    names = {m.name for m in during}
    if down:
        assert names <= {"SWARM_STEP"} and "SWARM_STEP" in names  # silent but for the lockstep clock
        assert emu.stats.cut_out > 0
    else:
        assert {"HEARTBEAT", "LOCAL_POSITION_NED"} <= names and emu.stats.cut_out == 0
        assert statustexts(during, SEV_CRITICAL) == ["Failsafe activated\t"]  # PX4's text
    assert (emu.stats.cut_in > 0) == up
    # After the cut the client hears its vehicle again and takes it back into Offboard.
    assert emu.link_cut(0) == (False, False) and emu.time_s - heard[0] < 1.5
    go_offboard(emu, clients[0], 1, vx=0.0)
    emu.step()
    assert emu.vehicle(0).mode == Mode.OFFBOARD and emu.vehicle(1).mode == Mode.OFFBOARD


def test_lockstep_goes_on_through_a_cut_link(make_emulator: MakeEmu, make_client: MakeClient) -> None:
    emu = lockstep(make_emulator, ((0.0, 0.0), (0.0, 4.0)), ack_timeout_s=1.0)
    seen: dict[int, list[str]] = {}

    def on_step(k: int, msgs: list[Inbound]) -> None:
        seen[k] = [m.name for m in msgs]

    responders = [
        LockstepResponder(make_client(0, sysid=201, compid=1), target_system=1, on_step=on_step),
        LockstepResponder(make_client(1, sysid=202, compid=1), target_system=2),
    ]
    for r in responders:
        r.start()
    deadline = time.monotonic() + 2.0
    while len(emu.registered_clients()) < 2 and time.monotonic() < deadline:
        emu.poll(0.01)
    try:
        emu.advance(0.5)
        emu.cut_link(0, up=True, down=True)
        start = time.monotonic()
        emu.advance(2.0)
        wall = time.monotonic() - start
        emu.restore_link(0)
        emu.advance(0.5)
    finally:
        for r in responders:
            r.stop()
    # The cut vehicle's client kept the clock (SWARM_STEP out, SWARM_STEP_ACK in): nobody waited for a
    # timeout or was dropped, and both clients acknowledged every step.
    assert wall < 1.0 and emu.stats.dropped_clients == 0, wall
    assert responders[0].steps == responders[1].steps == list(range(1, 31))
    assert all(names == [] for k, names in seen.items() if 7 <= k <= 25)  # the cut: nothing but the step
    assert all("LOCAL_POSITION_NED" in seen[k] for k in range(27, 31))  # restored


# ---------------------------------------------------------------------------------------------- the mission's faults


def test_fault_schedule_of_link_cuts_lost_vehicles_and_batteries() -> None:
    lm = mission("track", faults=[
        {"kind": "link_cut", "vehicles": [1, 3], "start": 1.0, "end": 2.0, "direction": "up"},
        {"kind": "link_cut", "vehicles": [3], "start": 1.5, "direction": "down"},
        {"kind": "vehicle_lost", "vehicle": 2, "at": 0.3, "returns_at": 0.7},
        {"kind": "low_battery", "vehicles": [4], "at": 0.5, "remaining": 20},
        {"kind": "low_battery", "vehicles": [4], "at": 0.2, "remaining": 50},
    ])
    f = Faults(lm.mission, fault_rng(1))
    at = {round(k * 0.1, 1): f.link_cut(k * 0.1) for k in range(30)}  # k * 0.1: the mission's clock
    cut = {t: (list(np.nonzero(u)[0]), list(np.nonzero(d)[0])) for t, (u, d) in at.items()}  # type: ignore[misc]
    assert cut[0.2] == ([], []) and cut[0.3] == ([1], [1]) and cut[0.6] == ([1], [1]) and cut[0.7] == ([], [])
    assert cut[1.0] == ([0, 2], []) and cut[1.5] == ([0, 2], [2]) and cut[2.0] == ([], [2])
    assert np.isnan(f.battery(0.1)).all()
    assert f.battery(0.3)[3] == 50 and f.battery(0.5)[3] == 20 and np.isnan(f.battery(2.0)[:3]).all()
    assert Faults(mission("track").mission, fault_rng(1)).link_cut(1.0) is None


def test_a_lost_vehicle_leaves_link_and_sensors_flies_its_failsafe_and_comes_back(
    make_emulator: MakeEmu, make_client: MakeClient, ports: PortLayout, tmp_path: Path
) -> None:
    lost_at, back_at = 2.0, 4.0
    lm = mission("track", faults=[
        {"kind": "vehicle_lost", "vehicle": 2, "at": lost_at, "returns_at": back_at},
        {"kind": "low_battery", "vehicles": [3], "at": 1.0, "remaining": 30},
        {"kind": "link_cut", "vehicles": [4], "start": 1.0, "end": 1.5, "direction": "up"},
    ])
    ws = WorldSensors(lm.mission, lm.profile)
    cfg = emulator_config(lm.mission, lm.profile, ports=ports, clock=ClockMode.LOCKSTEP)
    assert cfg.geofence is None
    emu = make_emulator(cfg.spawn_world, ws, clock=ClockMode.LOCKSTEP, profiles=cfg.profiles,
                        step_period_s=cfg.step_period_s, params={"MIS_TAKEOFF_ALT": 15.0})
    clients = [make_client(i) for i in range(4)]
    # Up to 15 m first (the camera's footprint then covers the target), then the swarm takes control.
    for i, c in enumerate(clients):
        c.command_long(i + 1, 400, 1.0)
        c.command_long(i + 1, 22)
    emu.poll(0.0)
    emu.advance(12.0)
    assert ws.start_step is None and all(emu.vehicle(i).position_local[2] < -14.8 for i in range(4))
    for i, c in enumerate(clients):
        setpoint(c, i + 1, TM_POS, x=0.0, y=0.0, z=-15.0)
        c.command_long(i + 1, 176, 1.0, 6.0, 0.0)
    emu.poll(0.0)
    for c in clients:
        c.drain()
    ranges_to_2: dict[float, int] = {}
    silent: dict[float, set[str]] = {}
    cut4: dict[float, tuple[bool, bool]] = {}
    for _ in range(int(round(6.0 / PERIOD))):
        for i, c in enumerate(clients):
            setpoint(c, i + 1, TM_POS, x=0.0, y=0.0, z=-15.0)
        emu.poll(0.0)
        emu.step()
        if ws.start_step is None:
            continue
        t = round((emu.step_index - ws.start_step) * PERIOD, 1)  # mission time of this step
        msgs = [c.drain() for c in clients]
        ranges_to_2[t] = sum(1 for ms in msgs for m in ms if m.name == "UWB_RANGE" and m.fields["peer_sysid"] == 2)
        silent[t] = {m.name for m in msgs[1]}
        cut4[t] = emu.link_cut(3)
    assert ws.start_step is not None
    lost = [t for t in ranges_to_2 if lost_at <= t < back_at]
    assert len(lost) == 20 and all(ranges_to_2[t] == 0 for t in lost)  # nobody ranges the lost one
    assert all(ranges_to_2[t] > 0 for t in ranges_to_2 if t < lost_at or t >= back_at)
    # Its link: nothing but the lockstep clock (what left before the cut at lost_at arrives with that step).
    assert all(silent[t] == {"SWARM_STEP"} for t in lost if t > lost_at)
    assert "HEARTBEAT" in set().union(*(silent[t] for t in ranges_to_2 if back_at <= t < back_at + 1.0))
    assert cut4[0.9] == (False, False) and cut4[1.0] == cut4[1.4] == (True, False) and cut4[1.5] == (False, False)
    assert emu.vehicle(2).battery_remaining == pytest.approx(0.30)
    truth = ws.truth()
    names = truth["mode_names"]
    k = truth["mission_step"]
    mode2 = names[truth["mode"][:, 1]]
    visible2 = truth["visible"][:, 1]
    during = (k * PERIOD >= lost_at - 1e-9) & (k * PERIOD < back_at - 1e-9)
    assert not visible2[during].any() and visible2[(k >= 0) & ~during].all()
    # Its autopilot flies on: offboard loss after COM_OF_LOSS_T (1 s), Position mode (COM_OBL_RC_ACT 0, PX4's
    # default), armed, in the air.
    hold = k[(mode2 == "POSCTL") & during]
    # The last setpoint reached it in the step before lost_at.
    assert len(hold) and lost_at - PERIOD + 1.0 < hold.min() * PERIOD <= lost_at + 1.0 + 0.2
    assert truth["armed"][during].all() and (names[truth["mode"][:, [0, 2, 3]]][k >= 0] == "OFFBOARD").all()
    ws.save_truth(tmp_path / "truth.npz")
    back = load_truth(tmp_path / "truth.npz")
    assert np.array_equal(back["mode"], truth["mode"]) and np.array_equal(back["armed"], truth["armed"])
    assert list(back["mode_names"][back["mode"][-1]]) == ["OFFBOARD", "POSCTL", "OFFBOARD", "OFFBOARD"]
