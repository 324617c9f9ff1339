"""Pure encoders of offboard setpoints: SET_POSITION_TARGET_LOCAL_NED message specs (nothing is sent).

Frames: the mission's 2-D world frame maps onto each vehicle's local NED frame as x -> north,
y -> east (the agents only use differences, so the vehicles' different local origins do not
matter). Altitude is held by the z component: a position setpoint z = -altitude (m, NED down, from
the vehicle's home) on the autopilot's own position loop, whatever the horizontal setpoint kind. The
``*_only`` setpoints carry no position, for autopilots that take none with a velocity or an acceleration
(ArduCopter, :mod:`.autopilot`).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from .base import MessageSpec, VehicleAddress

MAV_FRAME_LOCAL_NED = 1

# POSITION_TARGET_TYPEMASK bits: a set bit tells the autopilot to ignore that field.
IGNORE_X, IGNORE_Y, IGNORE_Z = 1, 2, 4
IGNORE_VX, IGNORE_VY, IGNORE_VZ = 8, 16, 32
IGNORE_AX, IGNORE_AY, IGNORE_AZ = 64, 128, 256
FORCE_SETPOINT = 512
IGNORE_YAW, IGNORE_YAW_RATE = 1024, 2048

IGNORE_XY = IGNORE_X | IGNORE_Y
IGNORE_VELOCITY = IGNORE_VX | IGNORE_VY | IGNORE_VZ
IGNORE_ACCEL = IGNORE_AX | IGNORE_AY | IGNORE_AZ
KEEP_HEADING = IGNORE_YAW | IGNORE_YAW_RATE

ACCEL_XY_HOLD_Z = IGNORE_XY | IGNORE_VELOCITY | IGNORE_AZ | KEEP_HEADING
"""3387: north/east acceleration, z position; position x/y and velocity ignored, heading kept."""
VELOCITY_XY_HOLD_Z = IGNORE_XY | IGNORE_ACCEL | KEEP_HEADING
"""3523: north/east velocity, z position with vz = 0 as feed-forward (MAVSDK's 3527 plus the z position)."""
VELOCITY_ACCEL_XY_HOLD_Z = IGNORE_XY | IGNORE_AZ | KEEP_HEADING
"""3331: north/east velocity with an acceleration feed-forward, z position with vz = 0 as feed-forward."""
POSITION_HOLD = IGNORE_VELOCITY | IGNORE_ACCEL | KEEP_HEADING
"""3576: a full position setpoint (streamed before Offboard and while waiting)."""
VELOCITY_ONLY = IGNORE_X | IGNORE_Y | IGNORE_Z | IGNORE_ACCEL | KEEP_HEADING
"""3527: a velocity, nothing else (ArduCopter's GUIDED velocity target; MAVSDK's set_velocity_ned)."""
ACCEL_ONLY = IGNORE_X | IGNORE_Y | IGNORE_Z | IGNORE_VELOCITY | KEEP_HEADING
"""3135: an acceleration, nothing else (ArduCopter integrates it into its velocity target)."""


def _spec(
    target: VehicleAddress,
    time_boot_ms: int,
    mask: int,
    pos: tuple[float, float, float],
    vel: tuple[float, float, float],
    acc: tuple[float, float, float],
) -> MessageSpec:
    return (
        "SET_POSITION_TARGET_LOCAL_NED",
        {
            "time_boot_ms": int(time_boot_ms) & 0xFFFFFFFF,
            "target_system": target.sysid,
            "target_component": target.compid,
            "coordinate_frame": MAV_FRAME_LOCAL_NED,
            "type_mask": mask,
            "x": pos[0],
            "y": pos[1],
            "z": pos[2],
            "vx": vel[0],
            "vy": vel[1],
            "vz": vel[2],
            "afx": acc[0],
            "afy": acc[1],
            "afz": acc[2],
            "yaw": 0.0,
            "yaw_rate": 0.0,
        },
    )


def _finite(values: NDArray[np.float64] | tuple[float, ...], what: str) -> tuple[float, ...]:
    out = tuple(values.tolist() if isinstance(values, np.ndarray) else map(float, values))
    if not all(map(math.isfinite, out)):
        raise ValueError(f"{what} setpoint must be finite, got {out}")
    return out


def acceleration_setpoint(
    accel_xy: NDArray[np.float64], z_down_m: float, time_boot_ms: int, target: VehicleAddress
) -> MessageSpec:
    """Horizontal acceleration (2,) world x/y = north/east, m/s^2, holding z = ``z_down_m`` (NED, m)."""
    an, ae = _finite(accel_xy, "acceleration")
    (z,) = _finite((z_down_m,), "altitude")
    return _spec(target, time_boot_ms, ACCEL_XY_HOLD_Z, (0.0, 0.0, z), (0.0, 0.0, 0.0), (an, ae, 0.0))


def velocity_accel_setpoint(
    velocity_xy: tuple[float, float], accel_xy: tuple[float, float], z_down_m: float, time_boot_ms: int,
    target: VehicleAddress
) -> MessageSpec:
    """Horizontal velocity (2,) m/s with the acceleration (2,) m/s^2 as feed-forward, world x/y = north/east,
    holding z = ``z_down_m`` (NED, m): :data:`VELOCITY_ACCEL_XY_HOLD_Z`."""
    vn, ve = _finite(velocity_xy, "velocity")
    an, ae = _finite(accel_xy, "acceleration")
    (z,) = _finite((z_down_m,), "altitude")
    return _spec(target, time_boot_ms, VELOCITY_ACCEL_XY_HOLD_Z, (0.0, 0.0, z), (vn, ve, 0.0), (an, ae, 0.0))


def velocity_setpoint(
    velocity_xy: NDArray[np.float64], z_down_m: float, time_boot_ms: int, target: VehicleAddress
) -> MessageSpec:
    """Horizontal velocity (2,) world x/y = north/east, m/s, holding z = ``z_down_m`` (NED, m)."""
    vn, ve = _finite(velocity_xy, "velocity")
    (z,) = _finite((z_down_m,), "altitude")
    return _spec(target, time_boot_ms, VELOCITY_XY_HOLD_Z, (0.0, 0.0, z), (vn, ve, 0.0), (0.0, 0.0, 0.0))


def position_setpoint(
    ned_m: NDArray[np.float64] | tuple[float, float, float], time_boot_ms: int, target: VehicleAddress
) -> MessageSpec:
    """Hold the local NED position (3,), m."""
    n, e, d = _finite(tuple(ned_m), "position")
    return _spec(target, time_boot_ms, POSITION_HOLD, (n, e, d), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))


def velocity_only_setpoint(
    velocity_ned: tuple[float, float, float], time_boot_ms: int, target: VehicleAddress
) -> MessageSpec:
    """A NED velocity (3,) m/s alone (:data:`VELOCITY_ONLY`); the altitude is the caller's to hold."""
    v = _finite(velocity_ned, "velocity")
    return _spec(target, time_boot_ms, VELOCITY_ONLY, (0.0, 0.0, 0.0), (v[0], v[1], v[2]), (0.0, 0.0, 0.0))


def acceleration_only_setpoint(
    accel_ned: tuple[float, float, float], time_boot_ms: int, target: VehicleAddress
) -> MessageSpec:
    """A NED acceleration (3,) m/s^2 alone (:data:`ACCEL_ONLY`); the altitude is the caller's to hold."""
    a = _finite(accel_ned, "acceleration")
    return _spec(target, time_boot_ms, ACCEL_ONLY, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (a[0], a[1], a[2]))
