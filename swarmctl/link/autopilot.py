"""The autopilot seam: what differs between flying a PX4 and an ArduCopter vehicle over MAVLink.

The flight sequence (:mod:`swarmctl.runtime.flight`), the telemetry decoding and ``swarmctl fly`` ask a
vehicle's :class:`Autopilot` (:func:`for_profile`, from the profile's ``autopilot``) for everything that
is the autopilot's own: its MAV_AUTOPILOT, its mode names both ways, the mode of external control
(PX4 OFFBOARD, ArduCopter GUIDED) and when to enter it, the hold and land modes, the takeoff command,
the setpoint encodings, the failsafe parameters, the parameter encoding, and whether it must be asked
for telemetry and waited for until it can arm. Everything here is pure: message specs and command
requests, nothing is sent.

Setpoints: the formation is horizontal, north/east from the world's x/y, in each vehicle's local NED
frame (m, m/s, m/s^2). PX4 holds the altitude with a z position in the same setpoint. ArduCopter takes
no position together with a velocity or an acceleration (it would fly a position target), so the
altitude is held by a vertical correction computed here from the vehicle's own z and vz:
``vz = clip(ALT_GAIN (z_sp - z))`` with velocity setpoints, and ``az = clip(ALT_KP (z_sp - z) - ALT_KD vz)``
(a critically damped second-order loop at 1 rad/s) with acceleration setpoints.

ArduCopter integrates an acceleration into its velocity target, which the vehicle follows with a lag
(about 1/3 s in SITL: 1 m/s^2 for 3 s gives 2.6-2.7 m/s, the profile's ``velocity_time_constant``). The
swarm's controller expects its acceleration at once, so the adapter sends it with a lead of that lag,
``a = u + tau (u_k - u_(k-1)) / dt``: the velocity target then runs ``tau u`` ahead of the integral of
``u``, which the lag takes back. Velocity setpoints need no lead here: the agents already compensate a
first-order velocity loop of time constant ``velocity_time_constant``.
"""

from __future__ import annotations

import math
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from . import commands as cmds
from . import setpoints as sp
from .base import GROUND_SYSID, MessageSpec, VehicleAddress

MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12

Vertical = tuple[float, float] | None
"""The vehicle's own (z m NED down from home, vz m/s down) now, None when not known."""


class FailsafeSection(Protocol):
    """The profile's ``failsafe`` section (:class:`swarmctl.config.vehicle.FailsafeConfig`): times in s."""

    offboard_loss_timeout: float
    link_loss_timeout: int
    link_loss_action: str
    low_battery_action: str
    geofence_action: str

    def px4_params(self) -> dict[str, int | float]: ...


class Autopilot(Protocol):
    """One autopilot family's MAVLink dialect of flying (see the module docstring)."""

    name: str
    """``px4`` or ``ardupilot``, as the profile's ``autopilot``."""
    mav_autopilot: int
    """HEARTBEAT.autopilot it reports (MAV_AUTOPILOT)."""
    external_mode: str
    """The mode in which it flies the setpoints (OFFBOARD, GUIDED)."""
    hold_mode: str
    """The mode that holds where it is without setpoints or sticks."""
    land_mode: str
    control_before_arm: bool
    """Enter ``external_mode`` before arming (ArduCopter: its takeoff needs GUIDED); else after the takeoff,
    once setpoints stream (PX4: Offboard needs a live stream)."""
    streams_on_request: bool
    """It sends no telemetry until SET_MESSAGE_INTERVAL asks (ArduPilot): the position comes after the
    configuration, not before it."""
    arm_until_armable: bool
    """Arming is refused (FAILED) until its estimator is ready: ask again until the armable timeout."""
    param_bytewise: bool
    """INT32 parameters travel as their bytes in PARAM_VALUE's float (PX4), else as values (C-cast)."""

    def mode_name(self, custom_mode: int) -> str: ...

    def set_mode(self, mode: str) -> cmds.CommandRequest: ...

    def takeoff(self, home_amsl_m: float, altitude_m: float) -> cmds.CommandRequest:
        """Take off here to ``altitude_m`` above home (the home's altitude ``home_amsl_m``, m AMSL)."""
        ...

    def land(self) -> cmds.CommandRequest: ...

    def velocity_setpoint(
        self,
        velocity_xy: NDArray[np.float64],
        z_down_m: float,
        vertical: Vertical,
        time_boot_ms: int,
        target: VehicleAddress,
    ) -> MessageSpec: ...

    def acceleration_setpoint(
        self,
        accel_xy: NDArray[np.float64],
        z_down_m: float,
        vertical: Vertical,
        time_boot_ms: int,
        target: VehicleAddress,
    ) -> MessageSpec: ...

    def failsafe_params(self, failsafe: FailsafeSection) -> dict[str, int | float]:
        """The parameters (name -> value, in the order to set them) that realise the profile's failsafes."""
        ...

    def param_set(self, target: VehicleAddress, name: str, value: int | float) -> MessageSpec: ...

    def param_from_wire(self, value: float, param_type: int) -> float: ...


