"""What the ground process knows about one vehicle, updated from its messages by a dispatch table.

:class:`VehicleTelemetry` keeps the latest state (heartbeat, landed state, home, battery, sensor
health), short histories of positions, UWB ranges, target detections and proximity readings
(OBSTACLE_DISTANCE; for sampling them at the control epochs; they live in a row of a
:class:`~.history.History`, which a link's compiled intake may fill directly), command
acknowledgements and status texts. The receive path is a dictionary of handlers with an explicit
ignore list: an unexpected message type is reported once, and a handler that fails is logged without
stopping the others (skybrush's receive loop).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import decode as dec
from . import history as hist
from .autopilot import PX4, Autopilot
from .intake import HotFrame
from .timebase import ClockOffset

_log = logging.getLogger(__name__)

IGNORED = frozenset(
    {
        "ATTITUDE",
        "ATTITUDE_QUATERNION",
        "GLOBAL_POSITION_INT",
        "GPS_RAW_INT",
        "GPS_GLOBAL_ORIGIN",
        "ALTITUDE",
        "VFR_HUD",
        "POSITION_TARGET_LOCAL_NED",
        "SYSTEM_TIME",
        "TIMESYNC",
        "AUTOPILOT_VERSION",
        "PING",
        "MISSION_COUNT",
        "ESTIMATOR_STATUS",
        "VIBRATION",
        "HIGHRES_IMU",
        "SCALED_IMU",
        "RAW_IMU",
        "SERVO_OUTPUT_RAW",
        "ACTUATOR_OUTPUT_STATUS",
        "ATTITUDE_TARGET",
        "CURRENT_MODE",
        "AVAILABLE_MODES",
        "UTM_GLOBAL_POSITION",
        "LINK_NODE_STATUS",
        "OPEN_DRONE_ID_LOCATION",
    }
)
"""Message types the flight does not use (PX4 streams them by default); dropped silently."""

BATTERY_LOW_PCT = 15
"""%: PX4's BAT_LOW_THR default, where its low-battery failsafe acts."""
SENSOR_BATTERY = 0x2000000
"""MAV_SYS_STATUS_SENSOR_BATTERY."""
MAX_ACKS = 256
"""Unconsumed COMMAND_ACKs kept (the oldest go first): a flood of ACKs must not grow memory without bound."""


