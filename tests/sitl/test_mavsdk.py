"""End-to-end flights with MAVSDK 4.x (native binding, ``mavsdk.asyncio``) against the real-time emulator."""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import AsyncIterator, Callable
from contextlib import aclosing
from typing import Any, TypeVar

import pytest

from sitl.mavlink import Emulator, Mode, PortLayout
from sitl.mavlink.client import MavClient

mavsdk = pytest.importorskip("mavsdk")

from mavsdk import ComponentType  # noqa: E402
from mavsdk.asyncio import Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.offboard import AccelerationNed, OffboardAsync, VelocityNedYaw  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import FlightMode, LandedState, TelemetryAsync  # noqa: E402

T = TypeVar("T")
MakeEmu = Callable[..., Emulator]


async def until(stream: AsyncIterator[T], pred: Callable[[T], bool], timeout: float) -> T:
    """First item of a MAVSDK subscription that satisfies ``pred`` (TimeoutError after ``timeout`` s)."""

    async def scan() -> T:
        async with aclosing(stream):  # type: ignore[type-var]
            async for item in stream:
                if pred(item):
                    return item
        raise AssertionError("subscription ended")

    return await asyncio.wait_for(scan(), timeout)


async def latest(stream: AsyncIterator[T], timeout: float = 3.0) -> T:
    return await until(stream, lambda _: True, timeout)


def ground_station() -> Mavsdk:
    return Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))


def realtime(make_emulator: MakeEmu, spawn: Any = ((0.0, 0.0),), **kw: Any) -> Emulator:
    emu = make_emulator(spawn, **kw)
    emu.start()
    return emu


def test_single_vehicle_flight(make_emulator: MakeEmu, ports: PortLayout) -> None:
    emu = realtime(make_emulator, params={"MPC_LAND_SPEED": 1.5, "COM_DISARM_LAND": 5.0})

    async def fly() -> None:
        async with ground_station() as gs:
            await gs.add_any_connection(f"udpin://127.0.0.1:{ports.api_remote(0)}")
            system = await gs.first_autopilot(timeout_s=5.0)
            assert system is not None and await system.get_system_id() == 1
            tel, action, offboard = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)

            pv = await latest(tel.subscribe_position_velocity_ned())
            assert (pv.position.north_m, pv.position.east_m, pv.position.down_m) == (0.0, 0.0, 0.0)
            vel = await latest(tel.subscribe_velocity_ned())
            assert (vel.north_m_s, vel.east_m_s, vel.down_m_s) == (0.0, 0.0, 0.0)
            assert await latest(tel.subscribe_in_air()) is False
            assert await latest(tel.subscribe_armed()) is False
            assert await latest(tel.subscribe_flight_mode()) == FlightMode.HOLD
            home = await latest(tel.subscribe_home(), 5.0)
            assert home.latitude_deg == pytest.approx(emu.config.ref_lat_deg, abs=1e-7)
            assert home.absolute_altitude_m == pytest.approx(488.0, abs=0.01)
            health = await until(tel.subscribe_health(), lambda h: h.is_home_position_ok, 5.0)
            assert health.is_armable and health.is_local_position_ok and health.is_global_position_ok
            assert await until(tel.subscribe_health_all_ok(), bool, 5.0)

            await action.set_takeoff_altitude(3.0)  # MIS_TAKEOFF_ALT over the parameter protocol
            assert await action.get_takeoff_altitude() == pytest.approx(3.0)
            assert emu.params.get(0, "MIS_TAKEOFF_ALT") == pytest.approx(3.0)

            await action.arm()
            await until(tel.subscribe_armed(), bool, 2.0)
            await action.takeoff()
            await until(tel.subscribe_in_air(), bool, 3.0)
            await until(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, 8.0)
            pv = await latest(tel.subscribe_position_velocity_ned())
            assert pv.position.down_m == pytest.approx(-3.0, abs=0.15)

            await offboard.set_velocity_ned(VelocityNedYaw(0.0, 1.0, 0.0, 0.0))
            await offboard.start()
            assert await until(tel.subscribe_flight_mode(), lambda m: m == FlightMode.OFFBOARD, 2.0)
            await asyncio.sleep(2.5)
            vel = await latest(tel.subscribe_velocity_ned())
            assert (vel.north_m_s, vel.east_m_s, vel.down_m_s) == pytest.approx((0.0, 1.0, 0.0), abs=0.05)
            pv = await latest(tel.subscribe_position_velocity_ned())
            assert pv.position.east_m > 1.5 and abs(pv.position.north_m) < 0.05

            # Acceleration setpoint: 1 m/s^2 north, no damping, east velocity untouched.
            await offboard.set_acceleration_ned(AccelerationNed(1.0, 0.0, 0.0))
            await asyncio.sleep(0.3)
            v1, t1 = await latest(tel.subscribe_velocity_ned()), time.monotonic()
            await asyncio.sleep(1.0)
            v2, t2 = await latest(tel.subscribe_velocity_ned()), time.monotonic()
            slope = (v2.north_m_s - v1.north_m_s) / (t2 - t1)
            assert slope == pytest.approx(1.0, abs=0.2)
            assert v2.east_m_s == pytest.approx(1.0, abs=0.05)

            await offboard.stop()
            assert await until(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, 2.0)
            await action.land()
            await until(tel.subscribe_flight_mode(), lambda m: m == FlightMode.LAND, 2.0)
            await until(tel.subscribe_in_air(), lambda air: not air, 8.0)
            assert await latest(tel.subscribe_landed_state()) == LandedState.ON_GROUND
            await action.disarm()
            await until(tel.subscribe_armed(), lambda a: not a, 2.0)
            assert await until(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, 2.0)

    asyncio.run(fly())
    state = emu.vehicle(0)
    assert not state.armed and state.landed and state.position_local[2] == 0.0
    assert state.position_local[1] > 2.0 and state.position_local[0] > 0.3


