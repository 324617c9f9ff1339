"""PX4-compatible multi-vehicle MAVLink 2 emulator: one process, one event loop, N vehicles.

Each vehicle looks like one PX4 SITL instance on the wire (see docs/sitl.md): its own sysid, UDP
ports, HEARTBEAT/telemetry streams, command/parameter/offboard protocols and flight-mode state
machine. Physics and mode logic are vectorised over the vehicle axis; telemetry of one message type
is encoded for all due vehicles at once and the packets of one link are sent together in few
datagrams, as PX4 does.

Each vehicle has a personality (``EmulatorConfig.autopilots``): PX4, or ArduCopter
(:mod:`sitl.mavlink.ardupilot`: its modes, parameters, streams, arming delay and GUIDED rules on the wire,
the same internal state machine and physics underneath).

Frames: each vehicle's local NED frame has its origin at its own home (spawn point); the common
world frame (x north, y east, z down, m) is only seen by the owner (``positions_world``) and the
sensor hook. Times: one simulated clock in integer microseconds since start; every timestamp on
the wire comes from it.
"""

from __future__ import annotations

import logging
import math
import os
import select
import selectors
import socket
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, NamedTuple

import numpy as np

from sitl.mavlink import ardupilot as ap
from sitl.mavlink import px4
from sitl.mavlink.ardupilot import CopterMode, GuidedSub
from sitl.mavlink.codec import Codec, Inbound, MessageSpec
from sitl.mavlink.config import ClockMode, EmulatorConfig, profile_limits, spawn_array
from sitl.mavlink.params import PARAM_DEFS, ParamTable
from sitl.mavlink.physics import Limits, PointMassSwarm, _zero_nan, wrap_pi
from sitl.mavlink.px4 import MODE_INDEX, BatteryWarning, FailsafeAction, Mode, SystemStatus
from sitl.mavlink.sensing import (
    OBSTACLE_FRAME,
    OBSTACLE_SENSOR_TYPE,
    SECTOR_DEG,
    RangeTable,
    SwarmSensorFrame,
    SwarmSensorProvider,
    obstacle_distances,
)
from swarmctl.link import signing
from swarmctl.link.transport import MAX_DATAGRAM  # also under MAVSDK's receive buffer
from swarmctl.link.transport import datagrams as _pack
from swarmctl.mavlink import dialect as swarm_dialect

_log = logging.getLogger(__name__)

try:  # UWB_RANGE_SET rows from a RangeTable, the stream schedule and the framing of what a tick sends, in
    # one compiled pass each (numba)
    from sitl.mavlink.codec_kernel import due_streams as _due_streams
    from sitl.mavlink.codec_kernel import frame_staged as _frame_staged
    from sitl.mavlink.codec_kernel import pack_bounds as _pack_bounds
    from sitl.mavlink.codec_kernel import range_set_rows as _range_set_rows
except ImportError:  # pragma: no cover - numba is optional
    _range_set_rows = _due_streams = _frame_staged = _pack_bounds = None
try:  # the compiled guard of the state machine and quiet-tick batches (numba); else tick by tick in numpy
    from sitl.mavlink.physics_kernel import quiet_tick as _quiet_tick
    from sitl.mavlink.physics_kernel import quiet_ticks as _quiet_ticks
except ImportError:  # pragma: no cover - numba is optional
    _quiet_tick = _quiet_ticks = None
_TAKEOFF, _RTL, _OFFBOARD = (MODE_INDEX[m] for m in (Mode.TAKEOFF, Mode.RTL, Mode.OFFBOARD))
_LAND = MODE_INDEX[Mode.LAND]
_HOLD, _POSCTL = MODE_INDEX[Mode.HOLD], MODE_INDEX[Mode.POSCTL]
_HOLDING_MODES = (Mode.HOLD, Mode.POSCTL)
"""Modes that hold the braking point: Hold, and Position mode (a PX4 offboard-loss fallback) without sticks."""

EARTH_RADIUS = 6378137.0  # m, WGS84 equatorial radius (tangent-plane approximation)
API, GCS = 0, 1
RANGE_SET_SIZE = 20  # peers per UWB_RANGE_SET (the dialect's array length)
PEER_TIMEOUT_S = 10.0  # wall s after which a silent peer address stops receiving telemetry
LAND_DETECT_S = 0.5  # sim s of ground contact before "landed"
TAKEOFF_DETECT_M = 0.1  # m above ground before "airborne"
TAKEOFF_DONE_M = 0.1  # m from the takeoff altitude at which Takeoff hands over to Hold
HEARTBEAT_KEEPALIVE_S = 1.0  # wall s; heartbeats keep flowing while lockstep time stands still
PARAM_BURST = 5  # PARAM_VALUEs per 20 ms while answering PARAM_REQUEST_LIST
MAX_LOGGED_SENDERS = 256  # distinct (vehicle, reason, sender) signing rejections logged; later ones only counted
STATUSTEXT_REPEAT_S = 1.0  # identical STATUSTEXTs of one vehicle are not repeated faster than this
STATUSTEXT_CHUNK = 50  # characters of a STATUSTEXT; longer texts go out in chunks
RESEND_STEP_S = 0.5  # wall s between repeated SWARM_STEP while waiting for acks (UDP may drop one)
# Lockstep acks that trickle in over a burst longer than this (wall s, the previous step's) are waited for
# once, for at most COALESCE_MAX_S, rather than one wake-up per datagram, when at least COALESCE_MIN_ACKS
# are still missing after the first (fewer cost fewer wake-ups than the pause).
COALESCE_MIN_S = 0.0003
COALESCE_MIN_ACKS = 8
COALESCE_MAX_S = 0.003
COALESCE_SHRINK = 0.8  # the burst's guess after a pause that was long enough
# While its clients answer within this (wall s, their typical answer: SPIN_SMOOTHING), the lockstep wait
# polls without sleeping for that long before it blocks: a sleeping process costs its client a wake-up
# (a few tens of µs in a virtual machine, each way) that is as long as the whole answer at n = 4. Slower
# clients (a large swarm, a loaded machine) get the blocking wait: the spin would only burn their core.
SPIN_S = 0.002
SPIN_SMOOTHING = 0.1  # weight of the newest wait in the typical wait
# Battery model: a 4S LiPo whose voltage follows the remaining charge linearly between PX4's default
# BAT_V_EMPTY and BAT_V_CHARGED per cell (16.2 V full, as reported before the battery was modelled).
BAT_CELLS = 4
BAT_V_EMPTY = 3.6  # V per cell
BAT_V_CHARGED = 4.05  # V per cell
# The lockstep clock is the simulator's, not the vehicle's radio: a cut link still carries it (see cut_link).
_SWARM_STEP_ID = swarm_dialect.MSG_ID_SWARM_STEP
_SWARM_STEP_ACK_ID = swarm_dialect.MSG_ID_SWARM_STEP_ACK

# Plausibility bounds of offboard setpoints: anything beyond is a bug in the client, not a command.
SP_MAX_POS = 1.0e5  # m
SP_MAX_VEL = 100.0  # m/s
SP_MAX_ACC = 100.0  # m/s^2
SP_MAX_YAW_RATE = 20.0  # rad/s

# type_mask bits of SET_POSITION_TARGET_LOCAL_NED.
TM_X, TM_Y, TM_Z = 1, 2, 4
TM_VX, TM_VY, TM_VZ = 8, 16, 32
TM_AX, TM_AY, TM_AZ = 64, 128, 256
TM_FORCE, TM_YAW, TM_YAW_RATE = 512, 1024, 2048
_SP_FIELDS = (("x", TM_X), ("y", TM_Y), ("z", TM_Z), ("vx", TM_VX), ("vy", TM_VY), ("vz", TM_VZ),
              ("afx", TM_AX), ("afy", TM_AY), ("afz", TM_AZ))

# Positions of the fields the hot handlers read in the unpacked values (MAVLink wire order, checked against
# the dialect when an emulator is built): SET_POSITION_TARGET_LOCAL_NED is time_boot_ms, x, y, z, vx, vy, vz,
# afx, afy, afz, yaw, yaw_rate, type_mask, target_system, target_component, coordinate_frame.
_SP_MASK, _SP_TARGET, _SP_FRAME = 12, 13, 15
_ACK_STEP, _ACK_TARGET = 0, 1  # SWARM_STEP_ACK: step, target_system, target_component
_HB_TYPE, _HB_AUTOPILOT = 1, 2  # HEARTBEAT: custom_mode, type, autopilot, base_mode, system_status, version
_FAST_LAYOUT = (
    (84, "type_mask", _SP_MASK), (84, "target_system", _SP_TARGET), (84, "target_component", _SP_TARGET + 1),
    (84, "coordinate_frame", _SP_FRAME), (84, "x", 1), (84, "yaw_rate", 11),
    (_SWARM_STEP_ACK_ID, "step", _ACK_STEP), (_SWARM_STEP_ACK_ID, "target_system", _ACK_TARGET),
    (_SWARM_STEP_ACK_ID, "target_component", _ACK_TARGET + 1),
    (0, "type", _HB_TYPE), (0, "autopilot", _HB_AUTOPILOT),
)


class _SetpointPlan(NamedTuple):
    """What a SET_POSITION_TARGET_LOCAL_NED type_mask leaves to check (see _on_set_position_target_local_ned)."""

    used: tuple[int, ...]
    """Setpoint entries the mask uses: 0..8 the axes (x, y, z, vx, ..., afz), 9 yaw, 10 yaw rate."""
    bounded: tuple[tuple[int, float, str], ...]
    """(entry, plausibility bound, what) of the used axes and yaw rate, in the order they are checked."""
    refused: str | None
    """Why the mask alone is refused (after the value checks, as PX4 reports it), None if it is not."""


def _setpoint_plan(mask: int) -> _SetpointPlan:
    bits = [bit for _, bit in _SP_FIELDS] + [TM_YAW, TM_YAW_RATE]
    used = tuple(k for k, bit in enumerate(bits) if not mask & bit)
    limits = [SP_MAX_POS] * 3 + [SP_MAX_VEL] * 3 + [SP_MAX_ACC] * 3
    names = ["position"] * 3 + ["velocity"] * 3 + ["acceleration"] * 3
    bounded = [(k, limits[k], names[k]) for k in used if k < 9]
    if 10 in used:
        bounded.append((10, SP_MAX_YAW_RATE, "yaw rate"))
    refused = None
    if mask & TM_FORCE and not all(mask & bit for _, bit in _SP_FIELDS[6:]):
        refused = "Offboard: force setpoint not supported"
    elif all(mask & bit for _, bit in _SP_FIELDS):
        refused = "Offboard: invalid setpoint (all ignored)"
    return _SetpointPlan(used, tuple(bounded), refused)


_SP_PLANS: dict[int, _SetpointPlan] = {}
"""Plans by type_mask (a client sends one or two masks all flight)."""

MAV_AUTOPILOT_INVALID = 8
MAV_TYPE_GCS = 6
MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_BODY_NED = 8

RESULT_ACCEPTED, RESULT_TEMP_REJECTED, RESULT_DENIED, RESULT_UNSUPPORTED, RESULT_FAILED = 0, 1, 2, 3, 4

MAX_INTERVAL_US = 3_600_000_000
"""Longest SET_MESSAGE_INTERVAL honoured (1 h); longer ones are clamped to it."""

CMD_NAV_RETURN_TO_LAUNCH = 20
CMD_NAV_LAND = 21
CMD_NAV_TAKEOFF = 22
CMD_DO_SET_MODE = 176
CMD_COMPONENT_ARM_DISARM = 400
CMD_GET_MESSAGE_INTERVAL = 510
CMD_SET_MESSAGE_INTERVAL = 511
CMD_REQUEST_MESSAGE = 512
CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520

# Streams: (message name, PX4 onboard-mode rate on the API link, PX4 SITL rate on the GCS link), Hz.
STREAMS: tuple[tuple[str, float, float], ...] = (
    ("HEARTBEAT", 1.0, 1.0),
    ("SYS_STATUS", 5.0, 1.0),
    ("EXTENDED_SYS_STATE", 5.0, 1.0),
    ("LOCAL_POSITION_NED", 30.0, 50.0),
    ("GLOBAL_POSITION_INT", 50.0, 50.0),
    ("ATTITUDE", 100.0, 50.0),
    ("ATTITUDE_QUATERNION", 50.0, 50.0),
    ("ODOMETRY", 30.0, 0.0),
    ("ALTITUDE", 10.0, 1.0),
    ("GPS_RAW_INT", 10.0, 5.0),
    ("GPS_GLOBAL_ORIGIN", 1.0, 1.0),
    ("HOME_POSITION", 0.5, 0.5),
    ("BATTERY_STATUS", 0.5, 0.5),
    ("VFR_HUD", 10.0, 4.0),
    ("POSITION_TARGET_LOCAL_NED", 10.0, 50.0),
    ("SYSTEM_TIME", 1.0, 0.0),
)
STREAM_NAMES = tuple(s[0] for s in STREAMS)
_STREAM_INDEX = {name: i for i, name in enumerate(STREAM_NAMES)}
_ARMED_ONLY_STREAMS = frozenset({"POSITION_TARGET_LOCAL_NED"})  # PX4 echoes a setpoint only while flying
# Streams whose encoders read the state directly, and those that need only the status part of the
# per-tick derived quantities; the others also need the geometry (lat/lon, attitude, quaternion).
_PLAIN_STREAMS = frozenset(_STREAM_INDEX[name] for name in (
    "LOCAL_POSITION_NED", "SYS_STATUS", "GPS_GLOBAL_ORIGIN", "HOME_POSITION", "BATTERY_STATUS",
    "POSITION_TARGET_LOCAL_NED", "SYSTEM_TIME"))
_STATUS_STREAMS = frozenset(_STREAM_INDEX[name] for name in ("HEARTBEAT", "EXTENDED_SYS_STATE"))
# ArduPilot personality: what needs the EKF origin, the commands it answers its own way, where it refuses to arm.
_AP_AFTER_ORIGIN = frozenset(_STREAM_INDEX[name] for name in (
    "LOCAL_POSITION_NED", "ODOMETRY", "HOME_POSITION", "GPS_GLOBAL_ORIGIN"))
_AP_COMMANDS = frozenset({CMD_COMPONENT_ARM_DISARM, CMD_DO_SET_MODE, CMD_NAV_TAKEOFF, CMD_NAV_LAND,
                          CMD_NAV_RETURN_TO_LAUNCH})
_AP_PREVENT_TABLE = np.array([m in {int(x) for x in ap.PREVENT_ARMING} for m in range(32)], dtype=bool)
_AP_BOOT_TEXTS = ("GPS 1: detected", "EKF3 IMU0 origin set", "EKF3 IMU0 is using GPS")
_NO_TIMEOUT = 1 << 60
"""A setpoint time far in the future: a guided hold or position target never times out."""
_NEVER = 1 << 62
"""The due time of a stream that is off (sim µs)."""


@dataclass(frozen=True)
class VehicleState:
    """Snapshot of one vehicle, for the emulator's owner and tests (not sent anywhere)."""

    index: int
    sysid: int
    armed: bool
    landed: bool
    mode: Mode
    failsafe: bool
    landed_state: px4.LandedState
    position_local: tuple[float, float, float]  # m, NED from the vehicle's home
    velocity: tuple[float, float, float]  # m/s, NED
    position_world: tuple[float, float, float]  # m, common world frame
    yaw_deg: float
    battery_remaining: float = 1.0  # fraction of capacity
    autopilot: str = "px4"
    copter_mode: int | None = None
    """ArduCopter mode number on the wire (ArduPilot personality; None for PX4). ``mode`` is the internal
    behaviour it selects."""


class _Blob:
    """Consecutive packets of one link, framed together (:meth:`Emulator._commit`): a span of the commit's
    buffer, sent as it is when the link's datagram has room, cut into its packets otherwise (and for a cut
    downlink); a shared port sends the spans of all its vehicles as they lie in the buffer."""

    __slots__ = ("count", "ends", "first", "raw", "start", "stop")

    def __init__(self, raw: bytes, start: int, stop: int, ends: np.ndarray, first: int, count: int) -> None:
        self.raw, self.start, self.stop = raw, start, stop
        self.ends, self.first, self.count = ends, first, count
        """``count`` packets, ending at ``ends[first:first + count]`` (offsets in ``raw``)."""

    @property
    def data(self) -> bytes:
        return self.raw[self.start : self.stop]

    def packets(self) -> list[bytes]:
        stops = self.ends[self.first : self.first + self.count].tolist()
        raw = self.raw
        return [raw[a:b] for a, b in zip([self.start, *stops[:-1]], stops, strict=True)]


def _expand(entries: list[Any]) -> list[bytes]:
    """An outbox's packets, blobs cut into theirs."""
    if not any(type(e) is _Blob for e in entries):
        return entries
    out: list[bytes] = []
    for e in entries:
        if type(e) is _Blob:
            out += e.packets()
        else:
            out.append(e)
    return out


@dataclass
class _Link:
    index: int
    vehicle: int
    kind: int
    sock: socket.socket
    remote: tuple[str, int] | None
    peers: dict[tuple[str, int], float] = field(default_factory=dict)
    outbox: list[Any] = field(default_factory=list)
    """Queued packets (bytes) and blobs of packets (_Blob), in the order they were queued."""
    last_heartbeat_wall: float = 0.0
    cut_in: bool = False  # link fault: nothing arriving here reaches the vehicle (but the lockstep clock)
    cut_out: bool = False  # link fault: nothing the vehicle sends here leaves (but the lockstep clock)
    network: list[_Link] | None = None
    """The links sharing this one's socket (PortLayout.shared), in vehicle order; None: its own socket."""


class _Poller:
    """The links whose socket has a datagram waiting: epoll where there is one (Linux), else ``selectors``.

    epoll straight: the emulator waits in it several times per lockstep step, and the selectors wrapper
    costs more than the system call.
    """

    def __init__(self) -> None:
        self._epoll = select.epoll() if hasattr(select, "epoll") else None
        self._selector = None if self._epoll is not None else selectors.DefaultSelector()
        self._links: dict[int, _Link] = {}

    def register(self, sock: socket.socket, link: _Link) -> None:
        if self._epoll is not None:
            self._epoll.register(sock.fileno(), select.EPOLLIN)
            self._links[sock.fileno()] = link
        else:  # pragma: no cover - not Linux
            assert self._selector is not None
            self._selector.register(sock, selectors.EVENT_READ, link)

    def unregister(self, sock: socket.socket) -> None:
        try:
            if self._epoll is not None:
                fd = sock.fileno()
                self._epoll.unregister(fd)
                self._links.pop(fd, None)
            else:  # pragma: no cover - not Linux
                assert self._selector is not None
                self._selector.unregister(sock)
        except (KeyError, ValueError, OSError):
            pass

    def close(self) -> None:
        if self._epoll is not None:
            self._epoll.close()
        elif self._selector is not None:  # pragma: no cover - not Linux
            self._selector.close()

    def ready(self, timeout_s: float) -> list[_Link]:
        """The links with something to read, waiting up to ``timeout_s`` (s; <= 0: not at all)."""
        try:
            if self._epoll is not None:
                links = self._links
                return [links[fd] for fd, _ in self._epoll.poll(max(0.0, timeout_s))]
            assert self._selector is not None  # pragma: no cover - not Linux
            return [key.data for key, _ in self._selector.select(max(0.0, timeout_s))]  # pragma: no cover
        except OSError:  # pragma: no cover - interrupted
            return []


@dataclass
class _Client:
    """A lockstep client of one vehicle, identified by (vehicle, sysid, compid)."""

    vehicle: int
    sysid: int
    compid: int
    last_step: int
    waiting_since_wall: float


@dataclass
class _ParamListJob:
    link: int
    addr: tuple[str, int]
    next_index: int


@dataclass
class Stats:
    """Counters for monitoring and benchmarks."""

    ticks: int = 0
    overruns: int = 0
    packets_out: int = 0
    datagrams_out: int = 0
    bytes_out: int = 0
    packets_in: int = 0
    dropped_clients: int = 0
    handler_errors: int = 0
    rejected_unsigned: int = 0
    """Incoming packets dropped because signing is required and they were not signed."""
    rejected_bad_signature: int = 0
    rejected_replay: int = 0
    """Signed packets whose timestamp was not newer than the last of their stream (or too old)."""
    rejected_nonfinite: int = 0
    """Setpoints with a NaN/inf in a used field, and commands with a NaN/inf where a number is required."""
    rejected_absurd: int = 0
    """Setpoints with a finite but impossible value (|pos| > 1e5 m, |vel| > 100 m/s, ...)."""
    rejected_setpoint: int = 0
    """Other refused setpoints: unsupported frame, force, everything ignored."""
    ignored_setpoint: int = 0
    """Setpoints an ArduPilot-personality vehicle ignored because it was not in GUIDED."""
    would_crash_ardupilot: int = 0
    """Commands with a NaN (or infinite) param sent to an ArduPilot-personality vehicle: real ArduCopter SITL
    dies of a floating point exception on them; the emulator refuses them (DENIED) and logs the first."""
    cut_in: int = 0
    """Incoming packets dropped because the vehicle's uplink is cut (:meth:`Emulator.cut_link`)."""
    cut_out: int = 0
    """Outgoing packets dropped because the vehicle's downlink is cut."""

    @property
    def rejected(self) -> int:
        return self.rejected_unsigned + self.rejected_bad_signature + self.rejected_replay


