"""Decoders and the telemetry dispatch table: pymavlink messages in, measurement records out."""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np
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


def test_statustext_chunks_are_joined_and_padding_stripped(d: Any) -> None:
    """PX4 sends texts over 50 characters in chunks of one id, and appends a tab to every text: the reason
    a refusal gives must read whole (an arming refusal once read "(t\t)")."""
    tel = VehicleTelemetry("v1", OWN)
    text = "Arming denied: Resolve system health failures first\t"  # 52 characters
    tel.ingest([d.MAVLink_statustext_message(4, text[:50].encode(), 7, 0),
                d.MAVLink_statustext_message(4, text[50:].encode(), 7, 1),
                d.MAVLink_statustext_message(2, b"Failsafe activated\t", 0, 0)], 1.0)
    assert [(t.severity, t.text) for _, t in tel.statustexts] == [
        (4, "Arming denied: Resolve system health failures first"), (2, "Failsafe activated")]
    joiner = dec.StatusTextJoiner()
    assert joiner.add(6, "x" * 50, 3, 0) == []
    # chunk 1 of id 3 was lost: what came of it is given out, then the new text
    assert [t.text for t in joiner.add(6, "next", 4, 0)] == ["x" * 50, "next"]


def test_home_position_keeps_its_local_position(d: Any) -> None:
    """ArduCopter's local frame stays on the EKF origin while its home moves to each arming place: the
    origin, home less its local position, is what the positions hang on."""
    home = dec.decode_home_position(
        d.MAVLink_home_position_message(473977420, 85455940, 488000, 3.0, -4.0, 0.5, [1, 0, 0, 0], 0, 0, 0))
    assert home.local_ned == (3.0, -4.0, 0.5)
    n, e = home.origin_offset_m(47.397742, 8.545594)
    n0, e0 = dec.local_offset_m(47.397742, 8.545594, 47.397742, 8.545594)
    assert (n, e) == pytest.approx((n0 - 3.0, e0 + 4.0))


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


def _obstacle(d: Any, t_us: int, distances: list[int], **kw: Any) -> Any:
    """OBSTACLE_DISTANCE as the emulator sends it (north-aligned, 72 x 5 deg, 0..1.1 m) unless overridden."""
    f = dict(sensor_type=0, increment=5, min_distance=0, max_distance=110, increment_f=5.0, angle_offset=0.0,
             frame=1)
    f.update(kw)
    return d.MAVLink_obstacle_distance_message(t_us, f["sensor_type"], distances, f["increment"], f["min_distance"],
                                               f["max_distance"], f["increment_f"], f["angle_offset"], f["frame"])


def test_obstacle_distance_round_trip_gives_north_east_vectors(d: Any, mav: Any) -> None:
    dist = [111] * 72  # max_distance + 1: nothing
    dist[0], dist[18], dist[45], dist[71] = 100, 50, 42, 0  # north 1 m, east 0.5 m, south-west, touching
    dist[30] = 0xFFFF  # unknown
    wire = _obstacle(d, 1_200_000, dist).pack(mav)
    msg = mav.parse_buffer(wire)[0]  # through the bytes: the 72 uint16 and the extensions survive
    s = dec.decode_obstacle_distance(msg)
    assert s is not None and s.t_us == 1_200_000 and s.max_range_m == pytest.approx(1.1)
    assert s.points.shape == (72, 2) and not s.points.flags.writeable
    seen = np.flatnonzero(np.isfinite(s.points[:, 0]))
    assert list(seen) == [0, 18, 45, 71]
    np.testing.assert_allclose(s.points[0], [1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(s.points[18], [0.0, 0.5], atol=1e-12)  # 90 deg clockwise from north: east
    np.testing.assert_allclose(s.points[45], [-0.42 * math.sqrt(0.5)] * 2, atol=1e-12)
    np.testing.assert_array_equal(s.points[71], [0.0, 0.0])
    # A sender without the extensions (GLOBAL frame, integer increment) and one counting anticlockwise
    # from east in 10 deg elements.
    s = dec.decode_obstacle_distance(_obstacle(d, 0, [90] + [111] * 71, increment_f=0.0, frame=0, increment=5))
    assert s is not None
    np.testing.assert_allclose(s.points[0], [0.9, 0.0], atol=1e-12)
    dist = [111] * 72
    dist[9] = 100  # 90 - 90 deg: north
    s = dec.decode_obstacle_distance(_obstacle(d, 0, dist, increment_f=-10.0, angle_offset=90.0))
    assert s is not None
    np.testing.assert_allclose(s.points[9], [1.0, 0.0], atol=1e-12)


def test_obstacle_distance_rejects_body_frames_and_impossible_content(d: Any, mav: Any) -> None:
    ok = [111] * 72
    bad = {
        "body frame (needs the attitude)": _obstacle(d, 0, ok, frame=12),
        "NaN increment": _obstacle(d, 0, ok, increment_f=math.nan),
        "infinite increment": _obstacle(d, 0, ok, increment_f=math.inf),
        "no increment at all": _obstacle(d, 0, ok, increment=0, increment_f=0.0),
        "over a full turn": _obstacle(d, 0, ok, increment_f=400.0),
        "NaN offset": _obstacle(d, 0, ok, angle_offset=math.nan),
        "huge offset": _obstacle(d, 0, ok, angle_offset=1e9),
        "max_distance 0": _obstacle(d, 0, [0xFFFF] * 72, max_distance=0),
        "min above max": _obstacle(d, 0, ok, min_distance=200),
        "a distance neither in range, nothing nor unknown": _obstacle(d, 0, [500] + [111] * 71),
    }
    for name, msg in bad.items():
        assert dec.decode_obstacle_distance(mav.parse_buffer(msg.pack(mav))[0]) is None, name
    tel = VehicleTelemetry("v1", OWN)
    tel.ingest(list(bad.values()), wall_s=0.0)
    assert tel.rejected == {"OBSTACLE_DISTANCE": len(bad)} and not tel.proximity


def test_proximity_is_used_only_within_one_period(d: Any) -> None:
    tel = VehicleTelemetry("v1", OWN)
    first, second = [111] * 72, [111] * 72
    first[0], second[36] = 80, 30
    tel.ingest([_obstacle(d, 100_000, first), _obstacle(d, 200_000, second)], wall_s=0.0)
    got = tel.proximity_at(150_000, 100_000)
    assert got is not None and np.nanmax(got[:, 0]) == pytest.approx(0.8)
    got = tel.proximity_at(200_000, 100_000)
    assert got is not None and list(np.flatnonzero(np.isfinite(got[:, 0]))) == [36]
    np.testing.assert_allclose(got[36], [-0.3, 0.0], atol=1e-12)  # south
    assert tel.proximity_at(300_000, 100_000) is None  # 0.1 s old: not younger than one period
    assert tel.proximity_at(50_000, 100_000) is None  # from the future of that epoch
    nothing = tel.proximity_at(250_000, 100_000)
    assert nothing is not None  # a reading that sees nothing is not a missing reading
    tel.ingest([_obstacle(d, 300_000, [111] * 72)], wall_s=0.0)
    nothing = tel.proximity_at(300_000, 100_000)
    assert nothing is not None and np.isnan(nothing).all()