def test_offboard_loss_failsafe_after_mavsdk_stream_stops(make_emulator: MakeEmu, ports: PortLayout) -> None:
    emu = realtime(make_emulator, params={"MIS_TAKEOFF_ALT": 1.0})
    loss_t = emu.params.get(0, "COM_OF_LOSS_T")
    observer = MavClient((ports.bind_host, ports.api_bind(0)), sysid=250, compid=190)

    async def fly() -> float:
        async with ground_station() as gs:
            handle = await gs.add_any_connection(f"udpin://127.0.0.1:{ports.api_remote(0)}")
            system = await gs.first_autopilot(timeout_s=5.0)
            assert system is not None
            tel, action, offboard = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
            await action.arm()
            await action.takeoff()
            await until(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, 8.0)
            await offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
            await offboard.start()
            await asyncio.sleep(1.0)
            assert emu.vehicle(0).mode == Mode.OFFBOARD
            await gs.remove_connection(handle)  # MAVSDK's 20 Hz setpoint stream ends here
            return time.monotonic()

    try:
        stopped = asyncio.run(fly())
        while emu.vehicle(0).mode == Mode.OFFBOARD and time.monotonic() - stopped < loss_t + 2.0:
            time.sleep(0.01)
        delay = time.monotonic() - stopped
        state = emu.vehicle(0)
        # COM_OBL_RC_ACT 0 (PX4's default): Position mode, as PX4 SIH does without RC; it holds.
        assert state.mode == Mode.POSCTL and state.failsafe and state.armed
        assert loss_t - 0.15 <= delay <= loss_t + 0.5
        # A second ground station sees the failsafe: Position mode, system_status CRITICAL.
        observer.send(
            "HEARTBEAT", type=6, autopilot=8, base_mode=0, custom_mode=0, system_status=4, mavlink_version=3
        )
        hb = observer.wait_for("HEARTBEAT", timeout=3.0)
        assert hb.fields["custom_mode"] == Mode.POSCTL.value and hb.fields["system_status"] == 5
    finally:
        observer.close()


