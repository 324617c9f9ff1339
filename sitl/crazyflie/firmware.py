"""One simulated Crazyflie's firmware services: what it answers over CRTP and which setpoint it flies.

:class:`Firmware` is pure logic with an injected clock: the server (:mod:`.server`) hands it each
packet with the current time and the vehicle's state, sends what it returns, and asks it once per
physics tick for the setpoint (:meth:`Firmware.control`) and the log packets that are due.

Frames: the Crazyflie world frame of a motion-capture or LPS arena, x forward, y left, z up, m;
the server maps it onto the mission's NED world as x = north, y = -east, z = -down. Yaw is
degrees, counter-clockwise from x. Times are seconds since boot.

The services follow the firmware as cflib 0.1.34 sees it (protocol version 12):

* link echo and source (the version magic), the null packet;
* platform: protocol and firmware version, the pre-supervisor arming request;
* log: TOC (v1 and v2 commands), blocks (create, append, delete, start, stop, reset) and data;
* param: TOC, read, write, the misc channel's set-by-name, extended-type and default-value queries;
* memory: zero memories;
* commander: stop, velocity in the world frame (legacy and current), position, hover; the legacy
  roll/pitch/yaw-rate/thrust packet only with zero thrust (motors off: what cflib's close sends);
  the meta command "notify setpoint stop";
* high-level commander: takeoff, land, go-to (both encodings), stop;
* supervisor: state bits, arming, crash recovery, emergency stop and its watchdog (also the older
  localization-port variants);
* the commander watchdog: 0.5 s after the last setpoint the vehicle levels (no horizontal
  acceleration, vertical speed 0), after 2 s the motors stop; the high-level commander refreshes
  the setpoint while its planner flies, so the watchdog does not fire then;
* the emergency-stop watchdog: once notified, the motors stop (and the supervisor locks, reboot
  required) 1 s after the last notification.

Simplifications, said once: the high-level planner follows a quintic (zero speed and acceleration
at both ends) from where the vehicle is, where the firmware plans a 7th-order polynomial from its
last setpoint; attitude setpoints (roll/pitch/thrust, z-distance, full state) are not modelled and
are counted as unsupported.
"""

from __future__ import annotations

import errno
import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

from . import crtp
from .crtp import TocEntry

PROTOCOL_VERSION = 12
"""CRTP protocol version reported: the newest cflib 0.1.34 distinguishes (supervisor port, velocity
setpoint type 8, the v2 TOC and param commands)."""
FIRMWARE_VERSION = b"2025.02 swarmctl-sitl"
DEVICE_TYPE = b"Crazyflie 2.1 (swarmctl SITL)"

WATCHDOG_LEVEL_S = 0.5
"""COMMANDER_WDT_TIMEOUT_STABILIZE: without a fresh setpoint the vehicle levels."""
WATCHDOG_SHUTDOWN_S = 2.0
"""COMMANDER_WDT_TIMEOUT_SHUTDOWN: without a fresh setpoint the motors stop."""
EMERGENCY_WATCHDOG_S = 1.0
"""DEFAULT_EMERGENCY_STOP_WATCHDOG_TIMEOUT: motors stop this long after the last notification."""

PRIORITY_DISABLE, PRIORITY_HIGH_LEVEL, PRIORITY_CRTP = 0, 1, 2
"""Commander priorities: a setpoint is taken only at a priority >= the current one."""

LOG_TOC: tuple[TocEntry, ...] = (
    TocEntry("stateEstimate", "x", crtp.LOG_FLOAT),
    TocEntry("stateEstimate", "y", crtp.LOG_FLOAT),
    TocEntry("stateEstimate", "z", crtp.LOG_FLOAT),
    TocEntry("stateEstimate", "vx", crtp.LOG_FLOAT),
    TocEntry("stateEstimate", "vy", crtp.LOG_FLOAT),
    TocEntry("stateEstimate", "vz", crtp.LOG_FLOAT),
    TocEntry("stateEstimate", "yaw", crtp.LOG_FLOAT),
    TocEntry("pm", "vbat", crtp.LOG_FLOAT),
    TocEntry("pm", "batteryLevel", crtp.LOG_UINT8),
    TocEntry("pm", "state", crtp.LOG_INT8),
    TocEntry("supervisor", "info", crtp.LOG_UINT16),
    TocEntry("sys", "canfly", crtp.LOG_UINT8),
    TocEntry("sys", "isFlying", crtp.LOG_UINT8),
    TocEntry("sys", "isTumbled", crtp.LOG_UINT8),
)
"""The log variables (a subset of the firmware's, with its names and types)."""