class Px4:
    """PX4: Offboard after the takeoff, takeoff altitude AMSL, z held by a position in the setpoint.

    With ``velocity_target`` (the profile's ``px4_acceleration: velocity_target``) an acceleration u is flown as
    a real PX4 flies it best: a velocity target v_t that integrates u, led by the
    vehicle's lag in realising an acceleration (``lag_s``, the profile's ``accel_lag``) and half a period,
    ``v_t = v_ref + (lag + T/2) u``, with ``u + drag v_t`` as feed-forward (3331; ``drag_per_s`` the profile's
    ``linear_drag``). PX4's velocity loop then closes on the vehicle's own velocity. An acceleration alone
    (3387) is open loop there: on PX4 SIH (drag 1 N per m/s on 1 kg) the swarm fell 60 m behind a target at
    1 m/s in 100 s; without the drag term its P-only velocity loop reached 64 % of each target (v lags v_t by
    drag v / MPC_XY_VEL_P_ACC). This is what ArduCopter does with an acceleration in GUIDED. ``max_speed``
    (m/s) bounds the velocity target. Without it (``raw``, the default) u goes alone (3387): the built-in
    emulator's PX4 flies that exactly as the paper's double integrator. One instance per vehicle.
    """

    name = "px4"
    mav_autopilot = MAV_AUTOPILOT_PX4
    external_mode = "OFFBOARD"
    hold_mode = "HOLD"
    land_mode = "LAND"
    control_before_arm = False
    streams_on_request = False
    arm_until_armable = False
    param_bytewise = True

    def __init__(self, max_speed: float = math.inf, lag_s: float = 0.0, drag_per_s: float = 0.0,
                 velocity_target: bool = True) -> None:
        self.velocity_target = velocity_target
        """False: an acceleration goes alone, as PX4's feed-forward (3387), as the built-in emulator flies it."""
        self.max_speed = float(max_speed)
        self.lag_s = float(lag_s)
        self.drag_per_s = float(drag_per_s)
        self._ref: tuple[int, tuple[float, float]] | None = None
        """(time_boot_ms, velocity target north/east m/s) at the start of the previous period."""

    def mode_name(self, custom_mode: int) -> str:
        return cmds.px4_mode_name(custom_mode)

    def set_mode(self, mode: str) -> cmds.CommandRequest:
        return cmds.set_mode(mode)

    def takeoff(self, home_amsl_m: float, altitude_m: float) -> cmds.CommandRequest:
        return cmds.takeoff(home_amsl_m + altitude_m)  # PX4's param 7 is AMSL

    def land(self) -> cmds.CommandRequest:
        return cmds.land()

    def velocity_setpoint(
        self,
        velocity_xy: NDArray[np.float64],
        z_down_m: float,
        vertical: Vertical,
        time_boot_ms: int,
        target: VehicleAddress,
    ) -> MessageSpec:
        return sp.velocity_setpoint(velocity_xy, z_down_m, time_boot_ms, target)

    def acceleration_setpoint(
        self,
        accel_xy: NDArray[np.float64],
        z_down_m: float,
        vertical: Vertical,
        time_boot_ms: int,
        target: VehicleAddress,
    ) -> MessageSpec:
        if not self.velocity_target:
            return sp.acceleration_setpoint(accel_xy, z_down_m, time_boot_ms, target)
        u = (float(accel_xy[0]), float(accel_xy[1]))
        last = self._ref
        v0 = (0.0, 0.0)  # a vehicle handed over (or back) hovers
        dt = 0.0
        if last is not None:
            dt = (int(time_boot_ms) - last[0]) * 1e-3
            if 0.0 < dt <= MAX_LEAD_GAP_S:
                v0 = _bounded((last[1][0] + u[0] * dt, last[1][1] + u[1] * dt), self.max_speed)
            else:
                dt = 0.0
        self._ref = (int(time_boot_ms), v0)
        lead = self.lag_s + 0.5 * (dt if dt > 0.0 else DEFAULT_PERIOD_S)
        v = _bounded((v0[0] + u[0] * lead, v0[1] + u[1] * lead), self.max_speed)
        d = self.drag_per_s
        return sp.velocity_accel_setpoint(v, (u[0] + d * v[0], u[1] + d * v[1]), z_down_m, time_boot_ms, target)

    def failsafe_params(self, failsafe: FailsafeSection) -> dict[str, int | float]:
        return failsafe.px4_params()

    def param_set(self, target: VehicleAddress, name: str, value: int | float) -> MessageSpec:
        return cmds.param_set(target, name, value)

    def param_from_wire(self, value: float, param_type: int) -> float:
        return cmds.param_from_wire(value, param_type)


