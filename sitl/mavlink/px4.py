"""PX4 encodings the emulator reproduces: flight modes, HEARTBEAT fields, SYS_STATUS sensor bits.

Values follow PX4's px4_custom_mode.h and its HEARTBEAT stream (see docs/sitl.md).
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np


def custom_mode(main: int, sub: int = 0) -> int:
    """PX4 ``custom_mode`` of HEARTBEAT: ``main << 16 | sub << 24``."""
    return (main & 0xFF) << 16 | (sub & 0xFF) << 24


class Mode(IntEnum):
    """PX4 flight modes, valued by their HEARTBEAT ``custom_mode``."""

    MANUAL = custom_mode(1)
    ALTCTL = custom_mode(2)
    POSCTL = custom_mode(3)
    READY = custom_mode(4, 1)
    TAKEOFF = custom_mode(4, 2)
    HOLD = custom_mode(4, 3)  # pymavlink calls it LOITER
    MISSION = custom_mode(4, 4)
    RTL = custom_mode(4, 5)
    LAND = custom_mode(4, 6)
    FOLLOW_TARGET = custom_mode(4, 8)
    PRECLAND = custom_mode(4, 9)
    ACRO = custom_mode(5)
    OFFBOARD = custom_mode(6)
    STABILIZED = custom_mode(7)
    TERMINATION = custom_mode(10)

    @property
    def main(self) -> int:
        return (self.value >> 16) & 0xFF

    @property
    def sub(self) -> int:
        return (self.value >> 24) & 0xFF


def mode_from_main_sub(main: int, sub: int) -> Mode | None:
    """Map DO_SET_MODE (main, sub) to a mode the way PX4 does; None if PX4 would refuse it."""
    if main == 4 and sub == 0:
        return Mode.MISSION  # PX4 maps plain AUTO to Mission
    if main != 4:
        sub = 0  # PX4 ignores the sub mode outside AUTO (POSCTL orbit/slow are not emulated)
    try:
        return Mode(custom_mode(main, sub))
    except ValueError:
        return None


# Modes the emulator flies. The manual ones need RC input, which the emulator does not have, so PX4
# refuses to switch to them; Mission/Follow/PrecLand need a mission or a target.
SELECTABLE_MODES = frozenset({Mode.TAKEOFF, Mode.HOLD, Mode.RTL, Mode.LAND, Mode.OFFBOARD})

# Modes in which PX4 refuses to arm (Commander's arming checks).
PREVENT_ARMING_MODES = frozenset({Mode.LAND, Mode.RTL, Mode.FOLLOW_TARGET, Mode.PRECLAND, Mode.TERMINATION})

# MAV_MODE_FLAG bits.
MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MODE_FLAG_AUTO_ENABLED = 4
MODE_FLAG_GUIDED_ENABLED = 8
MODE_FLAG_STABILIZE_ENABLED = 16
MODE_FLAG_MANUAL_INPUT_ENABLED = 64
MODE_FLAG_SAFETY_ARMED = 128


def base_mode(mode: Mode, armed: bool) -> int:
    """HEARTBEAT ``base_mode`` PX4 reports for a mode (without/with SAFETY_ARMED)."""
    flags = MODE_FLAG_CUSTOM_MODE_ENABLED
    if mode.main == 4:
        flags |= MODE_FLAG_AUTO_ENABLED | MODE_FLAG_GUIDED_ENABLED | MODE_FLAG_STABILIZE_ENABLED
    elif mode == Mode.OFFBOARD:
        flags |= MODE_FLAG_STABILIZE_ENABLED
    elif mode in (Mode.MANUAL, Mode.STABILIZED, Mode.ALTCTL, Mode.POSCTL):
        flags |= MODE_FLAG_MANUAL_INPUT_ENABLED | MODE_FLAG_STABILIZE_ENABLED
    if armed:
        flags |= MODE_FLAG_SAFETY_ARMED
    return flags


# Lookup tables indexed by a compact mode index, so per-tick code stays vectorised.
MODES: tuple[Mode, ...] = tuple(Mode)
MODE_INDEX: dict[Mode, int] = {m: i for i, m in enumerate(MODES)}
CUSTOM_MODE_TABLE = np.array([m.value for m in MODES], dtype=np.uint32)
PREVENT_ARMING_TABLE = np.array([m in PREVENT_ARMING_MODES for m in MODES], dtype=bool)
BASE_MODE_TABLE = np.array([[base_mode(m, False), base_mode(m, True)] for m in MODES], dtype=np.uint8)


class SystemStatus(IntEnum):
    """MAV_STATE values used in HEARTBEAT.system_status."""

    UNINIT = 0
    BOOT = 1
    CALIBRATING = 2
    STANDBY = 3
    ACTIVE = 4
    CRITICAL = 5
    EMERGENCY = 6
    FLIGHT_TERMINATION = 8


class LandedState(IntEnum):
    """MAV_LANDED_STATE values of EXTENDED_SYS_STATE."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


