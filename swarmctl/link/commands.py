"""Pure encoders of the commands the flight sequence sends (COMMAND_LONG specs) and PX4's mode encoding.

PX4 reports its flight mode in HEARTBEAT ``custom_mode = main << 16 | sub << 24`` and takes it in
DO_SET_MODE as (main, sub) with the CUSTOM_MODE_ENABLED flag (notes section 2).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from .base import MessageSpec, VehicleAddress

MAV_CMD_NAV_LAND = 21
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_MESSAGE = 512

COMMAND_NAMES = {
    MAV_CMD_NAV_LAND: "NAV_LAND",
    MAV_CMD_NAV_TAKEOFF: "NAV_TAKEOFF",
    MAV_CMD_DO_SET_MODE: "DO_SET_MODE",
    MAV_CMD_COMPONENT_ARM_DISARM: "COMPONENT_ARM_DISARM",
    MAV_CMD_SET_MESSAGE_INTERVAL: "SET_MESSAGE_INTERVAL",
    MAV_CMD_REQUEST_MESSAGE: "REQUEST_MESSAGE",
}

MAV_RESULT = {
    0: "ACCEPTED",
    1: "TEMPORARILY_REJECTED",
    2: "DENIED",
    3: "UNSUPPORTED",
    4: "FAILED",
    5: "IN_PROGRESS",
    6: "CANCELLED",
}
MAV_RESULT_ACCEPTED = 0
MAV_RESULT_IN_PROGRESS = 5

MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_SAFETY_ARMED = 128
FORCE_ARM_MAGIC = 21196
"""COMPONENT_ARM_DISARM param2 that forces the action (PX4: disarm in the air, arm without checks)."""

PX4_MODES: dict[str, tuple[int, int]] = {
    "MANUAL": (1, 0),
    "ALTCTL": (2, 0),
    "POSCTL": (3, 0),
    "READY": (4, 1),
    "TAKEOFF": (4, 2),
    "HOLD": (4, 3),
    "MISSION": (4, 4),
    "RTL": (4, 5),
    "LAND": (4, 6),
    "FOLLOW_TARGET": (4, 8),
    "PRECLAND": (4, 9),
    "ACRO": (5, 0),
    "OFFBOARD": (6, 0),
    "STABILIZED": (7, 0),
    "TERMINATION": (10, 0),
}
"""PX4 flight modes by name (MAVSDK's names; pymavlink calls HOLD "LOITER") -> (main, sub)."""
_BY_CUSTOM = {main << 16 | sub << 24: name for name, (main, sub) in PX4_MODES.items()}


def px4_mode_name(custom_mode: int) -> str:
    """Name of a PX4 HEARTBEAT ``custom_mode`` (``UNKNOWN(0x...)`` for others)."""
    return _BY_CUSTOM.get(int(custom_mode), f"UNKNOWN(0x{int(custom_mode):08x})")


@dataclass(frozen=True, slots=True)
class CommandRequest:
    """A MAV_CMD and its params (up to 7; missing ones are sent as 0).

    NaN appears only where MAVLink gives it a meaning, "the current value", in a yaw or a location field
    (PX4's NAV_TAKEOFF and NAV_LAND here: keep the heading, here); an unused field is 0, as MAVLink's
    command convention says. Real ArduCopter SITL dies of a floating-point exception on a NaN in a field it
    compares (SET_MESSAGE_INTERVAL param 3, COMPONENT_ARM_DISARM param 2); on hardware it refuses it."""

    command: int
    params: tuple[float, ...]

    @property
    def name(self) -> str:
        return COMMAND_NAMES.get(self.command, str(self.command))


def command_long(target: VehicleAddress, request: CommandRequest, confirmation: int = 0) -> MessageSpec:
    """COMMAND_LONG for ``request``; ``confirmation`` counts the retries."""
    p = tuple(float(x) for x in request.params) + (0.0,) * (7 - len(request.params))
    fields = {
        "target_system": target.sysid,
        "target_component": target.compid,
        "command": request.command,
        "confirmation": confirmation & 0xFF,
    }
    fields.update({f"param{k + 1}": p[k] for k in range(7)})
    return ("COMMAND_LONG", fields)


def arm() -> CommandRequest:
    """Arm (with the arming checks)."""
    return CommandRequest(MAV_CMD_COMPONENT_ARM_DISARM, (1.0, 0.0))


def disarm(force: bool = False) -> CommandRequest:
    """Disarm (``force``: also in the air, where the motors stop)."""
    return CommandRequest(MAV_CMD_COMPONENT_ARM_DISARM, (0.0, float(FORCE_ARM_MAGIC) if force else 0.0))


def takeoff(altitude_amsl_m: float) -> CommandRequest:
    """Take off here to ``altitude_amsl_m``, m (PX4: param 7 is AMSL): NaN yaw, latitude and longitude are
    MAVLink's "current" (0 would be a place: 0 N, 0 E)."""
    nan = math.nan
    return CommandRequest(MAV_CMD_NAV_TAKEOFF, (0.0, 0.0, 0.0, nan, nan, nan, float(altitude_amsl_m)))


def land() -> CommandRequest:
    """Land here, keeping the heading: NaN yaw and location, MAVLink's "current"."""
    return CommandRequest(MAV_CMD_NAV_LAND, (0.0, 0.0, 0.0, math.nan, math.nan, math.nan, math.nan))


def set_mode(mode: str) -> CommandRequest:
    """DO_SET_MODE to a PX4 mode by name (a key of PX4_MODES)."""
    main, sub = PX4_MODES[mode]
    return CommandRequest(
        MAV_CMD_DO_SET_MODE, (float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(main), float(sub))
    )


def set_message_interval(message_id: int, rate_hz: float) -> CommandRequest:
    """Stream ``message_id`` at ``rate_hz`` on this link (<= 0: off)."""
    interval = -1.0 if rate_hz <= 0 else round(1e6 / rate_hz)
    return CommandRequest(MAV_CMD_SET_MESSAGE_INTERVAL, (float(message_id), interval))


def request_message(message_id: int) -> CommandRequest:
    """Ask for one ``message_id`` now."""
    return CommandRequest(MAV_CMD_REQUEST_MESSAGE, (float(message_id),))


def gcs_heartbeat() -> MessageSpec:
    """This process's HEARTBEAT (a ground station: type GCS, autopilot INVALID)."""
    return (
        "HEARTBEAT",
        {
            "type": 6,
            "autopilot": 8,
            "base_mode": 0,
            "custom_mode": 0,
            "system_status": 4,
            "mavlink_version": 3,
        },
    )


def step_ack(target: VehicleAddress, step: int) -> MessageSpec:
    """SWARM_STEP_ACK: lockstep step ``step`` is done (sending any registers this client)."""
    return (
        "SWARM_STEP_ACK",
        {"step": int(step), "target_system": target.sysid, "target_component": target.compid},
    )


PARAM_TYPE_INT32 = 6
PARAM_TYPE_REAL32 = 9


def param_set(target: VehicleAddress, name: str, value: int | float, *, bytewise: bool = True) -> MessageSpec:
    """PARAM_SET of ``name`` (≤ 16 characters): an int is sent as INT32, bytewise in the float field (PX4's
    encoding; ``bytewise`` False: the value itself, C-cast, as ArduPilot takes it), a float as REAL32."""
    if isinstance(value, int) and not bytewise:
        wire, kind = float(value), PARAM_TYPE_INT32
    elif isinstance(value, int):
        wire, kind = struct.unpack("<f", struct.pack("<i", value))[0], PARAM_TYPE_INT32
    else:
        wire, kind = float(value), PARAM_TYPE_REAL32
    return (
        "PARAM_SET",
        {
            "target_system": target.sysid,
            "target_component": target.compid,
            "param_id": name.encode("ascii"),
            "param_value": wire,
            "param_type": kind,
        },
    )


def param_from_wire(value: float, param_type: int) -> float:
    """The value of a PARAM_VALUE: INT32 (and smaller integer types) decoded bytewise, floats as they are."""
    if param_type == PARAM_TYPE_REAL32:
        return float(value)
    return float(struct.unpack("<i", struct.pack("<f", value))[0])


__all__ = [
    "COMMAND_NAMES",
    "MAV_RESULT",
    "CommandRequest",
    "PX4_MODES",
    "arm",
    "command_long",
    "disarm",
    "gcs_heartbeat",
    "land",
    "param_from_wire",
    "param_set",
    "px4_mode_name",
    "request_message",
    "set_message_interval",
    "set_mode",
    "step_ack",
    "takeoff",
]
