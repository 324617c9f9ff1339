"""ArduCopter encodings and parameters of the emulator's ``ardupilot`` personality (docs/sitl.md).

Behaviour follows the observations of ArduCopter SITL 4.7 in /work/shared/docs/ardupilot-notes.md:
HEARTBEAT autopilot 3 with ArduCopter's mode numbers, no telemetry until SET_MESSAGE_INTERVAL asks,
an EKF that is ready only some 42 s of sim time after boot, GUIDED velocity/acceleration setpoints
with a guided timeout, and parameters under ArduPilot's names and units (cm, cm/s), sent C-cast
(the value itself in PARAM_VALUE's float, not its bytes).

The emulator keeps one internal state machine (PX4's modes, :mod:`sitl.mavlink.px4`); an ArduCopter
mode is shown on the wire and selects the internal behaviour it resembles (:data:`INTERNAL`).
ArduPilot parameters are stored per vehicle here and written through to the internal PX4 parameters
the physics reads (:func:`internal_params`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from sitl.mavlink.px4 import (
    MODE_FLAG_CUSTOM_MODE_ENABLED,
    MODE_FLAG_GUIDED_ENABLED,
    MODE_FLAG_MANUAL_INPUT_ENABLED,
    MODE_FLAG_SAFETY_ARMED,
    MODE_FLAG_STABILIZE_ENABLED,
    Mode,
)

MAV_AUTOPILOT_ARDUPILOTMEGA = 3

# AUTOPILOT_VERSION as ArduCopter 4.7.0-dev SITL (90700977) sends it. MAV_PROTOCOL_CAPABILITY bits 0-3
# (MISSION_FLOAT, PARAM_FLOAT, MISSION_INT, COMMAND_INT), 5 FTP, 6 SET_ATTITUDE_TARGET, 7
# SET_POSITION_TARGET_LOCAL_NED, 8 SET_POSITION_TARGET_GLOBAL_INT, 9 TERRAIN, 11 FLIGHT_TERMINATION, 12
# COMPASS_CALIBRATION, 13 MAVLINK2, 14 MISSION_FENCE, 15 MISSION_RALLY: 64495. Neither PARAM_ENCODE_BYTEWISE (4)
# nor PARAM_ENCODE_C_CAST (17), although it sends its parameters C-cast. FTP is advertised as ArduPilot does;
# the emulator ignores FILE_TRANSFER_PROTOCOL, so a client falls back to the parameter protocol.
CAPABILITIES = 64495
FLIGHT_SW_VERSION = (4 << 24) | (7 << 16) | (0 << 8) | 0
"""4.7.0, FIRMWARE_VERSION_TYPE_DEV (0)."""
FLIGHT_CUSTOM_VERSION = b"90700977"
"""The first 8 characters of the git hash, as ArduPilot fills flight_custom_version."""

AP_MESSAGE_IDS = frozenset({
    0, 1, 2, 22, 24, 26, 27, 29, 30, 31, 32, 33, 34, 35, 36, 42, 46, 49, 62, 65, 74, 83, 85, 87, 100, 108, 116,
    124, 125, 127, 128, 129, 132, 133, 137, 143, 147, 148, 152, 162, 163, 164, 165, 168, 173, 178, 180, 181, 191,
    192, 193, 194, 195, 226, 241, 242, 245, 246, 285, 286, 9005, 11020, 11030,
})
"""MAVLink ids ArduCopter has an ap_message for (GCS_MAVLINK::mavlink_id_to_ap_message_id): the ones
SET_MESSAGE_INTERVAL and REQUEST_MESSAGE take. Not ALTITUDE (141), ODOMETRY (331), STATUSTEXT, COMMAND_ACK."""

# REQUEST_DATA_STREAM: MAV_DATA_STREAM id -> the messages of ArduCopter's stream group (GCS_Mavlink.cpp
# STREAM_*_msgs) that the emulator can send. The others of each group are not emulated: RAW_SENSORS (RAW_IMU,
# SCALED_IMU2/3, SCALED_PRESSURE/2/3), EXTENDED_STATUS (POWER_STATUS, MEMINFO, MISSION_CURRENT,
# NAV_CONTROLLER_OUTPUT, ...), RC_CHANNELS (SERVO_OUTPUT_RAW, RC_CHANNELS), EXTRA1 (SIMSTATE, AHRS2, PID_TUNING),
# EXTRA3 (AHRS, WIND, EKF_STATUS_REPORT, VIBRATION, ESC_TELEMETRY_1_TO_4, ...).
DATA_STREAM_ALL = 0
DATA_STREAMS: dict[int, tuple[str, ...]] = {
    1: (),  # RAW_SENSORS
    2: ("SYS_STATUS", "GPS_RAW_INT"),  # EXTENDED_STATUS
    3: (),  # RC_CHANNELS
    4: (),  # RAW_CONTROLLER
    6: ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"),  # POSITION
    10: ("ATTITUDE",),  # EXTRA1
    11: ("VFR_HUD",),  # EXTRA2
    12: ("SYSTEM_TIME", "BATTERY_STATUS"),  # EXTRA3
}


def stream_interval_us(rate_hz: int) -> int:
    """A REQUEST_DATA_STREAM rate as ArduPilot turns it into its message interval: 1000 // rate ms (0 Hz: -1,
    off), at most 60 s."""
    if rate_hz <= 0:
        return -1
    return max(1, min(1000 // rate_hz, 60000)) * 1000


NAN_CRASH = (
    "NaN in COMMAND_%s %d param%d from %d:%d: real ArduCopter SITL dies of a floating point exception (SIGFPE) "
    "on this (on hardware it refuses); refused with DENIED. Further ones of this command are counted in "
    "stats.would_crash_ardupilot, not logged"
)

FORCE_ARM_MAGIC = 2989
"""COMPONENT_ARM_DISARM param2 with which ArduPilot arms without its checks."""
FORCE_DISARM_MAGIC = 21196
"""COMPONENT_ARM_DISARM param2 with which ArduPilot disarms in the air."""


class CopterMode(IntEnum):
    """ArduCopter flight modes, valued by HEARTBEAT ``custom_mode``."""

    STABILIZE = 0
    ACRO = 1
    ALT_HOLD = 2
    AUTO = 3
    GUIDED = 4
    LOITER = 5
    RTL = 6
    CIRCLE = 7
    LAND = 9
    DRIFT = 11
    SPORT = 13
    FLIP = 14
    AUTOTUNE = 15
    POSHOLD = 16
    BRAKE = 17
    THROW = 18
    AVOID_ADSB = 19
    GUIDED_NOGPS = 20
    SMART_RTL = 21
    FLOWHOLD = 22
    FOLLOW = 23
    ZIGZAG = 24
    SYSTEMID = 25
    AUTOROTATE = 26
    AUTO_RTL = 27
    TURTLE = 28


INTERNAL: dict[CopterMode, Mode] = {
    # The emulator has no sticks: the manual and position-hold modes all hold where they are.
    CopterMode.STABILIZE: Mode.HOLD,
    CopterMode.ALT_HOLD: Mode.HOLD,
    CopterMode.LOITER: Mode.HOLD,
    CopterMode.POSHOLD: Mode.HOLD,
    CopterMode.BRAKE: Mode.HOLD,
    CopterMode.AUTO: Mode.HOLD,  # no mission can be uploaded: AUTO has nothing to fly
    CopterMode.GUIDED: Mode.OFFBOARD,
    CopterMode.RTL: Mode.RTL,
    CopterMode.SMART_RTL: Mode.RTL,
    CopterMode.LAND: Mode.LAND,
}
"""The internal behaviour of each ArduCopter mode the emulator flies; the others are refused."""

SHOWN: dict[Mode, CopterMode] = {
    Mode.HOLD: CopterMode.BRAKE,  # what ArduCopter's "brake" failsafe actions show
    Mode.OFFBOARD: CopterMode.GUIDED,
    Mode.TAKEOFF: CopterMode.GUIDED,  # a guided takeoff stays in GUIDED
    Mode.RTL: CopterMode.RTL,
    Mode.LAND: CopterMode.LAND,
}
"""The ArduCopter mode shown when the emulator itself changes the internal mode (failsafes, takeoff)."""

PREVENT_ARMING = frozenset({CopterMode.AUTO, CopterMode.RTL, CopterMode.SMART_RTL, CopterMode.LAND})
"""Modes in which ArduCopter refuses to arm."""

_GUIDED_FLAG_MODES = frozenset(
    {
        CopterMode.AUTO,
        CopterMode.GUIDED,
        CopterMode.LOITER,
        CopterMode.RTL,
        CopterMode.CIRCLE,
        CopterMode.POSHOLD,
        CopterMode.BRAKE,
        CopterMode.SMART_RTL,
        CopterMode.FOLLOW,
        CopterMode.AVOID_ADSB,
    }
)


def base_mode(mode: int, armed: bool) -> int:
    """HEARTBEAT ``base_mode`` as ArduCopter reports it: always custom, stabilize and manual input;
    guided in the modes that navigate; safety-armed when armed."""
    flags = MODE_FLAG_CUSTOM_MODE_ENABLED | MODE_FLAG_STABILIZE_ENABLED | MODE_FLAG_MANUAL_INPUT_ENABLED
    if mode in _GUIDED_FLAG_MODES:
        flags |= MODE_FLAG_GUIDED_ENABLED
    if armed:
        flags |= MODE_FLAG_SAFETY_ARMED
    return flags


BASE_MODE_TABLE = np.array([[base_mode(m, False), base_mode(m, True)] for m in range(32)], dtype=np.uint8)
"""``base_mode`` by (custom mode, armed) for the vectorised HEARTBEAT encoder."""


def copter_mode(number: int) -> CopterMode | None:
    """The ArduCopter mode of a custom-mode number, None if ArduCopter has none."""
    try:
        return CopterMode(number)
    except ValueError:
        return None


# ---------------------------------------------------------------------------------------------- guided


class GuidedSub(IntEnum):
    """What a GUIDED vehicle follows (ArduCopter's guided sub-modes the emulator has)."""

    HOLD = 0
    """Stopped at its braking point (entering GUIDED, after a takeoff, an invalid setpoint, the timeout)."""
    POSITION = 1
    """A position target (with a velocity feed-forward): no timeout."""
    VELOCITY = 2
    """A velocity target, integrated with the message's acceleration (0 if ignored) between messages."""
    ACCELERATION = 3
    """Only an acceleration: integrated into the velocity target from where it was."""


MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_LOCAL_OFFSET_NED = 7
MAV_FRAME_BODY_NED = 8
MAV_FRAME_BODY_OFFSET_NED = 9
GUIDED_FRAMES = frozenset(
    {MAV_FRAME_LOCAL_NED, MAV_FRAME_LOCAL_OFFSET_NED, MAV_FRAME_BODY_NED, MAV_FRAME_BODY_OFFSET_NED}
)
"""Frames ArduCopter takes in SET_POSITION_TARGET_LOCAL_NED; any other stops the vehicle."""
OFFSET_FRAMES = frozenset({MAV_FRAME_LOCAL_OFFSET_NED, MAV_FRAME_BODY_NED, MAV_FRAME_BODY_OFFSET_NED})
"""Frames whose position is an offset from where the vehicle is."""
BODY_FRAMES = frozenset({MAV_FRAME_BODY_NED, MAV_FRAME_BODY_OFFSET_NED})
"""Frames whose vectors turn with the vehicle's heading."""

TM_POS, TM_VEL, TM_ACC, TM_FORCE = 0x7, 0x38, 0x1C0, 0x200
ECHO_VELOCITY = 3079
"""POSITION_TARGET_LOCAL_NED type_mask of a velocity target: velocity plus acceleration, no position."""
ECHO_ACCELERATION = 3135
ECHO_POSITION = 3576


def guided_kind(type_mask: int) -> GuidedSub | None:
    """The sub-mode a SET_POSITION_TARGET_LOCAL_NED type_mask asks for, None for a combination ArduCopter
    refuses (it then stops). Like ArduCopter, one ignored axis ignores its whole vector, and forces
    (FORCE_SET with an acceleration) are refused."""
    pos = not type_mask & TM_POS
    vel = not type_mask & TM_VEL
    acc = not type_mask & TM_ACC
    if type_mask & TM_FORCE and acc:
        return None
    if pos:
        return GuidedSub.POSITION if vel or not acc else None
    if vel:
        return GuidedSub.VELOCITY
    if acc:
        return GuidedSub.ACCELERATION
    return None


# ---------------------------------------------------------------------------------------------- boot

GPS_FRACTION = 9.8 / 41.6
ORIGIN_FRACTION = 20.0 / 41.6
"""When GPS is detected and the EKF origin is set, as fractions of the arming delay (SITL: 9.8 s and
20 s of 41.6 s), so a shortened delay keeps the order of events."""


def boot_texts(t_s: float, delay_s: float) -> tuple[str, ...]:
    """The STATUSTEXTs with which ArduCopter refuses to arm ``t_s`` sim seconds after boot."""
    if t_s < GPS_FRACTION * delay_s:
        return ("Arm: Gyros inconsistent", "AHRS: waiting for home", "Need Position Estimate")
    if t_s < ORIGIN_FRACTION * delay_s:
        return ("AHRS: waiting for home", "Need Position Estimate")
    return ("Need Position Estimate",)


# ---------------------------------------------------------------------------------------------- params

PARAM_TYPE_INT8 = 2
PARAM_TYPE_INT16 = 4
PARAM_TYPE_INT32 = 6
PARAM_TYPE_REAL32 = 9


@dataclass(frozen=True)
class ApParam:
    """One ArduCopter parameter: name, MAV_PARAM_TYPE, default, range, description (with its unit)."""

    name: str
    type: int
    default: float
    minimum: float
    maximum: float
    description: str


def _p(name: str, kind: int, default: float, lo: float, hi: float, doc: str) -> ApParam:
    return ApParam(name, kind, float(default), float(lo), float(hi), doc)


_F, _I8, _I16, _I32 = PARAM_TYPE_REAL32, PARAM_TYPE_INT8, PARAM_TYPE_INT16, PARAM_TYPE_INT32

# Defaults are ArduCopter 4.7's (MAV_SYSID is replaced per vehicle).
AP_PARAM_DEFS: tuple[ApParam, ...] = (
    _p("MAV_SYSID", _I16, 1, 1, 255, "MAVLink system id (read only here: it changes after a reboot)"),
    _p("MAV_GCS_SYSID", _I16, 255, 1, 255, "system id of the ground station whose HEARTBEAT the GCS failsafe watches"),
    _p("FRAME_CLASS", _I8, 1, 0, 15, "frame class (1 quad)"),
    _p("GUID_TIMEOUT", _F, 3.0, 0.1, 5.0, "guided velocity/acceleration timeout, s: then the vehicle stops"),
    _p("DISARM_DELAY", _I8, 10, 0, 127, "auto-disarm delay when armed on the ground, s (0 off)"),
    _p("WPNAV_SPEED", _F, 1000.0, 10.0, 2000.0, "horizontal speed limit in GUIDED, AUTO and RTL, cm/s"),
    _p("WPNAV_ACCEL", _F, 250.0, 50.0, 500.0, "horizontal acceleration limit, cm/s/s"),
    _p("WPNAV_SPEED_UP", _F, 250.0, 10.0, 1000.0, "climb speed limit (also of a takeoff), cm/s"),
    _p("WPNAV_SPEED_DN", _F, 150.0, 10.0, 500.0, "descent speed limit, cm/s"),
    _p("WPNAV_ACCEL_Z", _F, 100.0, 50.0, 500.0, "vertical acceleration limit, cm/s/s"),
    _p("LOIT_SPEED", _F, 1250.0, 20.0, 3500.0, "LOITER speed limit, cm/s (stored only: no sticks here)"),
    _p("PSC_POSXY_P", _F, 1.0, 0.5, 2.0, "horizontal position gain, 1/s"),
    _p("PSC_POSZ_P", _F, 1.0, 1.0, 3.0, "vertical position gain, 1/s"),
    _p("ATC_SLEW_YAW", _F, 6000.0, 500.0, 18000.0, "yaw rate limit, cdeg/s"),
    _p("WP_YAW_BEHAVIOR", _I8, 2, 0, 3, "yaw in auto modes (stored only: the emulator keeps the heading)"),
    _p("LAND_SPEED", _F, 50.0, 30.0, 200.0, "final descent speed of LAND, cm/s"),
    _p("LAND_SPEED_HIGH", _F, 0.0, 0.0, 500.0, "descent speed of LAND above LAND_ALT_LOW, cm/s (0: WPNAV_SPEED_DN)"),
    _p("LAND_ALT_LOW", _F, 1000.0, 100.0, 10000.0, "altitude below which LAND descends at LAND_SPEED, cm"),
    _p("RTL_ALT", _F, 1500.0, 200.0, 300000.0, "RTL return altitude above home, cm"),
    _p("RTL_SPEED", _F, 0.0, 0.0, 2000.0, "RTL horizontal speed, cm/s (0: WPNAV_SPEED)"),
    _p(
        "FS_GCS_ENABLE",
        _I8,
        0,
        0,
        7,
        "GCS failsafe: 0 off, 1 RTL, 2 RTL (continue AUTO), 3 SmartRTL or RTL, 4 SmartRTL or Land, 5 Land, "
        "6 Auto DO_LAND_START or RTL, 7 Brake or Land",
    ),
    _p("FS_GCS_TIMEOUT", _F, 5.0, 2.0, 120.0, "GCS failsafe timeout (no MAV_GCS_SYSID HEARTBEAT), s"),
    _p("FENCE_ENABLE", _I8, 0, 0, 1, "fence on (the emulator's fence of the mission, and FENCE_TYPE)"),
    _p("FENCE_TYPE", _I8, 7, 0, 15, "fence types: 1 max altitude, 2 circle around home, 4 polygon"),
    _p(
        "FENCE_ACTION",
        _I8,
        1,
        0,
        5,
        "fence action: 0 report only, 1 RTL or Land, 2 Land, 3 SmartRTL or RTL, 4 Brake or Land, 5 SmartRTL or Land",
    ),
    _p("FENCE_RADIUS", _F, 300.0, 30.0, 10000.0, "circular fence radius around home, m"),
    _p("FENCE_ALT_MAX", _F, 100.0, 10.0, 1000.0, "fence maximum altitude above home, m"),
    _p("BATT_FS_LOW_ACT", _I8, 0, 0, 5, "low-battery action (stored only: the emulator warns)"),
    _p(
        "BATT_FS_CRT_ACT",
        _I8,
        0,
        0,
        5,
        "critical-battery action: 0 none, 1 Land, 2 RTL, 3 SmartRTL or RTL, 4 SmartRTL or Land, 5 Terminate",
    ),
)

AP_PARAM_INDEX: dict[str, int] = {p.name: i for i, p in enumerate(AP_PARAM_DEFS)}

# FS_GCS_ENABLE -> NAV_DLL_ACT (1 Hold, 2 Return, 3 Land); SmartRTL is flown as RTL, Brake as Hold.
_GCS_ACTION = {0: 0, 1: 2, 2: 2, 3: 2, 4: 3, 5: 3, 6: 2, 7: 1}
# FENCE_ACTION -> GF_ACTION (1 warning, 2 Hold, 3 Return, 5 Land).
_FENCE_ACTION = {0: 1, 1: 3, 2: 5, 3: 3, 4: 2, 5: 3}
# BATT_FS_CRT_ACT -> COM_LOW_BAT_ACT (0 warning, 1 Return, 2 Land); termination is flown as Land.
_BATTERY_ACTION = {0: 0, 1: 2, 2: 1, 3: 1, 4: 2, 5: 2}

FENCE_ALT, FENCE_CIRCLE = 1, 2
DISARM_AFTER_LANDING_S = 1.0
"""ArduCopter disarms about a second after LAND detects the touchdown."""


def internal_params(ap: Mapping[str, float]) -> dict[str, float]:
    """The internal (PX4-named) parameters that realise one vehicle's ArduPilot parameters ``ap``."""
    cm = 0.01
    speed_dn = ap["WPNAV_SPEED_DN"] * cm
    fence_on = ap["FENCE_ENABLE"] >= 1
    fence_type = int(ap["FENCE_TYPE"])
    acc_z = ap["WPNAV_ACCEL_Z"] * cm
    return {
        "COM_OF_LOSS_T": ap["GUID_TIMEOUT"],
        "COM_DISARM_PRFLT": ap["DISARM_DELAY"] if ap["DISARM_DELAY"] > 0 else -1.0,
        "COM_DISARM_LAND": DISARM_AFTER_LANDING_S,
        "MPC_XY_VEL_MAX": ap["WPNAV_SPEED"] * cm,
        "MPC_XY_CRUISE": (ap["RTL_SPEED"] if ap["RTL_SPEED"] > 0 else ap["WPNAV_SPEED"]) * cm,
        "MPC_ACC_HOR_MAX": ap["WPNAV_ACCEL"] * cm,
        "MPC_Z_VEL_MAX_UP": ap["WPNAV_SPEED_UP"] * cm,
        "MPC_TKO_SPEED": ap["WPNAV_SPEED_UP"] * cm,
        "MPC_Z_VEL_MAX_DN": speed_dn,
        "MPC_ACC_UP_MAX": acc_z,
        "MPC_ACC_DOWN_MAX": acc_z,
        "MPC_XY_P": ap["PSC_POSXY_P"],
        "MPC_Z_P": ap["PSC_POSZ_P"],
        "MPC_YAWRAUTO_MAX": ap["ATC_SLEW_YAW"] * cm,
        "MPC_LAND_SPEED": ap["LAND_SPEED"] * cm,
        "RTL_RETURN_ALT": ap["RTL_ALT"] * cm,
        "NAV_DLL_ACT": _GCS_ACTION.get(int(ap["FS_GCS_ENABLE"]), 0),
        # PX4's minimum is 5 s; a shorter FS_GCS_TIMEOUT acts as 5 s here.
        "COM_DL_LOSS_T": float(min(max(round(ap["FS_GCS_TIMEOUT"]), 5), 300)),
        "GF_ACTION": _FENCE_ACTION.get(int(ap["FENCE_ACTION"]), 3) if fence_on else 0,
        "GF_MAX_HOR_DIST": ap["FENCE_RADIUS"] if fence_on and fence_type & FENCE_CIRCLE else 0.0,
        "GF_MAX_VER_DIST": ap["FENCE_ALT_MAX"] if fence_on and fence_type & FENCE_ALT else 0.0,
        "COM_LOW_BAT_ACT": _BATTERY_ACTION.get(int(ap["BATT_FS_CRT_ACT"]), 0),
    }


class ApParamTable:
    """ArduPilot parameter values of every vehicle, ``values[i, AP_PARAM_INDEX[name]]`` (rows of PX4
    vehicles exist but are never served)."""

    def __init__(self, n: int, sysids: Sequence[int], overrides: Sequence[Mapping[str, float] | None]) -> None:
        self.defs = AP_PARAM_DEFS
        self.values = np.array([[p.default for p in AP_PARAM_DEFS]] * n, dtype=np.float64).reshape(
            n, len(AP_PARAM_DEFS)
        )
        self.values[:, AP_PARAM_INDEX["MAV_SYSID"]] = np.asarray(sysids, dtype=np.float64)
        for i, extra in enumerate(overrides):
            for name, value in (extra or {}).items():
                self.values[i, self.index(name)] = self.clamp(name, value)

    @property
    def count(self) -> int:
        return len(self.defs)

    def index(self, name: str) -> int:
        try:
            return AP_PARAM_INDEX[name]
        except KeyError:
            raise KeyError(f"unknown ArduPilot parameter {name!r}") from None

    def get(self, vehicle: int, name: str) -> float:
        return float(self.values[vehicle, self.index(name)])

    def row(self, vehicle: int) -> dict[str, float]:
        return {p.name: float(v) for p, v in zip(self.defs, self.values[vehicle], strict=True)}

    def clamp(self, name: str, value: float) -> float:
        """The value as stored: integers rounded. The range is documentation only, as in ArduPilot, which
        stores what it is sent (the internal parameters it is written through to have their own limits)."""
        p = self.defs[self.index(name)]
        return float(round(value)) if p.type != PARAM_TYPE_REAL32 else float(value)

    def set(self, vehicle: int, name: str, value: float) -> float | None:
        """Set a value; returns the stored value, None for a NaN or infinity (not stored)."""
        if not math.isfinite(value):
            return None
        stored = self.clamp(name, value)
        self.values[vehicle, self.index(name)] = stored
        return stored
