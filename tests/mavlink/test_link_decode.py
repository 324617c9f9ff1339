"""Decoders and the telemetry dispatch table: pymavlink messages in, measurement records out."""

from __future__ import annotations

import logging
import math
from typing import Any

import pytest

from swarmctl.link import decode as dec
from swarmctl.link.telemetry import VehicleTelemetry

OWN = (245, 190)


def _lpn(d: Any, t_ms: int, x: float, vx: float = 0.0) -> Any:
    return d.MAVLink_local_position_ned_message(t_ms, x, 2.0 * x, -15.0, vx, 2.0 * vx, 0.0)


def test_heartbeat_mode_and_armed(d: Any) -> None:
    hb = dec.decode_heartbeat(d.MAVLink_heartbeat_message(2, 12, 145, 0x00060000, 4, 3))
    assert (hb.mode, hb.armed, hb.autopilot, hb.vehicle_type, hb.system_status) == (
        "OFFBOARD",
        True,
        12,
        2,
        4,
    )
    hb = dec.decode_heartbeat(d.MAVLink_heartbeat_message(2, 12, 29, 0x03040000, 3, 3))
    assert (hb.mode, hb.armed) == ("HOLD", False)


def test_positions_from_local_position_and_odometry(d: Any) -> None:
    s = dec.decode_local_position(_lpn(d, 1500, 1.0, 0.5))
    assert (
        s.t_us == 1_500_000
        and s.ned == pytest.approx((1.0, 2.0, -15.0))
        and s.vel == pytest.approx((0.5, 1.0, 0))
    )
    nan = [math.nan] * 21
    yaw90 = [math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)]  # heading east
    body = d.MAVLink_odometry_message(
        7, 1, 12, 1.0, 2.0, -3.0, yaw90, 1.0, 0.0, 0.0, 0, 0, 0, nan, nan, 0, 8, 100
    )
    s = dec.decode_odometry(body)
    assert s is not None and s.t_us == 7 and s.ned == pytest.approx((1.0, 2.0, -3.0))
    assert s.vel == pytest.approx((0.0, 1.0, 0.0), abs=1e-6)  # forward (body x) is east
    ned_vel = d.MAVLink_odometry_message(7, 1, 1, 0, 0, 0, yaw90, 1.0, 0.0, 0.0, 0, 0, 0, nan, nan, 0, 8, 100)
    assert dec.decode_odometry(ned_vel).vel == pytest.approx((1.0, 0.0, 0.0))  # type: ignore[union-attr]
    other_frame = d.MAVLink_odometry_message(7, 8, 1, 0, 0, 0, yaw90, 0, 0, 0, 0, 0, 0, nan, nan, 0, 8, 100)
    assert dec.decode_odometry(other_frame) is None


def test_swarm_sensor_messages(d: Any) -> None:
    r = dec.decode_uwb_range(d.MAVLink_uwb_range_message(200_000, 4, 3, 4.5, 0.01, 127, 1))
    assert (r.t_us, r.peer_sysid, r.range_m, r.valid) == (200_000, 4, 4.5, True)
    assert not dec.decode_uwb_range(d.MAVLink_uwb_range_message(0, 4, 3, 4.5, 0.01, 127, 0)).valid
    assert not dec.decode_uwb_range(d.MAVLink_uwb_range_message(0, 4, 3, math.nan, 0.01, 127, 1)).valid
    t = dec.decode_target_detection(d.MAVLink_target_detection_message(300_000, -1.0, 2.0, 15.0, 0.01, 1))
    assert t.t_us == 300_000 and t.ned == pytest.approx((-1.0, 2.0, 15.0)) and t.valid
    assert not dec.decode_target_detection(d.MAVLink_target_detection_message(0, 1, 1, 1, 0.01, 0)).valid


def test_status_messages(d: Any) -> None:
    st = dec.decode_sys_status(d.MAVLink_sys_status_message(3, 3, 1, 200, 16200, -1, 87, 0, 0, 0, 0, 0, 0))
    assert (st.voltage_v, st.remaining_pct, st.health) == (16.2, 87, 1)
    assert math.isnan(
        dec.decode_sys_status(
            d.MAVLink_sys_status_message(0, 0, 0, 0, 0xFFFF, -1, -1, 0, 0, 0, 0, 0, 0)
        ).voltage_v
    )
    home = dec.decode_home_position(
        d.MAVLink_home_position_message(473977420, 85455940, 488000, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0)
    )
    assert home.alt_amsl_m == pytest.approx(488.0) and home.lat_deg == pytest.approx(47.397742)
    volts = [16200] + [65535] * 9
    bat = dec.decode_battery_status(d.MAVLink_battery_status_message(0, 1, 1, 0, volts, -1, -1, -1, 55))
    assert (bat.remaining_pct, bat.voltage_v) == (55, 16.2)
    text = dec.decode_statustext(d.MAVLink_statustext_message(2, b"Failsafe: offboard signal lost"))
    assert (text.severity, text.text) == (2, "Failsafe: offboard signal lost")
    ack = dec.decode_command_ack(d.MAVLink_command_ack_message(400, 1, 0, 0, 245, 190))
    assert (ack.command, ack.result, ack.target_system) == (400, 1, 245)
    step = dec.decode_swarm_step(d.MAVLink_swarm_step_message(12, 1_200_000))
    assert (step.step, step.t_us) == (12, 1_200_000)