PARAM_TOC: tuple[TocEntry, ...] = (
    TocEntry("commander", "enHighLevel", crtp.PARAM_UINT8),
    TocEntry("stabilizer", "estimator", crtp.PARAM_UINT8),
    TocEntry("stabilizer", "controller", crtp.PARAM_UINT8),
    TocEntry("kalman", "resetEstimation", crtp.PARAM_UINT8),
    TocEntry("locSrv", "extPosStdDev", crtp.PARAM_FLOAT),
    TocEntry("deck", "bcLighthouse4", crtp.PARAM_UINT8, read_only=True),
    TocEntry("deck", "bcLoco", crtp.PARAM_UINT8, read_only=True),
    TocEntry("deck", "bcFlow2", crtp.PARAM_UINT8, read_only=True),
)
"""The parameters (a subset of the firmware's)."""

PARAM_DEFAULTS: dict[str, float] = {
    "commander.enHighLevel": 0.0,  # some firmware versions ship 0: the backend writes 1 either way
    "stabilizer.estimator": 2.0,  # Kalman
    "stabilizer.controller": 1.0,  # PID
    "kalman.resetEstimation": 0.0,
    "locSrv.extPosStdDev": 0.01,
    "deck.bcLighthouse4": 0.0,
    "deck.bcLoco": 0.0,
    "deck.bcFlow2": 0.0,
}

_NAN3 = (math.nan, math.nan, math.nan)


class VehicleState(NamedTuple):
    """What the firmware's estimator knows, Crazyflie world frame (m, m/s, deg), and the battery."""

    position: tuple[float, float, float]
    velocity: tuple[float, float, float]
    yaw_deg: float
    battery_v: float
    battery_pct: float
    on_ground: bool


class Control(NamedTuple):
    """The setpoint the vehicle flies this tick, Crazyflie world frame: per axis a position (m), else a
    velocity (m/s), else an acceleration (m/s^2) (NaN: not set); yaw (deg, NaN: keep) or yaw rate
    (deg/s). ``motors`` False: the motors are stopped (it falls or rests)."""

    motors: bool
    pos: tuple[float, float, float] = _NAN3
    vel: tuple[float, float, float] = _NAN3
    acc: tuple[float, float, float] = _NAN3
    yaw_deg: float = math.nan
    yaw_rate_deg: float = 0.0


_NULL = Control(False)
_LEVEL = Control(True, vel=(math.nan, math.nan, 0.0), acc=(0.0, 0.0, math.nan))
"""The watchdog's levelled setpoint: x/y attitude level (no horizontal acceleration), vertical speed 0."""


@dataclass
class _Trajectory:
    """A high-level-commander segment: from ``start`` to ``goal`` (m) over ``duration`` s from ``t0``."""

    kind: str  # takeoff, land, go_to
    t0: float
    duration: float
    start: tuple[float, float, float]
    goal: tuple[float, float, float]
    yaw_deg: float

    def at(self, t: float) -> tuple[tuple[float, float, float], tuple[float, float, float], bool]:
        """Position, velocity and whether the segment is over at time ``t``."""
        if self.duration <= 0.0 or t >= self.t0 + self.duration:
            return self.goal, (0.0, 0.0, 0.0), True
        tau = max(0.0, (t - self.t0) / self.duration)
        s = tau**3 * (10.0 - 15.0 * tau + 6.0 * tau * tau)
        ds = 30.0 * tau * tau * (1.0 - tau) ** 2 / self.duration
        pos = tuple(a + s * (b - a) for a, b in zip(self.start, self.goal, strict=True))
        vel = tuple(ds * (b - a) for a, b in zip(self.start, self.goal, strict=True))
        return pos, vel, False  # type: ignore[return-value]


