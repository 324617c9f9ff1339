"""Pure decoders: pymavlink messages -> small measurement and state records.

The samples that arrive every step are NamedTuples (immutable, and about four times cheaper to
build than frozen dataclasses). Times are the vehicle's clock in integer microseconds
(``time_boot_ms`` / ``time_usec``; integers so that samples of one instant compare equal); positions
and velocities are the vehicle's local NED frame (m, m/s), origin at its home.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from .commands import MAV_MODE_FLAG_SAFETY_ARMED, px4_mode_name

Vec3 = tuple[float, float, float]

MAV_FRAME_GLOBAL = 0
MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_BODY_NED = 8
MAV_FRAME_BODY_FRD = 12
UWB_VALID = 1
TARGET_VALID = 1

LANDED_STATES = {0: "UNDEFINED", 1: "ON_GROUND", 2: "IN_AIR", 3: "TAKEOFF", 4: "LANDING"}


@dataclass(frozen=True, slots=True)
class Heartbeat:
    """HEARTBEAT of an autopilot: identity, mode name (PX4's, or its own autopilot's), armed flag, MAV_STATE."""

    autopilot: int
    vehicle_type: int
    mode: str
    armed: bool
    system_status: int


class PositionSample(NamedTuple):
    """Position (m) and velocity (m/s) in the local NED frame at vehicle time ``t_us``."""

    t_us: int
    ned: Vec3
    vel: Vec3


class RangeSample(NamedTuple):
    """A UWB range to the vehicle ``peer_sysid``, m (std m, NaN unknown)."""

    t_us: int
    peer_sysid: int
    range_m: float
    std_m: float
    valid: bool


class RangeSet(NamedTuple):
    """One UWB ranging round of a vehicle at ``t_us``: ``ranges[k]`` m to ``peers[k]`` (NaN: not measured),
    one std (m) and one valid flag for the round. Kept whole: the control step reads a few peers of it."""

    t_us: int
    peers: tuple[int, ...]
    ranges: tuple[float, ...]
    std_m: float
    valid: bool

    def samples(self) -> list[RangeSample]:
        """One sample per entry (an entry is valid when the round is and its range is measured)."""
        return [RangeSample(self.t_us, p, r, self.std_m, self.valid and math.isfinite(r) and r >= 0)
                for p, r in zip(self.peers, self.ranges, strict=True)]


class TargetSample(NamedTuple):
    """The target relative to the vehicle (target minus vehicle), NED axes, m."""

    t_us: int
    ned: Vec3
    std_m: float
    valid: bool


@dataclass(frozen=True, slots=True)
class CommandAck:
    command: int
    result: int
    target_system: int
    target_component: int


@dataclass(frozen=True, slots=True)
class SysStatus:
    """SYS_STATUS sensor bit fields and the battery (voltage V, remaining %, -1 unknown)."""

    present: int
    enabled: int
    health: int
    voltage_v: float
    remaining_pct: int


@dataclass(frozen=True, slots=True)
class HomePosition:
    """HOME_POSITION: the home geodetic (deg, m AMSL) and where it lies in the local NED frame (m)."""

    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    local_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """The home in LOCAL_POSITION_NED's frame. PX4's local origin is its home (0, 0, 0 here); ArduCopter's
    is the EKF origin, and its home moves to where it is armed, so this moves with it."""

    def origin_offset_m(self, ref_lat_deg: float, ref_lon_deg: float) -> tuple[float, float]:
        """(north, east), m: the local frame's origin seen from (``ref_lat_deg``, ``ref_lon_deg``): the home's
        offset less its local position, which a re-homing (ArduCopter arms) leaves unchanged."""
        n, e = local_offset_m(self.lat_deg, self.lon_deg, ref_lat_deg, ref_lon_deg)
        return n - self.local_ned[0], e - self.local_ned[1]


@dataclass(frozen=True, slots=True)
class BatteryStatus:
    remaining_pct: int
    """-1: unknown."""
    voltage_v: float
    """First cell group, V (NaN unknown)."""


@dataclass(frozen=True, slots=True)
class StatusText:
    """A STATUSTEXT, its chunks joined and its padding (NULs, PX4's trailing tab) stripped."""

    severity: int
    text: str


STATUSTEXT_CHUNK = 50
"""Characters in one STATUSTEXT: a longer text comes in chunks of one ``id``, the last one shorter."""


class StatusTextJoiner:
    """Joins MAVLink 2 STATUSTEXT chunks (same nonzero ``id``, ``chunk_seq`` 0, 1, ...) into one text.

    A text is complete at a chunk shorter than 50 characters (or ending in NUL); an id whose next chunk
    never comes is given out as far as it got once another id starts. ``id`` 0 is a text of one chunk.
    """

    def __init__(self) -> None:
        self._id = 0
        self._severity = 0
        self._parts: list[str] = []

    def add(self, severity: int, raw: str, text_id: int = 0, chunk_seq: int = 0) -> list[StatusText]:
        """Feed one STATUSTEXT; returns the texts it completes (0, 1 or 2 of them)."""
        out: list[StatusText] = []
        if self._parts and (text_id != self._id or chunk_seq != len(self._parts)):
            out.append(self._flush())  # a chunk was lost: what came of that text
        chunk = raw.split("\0", 1)[0]
        if text_id == 0:
            out.append(StatusText(int(severity), chunk.strip()))
            return out
        self._id, self._severity = text_id, int(severity)
        self._parts.append(chunk)
        if len(chunk) < STATUSTEXT_CHUNK:
            out.append(self._flush())
        return out

    def _flush(self) -> StatusText:
        text = StatusText(self._severity, "".join(self._parts).strip())
        self._parts = []
        return text


class ProximitySample(NamedTuple):
    """OBSTACLE_DISTANCE: the obstacle of each of its 72 elements, seen from the vehicle.

    ``points`` (72, 2), read-only: row j is the vector from the vehicle to the obstacle of element j,
    NED north and east, m (its distance along the element's centre bearing); NaN rows where the element
    holds no obstacle (nothing in range, or unknown). ``max_range_m``: the sensor's max_distance.
    """

    t_us: int
    points: NDArray[np.float64]
    max_range_m: float


class SwarmStep(NamedTuple):
    """Lockstep tick of the emulator: step ``step`` ended at simulated time ``t_us``."""

    step: int
    t_us: int


MAX_POSITION_M = 1.0e6
"""Largest plausible local coordinate (m); beyond it (or NaN/inf) a sample is corrupt, not a position."""
MAX_VELOCITY_MS = 1.0e3
"""Largest plausible velocity component (m/s)."""


def plausible_home(home: HomePosition) -> bool:
    """Latitude/longitude on the globe, altitude within -1 km .. 100 km AMSL."""
    return -90.0 <= home.lat_deg <= 90.0 and -180.0 <= home.lon_deg <= 180.0 and -1e3 <= home.alt_amsl_m <= 1e5


def decode_heartbeat(msg: Any, mode_name: Callable[[int], str] = px4_mode_name) -> Heartbeat:
    """HEARTBEAT, its custom_mode named by ``mode_name`` (the vehicle's autopilot, :mod:`.autopilot`)."""
    return Heartbeat(
        autopilot=int(msg.autopilot),
        vehicle_type=int(msg.type),
        mode=mode_name(msg.custom_mode),
        armed=bool(msg.base_mode & MAV_MODE_FLAG_SAFETY_ARMED),
        system_status=int(msg.system_status),
    )


def decode_local_position(msg: Any) -> PositionSample:
    """LOCAL_POSITION_NED."""
    return PositionSample(int(msg.time_boot_ms) * 1000, (msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz))


def _rotate(q: tuple[float, ...], v: Vec3) -> Vec3:
    """Rotate ``v`` by the unit quaternion ``q`` = (w, x, y, z) (body -> NED)."""
    w, x, y, z = q
    vx, vy, vz = v
    # v' = v + 2 w (u x v) + 2 u x (u x v), u = (x, y, z)
    cx, cy, cz = y * vz - z * vy, z * vx - x * vz, x * vy - y * vx
    return (
        vx + 2 * (w * cx + y * cz - z * cy),
        vy + 2 * (w * cy + z * cx - x * cz),
        vz + 2 * (w * cz + x * cy - y * cx),
    )


def decode_odometry(msg: Any) -> PositionSample | None:
    """ODOMETRY in MAV_FRAME_LOCAL_NED (None for other pose frames); body-frame velocities become NED."""
    if int(msg.frame_id) != MAV_FRAME_LOCAL_NED:
        return None
    vel: Vec3 = (msg.vx, msg.vy, msg.vz)
    if int(msg.child_frame_id) in (MAV_FRAME_BODY_NED, MAV_FRAME_BODY_FRD):
        vel = _rotate(tuple(msg.q), vel)
    return PositionSample(int(msg.time_usec), (msg.x, msg.y, msg.z), vel)


def decode_uwb_range(msg: Any) -> RangeSample:
    valid = bool(msg.flags & UWB_VALID) and math.isfinite(msg.range) and msg.range >= 0
    return RangeSample(int(msg.time_usec), int(msg.peer_sysid), float(msg.range), float(msg.range_std), valid)


def decode_uwb_range_set(msg: Any) -> RangeSet:
    """UWB_RANGE_SET: its used entries (a NaN range is a peer not measured this round)."""
    count = min(int(msg.count), len(msg.peer_sysid))
    return RangeSet(int(msg.time_usec), tuple(msg.peer_sysid[:count]), tuple(msg.range[:count]),
                    float(msg.range_std), bool(msg.flags & UWB_VALID))


def decode_target_detection(msg: Any) -> TargetSample:
    return target_sample(int(msg.time_usec), (msg.x, msg.y, msg.z), float(msg.position_std), int(msg.flags))


def target_sample(t_us: int, ned: Vec3, std_m: float, flags: int) -> TargetSample:
    """A TARGET_DETECTION's sample from its fields (valid: flagged so and finite)."""
    valid = bool(flags & TARGET_VALID) and all(math.isfinite(c) for c in ned)
    return TargetSample(t_us, ned, std_m, valid)


OBSTACLE_ELEMENTS = 72
"""Elements of OBSTACLE_DISTANCE.distances."""
UINT16_MAX = 0xFFFF
_NORTH_ALIGNED_FRAMES = (MAV_FRAME_GLOBAL, MAV_FRAME_LOCAL_NED)
"""OBSTACLE_DISTANCE frames whose element 0 is north (GLOBAL is the default of a sender without the field)."""


@functools.lru_cache(maxsize=16)
def _bearings(increment_deg: float, offset_deg: float) -> tuple[tuple[float, float], ...]:
    """(north, east) unit vectors of the 72 element centres: offset + j * increment, clockwise."""
    return tuple(
        (math.cos(a), math.sin(a))
        for a in (math.radians(offset_deg + increment_deg * j) for j in range(OBSTACLE_ELEMENTS))
    )


def decode_obstacle_distance(msg: Any) -> ProximitySample | None:
    """OBSTACLE_DISTANCE in a north-aligned frame (MAV_FRAME_GLOBAL or MAV_FRAME_LOCAL_NED); None for a
    body frame (it would need the attitude) or impossible content: a non-finite, zero or over-360 deg
    increment (``increment_f`` when non-zero, else ``increment``), a non-finite or over-360 deg
    ``angle_offset``, ``max_distance`` 0 or below ``min_distance``, or a distance that is neither
    UINT16_MAX (unknown), ``max_distance + 1`` (nothing) nor within [0, max_distance].

    Element j's obstacle lies on bearing ``angle_offset + j * increment`` (deg, clockwise from north,
    the element's centre as PX4 reads it) at its distance (cm; 0 is touching and gives a zero vector).
    """
    if int(msg.frame) not in _NORTH_ALIGNED_FRAMES:
        return None
    inc_f = float(msg.increment_f)
    inc = inc_f if inc_f != 0.0 else float(msg.increment)
    offset = float(msg.angle_offset)
    if not (0.0 < abs(inc) <= 360.0 and -360.0 <= offset <= 360.0):  # NaN fails both
        return None
    lo, hi = int(msg.min_distance), int(msg.max_distance)
    if hi == 0 or lo > hi:
        return None
    distances = msg.distances
    if len(distances) != OBSTACLE_ELEMENTS:
        return None
    # One pass in Python into a flat list, then one array: cheaper than a dozen numpy calls on 72 numbers
    # (most elements say "nothing"; a few see a neighbour).
    none = hi + 1
    unit = _bearings(inc, offset)
    flat = [math.nan] * (2 * OBSTACLE_ELEMENTS)
    for j, v in enumerate(distances):
        if v != none and v != UINT16_MAX:
            if v > hi:
                return None
            c, s = unit[j]
            r = 0.01 * v
            flat[2 * j] = r * c
            flat[2 * j + 1] = r * s
    points = np.array(flat).reshape(OBSTACLE_ELEMENTS, 2)
    points.flags.writeable = False
    return ProximitySample(int(msg.time_usec), points, 0.01 * hi)


def decode_command_ack(msg: Any) -> CommandAck:
    return CommandAck(int(msg.command), int(msg.result), int(msg.target_system), int(msg.target_component))


def decode_sys_status(msg: Any) -> SysStatus:
    volts = msg.voltage_battery / 1000.0 if msg.voltage_battery != 0xFFFF else math.nan
    return SysStatus(
        int(msg.onboard_control_sensors_present),
        int(msg.onboard_control_sensors_enabled),
        int(msg.onboard_control_sensors_health),
        volts,
        int(msg.battery_remaining),
    )


EARTH_RADIUS_M = 6378137.0
"""WGS84 equatorial radius: the tangent-plane approximation PX4's local frame and the emulator use."""


def local_offset_m(lat_deg: float, lon_deg: float, ref_lat_deg: float, ref_lon_deg: float) -> tuple[float, float]:
    """(north, east) in m of a point from a reference point, on the reference's tangent plane."""
    per_deg = math.radians(1.0) * EARTH_RADIUS_M
    return ((lat_deg - ref_lat_deg) * per_deg, (lon_deg - ref_lon_deg) * per_deg * math.cos(math.radians(ref_lat_deg)))


def decode_home_position(msg: Any) -> HomePosition:
    return HomePosition(msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3,
                        (float(msg.x), float(msg.y), float(msg.z)))


def decode_battery_status(msg: Any) -> BatteryStatus:
    cell = msg.voltages[0]
    return BatteryStatus(int(msg.battery_remaining), cell / 1000.0 if cell != 0xFFFF else math.nan)


def statustext_raw(msg: Any) -> str:
    """A STATUSTEXT's 50 characters as sent (NULs included)."""
    return msg.text if isinstance(msg.text, str) else bytes(msg.text).decode("ascii", "replace")


def decode_statustext(msg: Any) -> StatusText:
    """One STATUSTEXT on its own (no chunk joining: :class:`StatusTextJoiner` does that)."""
    return StatusText(int(msg.severity), statustext_raw(msg).split("\0", 1)[0].strip())


def decode_swarm_step(msg: Any) -> SwarmStep:
    return SwarmStep(int(msg.step), int(msg.time_usec))
