"""The autopilot seam (swarmctl.link.autopilot): PX4's encodings unchanged, ArduCopter's as the notes say."""

from __future__ import annotations

import math
import struct
import threading
from typing import Any

import numpy as np
import pytest

from swarmctl.config.vehicle import FailsafeConfig
from swarmctl.link import autopilot as ap
from swarmctl.link import commands as cmds
from swarmctl.link import setpoints as sp
from swarmctl.link.base import VehicleAddress
from swarmctl.link.telemetry import VehicleTelemetry
from swarmctl.runtime.flight import FlightConfig, preflight_problems

TARGET = VehicleAddress(3)


def test_px4_adapter_is_the_px4_encoding() -> None:
    px4 = ap.for_profile("px4", 0.0)
    assert isinstance(px4, ap.Px4) and isinstance(ap.for_profile("crazyflie"), ap.Px4)  # the emulator's stand-in
    assert px4 is not ap.for_profile("px4")  # one per vehicle: its velocity target is its own
    assert px4.set_mode("OFFBOARD") == cmds.set_mode("OFFBOARD")
    assert px4.takeoff(488.0, 15.0) == cmds.takeoff(503.0)  # AMSL
    assert px4.land() == cmds.land()
    a = np.array([0.3, -0.2])
    assert px4.acceleration_setpoint(a, -15.0, (-14.0, 0.5), 7, TARGET) == sp.acceleration_setpoint(a, -15.0, 7, TARGET)
    assert px4.velocity_setpoint(a, -15.0, None, 7, TARGET) == sp.velocity_setpoint(a, -15.0, 7, TARGET)
    assert px4.failsafe_params(FailsafeConfig()) == FailsafeConfig().px4_params()
    assert px4.param_set(TARGET, "NAV_DLL_ACT", 3) == cmds.param_set(TARGET, "NAV_DLL_ACT", 3)
    assert px4.mode_name(6 << 16) == "OFFBOARD" and px4.external_mode == "OFFBOARD"
    assert not (px4.control_before_arm or px4.streams_on_request or px4.arm_until_armable)


def test_px4_accelerations_are_integrated_velocity_targets_with_feed_forward() -> None:
    """PX4 flies u as v_t = v_ref + (lag + T/2) u with u + drag v_t as feed-forward (3331): its velocity loop closes on
    the vehicle; v_ref integrates u from the hover at the hand-over, and starts afresh after a gap."""
    px4 = ap.Px4(max_speed=5.0, lag_s=0.2, drag_per_s=1.0, velocity_target=True)
    u = np.array([1.0, -0.5])
    name, f = px4.acceleration_setpoint(u, -15.0, None, 1000, TARGET)
    assert name == "SET_POSITION_TARGET_LOCAL_NED" and f["type_mask"] == sp.VELOCITY_ACCEL_XY_HOLD_Z == 3331
    lead = 0.2 + 0.05  # the lag and half of the first period (0.1 s assumed)
    assert (f["vx"], f["vy"], f["vz"], f["z"]) == pytest.approx((lead, -0.5 * lead, 0.0, -15.0))
    assert (f["afx"], f["afy"]) == pytest.approx((1.0 + lead, -0.5 - 0.5 * lead))  # u + drag v_t
    _, f = px4.acceleration_setpoint(u, -15.0, None, 1100, TARGET)
    v_ref = 1.0 * 0.1  # integrated over the 0.1 s since
    assert f["vx"] == pytest.approx(v_ref + (0.2 + 0.05) * 1.0)
    _, f = px4.acceleration_setpoint(u, -15.0, None, 5000, TARGET)  # after a gap: from the hover again
    assert f["vx"] == pytest.approx(0.25)
    fast = ap.Px4(max_speed=1.0, velocity_target=True)
    for k in range(100):
        _, f = fast.acceleration_setpoint(np.array([3.0, 0.0]), -15.0, None, 100 * k, TARGET)
    assert math.hypot(f["vx"], f["vy"]) == pytest.approx(1.0)  # bounded by the profile's max_speed


def test_arducopter_modes_both_ways_and_commands() -> None:
    copter = ap.for_profile("ardupilot")
    assert isinstance(copter, ap.ArduCopter) and copter is not ap.for_profile("ardupilot")  # one per vehicle
    for name, number in (
        ("STABILIZE", 0),
        ("ALT_HOLD", 2),
        ("AUTO", 3),
        ("GUIDED", 4),
        ("LOITER", 5),
        ("RTL", 6),
        ("LAND", 9),
        ("BRAKE", 17),
    ):
        assert copter.mode_name(number) == name
        assert copter.set_mode(name) == cmds.CommandRequest(176, (1.0, float(number)))
    assert copter.mode_name(99) == "UNKNOWN(99)"
    assert (copter.external_mode, copter.hold_mode, copter.land_mode) == ("GUIDED", "BRAKE", "LAND")
    assert copter.control_before_arm and copter.streams_on_request and copter.arm_until_armable
    takeoff = copter.takeoff(488.0, 15.0)
    assert takeoff.command == 22 and takeoff.params[6] == 15.0 and not any(takeoff.params[:6])  # m above home
    assert copter.land() == copter.set_mode("LAND")
    assert copter.mav_autopilot == 3 and ap.PX4.mav_autopilot == 12