def test_positions_are_interpolated_at_the_epoch_and_extrapolated_briefly(d: Any) -> None:
    tel = VehicleTelemetry("v1", OWN)
    tel.ingest([_lpn(d, 100, 1.0, 2.0), _lpn(d, 200, 1.2, 2.0)], wall_s=1.0)
    assert tel.position_at(200_000).ned[0] == pytest.approx(1.2)  # type: ignore[union-attr]
    assert tel.position_at(150_000).ned[0] == pytest.approx(1.1)  # type: ignore[union-attr]
    assert tel.position_at(260_000).ned[0] == pytest.approx(1.2 + 0.06 * 2.0)  # type: ignore[union-attr]
    assert tel.position_at(500_000) is None and tel.position_at(50_000) is None
    tel.ingest([_lpn(d, 200, 9.0)], wall_s=1.1)  # the same instant again (ODOMETRY + LPN): kept once
    assert len(tel.positions) == 2
    tel.ingest([_lpn(d, 10, 5.0)], wall_s=1.2)  # the clock went back: the autopilot rebooted
    assert [s.t_us for s in tel.positions] == [10_000]


def test_ranges_and_detections_are_used_only_within_one_period(d: Any) -> None:
    tel = VehicleTelemetry("v1", OWN)
    tel.ingest(
        [
            d.MAVLink_uwb_range_message(100_000, 2, 1, 3.0, 0.01, 127, 1),
            d.MAVLink_uwb_range_message(200_000, 2, 1, 3.5, 0.01, 127, 1),
            d.MAVLink_uwb_range_message(200_000, 4, 3, 5.0, 0.01, 127, 1),
            d.MAVLink_target_detection_message(100_000, 1.0, 0.0, 15.0, 0.01, 1),
        ],
        wall_s=0.0,
    )
    got = tel.ranges_at(200_000, 100_000)
    assert {p: r.range_m for p, r in got.items()} == {2: 3.5, 4: 5.0}
    assert {p: r.range_m for p, r in tel.ranges_at(150_000, 100_000).items()} == {2: 3.0}
    assert tel.detection_at(150_000, 100_000) is not None
    assert tel.detection_at(200_000, 100_000) is None  # 0.1 s old: not younger than one period
    assert tel.detection_at(50_000, 100_000) is None  # from the future of that epoch


def test_acks_addressed_elsewhere_are_not_ours_and_unknown_types_are_reported_once(
    d: Any, caplog: pytest.LogCaptureFixture
) -> None:
    tel = VehicleTelemetry("vehicle 7", OWN)
    caplog.set_level(logging.INFO, logger="swarmctl.link.telemetry")
    tel.ingest(
        [
            d.MAVLink_command_ack_message(22, 0, 0, 0, 245, 190),
            d.MAVLink_command_ack_message(22, 0, 0, 0, 250, 1),
            d.MAVLink_command_ack_message(400, 4, 0, 0, 0, 0),
        ],
        wall_s=0.0,
    )
    assert [a.command for a in tel.acks] == [22, 400]
    assert tel.take_ack(400).result == 4 and tel.take_ack(400) is None  # type: ignore[union-attr]
    wind = d.MAVLink_wind_cov_message(0, 1, 1, 1, 1, 1, 1, 1, 1)
    tel.ingest([wind, wind, d.MAVLink_attitude_message(0, 0, 0, 0, 0, 0, 0)], wall_s=0.0)
    assert [r.getMessage() for r in caplog.records].count("vehicle 7: ignoring WIND_COV messages") == 1
    assert tel.counts["WIND_COV"] == 2 and tel.counts["ATTITUDE"] == 1


def test_a_broken_message_is_logged_and_the_rest_still_arrive(
    d: Any, caplog: pytest.LogCaptureFixture
) -> None:
    tel = VehicleTelemetry("v1", OWN)
    broken = d.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3)
    broken.custom_mode = "not a number"
    tel.ingest([broken, d.MAVLink_extended_sys_state_message(0, 2)], wall_s=3.0)
    assert tel.landed_state == "IN_AIR" and tel.heartbeat is None and tel.last_wall == 3.0
    assert any("cannot handle HEARTBEAT" in r.getMessage() for r in caplog.records)


def test_clock_offset_is_the_least_delay_seen(d: Any) -> None:
    tel = VehicleTelemetry("v1", OWN)
    tel.ingest([_lpn(d, 1000, 0.0)], wall_s=101.002)
    tel.ingest([_lpn(d, 1100, 0.0)], wall_s=101.101)
    assert tel.clock_offset_us == pytest.approx(100.001e6)
