"""What the ground process knows about one vehicle, updated from its messages by a dispatch table.

:class:`VehicleTelemetry` keeps the latest state (heartbeat, landed state, home, battery, sensor
health), short histories of positions, UWB ranges, target detections and proximity readings
(OBSTACLE_DISTANCE; for sampling them at the control epochs), command acknowledgements and status
texts. The receive path is a dictionary of handlers with an explicit ignore list: an unexpected
message type is reported once, and a handler that fails is logged without stopping the others (skybrush's receive loop).
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import decode as dec
from .autopilot import PX4, Autopilot
from .intake import HotFrame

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

HISTORY = 64
"""Samples kept per history: several seconds at the rates the flight asks for."""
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
    """

    def __init__(self, name: str, own_ids: tuple[int, int], autopilot: Autopilot = PX4) -> None:
        self.name = name
        self.own_ids = own_ids
        self.autopilot = autopilot
        self.heartbeat: dec.Heartbeat | None = None
        self.heartbeat_wall = -1.0
        self.last_wall = -1.0
        """Wall time (s) of the last message of any kind."""
        self.landed_state: str | None = None
        self.sys_status: dec.SysStatus | None = None
        self.home: dec.HomePosition | None = None
        self.battery: dec.BatteryStatus | None = None
        self.step: dec.SwarmStep | None = None
        """Latest lockstep tick heard."""
        self.step_repeats = 0
        """SWARM_STEPs heard again for the latest step (the emulator repeats it while an ack is missing)."""
        self.positions: deque[dec.PositionSample] = deque(maxlen=HISTORY)
        self.ranges: deque[dec.RangeSet] = deque(maxlen=HISTORY * 8)
        """UWB ranging rounds (UWB_RANGE_SET; a UWB_RANGE is a round of one), oldest first."""
        self.detections: deque[dec.TargetSample] = deque(maxlen=HISTORY)
        self.proximity: deque[dec.ProximitySample] = deque(maxlen=HISTORY)
        """OBSTACLE_DISTANCE readings in north-aligned frames, oldest first."""
        self.acks: list[dec.CommandAck] = []
        """Unconsumed COMMAND_ACKs addressed to this process."""
        self.statustexts: list[tuple[float, dec.StatusText]] = []
        """(wall s, text) of every STATUSTEXT."""
        self.clock_offset_us: float | None = None
        """min(wall - vehicle time) over timestamped messages, µs: maps vehicle time to wall time."""
        self.params: dict[str, float] = {}
        """Parameters the vehicle reported (PARAM_VALUE), by name, decoded."""
        self.counts: dict[str, int] = {}
        self.rejected: dict[str, int] = {}
        """Messages dropped per type because a field was non-finite or impossible (corrupt or hostile)."""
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

    # ------------------------------------------------------------------ intake

    def ingest(self, msgs: Iterable[Any], wall_s: float) -> None:
        """Apply messages that arrived at wall time ``wall_s`` (s)."""
        self._wall = wall_s
        handlers, hot = self._handlers, self._hot
        for msg in msgs:
            kind = msg.get_type()
            self.last_wall = wall_s
            self.counts[kind] = self.counts.get(kind, 0) + 1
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

    def _stamp(self, t_us: int) -> None:
        offset = self._wall * 1e6 - t_us
        if self.clock_offset_us is None or offset < self.clock_offset_us:
            self.clock_offset_us = offset

    def _on_heartbeat(self, msg: Any) -> None:
        self.heartbeat = dec.decode_heartbeat(msg, self.autopilot.mode_name)
        self.heartbeat_wall = self._wall

    def _add_position(self, sample: dec.PositionSample) -> None:
        if self.positions and sample.t_us <= self.positions[-1].t_us:
            if sample.t_us == self.positions[-1].t_us:
                return  # the same instant twice (e.g. ODOMETRY and LOCAL_POSITION_NED)
            self.positions.clear()  # the vehicle's clock went back: it rebooted
        self.positions.append(sample)
        self._stamp(sample.t_us)

    def _reject(self, kind: str) -> None:
        """Count a dropped message; log the first one of each type (a flood must not flood the log)."""
        n = self.rejected.get(kind, 0)
        self.rejected[kind] = n + 1
        if n == 0:
            _log.warning("%s: dropped a %s with non-finite or impossible values; further ones are counted",
                         self.name, kind)

    # NaN/inf or absurd samples are dropped here, before any history: one of them would poison the
    # interpolation (position_at), the estimators and the controller downstream.
    def _on_local_position(self, msg: Any) -> None:
        self._local_position(dec.decode_local_position(msg))

    def _hot_local_position(self, msg: HotFrame) -> None:
        v = msg.values  # time_boot_ms, x, y, z, vx, vy, vz
        self._local_position(dec.PositionSample(int(v[0]) * 1000, (v[1], v[2], v[3]), (v[4], v[5], v[6])))

    def _local_position(self, sample: dec.PositionSample) -> None:
        if dec.plausible_state(sample.ned, sample.vel):
            self._add_position(sample)
        else:
            self._reject("LOCAL_POSITION_NED")

    def _on_odometry(self, msg: Any) -> None:
        sample = dec.decode_odometry(msg)
        if sample is None:
            return
        if dec.plausible_state(sample.ned, sample.vel):
            self._add_position(sample)
        else:
            self._reject("ODOMETRY")

    def _on_uwb_range(self, msg: Any) -> None:
        sample = dec.decode_uwb_range(msg)
        if not 0.0 <= sample.range_m <= dec.MAX_POSITION_M:  # NaN, inf, negative: not a range
            self._reject("UWB_RANGE")
            return
        self.ranges.append(dec.RangeSet(sample.t_us, (sample.peer_sysid,), (sample.range_m,), sample.std_m,
                                        sample.valid))
        self._stamp(sample.t_us)

    def _on_uwb_range_set(self, msg: Any) -> None:
        self._uwb_range_set(dec.decode_uwb_range_set(msg))

    def _hot_uwb_range_set(self, msg: HotFrame) -> None:
        v = msg.values  # time_usec, range[20], range_std, count, peer_sysid[20], flags
        count = min(int(v[22]), 20)
        self._uwb_range_set(dec.RangeSet(int(v[0]), tuple(int(p) for p in v[23 : 23 + count]), tuple(v[1 : 1 + count]),
                                         v[21], bool(int(v[43]) & dec.UWB_VALID)))

    def _uwb_range_set(self, rs: dec.RangeSet) -> None:
        top = dec.MAX_POSITION_M
        if not all(r != r or 0.0 <= r <= top for r in rs.ranges):  # inf, negative or absurd: the round is
            self._reject("UWB_RANGE_SET")  # suspect (a NaN is a peer not measured)
            return
        self.ranges.append(rs)
        self._stamp(rs.t_us)

    def _on_target(self, msg: Any) -> None:
        self._target(dec.decode_target_detection(msg))

    def _hot_target(self, msg: HotFrame) -> None:
        v = msg.values  # time_usec, x, y, z, position_std, flags
        self._target(dec.target_sample(int(v[0]), (v[1], v[2], v[3]), v[4], int(v[5])))

    def _target(self, sample: dec.TargetSample) -> None:
        p = dec.MAX_POSITION_M
        if not all(-p <= c <= p for c in sample.ned):
            self._reject("TARGET_DETECTION")
            return
        self.detections.append(sample)
        self._stamp(sample.t_us)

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
        self.proximity.append(sample)
        self._stamp(sample.t_us)

    def _on_extended_state(self, msg: Any) -> None:
        self.landed_state = dec.LANDED_STATES.get(int(msg.landed_state), "UNDEFINED")

    def _on_sys_status(self, msg: Any) -> None:
        self.sys_status = dec.decode_sys_status(msg)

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
        self.statustexts.append((self._wall, dec.decode_statustext(msg)))

    def _on_param_value(self, msg: Any) -> None:
        name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode("ascii", "replace")
        name = name.rstrip("\x00")
        if len(self.params) < 4096 or name in self.params:  # a vehicle has a few hundred; a flood stays bounded
            self.params[name] = self.autopilot.param_from_wire(float(msg.param_value), int(msg.param_type))

    def _on_swarm_step(self, msg: Any) -> None:
        self._swarm_step(dec.decode_swarm_step(msg))

    def _hot_swarm_step(self, msg: HotFrame) -> None:
        v = msg.values  # time_usec, step
        self._swarm_step(dec.SwarmStep(int(v[1]), int(v[0])))

    def _swarm_step(self, step: dec.SwarmStep) -> None:
        if self.step is None or step.step > self.step.step:
            self.step = step
        elif step.step == self.step.step:
            self.step_repeats += 1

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
    def armed(self) -> bool:
        return self.heartbeat is not None and self.heartbeat.armed

    def position_at(self, t_us: int, max_extrapolation_us: int = 250_000) -> dec.PositionSample | None:
        """Position and velocity at vehicle time ``t_us``: interpolated between the two samples around it,
        or extrapolated with the last velocity up to ``max_extrapolation_us``; None if not known."""
        hist = self.positions
        if not hist or t_us < hist[0].t_us:
            return None
        last = hist[-1]
        if t_us >= last.t_us:
            dt = t_us - last.t_us
            if dt == 0:
                return last
            if dt > max_extrapolation_us:
                return None
            h = dt * 1e-6
            return dec.PositionSample(
                t_us,
                (last.ned[0] + h * last.vel[0], last.ned[1] + h * last.vel[1], last.ned[2] + h * last.vel[2]),
                last.vel,
            )
        for k in range(len(hist) - 1, 0, -1):
            a, b = hist[k - 1], hist[k]
            if a.t_us <= t_us <= b.t_us:
                if t_us == b.t_us:
                    return b
                w = (t_us - a.t_us) / (b.t_us - a.t_us)
                ned = tuple(pa + w * (pb - pa) for pa, pb in zip(a.ned, b.ned, strict=True))
                vel = tuple(va + w * (vb - va) for va, vb in zip(a.vel, b.vel, strict=True))
                return dec.PositionSample(t_us, ned, vel)  # type: ignore[arg-type]
        return hist[0] if hist[0].t_us == t_us else None

    def ranges_at(self, t_us: int, period_us: int) -> dict[int, dec.RangeSample]:
        """Per peer sysid, the newest valid range taken in (t_us - period_us, t_us]."""
        out: dict[int, dec.RangeSample] = {}
        lo = t_us - period_us
        for rs in reversed(self.ranges):
            if rs.t_us <= lo:
                break
            if rs.t_us <= t_us and rs.valid:
                for peer, r in zip(rs.peers, rs.ranges, strict=True):
                    if r == r and peer not in out:  # NaN: not measured
                        out[peer] = dec.RangeSample(rs.t_us, peer, r, rs.std_m, True)
        return out

    def detection_at(self, t_us: int, period_us: int) -> dec.TargetSample | None:
        """The newest valid detection taken in (t_us - period_us, t_us] (younger than one period)."""
        lo = t_us - period_us
        for d in reversed(self.detections):
            if d.t_us <= lo:
                return None
            if d.t_us <= t_us and d.valid:
                return d
        return None

    def proximity_at(self, t_us: int, period_us: int) -> NDArray[np.float64] | None:
        """The points (72, 2) of the newest proximity reading taken in (t_us - period_us, t_us]: vectors
        from the vehicle to the obstacle of each OBSTACLE_DISTANCE element, NED north/east, m, NaN rows
        where none (:class:`~.decode.ProximitySample`; read-only); None if no reading is that young."""
        lo = t_us - period_us
        for p in reversed(self.proximity):
            if p.t_us <= lo:
                return None
            if p.t_us <= t_us:
                return p.points
        return None