def _fields(spec: tuple[str, dict[str, Any]]) -> dict[str, Any]:
    name, fields = spec
    assert name == "SET_POSITION_TARGET_LOCAL_NED" and fields["coordinate_frame"] == 1
    return fields


def test_arducopter_velocity_setpoint_holds_the_altitude_with_vz() -> None:
    copter = ap.ArduCopter()
    f = _fields(copter.velocity_setpoint(np.array([1.5, -0.5]), -15.0, (-14.6, 0.0), 12, TARGET))
    assert f["type_mask"] == 3527 == sp.VELOCITY_ONLY
    assert (f["vx"], f["vy"]) == (1.5, -0.5) and f["vz"] == pytest.approx(-0.4)  # 0.4 m low: climb at 1/s
    assert f["x"] == f["y"] == f["z"] == 0.0 and f["afx"] == f["afy"] == f["afz"] == 0.0
    assert _fields(copter.velocity_setpoint(np.zeros(2), -15.0, (0.0, 0.0), 12, TARGET))["vz"] == -ap.ALT_SPEED_MAX
    assert _fields(copter.velocity_setpoint(np.zeros(2), -15.0, None, 12, TARGET))["vz"] == 0.0  # no state: level


def test_arducopter_acceleration_setpoint_is_led_by_the_lag_and_holds_the_altitude() -> None:
    copter = ap.ArduCopter(accel_lag_s=0.3)
    f = _fields(copter.acceleration_setpoint(np.array([0.2, 0.0]), -15.0, (-15.5, 0.25), 1000, TARGET))
    assert f["type_mask"] == 3135 == sp.ACCEL_ONLY
    # The first has no lead; az = 1 * (z_sp - z) - 2 * vz = 0.5 - 0.5 = 0 (moving toward the altitude).
    assert (f["afx"], f["afy"], f["afz"]) == pytest.approx((0.2, 0.0, 0.0))
    assert f["vx"] == f["vy"] == f["vz"] == 0.0 and f["x"] == f["y"] == f["z"] == 0.0
    # Then a = u + tau (u - u_prev) / dt: 0.4 + 0.3 * 0.2 / 0.1.
    f = _fields(copter.acceleration_setpoint(np.array([0.4, 0.0]), -15.0, (-15.0, 0.0), 1100, TARGET))
    assert f["afx"] == pytest.approx(1.0) and f["afz"] == pytest.approx(0.0)
    # After a gap the previous acceleration is stale: no lead.
    f = _fields(copter.acceleration_setpoint(np.array([0.1, 0.0]), -15.0, (-14.0, 0.0), 2100, TARGET))
    assert f["afx"] == pytest.approx(0.1) and f["afz"] == -ap.ALT_ACCEL_MAX  # 1 m low: the limit
    with pytest.raises(ValueError):
        copter.acceleration_setpoint(np.array([math.nan, 0.0]), -15.0, None, 2200, TARGET)


def test_arducopter_failsafe_parameters() -> None:
    copter = ap.ArduCopter()
    assert copter.failsafe_params(FailsafeConfig()) == {
        "GUID_TIMEOUT": 1.0,
        "MAV_GCS_SYSID": 245,
        "FS_GCS_ENABLE": 5,
        "FS_GCS_TIMEOUT": 5.0,
        "BATT_FS_CRT_ACT": 1,
        "FENCE_ACTION": 4,
    }
    other = FailsafeConfig(
        offboard_loss_timeout=2.5,
        link_loss_action="disabled",
        link_loss_timeout=8,
        low_battery_action="return",
        geofence_action="land",
    )
    assert copter.failsafe_params(other) == {
        "GUID_TIMEOUT": 2.5,
        "FS_GCS_ENABLE": 0,
        "FS_GCS_TIMEOUT": 8.0,
        "BATT_FS_CRT_ACT": 2,
        "FENCE_ACTION": 2,
    }  # no GCS failsafe: no need for it to know swarmctl's system id
    assert copter.failsafe_params(FailsafeConfig(link_loss_action="hold"))["FS_GCS_ENABLE"] == 7  # Brake or Land


def test_arducopter_parameters_travel_c_cast() -> None:
    copter = ap.ArduCopter()
    name, f = copter.param_set(TARGET, "FS_GCS_ENABLE", 5)
    assert name == "PARAM_SET" and (f["param_value"], f["param_type"]) == (5.0, 6)
    assert copter.param_set(TARGET, "GUID_TIMEOUT", 1.5)[1]["param_value"] == 1.5
    assert cmds.param_set(TARGET, "NAV_DLL_ACT", 3)[1]["param_value"] == struct.unpack("<f", struct.pack("<i", 3))[0]
    assert copter.param_from_wire(5.0, 2) == 5.0 and ap.PX4.param_from_wire(5.0, 2) != 5.0


