"""The pure encoders (setpoints, commands) and the datagram framing, against pymavlink itself."""

from __future__ import annotations

import math
import struct
from typing import Any

import numpy as np
import pytest

from swarmctl.link import commands as cmds
from swarmctl.link import setpoints as sp
from swarmctl.link.base import VehicleAddress
from swarmctl.link.frames import FrameCodec
from swarmctl.link.url import parse_url

V2 = VehicleAddress(2)


# ---------------------------------------------------------------------------- setpoints


def test_type_masks_are_the_documented_numbers() -> None:
    assert sp.ACCEL_XY_HOLD_Z == 3387 == 0x0D3B
    assert sp.VELOCITY_XY_HOLD_Z == 3523 == 0x0DC3
    assert sp.POSITION_HOLD == 3576
    # MAVSDK's "velocity, yaw ignored" mask is 3527; ours is the same with the z position in use.
    assert sp.VELOCITY_XY_HOLD_Z | sp.IGNORE_Z == 3527


def test_acceleration_setpoint_maps_world_xy_to_north_east_and_holds_z() -> None:
    name, f = sp.acceleration_setpoint(np.array([0.3, -0.7]), -15.0, 12345, V2)
    assert name == "SET_POSITION_TARGET_LOCAL_NED"
    assert (f["target_system"], f["target_component"], f["coordinate_frame"]) == (2, 1, 1)
    assert (f["afx"], f["afy"], f["afz"]) == (0.3, -0.7, 0.0)
    assert f["z"] == -15.0 and f["time_boot_ms"] == 12345
    mask = f["type_mask"]
    # x, y and every velocity ignored; z position and the horizontal accelerations used; heading kept.
    assert (
        mask & (sp.IGNORE_X | sp.IGNORE_Y | sp.IGNORE_VX | sp.IGNORE_VY | sp.IGNORE_VZ | sp.IGNORE_AZ)
        == sp.IGNORE_X | sp.IGNORE_Y | sp.IGNORE_VX | sp.IGNORE_VY | sp.IGNORE_VZ | sp.IGNORE_AZ
    )
    assert not mask & (sp.IGNORE_Z | sp.IGNORE_AX | sp.IGNORE_AY | sp.FORCE_SETPOINT)
    assert mask & sp.IGNORE_YAW and mask & sp.IGNORE_YAW_RATE


def test_velocity_setpoint_uses_vx_vy_and_the_z_position() -> None:
    _, f = sp.velocity_setpoint(np.array([1.5, 2.5]), -8.0, 0, V2)
    assert (f["vx"], f["vy"], f["vz"], f["z"]) == (1.5, 2.5, 0.0, -8.0)
    assert not f["type_mask"] & (sp.IGNORE_VX | sp.IGNORE_VY | sp.IGNORE_VZ | sp.IGNORE_Z)
    assert f["type_mask"] & sp.IGNORE_ACCEL == sp.IGNORE_ACCEL


@pytest.mark.parametrize("bad", [np.array([math.nan, 0.0]), np.array([0.0, math.inf])])
def test_non_finite_setpoints_are_refused_before_they_reach_a_vehicle(bad: np.ndarray) -> None:
    with pytest.raises(ValueError, match="acceleration setpoint must be finite"):
        sp.acceleration_setpoint(bad, -10.0, 0, V2)
    with pytest.raises(ValueError, match="altitude setpoint must be finite"):
        sp.velocity_setpoint(np.zeros(2), math.nan, 0, V2)


def test_time_boot_ms_wraps_like_the_uint32_field() -> None:
    _, f = sp.position_setpoint((1.0, 2.0, -3.0), (1 << 32) + 7, V2)
    assert f["time_boot_ms"] == 7 and f["type_mask"] == sp.POSITION_HOLD


# ---------------------------------------------------------------------------- commands


