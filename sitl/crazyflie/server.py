"""The Crazyflie personality of the emulator: N simulated Crazyflies answering CRTP over UDP.

Vehicle i listens on ``host:base_port + i`` (cflib's UDP driver scans 19850-19859, one CRTP packet
per datagram) and runs its own :class:`~.firmware.Firmware`; the vehicles fly in one vectorised
point-mass model, the MAVLink emulator's (:class:`sitl.mavlink.physics.PointMassSwarm`, its position
and velocity loops and limits), on the wall clock: cflib has no lockstep.

The swarm sensors the agents need but a Crazyflie does not carry (UWB ranges between vehicles, the
camera's detection of the target, the proximity sensor of the collision term) go out once per
sensor period as a local UDP feed in the project's MAVLink dialect, one feed per vehicle
(``feed_host:feed_base + i``, source system id ``sysid_start + i``): UWB_RANGE_SET (or UWB_RANGE),
TARGET_DETECTION, OBSTACLE_DISTANCE, stamped with the vehicle's clock (its boot time, the clock of
its log packets). The provider is a :class:`sitl.mavlink.sensing.SwarmSensorProvider`; a mission's
:class:`sitl.mavlink.world_sensors.WorldSensors` attaches to this swarm as to the MAVLink emulator
(modes and velocities for its truth, link cuts and batteries for its faults).

Frames: the physics and the truth are the mission's world NED (x north, y east, z down, m; the
ground is z = 0); each Crazyflie's estimate is that same world in the Crazyflie's frame
(x = north, y = -east, z = up): one common frame, as under motion capture. Times: one clock,
seconds since the swarm started (every vehicle booted then).
"""

from __future__ import annotations

import logging
import math
import selectors
import socket
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from sitl.mavlink.physics import Limits, PointMassSwarm
from sitl.mavlink.px4 import MODE_INDEX, Mode
from sitl.mavlink.sensing import OBSTACLE_FRAME, SECTOR_DEG, SwarmSensorFrame, SwarmSensorProvider, obstacle_distances
from swarmctl.mavlink import dialect as swarm_dialect

from . import crtp
from .firmware import Control, Firmware, VehicleState

_log = logging.getLogger(__name__)

BASE_PORT = 19850
"""cflib's UDP scan starts here (``udp://127.0.0.1:19850`` is vehicle 0)."""
FEED_OFFSET = 100
"""Vehicle i's sensor feed goes to port ``base_port + FEED_OFFSET + i`` unless configured."""
RANGE_SET_SIZE = 20
"""Peers per UWB_RANGE_SET (the dialect's array length)."""
MAX_BEHIND_S = 0.25
"""Wall seconds the loop may fall behind before it drops the backlog (counted in ``overruns``)."""

# Firmware limits of the PID position controller (posCtlPid): 1 m/s in each axis; gains 2 1/s.
CF_VEL_XY_MAX = 1.0
CF_VEL_Z_MAX = 1.0
CF_POS_GAIN = 2.0
CF_ACC_Z_MAX = 5.0  # m/s^2: a Crazyflie 2.x has about twice its weight in thrust
CF_YAW_RATE_MAX = math.radians(200.0)

# Battery: a 1S 250 mAh LiPo, about 7 minutes of hover from full; 0.25 V of sag with the motors on.
BAT_EMPTY_V, BAT_FULL_V, BAT_SAG_V = 3.0, 4.2, 0.25
BAT_FLIGHT_S = 420.0
BAT_LOW_V = 3.2  # pm.state lowPower below this (the firmware's PM_BAT_LOW_VOLTAGE)


