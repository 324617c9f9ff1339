"""PX4 parameters the emulator serves over the parameter protocol and that its physics reads.

Values are stored per vehicle in one float64 array ``(n, n_params)`` so the vectorised physics can read
a whole column at once. INT32 parameters travel PX4-style *bytewise*: the four bytes of the integer are
sent as the bits of PARAM_VALUE's float.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

PARAM_TYPE_INT32 = 6  # MAV_PARAM_TYPE_INT32
PARAM_TYPE_REAL32 = 9  # MAV_PARAM_TYPE_REAL32


@dataclass(frozen=True)
class ParamDef:
    """One parameter: name (≤ 16 chars), type, PX4 default and the accepted range."""

    name: str
    type: int
    default: float
    minimum: float
    maximum: float
    description: str


def _f(name: str, default: float, lo: float, hi: float, doc: str) -> ParamDef:
    return ParamDef(name, PARAM_TYPE_REAL32, default, lo, hi, doc)


def _i(name: str, default: int, lo: int, hi: int, doc: str) -> ParamDef:
    return ParamDef(name, PARAM_TYPE_INT32, float(default), float(lo), float(hi), doc)


# Defaults are PX4's (v1.15). MAV_SYS_ID's default is replaced per vehicle.
PARAM_DEFS: tuple[ParamDef, ...] = (
    _i("MAV_SYS_ID", 1, 1, 250, "MAVLink system id (read only here: changing it needs a reboot)"),
    _i("MAV_COMP_ID", 1, 1, 250, "MAVLink component id"),
    _i("MAV_TYPE", 2, 0, 100, "MAV_TYPE (2 quadrotor)"),
    _i("SYS_AUTOSTART", 10015, 0, 9999999, "airframe id (10015 SITL iris)"),
    _f("MIS_TAKEOFF_ALT", 2.5, 0.0, 1000.0, "takeoff altitude above home, m"),
    _f("MPC_TKO_SPEED", 1.5, 0.1, 5.0, "takeoff climb speed, m/s"),
    _f("MPC_LAND_SPEED", 0.7, 0.1, 5.0, "landing descent speed, m/s"),
    _f("MPC_XY_VEL_MAX", 12.0, 0.0, 20.0, "maximum horizontal speed, m/s"),
    _f("MPC_XY_CRUISE", 5.0, 0.0, 20.0, "horizontal speed in RTL, m/s"),
    _f("MPC_Z_VEL_MAX_UP", 3.0, 0.5, 8.0, "maximum climb speed, m/s"),
    _f("MPC_Z_VEL_MAX_DN", 1.5, 0.5, 4.0, "maximum descent speed, m/s"),
    _f("MPC_ACC_HOR_MAX", 5.0, 0.0, 15.0, "maximum horizontal acceleration, m/s^2"),
    _f("MPC_ACC_UP_MAX", 4.0, 0.0, 15.0, "maximum upward acceleration, m/s^2"),
    _f("MPC_ACC_DOWN_MAX", 3.0, 0.0, 15.0, "maximum downward acceleration, m/s^2"),
    _f("MPC_XY_P", 0.95, 0.0, 2.0, "horizontal position gain, 1/s"),
    _f("MPC_Z_P", 1.0, 0.0, 2.0, "vertical position gain, 1/s"),
    _f("MPC_YAWRAUTO_MAX", 45.0, 0.0, 360.0, "maximum yaw rate in auto/offboard, deg/s"),
    _f("COM_OF_LOSS_T", 1.0, 0.0, 60.0, "offboard setpoint timeout before failsafe, s"),
    _i(
        "COM_OBL_RC_ACT",
        0,
        0,
        7,
        "offboard-loss action (0 Position, 1, 2, 5 Hold, 3 Return, 4 Land, 6 Terminate, 7 Disarm)",
    ),
    _f("COM_DISARM_LAND", 2.0, -1.0, 20.0, "auto-disarm delay after landing, s (<= 0 off)"),
    _f("COM_DISARM_PRFLT", 10.0, -1.0, 30.0, "auto-disarm delay when armed but not taking off, s (<= 0 off)"),
    _i("COM_RCL_EXCEPT", 0, 0, 31, "RC-loss exceptions (stored only)"),
    _i("COM_DL_LOSS_T", 10, 5, 300, "GCS data-link loss timeout (no GCS HEARTBEAT), s"),
    _i("NAV_DLL_ACT", 0, 0, 6, "GCS-loss action (0 disabled, 1 Hold, 2 Return, 3 Land, 5 Terminate, 6 Disarm)"),
    _f("COM_FAIL_ACT_T", 5.0, 0.0, 25.0, "failsafe-action delay: a data-link loss holds this long first, s"),
    _f("RTL_RETURN_ALT", 60.0, 0.0, 150.0, "minimum RTL return altitude above home, m"),
    _i(
        "COM_LOW_BAT_ACT",
        0,
        0,
        3,
        "battery failsafe (0 warning, 1 Return, 2 Land, 3 Return at critical / Land at emergency)",
    ),
    _f("BAT_LOW_THR", 0.15, 0.12, 0.5, "low battery threshold, fraction of capacity"),
    _f("BAT_CRIT_THR", 0.07, 0.05, 0.5, "critical battery threshold, fraction (arming refused below)"),
    _f("BAT_EMERGEN_THR", 0.05, 0.03, 0.5, "emergency battery threshold, fraction"),
    _i("GF_ACTION", 2, 0, 5, "geofence breach action (0 none, 1 warning, 2 Hold, 3 Return, 4 Terminate, 5 Land)"),
    _f("GF_MAX_HOR_DIST", 0.0, 0.0, 10000.0, "maximum horizontal distance from home, m (0 off)"),
    _f("GF_MAX_VER_DIST", 0.0, 0.0, 10000.0, "maximum height above home, m (0 off)"),
)

PARAM_INDEX: dict[str, int] = {p.name: i for i, p in enumerate(PARAM_DEFS)}


def int_to_wire(value: int) -> float:
    """Bytewise encoding of an INT32 into PARAM_VALUE.param_value."""
    return float(struct.unpack("<f", struct.pack("<i", int(value)))[0])


def wire_to_int(value: float) -> int:
    """Inverse of :func:`int_to_wire`."""
    return int(struct.unpack("<i", struct.pack("<f", value))[0])


class ParamTable:
    """Parameter values of all vehicles, ``values[i, PARAM_INDEX[name]]``."""

    def __init__(
        self,
        n: int,
        sysids: Sequence[int],
        overrides: Mapping[str, float] | None = None,
        per_vehicle: Sequence[Mapping[str, float] | None] | None = None,
    ) -> None:
        self.defs = PARAM_DEFS
        self.version = 0
        """Bumped by every change, so per-tick consumers can cache what they derive from the values."""
        self.values = np.array([[p.default for p in PARAM_DEFS]] * n, dtype=np.float64).reshape(
            n, len(PARAM_DEFS)
        )
        self.values[:, PARAM_INDEX["MAV_SYS_ID"]] = np.asarray(sysids, dtype=np.float64)
        for name, value in (overrides or {}).items():
            self.values[:, self.index(name)] = self.clamp(name, value)
        for i, extra in enumerate(per_vehicle or ()):
            for name, value in (extra or {}).items():
                self.values[i, self.index(name)] = self.clamp(name, value)

    @property
    def count(self) -> int:
        return len(self.defs)

    def index(self, name: str) -> int:
        try:
            return PARAM_INDEX[name]
        except KeyError:
            raise KeyError(f"unknown parameter {name!r}") from None

    def column(self, name: str) -> np.ndarray:
        """View of one parameter for every vehicle, shape (n,)."""
        return self.values[:, PARAM_INDEX[name]]

    def get(self, vehicle: int, name: str) -> float:
        return float(self.values[vehicle, self.index(name)])

    def clamp(self, name: str, value: float) -> float:
        p = self.defs[self.index(name)]
        if p.type == PARAM_TYPE_INT32:
            value = float(round(value))
        return float(min(max(value, p.minimum), p.maximum))

    def set(self, vehicle: int, name: str, value: float) -> float:
        """Set a value (clamped to the parameter's range); returns the stored value."""
        stored = self.clamp(name, value)
        self.values[vehicle, self.index(name)] = stored
        self.version += 1
        return stored

    def set_from_wire(self, vehicle: int, name: str, wire_value: float) -> float | None:
        """Apply a PARAM_SET value as carried on the wire; None if it cannot be decoded (NaN float)."""
        p = self.defs[self.index(name)]
        if p.type == PARAM_TYPE_INT32:
            value = float(wire_to_int(wire_value))
        else:
            if not math.isfinite(wire_value):
                return None
            value = float(wire_value)
        return self.set(vehicle, name, value)

    def wire_value(self, vehicle: int, index: int) -> float:
        """PARAM_VALUE.param_value of parameter ``index`` of a vehicle."""
        p = self.defs[index]
        value = float(self.values[vehicle, index])
        return int_to_wire(int(value)) if p.type == PARAM_TYPE_INT32 else value