class Emulator:
    """N PX4-like vehicles behind N (or 2N) UDP sockets, driven by one loop.

    Real-time mode: call :meth:`run` (blocking) or :meth:`start`/:meth:`stop` (background thread).
    Lockstep mode: call :meth:`advance` / :meth:`step`; :meth:`poll` answers traffic while time
    stands still. ``sensors`` is the optional swarm sensor hook (see :mod:`sitl.mavlink.sensing`).
    """

    def __init__(self, config: EmulatorConfig, sensors: SwarmSensorProvider | None = None) -> None:
        self.config = config
        self.sensors = sensors
        self.n = n = config.n_vehicles
        self.codec = Codec(swarm_dialect.load())
        self.sysids = np.array(config.sysids(), dtype=np.int64)
        self._sysid_to_vehicle = {int(s): i for i, s in enumerate(self.sysids)}
        self.params = ParamTable(n, config.sysids(), config.params, config.vehicle_params or None)
        self._profile_speed, self._profile_acc = profile_limits(config)
        self.stats = Stats()
        self._lock = threading.RLock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._closed = False

        # Clock: step k ends at k * period; each step has `substeps` physics ticks.
        self.period_us = int(round(config.step_period_s * 1e6))
        self.substeps = max(1, math.ceil(config.step_period_s * config.physics_rate_hz - 1e-9))
        self._t_us = 0
        self._tick = 0  # physics ticks since start
        self._step = 0  # completed step periods
        self._epoch_unix_us = int(time.time() * 1e6)  # SYSTEM_TIME = this + sim time

        # Geometry: local frame of vehicle i = world frame shifted to its spawn point.
        self.spawn = spawn_array(config)
        lat0 = math.radians(config.ref_lat_deg)
        self._m_per_deg_lat = math.radians(1.0) * EARTH_RADIUS
        self._m_per_deg_lon = math.radians(1.0) * EARTH_RADIUS * math.cos(lat0)
        self.home_lat = config.ref_lat_deg + self.spawn[:, 0] / self._m_per_deg_lat
        self.home_lon = config.ref_lon_deg + self.spawn[:, 1] / self._m_per_deg_lon
        self.home_alt = np.full(n, config.ref_alt_m)

        yaw0 = None if config.spawn_yaw_deg is None else np.radians(np.asarray(config.spawn_yaw_deg))
        self.phys = PointMassSwarm(n, yaw0)
        self._vel_cmd = np.zeros((n, 3))
        self._drift = np.zeros((n, 3))
        """North/east/down m each vehicle's reported position is off by (its estimate's error: the sensor
        provider's ``odometry_drift``); local position setpoints are taken in that reported frame."""
        self._drifting = False
        self._limits_cache: Limits | None = None
        self._limits_version = -1
        self._loss_cache = np.zeros(n, dtype=np.int64)
        self._loss_version = -1
        self._derived_dirty = True
        self._status_dirty = True
        self._next_keepalive_wall = -math.inf
        self._ctl_pos = np.full((n, 3), np.nan)  # controller setpoints of the last tick (for the echo)
        self._ctl_vel = np.full((n, 3), np.nan)
        self._ctl_acc = np.full((n, 3), np.nan)
        self._ctl_yaw = np.full(n, np.nan)
        self._ctl_yaw_rate = np.full(n, np.nan)
        self._obstacle_rows: np.ndarray | None = None  # OBSTACLE_DISTANCE payloads, reused every period

        # Vehicle state machine.
        hold = MODE_INDEX[Mode.HOLD]
        self.mode = np.full(n, hold, dtype=np.int64)
        self.user_mode = np.full(n, hold, dtype=np.int64)
        self.armed = np.zeros(n, dtype=bool)
        self.landed = np.ones(n, dtype=bool)
        self.failsafe = np.zeros(n, dtype=bool)
        self.terminated = np.zeros(n, dtype=bool)
        self.airborne_since_arm = np.zeros(n, dtype=bool)
        self.arm_time_us = np.zeros(n, dtype=np.int64)
        self.landed_since_us = np.zeros(n, dtype=np.int64)
        self.contact_since_us = np.zeros(n, dtype=np.int64)
        self.hold_pt = np.zeros((n, 3))
        self.takeoff_target = np.zeros((n, 3))
        self.land_xy = np.zeros((n, 2))
        self.rtl_phase = np.zeros(n, dtype=np.int64)
        self.rtl_z = np.zeros(n)
        # Offboard setpoint (NED, NaN = unset) and the time it arrived (proof of life).
        # One row per vehicle (position, velocity, acceleration, yaw, yaw rate), so that a setpoint is stored in
        # one assignment; sp_pos .. sp_yaw_rate are views of it.
        self._sp = np.full((n, 11), np.nan)
        self.sp_pos = self._sp[:, 0:3]
        self.sp_vel = self._sp[:, 3:6]
        self.sp_acc = self._sp[:, 6:9]
        self.sp_yaw = self._sp[:, 9]
        self.sp_yaw_rate = self._sp[:, 10]
        self.sp_time_us = np.full(n, -(1 << 60), dtype=np.int64)
        self._statustext_last: dict[tuple[int, str], float] = {}
        self._text_id = 0  # id of the last STATUSTEXT sent in chunks (1..65535)
        self._nan_logged: set[tuple[int, int]] = set()  # (vehicle, command) of the NaN commands already logged
        # PX4's failsafe-action delay (COM_FAIL_ACT_T): the action a vehicle holds for, and when it takes effect.
        self._fs_delayed = np.zeros(n, dtype=np.int64)  # FailsafeAction (0: none pending)
        self._fs_due_us = np.zeros(n, dtype=np.int64)
        self._fs_waiting = False  # some action is pending
        self._pending_after_ack: list[Callable[[], None]] = []
        # Failsafes checked once per step period (_step_checks): data-link loss, geofence, battery.
        self._gcs_heard_us = np.full(n, -1, dtype=np.int64)  # sim time of the last GCS HEARTBEAT (-1 never)
        self._any_gcs = False
        self._dll_latched = np.zeros(n, dtype=bool)  # action applied; cleared by the next GCS HEARTBEAT
        self._api_cut_mask = np.zeros(n, dtype=bool)  # vehicles whose uplink is cut (cut_link), and their number:
        self._api_cut_in = 0
        self._api_cut_down = np.zeros(n, dtype=bool)  # vehicles whose downlink is cut, and their number
        self._api_cut_out = 0
        self._link_state = 0  # counts cuts and data-link latches: what a repeated network heartbeat depends on
        self._last_network_heartbeat: tuple[int, int, int, int] | None = None
        # No vehicle can lose its GCS before this sim time: a lower bound (heartbeats only move the true
        # deadlines later), recomputed when passed, on a parameter change, a first heartbeat or a latch.
        self._dll_next_us = 1 << 62
        self._dll_dirty = True
        self._dll_version = -1
        self.battery = np.ones(n)  # remaining charge, fraction of capacity
        self._bat_watch = False  # some battery is below every threshold's range maximum (0.5)
        self._bat_warned = np.zeros(n, dtype=np.int64)  # highest BatteryWarning announced
        self._bat_acted = np.zeros(n, dtype=np.int64)  # highest BatteryWarning whose action ran
        self._gf_breached = np.zeros(n, dtype=bool)  # action applied; cleared once back inside
        self._gf_above_min = np.zeros(n, dtype=bool)  # climbed above the fence's min_altitude
        self._fence_version = -1
        self._fence_on = False
        self._init_fence()
        self._init_ardupilot()

        # Links and stream scheduler.
        self._links: list[_Link] = []
        self._poller = _Poller()
        self._foreign_sysids: set[int] = set()
        """System ids whose first word was an autopilot's HEARTBEAT: everything they send is ignored."""
        self._client_sysids: set[int] = set()
        """System ids that have sent a message the emulator handles (a command, a setpoint, an ack)."""
        self._clients: dict[tuple[int, int, int], _Client] = {}
        self._wait_k = -1
        """The step :meth:`_lockstep_wait` waits for (-1: not waiting)."""
        self._unacked = 0
        """While waiting: registered clients that have not acknowledged ``_wait_k`` (kept by the ack handler,
        so a wake-up for one datagram checks one counter, not every client)."""
        self._first_ack_wall: float | None = None
        """Wall time the first ack of the step waited for arrived (None: none yet)."""
        self._ack_burst_s = 0.0
        """Wall s from the first to the last ack of the previous lockstep step."""
        self._ack_wait_s = 0.0
        """The clients' typical answer, wall s: :meth:`_lockstep_wait`'s time, smoothed (SPIN_SMOOTHING)."""
        self._dirty: list[int] = []
        self._staged: list[tuple[MessageSpec, np.ndarray, np.ndarray, np.ndarray]] = []
        """Payload rows queued by :meth:`_stage`, framed together by :meth:`_commit`."""
        """Indices of the links whose outbox went from empty to non-empty since the last flush: a flush (every
        service loop and tick) visits these only, not every link."""
        self._param_jobs: list[_ParamListJob] = []
        self._last_param_burst = 0.0
        self._last_peer_sweep = 0.0
        # MAVLink 2 signing (off: no per-packet cost at all).
        self._signer: signing.Signer | None = None
        self._checks: list[Callable[[bytes, int, int, int, int], bool]] | None = None
        self._rejections_logged: set[tuple[int, int, int, int]] = set()
        self._setpoint_rejections_logged: set[tuple[int, str]] = set()
        if config.signing_key is not None:
            self._signer = signing.Signer(config.signing_key)
            self._crc_extras = signing.crc_extras(self.codec.dialect)
        try:
            self._open_links()
        except BaseException:
            self.close()
            raise
        n_links = len(self._links)
        if config.signing_key is not None:
            self._checks = [self._signature_check(lk, config.signing_key) for lk in self._links]
        self._api_links = [lk for lk in self._links if lk.kind == API]
        self._api_index = np.arange(n, dtype=np.int64)  # the API links are links 0..n-1
        self._step_rows = np.zeros(n, dtype=self.codec.spec("SWARM_STEP").dtype)
        self._range_set_buffers: dict[int, tuple[np.ndarray, ...]] = {}
        # frame_staged's per-link outputs (start, end, first packet, links used); first has one more entry.
        self._commit_buffers = (np.empty(n_links, dtype=np.int64), np.empty(n_links, dtype=np.int64),
                                np.empty(n_links + 1, dtype=np.int64), np.empty(n_links, dtype=np.int64))
        self._sysid_list = [int(x) for x in self.sysids]
        self._link_vehicle = np.array([lk.vehicle for lk in self._links], dtype=np.int64)
        self._link_kind = np.array([lk.kind for lk in self._links], dtype=np.int64)
        self._seq = np.zeros(n_links, dtype=np.int64)
        self._default_interval = np.full((len(STREAMS), n_links), -1, dtype=np.int64)
        for s, (name, api_hz, gcs_hz) in enumerate(STREAMS):
            api_hz = float(config.api_rates_hz.get(name, api_hz))
            gcs_hz = float(config.gcs_rates_hz.get(name, gcs_hz))
            for kind, hz in ((API, api_hz), (GCS, gcs_hz)):
                if hz > 0.0:
                    self._default_interval[s, self._link_kind == kind] = int(round(1e6 / hz))
        if self._any_ap:
            # ArduPilot streams nothing but its HEARTBEAT until a client asks (SET_MESSAGE_INTERVAL).
            ap_links = self.ap[self._link_vehicle]
            hb = _STREAM_INDEX["HEARTBEAT"]
            heartbeat = self._default_interval[hb, ap_links].copy()
            self._default_interval[:, ap_links] = -1
            self._default_interval[hb, ap_links] = heartbeat
        self._interval = self._default_interval.copy()
        # Stagger first messages over one interval so N vehicles do not burst in the same tick.
        phase = (np.arange(n_links) * 0.6180339887) % 1.0
        self._next_due = (np.maximum(self._interval, 0) * phase[None, :]).astype(np.int64)
        self._update_min_due()
        self._stream_specs: list[MessageSpec] = [self.codec.spec(name) for name in STREAM_NAMES]
        self._encoders: list[Callable[[np.ndarray], np.ndarray]] = [
            getattr(self, "_enc_" + name.lower()) for name in STREAM_NAMES
        ]
        # The messages a lockstep flight brings every step (and every second) are handled from their
        # unpacked values: (index of target_system in them, -1: none; handler). Every other message gets
        # its field dictionary and goes through _handlers.
        self._fast: dict[int, tuple[int, Callable[[_Link, tuple[str, int], int, int, tuple[Any, ...]], None]]] = {
            0: (-1, self._on_heartbeat),
            84: (_SP_TARGET, self._on_set_position_target_local_ned),
            _SWARM_STEP_ACK_ID: (_ACK_TARGET, self._on_swarm_step_ack),
        }
        self._handlers: dict[int, Callable[[_Link, tuple[str, int], Inbound], None]] = {
            4: self._on_ping,
            11: self._on_set_mode,
            20: self._on_param_request_read,
            21: self._on_param_request_list,
            23: self._on_param_set,
            43: self._on_mission_request_list,
            66: self._on_request_data_stream,
            75: self._on_command,
            76: self._on_command,
            111: self._on_timesync,
        }
        for msgid, name, index in _FAST_LAYOUT:
            if self.codec.spec(msgid).plan[index][0] != name:  # pragma: no cover - a changed dialect
                raise RuntimeError(f"dialect: {self.codec.spec(msgid).name}.{name} is not field {index}")
        self._refresh_derived()
        if _quiet_tick is not None:  # load the compiled kernels now rather than in the first ticks
            self._update_state_machine(self._t_us)
            if self.phys._kernel is not None:
                self._do_ticks_batch(0)
        attach = getattr(sensors, "attach", None)
        if callable(attach):
            attach(self)  # a provider that models the world may read modes and velocities (never sent)
        warm_up = getattr(sensors, "warm_up", None)
        if callable(warm_up):
            warm_up()  # compiled sensor models loaded before the first period, not in it

    # ================================================================== public API

    @property
    def time_s(self) -> float:
        """Simulated time since start, s."""
        return self._t_us / 1e6

    @property
    def time_us(self) -> int:
        return self._t_us

    @property
    def step_index(self) -> int:
        """Number of completed step periods (the last SWARM_STEP sent carries this number)."""
        return self._step

    @property
    def physics_dt(self) -> float:
        """Physics tick, s."""
        return self.config.step_period_s / self.substeps

    def urls(self) -> list[dict[str, str]]:
        """Connection URLs per vehicle: MAVSDK, mavutil, and the ports involved."""
        out = []
        ports = self.config.ports
        for i in range(self.n):
            port = ports.api_remote(i)
            entry = {
                "sysid": str(int(self.sysids[i])),
                "mavsdk": f"udpin://{ports.remote_host}:{port}",
                "mavutil": f"udpin:{ports.remote_host}:{port}",
                "vehicle_port": f"{ports.bind_host}:{ports.api_bind(i)}",
            }
            if ports.gcs:
                entry["gcs_vehicle_port"] = f"{ports.bind_host}:{ports.gcs_bind(i)}"
            out.append(entry)
        return out

    def positions_world(self) -> np.ndarray:
        """True positions in the common world frame, (n,3) m (a copy)."""
        with self._lock:
            return self.phys.p + self.spawn

    def positions_local(self) -> np.ndarray:
        """Positions in each vehicle's own local NED frame, (n,3) m (a copy)."""
        with self._lock:
            return self.phys.p.copy()

    def velocities(self) -> np.ndarray:
        """NED velocities, (n,3) m/s (a copy)."""
        with self._lock:
            return self.phys.v.copy()

    def vehicle(self, i: int) -> VehicleState:
        """Snapshot of vehicle i."""
        with self._lock:
            p = self.phys.p[i]
            w = p + self.spawn[i]
            v = self.phys.v[i]
            return VehicleState(
                index=i,
                sysid=int(self.sysids[i]),
                armed=bool(self.armed[i]),
                landed=bool(self.landed[i]),
                mode=px4.MODES[int(self.mode[i])],
                failsafe=bool(self.failsafe[i]),
                landed_state=px4.LandedState(int(self._landed_state()[i])),
                position_local=(float(p[0]), float(p[1]), float(p[2])),
                velocity=(float(v[0]), float(v[1]), float(v[2])),
                position_world=(float(w[0]), float(w[1]), float(w[2])),
                yaw_deg=math.degrees(float(self.phys.yaw[i])),
                battery_remaining=float(self.battery[i]),
                autopilot="ardupilot" if self.ap[i] else "px4",
                copter_mode=int(self.ap_mode[i]) if self.ap[i] else None,
            )

    def registered_clients(self) -> list[tuple[int, int, int]]:
        """Lockstep clients as (vehicle index, sysid, compid)."""
        with self._lock:
            return sorted(self._clients)

    def set_param(self, i: int, name: str, value: float) -> float:
        """Set a parameter of vehicle i locally (as PARAM_SET would); returns the stored value.

        An ArduPilot-personality vehicle takes its ArduPilot names (and units); PX4 names then set the
        internal parameter directly."""
        with self._lock:
            if self.ap[i] and name in ap.AP_PARAM_INDEX:
                stored = self._ap_param_set(i, name, value)
                if stored is None:
                    raise ValueError(f"{name} must be finite")
                return stored
            return self.params.set(i, name, value)

    def get_param(self, i: int, name: str) -> float:
        """A parameter of vehicle i (ArduPilot names for an ArduPilot-personality vehicle, else PX4's)."""
        with self._lock:
            if self.ap[i] and name in ap.AP_PARAM_INDEX:
                return self.ap_params.get(i, name)
            return self.params.get(i, name)

    def flight_status(self) -> tuple[np.ndarray, np.ndarray]:
        """(mode, armed) of every vehicle, (n,) copies; mode indexes :data:`sitl.mavlink.px4.MODES`.

        An ArduPilot vehicle in GUIDED counts as OFFBOARD (the swarm controls it) once a client took over
        in the air (:meth:`_ap_engage`); before that its GUIDED hold counts as HOLD."""
        with self._lock:
            mode = self.mode.copy()
            if self._any_ap:
                mode[self.ap & (mode == _OFFBOARD) & ~self.ap_engaged] = MODE_INDEX[Mode.HOLD]
            return mode, self.armed.copy()

    # ------------------------------------------------------------------ injected faults

    def cut_link(self, i: int, up: bool = True, down: bool = True) -> None:
        """Cut every link of vehicle i: ``up`` drops each packet arriving for it before any handler,
        ``down`` sends nothing from it (heartbeats, streams, acks, replies, UWB/detection messages).

        The vehicle's autopilot runs on: its offboard-loss and data-link-loss failsafes see the silence.
        The lockstep clock is not the vehicle's radio and passes a cut both ways (SWARM_STEP out,
        SWARM_STEP_ACK in), so lockstep neither deadlocks nor races ahead of a client during a cut.
        ``up`` and ``down`` both False restores the link. Dropped packets count in ``stats.cut_in`` /
        ``stats.cut_out``.
        """
        with self._lock:
            for link in self._vehicle_links(i):
                link.cut_in, link.cut_out = bool(up), bool(down)
            self._api_cut_mask[i] = bool(up)
            self._api_cut_in = int(self._api_cut_mask.sum())
            self._api_cut_down[i] = bool(down)
            self._api_cut_out = int(self._api_cut_down.sum())
            self._link_state += 1

    def restore_link(self, i: int) -> None:
        """End a :meth:`cut_link` of vehicle i."""
        self.cut_link(i, False, False)

    def link_cut(self, i: int) -> tuple[bool, bool]:
        """(up, down): whether vehicle i's uplink / downlink is cut."""
        link = self._api_links[i]
        return link.cut_in, link.cut_out

    def set_battery(self, i: int, remaining_pct: float) -> None:
        """Set vehicle i's remaining battery charge, per cent (0..100; a failing cell, a swap).

        Crossing BAT_LOW_THR / BAT_CRIT_THR / BAT_EMERGEN_THR (fractions) announces the level at once;
        the COM_LOW_BAT_ACT action of a level runs once, at the next step period in which the vehicle is
        airborne. Below BAT_CRIT_THR the battery is unhealthy and arming is refused.
        """
        if not math.isfinite(remaining_pct):
            raise ValueError("remaining_pct must be finite")
        with self._lock:
            self.battery[i] = min(max(float(remaining_pct), 0.0), 100.0) / 100.0
            self._bat_watch = bool((self.battery < 0.5).any())  # 0.5: the thresholds' maximum
            self._battery_update()
            self._status_dirty = True

    # ------------------------------------------------------------------ real-time mode

    def run(self, duration_s: float | None = None, stop_event: threading.Event | None = None) -> None:
        """Run in real time until ``duration_s`` of wall time passed, ``stop_event`` or :meth:`stop`."""
        if self.config.clock is not ClockMode.REALTIME:
            raise RuntimeError("run() is for ClockMode.REALTIME; use advance() in lockstep mode")
        start_wall = time.monotonic()
        end_wall = math.inf if duration_s is None else start_wall + duration_s
        base_wall = start_wall - self._t_us / 1e6  # wall time at which sim time would have been 0
        while not self._stop.is_set() and not (stop_event is not None and stop_event.is_set()):
            now = time.monotonic()
            if now >= end_wall:
                break
            next_tick_us = self._tick_time_us(self._tick + 1)
            due_wall = base_wall + next_tick_us / 1e6
            if now >= due_wall:
                with self._lock:
                    self._do_tick()
                if now - due_wall > 0.25:
                    # Far behind (machine overloaded or paused): drop the backlog, keep real time.
                    self.stats.overruns += 1
                    base_wall = now - self._t_us / 1e6
                continue
            self._service_io(min(due_wall, end_wall) - now)

    def start(self) -> None:
        """Run :meth:`run` in a background thread."""
        if self._thread is not None:
            raise RuntimeError("already started")
        self._stop.clear()
        self._thread = threading.Thread(target=self.run, name="sitl-mavlink", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the background loop (if any)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None

    # ------------------------------------------------------------------ lockstep mode

    def advance(self, dt: float) -> None:
        """Advance simulated time by ``dt`` seconds (a whole number of physics ticks; lockstep mode).

        At each step boundary the step's telemetry and sensor messages are sent, then SWARM_STEP(k),
        and the call blocks until every registered client acknowledged k (or was dropped).
        """
        if self.config.clock is not ClockMode.LOCKSTEP:
            raise RuntimeError("advance() is for ClockMode.LOCKSTEP")
        if dt == self.config.step_period_s:
            n_ticks = self.substeps  # step(): one period
        else:
            ticks = dt / self.physics_dt
            n_ticks = int(round(ticks))
            if n_ticks < 0 or abs(ticks - n_ticks) > 1e-6 * max(1.0, ticks):
                raise ValueError(f"dt must be a non-negative multiple of the physics tick {self.physics_dt} s")
        remaining = n_ticks
        while remaining > 0:
            self._service_io(0.0)
            with self._lock:
                done, boundary = self._do_ticks(remaining)
            remaining -= done
            if boundary and self._clients:
                self._lockstep_wait(self._step)
        self._service_io(0.0)

    def step(self) -> None:
        """Advance by one step period."""
        self.advance(self.config.step_period_s)

    def poll(self, timeout_s: float = 0.0) -> None:
        """Answer incoming traffic for up to ``timeout_s`` wall seconds without advancing time."""
        end = time.monotonic() + max(0.0, timeout_s)
        while True:
            remaining = end - time.monotonic()
            self._service_io(max(0.0, remaining))
            if remaining <= 0.0:
                return

    # ------------------------------------------------------------------ lifetime

    def close(self) -> None:
        """Stop and release every socket."""
        self.stop()
        if self._closed:
            return
        self._closed = True
        for link in self._links:
            if link.network is not None and link is not link.network[0]:
                continue  # a shared socket: closed with the network's first link
            self._poller.unregister(link.sock)
            link.sock.close()
        self._poller.close()

    def __enter__(self) -> Emulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ================================================================== sockets and I/O

    def _open_links(self) -> None:
        ports = self.config.ports
        kinds = [API] + ([GCS] if ports.gcs else [])
        for kind in kinds:
            network: list[_Link] | None = None
            for i in range(self.n):
                if kind == API:
                    bind_port, remote = ports.api_bind(i), (ports.remote_host, ports.api_remote(i))
                else:
                    bind_port, remote = ports.gcs_bind(i), (ports.remote_host, ports.gcs_remote_port)
                if network:  # a shared port: every vehicle's link on the first one's socket and peers
                    first = network[0]
                    link = _Link(index=len(self._links), vehicle=i, kind=kind, sock=first.sock, remote=remote,
                                 peers=first.peers, network=network)
                    network.append(link)
                    self._links.append(link)
                    continue
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                sock.setblocking(False)
                try:
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22 if ports.shared else 1 << 20)
                except OSError:  # pragma: no cover - the default buffer still works
                    pass
                try:
                    sock.bind((ports.bind_host, bind_port))
                except OSError as exc:
                    sock.close()
                    raise OSError(f"vehicle {i}: cannot bind {ports.bind_host}:{bind_port}: {exc}") from exc
                link = _Link(index=len(self._links), vehicle=i, kind=kind, sock=sock, remote=remote)
                if kind == API and ports.shared:
                    network = [link]
                    link.network = network
                self._links.append(link)
                self._poller.register(sock, link)

    def _service_io(self, timeout_s: float) -> None:
        """Wait up to ``timeout_s`` for datagrams, handle them and flush queued output."""
        poller = self._poller
        events = poller.ready(timeout_s)
        with self._lock:
            # A vehicle's own socket gives one datagram per round (in lockstep it holds one per step: a second
            # read would only fail), a shared port is drained; the next round asks the selector again, without
            # waiting. Bounded, so that a flooded socket cannot starve the others.
            for _ in range(256):
                if not events:
                    break
                for link in events:
                    for _ in range(256 if link.network is not None else 1):
                        try:
                            data, addr = link.sock.recvfrom(65535)
                        except (BlockingIOError, InterruptedError):
                            break
                        except OSError:  # e.g. ICMP port unreachable reported on some platforms
                            break
                        self._on_datagram(link, addr, data)
                events = poller.ready(0.0)
            now = time.monotonic()
            if now >= self._next_keepalive_wall and self.config.clock is ClockMode.LOCKSTEP:
                self._heartbeat_keepalive(now)
            if self._param_jobs:
                self._service_param_jobs(now)
            if now - self._last_peer_sweep > 1.0:
                self._last_peer_sweep = now
                for link in self._links:
                    stale = [a for a, t in link.peers.items() if now - t > PEER_TIMEOUT_S]
                    for a in stale:
                        del link.peers[a]
            self._flush()

    def _destinations(self, link: _Link) -> list[tuple[str, int]]:
        dests = list(link.peers)
        if link.remote is not None and link.remote not in link.peers:
            dests.append(link.remote)
        return dests

    def _sendto(self, link: _Link, data: bytes, addr: tuple[str, int]) -> None:
        try:
            link.sock.sendto(data, addr)
            self.stats.datagrams_out += 1
            self.stats.bytes_out += len(data)
        except (BlockingIOError, InterruptedError):
            pass  # socket buffer full: drop, like a lossy radio link
        except OSError:
            pass  # nobody listening (ECONNREFUSED) or unreachable: UDP semantics

    def _flush(self) -> None:
        """Send each link's queued packets to its destinations, packed into few datagrams (on a shared
        port, every vehicle's packets together).

        Only the links queued on since the last flush are visited, in link order (the order the packets of
        a shared port are packed in); a flush with nothing queued costs one test.
        """
        if self._staged:
            self._commit()
        dirty = self._dirty
        if not dirty:
            return
        self._dirty = []
        dirty.sort()
        links = self._links
        stats = self.stats
        shared: list[_Link] = []
        for li in dirty:
            link = links[li]
            if link.network is not None:
                # The shared API network is links 0..n-1: its packets are sent in vehicle order, before any
                # per-vehicle (GCS) link, as when every link was visited in order.
                shared.append(link)
                continue
            if shared:
                self._flush_network(shared)
                shared = []
            if link.cut_out or self._signer is not None:
                self._flush_packets(link, self._take_outbox(link))
                continue
            # _flush_packets(link, _take_outbox(link)) inlined: one datagram to one peer, 64 times a step.
            packets = link.outbox
            if not packets:
                continue
            link.outbox = []
            if len(packets) == 1 and type(packets[0]) is _Blob:  # what a step queues: one blob
                blob = packets[0]
                stats.packets_out += blob.count
                packed = [blob.data] if blob.stop - blob.start <= MAX_DATAGRAM else _pack(blob.packets())
            else:
                packets = _expand(packets)
                stats.packets_out += len(packets)
                packed = _pack(packets)
            peers, remote = link.peers, link.remote
            dests = list(peers) if remote is None or remote in peers else [*peers, remote]
            send = link.sock.sendto
            for addr in dests:
                for dg in packed:
                    try:
                        send(dg, addr)
                    except OSError:  # a full buffer (a lossy radio drops too), nobody listening: UDP
                        continue
                    stats.datagrams_out += 1
                    stats.bytes_out += len(dg)
        if shared:
            self._flush_network(shared)

    def _flush_network(self, members: list[_Link]) -> None:
        """Flush the links of a shared port that have packets (in vehicle order): every vehicle's packets
        together, in as few datagrams as their order allows."""
        boxes = [lk.outbox for lk in members]
        if (self._signer is None and not self._api_cut_out and _pack_bounds is not None
                and all(len(box) == 1 and type(box[0]) is _Blob for box in boxes)):
            blobs = [box[0] for box in boxes]
            raw = blobs[0].raw
            if all(b.raw is raw for b in blobs):
                # One commit's packets of every vehicle, in vehicle order: one span of its buffer. Datagram
                # boundaries from the packets' ends, as _pack would join them; each datagram one slice.
                for lk in members:
                    lk.outbox = []
                first, last = blobs[0], blobs[-1]
                lo, hi = first.first, last.first + last.count
                bounds = np.empty(hi - lo + 1, dtype=np.int64)
                count = _pack_bounds(first.ends, lo, hi, first.start, MAX_DATAGRAM, bounds)
                cuts = bounds[: count + 1].tolist()
                self.stats.packets_out += hi - lo
                link = members[0].network[0]  # type: ignore[index]
                packed = [raw[a:b] for a, b in zip(cuts[:-1], cuts[1:], strict=True)]
                for addr in self._destinations(link):
                    for dg in packed:
                        self._sendto(link, dg, addr)
                return
        packets: list[bytes] = []
        for lk in members:
            packets += self._take_outbox(lk)
        self._flush_packets(members[0].network[0], packets)  # type: ignore[index]

    def _take_outbox(self, link: _Link) -> list[bytes]:
        """The link's queued packets as they leave: a cut downlink's filtered, signed with a key set."""
        packets = link.outbox
        if not packets:
            return packets
        link.outbox = []
        packets = _expand(packets)
        if link.cut_out:
            packets = self._cut_packets(packets)
        if packets and self._signer is not None:
            packets = self._sign(link, packets)
        return packets

    def _flush_packets(self, link: _Link, packets: list[bytes]) -> None:
        if packets:
            self.stats.packets_out += len(packets)
            packed = _pack(packets)
            for addr in self._destinations(link):
                for dg in packed:
                    self._sendto(link, dg, addr)

    def _cut_packets(self, packets: list[bytes]) -> list[bytes]:
        """What a cut downlink still carries: SWARM_STEP only (msgid at bytes 7..9 of a MAVLink 2 frame)."""
        kept = [p for p in packets if p[7] | p[8] << 8 | p[9] << 16 == _SWARM_STEP_ID]
        self.stats.cut_out += len(packets) - len(kept)
        return kept

    def _next_seq(self, link: int) -> int:
        if self._staged:
            self._commit()  # the staged packets were queued first: they get the earlier numbers
        seq = int(self._seq[link]) & 0xFF
        self._seq[link] += 1
        return seq

    def _frame(self, link: _Link, name: str, /, **values: Any) -> bytes:
        """One packet from vehicle ``link.vehicle`` (compid 1) on ``link``."""
        return self.codec.frame_one(
            name, self._next_seq(link.index), int(self.sysids[link.vehicle]), 1, **values
        )

    def _queue(self, link: _Link, name: str, /, **values: Any) -> None:
        self._enqueue(link, self._frame(link, name, **values))

    def _enqueue(self, link: _Link, packet: bytes) -> None:
        """Queue one packet on ``link`` (sent at the next flush)."""
        if not link.outbox:
            self._dirty.append(link.index)
        link.outbox.append(packet)

    def _reply(self, link: _Link, addr: tuple[str, int], name: str, /, **values: Any) -> None:
        """Send one message straight to ``addr`` (answers addressed to one client).

        What the link has queued carries earlier sequence numbers (a refused command's STATUSTEXT, the
        telemetry of the tick): it goes out first, so that every packet leaves in the order of its number."""
        if link.cut_out:
            self.stats.cut_out += 1
            return
        if self._staged:
            self._commit()
        if link.outbox:
            self._flush_packets(link.network[0] if link.network is not None else link, self._take_outbox(link))
        pkt = self._frame(link, name, **values)
        if self._signer is not None:
            pkt = self._sign(link, [pkt])[0]
        self.stats.packets_out += 1
        self._sendto(link, pkt, addr)

    def _sign(self, link: _Link, packets: list[bytes]) -> list[bytes]:
        """``packets`` signed (link id: 0 on the API link, 1 on the GCS link), as PX4 does with a key set."""
        assert self._signer is not None
        sign, extras, link_id = self._signer.sign, self._crc_extras, link.kind
        return [sign(p, extras.get(p[7] | p[8] << 8 | p[9] << 16, 0), link_id) for p in packets]

    def _signature_check(self, link: _Link, key: bytes) -> Callable[[bytes, int, int, int, int], bool]:
        """The per-link packet filter of :meth:`Codec.parse`: verify signatures, reject replays (each link
        keeps its own streams, like a PX4 MAVLink channel) and, if required, unsigned packets."""
        verifier = signing.Verifier(key)
        require = self.config.require_signing
        check = verifier.check

        def accept(data: bytes, start: int, end: int, sysid: int, compid: int) -> bool:
            if not require and not (data[start] == 0xFD and data[start + 2] & signing.IFLAG_SIGNED):
                return True
            verdict = check(data, start, end)
            if verdict == signing.OK:
                return True
            self._rejected(link, verdict, sysid, compid)
            return False

        return accept

    def _rejected(self, link: _Link, verdict: int, sysid: int, compid: int) -> None:
        stats = self.stats
        if verdict == signing.UNSIGNED:
            stats.rejected_unsigned += 1
        elif verdict == signing.BAD_SIGNATURE:
            stats.rejected_bad_signature += 1
        else:
            stats.rejected_replay += 1
        key = (link.vehicle, verdict, sysid, compid)
        if key in self._rejections_logged or len(self._rejections_logged) >= MAX_LOGGED_SENDERS:
            return
        self._rejections_logged.add(key)
        _log.warning(
            "sysid %d: signing: dropped a packet from %d:%d (%s); further ones from it are counted, not logged",
            int(self.sysids[link.vehicle]),
            sysid,
            compid,
            signing.REASONS[verdict],
        )

    def _vehicle_links(self, i: int) -> list[_Link]:
        return [lk for lk in self._links if lk.vehicle == i]

    def _statustext(self, i: int, text: str, severity: int = 6, event: bool = False) -> None:
        """STATUSTEXT on every link of vehicle i (severity: MAV_SEVERITY, 6 INFO, 2 CRITICAL).

        Identical texts are rate-limited (wall clock) unless ``event``: a failsafe that fires once per
        occurrence must be reported each time, also when lockstep runs many occurrences per wall second.
        """
        now = time.monotonic()
        key = (i, text)
        if not event and now - self._statustext_last.get(key, -math.inf) < STATUSTEXT_REPEAT_S:
            return
        self._statustext_last[key] = now
        raw = text.encode("ascii", "replace")
        if len(raw) <= STATUSTEXT_CHUNK:
            for link in self._vehicle_links(i):
                self._queue(link, "STATUSTEXT", severity=severity, text=raw)
            return
        # Longer texts in chunks of one id (MAVLink 2), as PX4 and ArduPilot send them; a text of a whole number
        # of chunks ends with an empty one, so the receiver knows it is complete.
        self._text_id = self._text_id % 0xFFFF + 1
        chunks = [raw[k : k + STATUSTEXT_CHUNK] for k in range(0, len(raw), STATUSTEXT_CHUNK)]
        if len(raw) % STATUSTEXT_CHUNK == 0:
            chunks.append(b"")
        for link in self._vehicle_links(i):
            for seq, chunk in enumerate(chunks[:256]):
                self._queue(link, "STATUSTEXT", severity=severity, text=chunk, id=self._text_id, chunk_seq=seq)

    # ================================================================== incoming traffic

    def _on_datagram(self, link: _Link, addr: tuple[str, int], data: bytes) -> None:
        checks = self._checks
        network = link.network
        packets = self.codec.unpack_all(data, None if checks is None else checks[link.index])
        self.stats.packets_in += len(packets)
        fast = self._fast
        for msgid, sysid, compid, values in packets:
            entry = fast.get(msgid)
            if entry is None:
                msg = self.codec.inbound(msgid, sysid, compid, values)
                if network is None:
                    self._on_message(link, addr, msg)
                    continue
                # a shared port: to the vehicle the message names, or to every one
                target = msg.fields.get("target_system", 0)
                if not target:
                    for lk in network:
                        self._on_message(lk, addr, msg)
                elif (i := self._sysid_to_vehicle.get(int(target))) is not None:
                    self._on_message(network[i], addr, msg)
                continue
            where, handler = entry
            if network is None:
                self._on_values(link, addr, msgid, sysid, compid, values, handler)
                continue
            target = values[where] if where >= 0 else 0
            if target:
                if (i := self._sysid_to_vehicle.get(target)) is not None:
                    self._on_values(network[i], addr, msgid, sysid, compid, values, handler)
            elif msgid == 0:
                self._on_network_heartbeat(network, addr, sysid, compid, values)
            else:
                for lk in network:
                    self._on_values(lk, addr, msgid, sysid, compid, values, handler)

    def _admit(self, link: _Link, addr: tuple[str, int], sysid: int, compid: int, autopilot_heartbeat: bool) -> bool:
        """Whether a message from ``sysid:compid`` reaches a handler of ``link`` (its uplink not cut): other
        autopilots and senders outside ``allowed_client_sysids`` are ignored; an admitted sender's address
        becomes a peer. ``autopilot_heartbeat``: the message is an autopilot's HEARTBEAT."""
        if sysid in self._foreign_sysids:
            return False
        if autopilot_heartbeat:
            # Another autopilot (e.g. a different simulator sending to our port, or one of our own vehicles
            # looped back): never a client of ours. A system id that has already been a client keeps its
            # standing: one forged HEARTBEAT with a ground station's id must not cut that station off (found
            # by fuzzing).
            if sysid not in self._client_sysids:
                self._foreign_sysids.add(sysid)
            return False
        if compid == 1 and sysid in self._sysid_to_vehicle:
            return False  # an autopilot of this emulator heard back; not a client
        allowed = self.config.allowed_client_sysids
        if allowed is not None and sysid not in allowed:
            return False
        link.peers[addr] = time.monotonic()
        return True

    def _on_message(self, link: _Link, addr: tuple[str, int], msg: Inbound) -> None:
        """One arriving message for vehicle ``link.vehicle``: a cut uplink passes only the lockstep clock;
        then :meth:`_admit` and its handler."""
        if link.cut_in and msg.msgid != _SWARM_STEP_ACK_ID:
            self.stats.cut_in += 1
            return
        if not self._admit(link, addr, msg.sysid, msg.compid, False):
            return
        handler = self._handlers.get(msg.msgid)
        if handler is None:
            return
        self._client_sysids.add(msg.sysid)
        try:
            handler(link, addr, msg)
        except Exception:  # a malformed message must never stop the other vehicles
            self.stats.handler_errors += 1
            _log.exception("vehicle %d: error handling %s from %d:%d", link.vehicle, msg.name, msg.sysid, msg.compid)

    def _on_values(
        self,
        link: _Link,
        addr: tuple[str, int],
        msgid: int,
        sysid: int,
        compid: int,
        values: tuple[Any, ...],
        handler: Callable[[_Link, tuple[str, int], int, int, tuple[Any, ...]], None],
    ) -> None:
        """:meth:`_on_message` for a message of :attr:`_fast`, handled from its unpacked ``values``."""
        if link.cut_in and msgid != _SWARM_STEP_ACK_ID:
            self.stats.cut_in += 1
            return
        # _admit, inlined: two messages per vehicle and step come this way.
        if sysid in self._foreign_sysids:
            return
        if msgid == 0 and values[_HB_AUTOPILOT] != MAV_AUTOPILOT_INVALID and values[_HB_TYPE] != MAV_TYPE_GCS:
            if sysid not in self._client_sysids:
                self._foreign_sysids.add(sysid)
            return
        if compid == 1 and sysid in self._sysid_to_vehicle:
            return  # an autopilot of this emulator heard back; not a client
        allowed = self.config.allowed_client_sysids
        if allowed is not None and sysid not in allowed:
            return
        link.peers[addr] = time.monotonic()
        self._client_sysids.add(sysid)
        try:
            handler(link, addr, sysid, compid, values)
        except Exception:  # a malformed message must never stop the other vehicles
            self.stats.handler_errors += 1
            _log.exception("vehicle %d: error handling %s from %d:%d", link.vehicle, self.codec.spec(msgid).name,
                           sysid, compid)

    def _targets_me(self, link: _Link, fields: dict[str, Any], component: bool = True) -> bool:
        """PX4's filter: target_system ∈ {own, 0} and target_component ∈ {1, 0}."""
        ts = fields.get("target_system", 0)
        if ts not in (0, int(self.sysids[link.vehicle])):
            return False
        return not component or fields.get("target_component", 0) in (0, 1)

    def _on_heartbeat(self, link: _Link, addr: tuple[str, int], sysid: int, compid: int, v: tuple[Any, ...]) -> None:
        # Refreshes the peer (done in _admit); a ground station's also keeps the data link alive
        # (PX4's GCS-connection check looks at HEARTBEATs of type GCS only, on any link).
        if v[_HB_TYPE] != MAV_TYPE_GCS:
            return
        i = link.vehicle
        if self.ap[i] and sysid != int(self.ap_params.get(i, "MAV_GCS_SYSID")):
            return  # ArduPilot's GCS failsafe watches only the ground station MAV_GCS_SYSID names
        if self._gcs_heard_us[i] < 0 or self._dll_latched[i]:
            self._dll_dirty = True  # a vehicle starts being watched: its deadline may be the earliest
        self._gcs_heard_us[i] = self._t_us
        self._any_gcs = True
        if self._dll_latched[i]:
            self._dll_latched[i] = False
            self._statustext(i, "Connection to ground control station regained", event=True)

    def _on_network_heartbeat(
        self, network: list[_Link], addr: tuple[str, int], sysid: int, compid: int, v: tuple[Any, ...]
    ) -> None:
        """A HEARTBEAT on a shared port (it names no target): every vehicle hears it, as every PX4 on a radio
        network does, with the effect of :meth:`_on_values` and :meth:`_on_heartbeat` on each link in turn.

        The sender's checks and its peer address are the same for every vehicle and are done once; a ground
        station's heartbeat then keeps the data link of every vehicle whose uplink is not cut (ArduPilot: that
        names it in MAV_GCS_SYSID) alive, in one array update. A ground station sends one per vehicle link and
        second; the copies that repeat one at the same sim time change nothing and cost one comparison.
        """
        cut = self._api_cut_in
        if cut:
            self.stats.cut_in += cut  # as each cut vehicle's filter counts it
            if cut >= len(network):
                return
        autopilot = v[_HB_AUTOPILOT] != MAV_AUTOPILOT_INVALID and v[_HB_TYPE] != MAV_TYPE_GCS
        if not self._admit(network[0], addr, sysid, compid, autopilot):  # the network's links share the peers
            return
        self._client_sysids.add(sysid)
        if v[_HB_TYPE] != MAV_TYPE_GCS:
            return
        key = (sysid, self._t_us, self._link_state, self.params.version)
        if key == self._last_network_heartbeat:
            return  # the same ground station at the same instant, nothing changed since: idempotent
        self._last_network_heartbeat = key
        hears = ~self._api_cut_mask
        if self._any_ap:
            gcs_id = self.ap_params.values[:, ap.AP_PARAM_INDEX["MAV_GCS_SYSID"]].astype(np.int64)
            hears &= ~self.ap | (gcs_id == sysid)
        idx = np.flatnonzero(hears)
        if len(idx) == 0:
            return
        heard, latched = self._gcs_heard_us, self._dll_latched
        if bool(((heard[idx] < 0) | latched[idx]).any()):
            self._dll_dirty = True  # a vehicle starts being watched: its deadline may be the earliest
        heard[idx] = self._t_us
        self._any_gcs = True
        for i in np.flatnonzero(latched & hears).tolist():
            latched[i] = False
            self._statustext(i, "Connection to ground control station regained", event=True)

    def _on_ping(self, link: _Link, addr: tuple[str, int], msg: Inbound) -> None:
        f = msg.fields
        if f["target_system"] == 0 and f["target_component"] == 0:  # a request, not a reply
            self._reply(
                link,
                addr,
                "PING",
                time_usec=f["time_usec"],
                seq=f["seq"],
                target_system=msg.sysid,
                target_component=msg.compid,
            )

    def _on_timesync(self, link: _Link, addr: tuple[str, int], msg: Inbound) -> None:
        if msg.fields["tc1"] == 0:
            self._reply(link, addr, "TIMESYNC", tc1=self._t_us * 1000, ts1=msg.fields["ts1"])

    def _on_mission_request_list(self, link: _Link, addr: tuple[str, int], msg: Inbound) -> None:
        if self._targets_me(link, msg.fields):
            self._reply(
                link,
                addr,
                "MISSION_COUNT",
                count=0,
                target_system=msg.sysid,
                target_component=msg.compid,
                mission_type=msg.fields["mission_type"],
            )

    def _on_request_data_stream(self, link: _Link, addr: tuple[str, int], msg: Inbound) -> None:
        """REQUEST_DATA_STREAM, as ArduCopter takes it (PX4 ignores it): every message of the stream group
        (ALL: every group) at the rate, on this link; rate 0 or start_stop 0 stops them. No answer. A later
        SET_MESSAGE_INTERVAL of one of them overrides its rate, and the group's next request overrides that."""
        f = msg.fields
        if not self.ap[link.vehicle] or not self._targets_me(link, f):
            return
        start_stop = int(f["start_stop"])
        if start_stop not in (0, 1):
            return  # ArduPilot ignores other values
        rate = int(f["req_message_rate"]) if start_stop == 1 else 0
        stream = int(f["req_stream_id"])
        if stream == ap.DATA_STREAM_ALL:
            names = [name for group in ap.DATA_STREAMS.values() for name in group]
        elif stream in ap.DATA_STREAMS:
            names = list(ap.DATA_STREAMS[stream])
        else:
            return
        interval = ap.stream_interval_us(rate)
        for name in names:
            s = _STREAM_INDEX[name]
            self._interval[s, link.index] = interval
            self._next_due[s, link.index] = self._t_us + max(interval, 0)
        self._update_min_due()

    # ------------------------------------------------------------------ parameters

    def _param_count(self, i: int) -> int:
        return self.ap_params.count if self.ap[i] else self.params.count

    def _param_index(self, i: int, name: str) -> int:
        """Index of a parameter name in vehicle i's table (KeyError if it has none of that name)."""
        return self.ap_params.index(name) if self.ap[i] else self.params.index(name)

    def _param_value(self, link: _Link, index: int) -> dict[str, Any]:
        if self.ap[link.vehicle]:
            # ArduPilot sends every parameter C-cast: the value itself in the float field.
            q = ap.AP_PARAM_DEFS[index]
            return {
                "param_id": q.name.encode(),
                "param_value": float(self.ap_params.values[link.vehicle, index]),
                "param_type": q.type,
                "param_count": self.ap_params.count,
                "param_index": index,
            }
        p = PARAM_DEFS[index]
        return {
            "param_id": p.name.encode(),
            "param_value": self.params.wire_value(link.vehicle, index),
            "param_type": p.type,
            "param_count": self.params.count,
            "param_index": index,
        }

    def _on_param_request_read(self, link: _Link, addr: tuple[str, int], msg: Inbound) -> None:
        f = msg.fields
        if not self._targets_me(link, f):
            return
        index = int(f["param_index"])
        if index < 0:
            try:
                index = self._param_index(link.vehicle, f["param_id"])
            except KeyError:
                return  # PX4 (and ArduPilot) stay silent for unknown names; the client times out
        if 0 <= index < self._param_count(link.vehicle):
            self._reply(link, addr, "PARAM_VALUE", **self._param_value(link, index))

    def _on_param_request_list(self, link: _Link, addr: tuple[str, int], msg: Inbound) -> None:
        if not self._targets_me(link, msg.fields):
            return
        self._param_jobs = [j for j in self._param_jobs if not (j.link == link.index and j.addr == addr)]
        self._param_jobs.append(_ParamListJob(link.index, addr, 0))

    def _service_param_jobs(self, now: float) -> None:
        if not self._param_jobs or now - self._last_param_burst < 0.02:
            return
        self._last_param_burst = now
        for job in list(self._param_jobs):
            link = self._links[job.link]
            count = self._param_count(link.vehicle)
            for _ in range(PARAM_BURST):
                if job.next_index >= count:
                    break
                self._reply(link, job.addr, "PARAM_VALUE", **self._param_value(link, job.next_index))
                job.next_index += 1
            if job.next_index >= count:
                self._param_jobs.remove(job)

    def _on_param_set(self, link: _Link, addr: tuple[str, int], msg: Inbound) -> None:
        f = msg.fields
        if not self._targets_me(link, f):
            return
        name = f["param_id"]
        try:
            index = self._param_index(link.vehicle, name)
        except KeyError:
            return  # unknown name: no answer, as PX4 and ArduPilot
        if self.ap[link.vehicle]:
            self._ap_param_set(link.vehicle, name, float(f["param_value"]))  # C-cast, whatever the type
        elif name != "MAV_SYS_ID":  # the system id changes only after a reboot in PX4: keep it
            self.params.set_from_wire(link.vehicle, name, float(f["param_value"]))
        # The echo is the acknowledgement; every listener of the link (the sender included) sees it.
        self._queue(link, "PARAM_VALUE", **self._param_value(link, index))

    # ------------------------------------------------------------------ lockstep acks

    def _on_swarm_step_ack(
        self, link: _Link, addr: tuple[str, int], sysid: int, compid: int, v: tuple[Any, ...]
    ) -> None:
        ts = v[_ACK_TARGET]
        if (ts and ts != self._sysid_list[link.vehicle]) or v[_ACK_TARGET + 1] not in (0, 1):
            return  # PX4's filter (_targets_me)
        key = (link.vehicle, sysid, compid)
        client = self._clients.get(key)
        step = v[_ACK_STEP]
        if client is None:
            self._clients[key] = _Client(link.vehicle, sysid, compid, step, time.monotonic())
            if step < self._wait_k:
                self._unacked += 1  # registered during a wait: waited for too
        else:
            if client.last_step < self._wait_k <= step:
                self._unacked -= 1
                if self._first_ack_wall is None:
                    self._first_ack_wall = time.monotonic()
            client.last_step = max(client.last_step, step)

    def _lockstep_wait(self, k: int) -> None:
        """Block until every registered client acked step k; drop the ones silent for ack_timeout_s."""
        start = time.monotonic()
        with self._lock:
            for client in self._clients.values():
                client.waiting_since_wall = start
            self._wait_k = k
            self._unacked = sum(1 for c in self._clients.values() if c.last_step < k)
            self._first_ack_wall = None
        last_send = start
        next_check = start  # the clients are walked (timeouts, resends) only from here on
        timeout = self.config.ack_timeout_s
        coalesced = False  # paused once for the burst of acks
        waited = False  # and still had to wait after the pause
        spin_until = start + SPIN_S if self._ack_wait_s < SPIN_S else start
        try:
            while True:
                with self._lock:
                    now = time.monotonic()
                    if self._unacked > 0 and now >= next_check:
                        pending = [c for c in self._clients.values() if c.last_step < k]
                        for c in pending:
                            if now - c.waiting_since_wall >= timeout:
                                del self._clients[(c.vehicle, c.sysid, c.compid)]
                                self.stats.dropped_clients += 1
                                self._statustext(c.vehicle, f"Lockstep client {c.sysid}:{c.compid} dropped", 4)
                        pending = [c for c in self._clients.values() if c.last_step < k]
                        self._unacked = len(pending)
                        if pending:
                            if now - last_send >= RESEND_STEP_S:
                                last_send = now
                                self._emit_swarm_step(np.array(sorted({c.vehicle for c in pending}), dtype=np.int64))
                            deadline = min(c.waiting_since_wall for c in pending) + timeout
                            next_check = min(deadline, last_send + RESEND_STEP_S)
                    if self._unacked <= 0:
                        if coalesced and not waited:
                            # Everything was in when the pause ended: the burst was shorter than the guess
                            # (by how much is unknown); guess shorter next time.
                            self._ack_burst_s *= COALESCE_SHRINK
                        elif self._first_ack_wall is not None:
                            # Woken by each datagram (or by the last ones, after the pause): the burst as it was.
                            self._ack_burst_s = time.monotonic() - self._first_ack_wall
                        self._flush()
                        return
                    first = self._first_ack_wall
                    if coalesced:
                        waited = True
                if time.monotonic() < spin_until:
                    os.sched_yield()
                    self._service_io(0.0)
                    continue
                if (not coalesced and first is not None and self._ack_burst_s >= COALESCE_MIN_S
                        and self._unacked >= COALESCE_MIN_ACKS):
                    # The step's acks are arriving, one client datagram after another: instead of waking for
                    # each (a wake-up costs more than a datagram here), pause for about the burst's length,
                    # then take in everything that came.
                    coalesced = True
                    wake = min(first + min(self._ack_burst_s, COALESCE_MAX_S), next_check)
                    delay = wake - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                    self._service_io(0.0)
                    continue
                self._service_io(next_check - time.monotonic())
        finally:
            self._wait_k = -1
            self._ack_wait_s += SPIN_SMOOTHING * (time.monotonic() - start - self._ack_wait_s)

    def _heartbeat_keepalive(self, now: float) -> None:
        """While lockstep time stands still, keep 1 Hz heartbeats going so clients stay connected."""
        if now < self._next_keepalive_wall:
            return
        self._next_keepalive_wall = now + 0.1  # check the links at most ten times per wall second
        s = _STREAM_INDEX["HEARTBEAT"]
        due = [
            lk.index
            for lk in self._links
            if now - lk.last_heartbeat_wall >= HEARTBEAT_KEEPALIVE_S and self._interval[s, lk.index] > 0
        ]
        if due:
            self._emit_stream(s, np.array(due, dtype=np.int64))

    # ------------------------------------------------------------------ commands

    def _on_command(self, link: _Link, addr: tuple[str, int], msg: Inbound) -> None:
        f = msg.fields
        if not self._targets_me(link, f):
            return  # not for this vehicle: PX4 drops it silently (no ACK)
        command = int(f["command"])
        if msg.msgid == 76:
            params = [float(f[f"param{k}"]) for k in range(1, 8)]
            frame = None
            sent = list(enumerate(params, 1))  # (param number, value) of the floats the client sent
        else:
            frame = int(f["frame"])
            # COMMAND_INT carries x/y as degE7 integers; 0 and INT32_MAX mean "not set".
            x, y = int(f["x"]), int(f["y"])
            lat = math.nan if x in (0, 0x7FFFFFFF) else x / 1e7
            lon = math.nan if y in (0, 0x7FFFFFFF) else y / 1e7
            params = [
                float(f["param1"]),
                float(f["param2"]),
                float(f["param3"]),
                float(f["param4"]),
                lat,
                lon,
            ]
            params.append(float(f["z"]))
            sent = [*enumerate(params[:4], 1), (7, params[6])]  # x and y (5, 6) are integers
        try:
            if self.ap[link.vehicle] and not all(x - x == 0.0 for _, x in sent):
                result = self._ap_nan_command(link.vehicle, msg, command, sent)
            else:
                result = self._execute(link, addr, command, params, frame)
        except Exception:  # still answer exactly once, then report the bug
            _log.exception("vehicle %d: command %d failed", link.vehicle, command)
            self.stats.handler_errors += 1
            result = RESULT_FAILED
        self._reply(
            link,
            addr,
            "COMMAND_ACK",
            command=command,
            result=result,
            progress=0,
            result_param2=0,
            target_system=msg.sysid,
            target_component=msg.compid,
        )
        # Requested messages go out after their ACK, as PX4 does.
        pending, self._pending_after_ack = self._pending_after_ack, []
        for fn in pending:
            fn()

    def _ap_nan_command(self, i: int, msg: Inbound, command: int, sent: list[tuple[int, float]]) -> int:
        """A command with a NaN (or infinite) param for an ArduPilot vehicle: real ArduCopter SITL dies of a
        floating point exception on it (it compares the value, or converts it to an integer: param 5 and 6 of
        every COMMAND_LONG), hardware refuses it. Refused (DENIED), counted, and logged as an error once per
        vehicle and command, so that a test of a client sees the command that would have killed the autopilot."""
        self.stats.would_crash_ardupilot += 1
        self.stats.rejected_nonfinite += 1
        key = (i, command)
        if key not in self._nan_logged:
            self._nan_logged.add(key)
            k = next(k for k, x in sent if x - x != 0.0)
            _log.error("sysid %d: " + ap.NAN_CRASH, int(self.sysids[i]), "LONG" if msg.msgid == 76 else "INT",
                       command, k, msg.sysid, msg.compid)
        return RESULT_DENIED

    def _deny_nonfinite(self) -> int:
        """DENIED for a NaN or infinity where a command needs a number (counted in Stats.rejected_nonfinite)."""
        self.stats.rejected_nonfinite += 1
        return RESULT_DENIED

    def _execute(
        self, link: _Link, addr: tuple[str, int], cmd: int, p: list[float], frame: int | None
    ) -> int:
        i = link.vehicle
        if self.ap[i] and cmd in _AP_COMMANDS:
            return self._ap_execute(i, cmd, p)
        if cmd == CMD_COMPONENT_ARM_DISARM:
            if not math.isfinite(p[0]):
                return self._deny_nonfinite()
            force = math.isfinite(p[1]) and int(round(p[1])) == px4.FORCE_MAGIC
            if int(round(p[0])) == 1:
                return RESULT_ACCEPTED if self._arm(i, force) else RESULT_TEMP_REJECTED
            return RESULT_ACCEPTED if self._disarm_command(i, force) else RESULT_TEMP_REJECTED
        if cmd == CMD_DO_SET_MODE:
            if not (math.isfinite(p[0]) and math.isfinite(p[1])):
                return self._deny_nonfinite()
            if not int(p[0]) & px4.MODE_FLAG_CUSTOM_MODE_ENABLED:
                # PX4 would map plain base_mode flags to manual/auto modes; none is available here.
                self._statustext(i, "Mode change without custom mode not supported", 4)
                return RESULT_TEMP_REJECTED
            sub = int(round(p[2])) if math.isfinite(p[2]) else 0
            mode = px4.mode_from_main_sub(int(round(p[1])), sub)
            if mode is None:
                self._statustext(i, "Unsupported mode", 4)
                return RESULT_TEMP_REJECTED
            return RESULT_ACCEPTED if self._set_mode(i, mode, user=True) else RESULT_TEMP_REJECTED
        if cmd == CMD_NAV_TAKEOFF:
            return self._cmd_takeoff(i, p, frame)
        if cmd == CMD_NAV_LAND:
            target = self._latlon_to_local(i, p[4], p[5])
            ok = self._set_mode(i, Mode.LAND, user=True, land_xy=target)
            if ok:
                self._statustext(i, px4.TEXT_LANDING_HERE)
            return RESULT_ACCEPTED if ok else RESULT_TEMP_REJECTED
        if cmd == CMD_NAV_RETURN_TO_LAUNCH:
            return RESULT_ACCEPTED if self._set_mode(i, Mode.RTL, user=True) else RESULT_TEMP_REJECTED
        if cmd == CMD_REQUEST_MESSAGE:
            if not math.isfinite(p[0]):
                return self._deny_nonfinite()
            msgid = int(round(p[0]))
            if self.ap[i] and msgid not in ap.AP_MESSAGE_IDS:
                return RESULT_FAILED  # ArduPilot: no ap_message for it
            if not self._can_send_once(msgid):
                return RESULT_UNSUPPORTED
            self._pending_after_ack.append(lambda: self._send_once(link, msgid))
            return RESULT_ACCEPTED
        if cmd == CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            if self.ap[i] and p[0] != 1.0:
                return RESULT_FAILED  # ArduPilot answers param 1 = 1 only
            self._pending_after_ack.append(lambda: self._send_once(link, 148))
            return RESULT_ACCEPTED
        if cmd == CMD_GET_MESSAGE_INTERVAL:
            return self._get_message_interval(link, p[0])
        if cmd == CMD_SET_MESSAGE_INTERVAL:
            if not (math.isfinite(p[0]) and math.isfinite(p[1])):
                return self._deny_nonfinite()
            msgid = int(p[0])
            if self.ap[i] and msgid not in ap.AP_MESSAGE_IDS:
                self._statustext(i, f"No ap_message for mavlink id ({msgid})")  # ArduPilot's text, INFO
                return RESULT_DENIED
            if msgid == 0 and not self.ap[i]:
                return RESULT_FAILED  # PX4 refuses to change its HEARTBEAT rate
            s = self._stream_of(msgid)
            if s is None:
                return RESULT_UNSUPPORTED
            # Clamped: a huge finite interval (1e30 µs) would overflow the int64 schedule (OverflowError).
            interval = int(round(min(max(p[1], -1.0), MAX_INTERVAL_US)))
            if interval == 0:
                new = int(self._default_interval[s, link.index])
            elif interval < 0:
                new = -1
            else:
                new = max(interval, 1)
            self._interval[s, link.index] = new
            self._next_due[s, link.index] = self._t_us + max(new, 0)
            self._update_min_due()
            return RESULT_ACCEPTED
        return RESULT_UNSUPPORTED

    def _stream_of(self, msgid: int) -> int | None:
        """Index in STREAMS of a message id (None: not a stream of the emulator)."""
        return _STREAM_INDEX.get(self.codec.spec(msgid).name) if self.codec.known(msgid) else None

    def _get_message_interval(self, link: _Link, param1: float) -> int:
        """MAV_CMD_GET_MESSAGE_INTERVAL: MESSAGE_INTERVAL after the ACK, with the interval on this link, µs.
        PX4 says 0 for a message it does not stream; ArduPilot -1 for one it could stream but does not, 0 for
        one it has no ap_message for."""
        if not math.isfinite(param1):
            return self._deny_nonfinite()
        msgid = int(param1)
        if not 0 <= msgid <= 0xFFFF:
            return RESULT_DENIED
        s = self._stream_of(msgid)
        interval = int(self._interval[s, link.index]) if s is not None else -1
        if self.ap[link.vehicle]:
            value = 0 if msgid not in ap.AP_MESSAGE_IDS else (interval if interval > 0 else -1)
        else:
            value = max(interval, 0)
        value = min(value, 0x7FFFFFFF)  # int32 on the wire (the longest interval is 1 h)
        self._pending_after_ack.append(
            lambda: self._queue(link, "MESSAGE_INTERVAL", message_id=msgid, interval_us=value))
        return RESULT_ACCEPTED

    def _latlon_to_local(self, i: int, lat: float, lon: float) -> tuple[float, float] | None:
        """Local NED (north, east) of a lat/lon (deg) for vehicle i; None if unset (NaN or 0,0)."""
        if not (math.isfinite(lat) and math.isfinite(lon)) or (lat == 0.0 and lon == 0.0):
            return None
        north = (lat - self.config.ref_lat_deg) * self._m_per_deg_lat - self.spawn[i, 0]
        east = (lon - self.config.ref_lon_deg) * self._m_per_deg_lon - self.spawn[i, 1]
        return (north, east)

    def _cmd_takeoff(self, i: int, p: list[float], frame: int | None) -> int:
        home_alt = float(self.home_alt[i])
        alt = p[6]
        if math.isfinite(alt) and frame in (3, 6):  # COMMAND_INT with a relative-altitude frame
            alt += home_alt
        if not math.isfinite(alt):
            alt = home_alt + self.params.get(i, "MIS_TAKEOFF_ALT")
        target_z = home_alt - alt  # NED, local frame origin at home altitude
        current_z = float(self.phys.p[i, 2])
        if target_z > current_z:
            self._statustext(i, "Already higher than takeoff altitude", 4)
            target_z = current_z
        xy = self._latlon_to_local(i, p[4], p[5])
        if xy is None:
            xy = (float(self.phys.p[i, 0]), float(self.phys.p[i, 1]))
        ok = self._set_mode(i, Mode.TAKEOFF, user=True, takeoff=(xy[0], xy[1], target_z))
        return RESULT_ACCEPTED if ok else RESULT_TEMP_REJECTED

    def _can_send_once(self, msgid: int) -> bool:
        if msgid in (148, 242, 49):
            return True
        return self.codec.known(msgid) and self.codec.spec(msgid).name in _STREAM_INDEX

    def _send_once(self, link: _Link, msgid: int) -> None:
        if msgid == 148 and self.ap[link.vehicle]:
            i = link.vehicle
            self._queue(
                link,
                "AUTOPILOT_VERSION",
                capabilities=ap.CAPABILITIES,
                uid=0x5357_524D_0000_0000 | int(self.sysids[i]),
                flight_sw_version=ap.FLIGHT_SW_VERSION,
                flight_custom_version=list(ap.FLIGHT_CUSTOM_VERSION),
                middleware_sw_version=0,
                os_sw_version=0,
                board_version=0,
                vendor_id=0,
                product_id=0,
            )
            return
        if msgid == 148:
            i = link.vehicle
            self._queue(
                link,
                "AUTOPILOT_VERSION",
                capabilities=px4.CAPABILITIES,
                uid=0x5357_524D_0000_0000 | int(self.sysids[i]),
                flight_sw_version=px4.FLIGHT_SW_VERSION,
                middleware_sw_version=px4.FLIGHT_SW_VERSION,
                os_sw_version=0,
                board_version=0,
                vendor_id=0,
                product_id=0,
            )
            return
        name = self.codec.spec(msgid).name
        self._emit_stream(_STREAM_INDEX[name], np.array([link.index], dtype=np.int64), force=True)

    # ------------------------------------------------------------------ state machine

    def _mode_of(self, i: int) -> Mode:
        return px4.MODES[int(self.mode[i])]

    def _stream_fresh(self, i: int) -> bool:
        return bool(self._t_us - self.sp_time_us[i] <= self.params.get(i, "COM_OF_LOSS_T") * 1e6)

    def _arm(self, i: int, force: bool) -> bool:
        if self.armed[i]:
            return True  # idempotent under retries
        mode = self._mode_of(i)
        if not force:
            reason = None
            if self.terminated[i]:
                reason = "flight termination active"
            elif not self.landed[i]:
                reason = "vehicle not landed"
            elif mode in px4.PREVENT_ARMING_MODES:
                reason = f"mode {mode.name} prevents arming"
            elif mode == Mode.OFFBOARD and not self._stream_fresh(i):
                # PX4's health check "No offboard signal" is an event; its text is the general one (CRITICAL).
                self._statustext(i, px4.TEXT_ARM_HEALTH, 2)
                return False
            elif self.battery[i] < self.params.get(i, "BAT_CRIT_THR"):
                reason = "battery critically low"  # PX4's battery check fails below BAT_CRIT_THR
            if reason is not None:
                self._statustext(i, f"Arming denied: {reason}", 4)
                return False
        self.armed[i] = True
        self.failsafe[i] = False
        self.arm_time_us[i] = self._t_us
        # As PX4, a battery level already reached at arming (a forced arm) triggers no action in flight.
        self._bat_acted[i] = max(int(self._bat_acted[i]), int(self._bat_warned[i]))
        self.airborne_since_arm[i] = not self.landed[i]
        if mode in _HOLDING_MODES:
            self.hold_pt[i] = self.phys.p[i]
        self._statustext(i, px4.TEXT_ARMED)
        return True

    def _disarm_command(self, i: int, force: bool) -> bool:
        if not self.armed[i]:
            return True
        if not force and not self.landed[i]:
            if self.ap[i]:
                self._statustext(i, "Disarming denied: not landed", 4)
            else:
                self._statustext(i, px4.TEXT_DISARM_DENIED, 2)
            return False
        self._disarm(i, "external command")
        return True

    def _disarm(self, i: int, reason: str) -> None:
        """Disarm vehicle i; ``reason`` completes "Disarmed by ...": external command, landing, auto preflight
        disarming."""
        self.armed[i] = False
        self.failsafe[i] = False
        self._fs_delayed[i] = 0
        mode = self._mode_of(i)
        if self.ap[i]:
            # ArduCopter keeps its mode when it disarms (after LAND it shows LAND); a disarmed guided
            # takeoff is back to GUIDED's hold.
            self.ap_engaged[i] = False
            if mode == Mode.TAKEOFF:
                self._enter_mode(i, Mode.OFFBOARD)
            self._statustext(i, f"Disarmed by {reason}")
            return
        if mode in px4.PREVENT_ARMING_MODES or mode == Mode.TAKEOFF:
            # PX4 returns to the last user-selected mode that allows arming (normally Hold).
            self._enter_mode(i, px4.MODES[int(self.user_mode[i])])
        self._statustext(i, px4.TEXT_DISARMED.format(reason))

    def _set_mode(
        self,
        i: int,
        mode: Mode,
        user: bool,
        takeoff: tuple[float, float, float] | None = None,
        land_xy: tuple[float, float] | None = None,
    ) -> bool:
        """Mode change as requested by a client; False (with STATUSTEXT) when PX4 would refuse it."""
        current = self._mode_of(i)
        if mode not in px4.SELECTABLE_MODES:
            self._statustext(i, f"Switching to {mode.name} is not available", 4)
            return False
        if self.terminated[i]:
            self._statustext(i, "Flight termination active", 4)
            return False
        if mode == Mode.OFFBOARD and not self._stream_fresh(i) and self.armed[i]:
            # Disarmed, PX4 takes any mode (arming then fails its checks); armed, Offboard needs the stream.
            self._statustext(i, px4.TEXT_MODE_NOT_AVAILABLE.format("Offboard"), 2)
            return False
        if user:
            self.failsafe[i] = False
            self._fs_delayed[i] = 0  # a mode change ends a delayed failsafe action, as in PX4
            if mode not in px4.PREVENT_ARMING_MODES and mode != Mode.TAKEOFF:
                self.user_mode[i] = MODE_INDEX[mode]
        if mode == current and takeoff is None and land_xy is None:
            return True  # re-selecting the active mode changes nothing (MAVSDK retries)
        self._enter_mode(i, mode, takeoff=takeoff, land_xy=land_xy)
        return True

    def _enter_mode(
        self,
        i: int,
        mode: Mode,
        takeoff: tuple[float, float, float] | None = None,
        land_xy: tuple[float, float] | None = None,
        shown: CopterMode | None = None,
    ) -> None:
        """Switch vehicle i's internal mode; ``shown``: the ArduCopter mode an ArduPilot vehicle then
        reports (default: the one that behaves like ``mode``, :data:`sitl.mavlink.ardupilot.SHOWN`)."""
        p = self.phys.p[i]
        v = self.phys.v[i]
        self.mode[i] = MODE_INDEX[mode]
        if self.ap[i]:
            self.ap_mode[i] = int(shown if shown is not None else ap.SHOWN.get(mode, CopterMode(self.ap_mode[i])))
            self.ap_engaged[i] = False
            if mode == Mode.OFFBOARD:
                self._ap_guided_hold(i)
                return
        if mode in _HOLDING_MODES:
            # Hold at the braking point, as PX4 does, rather than snapping back (Position mode without sticks
            # holds too).
            acc = max(float(min(self.params.get(i, "MPC_ACC_HOR_MAX"), self._profile_acc[i])), 0.5)
            speed = math.hypot(v[0], v[1])
            brake = speed / (2.0 * acc)
            self.hold_pt[i] = (p[0] + v[0] * brake, p[1] + v[1] * brake, min(p[2], 0.0))
        elif mode == Mode.TAKEOFF:
            if takeoff is None:
                takeoff = (float(p[0]), float(p[1]), -self.params.get(i, "MIS_TAKEOFF_ALT"))
            self.takeoff_target[i] = takeoff
        elif mode == Mode.LAND:
            self.land_xy[i] = land_xy if land_xy is not None else (p[0], p[1])
        elif mode == Mode.RTL:
            self.rtl_z[i] = min(float(p[2]), -self.params.get(i, "RTL_RETURN_ALT"))
            self.rtl_phase[i] = 2 if self.landed[i] else 0
            self.land_xy[i] = (0.0, 0.0)

    def _offboard_lost(self, i: int) -> None:
        # A mode fallback in PX4: never delayed by COM_FAIL_ACT_T; its only text is the generic one.
        action = px4.offboard_loss_action(int(self.params.get(i, "COM_OBL_RC_ACT")))
        self._failsafe(i, action)
        self._statustext(i, px4.TEXT_FAILSAFE, 2, event=True)

    def _failsafe(self, i: int, action: FailsafeAction) -> None:
        """Apply a failsafe action to vehicle i (NONE/WARN: nothing; the caller reports it).

        A failsafe never steps down from a more severe mode the vehicle is already in: Hold or Return
        leave a landing alone, Hold leaves a return alone (PX4 keeps the most severe active action).
        """
        if action <= FailsafeAction.WARN:
            return
        mode = int(self.mode[i])
        if action <= FailsafeAction.RTL and (mode == _LAND or (mode == _RTL and action < FailsafeAction.RTL)):
            self.failsafe[i] = True
            return
        self.failsafe[i] = True
        if action == FailsafeAction.POSITION:
            self._enter_mode(i, Mode.POSCTL)
        elif action == FailsafeAction.RTL:
            self._enter_mode(i, Mode.RTL)
        elif action == FailsafeAction.LAND:
            self._enter_mode(i, Mode.LAND)
        elif action == FailsafeAction.TERMINATE:
            self.terminated[i] = True
            self.armed[i] = False
            self.mode[i] = MODE_INDEX[Mode.TERMINATION]
        elif action == FailsafeAction.DISARM:
            self.armed[i] = False
            self.failsafe[i] = False
            self._enter_mode(i, Mode.HOLD)
        else:
            self._enter_mode(i, Mode.HOLD)
        self._status_dirty = True

    def _on_set_mode(self, link: _Link, addr: tuple[str, int], msg: Inbound) -> None:
        f = msg.fields
        if f["target_system"] not in (0, int(self.sysids[link.vehicle])):
            return
        if self.ap[link.vehicle]:
            # ArduPilot answers the legacy message too, with a COMMAND_ACK whose command is SET_MODE's id.
            ok = bool(int(f["base_mode"]) & px4.MODE_FLAG_CUSTOM_MODE_ENABLED) and self._ap_set_mode(
                link.vehicle, int(f["custom_mode"]))
            self._reply(link, addr, "COMMAND_ACK", command=11, result=RESULT_ACCEPTED if ok else RESULT_FAILED,
                        progress=0, result_param2=0, target_system=msg.sysid, target_component=msg.compid)
            return
        if not int(f["base_mode"]) & px4.MODE_FLAG_CUSTOM_MODE_ENABLED:
            return
        cm = int(f["custom_mode"])
        mode = px4.mode_from_main_sub((cm >> 16) & 0xFF, (cm >> 24) & 0xFF)
        if mode is not None:
            self._set_mode(link.vehicle, mode, user=True)

    # ------------------------------------------------------------------ offboard setpoints

    def _on_set_position_target_local_ned(
        self, link: _Link, addr: tuple[str, int], sysid: int, compid: int, v: tuple[Any, ...]
    ) -> None:
        ts = v[_SP_TARGET]
        if (ts and ts != self._sysid_list[link.vehicle]) or v[_SP_TARGET + 1] not in (0, 1):
            return  # PX4's filter (_targets_me)
        i = link.vehicle
        if self.ap[i]:
            self._ap_setpoint(i, self.codec.fields(84, v))
            return
        frame = v[_SP_FRAME]
        if frame not in (MAV_FRAME_LOCAL_NED, MAV_FRAME_BODY_NED):
            self._reject_setpoint(i, "rejected_setpoint", "Offboard: coordinate frame unsupported")
            return
        mask = v[_SP_MASK]
        plan = _SP_PLANS.get(mask)
        if plan is None:
            plan = _SP_PLANS[mask] = _setpoint_plan(mask)
        # Plain floats until the end: a setpoint arrives every step per vehicle, and numpy on 3-vectors
        # costs more than the checks themselves. setpoint: the 9 axes, yaw and yaw rate, NaN where ignored.
        setpoint = [math.nan] * 11
        for k in plan.used:
            x = v[k + 1]
            if x - x != 0.0:  # NaN or infinite
                self._reject_setpoint(i, "rejected_nonfinite", "Offboard: non-finite setpoint rejected")
                return
            setpoint[k] = x
        for k, limit, what in plan.bounded:
            if abs(setpoint[k]) > limit:
                self._reject_setpoint(i, "rejected_absurd", f"Offboard: absurd {what} setpoint rejected")
                return
        if plan.refused is not None:
            self._reject_setpoint(i, "rejected_setpoint", plan.refused)
            return
        yaw, yaw_rate = setpoint[9], setpoint[10]
        if frame == MAV_FRAME_LOCAL_NED:
            if self._drifting:  # a position in the frame the vehicle reports: where it is in truth
                setpoint[0] -= float(self._drift[i, 0])
                setpoint[1] -= float(self._drift[i, 1])
            self._sp[i] = setpoint  # position, velocity, acceleration, yaw, yaw rate in one row
            self.sp_time_us[i] = self._t_us
            return
        pos, vel, acc = np.array(setpoint[0:3]), np.array(setpoint[3:6]), np.array(setpoint[6:9])
        if frame == MAV_FRAME_BODY_NED:
            pos[:] = math.nan  # PX4 ignores body-frame positions
            # Velocity turns with the heading only; a complete acceleration vector with the full
            # attitude. Axes mixed with an unset one stay unset (NaN propagates).
            c, s = math.cos(self.phys.yaw[i]), math.sin(self.phys.yaw[i])
            vel = np.array([c * vel[0] - s * vel[1], s * vel[0] + c * vel[1], vel[2]])
            if np.isfinite(acc).all():
                acc = self._body_to_ned(i) @ acc
            else:
                acc = np.array([c * acc[0] - s * acc[1], s * acc[0] + c * acc[1], acc[2]])
            if math.isfinite(yaw):
                yaw = float(wrap_pi(np.array(self.phys.yaw[i] + yaw)))  # body yaw is relative to the heading
        if not (np.isfinite(pos).any() or np.isfinite(vel).any() or np.isfinite(acc).any()):
            self._reject_setpoint(i, "rejected_setpoint", "Offboard: invalid setpoint (all ignored)")
            return
        self.sp_pos[i] = pos
        self.sp_vel[i] = vel
        self.sp_acc[i] = acc
        self.sp_yaw[i] = yaw
        self.sp_yaw_rate[i] = yaw_rate
        self.sp_time_us[i] = self._t_us

    def _reject_setpoint(self, i: int, counter: str, text: str) -> None:
        """Count a refused setpoint, tell the vehicle's links (STATUSTEXT, rate-limited) and log the first
        refusal of each kind per vehicle (a flood of bad setpoints must not flood the log)."""
        setattr(self.stats, counter, getattr(self.stats, counter) + 1)
        self._statustext(i, text, 4)
        key = (i, counter)
        if key not in self._setpoint_rejections_logged:
            self._setpoint_rejections_logged.add(key)
            _log.warning("sysid %d: %s; further ones are counted in stats.%s, not logged",
                         int(self.sysids[i]), text, counter)

    def _body_to_ned(self, i: int) -> np.ndarray:
        """Rotation body FRD -> NED of vehicle i (ZYX Euler: yaw, pitch, roll)."""
        self._ensure_derived()
        roll, pitch = self._roll[i], self._pitch[i]
        yaw = self.phys.yaw[i]
        cr, sr, cp, sp, cy, sy = (
            math.cos(roll),
            math.sin(roll),
            math.cos(pitch),
            math.sin(pitch),
            math.cos(yaw),
            math.sin(yaw),
        )
        return np.array(
            [
                [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                [-sp, cp * sr, cp * cr],
            ]
        )

    # ================================================================== ArduPilot personality

    def _init_ardupilot(self) -> None:
        """Per-vehicle personality and the ArduCopter state (mode shown, guided target, boot stage)."""
        cfg = self.config
        n = self.n
        self.ap = np.array([cfg.autopilot(i) == "ardupilot" for i in range(n)], dtype=bool)
        self._any_ap = bool(self.ap.any())
        overrides: list[Any] = list(cfg.ardupilot_params) if cfg.ardupilot_params else [None] * n
        if cfg.geofence is not None:  # a fence given to the emulator is an uploaded one: enabled
            overrides = [{"FENCE_ENABLE": 1.0, **(o or {})} for o in overrides]
        self.ap_params = ap.ApParamTable(n, cfg.sysids(), overrides)
        self.ap_mode = np.full(n, int(CopterMode.STABILIZE), dtype=np.int64)  # ArduCopter boots in STABILIZE
        self.ap_engaged = np.zeros(n, dtype=bool)
        """GUIDED taken over by a client in the air (the swarm's control; :meth:`flight_status`)."""
        self.g_sub = np.zeros(n, dtype=np.int64)  # GuidedSub
        self.g_v0 = np.zeros((n, 3))  # velocity target at g_t0, m/s NED
        self.g_a = np.zeros((n, 3))  # its rate of change, m/s^2 NED
        self.g_t0 = np.zeros(n, dtype=np.int64)  # sim µs
        delay_us = int(round(cfg.ardupilot_arming_delay_s * 1e6))
        self._ap_stage_us = (int(delay_us * ap.GPS_FRACTION), int(delay_us * ap.ORIGIN_FRACTION), delay_us)
        self._ap_stage = 0 if self._any_ap else 3
        """0 booting, 1 GPS detected, 2 EKF origin set (local frame, home), 3 position estimate (armable)."""
        for i in np.flatnonzero(self.ap).tolist():
            self._ap_sync(i)

    def _ap_sync(self, i: int) -> None:
        """Write vehicle i's ArduPilot parameters through to the internal ones the physics reads."""
        for name, value in ap.internal_params(self.ap_params.row(i)).items():
            self.params.set(i, name, value)
        self._dll_dirty = True

    def _ap_param_set(self, i: int, name: str, value: float) -> float | None:
        if name == "MAV_SYSID":
            return self.ap_params.get(i, name)  # the system id changes only after a reboot here
        stored = self.ap_params.set(i, name, value)
        if stored is not None:
            self._ap_sync(i)
        return stored

    def _ap_boot(self, now: int) -> None:
        """The EKF's start-up, announced as ArduCopter does; the origin brings the home and the local frame."""
        while self._ap_stage < 3 and now >= self._ap_stage_us[self._ap_stage]:
            stage = self._ap_stage
            self._ap_stage += 1
            self._status_dirty = True
            for i in np.flatnonzero(self.ap).tolist():
                self._statustext(i, _AP_BOOT_TEXTS[stage], 6, event=True)
            if stage == 1:
                links = np.array([lk.index for lk in self._links if self.ap[lk.vehicle]], dtype=np.int64)
                for name in ("HOME_POSITION", "GPS_GLOBAL_ORIGIN"):
                    self._emit_stream(_STREAM_INDEX[name], links, force=True)

    def _ap_execute(self, i: int, cmd: int, p: list[float]) -> int:
        """The commands ArduCopter answers differently from PX4 (every refusal is FAILED)."""
        if cmd == CMD_COMPONENT_ARM_DISARM:
            if not math.isfinite(p[0]):
                return self._deny_nonfinite()
            magic = int(round(p[1])) if math.isfinite(p[1]) else 0
            if int(round(p[0])) == 1:
                return RESULT_ACCEPTED if self._ap_arm(i, magic == ap.FORCE_ARM_MAGIC) else RESULT_FAILED
            return RESULT_ACCEPTED if self._disarm_command(i, magic == ap.FORCE_DISARM_MAGIC) else RESULT_FAILED
        if cmd == CMD_DO_SET_MODE:
            if not (math.isfinite(p[0]) and math.isfinite(p[1])):
                return self._deny_nonfinite()
            ok = bool(int(p[0]) & px4.MODE_FLAG_CUSTOM_MODE_ENABLED) and self._ap_set_mode(i, int(round(p[1])))
            return RESULT_ACCEPTED if ok else RESULT_FAILED
        if cmd == CMD_NAV_TAKEOFF:
            if not math.isfinite(p[6]):
                return self._deny_nonfinite()
            return RESULT_ACCEPTED if self._ap_takeoff(i, p[6]) else RESULT_FAILED
        mode = CopterMode.LAND if cmd == CMD_NAV_LAND else CopterMode.RTL
        return RESULT_ACCEPTED if self._ap_set_mode(i, int(mode)) else RESULT_FAILED

    def _ap_arm(self, i: int, force: bool) -> bool:
        if self.armed[i]:
            return True  # idempotent under retries
        if not force:
            texts: tuple[str, ...] = ()
            if self._ap_stage < 3:
                texts = ap.boot_texts(self._t_us / 1e6, self.config.ardupilot_arming_delay_s)
            elif self.terminated[i]:
                texts = ("Arm: flight termination active",)
            elif not self.landed[i]:
                texts = ("Arm: vehicle not landed",)
            elif _AP_PREVENT_TABLE[self.ap_mode[i]]:
                texts = ("Arm: Mode not armable",)
            elif self.battery[i] < self.params.get(i, "BAT_CRIT_THR"):
                texts = ("PreArm: Battery 1 below critical",)
            if texts:
                for text in texts:
                    self._statustext(i, text, 2)  # ArduPilot reports arming failures as CRITICAL
                return False
        self.armed[i] = True
        self.failsafe[i] = False
        self.arm_time_us[i] = self._t_us
        self._bat_acted[i] = max(int(self._bat_acted[i]), int(self._bat_warned[i]))
        self.airborne_since_arm[i] = not self.landed[i]
        if self.mode[i] == _OFFBOARD:
            self._ap_guided_hold(i)
        elif self.mode[i] == MODE_INDEX[Mode.HOLD]:
            self.hold_pt[i] = self.phys.p[i]
        return True

    def _ap_set_mode(self, i: int, number: int) -> bool:
        """A client's mode change to ArduCopter mode ``number``; False (with STATUSTEXT) when refused."""
        mode = ap.copter_mode(number)
        internal = None if mode is None else ap.INTERNAL.get(mode)
        if mode is None or internal is None:
            what = f"mode {number}" if mode is None else f"{mode.name} (not emulated)"
            self._statustext(i, f"Flight mode change failed: {what}", 4)
            return False
        if self.terminated[i]:
            self._statustext(i, "Flight mode change failed: flight termination active", 4)
            return False
        if mode == CopterMode.AUTO and self.armed[i]:
            self._statustext(i, "Flight mode change failed: AUTO has no mission", 4)
            return False
        if number != int(self.ap_mode[i]):
            self.failsafe[i] = False
            self._enter_mode(i, internal, shown=mode)
        if mode == CopterMode.GUIDED:
            self._ap_engage(i)  # GUIDED (re)selected in the air: the client flies it from now on
        return True

    def _ap_engage(self, i: int) -> None:
        if self.armed[i] and not self.landed[i] and self.mode[i] == _OFFBOARD:
            self.ap_engaged[i] = True

    def _ap_takeoff(self, i: int, altitude_m: float) -> bool:
        """NAV_TAKEOFF to ``altitude_m`` above home: only armed, on the ground, in GUIDED."""
        if self.ap_mode[i] != CopterMode.GUIDED or not self.armed[i] or not self.landed[i] or altitude_m <= 0.0:
            return False
        p = self.phys.p[i]
        self._enter_mode(i, Mode.TAKEOFF, takeoff=(float(p[0]), float(p[1]), -float(altitude_m)),
                         shown=CopterMode.GUIDED)
        return True

    def _ap_guided_hold(self, i: int, point: tuple[float, float, float] | None = None) -> None:
        """GUIDED stops at its braking point (or ``point``, local NED m) and holds; no timeout applies."""
        p, v = self.phys.p[i], self.phys.v[i]
        if point is None:
            acc = max(float(min(self.params.get(i, "MPC_ACC_HOR_MAX"), self._profile_acc[i])), 0.5)
            brake = math.hypot(v[0], v[1]) / (2.0 * acc)
            point = (float(p[0] + v[0] * brake), float(p[1] + v[1] * brake), min(float(p[2]), 0.0))
        self.sp_pos[i] = point
        self.sp_vel[i] = 0.0
        self.sp_acc[i] = math.nan
        self.sp_yaw[i] = math.nan
        self.sp_yaw_rate[i] = math.nan
        self.g_sub[i] = GuidedSub.HOLD
        self.g_a[i] = 0.0
        self.sp_time_us[i] = _NO_TIMEOUT

    def _ap_setpoint(self, i: int, f: dict[str, Any]) -> None:
        """SET_POSITION_TARGET_LOCAL_NED as ArduCopter takes it: only in GUIDED, never acknowledged; an
        unknown frame or combination stops the vehicle; velocity and acceleration targets time out."""
        if self.ap_mode[i] != CopterMode.GUIDED:
            self.stats.ignored_setpoint += 1
            return
        frame = int(f["coordinate_frame"])
        mask = int(f["type_mask"])
        kind = ap.guided_kind(mask) if frame in ap.GUIDED_FRAMES else None
        if kind is None:
            self.stats.rejected_setpoint += 1
            self.mode[i] = _OFFBOARD  # also ends a guided takeoff
            self._ap_guided_hold(i)
            return
        nan = math.nan
        pos = [float(f["x"]), float(f["y"]), float(f["z"])] if kind == GuidedSub.POSITION else None
        vel = None if mask & ap.TM_VEL else [float(f["vx"]), float(f["vy"]), float(f["vz"])]
        acc = None if mask & ap.TM_ACC else [float(f["afx"]), float(f["afy"]), float(f["afz"])]
        yaw = nan if mask & TM_YAW else float(f["yaw"])
        yaw_rate = nan if mask & TM_YAW_RATE else float(f["yaw_rate"])
        used = [*(pos or ()), *(vel or ()), *(acc or ())]
        used += [x for x, bit in ((yaw, TM_YAW), (yaw_rate, TM_YAW_RATE)) if not mask & bit]
        if not all(math.isfinite(x) for x in used):
            self.stats.rejected_nonfinite += 1
            return
        for vec, limit in ((pos, SP_MAX_POS), (vel, SP_MAX_VEL), (acc, SP_MAX_ACC)):
            if vec is not None and any(abs(x) > limit for x in vec):
                self.stats.rejected_absurd += 1
                return
        if yaw_rate == yaw_rate and abs(yaw_rate) > SP_MAX_YAW_RATE:
            self.stats.rejected_absurd += 1
            return
        if frame in ap.BODY_FRAMES:  # vectors turn with the heading; the yaw is relative to it
            heading = float(self.phys.yaw[i])
            c, s = math.cos(heading), math.sin(heading)
            for vec in (pos, vel, acc):
                if vec is not None:
                    vec[0], vec[1] = c * vec[0] - s * vec[1], s * vec[0] + c * vec[1]
            if yaw == yaw:
                yaw = float(wrap_pi(np.array(heading + yaw)))
        if pos is not None and frame in ap.OFFSET_FRAMES:
            pos = [pos[k] + float(self.phys.p[i, k]) for k in range(3)]
        elif pos is not None and self._drifting:  # a position in the frame the vehicle reports
            pos = [pos[k] - float(self._drift[i, k]) for k in range(3)]
        now = self._t_us
        self.mode[i] = _OFFBOARD  # a setpoint ends a guided takeoff
        if kind == GuidedSub.POSITION:
            assert pos is not None
            self.sp_pos[i] = pos
            self.sp_vel[i] = vel if vel is not None else (nan, nan, nan)
            self.sp_time_us[i] = _NO_TIMEOUT
        else:
            if kind == GuidedSub.VELOCITY:
                assert vel is not None
                start = np.array(vel)
            elif self.g_sub[i] >= GuidedSub.VELOCITY:
                start = self._ap_velocity_targets(np.array([i]), now)[0]  # integrated on from where it is
            else:
                start = self.phys.v[i].copy()
            self.g_v0[i] = start
            self.g_a[i] = acc if acc is not None else 0.0
            self.g_t0[i] = now
            self.sp_pos[i] = nan
            self.sp_vel[i] = start
            self.sp_time_us[i] = now
        self.sp_acc[i] = nan  # the acceleration is integrated into the velocity target, not fed forward
        self.sp_yaw[i] = yaw
        self.sp_yaw_rate[i] = yaw_rate
        self.g_sub[i] = kind
        if kind >= GuidedSub.VELOCITY:
            self._ap_engage(i)

    def _ap_velocity_targets(self, idx: np.ndarray, t_us: int) -> np.ndarray:
        """Velocity targets (len(idx), 3) m/s of guided vehicles ``idx`` at sim time ``t_us``: integrated
        from their last message and held within the speed limits (no wind-up beyond them)."""
        dt = np.maximum(t_us - self.g_t0[idx], 0) * 1e-6
        v = self.g_v0[idx] + self.g_a[idx] * dt[:, None]
        limits = self._limits()
        norm = np.hypot(v[:, 0], v[:, 1])
        cap = limits.vel_xy[idx]
        scale = np.where(norm > cap, cap / np.maximum(norm, 1e-12), 1.0)
        v[:, 0] *= scale
        v[:, 1] *= scale
        v[:, 2] = np.clip(v[:, 2], -limits.vel_up[idx], limits.vel_down[idx])
        return v

    def _ap_guided_targets(self, t_us: int) -> None:
        """Advance the integrated velocity targets of the guided vehicles to sim time ``t_us``."""
        m = self.ap & (self.mode == _OFFBOARD) & (self.g_sub >= GuidedSub.VELOCITY)
        if not m.any():
            return
        m &= (self.g_a != 0.0).any(axis=1)
        if m.any():
            idx = np.flatnonzero(m)
            self.sp_vel[idx] = self._ap_velocity_targets(idx, t_us)

    def _ap_echo(self, r: np.ndarray, v: np.ndarray) -> None:
        """POSITION_TARGET_LOCAL_NED rows of ArduPilot vehicles in GUIDED: the target as ArduCopter echoes it."""
        for row in np.flatnonzero(self.ap[v] & (self.mode[v] == _OFFBOARD)).tolist():
            i = int(v[row])
            sub = int(self.g_sub[i])
            pos = self.sp_pos[i] + self._drift[i] if sub <= GuidedSub.POSITION else np.zeros(3)
            vel = self.sp_vel[i] if sub == GuidedSub.VELOCITY else np.zeros(3)
            acc = self.g_a[i] if sub >= GuidedSub.VELOCITY else np.zeros(3)
            mask = {GuidedSub.VELOCITY: ap.ECHO_VELOCITY, GuidedSub.ACCELERATION: ap.ECHO_ACCELERATION}.get(
                GuidedSub(sub), ap.ECHO_POSITION)
            r["type_mask"][row] = mask
            for k, name in enumerate(("x", "y", "z")):
                r[name][row] = pos[k] if pos[k] == pos[k] else 0.0
            for k, name in enumerate(("vx", "vy", "vz")):
                r[name][row] = vel[k] if vel[k] == vel[k] else 0.0
            for k, name in enumerate(("afx", "afy", "afz")):
                r[name][row] = acc[k]

    # ================================================================== simulation tick

    def _tick_time_us(self, tick: int) -> int:
        step, sub = divmod(tick, self.substeps)
        return step * self.period_us + (sub * self.period_us) // self.substeps

    def _limits(self) -> Limits:
        """The controller limits from the parameters (cached until a parameter changes; read-only)."""
        if self._limits_cache is not None and self._limits_version == self.params.version:
            return self._limits_cache
        prm = self.params
        vel_xy = np.minimum(prm.column("MPC_XY_VEL_MAX"), self._profile_speed)
        acc_xy = np.minimum(prm.column("MPC_ACC_HOR_MAX"), self._profile_acc)
        limits = Limits(
            vel_xy=vel_xy,
            vel_up=prm.column("MPC_Z_VEL_MAX_UP").copy(),
            vel_down=prm.column("MPC_Z_VEL_MAX_DN").copy(),
            acc_xy=acc_xy,
            acc_up=prm.column("MPC_ACC_UP_MAX").copy(),
            acc_down=prm.column("MPC_ACC_DOWN_MAX").copy(),
            pos_gain_xy=prm.column("MPC_XY_P").copy(),
            pos_gain_z=prm.column("MPC_Z_P").copy(),
            yaw_rate=np.radians(prm.column("MPC_YAWRAUTO_MAX")),
        )
        self._limits_cache, self._limits_version = limits, prm.version
        return limits

    def _mode_setpoints(self, limits: Limits) -> tuple[Limits, tuple[np.ndarray, ...]]:
        """Controller setpoints of every vehicle for its current mode (NaN = axis not commanded), and the
        limits with the mode-specific caps applied (a copy when a mode caps them)."""
        n = self.n
        mode = self.mode
        counts = np.bincount(mode, minlength=len(px4.MODES))
        offboard = MODE_INDEX[Mode.OFFBOARD]
        if counts[offboard] == n:
            # The whole swarm flies offboard (the formation): no mode mask is needed.
            return limits, (self.sp_pos.copy(), self.sp_vel.copy(), self.sp_acc.copy(), self.sp_yaw.copy(),
                            self.sp_yaw_rate.copy())
        pos = np.full((n, 3), np.nan)
        vel = np.full((n, 3), np.nan)
        acc = np.full((n, 3), np.nan)
        yaw = np.full(n, np.nan)
        yaw_rate = np.zeros(n)
        prm = self.params

        if counts[_HOLD] or counts[_POSCTL]:
            m = mode == _HOLD
            if counts[_POSCTL]:
                m |= mode == _POSCTL
            pos[m] = self.hold_pt[m]
            vel[m] = 0.0

        if counts[MODE_INDEX[Mode.TAKEOFF]]:
            m = mode == MODE_INDEX[Mode.TAKEOFF]
            pos[m] = self.takeoff_target[m]
            vel_up = limits.vel_up.copy()
            vel_up[m] = np.minimum(vel_up[m], prm.column("MPC_TKO_SPEED")[m])
            limits = replace(limits, vel_up=vel_up)

        rtl_count = counts[MODE_INDEX[Mode.RTL]]
        if counts[MODE_INDEX[Mode.LAND]] or rtl_count:
            land = (mode == MODE_INDEX[Mode.LAND]) | ((mode == MODE_INDEX[Mode.RTL]) & (self.rtl_phase == 2))
            pos[land, :2] = self.land_xy[land]
            vel[land, 2] = prm.column("MPC_LAND_SPEED")[land]
            if self._any_ap:
                # ArduCopter's LAND descends fast down to LAND_ALT_LOW, then at LAND_SPEED.
                col = self.ap_params.values
                high = col[:, ap.AP_PARAM_INDEX["LAND_SPEED_HIGH"]]
                high = np.where(high > 0, high, col[:, ap.AP_PARAM_INDEX["WPNAV_SPEED_DN"]]) * 0.01
                up_high = land & self.ap & (-self.phys.p[:, 2] > col[:, ap.AP_PARAM_INDEX["LAND_ALT_LOW"]] * 0.01)
                vel[up_high, 2] = high[up_high]

        if rtl_count:
            rtl = mode == MODE_INDEX[Mode.RTL]
            climb = rtl & (self.rtl_phase == 0)
            pos[climb, :2] = self.phys.p[climb, :2]
            pos[climb, 2] = self.rtl_z[climb]
            ret = rtl & (self.rtl_phase == 1)
            pos[ret, :2] = 0.0
            pos[ret, 2] = self.rtl_z[ret]
            vel_xy = limits.vel_xy.copy()
            vel_xy[rtl] = np.minimum(vel_xy[rtl], prm.column("MPC_XY_CRUISE")[rtl])
            limits = replace(limits, vel_xy=vel_xy)

        if counts[offboard]:
            m = mode == offboard
            pos[m] = self.sp_pos[m]
            vel[m] = self.sp_vel[m]
            acc[m] = self.sp_acc[m]
            yaw[m] = self.sp_yaw[m]
            yaw_rate[m] = self.sp_yaw_rate[m]
        return limits, (pos, vel, acc, yaw, yaw_rate)

    def _do_ticks(self, max_ticks: int) -> tuple[int, bool]:
        """Lockstep: run up to ``max_ticks`` ticks (at least one); returns (ticks run, step boundary reached).

        With the compiled kernels, quiet ticks (nothing due, no rule of the state machine can fire, no
        vehicle returning home) run as one batch: the same physics and rules, tick by tick, without the
        Python overhead in between. Traffic that arrives meanwhile is handled after the batch (in
        lockstep the clients speak at step boundaries, where every batch ends).
        """
        if _quiet_ticks is None or max_ticks < 2 or self.phys._kernel is None or (self.mode == _RTL).any():
            return 1, self._do_tick()
        ticks, now, quiet = self._do_ticks_batch(max_ticks)
        if not quiet:
            self._update_state_machine(now)
        return ticks, self._after_tick(now)

    def _do_ticks_batch(self, max_ticks: int) -> tuple[int, int, bool]:
        if self._any_ap:
            # A batch holds the setpoints: evaluate integrated guided targets halfway to the step's end.
            left = self.substeps - self._tick % self.substeps
            self._ap_guided_targets(self._t_us + (left * self.period_us) // (2 * self.substeps))
        limits, (pos, vel, acc, yaw, yaw_rate) = self._mode_setpoints(self._limits())
        controlled = self.armed & ~self.terminated
        frozen = ~controlled | self.landed
        ph = self.phys
        n = self.n
        p, v, a, vel_cmd = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3))
        yaw_out, rate, ground = np.empty(n), np.empty(n), np.empty(n, dtype=bool)
        ticks, now, quiet = _quiet_ticks(
            ph.p, ph.v, ph.yaw, ph.on_ground, controlled, frozen, pos, vel, acc, yaw, yaw_rate,
            limits.vel_xy, limits.vel_up, limits.vel_down, limits.acc_xy, limits.acc_up, limits.acc_down,
            limits.pos_gain_xy, limits.pos_gain_z, limits.yaw_rate, ph.wind(),
            self._tick, self._t_us, self.period_us, self.substeps, max_ticks, self._min_due,
            self.armed, self.landed, self.contact_since_us, self.mode, _TAKEOFF, _RTL, _OFFBOARD,
            self.sp_time_us, self._loss_t_us(),
            p, v, a, yaw_out, rate, ground, vel_cmd,
        )
        if ticks == 0:
            return 0, self._t_us, True
        ph.p, ph.v, ph.a, ph.yaw, ph.yaw_rate, ph.on_ground = p, v, a, yaw_out, rate, ground
        self._tick += ticks
        self._t_us = now
        self.stats.ticks += ticks
        self._vel_cmd = vel_cmd
        self._ctl_pos, self._ctl_vel, self._ctl_acc = pos, vel, acc
        self._ctl_yaw, self._ctl_yaw_rate = yaw, yaw_rate
        return ticks, now, bool(quiet)

    def _do_tick(self) -> bool:
        """One physics tick plus mode logic and due output; True at a step boundary."""
        t_prev = self._t_us
        self._tick += 1
        self._t_us = now = self._tick_time_us(self._tick)
        dt = (now - t_prev) / 1e6
        self.stats.ticks += 1

        if self._any_ap:
            self._ap_guided_targets((t_prev + now) // 2)
        limits, (pos, vel, acc, yaw, yaw_rate) = self._mode_setpoints(self._limits())
        controlled = self.armed & ~self.terminated
        frozen = ~controlled | self.landed
        self._vel_cmd = self.phys.step(dt, controlled, frozen, pos, vel, acc, yaw, yaw_rate, limits)
        self._ctl_pos, self._ctl_vel, self._ctl_acc, self._ctl_yaw, self._ctl_yaw_rate = (
            pos,
            vel,
            acc,
            yaw,
            yaw_rate,
        )
        self._update_state_machine(now)
        return self._after_tick(now)

    def _after_tick(self, now: int) -> bool:
        """After the physics and rules of a tick: at a boundary the step's checks and sensor frame, then
        the due streams (reporting the frame's drift from this step on), then the step's messages."""
        self._derived_dirty = self._status_dirty = True  # recomputed when an encoder needs them
        boundary = self._tick % self.substeps == 0
        frame = None
        if boundary:
            self._step += 1
            if self._ap_stage < 3:
                self._ap_boot(now)
            if self._any_gcs or self._bat_watch or self._fence_version != self.params.version or self._fence_on:
                self._step_checks(now)
            if self.sensors is not None:
                frame = self.sensors.sense(self._step, self.phys.p + self.spawn)
                self._apply_vehicle_noise(frame)
        self._emit_due_streams(now)
        if frame is not None:
            self._emit_sensors(frame)
        if boundary and self.config.clock is ClockMode.LOCKSTEP:
            self._emit_swarm_step(self._api_index)
        self._flush()
        return boundary

    def _apply_vehicle_noise(self, frame: SwarmSensorFrame) -> None:
        """Take a frame's odometry drift and disturbance (:class:`SwarmSensorFrame`) from this step on."""
        if frame.odometry_drift is not None:
            self._drift[:, :2] = frame.odometry_drift
            self._drifting = True
        self.phys.disturbance = frame.disturbance

    def _update_state_machine(self, now: int) -> None:
        # Each block runs only when a vehicle could be affected, so a steady formation flight costs a
        # handful of array operations per tick; the blocks keep their order (later ones see earlier changes).
        if _quiet_tick is not None and _quiet_tick(
            now, self.armed, self.landed, self.phys.on_ground, self.contact_since_us, self.mode,
            _TAKEOFF, _RTL, _OFFBOARD, self.sp_time_us, self._loss_t_us(),
        ):
            return  # nothing can happen this tick (the compiled guard updated the contact timers)
        p = self.phys.p
        prm = self.params
        contact = self.phys.on_ground
        any_contact = bool(contact.any())
        if any_contact:
            # A vehicle that left the ground restarts its contact timer.
            self.contact_since_us = np.where(contact, np.minimum(self.contact_since_us, now), now)
        else:
            self.contact_since_us.fill(now)

        if (self.armed & self.landed).any():
            for i in np.nonzero(self.armed & self.landed & (p[:, 2] < -TAKEOFF_DETECT_M))[0]:
                self.landed[i] = False
                self.airborne_since_arm[i] = True
                self._statustext(int(i), "Takeoff detected" if self.ap[i] else px4.TEXT_TAKEOFF_DETECTED)
        if any_contact:
            settled = now - self.contact_since_us >= LAND_DETECT_S * 1e6
            touchdown = self.armed & ~self.landed & contact & settled
            for i in np.nonzero(touchdown)[0]:
                self.landed[i] = True
                self.landed_since_us[i] = now
                self._statustext(int(i), "Landing detected" if self.ap[i] else px4.TEXT_LANDING_DETECTED)
        if not self.armed.all():
            # Without motors the vehicle is landed exactly when it rests on the ground.
            idle = ~self.armed
            self.landed[idle] = contact[idle]

        counts = np.bincount(self.mode, minlength=len(px4.MODES))
        if counts[MODE_INDEX[Mode.TAKEOFF]]:
            done = (self.mode == MODE_INDEX[Mode.TAKEOFF]) & self.armed & ~self.landed
            done &= np.abs(p[:, 2] - self.takeoff_target[:, 2]) < TAKEOFF_DONE_M
            for i in np.nonzero(done)[0]:
                if self.ap[i]:  # a guided takeoff ends in GUIDED, holding the takeoff point
                    self.mode[i] = _OFFBOARD
                    self._ap_guided_hold(int(i), tuple(self.takeoff_target[i]))
                    continue
                self._enter_mode(int(i), Mode.HOLD)
                self.hold_pt[i, 2] = self.takeoff_target[i, 2]

        if counts[MODE_INDEX[Mode.RTL]]:
            rtl = (self.mode == MODE_INDEX[Mode.RTL]) & self.armed
            to_return = rtl & (self.rtl_phase == 0) & (np.abs(p[:, 2] - self.rtl_z) < 0.3)
            self.rtl_phase[to_return] = 1
            to_land = rtl & (self.rtl_phase == 1) & (np.hypot(p[:, 0], p[:, 1]) < 0.5)
            self.rtl_phase[to_land] = 2

        if counts[MODE_INDEX[Mode.OFFBOARD]]:
            loss_t = prm.column("COM_OF_LOSS_T") * 1e6
            lost = (self.mode == MODE_INDEX[Mode.OFFBOARD]) & self.armed & (now - self.sp_time_us > loss_t)
            for i in np.nonzero(lost)[0]:
                if self.ap[i]:
                    self._ap_guided_hold(int(i))  # GUID_TIMEOUT: ArduCopter stops and holds, still in GUIDED
                    continue
                self._offboard_lost(int(i))

        if not (self.armed & self.landed).any():
            return
        t_land = prm.column("COM_DISARM_LAND")
        t_prflt = prm.column("COM_DISARM_PRFLT")
        after_landing = self.armed & self.landed & self.airborne_since_arm & (t_land > 0)
        after_landing &= now - self.landed_since_us >= t_land * 1e6
        for i in np.nonzero(after_landing)[0]:
            self._disarm(int(i), "landing")
        preflight = self.armed & self.landed & ~self.airborne_since_arm & (t_prflt > 0)
        preflight &= now - self.arm_time_us >= t_prflt * 1e6
        for i in np.nonzero(preflight)[0]:
            self._disarm(int(i), "auto preflight disarming")

    # ------------------------------------------------------------------ failsafes checked per step period

    def _step_checks(self, now: int) -> None:
        """Data-link loss, geofence and battery failsafes, once per step period (sim time ``now``, µs).

        Per step rather than per physics tick: they are slow conditions (seconds, metres), PX4 checks
        them at a few Hz too, and the quiet-tick batches stay free of them.
        """
        if self._fs_waiting:
            self._delayed_failsafes(now)
        if self._any_gcs:
            self._check_data_link(now)
        if self._fence_version != self.params.version:
            self._fence_on = self._fence_configured()
        if self._fence_on:
            self._check_geofence()
        if self._bat_watch:
            self._check_battery()

    def _check_data_link(self, now: int) -> None:
        heard = self._gcs_heard_us
        prm = self.params
        if now <= self._dll_next_us and not self._dll_dirty and self._dll_version == prm.version:
            return  # with a GCS heartbeating, nearly every step ends here
        # The earliest sim time a watched vehicle can have been silent for COM_DL_LOSS_T.
        self._dll_dirty, self._dll_version = False, prm.version
        watch = (heard >= 0) & ~self._dll_latched & (prm.column("NAV_DLL_ACT") != 0)
        deadline = heard + (prm.column("COM_DL_LOSS_T") * 1e6).astype(np.int64)
        self._dll_next_us = int(deadline[watch].min()) if watch.any() else 1 << 62
        if now <= self._dll_next_us:
            return
        silent = (heard >= 0) & (now - heard > prm.column("COM_DL_LOSS_T") * 1e6)
        due = silent & ~self._dll_latched & self.armed & ~self.landed & (prm.column("NAV_DLL_ACT") != 0)
        if not due.any():
            return  # silent, but on the ground: checked again next step
        self._dll_dirty = True
        self._link_state += 1
        for i in np.nonzero(due)[0].tolist():
            self._dll_latched[i] = True
            action = px4.data_link_loss_action(int(prm.get(i, "NAV_DLL_ACT")))
            if action == FailsafeAction.NONE:
                continue
            if self.ap[i]:
                self._failsafe(i, action)
                self._statustext(i, f"Failsafe: no connection to GCS, {px4.FAILSAFE_NAMES[action]}", 2, event=True)
                continue
            mode = int(self.mode[i])
            if mode == _LAND:
                continue  # PX4 ignores the loss of its ground station while landing
            delay = prm.get(i, "COM_FAIL_ACT_T")
            if action in px4.DELAYED_ACTIONS and delay > 0.1 and mode != _RTL:
                # PX4 holds for COM_FAIL_ACT_T first (a pilot could take over), then acts.
                self._failsafe(i, FailsafeAction.HOLD)
                if action > FailsafeAction.HOLD:
                    self._fs_delayed[i] = int(action)
                    self._fs_due_us[i] = now + int(round(delay * 1e6))
                    self._fs_waiting = True
                self._statustext(i, px4.TEXT_FAILSAFE_HOLD.format(int(delay + 0.5)), 2, event=True)
                continue
            self._failsafe(i, action)
            self._statustext(i, px4.TEXT_FAILSAFE, 2, event=True)

    def _delayed_failsafes(self, now: int) -> None:
        """The failsafe actions whose COM_FAIL_ACT_T has run out (a mode change or a disarm cancelled the others)."""
        pending = self._fs_delayed
        for i in np.flatnonzero((pending > 0) & (self._fs_due_us <= now)).tolist():
            action = FailsafeAction(int(pending[i]))
            pending[i] = 0
            if self.armed[i] and not self.terminated[i]:
                self._failsafe(i, action)
                self._statustext(i, px4.TEXT_FAILSAFE, 2, event=True)
        self._fs_waiting = bool(pending.any())

    def _init_fence(self) -> None:
        """Precompute the configured fence (world frame) for the vectorised checks."""
        fence = self.config.geofence
        self._fence = fence
        self._fence_edges: tuple[np.ndarray, ...] | None = None
        if fence is not None and fence.polygon is not None:
            v = np.asarray(fence.polygon, dtype=np.float64)
            w = np.roll(v, -1, axis=0)  # edge k runs from vertex k to vertex k+1
            dy = w[:, 1] - v[:, 1]
            # Horizontal edges never cross the ray's y: their slope factor is unused (0 avoids 0/0).
            inv = np.divide(w[:, 0] - v[:, 0], dy, out=np.zeros_like(dy), where=dy != 0.0)
            self._fence_edges = (v[:, 0], v[:, 1], w[:, 1], inv)

    def _fence_configured(self) -> bool:
        self._fence_version = self.params.version
        prm = self.params
        if not (prm.column("GF_ACTION") != 0).any():
            return False
        return self._fence is not None or bool(
            (prm.column("GF_MAX_HOR_DIST") > 0).any() or (prm.column("GF_MAX_VER_DIST") > 0).any()
        )

    def _outside_fence(self) -> np.ndarray:
        """(n,) vehicles outside the fence or the GF_MAX_* limits now."""
        p = self.phys.p
        alt = -p[:, 2]  # m above home
        prm = self.params
        hor, ver = prm.column("GF_MAX_HOR_DIST"), prm.column("GF_MAX_VER_DIST")
        out = ((hor > 0) & (np.hypot(p[:, 0], p[:, 1]) > hor)) | ((ver > 0) & (alt > ver))
        fence = self._fence
        if fence is None:
            return out
        x = p[:, 0] + self.spawn[:, 0]  # world frame
        y = p[:, 1] + self.spawn[:, 1]
        if fence.circle_center is not None and fence.circle_radius is not None:
            cx, cy = fence.circle_center
            out |= np.hypot(x - cx, y - cy) > fence.circle_radius
        if self._fence_edges is not None:
            # Ray casting towards +x: an odd number of edge crossings is inside.
            x0, y0, y1, inv = self._fence_edges
            yy = y[:, None]
            spans = (y0 > yy) != (y1 > yy)
            crossing = spans & (x[:, None] < x0 + (yy - y0) * inv)
            out |= crossing.sum(axis=1) % 2 == 0
        if fence.max_altitude is not None:
            out |= alt > fence.max_altitude
        if fence.min_altitude is not None:
            out |= self._gf_above_min & (alt < fence.min_altitude)
        return out

    def _check_geofence(self) -> None:
        mode = self.mode
        flying = self.armed & ~self.landed
        fence = self._fence
        if fence is not None and fence.min_altitude is not None:
            # The floor counts once the vehicle climbed above it; a landing or a new takeoff starts over.
            self._gf_above_min &= flying
            self._gf_above_min |= flying & (-self.phys.p[:, 2] > fence.min_altitude)
        if not flying.any() and not self._gf_breached.any():
            return
        outside = self._outside_fence()
        landing = (mode == _LAND) | ((mode == _RTL) & (self.rtl_phase == 2))
        new = outside & flying & ~landing & ~self._gf_breached
        self._gf_breached &= outside & self.armed  # re-armed once back inside (or disarmed)
        for i in np.nonzero(new)[0].tolist():
            action = px4.geofence_action(int(self.params.get(i, "GF_ACTION")))
            if action == FailsafeAction.NONE:
                continue
            self._gf_breached[i] = True
            self._failsafe(i, action)
            self._statustext(i, f"Geofence breached, {px4.FAILSAFE_NAMES[action]}", 2, event=True)

    def _battery_levels(self) -> np.ndarray:
        """(n,) BatteryWarning level of each battery under the BAT_*_THR thresholds."""
        prm = self.params
        b = self.battery
        return (
            (b < prm.column("BAT_LOW_THR")).astype(np.int64)
            + (b < prm.column("BAT_CRIT_THR"))
            + (b < prm.column("BAT_EMERGEN_THR"))
        )

    def _battery_update(self) -> None:
        """Announce newly reached battery levels (each once); a recharged battery warns again."""
        levels = self._battery_levels()
        lower = levels < self._bat_warned
        if lower.any():
            self._bat_warned[lower] = levels[lower]
            np.minimum(self._bat_acted, levels, out=self._bat_acted)
        for i in np.nonzero(levels > self._bat_warned)[0].tolist():
            self._bat_warned[i] = levels[i]
            self._battery_warning(i, BatteryWarning(int(levels[i])))

    def _battery_warning(self, i: int, level: BatteryWarning) -> None:
        if level == BatteryWarning.LOW:
            self._statustext(i, "Low battery level", 4, event=True)
        elif level == BatteryWarning.CRITICAL:
            self._statustext(i, "Critical battery level", 2, event=True)
        elif level == BatteryWarning.EMERGENCY:
            self._statustext(i, "Emergency battery level", 2, event=True)

    def _check_battery(self) -> None:
        self._battery_update()  # the thresholds may have changed
        due = (self._bat_warned > self._bat_acted) & self.armed & ~self.landed
        for i in np.nonzero(due)[0].tolist():
            level = BatteryWarning(int(self._bat_warned[i]))
            self._bat_acted[i] = level
            action = px4.battery_action(int(self.params.get(i, "COM_LOW_BAT_ACT")), level)
            if action <= FailsafeAction.WARN:
                continue  # announced when the level was reached
            self._failsafe(i, action)
            self._statustext(i, f"Failsafe: battery {level.name.lower()}, {px4.FAILSAFE_NAMES[action]}", 2, event=True)

    def _loss_t_us(self) -> np.ndarray:
        if self._loss_version != self.params.version:
            self._loss_cache = (self.params.column("COM_OF_LOSS_T") * 1e6).astype(np.int64)
            self._loss_version = self.params.version
        return self._loss_cache

    def _landed_state(self) -> np.ndarray:
        ls = np.full(self.n, int(px4.LandedState.IN_AIR), dtype=np.uint8)
        mode = self.mode
        landing = (mode == MODE_INDEX[Mode.LAND]) | ((mode == MODE_INDEX[Mode.RTL]) & (self.rtl_phase == 2))
        ls[(mode == MODE_INDEX[Mode.TAKEOFF]) & self.armed] = px4.LandedState.TAKEOFF
        ls[landing & self.armed] = px4.LandedState.LANDING
        ls[self.landed] = px4.LandedState.ON_GROUND
        return ls

    def _ensure_derived(self) -> None:
        if self._derived_dirty:
            self._refresh_derived()

    def _ensure_status(self) -> None:
        if self._status_dirty:
            self._refresh_status()

    def _refresh_status(self) -> None:
        """Landed state and MAV_STATE of every vehicle (HEARTBEAT, EXTENDED_SYS_STATE)."""
        self._status_dirty = False
        self._ls = self._landed_state()
        status = np.full(self.n, int(SystemStatus.STANDBY), dtype=np.uint8)
        if not self.armed.all():
            # PX4 reports STANDBY only while its pre-flight checks pass in the current mode; otherwise (e.g.
            # disarmed in Offboard without a setpoint stream, after a landing) UNINIT.
            blocked = ~self.armed & ~self.ap & ~self._preflight_ok()
            status[blocked] = SystemStatus.UNINIT
        status[self.armed] = SystemStatus.ACTIVE
        status[self.armed & self.failsafe] = SystemStatus.CRITICAL
        status[self.terminated] = SystemStatus.FLIGHT_TERMINATION
        self._status = status

    def _refresh_derived(self) -> None:
        """Per-tick quantities shared by several encoders (all vehicles at once). The status part (landed
        state, MAV_STATE) is apart (:meth:`_ensure_status`): only HEARTBEAT and EXTENDED_SYS_STATE read it."""
        self._derived_dirty = False
        p = self.phys.p
        world = p + self.spawn
        self._lat = self.config.ref_lat_deg + world[:, 0] / self._m_per_deg_lat
        self._lon = self.config.ref_lon_deg + world[:, 1] / self._m_per_deg_lon
        self._alt = self.home_alt - p[:, 2]
        self._roll, self._pitch = self.phys.attitude()
        grounded = self.landed & ~self.armed
        self._roll[grounded] = 0.0
        self._pitch[grounded] = 0.0
        cr, sr = np.cos(self._roll / 2), np.sin(self._roll / 2)
        cp, sp = np.cos(self._pitch / 2), np.sin(self._pitch / 2)
        cy, sy = np.cos(self.phys.yaw / 2), np.sin(self.phys.yaw / 2)
        self._quat = np.stack(
            [
                cr * cp * cy + sr * sp * sy,
                sr * cp * cy - cr * sp * sy,
                cr * sp * cy + sr * cp * sy,
                cr * cp * sy - sr * sp * cy,
            ],
            axis=1,
        )

    # ================================================================== output

    def _update_min_due(self) -> None:
        """Rebuild ``_due_at`` (the next due time of every active stream, _NEVER for the others) and the
        earliest of them, after a change of the intervals."""
        self._due_at = np.where(self._interval > 0, self._next_due, _NEVER)
        self._min_due = int(self._due_at.min())
        if not hasattr(self, "_due_buffers"):
            size = self._due_at.size
            self._due_buffers = (np.empty(size, dtype=np.int64), np.empty(size, dtype=np.int64))

    def _emit_due_streams(self, now: int) -> None:
        if now < self._min_due:
            return  # nothing is due before the earliest stream (one comparison on most ticks)
        if _due_streams is not None:
            # The schedule in one compiled pass (a dozen array calls on a few elements cost more).
            out_s, out_l = self._due_buffers
            count, self._min_due = _due_streams(self._due_at, self._next_due, self._interval, now, out_s, out_l)
            streams = out_s[:count].tolist()
            start = 0
            for k in range(1, count + 1):
                if k == count or streams[k] != streams[start]:
                    self._emit_stream(streams[start], out_l[start:k].copy())  # staged: not the reused buffer
                    start = k
            return
        due_at = self._due_at
        due = due_at <= now
        s_idx, l_idx = np.nonzero(due)
        if len(s_idx) == 0:  # pragma: no cover - _min_due is the earliest due time
            self._min_due = int(due_at.min())
            return
        interval = self._interval[s_idx, l_idx]
        nxt = due_at[s_idx, l_idx] + interval
        # Behind by more than one interval (rate above the tick rate, or a new interval): no burst.
        nxt = np.where(nxt <= now, now + interval, nxt)
        self._next_due[s_idx, l_idx] = nxt
        due_at[s_idx, l_idx] = nxt
        self._min_due = int(due_at.min())
        # np.nonzero runs row by row: each stream's links are one slice of l_idx.
        starts = np.flatnonzero(np.diff(s_idx)) + 1
        bounds = [0, *starts.tolist(), len(s_idx)]
        streams = s_idx[[0, *starts.tolist()]].tolist()
        for s, a, b in zip(streams, bounds[:-1], bounds[1:], strict=True):
            self._emit_stream(s, l_idx[a:b])

    def _emit_stream(self, s: int, links: np.ndarray, force: bool = False) -> None:
        """Encode stream s for the given link indices and queue the packets."""
        vehicles = self._link_vehicle[links]
        if STREAM_NAMES[s] in _ARMED_ONLY_STREAMS and not force:
            keep = self.armed[vehicles]
            if self._any_ap:  # ArduPilot echoes its target in GUIDED only, armed or not
                keep = np.where(self.ap[vehicles], self.ap_mode[vehicles] == CopterMode.GUIDED, keep)
            links, vehicles = links[keep], vehicles[keep]
        if self._any_ap and s in _AP_AFTER_ORIGIN and self._ap_stage < 2:
            keep = ~self.ap[vehicles]  # no local frame, home or origin before the EKF has its origin
            links, vehicles = links[keep], vehicles[keep]
        if len(links) == 0:
            return
        if s in _STATUS_STREAMS:
            self._ensure_status()
        elif s not in _PLAIN_STREAMS:
            self._ensure_derived()
        rows = self._encoders[s](vehicles)
        self._stage(self._stream_specs[s], rows, links, self.sysids[vehicles])
        if STREAM_NAMES[s] == "HEARTBEAT":
            now_wall = time.monotonic()
            for li in links.tolist():
                self._links[li].last_heartbeat_wall = now_wall

    def _emit_swarm_step(self, links: np.ndarray) -> None:
        """Queue SWARM_STEP(current step) on the given links."""
        spec = self.codec.spec("SWARM_STEP")
        every = links is self._api_index  # the step's own, on every API link (a resend names fewer)
        rows = self._step_rows if every else np.zeros(len(links), dtype=spec.dtype)
        rows["step"] = self._step
        rows["time_usec"] = self._t_us
        sysids = self.sysids if every else self.sysids[self._link_vehicle[links]]
        self._stage(spec, rows, links, sysids)

    def _stage(self, spec: MessageSpec, rows: np.ndarray, links: np.ndarray, sysids: np.ndarray) -> None:
        """Queue payload ``rows`` (one packet each, row r on link ``links[r]`` from ``sysids[r]``, compid 1);
        they are framed with everything else staged at the next :meth:`_commit` (a flush, or before any
        packet framed on its own, which must come after them). ``rows`` must stay untouched until then."""
        if _frame_staged is None or self._signer is not None:  # framed now, packet by packet
            packets = self.codec.frame_counted(spec, rows, self._seq, links, sysids)
            self._enqueue_all(links.tolist(), packets)
            return
        self._staged.append((spec, rows, links, sysids))

    def _commit(self) -> None:
        """Frame the staged rows in one compiled pass (codec_kernel.frame_staged): sequence numbers in the order
        they were staged, and each link's new packets as one blob on its outbox."""
        staged, self._staged = self._staged, []
        jobs = np.empty((len(staged), 5), dtype=np.int64)
        bodies = []
        offset = 0
        for j, (spec, rows, _, _) in enumerate(staged):
            m, plen = rows.shape[0], spec.length
            bodies.append(np.ascontiguousarray(rows).view(np.uint8).reshape(m * plen))
            jobs[j] = (offset, m, plen, spec.msgid, spec.crc_extra)
            offset += m * plen
        if len(staged) == 1:
            flat, links, sysids = bodies[0], staged[0][2], staged[0][3]
        else:
            flat = np.concatenate(bodies)
            links = np.concatenate([job[2] for job in staged])
            sysids = np.concatenate([job[3] for job in staged])
        n_rows = links.shape[0]
        out = np.empty(offset + n_rows * 12, dtype=np.uint8)
        ends = np.empty(n_rows, dtype=np.int64)
        start, end, first, used = self._commit_buffers
        total, n_used = _frame_staged(flat, jobs, links.astype(np.int64, copy=False),
                                      sysids.astype(np.int64, copy=False), self._seq, 1, out, start, end, ends,
                                      first, used)
        raw = out[:total].tobytes()
        who = used[:n_used]
        all_links, dirty = self._links, self._dirty
        for li, a, b, f, c in zip(who.tolist(), start[who].tolist(), end[who].tolist(), first[who].tolist(),
                                  (first[who + 1] - first[who]).tolist(), strict=True):
            outbox = all_links[li].outbox
            if not outbox:
                dirty.append(li)
            outbox.append(_Blob(raw, a, b, ends, f, c))

    def _enqueue_all(self, link_indices: list[int], packets: list[bytes]) -> None:
        """Queue ``packets[r]`` on link ``link_indices[r]``, in row order."""
        all_links, dirty = self._links, self._dirty
        for li, pkt in zip(link_indices, packets, strict=True):
            outbox = all_links[li].outbox
            if not outbox:
                dirty.append(li)
            outbox.append(pkt)

    def _emit_sensors(self, frame: SwarmSensorFrame) -> None:
        if len(frame.ranges) != self.n:
            raise ValueError(f"sensor frame has {len(frame.ranges)} vehicles, emulator {self.n}")
        api = self._api_links
        t_us = self._t_us
        if self.config.uwb_set:
            self._emit_range_sets(frame.ranges)
        elif isinstance(frame.ranges, RangeTable):
            # One UWB_RANGE per range, vehicle by vehicle in slot order, built column by column.
            table = frame.ranges
            rows_i, slots = np.nonzero(table.ranges == table.ranges)
            if len(rows_i):
                spec = self.codec.spec("UWB_RANGE")
                peers = table.peers[rows_i, slots]
                out = np.zeros(len(rows_i), dtype=spec.dtype)
                out["time_usec"] = t_us
                out["peer_sysid"] = self.sysids[peers]
                out["peer_node_id"] = peers
                out["range"] = table.ranges[rows_i, slots]
                out["range_std"] = table.std
                out["rssi"] = 127  # INT8_MAX: unknown
                out["flags"] = 1
                self._queue_rows(spec, out, rows_i, api)
        else:
            # Rows are built as tuples in the payload's wire order (one array call, not one per column).
            sysids = self._sysid_list
            spec = self.codec.spec("UWB_RANGE")
            fields = {"time_usec": t_us, "rssi": 127, "flags": 1}  # rssi INT8_MAX: unknown
            src: list[int] = []
            rows: list[tuple[Any, ...]] = []
            for i, meas in enumerate(frame.ranges):
                for peer, rng, std in meas:
                    fields["peer_sysid"], fields["peer_node_id"] = sysids[int(peer)], int(peer)
                    fields["range"], fields["range_std"] = float(rng), float(std)
                    rows.append(tuple(fields[name] for name in spec.dtype.names))  # type: ignore[union-attr]
                    src.append(i)
            if rows:
                self._queue_rows(spec, np.array(rows, dtype=spec.dtype), np.array(src, dtype=np.int64), api)
        valid = np.flatnonzero(np.asarray(frame.target_valid, dtype=bool))
        if len(valid):
            spec = self.codec.spec("TARGET_DETECTION")
            rel = np.asarray(frame.target_ned, dtype=np.float64)[valid]
            out = np.zeros(len(valid), dtype=spec.dtype)
            out["time_usec"] = t_us
            out["x"], out["y"], out["z"] = rel[:, 0], rel[:, 1], rel[:, 2]
            out["position_std"] = np.asarray(frame.target_std, dtype=np.float64)[valid]
            out["flags"] = 1
            self._queue_rows(spec, out, valid.astype(np.int64), api)
        if frame.proximity is not None:
            self._emit_obstacle_distance(frame.proximity, frame.proximity_reach)

    def _emit_range_sets(self, ranges: Sequence[Sequence[Any]]) -> None:
        """Each vehicle's ranges of this period as UWB_RANGE_SET, RANGE_SET_SIZE peers a message (the
        round's std: its first range's)."""
        spec = self.codec.spec("UWB_RANGE_SET")
        if _range_set_rows is not None and isinstance(ranges, RangeTable):
            # The arrays straight into the rows, in one compiled pass (no tuple per range).
            table = ranges
            n, slots = table.ranges.shape
            most = n * -(-slots // RANGE_SET_SIZE)
            buffers = self._range_set_buffers.get(most)
            if buffers is None:  # reused step after step: the kernel writes every entry of the rows it fills
                buffers = self._range_set_buffers[most] = (
                    np.empty(most, dtype=np.int64), np.empty(most, dtype=np.int64),
                    np.empty((most, RANGE_SET_SIZE), dtype=np.int64), np.empty((most, RANGE_SET_SIZE)))
            vehicle, count, peer, rng = buffers
            m = _range_set_rows(np.ascontiguousarray(table.ranges, dtype=np.float64),
                                np.ascontiguousarray(table.peers, dtype=np.int64), self.sysids, RANGE_SET_SIZE,
                                vehicle, count, peer, rng)
            if m == 0:
                return
            out = np.zeros(m, dtype=spec.dtype)
            out["time_usec"] = self._t_us
            out["flags"] = 1
            out["count"] = count[:m]
            out["range_std"] = table.std
            out["peer_sysid"] = peer[:m]
            out["range"] = rng[:m]
            self._queue_rows(spec, out, vehicle[:m], self._api_links)
            return
        rows = []
        src = []
        for i, meas in enumerate(ranges):
            for start in range(0, len(meas), RANGE_SET_SIZE):
                part = meas[start:start + RANGE_SET_SIZE]
                rows.append((i, part))
                src.append(i)
        if not rows:
            return
        out = np.zeros(len(rows), dtype=spec.dtype)
        out["time_usec"] = self._t_us
        out["flags"] = 1
        out["range"] = np.nan
        sysids = self.sysids
        for r, (_, part) in enumerate(rows):
            out["count"][r] = len(part)
            out["range_std"][r] = float(part[0][2])
            for e, (peer_i, rng_m, _std) in enumerate(part):
                out["peer_sysid"][r, e] = sysids[int(peer_i)]
                out["range"][r, e] = float(rng_m)
        self._queue_rows(spec, out, np.array(src, dtype=np.int64), self._api_links)

    def _emit_obstacle_distance(self, vectors: np.ndarray, reach_m: float) -> None:
        """One OBSTACLE_DISTANCE per vehicle on its API link (see :mod:`sitl.mavlink.sensing`), stamped
        like UWB_RANGE; every field but the time and the distances comes from a cached row."""
        max_cm = max(1, int(math.floor(reach_m * 100.0 + 1e-6)))
        rows = self._obstacle_rows
        if rows is None or int(rows["max_distance"][0]) != max_cm:
            spec = self.codec.spec("OBSTACLE_DISTANCE")
            rows = np.zeros(self.n, dtype=spec.dtype)
            rows["sensor_type"] = OBSTACLE_SENSOR_TYPE
            rows["increment"] = int(SECTOR_DEG)
            rows["increment_f"] = SECTOR_DEG
            rows["min_distance"] = 0
            rows["max_distance"] = max_cm
            rows["frame"] = OBSTACLE_FRAME
            self._obstacle_rows = rows
        rows["time_usec"] = self._t_us
        rows["distances"] = obstacle_distances(vectors, max_cm)
        links = np.arange(self.n, dtype=np.int64)  # API links are 0..n-1
        self._stage(self.codec.spec(330), rows, links, self.sysids)

    def _queue_rows(
        self, spec: MessageSpec, rows: np.ndarray, vehicles: np.ndarray, links: list[_Link]
    ) -> None:
        """Queue rows that may hold several messages per vehicle (sequence numbers in row order per link)."""
        if links is self._api_links:
            idx = vehicles.astype(np.int64, copy=False)  # the API links are 0..n-1
        else:
            idx = np.array([links[v].index for v in vehicles.tolist()], dtype=np.int64)
        self._stage(spec, rows, idx, self.sysids[vehicles])

    # ------------------------------------------------------------------ encoders (vehicles -> rows)

    def _rows(self, name: str, m: int) -> np.ndarray:
        return np.zeros(m, dtype=self._stream_specs[_STREAM_INDEX[name]].dtype)

    def _time_boot_ms(self) -> int:
        return (self._t_us // 1000) & 0xFFFFFFFF

    def _enc_heartbeat(self, v: np.ndarray) -> np.ndarray:
        r = self._rows("HEARTBEAT", len(v))
        mode = self.mode[v]
        r["custom_mode"] = px4.CUSTOM_MODE_TABLE[mode]
        r["type"] = 2
        r["autopilot"] = 12
        r["base_mode"] = px4.BASE_MODE_TABLE[mode, self.armed[v].astype(np.int64)]
        r["system_status"] = self._status[v]
        r["mavlink_version"] = 3
        if self._any_ap:
            a = self.ap[v]
            if a.any():
                shown = self.ap_mode[v][a]
                r["autopilot"][a] = ap.MAV_AUTOPILOT_ARDUPILOTMEGA
                r["custom_mode"][a] = shown
                r["base_mode"][a] = ap.BASE_MODE_TABLE[shown, self.armed[v][a].astype(np.int64)]
        return r

    def _enc_sys_status(self, v: np.ndarray) -> np.ndarray:
        r = self._rows("SYS_STATUS", len(v))
        r["onboard_control_sensors_present"] = px4.SENSORS_PRESENT
        r["onboard_control_sensors_enabled"] = px4.SENSORS_PRESENT
        health = np.full(len(v), px4.SENSORS_HEALTH_OK, dtype=np.uint32)
        critical = self._battery_critical(v)
        health[critical] &= ~np.uint32(px4.SENSOR_BATTERY)
        armable = self._armable(v) & ~critical
        health[~armable] &= ~np.uint32(px4.SENSOR_PREARM_CHECK)
        r["onboard_control_sensors_health"] = health
        r["load"] = 200  # 20 %
        r["voltage_battery"] = self._battery_mv(v)
        r["current_battery"] = -1
        r["battery_remaining"] = np.round(self.battery[v] * 100.0)
        return r

    def _preflight_ok(self) -> np.ndarray:
        """(n,) PX4's pre_flight_checks_pass: arming would pass its checks in the current mode."""
        mode = self.mode
        ok = ~px4.PREVENT_ARMING_TABLE[mode] & ~self.terminated & (self.battery >= self.params.column("BAT_CRIT_THR"))
        offboard = mode == _OFFBOARD
        if offboard.any():
            ok &= ~offboard | (self._t_us - self.sp_time_us <= self._loss_t_us())
        return ok

    def _armable(self, v: np.ndarray) -> np.ndarray:
        ok = ~px4.PREVENT_ARMING_TABLE[self.mode[v]] & ~self.terminated[v]
        if self._any_ap:
            ap_ok = ~_AP_PREVENT_TABLE[self.ap_mode[v]] & ~self.terminated[v] & (self._ap_stage >= 3)
            ok = np.where(self.ap[v], ap_ok, ok)
        return ok

    def _battery_critical(self, v: np.ndarray) -> np.ndarray:
        """Batteries below BAT_CRIT_THR: unhealthy, and PX4 refuses to arm on them."""
        return self.battery[v] < self.params.column("BAT_CRIT_THR")[v]

    def _battery_mv(self, v: np.ndarray) -> np.ndarray:
        """Pack voltage, mV, from the remaining charge (linear per-cell model)."""
        return np.round(BAT_CELLS * 1000.0 * (BAT_V_EMPTY + (BAT_V_CHARGED - BAT_V_EMPTY) * self.battery[v]))

    def _enc_extended_sys_state(self, v: np.ndarray) -> np.ndarray:
        r = self._rows("EXTENDED_SYS_STATE", len(v))
        r["vtol_state"] = 0
        r["landed_state"] = self._ls[v]
        return r

    def _enc_local_position_ned(self, v: np.ndarray) -> np.ndarray:
        r = self._rows("LOCAL_POSITION_NED", len(v))
        # time_boot_ms (u4), then x, y, z, vx, vy, vz (f4): the floats as two block copies of a float32 view
        # (the same float64 -> float32 rounding as field by field; this stream runs every step).
        f = r.view(np.float32).reshape(len(v), 7)
        f[:, 1:4] = self.phys.p[v] + self._drift[v] if self._drifting else self.phys.p[v]
        f[:, 4:7] = self.phys.v[v]
        r["time_boot_ms"] = self._time_boot_ms()
        return r

    def _heading_cdeg(self, v: np.ndarray) -> np.ndarray:
        return (np.round(np.degrees(self.phys.yaw[v]) * 100.0).astype(np.int64) % 36000).astype(np.uint16)

    def _enc_global_position_int(self, v: np.ndarray) -> np.ndarray:
        r = self._rows("GLOBAL_POSITION_INT", len(v))
        vel = self.phys.v[v]
        r["time_boot_ms"] = self._time_boot_ms()
        r["lat"] = np.round(self._lat[v] * 1e7)
        r["lon"] = np.round(self._lon[v] * 1e7)
        r["alt"] = np.round(self._alt[v] * 1000.0)
        r["relative_alt"] = np.round(-self.phys.p[v, 2] * 1000.0)
        cms = np.clip(np.round(vel * 100.0), -32767, 32767)
        r["vx"], r["vy"], r["vz"] = cms[:, 0], cms[:, 1], cms[:, 2]
        r["hdg"] = self._heading_cdeg(v)
        return r

    def _enc_attitude(self, v: np.ndarray) -> np.ndarray:
        r = self._rows("ATTITUDE", len(v))
        r["time_boot_ms"] = self._time_boot_ms()
        r["roll"] = self._roll[v]
        r["pitch"] = self._pitch[v]
        r["yaw"] = self.phys.yaw[v]
        r["yawspeed"] = self.phys.yaw_rate[v]
        return r

    def _enc_attitude_quaternion(self, v: np.ndarray) -> np.ndarray:
        r = self._rows("ATTITUDE_QUATERNION", len(v))
        q = self._quat[v]
        r["time_boot_ms"] = self._time_boot_ms()
        r["q1"], r["q2"], r["q3"], r["q4"] = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
        r["yawspeed"] = self.phys.yaw_rate[v]
        return r

    _POSE_DIAG = (0, 6, 11, 15, 18, 20)  # diagonal of a row-major upper-triangular 6x6 matrix

    def _enc_odometry(self, v: np.ndarray) -> np.ndarray:
        r = self._rows("ODOMETRY", len(v))
        p, vel = self.phys.p[v] + self._drift[v], self.phys.v[v]
        r["time_usec"] = self._t_us
        r["frame_id"] = 1  # MAV_FRAME_LOCAL_NED
        r["child_frame_id"] = 1  # velocity in NED, as PX4 copies from EKF2
        r["x"], r["y"], r["z"] = p[:, 0], p[:, 1], p[:, 2]
        r["q"] = self._quat[v]
        r["vx"], r["vy"], r["vz"] = vel[:, 0], vel[:, 1], vel[:, 2]
        r["yawspeed"] = self.phys.yaw_rate[v]
        pose = np.full(21, np.nan, dtype=np.float32)
        pose[list(self._POSE_DIAG)] = (0.01, 0.01, 0.01, 1e-4, 1e-4, 1e-4)
        twist = np.full(21, np.nan, dtype=np.float32)
        twist[list(self._POSE_DIAG)] = (0.0025, 0.0025, 0.0025, 1e-4, 1e-4, 1e-4)
        r["pose_covariance"] = pose
        r["velocity_covariance"] = twist
        r["estimator_type"] = 8  # MAV_ESTIMATOR_TYPE_AUTOPILOT
        r["quality"] = 100
        return r

    def _enc_altitude(self, v: np.ndarray) -> np.ndarray:
        r = self._rows("ALTITUDE", len(v))
        r["time_usec"] = self._t_us
        r["altitude_monotonic"] = self._alt[v]
        r["altitude_amsl"] = self._alt[v]
        r["altitude_local"] = -self.phys.p[v, 2]
        r["altitude_relative"] = -self.phys.p[v, 2]
        r["altitude_terrain"] = np.nan
        r["bottom_clearance"] = np.nan
        return r

    def _enc_gps_raw_int(self, v: np.ndarray) -> np.ndarray:
        r = self._rows("GPS_RAW_INT", len(v))
        vel = self.phys.v[v]
        r["time_usec"] = self._t_us
        r["fix_type"] = 3
        r["lat"] = np.round(self._lat[v] * 1e7)
        r["lon"] = np.round(self._lon[v] * 1e7)
        r["alt"] = np.round(self._alt[v] * 1000.0)
        r["eph"] = 80
        r["epv"] = 120
        r["vel"] = np.minimum(np.round(np.hypot(vel[:, 0], vel[:, 1]) * 100.0), 65534)
        cog = np.degrees(np.arctan2(vel[:, 1], vel[:, 0])) % 360.0
        r["cog"] = np.round(cog * 100.0).astype(np.int64) % 36000
        r["satellites_visible"] = 10
        r["alt_ellipsoid"] = r["alt"]
        r["h_acc"] = 500
        r["v_acc"] = 800
        r["vel_acc"] = 200
        r["hdg_acc"] = 0
        return r

    def _enc_gps_global_origin(self, v: np.ndarray) -> np.ndarray:
        r = self._rows("GPS_GLOBAL_ORIGIN", len(v))
        r["latitude"] = np.round(self.home_lat[v] * 1e7)
        r["longitude"] = np.round(self.home_lon[v] * 1e7)
        r["altitude"] = np.round(self.home_alt[v] * 1000.0)
        r["time_usec"] = self._t_us
        return r

    def _enc_home_position(self, v: np.ndarray) -> np.ndarray:
        r = self._rows("HOME_POSITION", len(v))
        r["latitude"] = np.round(self.home_lat[v] * 1e7)
        r["longitude"] = np.round(self.home_lon[v] * 1e7)
        r["altitude"] = np.round(self.home_alt[v] * 1000.0)
        r["q"] = (1.0, 0.0, 0.0, 0.0)
        r["time_usec"] = self._t_us
        return r

    def _enc_battery_status(self, v: np.ndarray) -> np.ndarray:
        r = self._rows("BATTERY_STATUS", len(v))
        r["current_consumed"] = -1
        r["energy_consumed"] = -1
        r["temperature"] = 32767  # INT16_MAX: unknown
        volts = np.full((len(v), 10), 65535, dtype=np.uint16)
        volts[:, 0] = self._battery_mv(v)
        r["voltages"] = volts
        r["current_battery"] = -1
        r["battery_function"] = 1  # MAV_BATTERY_FUNCTION_ALL
        r["type"] = 1  # MAV_BATTERY_TYPE_LIPO
        r["battery_remaining"] = np.round(self.battery[v] * 100.0)
        # MAV_BATTERY_CHARGE_STATE: OK 1, LOW 2, CRITICAL 3, EMERGENCY 4 (the warning level + 1)
        r["charge_state"] = self._battery_levels()[v] + 1
        return r

    def _enc_vfr_hud(self, v: np.ndarray) -> np.ndarray:
        r = self._rows("VFR_HUD", len(v))
        vel = self.phys.v[v]
        speed = np.hypot(vel[:, 0], vel[:, 1])
        r["airspeed"] = speed
        r["groundspeed"] = speed
        r["alt"] = self._alt[v]
        r["climb"] = -vel[:, 2]
        r["heading"] = (self._heading_cdeg(v) // 100).astype(np.int16)
        r["throttle"] = np.where(self.armed[v] & ~self.landed[v], 50, 0)
        return r

    def _enc_position_target_local_ned(self, v: np.ndarray) -> np.ndarray:
        r = self._rows("POSITION_TARGET_LOCAL_NED", len(v))
        pos, vel, acc = self._ctl_pos[v] + self._drift[v], self._vel_cmd[v], self._ctl_acc[v]  # the reported frame
        yaw, yaw_rate = self._ctl_yaw[v], self._ctl_yaw_rate[v]
        r["time_boot_ms"] = self._time_boot_ms()
        mask = np.zeros(len(v), dtype=np.int64)
        for k, (field_name, bit) in enumerate((("x", TM_X), ("y", TM_Y), ("z", TM_Z))):
            r[field_name] = _zero_nan(pos[:, k])
            mask |= np.where(np.isfinite(pos[:, k]), 0, bit)
        for k, (field_name, bit) in enumerate((("vx", TM_VX), ("vy", TM_VY), ("vz", TM_VZ))):
            r[field_name] = _zero_nan(vel[:, k])
            mask |= np.where(np.isfinite(vel[:, k]), 0, bit)
        for k, (field_name, bit) in enumerate((("afx", TM_AX), ("afy", TM_AY), ("afz", TM_AZ))):
            r[field_name] = _zero_nan(acc[:, k])
            mask |= np.where(np.isfinite(acc[:, k]), 0, bit)
        r["yaw"] = _zero_nan(yaw)
        mask |= np.where(np.isfinite(yaw), 0, TM_YAW)
        r["yaw_rate"] = _zero_nan(yaw_rate)
        mask |= np.where(np.isfinite(yaw_rate), 0, TM_YAW_RATE)
        r["type_mask"] = mask
        r["coordinate_frame"] = MAV_FRAME_LOCAL_NED
        if self._any_ap:
            self._ap_echo(r, v)
        return r

    def _enc_system_time(self, v: np.ndarray) -> np.ndarray:
        r = self._rows("SYSTEM_TIME", len(v))
        r["time_unix_usec"] = self._epoch_unix_us + self._t_us
        r["time_boot_ms"] = self._time_boot_ms()
        return r