@dataclass(frozen=True)
class SwarmConfig:
    """Everything a :class:`CrazyflieSwarm` needs.

    ``spawn_world``: each vehicle's start on the ground, mission world (x north, y east), m.
    ``max_speed`` / ``max_accel``: the vehicle profile's horizontal limits (m/s, m/s^2), capped by the
    firmware's own. ``require_arming``: motors need a supervisor arming request (else auto-arming).
    """

    spawn_world: tuple[tuple[float, float], ...]
    base_port: int = BASE_PORT
    host: str = "127.0.0.1"
    feed_host: str = "127.0.0.1"
    feed_base: int | None = None
    """First sensor-feed port (None: ``base_port + FEED_OFFSET``)."""
    sysid_start: int = 1
    physics_rate_hz: float = 100.0
    sensor_period_s: float = 0.1
    max_speed: float = CF_VEL_XY_MAX
    max_accel: float = 2.0
    require_arming: bool = False
    uwb_set: bool = True
    """Ranges of a period as UWB_RANGE_SET (else one UWB_RANGE per peer)."""

    def __post_init__(self) -> None:
        if not self.spawn_world:
            raise ValueError("spawn_world needs at least one vehicle")
        if self.physics_rate_hz < 50.0:
            raise ValueError("physics_rate_hz must be at least 50")
        if not self.sensor_period_s > 0.0:
            raise ValueError("sensor_period_s must be positive")
        if not 1 <= self.sysid_start <= 255 - len(self.spawn_world):
            raise ValueError("system ids must stay within 1..254")

    @property
    def n(self) -> int:
        return len(self.spawn_world)

    def port(self, i: int) -> int:
        return self.base_port + i

    def feed_port(self, i: int) -> int:
        return (self.base_port + FEED_OFFSET if self.feed_base is None else self.feed_base) + i

    def uri(self, i: int) -> str:
        """cflib's URI of vehicle ``i``."""
        return f"udp://{self.host}:{self.port(i)}"

    @staticmethod
    def grid(n: int, spacing: float = 1.0, **kwargs: object) -> SwarmConfig:
        """n vehicles on a square grid ``spacing`` m apart, the first at the origin."""
        cols = max(1, math.ceil(math.sqrt(n)))
        spawn = tuple((float((i // cols) * spacing), float((i % cols) * spacing)) for i in range(n))
        return SwarmConfig(spawn_world=spawn, **kwargs)  # type: ignore[arg-type]


def _to_ned(v: tuple[float, float, float]) -> tuple[float, float, float]:
    """Crazyflie world (x, y, z up) <-> NED (north, east, down): x = north, y = -east, z = -down."""
    return (v[0], -v[1], -v[2])


class CrazyflieSwarm:
    """N Crazyflies behind N UDP sockets, one physics model, one loop (see the module docstring).

    Run it with :meth:`run` (blocking) or :meth:`start`/:meth:`stop` (a background thread).
    ``sensors`` feeds the swarm sensors (None: no feed).
    """

    def __init__(self, config: SwarmConfig, sensors: SwarmSensorProvider | None = None) -> None:
        self.config = config
        self.sensors = sensors
        n = self.n = config.n
        self.sysids = [config.sysid_start + i for i in range(n)]
        self.firmware = [Firmware(require_arming=config.require_arming) for _ in range(n)]
        self.phys = PointMassSwarm(n, engine="numpy")
        spawn = np.asarray(config.spawn_world, dtype=np.float64).reshape(n, 2)
        self.phys.p[:, :2] = spawn
        self.substeps = max(1, round(config.sensor_period_s * config.physics_rate_hz))
        self.dt = config.sensor_period_s / self.substeps
        self.limits = Limits(
            vel_xy=np.full(n, min(config.max_speed, CF_VEL_XY_MAX)),
            vel_up=np.full(n, CF_VEL_Z_MAX),
            vel_down=np.full(n, CF_VEL_Z_MAX),
            acc_xy=np.full(n, config.max_accel),
            acc_up=np.full(n, CF_ACC_Z_MAX),
            acc_down=np.full(n, CF_ACC_Z_MAX),
            pos_gain_xy=np.full(n, CF_POS_GAIN),
            pos_gain_z=np.full(n, CF_POS_GAIN),
            yaw_rate=np.full(n, CF_YAW_RATE_MAX),
        )
        self.charge = np.ones(n)
        """Battery charge, fraction of capacity."""
        self.motors = np.zeros(n, dtype=bool)
        self.tick = 0
        self.step_index = 0
        self.overruns = 0
        self._cut = np.zeros((n, 2), dtype=bool)  # (up: the vehicle hears nothing, down: it says nothing)
        self._peer: list[tuple[str, int] | None] = [None] * n
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._closed = False
        self._mav = [swarm_dialect.load().MAVLink(None, srcSystem=s, srcComponent=1) for s in self.sysids]
        self._socks: list[socket.socket] = []
        self._selector = selectors.DefaultSelector()
        try:
            for i in range(n):
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                self._socks.append(sock)
                sock.bind((config.host, config.port(i)))
                sock.setblocking(False)
                self._selector.register(sock, selectors.EVENT_READ, i)
            self._feed = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        except BaseException:
            self.close()
            raise
        attach = getattr(sensors, "attach", None)
        if callable(attach):
            attach(self)
        warm_up = getattr(sensors, "warm_up", None)
        if callable(warm_up):
            warm_up()  # compiled sensor models loaded before the first period, not in it

    # ------------------------------------------------------------------ public API

    @property
    def time_s(self) -> float:
        """Seconds since boot (the vehicles' clock)."""
        return self.tick * self.dt

    def uris(self) -> list[str]:
        return [self.config.uri(i) for i in range(self.n)]

    def describe(self) -> list[str]:
        """One line per vehicle: its URI and where its sensor feed goes."""
        c = self.config
        return [
            f"vehicle {i} sysid {self.sysids[i]}: {c.uri(i)}  sensor feed udp {c.feed_host}:{c.feed_port(i)}"
            for i in range(self.n)
        ]

    def positions_world(self) -> np.ndarray:
        """(n, 3) true positions, world NED, m (a copy)."""
        with self._lock:
            return self.phys.p.copy()

    def velocities(self) -> np.ndarray:
        """(n, 3) true velocities, world NED, m/s (a copy)."""
        with self._lock:
            return self.phys.v.copy()

    def flight_status(self) -> tuple[np.ndarray, np.ndarray]:
        """(mode, motors running) of every vehicle, the mode as the index of the nearest PX4 mode
        (:data:`sitl.mavlink.px4.MODES`): velocity setpoints are OFFBOARD, the high-level takeoff and
        landing TAKEOFF and LAND, anything else HOLD. What a mission's truth records."""
        codes = {"velocity": Mode.OFFBOARD, "takeoff": Mode.TAKEOFF, "land": Mode.LAND}
        with self._lock:
            mode = np.array([MODE_INDEX[codes.get(fw.setpoint_kind, Mode.HOLD)] for fw in self.firmware])
            return mode.astype(np.int64), self.motors.copy()

    def cut_link(self, i: int, up: bool = True, down: bool = True) -> None:
        """Cut vehicle ``i``'s radio: ``up`` it hears nothing, ``down`` nothing it sends arrives."""
        with self._lock:
            self._cut[i] = (up, down)

    def restore_link(self, i: int) -> None:
        with self._lock:
            self._cut[i] = (False, False)

    def set_battery(self, i: int, remaining_pct: float) -> None:
        """Set vehicle ``i``'s remaining charge, %."""
        with self._lock:
            self.charge[i] = min(1.0, max(0.0, remaining_pct / 100.0))

    def run(self, duration_s: float | None = None, stop_event: threading.Event | None = None) -> None:
        """Fly on the wall clock until ``duration_s`` wall seconds, ``stop_event`` or :meth:`stop`."""
        start = time.monotonic()
        end = math.inf if duration_s is None else start + duration_s
        base = start - self.time_s  # wall time at which the vehicles booted
        while not self._stop.is_set() and not (stop_event is not None and stop_event.is_set()):
            now = time.monotonic()
            if now >= end:
                break
            due = base + (self.tick + 1) * self.dt
            if now < due:
                self._service(min(due, end) - now)
                continue
            if now - due > MAX_BEHIND_S:  # overloaded or paused: keep real time, drop the backlog
                self.overruns += 1
                base = now - self.time_s
            with self._lock:
                self._advance()

    def start(self) -> None:
        """Run :meth:`run` in a background thread."""
        if self._thread is not None:
            raise RuntimeError("already started")
        self._stop.clear()
        self._thread = threading.Thread(target=self.run, name="sitl-crazyflie", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None

    def close(self) -> None:
        """Stop and release every socket."""
        self.stop()
        if self._closed:
            return
        self._closed = True
        for sock in self._socks:
            try:
                self._selector.unregister(sock)
            except (KeyError, ValueError):
                pass
            sock.close()
        self._selector.close()
        feed = getattr(self, "_feed", None)
        if feed is not None:
            feed.close()

    def __enter__(self) -> CrazyflieSwarm:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ the loop

    def state(self, i: int) -> VehicleState:
        """Vehicle ``i``'s estimate (the truth, Crazyflie frame) and battery."""
        p, v = self.phys.p[i], self.phys.v[i]
        volts = (
            BAT_EMPTY_V + (BAT_FULL_V - BAT_EMPTY_V) * float(self.charge[i]) - (BAT_SAG_V if self.motors[i] else 0.0)
        )
        return VehicleState(
            _to_ned((float(p[0]), float(p[1]), float(p[2]))),
            _to_ned((float(v[0]), float(v[1]), float(v[2]))),
            -math.degrees(float(self.phys.yaw[i])),
            volts,
            100.0 * float(self.charge[i]),
            bool(self.phys.on_ground[i]),
        )

    def _service(self, timeout_s: float) -> None:
        """Answer the packets that arrive within ``timeout_s`` wall seconds."""
        for key, _ in self._selector.select(max(0.0, timeout_s)):
            i: int = key.data
            sock = self._socks[i]
            while True:
                try:
                    data, addr = sock.recvfrom(64)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    break  # e.g. ICMP port unreachable from a client that went away
                with self._lock:
                    if self._cut[i, 0]:
                        continue
                    if data != crtp.NULL_PACKET:
                        self._peer[i] = addr  # a scan's probe must not take the log stream away
                    replies = self.firmware[i].handle(data, self.time_s, self.state(i))
                    if replies and not self._cut[i, 1]:
                        for reply in replies:
                            self._send(sock, reply, addr)

    @staticmethod
    def _send(sock: socket.socket, data: bytes, addr: tuple[str, int]) -> None:
        try:
            sock.sendto(data, addr)
        except OSError:
            pass  # the client went away: the next packet from it brings a new address

    def _advance(self) -> None:
        """One physics tick: setpoints, physics, battery, due log packets, and at a sensor period the feed."""
        self.tick += 1
        now = self.time_s
        n = self.n
        pos, vel, acc = np.full((n, 3), np.nan), np.full((n, 3), np.nan), np.full((n, 3), np.nan)
        yaw, rate = np.full(n, np.nan), np.zeros(n)
        for i, fw in enumerate(self.firmware):
            ctl: Control = fw.control(now, self.state(i))
            self.motors[i] = ctl.motors
            pos[i], vel[i], acc[i] = _to_ned(ctl.pos), _to_ned(ctl.vel), _to_ned(ctl.acc)
            yaw[i] = -math.radians(ctl.yaw_deg)
            rate[i] = -math.radians(ctl.yaw_rate_deg)
        self.phys.step(self.dt, self.motors, self.phys.on_ground.copy(), pos, vel, acc, yaw, rate, self.limits)
        self.charge = np.maximum(0.0, self.charge - np.where(self.motors, self.dt / BAT_FLIGHT_S, 0.0))
        for i, fw in enumerate(self.firmware):
            peer = self._peer[i]
            if peer is None:
                continue
            packets = fw.due_logs(now, self._log_values(i))
            if packets and not self._cut[i, 1]:
                for pkt in packets:
                    self._send(self._socks[i], pkt, peer)
        if self.tick % self.substeps == 0:
            self.step_index += 1
            if self.sensors is not None:
                self._emit_feed(self.sensors.sense(self.step_index, self.phys.p.copy()))

    def _log_values(self, i: int) -> list[float]:
        """The values of firmware.LOG_TOC for vehicle ``i``, in TOC order."""
        s = self.state(i)
        fw = self.firmware[i]
        bits = fw.supervisor_bits(bool(self.motors[i]))
        flying = bool(self.motors[i]) and not s.on_ground
        return [
            *s.position,
            *s.velocity,
            s.yaw_deg,
            s.battery_v,
            round(s.battery_pct),
            3.0 if s.battery_v < BAT_LOW_V else 0.0,
            float(bits),
            1.0 if bits & crtp.SUP_CAN_FLY else 0.0,
            1.0 if flying else 0.0,
            0.0,
        ]

    # ------------------------------------------------------------------ the sensor feed

    def _emit_feed(self, frame: SwarmSensorFrame) -> None:
        """Each vehicle's sensors of this period in one datagram to its feed port (not over its radio:
        a cut radio link leaves the feed alone, as a separate ranging network would)."""
        t_us = int(round(self.time_s * 1e6))
        c = self.config
        max_cm = max(1, int(math.floor(frame.proximity_reach * 100.0 + 1e-6))) if frame.proximity is not None else 0
        distances = obstacle_distances(frame.proximity, max_cm) if frame.proximity is not None else None
        for i in range(self.n):
            mav = self._mav[i]
            out = bytearray()
            meas = list(frame.ranges[i])
            if c.uwb_set:
                for start in range(0, len(meas), RANGE_SET_SIZE):
                    part = meas[start : start + RANGE_SET_SIZE]
                    peers = [self.sysids[int(j)] for j, _, _ in part] + [0] * (RANGE_SET_SIZE - len(part))
                    ranges = [float(r) for _, r, _ in part] + [math.nan] * (RANGE_SET_SIZE - len(part))
                    out += mav.uwb_range_set_encode(t_us, len(part), peers, ranges, float(part[0][2]), 1).pack(mav)
            else:
                for j, r, std in meas:
                    out += mav.uwb_range_encode(t_us, self.sysids[int(j)], int(j), float(r), float(std), 127, 1).pack(
                        mav
                    )
            if bool(frame.target_valid[i]):
                x, y, z = (float(a) for a in frame.target_ned[i])
                out += mav.target_detection_encode(t_us, x, y, z, float(frame.target_std[i]), 1).pack(mav)
            if distances is not None:
                out += mav.obstacle_distance_encode(
                    t_us, 0, [int(d) for d in distances[i]], int(SECTOR_DEG), 0, max_cm, SECTOR_DEG, 0.0, OBSTACLE_FRAME
                ).pack(mav)
            if out:
                try:
                    self._feed.sendto(bytes(out), (c.feed_host, c.feed_port(i)))
                except OSError:
                    pass  # nobody listens (yet): a feed is fire and forget


def flight_states(swarm: CrazyflieSwarm) -> Sequence[str]:
    """What each vehicle flies now (``Firmware.setpoint_kind``), for logs and tests."""
    return [fw.setpoint_kind for fw in swarm.firmware]