def test_command_long_fills_unset_params_with_zero_and_counts_confirmations() -> None:
    name, f = cmds.command_long(VehicleAddress(4), cmds.takeoff(503.0), confirmation=2)
    assert name == "COMMAND_LONG" and f["command"] == 22 and f["confirmation"] == 2
    # NaN only where MAVLink means "current" (yaw, latitude, longitude); the unused pitch is 0
    assert f["param7"] == 503.0 and f["param1"] == 0.0 and math.isnan(f["param5"]) and math.isnan(f["param4"])
    assert (f["target_system"], f["target_component"]) == (4, 1)


def test_no_nan_in_unused_command_fields() -> None:
    """Real ArduCopter SITL dies (floating-point exception) on a NaN in SET_MESSAGE_INTERVAL's param 3 or in
    COMPONENT_ARM_DISARM's param 2: every field a command does not use goes out as 0."""
    from swarmctl.link.autopilot import ARDUCOPTER

    requests = [cmds.set_message_interval(32, 10.0), cmds.request_message(242), cmds.arm(), cmds.disarm(),
                ARDUCOPTER.set_mode("GUIDED"), ARDUCOPTER.takeoff(584.0, 15.0), ARDUCOPTER.land()]
    for req in requests:
        _, f = cmds.command_long(VehicleAddress(1), req)
        params = [f[f"param{k}"] for k in range(1, 8)]
        assert all(math.isfinite(p) for p in params), (req.name, params)


def test_px4_modes_round_trip_through_custom_mode() -> None:
    for mode, (main, sub) in cmds.PX4_MODES.items():
        assert cmds.px4_mode_name(main << 16 | sub << 24) == mode
        req = cmds.set_mode(mode)
        assert req.command == 176 and req.params == (1.0, float(main), float(sub))
    assert cmds.px4_mode_name(0x00060000) == "OFFBOARD" and cmds.px4_mode_name(0x03040000) == "HOLD"
    assert cmds.px4_mode_name(0x0B040000).startswith("UNKNOWN")


def test_message_intervals_in_microseconds_and_off() -> None:
    assert cmds.set_message_interval(32, 10.0).params == (32.0, 100000)
    assert cmds.set_message_interval(33, 0.0).params == (33.0, -1.0)
    assert cmds.disarm(force=True).params == (0.0, 21196.0) and cmds.arm().params == (1.0, 0.0)
    assert cmds.land().command == 21 and math.isnan(cmds.land().params[3])


# ---------------------------------------------------------------------------- framing


def _specs() -> list[tuple[str, dict[str, Any]]]:
    nan = math.nan
    return [
        sp.acceleration_setpoint(np.array([0.25, -1.5]), -15.0, 4321, V2),
        sp.velocity_setpoint(np.array([3.0, 0.0]), -2.5, 99, V2),
        cmds.command_long(V2, cmds.takeoff(488.0 + 15.0), 1),
        cmds.step_ack(V2, 70000),
        cmds.gcs_heartbeat(),
        (
            "UWB_RANGE",
            {
                "time_usec": 12_300_000,
                "peer_sysid": 4,
                "peer_node_id": 3,
                "range": 4.25,
                "range_std": 0.01,
                "rssi": 127,
                "flags": 1,
            },
        ),
        (
            "STATUSTEXT",
            {"severity": 2, "text": "Failsafe: offboard signal lost, Hold", "id": 0, "chunk_seq": 0},
        ),
        (
            "ODOMETRY",
            {
                "time_usec": 5,
                "frame_id": 1,
                "child_frame_id": 1,
                "x": 1.0,
                "y": 2.0,
                "z": -3.0,
                "q": [1.0, 0.0, 0.0, 0.0],
                "vx": 0.5,
                "vy": 0.0,
                "vz": 0.0,
                "rollspeed": 0.0,
                "pitchspeed": 0.0,
                "yawspeed": 0.1,
                "pose_covariance": [nan] * 21,
                "velocity_covariance": [0.25] * 21,
                "reset_counter": 0,
                "estimator_type": 8,
                "quality": 100,
            },
        ),
        (
            "HEARTBEAT",
            {
                "type": 0,
                "autopilot": 0,
                "base_mode": 0,
                "custom_mode": 0,
                "system_status": 0,
                "mavlink_version": 0,
            },
        ),  # an all-zero payload: MAVLink 2 keeps one byte
    ]