# MAV_SYS_STATUS_SENSOR bits PX4 reports as present/enabled/healthy for a healthy simulated quad.
SENSOR_GYRO = 0x1
SENSOR_ACCEL = 0x2
SENSOR_MAG = 0x4
SENSOR_ABS_PRESSURE = 0x8
SENSOR_GPS = 0x20
SENSOR_ANGULAR_RATE = 0x400
SENSOR_ATTITUDE = 0x800
SENSOR_Z_ALT = 0x2000
SENSOR_XY_POS = 0x4000
SENSOR_MOTORS = 0x8000
SENSOR_GEOFENCE = 0x100000
SENSOR_AHRS = 0x200000
SENSOR_BATTERY = 0x2000000
SENSOR_PREARM_CHECK = 0x10000000

SENSORS_PRESENT = (
    SENSOR_GYRO
    | SENSOR_ACCEL
    | SENSOR_MAG
    | SENSOR_ABS_PRESSURE
    | SENSOR_GPS
    | SENSOR_ANGULAR_RATE
    | SENSOR_ATTITUDE
    | SENSOR_Z_ALT
    | SENSOR_XY_POS
    | SENSOR_MOTORS
    | SENSOR_AHRS
    | SENSOR_BATTERY
    | SENSOR_PREARM_CHECK
)
# GEOFENCE is reported healthy (not present): MAVProxy prints "fence breach" otherwise.
SENSORS_HEALTH_OK = SENSORS_PRESENT | SENSOR_GEOFENCE

# STATUSTEXTs as PX4 c7e78c92ee words them. PX4 ends every text that doubles an event of its events interface
# with a tab (a ground station that shows the event drops the text); longer than 50 characters, a text goes
# out in chunks (STATUSTEXT id and chunk_seq).
TEXT_ARMED = "Armed by external command\t"
TEXT_DISARMED = "Disarmed by {}\t"  # external command, landing, auto preflight disarming
TEXT_DISARM_DENIED = "Disarming denied: not landed\t"
TEXT_TAKEOFF_DETECTED = "Takeoff detected\t"
TEXT_LANDING_DETECTED = "Landing detected\t"
TEXT_LANDING_HERE = "Landing at current position\t"
TEXT_ARM_HEALTH = "Arming denied: Resolve system health failures first\t"
TEXT_MODE_NOT_AVAILABLE = "Switching to {} is currently not available\t"  # PX4's mode name: Offboard, ...
TEXT_FAILSAFE = "Failsafe activated\t"
TEXT_FAILSAFE_HOLD = "Failsafe activated: entering Hold for {} seconds\t"  # COM_FAIL_ACT_T, rounded

FORCE_MAGIC = 21196
"""COMPONENT_ARM_DISARM param2 that skips arming checks / allows disarming in the air."""

# MAV_PROTOCOL_CAPABILITY bits advertised in AUTOPILOT_VERSION.
CAP_MISSION_FLOAT = 1
CAP_PARAM_FLOAT = 2
CAP_PARAM_ENCODE_BYTEWISE = 16
CAP_MISSION_INT = 4
CAP_COMMAND_INT = 8
CAP_SET_POSITION_TARGET_LOCAL_NED = 128
CAP_SET_ATTITUDE_TARGET = 64
CAP_MAVLINK2 = 8192
CAPABILITIES = (
    CAP_MISSION_FLOAT
    | CAP_PARAM_FLOAT
    | CAP_PARAM_ENCODE_BYTEWISE
    | CAP_MISSION_INT
    | CAP_COMMAND_INT
    | CAP_SET_POSITION_TARGET_LOCAL_NED
    | CAP_SET_ATTITUDE_TARGET
    | CAP_MAVLINK2
)