class _Msg:
    def __init__(self, kind: str, **fields: Any) -> None:
        self._kind = kind
        self.__dict__.update(fields)

    def get_type(self) -> str:
        return self._kind


def test_telemetry_decodes_with_the_vehicles_autopilot() -> None:
    tel = VehicleTelemetry("vehicle 1", (245, 190), ap.ArduCopter())
    tel.ingest(
        [
            _Msg("HEARTBEAT", autopilot=3, type=2, custom_mode=4, base_mode=89 | 128, system_status=4),
            _Msg(
                "PARAM_VALUE", param_id="FS_GCS_ENABLE", param_value=5.0, param_type=2, param_count=30, param_index=20
            ),
        ],
        1.0,
    )
    assert tel.mode == "GUIDED" and tel.armed and tel.params["FS_GCS_ENABLE"] == 5.0
    px4 = VehicleTelemetry("vehicle 1", (245, 190))
    px4.ingest([_Msg("HEARTBEAT", autopilot=12, type=2, custom_mode=4, base_mode=1, system_status=3)], 1.0)
    assert px4.mode == "UNKNOWN(0x00000004)"  # the same number means something else to PX4


def test_preflight_checks_the_profiles_autopilot_and_leaves_arming_to_the_retries() -> None:
    tel = VehicleTelemetry("vehicle 1", (245, 190), ap.ArduCopter())
    present = 0x1 | 0x2 | 0x200000 | 0x10000000
    tel.ingest(
        [
            _Msg("HEARTBEAT", autopilot=3, type=2, custom_mode=4, base_mode=89, system_status=3),
            _Msg(
                "SYS_STATUS",
                onboard_control_sensors_present=present,
                onboard_control_sensors_enabled=present,
                onboard_control_sensors_health=present & ~0x10000000,
                voltage_battery=16200,
                battery_remaining=100,
            ),
            _Msg("LOCAL_POSITION_NED", time_boot_ms=1000, x=0.0, y=0.0, z=0.0, vx=0.0, vy=0.0, vz=0.0),
            _Msg("HOME_POSITION", latitude=473977420, longitude=85455940, altitude=488000, x=0.0, y=0.0, z=0.0),
            _Msg("EXTENDED_SYS_STATE", landed_state=1, vtol_state=0),
        ],
        1.0,
    )
    cfg = FlightConfig()
    assert preflight_problems(tel, cfg, ap.ArduCopter()) == []  # the pre-arm bit: arming is retried instead
    assert preflight_problems(tel, cfg) == [
        ("autopilot", "autopilot type 3, swarmctl fly needs PX4 (12)"),
        ("armable", "PX4 pre-arm check failing (mode GUIDED)"),
    ]


class _SlowArmer(ap.Px4):
    """PX4's encodings, but arming is refused until the estimator is ready (as ArduCopter's)."""

    arm_until_armable = True


def test_a_mixed_swarm_arms_the_others_after_the_slow_estimators() -> None:
    """An armed PX4 disarms itself after 10 s on the ground: it arms only once the vehicle that waits for its
    estimator (refused with FAILED for the first 4 s here) is armed; the refusals are retried every 1 s."""
    from swarmctl.link.mavlink_link import memory_link_pair
    from swarmctl.runtime.clock import ManualClock
    from swarmctl.runtime.flight import Flight, VehicleIO, stream_plan
    from tests.mavlink.test_flight_sequence import ScriptedPx4, StubFormation

    clock = ManualClock()
    pxs, vehicles = [], []
    for i, adapter in enumerate((ap.PX4, _SlowArmer())):
        swarm, vehicle = memory_link_pair(i + 1, wall_clock=clock.wall)
        pxs.append(ScriptedPx4(vehicle, i + 1, results={400: 4} if i else {}))
        tel = VehicleTelemetry(f"vehicle {i + 1}", (245, 190), adapter)
        vehicles.append(VehicleIO(i, swarm, tel, altitude_m=6.0, autopilot=adapter))
    flight = Flight(
        vehicles,
        clock,
        clock.now,
        StubFormation(vehicles, 3),
        threading.Event(),
        FlightConfig(streams_hz=stream_plan(10.0)[:2]),
    )
    gen = flight.run()
    for _ in range(600):
        clock.advance(0.1)
        if clock.now() >= 4.0:
            pxs[1].results = {}
        for p in pxs:
            p.tick()
        for v in vehicles:
            v.tel.ingest(v.link.drain(), clock.now())
        try:
            next(gen)
        except StopIteration:
            break
        for v in vehicles:
            v.link.send(v.outbox)
            v.outbox = []
    assert flight.error is None, flight.error
    arms = {e["vehicle"]: e for e in flight.events if e["event"] == "arm"}
    assert arms[2]["attempts"] >= 3 and arms[2]["t"] >= 4.0
    assert arms[1]["t"] >= arms[2]["t"] and "attempts" not in arms[1]
    assert pxs[1].commands().count(400) >= arms[2]["attempts"]