def test_three_vehicles_one_mavsdk_instance(make_emulator: MakeEmu, ports: PortLayout) -> None:
    spawn = ((0.0, 0.0), (0.0, 5.0), (0.0, 10.0))
    emu = realtime(make_emulator, spawn, params={"MIS_TAKEOFF_ALT": 1.5})
    east_speed = {1: 0.5, 2: 1.0, 3: 1.5}

    async def fly() -> dict[int, tuple[float, float, float]]:
        async with ground_station() as gs:
            for i in range(3):
                await gs.add_any_connection(f"udpin://127.0.0.1:{ports.api_remote(i)}")
            deadline = time.monotonic() + 5.0
            while await gs.system_count() < 3 and time.monotonic() < deadline:
                await asyncio.sleep(0.1)
            systems = {await s.get_system_id(): s for s in await gs.get_systems()}  # order is not sysid order
            assert sorted(systems) == [1, 2, 3]

            async def one(sysid: int) -> tuple[float, float, float]:
                system = systems[sysid]
                tel, action, offboard = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
                home = await latest(tel.subscribe_home(), 5.0)
                await action.arm()
                await action.takeoff()
                await until(tel.subscribe_in_air(), bool, 3.0)
                await until(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, 8.0)
                await offboard.set_velocity_ned(VelocityNedYaw(0.0, east_speed[sysid], 0.0, 0.0))
                await offboard.start()
                await asyncio.sleep(2.5)
                vel = await latest(tel.subscribe_velocity_ned())
                assert vel.east_m_s == pytest.approx(east_speed[sysid], abs=0.05)
                await offboard.stop()
                return (home.latitude_deg, home.longitude_deg, vel.east_m_s)

            results = await asyncio.gather(*(one(s) for s in (1, 2, 3)))
            return dict(zip((1, 2, 3), results, strict=True))

    result = asyncio.run(fly())
    m_per_deg_lon = math.radians(1.0) * 6378137.0 * math.cos(math.radians(emu.config.ref_lat_deg))
    for sysid, (lat, lon, _) in result.items():
        assert lat == pytest.approx(result[1][0], abs=1e-9)
        assert (lon - result[1][1]) * m_per_deg_lon == pytest.approx(5.0 * (sysid - 1), abs=0.02)
    v = emu.velocities()
    world = emu.positions_world()
    assert world[:, 1] - (0.0, 5.0, 10.0) == pytest.approx([1.0, 2.0, 3.0], rel=0.35)  # distinct drifts east
    assert abs(v[:, 0]).max() < 0.3


def test_mavsdk_decodes_swarm_messages_with_the_flattened_xml(
    make_emulator: MakeEmu, ports: PortLayout
) -> None:
    import json

    from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectAsync

    from sitl.mavlink import ExactSensors
    from swarmctl.mavlink import flattened_xml

    realtime(make_emulator, ((0.0, 0.0), (0.0, 6.0)), sensors=ExactSensors(target_world=(2.0, 0.0, -1.0)))

    async def listen() -> tuple[dict[str, Any], dict[str, Any]]:
        async with ground_station() as gs:
            await gs.add_any_connection(f"udpin://127.0.0.1:{ports.api_remote(0)}")
            system = await gs.first_autopilot(timeout_s=5.0)
            assert system is not None
            direct = MavlinkDirectAsync(system)
            try:
                await direct.load_custom_xml(flattened_xml())
                uwb = await latest(direct.subscribe_message("UWB_RANGE"))
                det = await latest(direct.subscribe_message("TARGET_DETECTION"))
            finally:
                direct.destroy()
            return json.loads(uwb.fields_json), json.loads(det.fields_json)

    uwb, det = asyncio.run(listen())
    assert uwb["peer_sysid"] == 2 and uwb["range"] == pytest.approx(6.0) and uwb["flags"] == 1
    assert (det["x"], det["y"], det["z"]) == pytest.approx((2.0, 0.0, -1.0))


@pytest.mark.parametrize(
    ("autopilot", "version", "kind"),
    [
        ("px4", (1, 15, 0), "RELEASE"),  # v1.15.0, FIRMWARE_VERSION_TYPE_OFFICIAL (255)
        ("ardupilot", (4, 7, 0), "DEV"),  # ArduCopter 4.7.0-dev
    ],
)
def test_info_get_version_in_both_personalities(
    make_emulator: MakeEmu, ports: PortLayout, autopilot: str, version: tuple[int, int, int], kind: str
) -> None:
    """MAVSDK asks for AUTOPILOT_VERSION on connecting; the ArduCopter personality answers it as ArduCopter
    4.7.0-dev SITL (it used to fail with an AttributeError) and MAVSDK sends it no NaN that would kill one."""
    from mavsdk.asyncio.plugins.info import InfoAsync, InfoError, Version

    emu = realtime(make_emulator, autopilots=(autopilot,))

    async def ask() -> Version:
        async with ground_station() as gs:
            await gs.add_any_connection(f"udpin://127.0.0.1:{ports.api_remote(0)}")
            system = await gs.first_autopilot(timeout_s=5.0)
            assert system is not None
            info = InfoAsync(system)
            deadline = time.monotonic() + 8.0
            while True:
                try:
                    return await info.get_version()
                except InfoError:  # INFORMATION_NOT_RECEIVED_YET
                    if time.monotonic() > deadline:
                        raise
                    await asyncio.sleep(0.2)

    got = asyncio.run(ask())
    assert (got.flight_sw_major, got.flight_sw_minor, got.flight_sw_patch) == version
    assert got.flight_sw_version_type == Version.FlightSoftwareVersionType[kind]
    assert emu.stats.handler_errors == 0 and emu.stats.would_crash_ardupilot == 0