COPTER_MODES: dict[str, int] = {
    "STABILIZE": 0,
    "ACRO": 1,
    "ALT_HOLD": 2,
    "AUTO": 3,
    "GUIDED": 4,
    "LOITER": 5,
    "RTL": 6,
    "CIRCLE": 7,
    "LAND": 9,
    "DRIFT": 11,
    "SPORT": 13,
    "FLIP": 14,
    "AUTOTUNE": 15,
    "POSHOLD": 16,
    "BRAKE": 17,
    "THROW": 18,
    "AVOID_ADSB": 19,
    "GUIDED_NOGPS": 20,
    "SMART_RTL": 21,
    "FLOWHOLD": 22,
    "FOLLOW": 23,
    "ZIGZAG": 24,
    "SYSTEMID": 25,
    "AUTOROTATE": 26,
    "AUTO_RTL": 27,
    "TURTLE": 28,
}
"""ArduCopter's flight modes by name (pymavlink's names) -> HEARTBEAT custom_mode."""
_COPTER_BY_NUMBER = {number: name for name, number in COPTER_MODES.items()}

ALT_GAIN = 1.0
"""1/s: vertical speed per metre of altitude error with velocity setpoints (ArduCopter's PSC_POSZ_P)."""
ALT_SPEED_MAX = 1.0
"""m/s: the largest vertical correction; the formation is flown level, this only holds the altitude."""
ALT_KP = 1.0
"""1/s^2: vertical acceleration per metre of altitude error with acceleration setpoints."""
ALT_KD = 2.0
"""1/s: vertical acceleration per m/s of vertical speed (with ALT_KP: critically damped at 1 rad/s)."""
ALT_ACCEL_MAX = 1.0
"""m/s^2: the largest vertical correction (ArduCopter's default WPNAV_ACCEL_Z is 1 m/s^2)."""
DEFAULT_PERIOD_S = 0.1
"""s: the period assumed for the first setpoint of a run of them (before a second one gives it)."""
MAX_LEAD_GAP_S = 0.5
"""s: acceleration setpoints further apart than this get no lead (the previous one is stale)."""