class VehicleTelemetry:
    """State of one vehicle as seen through its link.

    Parameters
    ----------
    name
        For log messages (e.g. ``vehicle 2``).
    own_ids
        (sysid, compid) of this process: COMMAND_ACKs addressed elsewhere are not ours.
    autopilot
        The vehicle's autopilot (:mod:`.autopilot`): how its modes are named and its parameters encoded.
    history, row
        Where the sample histories live (:mod:`.history`): row ``row`` of a swarm's ``history``, so the
        formation step samples every vehicle in one call and the compiled intake writes into it straight
        from the datagrams; None: a history of its own.
    """

    def __init__(self, name: str, own_ids: tuple[int, int], autopilot: Autopilot = PX4,
                 history: hist.History | None = None, row: int = 0) -> None:
        self.name = name
        self.own_ids = own_ids
        self.autopilot = autopilot
        self.history = history if history is not None else hist.History(1)
        self.row = row
        self._f = self.history.f
        self.heartbeat: dec.Heartbeat | None = None
        self.heartbeat_wall = -1.0
        self.last_wall = -1.0
        """Wall time (s) of the last message of any kind."""
        self.landed_state: str | None = None
        self.sys_status: dec.SysStatus | None = None
        self.sys_status_wall = -1.0
        """Wall time (s) of the latest SYS_STATUS."""
        self.home: dec.HomePosition | None = None
        self.battery: dec.BatteryStatus | None = None
        self.positions = hist.Ring(self._f, row, hist.POS)
        """PositionSamples, oldest first."""
        self.ranges = hist.Ring(self._f, row, hist.RNG)
        """UWB ranging rounds (UWB_RANGE_SET; a UWB_RANGE is a round of one), oldest first."""
        self.detections = hist.Ring(self._f, row, hist.DET)
        self.proximity = hist.Ring(self._f, row, hist.PRX)
        """OBSTACLE_DISTANCE readings in north-aligned frames, oldest first."""
        self.acks: list[dec.CommandAck] = []
        """Unconsumed COMMAND_ACKs addressed to this process."""
        self.statustexts: list[tuple[float, dec.StatusText]] = []
        """(wall s, text) of every STATUSTEXT, chunks joined, padding stripped."""
        self._texts = dec.StatusTextJoiner()
        self.clock = ClockOffset()
        """wall - vehicle time over timestamped messages, µs (:mod:`.timebase`): maps vehicle time to wall time."""
        self.params: dict[str, float] = {}
        """Parameters the vehicle reported (PARAM_VALUE), by name, decoded."""
        self._counts: dict[str, int] = {}
        self._rejected: dict[str, int] = {}
        self._warned: set[str] = set()
        self._wall = 0.0
        self._handlers: dict[str, Callable[[Any], None]] = {
            "HEARTBEAT": self._on_heartbeat,
            "LOCAL_POSITION_NED": self._on_local_position,
            "ODOMETRY": self._on_odometry,
            "UWB_RANGE": self._on_uwb_range,
            "UWB_RANGE_SET": self._on_uwb_range_set,
            "TARGET_DETECTION": self._on_target,
            "OBSTACLE_DISTANCE": self._on_obstacle_distance,
            "EXTENDED_SYS_STATE": self._on_extended_state,
            "SYS_STATUS": self._on_sys_status,
            "HOME_POSITION": self._on_home,
            "BATTERY_STATUS": self._on_battery,
            "COMMAND_ACK": self._on_command_ack,
            "STATUSTEXT": self._on_statustext,
            "SWARM_STEP": self._on_swarm_step,
            "PARAM_VALUE": self._on_param_value,
        }
        # The compiled intake's messages (link.intake.HotFrame): their fields by index in the row.
        self._hot: dict[str, Callable[[Any], None]] = {
            "LOCAL_POSITION_NED": self._hot_local_position,
            "UWB_RANGE_SET": self._hot_uwb_range_set,
            "TARGET_DETECTION": self._hot_target,
            "OBSTACLE_DISTANCE": self._hot_obstacle_distance,
            "SWARM_STEP": self._hot_swarm_step,
        }

    # ------------------------------------------------------------------ state kept in the history

    @property
    def step(self) -> dec.SwarmStep | None:
        """Latest lockstep tick heard."""
        f, r = self._f, self.row
        step = f[r, hist.STEP]
        return None if step < 0 else dec.SwarmStep(int(step), int(f[r, hist.STEP_T]))

    @property
    def step_repeats(self) -> int:
        """SWARM_STEPs heard again for the latest step (the emulator repeats it while an ack is missing)."""
        return int(self._f[self.row, hist.REPEATS])

    @property
    def counts(self) -> dict[str, int]:
        """Messages taken per type (a copy)."""
        return self._with_intake(self._counts, hist.COUNT)

    @property
    def rejected(self) -> dict[str, int]:
        """Messages dropped per type because a field was non-finite or impossible (corrupt or hostile), a copy."""
        return self._with_intake(self._rejected, hist.REJECT)

    def _with_intake(self, own: dict[str, int], column: int) -> dict[str, int]:
        """``own`` counts plus the compiled intake's, per hot kind, from the history's ``column`` on."""
        out = dict(own)
        for kind, n in zip(hist.HOT, self._f[self.row, column : column + len(hist.HOT)].tolist(), strict=True):
            if n:
                out[kind] = out.get(kind, 0) + int(n)
        return out

    # ------------------------------------------------------------------ intake

    def ingest(self, msgs: Iterable[Any], wall_s: float) -> None:
        """Apply messages that arrived at wall time ``wall_s`` (s), and what the compiled intake put into the
        history since the last call (call it after every drain, with or without messages)."""
        self._wall = wall_s
        handlers, hot = self._handlers, self._hot
        counts = self._counts
        for msg in msgs:
            kind = msg.get_type()
            self.last_wall = wall_s
            counts[kind] = counts.get(kind, 0) + 1
            handler = hot[kind] if type(msg) is HotFrame else handlers.get(kind)
            if handler is None:
                if kind not in IGNORED and kind not in self._warned:
                    self._warned.add(kind)
                    _log.info("%s: ignoring %s messages", self.name, kind)
                continue
            try:
                handler(msg)
            except Exception:  # one malformed message must not stop the flight of the others
                if kind not in self._warned:
                    self._warned.add(kind)
                    _log.exception("%s: cannot handle %s", self.name, kind)
        f, r = self._f, self.row
        if f[r, hist.FRESH]:
            f[r, hist.FRESH] = 0.0
            self.last_wall = wall_s
            if f[r, hist.WARN]:
                f[r, hist.WARN] = 0.0
                for k in np.flatnonzero(f[r, hist.REJECT : hist.REJECT + len(hist.HOT)]).tolist():
                    self._warn_rejected(hist.HOT[k])
        newest = f[r, hist.NEWEST]
        if newest >= 0:
            f[r, hist.NEWEST] = -1.0
            self.clock.update(wall_s * 1e6, newest)

    def _on_heartbeat(self, msg: Any) -> None:
        self.heartbeat = dec.decode_heartbeat(msg, self.autopilot.mode_name)
        self.heartbeat_wall = self._wall

    def _reject(self, kind: str) -> None:
        """Count a dropped message; log the first one of each type (a flood must not flood the log)."""
        self._rejected[kind] = self._rejected.get(kind, 0) + 1
        self._warn_rejected(kind)

    def _warn_rejected(self, kind: str) -> None:
        key = "rejected " + kind
        if key not in self._warned:
            self._warned.add(key)
            _log.warning("%s: dropped a %s with non-finite or impossible values; further ones are counted",
                         self.name, kind)

    # NaN/inf or absurd samples are dropped (history.put_*), before any history: one of them would poison
    # the interpolation (position_at), the estimators and the controller downstream.
    def _position(self, kind: str, t_us: int, ned: Sequence[float], vel: Sequence[float]) -> None:
        if hist.put_position(self._f, self.row, float(t_us), *map(float, ned), *map(float, vel)) == hist.REJECTED:
            self._reject(kind)

    def _on_local_position(self, msg: Any) -> None:
        self._position("LOCAL_POSITION_NED", int(msg.time_boot_ms) * 1000, (msg.x, msg.y, msg.z),
                       (msg.vx, msg.vy, msg.vz))

    def _hot_local_position(self, msg: HotFrame) -> None:
        v = msg.values  # time_boot_ms, x, y, z, vx, vy, vz
        self._position("LOCAL_POSITION_NED", int(v[0]) * 1000, v[1:4], v[4:7])

    def _on_odometry(self, msg: Any) -> None:
        sample = dec.decode_odometry(msg)
        if sample is not None:
            self._position("ODOMETRY", sample.t_us, sample.ned, sample.vel)

    def _ranges(self, kind: str, rs: dec.RangeSet) -> None:
        if hist.put_ranges(self._f, self.row, float(rs.t_us), np.array(rs.peers, float), np.array(rs.ranges, float),
                           len(rs.ranges), float(rs.std_m), bool(rs.valid)) == hist.REJECTED:
            self._reject(kind)

    def _on_uwb_range(self, msg: Any) -> None:
        sample = dec.decode_uwb_range(msg)
        if sample.range_m != sample.range_m:  # a NaN is not a range (in a round it is a peer not measured)
            self._reject("UWB_RANGE")
            return
        self._ranges("UWB_RANGE", dec.RangeSet(sample.t_us, (sample.peer_sysid,), (sample.range_m,), sample.std_m,
                                               sample.valid))

    def _on_uwb_range_set(self, msg: Any) -> None:
        self._ranges("UWB_RANGE_SET", dec.decode_uwb_range_set(msg))

    def _hot_uwb_range_set(self, msg: HotFrame) -> None:
        v = msg.values  # time_usec, range[20], range_std, count, peer_sysid[20], flags
        count = min(int(v[22]), 20)
        self._ranges("UWB_RANGE_SET", dec.RangeSet(int(v[0]), tuple(int(p) for p in v[23 : 23 + count]),
                                                   tuple(v[1 : 1 + count]), v[21], bool(int(v[43]) & dec.UWB_VALID)))

    def _target(self, sample: dec.TargetSample) -> None:
        x, y, z = sample.ned
        if hist.put_target(self._f, self.row, float(sample.t_us), float(x), float(y), float(z), float(sample.std_m),
                           bool(sample.valid)) == hist.REJECTED:
            self._reject("TARGET_DETECTION")

    def _on_target(self, msg: Any) -> None:
        self._target(dec.decode_target_detection(msg))

    def _hot_target(self, msg: HotFrame) -> None:
        v = msg.values  # time_usec, x, y, z, position_std, flags
        self._target(dec.target_sample(int(v[0]), (v[1], v[2], v[3]), v[4], int(v[5])))

    def _on_obstacle_distance(self, msg: Any) -> None:
        self._obstacle_distance(dec.decode_obstacle_distance(msg))

    def _hot_obstacle_distance(self, msg: HotFrame) -> None:
        v = msg.values  # time_usec, distances[72], min_distance, max_distance, ...
        points = msg.extra  # the intake's vectors, None for impossible content
        self._obstacle_distance(None if points is None else dec.ProximitySample(int(v[0]), points, 0.01 * int(v[74])))

    def _obstacle_distance(self, sample: dec.ProximitySample | None) -> None:
        if sample is None:  # a body frame (no attitude here) or impossible content
            self._reject("OBSTACLE_DISTANCE")
            return
        hist.put_proximity(self._f, self.row, float(sample.t_us), np.array(sample.points, float),  # a writable copy
                           float(sample.max_range_m))

    def _on_extended_state(self, msg: Any) -> None:
        self.landed_state = dec.LANDED_STATES.get(int(msg.landed_state), "UNDEFINED")

    def _on_sys_status(self, msg: Any) -> None:
        self.sys_status = dec.decode_sys_status(msg)
        self.sys_status_wall = self._wall

    def _on_home(self, msg: Any) -> None:
        home = dec.decode_home_position(msg)
        if dec.plausible_home(home):
            self.home = home
        else:
            self._reject("HOME_POSITION")  # keep the last good home: the flight's frames hang on it

    def _on_battery(self, msg: Any) -> None:
        self.battery = dec.decode_battery_status(msg)

    def _on_command_ack(self, msg: Any) -> None:
        ack = dec.decode_command_ack(msg)
        sysid, compid = self.own_ids
        if ack.target_system in (0, sysid) and ack.target_component in (0, compid):
            self.acks.append(ack)
            if len(self.acks) > MAX_ACKS:
                del self.acks[0]

    def _on_statustext(self, msg: Any) -> None:
        chunk = dec.statustext_raw(msg)
        for text in self._texts.add(int(msg.severity), chunk, int(getattr(msg, "id", 0) or 0),
                                    int(getattr(msg, "chunk_seq", 0) or 0)):
            self.statustexts.append((self._wall, text))

    def _on_param_value(self, msg: Any) -> None:
        name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode("ascii", "replace")
        name = name.rstrip("\x00")
        if len(self.params) < 4096 or name in self.params:  # a vehicle has a few hundred; a flood stays bounded
            self.params[name] = self.autopilot.param_from_wire(float(msg.param_value), int(msg.param_type))

    def _on_swarm_step(self, msg: Any) -> None:
        hist.put_step(self._f, self.row, float(int(msg.step)), float(int(msg.time_usec)))

    def _hot_swarm_step(self, msg: HotFrame) -> None:
        v = msg.values  # time_usec, step
        hist.put_step(self._f, self.row, float(v[1]), float(v[0]))

    # ------------------------------------------------------------------ queries

    def take_ack(self, command: int) -> dec.CommandAck | None:
        """The oldest unconsumed ACK of ``command`` (removed), or None."""
        for k, ack in enumerate(self.acks):
            if ack.command == command:
                return self.acks.pop(k)
        return None

    @property
    def mode(self) -> str | None:
        return None if self.heartbeat is None else self.heartbeat.mode

    @property
    def clock_offset_us(self) -> float | None:
        """wall - vehicle time, µs (None: nothing timestamped heard yet)."""
        return self.clock.value

    def battery_low(self, threshold_pct: int = BATTERY_LOW_PCT) -> bool:
        """Its battery is reported unhealthy (SYS_STATUS) or at or below ``threshold_pct`` (BATTERY_STATUS, else
        SYS_STATUS; unknown: not low)."""
        st = self.sys_status
        if st is not None and st.present & SENSOR_BATTERY and not st.health & SENSOR_BATTERY:
            return True
        pct = self.battery.remaining_pct if self.battery is not None else st.remaining_pct if st is not None else -1
        return 0 <= pct <= threshold_pct

    @property
    def armed(self) -> bool:
        return self.heartbeat is not None and self.heartbeat.armed

    def position_at(self, t_us: int, max_extrapolation_us: int = 250_000) -> dec.PositionSample | None:
        """Position and velocity at vehicle time ``t_us``: interpolated between the two samples around it,
        or extrapolated with the last velocity up to ``max_extrapolation_us``; None if not known."""
        out = np.empty(6)
        if not hist.position_at(self._f, self.row, float(t_us), float(max_extrapolation_us), out):
            return None
        x, y, z, vx, vy, vz = out.tolist()
        return dec.PositionSample(t_us, (x, y, z), (vx, vy, vz))

    def ranges_at(self, t_us: int, period_us: int) -> dict[int, dec.RangeSample]:
        """Per peer sysid, the newest valid range taken in (t_us - period_us, t_us]."""
        out = np.empty((hist.PEERS * hist.LENGTHS[hist.RNG], 4))
        k = hist.ranges_at(self._f, self.row, float(t_us), float(period_us), out)
        return {int(p): dec.RangeSample(int(t), int(p), r, std, True) for p, r, t, std in out[:k].tolist()}

    def detection_at(self, t_us: int, period_us: int) -> dec.TargetSample | None:
        """The newest valid detection taken in (t_us - period_us, t_us] (younger than one period)."""
        c = hist.newest_at(self._f, self.row, hist.DET, float(t_us), float(period_us), True)
        return None if c < 0 else hist.target_sample(self._f[self.row], c)

    def proximity_at(self, t_us: int, period_us: int) -> NDArray[np.float64] | None:
        """The points (72, 2) of the newest proximity reading taken in (t_us - period_us, t_us]: vectors
        from the vehicle to the obstacle of each OBSTACLE_DISTANCE element, NED north/east, m, NaN rows
        where none (:class:`~.decode.ProximitySample`; read-only); None if no reading is that young."""
        c = hist.newest_at(self._f, self.row, hist.PRX, float(t_us), float(period_us), False)
        return None if c < 0 else hist.proximity_sample(self._f[self.row], c).points