def test_encoder_writes_exactly_the_packets_pymavlink_writes(d: Any) -> None:
    ours = FrameCodec(d, 245, 190)
    theirs = d.MAVLink(None, srcSystem=245, srcComponent=190)
    for name, fields in _specs():
        packet = ours.encode(name, fields)
        raw = {k: v.encode() if isinstance(v, str) else v for k, v in fields.items()}  # pymavlink takes bytes
        msg = getattr(d, f"MAVLink_{name.lower()}_message")(**raw)
        expected = msg.pack(theirs)
        theirs.seq = (theirs.seq + 1) % 256
        assert packet == expected, name


def test_datagram_split_decodes_like_pymavlink(d: Any) -> None:
    sender = FrameCodec(d, 7, 1)
    datagram = b"".join(sender.encode(name, fields) for name, fields in _specs())
    frames = FrameCodec(d, 245, 190).split(datagram)
    parsed = d.MAVLink(None).parse_buffer(datagram)
    assert frames is not None and len(frames) == len(parsed) == len(_specs())
    for ours, theirs in zip(frames, parsed, strict=True):
        assert (
            ours.get_type() == theirs.get_type()
            and ours.get_srcSystem() == 7
            and ours.get_srcComponent() == 1
        )
        assert ours.get_seq() == theirs.get_seq() and bytes(ours.get_msgbuf()) == bytes(theirs.get_msgbuf())
        for field in theirs.get_fieldnames():
            a, b = getattr(ours, field), getattr(theirs, field)
            if isinstance(b, list):
                a, b = list(a), b
            if isinstance(b, bytes):
                b = b.decode()
            assert a == pytest.approx(b, nan_ok=True), (theirs.get_type(), field)


def test_packets_the_fast_path_cannot_vouch_for_fall_back_to_the_scanner(d: Any) -> None:
    codec = FrameCodec(d, 245, 190)
    good = FrameCodec(d, 1, 1).encode(*cmds.step_ack(V2, 5))
    assert codec.split(good) is not None
    bad_crc = good[:-1] + bytes(((good[-1] + 1) & 0xFF,))
    signed = good[:2] + b"\x01" + good[3:]
    unknown_id = good[:7] + struct.pack("<I", 58999)[:3] + good[10:]
    v1 = d.MAVLink(None, srcSystem=1, srcComponent=1)
    v1_packet = d.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3).pack(v1, force_mavlink1=True)
    for data in (bad_crc, signed, unknown_id, v1_packet, good[:-3], good + b"\xfd"):
        assert codec.split(data) is None


# ---------------------------------------------------------------------------- URLs


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("udpin:127.0.0.1:14540", "udpin:127.0.0.1:14540"),
        ("udpin://0.0.0.0:14541", "udpin:0.0.0.0:14541"),
        ("udp://:14540", "udpin:0.0.0.0:14540"),
        ("udpout:10.0.0.2:14550", "udpout:10.0.0.2:14550"),
        ("tcp:localhost:5760", "tcp:localhost:5760"),
        ("serial:/dev/ttyUSB0:921600", "serial:/dev/ttyUSB0:921600"),
        ("/dev/ttyACM0", "serial:/dev/ttyACM0:57600"),
        ("serial:///dev/ttyACM0:57600", "serial:/dev/ttyACM0:57600"),
    ],
)
def test_link_urls(text: str, expected: str) -> None:
    assert str(parse_url(text)) == expected


@pytest.mark.parametrize(
    ("text", "why"),
    [
        ("http://x:1", "unknown link URL"),
        ("udpin:127.0.0.1", "must be udpin:HOST:PORT"),
        ("udpout::14540", "must be udpout:HOST:PORT"),
        ("tcp:h:99999", "port out of range"),
        ("udpin:h:abc", "port must be a number"),
        ("serial:", "names no device"),
    ],
)
def test_bad_link_urls(text: str, why: str) -> None:
    with pytest.raises(ValueError, match=why):
        parse_url(text)