class ArduCopter:
    """ArduCopter: GUIDED before arming, NAV_TAKEOFF relative, velocity (3527) or acceleration (3135)
    setpoints with the altitude held by a vertical correction, C-cast parameters.

    ``accel_lag_s``: the lag with which the vehicle realises an acceleration (s; 0: no lead). One instance
    per vehicle: the lead remembers that vehicle's previous acceleration. ``max_accel`` (m/s^2, horizontal):
    the led acceleration is cut to it (a step of the command, the collision term's onset, would else ask
    several times the airframe's limit).
    """

    name = "ardupilot"
    mav_autopilot = MAV_AUTOPILOT_ARDUPILOTMEGA
    external_mode = "GUIDED"
    hold_mode = "BRAKE"  # LOITER would follow the sticks: without a transmitter, throttle 0 descends
    land_mode = "LAND"
    control_before_arm = True
    streams_on_request = True
    arm_until_armable = True
    param_bytewise = False

    def __init__(self, accel_lag_s: float = 0.0, max_accel: float = math.inf) -> None:
        self.accel_lag_s = float(accel_lag_s)
        self.max_accel = float(max_accel)
        self._last: tuple[int, tuple[float, float, float]] | None = None
        """(time_boot_ms, acceleration NED m/s^2) of the previous acceleration setpoint."""

    def mode_name(self, custom_mode: int) -> str:
        return _COPTER_BY_NUMBER.get(int(custom_mode), f"UNKNOWN({int(custom_mode)})")

    def set_mode(self, mode: str) -> cmds.CommandRequest:
        """DO_SET_MODE(CUSTOM_MODE_ENABLED, the mode's number)."""
        return cmds.CommandRequest(
            cmds.MAV_CMD_DO_SET_MODE, (float(cmds.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(COPTER_MODES[mode]))
        )

    def takeoff(self, home_amsl_m: float, altitude_m: float) -> cmds.CommandRequest:
        # Param 7 is m above home; the unused params are 0 (ArduPilot has no "unset" NaN for them).
        return cmds.CommandRequest(cmds.MAV_CMD_NAV_TAKEOFF, (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, float(altitude_m)))

    def land(self) -> cmds.CommandRequest:
        return self.set_mode(self.land_mode)

    def velocity_setpoint(
        self,
        velocity_xy: NDArray[np.float64],
        z_down_m: float,
        vertical: Vertical,
        time_boot_ms: int,
        target: VehicleAddress,
    ) -> MessageSpec:
        """3527: north/east velocity (2,) m/s and a vertical speed toward ``z_down_m`` (NED, m)."""
        vz = 0.0 if vertical is None else _clip(ALT_GAIN * (z_down_m - vertical[0]), ALT_SPEED_MAX)
        return sp.velocity_only_setpoint((float(velocity_xy[0]), float(velocity_xy[1]), vz), time_boot_ms, target)

    def acceleration_setpoint(
        self,
        accel_xy: NDArray[np.float64],
        z_down_m: float,
        vertical: Vertical,
        time_boot_ms: int,
        target: VehicleAddress,
    ) -> MessageSpec:
        """3135: north/east acceleration (2,) m/s^2 and a vertical one toward ``z_down_m`` (NED, m)."""
        az = 0.0
        if vertical is not None:
            az = _clip(ALT_KP * (z_down_m - vertical[0]) - ALT_KD * vertical[1], ALT_ACCEL_MAX)
        u = (float(accel_xy[0]), float(accel_xy[1]), az)
        sent = u
        last, self._last = self._last, (int(time_boot_ms), u)
        if last is not None and self.accel_lag_s > 0.0:
            dt = (int(time_boot_ms) - last[0]) * 1e-3
            if 0.0 < dt <= MAX_LEAD_GAP_S:  # after a gap (a rejoin, a lost step run) start afresh
                k = self.accel_lag_s / dt
                sent = tuple(x + k * (x - x0) for x, x0 in zip(u, last[1], strict=True))  # type: ignore[assignment]
                norm = math.hypot(sent[0], sent[1])
                if norm > self.max_accel:
                    scale = self.max_accel / norm
                    sent = (sent[0] * scale, sent[1] * scale, sent[2])
        return sp.acceleration_only_setpoint(sent, time_boot_ms, target)

    def failsafe_params(self, failsafe: FailsafeSection) -> dict[str, int | float]:
        """ArduCopter's equivalents. Its guided timeout always stops and holds: an ``offboard_loss_action``
        of land or return is left to the link-loss failsafe, which follows when the ground is silent."""
        fs = failsafe
        gcs = {"disabled": 0, "hold": 7, "return": 1, "land": 5}[fs.link_loss_action]  # 7: Brake or Land
        out: dict[str, int | float] = {"GUID_TIMEOUT": float(fs.offboard_loss_timeout)}
        if gcs:
            out["MAV_GCS_SYSID"] = GROUND_SYSID  # the GCS failsafe watches only this ground station's HEARTBEAT
        out["FS_GCS_ENABLE"] = gcs
        out["FS_GCS_TIMEOUT"] = float(fs.link_loss_timeout)
        out["BATT_FS_CRT_ACT"] = {"warning": 0, "return": 2, "land": 1}[fs.low_battery_action]
        # 4: Brake or Land (ArduCopter's hold); the fence itself (FENCE_ENABLE, FENCE_TYPE) is the operator's.
        out["FENCE_ACTION"] = {"warning": 0, "hold": 4, "return": 1, "land": 2}[fs.geofence_action]
        return out

    def param_set(self, target: VehicleAddress, name: str, value: int | float) -> MessageSpec:
        return cmds.param_set(target, name, value, bytewise=False)

    def param_from_wire(self, value: float, param_type: int) -> float:
        return float(value)


def _bounded(v: tuple[float, float], limit: float) -> tuple[float, float]:
    """``v`` scaled down to at most ``limit`` in norm."""
    norm = math.hypot(*v)
    return v if norm <= limit else (v[0] * limit / norm, v[1] * limit / norm)


def _clip(x: float, limit: float) -> float:
    return min(max(x, -limit), limit) if math.isfinite(x) else 0.0


PX4 = Px4()
ARDUCOPTER = ArduCopter()
"""An ArduCopter adapter without the acceleration lead (modes, encodings, parameters)."""


def for_profile(autopilot: str, accel_lag_s: float = 0.0, max_speed: float = math.inf,
                drag_per_s: float = 0.0, velocity_target: bool = False) -> Autopilot:
    """A vehicle's adapter from its profile's ``autopilot`` (``crazyflie`` flies the built-in emulator as
    PX4), the lag its acceleration targets are led by (s: ArduCopter's is the profile's
    ``velocity_time_constant``, PX4's its ``accel_lag``) and for PX4 the bound of its velocity target and the
    airframe's drag (the profile's ``max_speed`` and ``linear_drag``): a new instance, since each keeps that
    vehicle's state. :func:`for_vehicle` takes them from a profile."""
    if autopilot == "ardupilot":
        return ArduCopter(accel_lag_s)
    return Px4(max_speed, accel_lag_s, drag_per_s, velocity_target)


def for_vehicle(profile: Any) -> Autopilot:
    """A vehicle's adapter from its profile (:class:`swarmctl.config.vehicle.VehicleProfile`)."""
    if profile.autopilot == "ardupilot":
        return ArduCopter(profile.velocity_time_constant, profile.max_accel)
    return Px4(profile.max_speed, profile.accel_lag, profile.linear_drag,
               profile.px4_acceleration == "velocity_target")


__all__ = [
    "ARDUCOPTER",
    "COPTER_MODES",
    "PX4",
    "ArduCopter",
    "Autopilot",
    "Px4",
    "for_profile",
    "for_vehicle",
]