@dataclass
class _LogBlock:
    variables: list[tuple[int, int]] = field(default_factory=list)
    """(TOC index, fetch type code) in packet order."""
    period_s: float = 0.0
    started: bool = False
    next_due: float = 0.0

    def size(self) -> int:
        return sum(struct.calcsize(crtp.LOG_TYPES[t]) for _, t in self.variables)


@dataclass
class Counters:
    """What the firmware saw, for tests and the server's statistics."""

    packets_in: int = 0
    packets_out: int = 0
    setpoints: int = 0
    unsupported: dict[str, int] = field(default_factory=dict)

    def unsupported_one(self, what: str) -> None:
        self.unsupported[what] = self.unsupported.get(what, 0) + 1


class Firmware:
    """One Crazyflie's CRTP services, commander and watchdogs (see the module docstring).

    ``require_arming``: the motors run only after a supervisor arming request (the firmware built
    with CONFIG_MOTORS_REQUIRE_ARMING, as on the brushless Crazyflie); otherwise it arms itself
    (auto-arming, the brushed Crazyflie 2.x).
    """

    def __init__(self, *, require_arming: bool = False) -> None:
        self.require_arming = require_arming
        self.armed = not require_arming
        self.locked = False
        self.params: dict[str, float] = dict(PARAM_DEFAULTS)
        self.counters = Counters()
        self._log_items = [crtp.log_toc_item(e) for e in LOG_TOC]
        self._param_items = [crtp.param_toc_item(e) for e in PARAM_TOC]
        self._log_crc = crtp.toc_crc(self._log_items)
        self._param_crc = crtp.toc_crc(self._param_items)
        self._blocks: dict[int, _LogBlock] = {}
        # The commander's one setpoint slot (as the firmware's): what, since when, at which priority.
        self._setpoint: Control = _NULL
        self._setpoint_kind = "none"
        self._setpoint_t = -math.inf
        self._priority = PRIORITY_DISABLE
        self._trajectory: _Trajectory | None = None
        self._hl_finished = False
        self._estop_notified: float | None = None
        self._crashed = False

    # ------------------------------------------------------------------ state for the server

    @property
    def setpoint_kind(self) -> str:
        """What the vehicle flies: ``none``, ``stop``, ``velocity``, ``position``, ``hover``,
        ``takeoff``, ``land``, ``go_to``, ``level`` (watchdog) or ``locked``."""
        return self._setpoint_kind

    @property
    def hl_active(self) -> bool:
        """The high-level planner is producing setpoints (the commander watchdog cannot fire)."""
        return self._trajectory is not None and self.params["commander.enHighLevel"] >= 1.0

    def supervisor_bits(self, motors: bool) -> int:
        """The supervisor.info bit field (cflib's Supervisor.STATES)."""
        bits = 0
        if not self.locked and not self.armed:
            bits |= crtp.SUP_CAN_BE_ARMED
        if self.armed:
            bits |= crtp.SUP_IS_ARMED
        if not self.require_arming:
            bits |= crtp.SUP_AUTO_ARMED
        if self.armed and not self.locked:
            bits |= crtp.SUP_CAN_FLY
        if motors:
            bits |= crtp.SUP_IS_FLYING
        if self.locked:
            bits |= crtp.SUP_IS_LOCKED
        if self._crashed:
            bits |= crtp.SUP_IS_CRASHED
        if self.hl_active:
            bits |= crtp.SUP_HL_ACTIVE
        if self._hl_finished:
            bits |= crtp.SUP_HL_FINISHED
        if self.params["commander.enHighLevel"] < 1.0:
            bits |= crtp.SUP_HL_DISABLED
        return bits

    # ------------------------------------------------------------------ the commander

    def _set(self, sp: Control, kind: str, priority: int, now: float) -> bool:
        if priority < self._priority:
            return False
        self._setpoint, self._setpoint_kind, self._setpoint_t, self._priority = sp, kind, now, priority
        if priority > PRIORITY_HIGH_LEVEL:
            # A low-level setpoint disables the planner: it forgets its trajectory.
            self._trajectory = None
            self._hl_finished = False
        return True

    def control(self, now: float, state: VehicleState) -> Control:
        """The setpoint to fly at time ``now`` (s): the high-level planner's, the last low-level one,
        the watchdog's level or nothing (motors off)."""
        if self._estop_notified is not None and now > self._estop_notified + EMERGENCY_WATCHDOG_S:
            self.locked = True
        if self.locked:
            self._setpoint_kind = "locked"
            return _NULL
        traj = self._trajectory
        if traj is not None and self.params["commander.enHighLevel"] >= 1.0:
            pos, vel, done = traj.at(now)
            if done and traj.kind == "land":
                self._trajectory = None  # the planner idles after a landing: the watchdog stops the motors
                self._hl_finished = True
            else:
                self._hl_finished = done
                self._set(Control(True, pos=pos, vel=vel, yaw_deg=traj.yaw_deg), traj.kind, PRIORITY_HIGH_LEVEL, now)
        age = now - self._setpoint_t
        if age > WATCHDOG_SHUTDOWN_S:
            self._priority = PRIORITY_DISABLE
            self._setpoint_kind = "none" if self._setpoint_kind in ("none", "stop") else "shutdown"
            return _NULL
        sp = self._setpoint
        if age > WATCHDOG_LEVEL_S:
            self._priority = PRIORITY_DISABLE
            if sp.motors:
                self._setpoint_kind = "level"
                sp = _LEVEL
        if not self.armed:
            return _NULL
        return sp

    def _commander(self, data: bytes, now: float, state: VehicleState) -> None:
        """Generic commander setpoints (port 7, channel 0), Crazyflie world frame."""
        kind = data[0]
        c = self.counters
        if kind == crtp.SP_STOP:
            self._set(_NULL, "stop", PRIORITY_CRTP, now)
        elif kind in (crtp.SP_VELOCITY_WORLD, crtp.SP_VELOCITY_WORLD_LEGACY) and len(data) >= 17:
            vx, vy, vz, rate = struct.unpack_from("<ffff", data, 1)
            if kind == crtp.SP_VELOCITY_WORLD_LEGACY:
                rate = -rate  # the legacy packet's yaw rate has the opposite sign
            self._set(Control(True, vel=(vx, vy, vz), yaw_rate_deg=rate), "velocity", PRIORITY_CRTP, now)
        elif kind == crtp.SP_POSITION and len(data) >= 17:
            x, y, z, yaw = struct.unpack_from("<ffff", data, 1)
            self._set(Control(True, pos=(x, y, z), yaw_deg=yaw), "position", PRIORITY_CRTP, now)
        elif kind in (crtp.SP_HOVER, crtp.SP_HOVER_LEGACY) and len(data) >= 17:
            vx, vy, rate, height = struct.unpack_from("<ffff", data, 1)
            if kind == crtp.SP_HOVER_LEGACY:
                rate = -rate
            yaw = math.radians(state.yaw_deg)  # body-frame velocity: rotate it into the world
            wx = vx * math.cos(yaw) - vy * math.sin(yaw)
            wy = vx * math.sin(yaw) + vy * math.cos(yaw)
            sp = Control(True, pos=(math.nan, math.nan, height), vel=(wx, wy, math.nan), yaw_rate_deg=rate)
            self._set(sp, "hover", PRIORITY_CRTP, now)
        else:
            c.unsupported_one(f"setpoint type {kind}")
            return
        c.setpoints += 1

    def _notify_stop(self, data: bytes, now: float) -> None:
        """Meta command: the low-level setpoints end; the current one stays valid ``remain`` ms, and any
        source (the high-level commander) may take over at once."""
        if len(data) >= 5 and data[0] == crtp.META_NOTIFY_SETPOINT_STOP:
            (remain_ms,) = struct.unpack_from("<I", data, 1)
            self._setpoint_t = min(self._setpoint_t, now - WATCHDOG_SHUTDOWN_S + remain_ms / 1000.0)
            self._priority = PRIORITY_DISABLE

    def _high_level(self, data: bytes, now: float, state: VehicleState) -> None:
        cmd = data[0]
        here = state.position
        c = self.counters
        if cmd in (crtp.HL_TAKEOFF_2, crtp.HL_LAND_2) and len(data) >= 15:
            _, _, height, yaw, use_current, duration = struct.unpack_from("<BBff?f", data)
            if cmd == crtp.HL_TAKEOFF_2 and self._trajectory is not None and self._trajectory.kind != "land":
                c.unsupported_one("takeoff while flying")  # the planner refuses a takeoff in flight
                return
            yaw_deg = state.yaw_deg if use_current else math.degrees(yaw)
            kind = "takeoff" if cmd == crtp.HL_TAKEOFF_2 else "land"
            self._start(kind, now, duration, here, (here[0], here[1], height), yaw_deg)
        elif cmd in (crtp.HL_GO_TO, crtp.HL_GO_TO_2):
            fmt = "<BBBfffff" if cmd == crtp.HL_GO_TO else "<BBBBfffff"
            if len(data) < struct.calcsize(fmt):
                return
            values = struct.unpack_from(fmt, data)
            relative = bool(values[2])
            x, y, z, yaw, duration = values[-5:]
            goal = (here[0] + x, here[1] + y, here[2] + z) if relative else (x, y, z)
            yaw_deg = state.yaw_deg + math.degrees(yaw) if relative else math.degrees(yaw)
            self._start("go_to", now, duration, here, goal, yaw_deg)
        elif cmd == crtp.HL_STOP:
            self._trajectory = None
            self._hl_finished = False
            self._set(_NULL, "stop", PRIORITY_HIGH_LEVEL, now)
        elif cmd == crtp.HL_SET_GROUP_MASK:
            pass  # one vehicle per personality: every group is ours
        else:
            c.unsupported_one(f"high-level command {cmd}")

    def _start(
        self,
        kind: str,
        now: float,
        duration: float,
        start: tuple[float, float, float],
        goal: tuple[float, float, float],
        yaw_deg: float,
    ) -> None:
        if self.params["commander.enHighLevel"] < 1.0:
            self.counters.unsupported_one("high-level commander disabled (commander.enHighLevel = 0)")
            return
        self._trajectory = _Trajectory(kind, now, max(0.0, float(duration)), start, goal, yaw_deg)
        self._hl_finished = False

    # ------------------------------------------------------------------ packets

    def handle(self, datagram: bytes, now: float, state: VehicleState) -> list[bytes]:
        """Answer one datagram received at ``now`` (s); returns the datagrams to send back."""
        pkt = crtp.decode(datagram)
        if pkt is None:
            return []
        self.counters.packets_in += 1
        port, ch, data = pkt
        out: list[bytes] = []
        if port == crtp.PORT_LINK:
            if ch == crtp.LINK_ECHO:
                out.append(crtp.encode(port, ch, data))
            elif ch == crtp.LINK_SOURCE:
                out.append(crtp.encode(port, ch, crtp.LINK_MAGIC))
            elif ch == 3:
                out.append(crtp.NULL_PACKET)
        elif not data:
            pass  # every other service needs a command byte
        elif port == crtp.PORT_PLATFORM:
            out += self._platform(ch, data, now)
        elif port == crtp.PORT_LOG:
            out += self._log(ch, data, now)
        elif port == crtp.PORT_PARAM:
            out += self._param(ch, data)
        elif port == crtp.PORT_MEM:
            if ch == crtp.MEM_INFO and data[0] == crtp.MEM_INFO_NUMBER:
                out.append(crtp.encode(port, ch, bytes((crtp.MEM_INFO_NUMBER, 0))))
        elif port == crtp.PORT_COMMANDER_GENERIC:
            if ch == crtp.GENERIC_SETPOINT:
                self._commander(data, now, state)
            elif ch == crtp.GENERIC_META:
                self._notify_stop(data, now)
        elif port == crtp.PORT_COMMANDER:
            if len(data) >= 14 and struct.unpack_from("<fffH", data)[3] == 0:
                self._set(_NULL, "stop", PRIORITY_CRTP, now)  # thrust 0: what cflib's close_link sends
            else:
                self.counters.unsupported_one("roll/pitch/yaw-rate/thrust setpoint")
        elif port == crtp.PORT_SETPOINT_HL:
            self._high_level(data, now, state)
        elif port == crtp.PORT_SUPERVISOR:
            out += self._supervisor(ch, data, now)
        elif port == crtp.PORT_LOCALIZATION:
            if ch == crtp.LOC_GENERIC and data[0] == crtp.LOC_EMERGENCY_STOP:
                self.locked = True
            elif ch == crtp.LOC_GENERIC and data[0] == crtp.LOC_EMERGENCY_STOP_WATCHDOG:
                self._estop_notified = now
            # External positions (channel 0, generic EXT_POSE): the estimate here is the truth already.
        self.counters.packets_out += len(out)
        return out

    def _platform(self, ch: int, data: bytes, now: float) -> list[bytes]:
        port = crtp.PORT_PLATFORM
        if ch == crtp.PLATFORM_VERSION:
            if data[0] == crtp.VERSION_GET_PROTOCOL:
                return [crtp.encode(port, ch, bytes((crtp.VERSION_GET_PROTOCOL, PROTOCOL_VERSION)))]
            if data[0] == crtp.VERSION_GET_FIRMWARE:
                return [crtp.encode(port, ch, bytes((crtp.VERSION_GET_FIRMWARE,)) + FIRMWARE_VERSION)]
            if data[0] == crtp.VERSION_GET_DEVICE_TYPE:
                return [crtp.encode(port, ch, bytes((crtp.VERSION_GET_DEVICE_TYPE,)) + DEVICE_TYPE)]
        elif ch == crtp.PLATFORM_COMMAND and data[0] == crtp.PLATFORM_REQUEST_ARMING and len(data) >= 2:
            self._arm(bool(data[1]), now)
        return []

    def _arm(self, do_arm: bool, now: float) -> bool:
        if do_arm and self.locked:
            return False
        if not do_arm:
            self._set(_NULL, "stop", PRIORITY_CRTP, now)
            if not self.require_arming:
                return True  # auto-arming arms again at once: a disarm only stops the motors
        self.armed = do_arm
        return True

    def _supervisor(self, ch: int, data: bytes, now: float) -> list[bytes]:
        port, cmd = crtp.PORT_SUPERVISOR, data[0]
        reply = cmd | crtp.SUP_RESPONSE
        if ch == crtp.SUPERVISOR_INFO and cmd == crtp.SUP_GET_STATE:
            motors = self._setpoint.motors and self.armed and not self.locked
            return [crtp.encode(port, ch, struct.pack("<BH", reply, self.supervisor_bits(motors)))]
        if ch != crtp.SUPERVISOR_COMMAND:
            return []
        if cmd == crtp.SUP_ARM and len(data) >= 2:
            ok = self._arm(bool(data[1]), now)
            return [crtp.encode(port, ch, bytes((reply, ok, self.armed)))]
        if cmd == crtp.SUP_RECOVER:
            self._crashed = False
            return [crtp.encode(port, ch, bytes((reply, 1, 1)))]
        if cmd == crtp.SUP_EMERGENCY_STOP:
            self.locked = True
        elif cmd == crtp.SUP_EMERGENCY_STOP_WATCHDOG:
            self._estop_notified = now
        return []

    # ------------------------------------------------------------------ tables of contents, log, param

    def _toc(self, port: int, data: bytes, items: Sequence[bytes], crc: int) -> list[bytes]:
        cmd = data[0]
        if cmd == crtp.TOC_INFO_V2:
            return [crtp.encode(port, crtp.TOC_CHANNEL, crtp.toc_info_v2(len(items), crc))]
        if cmd == crtp.TOC_ITEM_V2 and len(data) >= 3:
            (index,) = struct.unpack_from("<H", data, 1)
            if index < len(items):
                return [crtp.encode(port, crtp.TOC_CHANNEL, crtp.toc_item_v2(index, items[index]))]
        elif cmd == crtp.TOC_INFO_V1:
            info = struct.pack("<BBIBB", crtp.TOC_INFO_V1, len(items), crc, crtp.LOG_MAX_BLOCKS, crtp.LOG_MAX_VARIABLES)
            return [crtp.encode(port, crtp.TOC_CHANNEL, info)]
        elif cmd == crtp.TOC_ITEM_V1 and len(data) >= 2 and data[1] < len(items):
            return [crtp.encode(port, crtp.TOC_CHANNEL, bytes((crtp.TOC_ITEM_V1, data[1])) + items[data[1]])]
        return []

    def _log(self, ch: int, data: bytes, now: float) -> list[bytes]:
        port = crtp.PORT_LOG
        if ch == crtp.TOC_CHANNEL:
            return self._toc(port, data, self._log_items, self._log_crc)
        if ch != crtp.LOG_SETTINGS:
            return []
        cmd = data[0]
        if cmd == crtp.LOG_RESET:
            self._blocks.clear()
            return [crtp.encode(port, ch, bytes((cmd, 0, 0)))]
        if len(data) < 2:
            return []
        block_id = data[1]

        def answer(err: int) -> list[bytes]:
            return [crtp.encode(port, ch, bytes((cmd, block_id, err)))]

        if cmd in (crtp.LOG_CREATE, crtp.LOG_CREATE_V2, crtp.LOG_APPEND, crtp.LOG_APPEND_V2):
            create = cmd in (crtp.LOG_CREATE, crtp.LOG_CREATE_V2)
            v2 = cmd in (crtp.LOG_CREATE_V2, crtp.LOG_APPEND_V2)
            if create and block_id in self._blocks:
                return answer(errno.EEXIST)
            if create and len(self._blocks) >= crtp.LOG_MAX_BLOCKS:
                return answer(errno.ENOMEM)
            if not create and block_id not in self._blocks:
                return answer(errno.ENOENT)
            parsed = self._log_variables(data[2:], v2)
            if parsed is None:
                return answer(errno.ENOENT)
            block = self._blocks.get(block_id, _LogBlock())
            candidate = _LogBlock(block.variables + parsed, block.period_s, block.started, block.next_due)
            if candidate.size() > crtp.LOG_MAX_DATA:
                return answer(errno.E2BIG)
            self._blocks[block_id] = candidate
            return answer(0)
        if cmd == crtp.LOG_DELETE:
            return answer(0 if self._blocks.pop(block_id, None) is not None else errno.ENOENT)
        if cmd == crtp.LOG_START and len(data) >= 3:
            blk = self._blocks.get(block_id)
            if blk is None:
                return answer(errno.ENOENT)
            blk.period_s = max(1, data[2]) * 0.01  # in 10 ms units
            blk.started, blk.next_due = True, now
            return answer(0)
        if cmd == crtp.LOG_STOP:
            blk = self._blocks.get(block_id)
            if blk is None:
                return answer(errno.ENOENT)
            blk.started = False
            return answer(0)
        return answer(errno.ENOEXEC)

    @staticmethod
    def _log_variables(data: bytes, v2: bool) -> list[tuple[int, int]] | None:
        """(TOC index, fetch type) of the variables of a create/append packet; None for an unknown
        variable or type."""
        step = 3 if v2 else 2
        out = []
        for k in range(0, len(data) - step + 1, step):
            types = data[k]
            index = struct.unpack_from("<H", data, k + 1)[0] if v2 else data[k + 1]
            fetch, stored = types & 0x0F, types >> 4
            if stored not in crtp.LOG_TYPES or index >= len(LOG_TOC) or fetch not in crtp.LOG_TYPES:
                return None  # raw memory addresses (cflib's add_memory) are not emulated
            out.append((index, fetch))
        return out

    def due_logs(self, now: float, values: Sequence[float]) -> list[bytes]:
        """Log-data packets due at ``now`` (s); ``values`` are the LOG_TOC variables' current values."""
        out = []
        stamp = struct.pack("<I", int(now * 1000.0) & 0xFFFFFF)[:3]  # ms since boot, 24 bits
        for block_id, blk in self._blocks.items():
            if not blk.started or now + 1e-9 < blk.next_due:
                continue
            # Keep the schedule (a late tick does not shift every later packet), but never burst.
            blk.next_due = max(blk.next_due + blk.period_s, now + 0.5 * blk.period_s)
            payload = bytearray((block_id,)) + stamp
            for index, fetch in blk.variables:
                fmt = crtp.LOG_TYPES[fetch]
                value = values[index]
                if fmt[-1] in "fe":
                    payload += struct.pack(fmt, value)
                else:
                    lo, hi = _int_range(fmt)
                    payload += struct.pack(fmt, min(hi, max(lo, int(round(value)))))
            out.append(crtp.encode(crtp.PORT_LOG, crtp.LOG_DATA, bytes(payload)))
        self.counters.packets_out += len(out)
        return out

    def _param(self, ch: int, data: bytes) -> list[bytes]:
        port = crtp.PORT_PARAM
        if ch == crtp.TOC_CHANNEL:
            return self._toc(port, data, self._param_items, self._param_crc)
        if ch == crtp.PARAM_READ and len(data) >= 2:
            (index,) = struct.unpack_from("<H", data)
            if index >= len(PARAM_TOC):
                return [crtp.encode(port, ch, data[:2] + bytes((errno.ENOENT,)))]
            return [crtp.encode(port, ch, data[:2] + b"\0" + self._param_bytes(index))]
        if ch == crtp.PARAM_WRITE and len(data) >= 3:
            (index,) = struct.unpack_from("<H", data)
            if index >= len(PARAM_TOC):
                return []
            entry = PARAM_TOC[index]
            fmt = crtp.PARAM_TYPES[entry.ctype]
            if not entry.read_only and len(data) >= 2 + struct.calcsize(fmt):
                self.params[entry.full_name] = float(struct.unpack_from(fmt, data, 2)[0])
            return [crtp.encode(port, ch, data[:2] + self._param_bytes(index))]
        if ch == crtp.PARAM_MISC:
            return self._param_misc(data)
        return []

    def _param_bytes(self, index: int) -> bytes:
        entry = PARAM_TOC[index]
        fmt = crtp.PARAM_TYPES[entry.ctype]
        value = self.params[entry.full_name]
        return struct.pack(fmt, value if fmt[-1] in "fed" else int(value))

    def _param_misc(self, data: bytes) -> list[bytes]:
        port, ch, cmd = crtp.PORT_PARAM, crtp.PARAM_MISC, data[0]
        if cmd == 0:  # set by name: group\0name\0, type, value; cflib expects no answer
            parts = data[1:].split(b"\0", 2)
            if len(parts) == 3 and parts[2]:
                name = f"{parts[0].decode('ascii', 'replace')}.{parts[1].decode('ascii', 'replace')}"
                kind, raw = parts[2][0], parts[2][1:]
                fmt = crtp.PARAM_TYPES.get(kind & 0x0F)
                entry = next((e for e in PARAM_TOC if e.full_name == name), None)
                if fmt is not None and entry is not None and not entry.read_only and len(raw) >= struct.calcsize(fmt):
                    self.params[name] = float(struct.unpack_from(fmt, raw)[0])
            return []
        if len(data) < 3:
            return []
        (index,) = struct.unpack_from("<H", data, 1)
        known = index < len(PARAM_TOC)
        if cmd == 2:  # extended type, v1: [cmd, id, type]
            return [crtp.encode(port, ch, data[:3] + b"\0")]
        if cmd == 7:  # extended type, v2: [cmd, id, status, type]
            return [crtp.encode(port, ch, data[:3] + (b"\0\0" if known else bytes((errno.ENOENT,))))]
        if cmd in (6, 8):  # default value, v1 / v2
            if not known:
                return [crtp.encode(port, ch, data[:3] + bytes((errno.ENOENT,)))]
            entry = PARAM_TOC[index]
            fmt = crtp.PARAM_TYPES[entry.ctype]
            default = PARAM_DEFAULTS[entry.full_name]
            value = struct.pack(fmt, default if fmt[-1] in "fed" else int(default))
            return [crtp.encode(port, ch, data[:3] + (b"\0" if cmd == 8 else b"") + value)]
        if cmd in (3, 4, 5):  # persistent storage: none of these parameters is persistent
            return [crtp.encode(port, ch, data[:3] + bytes((errno.ENOENT,)))]
        return []


def _int_range(fmt: str) -> tuple[int, int]:
    bits = struct.calcsize(fmt) * 8
    if fmt[-1].isupper():
        return 0, (1 << bits) - 1
    return -(1 << (bits - 1)), (1 << (bits - 1)) - 1