FLIGHT_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255
"""Reported PX4 version v1.15.0, type 255 (official release), as QGC parses it."""


class FailsafeAction(IntEnum):
    """What a failsafe does, ordered by severity (PX4's failsafe framework ``Action``: its fallback to Position
    mode is milder than Hold)."""

    NONE = 0
    WARN = 1
    POSITION = 2
    HOLD = 3
    RTL = 4
    LAND = 5
    TERMINATE = 6
    DISARM = 7


FAILSAFE_NAMES = {
    FailsafeAction.WARN: "Warning",
    FailsafeAction.POSITION: "Position",
    FailsafeAction.HOLD: "Hold",
    FailsafeAction.RTL: "Return",
    FailsafeAction.LAND: "Land",
    FailsafeAction.TERMINATE: "Terminate",
    FailsafeAction.DISARM: "Disarm",
}

_A = FailsafeAction
# COM_OBL_RC_ACT: 0 Position mode (PX4's default, and what PX4 SIH c7e78c92ee does without RC: main 3, which the
# emulator flies as a hold), 1 Altitude and 2 Stabilized need sticks the emulator has not: Hold, as 5.
_OFFBOARD_LOSS = {0: _A.POSITION, 1: _A.HOLD, 2: _A.HOLD, 3: _A.RTL, 4: _A.LAND, 5: _A.HOLD, 6: _A.TERMINATE,
                  7: _A.DISARM}
DELAYED_ACTIONS = frozenset({_A.HOLD, _A.RTL, _A.LAND})
"""Failsafe actions PX4 delays by COM_FAIL_ACT_T (holding meanwhile) when their cause allows it (a data-link
loss does; Terminate and Disarm never wait)."""
# NAV_DLL_ACT (4 was a removed "auto recovery": PX4 treats unknown values as no action).
_DATA_LINK_LOSS = {1: _A.HOLD, 2: _A.RTL, 3: _A.LAND, 5: _A.TERMINATE, 6: _A.DISARM}
_GEOFENCE = {1: _A.WARN, 2: _A.HOLD, 3: _A.RTL, 4: _A.TERMINATE, 5: _A.LAND}


def offboard_loss_action(com_obl_rc_act: int) -> FailsafeAction:
    """COM_OBL_RC_ACT -> action (unknown values: Position, as PX4's default branch)."""
    return _OFFBOARD_LOSS.get(com_obl_rc_act, _A.POSITION)


def data_link_loss_action(nav_dll_act: int) -> FailsafeAction:
    """NAV_DLL_ACT -> action (0 and unknown values: none)."""
    return _DATA_LINK_LOSS.get(nav_dll_act, _A.NONE)


def geofence_action(gf_action: int) -> FailsafeAction:
    """GF_ACTION -> action (0: none)."""
    return _GEOFENCE.get(gf_action, _A.NONE)


class BatteryWarning(IntEnum):
    """PX4 battery warning levels (battery_status.warning); BATTERY_STATUS.charge_state is this + 1."""

    NONE = 0
    LOW = 1
    CRITICAL = 2
    EMERGENCY = 3


def battery_action(com_low_bat_act: int, level: BatteryWarning) -> FailsafeAction:
    """COM_LOW_BAT_ACT at a warning level, as PX4's Failsafe::fromBatteryWarningActParam:
    1 Return at critical and emergency, 2 Land at both, 3 Return at critical and Land at emergency,
    0 (and the low level always) a warning only."""
    if level <= BatteryWarning.LOW or com_low_bat_act not in (1, 2, 3):
        return _A.WARN if level > BatteryWarning.NONE else _A.NONE
    if com_low_bat_act == 2 or (com_low_bat_act == 3 and level == BatteryWarning.EMERGENCY):
        return _A.LAND
    return _A.RTL
