"""The Crazyflie backend: a :class:`~swarmctl.link.base.Link` that flies a Crazyflie through cflib.

swarmctl's flight sequence (:mod:`swarmctl.runtime.flight`) speaks MAVLink to a PX4-like vehicle.
:class:`CrazyflieLink` translates: it presents one Crazyflie (a cflib URI, ``radio://0/80/2M/E7E7E7E7E7``
or ``udp://127.0.0.1:19850`` for the emulator's Crazyflie personality) as a MAVLink vehicle, so the
sequence, its safety monitoring and the run directory work unchanged. cflib and its threads stay in
here; the flight loop only calls :meth:`~CrazyflieLink.send` and :meth:`~CrazyflieLink.drain`.

What the link *synthesises* (the Crazyflie sends no MAVLink; docs/hardware.md lists it too):

* HEARTBEAT (1 Hz and on every change): autopilot **PX4** (12) and quadrotor, because the flight
  sequence's preflight flies PX4 only; the mode (PX4 names: HOLD, TAKEOFF, OFFBOARD, LAND) and the
  armed flag are this link's own state machine, not the Crazyflie's;
* LOCAL_POSITION_NED, one per state log packet: cflib's ``stateEstimate.x/y/z/vx/vy/vz``, stamped
  with the Crazyflie's clock (the log packet's milliseconds);
* SYS_STATUS, EXTENDED_SYS_STATE (1 Hz), BATTERY_STATUS (0.5 Hz): battery from ``pm.vbat`` and
  ``pm.batteryLevel``, sensors
  healthy and the pre-arm bit from ``supervisor.info`` (not locked, not tumbled, not crashed), the
  landed state from the link's state machine and the height;
* HOME_POSITION: every vehicle's home is the same reference point (the common frame's origin);
* COMMAND_ACK for every COMMAND_LONG, STATUSTEXT for what a PX4 would say (refusals, failsafes).

What it translates (Crazyflie world frame x = north, y = -east, z = up; one frame for the swarm, as
under motion capture or LPS):

* arm: ``supervisor.send_arming_request(True)``, and from then on the emergency-stop watchdog
  (``send_emergency_stop_watchdog`` every 0.2 s, see below); disarm: the stop setpoint and a disarm;
* NAV_TAKEOFF: ``high_level_commander.takeoff`` to the altitude above home at 0.5 m/s; NAV_LAND (or
  LAND mode): ``send_notify_setpoint_stop`` then ``high_level_commander.land``; after touchdown the
  stop setpoint, and the link disarms;
* SET_POSITION_TARGET_LOCAL_NED: a position (hold) becomes ``send_position_setpoint``; a horizontal
  velocity with a z position (the formation, Offboard only) becomes ``send_velocity_world_setpoint``
  with vz from a proportional altitude loop (1.5 1/s, at most 0.5 m/s) on the latest estimate;
* DO_SET_MODE: OFFBOARD (needs a setpoint stream, as PX4), HOLD (the link streams position setpoints
  of the hold point from its own thread while the ground sends none), LAND;
* SET_MESSAGE_INTERVAL and REQUEST_MESSAGE: acknowledged; the rates are the log blocks' (20 ms state).

Never left in high-level-commander flight when the link dies: the high-level commander is used for
takeoff and landing only (the hold after a takeoff is low-level setpoints at once), and from arming
on the link pings the supervisor's emergency-stop watchdog, so a Crazyflie that stops hearing
swarmctl - dead radio, crashed process, mid-takeoff - stops its motors after 1 s (and locks until it
is rebooted), whichever commander flies it; with low-level setpoints the commander watchdog would
level it after 0.5 s and stop it after 2 s anyway. A UDP link never reports a loss in cflib, so the
link counts it dead after 1 s without a state packet and stops synthesising: the flight sequence
then sees a silent vehicle.

The swarm sensors come from a local UDP feed in the project's MAVLink dialect (``feed``: a
``udpin:HOST:PORT`` the link binds; UWB_RANGE_SET/UWB_RANGE, TARGET_DETECTION, OBSTACLE_DISTANCE of
the vehicle's system id), passed through as they arrive: stamped on the Crazyflie's clock
(``feed_clock="vehicle"``, the default for ``udp://``: the emulator, or a bridge that knows that clock)
or on arrival (``"arrival"``, the default for a radio: the link maps its wall clock onto the Crazyflie's
with the log stream's offset).
"""

from __future__ import annotations

import logging
import math
import select
import socket
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from .. import mavlink as swarm_mavlink
from ..errors import ConfigError, LinkError, LinkTimeout
from . import commands as cmds
from .base import AUTOPILOT_COMPID, GROUND_COMPID, GROUND_SYSID, LinkStats, MessageSpec
from .intake import HotFrame
from .mavlink_link import MavlinkLink, open_link
from .tlog import TlogWriter, tlog_writer

_log = logging.getLogger(__name__)

CFLIB_HINT = "pip install 'swarmctl[crazyflie]' (or pip install cflib)"

FEED_OFFSET = 100
"""A ``udp://HOST:PORT`` Crazyflie's default sensor feed is ``udpin:127.0.0.1:PORT + FEED_OFFSET``
(the emulator's Crazyflie personality sends it there)."""
RADIO_FEED_BASE = 19950
"""A radio Crazyflie's default sensor feed: ``udpin:127.0.0.1:RADIO_FEED_BASE + index``."""
DEFAULT_HOME = (47.397742, 8.545594, 488.0)
"""(lat deg, lon deg, alt m) reported as every vehicle's home: the MAVLink emulator's reference point,
so the run's display frame is the same; only differences of it matter."""

MAV_TYPE_QUADROTOR = 2
MAV_AUTOPILOT_PX4 = 12
MAV_STATE_STANDBY, MAV_STATE_ACTIVE, MAV_STATE_CRITICAL = 3, 4, 5
LANDED_ON_GROUND, LANDED_IN_AIR, LANDED_TAKEOFF, LANDED_LANDING = 1, 2, 3, 4
SENSOR_GYRO, SENSOR_ACCEL, SENSOR_AHRS, SENSOR_PREARM = 0x1, 0x2, 0x200000, 0x10000000
SEVERITY_CRITICAL, SEVERITY_WARNING, SEVERITY_INFO = 2, 4, 6
RESULT_ACCEPTED, RESULT_DENIED, RESULT_UNSUPPORTED = 0, 2, 3

# supervisor.info bits (cflib's Supervisor.STATES).
SUP_CAN_BE_ARMED, SUP_IS_ARMED, SUP_IS_TUMBLED, SUP_IS_LOCKED, SUP_IS_CRASHED = 1, 2, 1 << 5, 1 << 6, 1 << 7

SYNTHESISED = frozenset({0, 1, 32, 147, 242, 245})
"""Message ids this link produces: HEARTBEAT, SYS_STATUS, LOCAL_POSITION_NED, BATTERY_STATUS,
HOME_POSITION, EXTENDED_SYS_STATE."""

_init_lock = threading.Lock()
_drivers_ready = False


class _NoCacheNotice(logging.Filter):
    """cflib logs a warning at every connect without a TOC cache directory; swarmctl uses none on purpose
    (a changed firmware must never be flown with a stale table)."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "Could not save cache" not in record.getMessage()


def require_cflib() -> Any:
    """The ``cflib`` package, its drivers initialised once per process; raises ConfigError (exit code 2)
    with the install command when it is missing."""
    global _drivers_ready
    try:
        import cflib.crtp
    except ImportError:
        raise ConfigError(
            f"Crazyflies need cflib, which is not installed: {CFLIB_HINT}", source="vehicles.profile"
        ) from None
    with _init_lock:
        if not cflib.crtp.CLASSES:  # a second init would list every driver twice
            cflib.crtp.init_drivers()
        if not _drivers_ready:
            logging.getLogger("cflib.crazyflie.toccache").addFilter(_NoCacheNotice())
            _drivers_ready = True
    return cflib


@dataclass(frozen=True)
class CrazyflieSettings:
    """How the link flies a Crazyflie (s, m, m/s unless said)."""

    takeoff_speed: float = 0.5
    """High-level takeoff climb rate: the takeoff lasts altitude / this (at least 1 s); 0.5 m/s is
    Bitcraze's examples' ``takeoff(1.0, 2.0)``."""
    land_speed: float = 0.5
    """High-level landing descent rate (the trajectory slows to zero at touchdown)."""
    state_period_ms: int = 20
    """Log period of the state estimate (the odometry; 50 Hz)."""
    status_period_ms: int = 200
    """Log period of the battery and supervisor state."""
    z_gain: float = 1.5
    """1/s: vz = z_gain * (altitude setpoint - height) for velocity setpoints."""
    max_vz: float = 0.5
    deadman: bool = True
    """Ping the emergency-stop watchdog from arming on (the motors stop 1 s after the pings do)."""
    deadman_period: float = 0.2
    link_timeout: float = 1.0
    """No state packet this long: the link counts as dead (a UDP link never reports its loss)."""
    hold_after: float = 0.3
    """In HOLD, the link streams the hold point itself once the ground sent no setpoint this long."""
    hold_period: float = 0.1
    offboard_loss: float = 1.0
    """In OFFBOARD, no setpoint this long: HOLD, with a CRITICAL STATUSTEXT (as PX4's offboard loss)."""
    ground_loss: float = 5.0
    """Airborne, no ground HEARTBEAT this long (after one was heard): the link lands the vehicle."""
    connect_timeout: float = 20.0
    feed_clock: Literal["vehicle", "arrival"] | None = None
    """How the sensor feed is stamped: on the Crazyflie's clock (``vehicle``: the emulator's personality),
    or to be stamped on arrival (``arrival``: a bridge that cannot know that clock); None: ``vehicle``
    for a ``udp://`` Crazyflie, ``arrival`` for any other."""
    home: tuple[float, float, float] = DEFAULT_HOME


def _stop_incoming(cf: Any, timeout_s: float = 1.0) -> None:
    """Stop cflib's packet-dispatch thread while packets still arrive to wake it: ``close_link`` stops it
    only after closing the driver, and then waits out its 1 s receive timeout (per link)."""
    incoming = getattr(cf, "incoming", None)
    if incoming is None or not incoming.is_alive():
        return
    incoming.stop()
    incoming.join(timeout_s)


CFLIB_SCHEMES = ("radio://", "usb://", "udp://", "tcp://", "serial://")
"""URI schemes of cflib's drivers (``radio://0/80/2M/E7E7E7E7E7``, ``udp://127.0.0.1:19850``, ...)."""


def uri_problem(uri: str) -> str | None:
    """Why ``uri`` is not a cflib URI (one line), None when it is one: for the mission's checks of a
    Crazyflie's ``vehicles.fleet[].url``."""
    if not uri.startswith(CFLIB_SCHEMES):
        return f"{uri!r} is not a cflib URI (radio://0/80/2M/E7E7E7E7E7, udp://HOST:PORT, usb://0, ...)"
    if uri.startswith(("udp://", "tcp://")):
        host, sep, port = uri.split("://", 1)[1].rpartition(":")
        if not sep or not host or not port.isdigit() or not 1 <= int(port) <= 65535:
            return f"{uri!r} must be {uri.split('://')[0]}://HOST:PORT"
    return None


def default_feed(uri: str, index: int) -> str:
    """The sensor feed a Crazyflie's link listens on unless told: ``PORT + 100`` next to a ``udp://``
    Crazyflie (the emulator's personality), ``19950 + index`` for a radio."""
    if uri.startswith("udp://"):
        port = int(uri.rsplit(":", 1)[1])
        return f"udpin:127.0.0.1:{port + FEED_OFFSET}"
    return f"udpin:127.0.0.1:{RADIO_FEED_BASE + index}"


@dataclass
class _Vehicle:
    """What the link knows of the Crazyflie (Crazyflie frame, m, m/s) and its own state machine."""

    t_us: int = -1
    pos: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    vel: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_deg: float = 0.0
    vbat: float = math.nan
    battery_pct: int = -1
    sup_bits: int | None = None
    last_state: float = -math.inf
    """Monotonic time of the last state packet."""
    clock_offset_us: float | None = None
    """min(wall µs - Crazyflie µs) over state packets (maps arrival times onto the Crazyflie's clock)."""
    mode: str = "HOLD"
    armed: bool = False
    landed: int = LANDED_ON_GROUND
    hold: tuple[float, float, float] | None = None
    takeoff_end: float = math.inf
    land_end: float = math.inf
    touchdown: float = math.inf
    last_ground_sp: float = -math.inf
    last_hold_sent: float = -math.inf
    last_gcs_heartbeat: float = -math.inf
    last_deadman: float = -math.inf
    deadman_on: bool = False
    """The emergency-stop watchdog was started (at the first arming): it is pinged until the link closes."""
    ground_lost: bool = False
    """The ground-loss failsafe acted in this silence."""
    altitude_sp: float = math.nan
    """Height (m, up) the velocity setpoints hold."""
    warned: set[str] = field(default_factory=set)


class CrazyflieLink:
    """One Crazyflie as a MAVLink vehicle (see the module docstring).

    Parameters
    ----------
    uri
        cflib's URI of the Crazyflie.
    sysid
        The MAVLink system id it appears with (and its sensor feed's source id).
    feed
        ``udpin:HOST:PORT`` of its sensor feed (None: no feed).
    tlog
        Path of a ``.tlog`` of everything synthesised, received on the feed and sent by the ground.
    wall_clock
        Unix time, s (tlog stamps).
    settings
        How it flies.
    """

    def __init__(
        self,
        uri: str,
        *,
        sysid: int,
        feed: str | None = None,
        tlog: Path | TlogWriter | None = None,
        wall_clock: Callable[[], float] = time.time,
        settings: CrazyflieSettings | None = None,
    ) -> None:
        self.cflib = require_cflib()
        self.uri = uri
        self.name = uri
        self.sysid: int | None = sysid
        self.stats = LinkStats()
        self.settings = settings or CrazyflieSettings()
        self.info: dict[str, Any] = {}
        """What the Crazyflie said at connect: protocol version, the parameters read."""
        self._wall = wall_clock
        self._lock = threading.RLock()
        self._inbox: list[Any] = []
        self._signalled = False
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        dialect = swarm_mavlink.load()
        self._mav = dialect.MAVLink(None, srcSystem=sysid, srcComponent=AUTOPILOT_COMPID)
        self._ground = dialect.MAVLink(None, srcSystem=GROUND_SYSID, srcComponent=GROUND_COMPID)
        self.tlog = tlog_writer(tlog, wall_clock)
        self._feed: MavlinkLink | None = open_link(feed, sysid=sysid) if feed is not None else None
        clock = self.settings.feed_clock or ("vehicle" if uri.startswith("udp://") else "arrival")
        self._feed_arrival = clock == "arrival"
        self._v = _Vehicle()
        self.failsafe: dict[str, Any] = {
            "offboard_loss": self.settings.offboard_loss,
            "offboard_action": "hold",
            "ground_loss": self.settings.ground_loss,
            "ground_action": "land",
        }
        """The link's own failsafes (the profile's ``failsafe`` section sets them through PARAM_SET)."""
        self._params: dict[str, tuple[float, int]] = {}
        self._cf: Any = None
        self._dead = threading.Event()
        """cflib reported the link lost (radio): nothing more will come."""
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._closed = False

    # ------------------------------------------------------------------ connect

    def open(self) -> None:
        """Connect (TOC download, parameter values), enable the high-level commander, start the log
        blocks and the link's threads; raises LinkTimeout or LinkError."""
        from cflib.crazyflie import Crazyflie
        from cflib.crazyflie.log import LogConfig

        s = self.settings
        cf = Crazyflie(rw_cache=None)
        connected, params_ready = threading.Event(), threading.Event()
        failure: list[str] = []

        def on_failed(uri: str, msg: str) -> None:
            failure.append(str(msg).splitlines()[0] if msg else "connection failed")
            connected.set()

        cf.connected.add_callback(lambda uri: connected.set())
        cf.connection_failed.add_callback(on_failed)
        cf.fully_connected.add_callback(lambda uri: params_ready.set())
        cf.connection_lost.add_callback(self._on_lost)
        self._cf = cf
        cf.open_link(self.uri)
        deadline = time.monotonic() + s.connect_timeout
        if not connected.wait(s.connect_timeout) or failure:
            self._cf = None
            cf.close_link()
            if failure:
                raise LinkError(f"{self.uri}: cannot connect: {failure[0]}")
            raise LinkTimeout(f"{self.uri}: no answer within {s.connect_timeout:g} s (is the Crazyflie on?)")
        if not params_ready.wait(max(0.0, deadline - time.monotonic())):
            self.close()
            raise LinkTimeout(f"{self.uri}: the parameter values did not arrive within {s.connect_timeout:g} s")
        self.info["protocol_version"] = cf.platform.get_protocol_version()
        self.info["params"] = {f"{g}.{n}": v for g, names in cf.param.values.items() for n, v in names.items()}
        try:
            self._set_param("commander.enHighLevel", 1, deadline)
            state = LogConfig("swarmctl-state", s.state_period_ms)
            for var in ("x", "y", "z", "vx", "vy", "vz"):
                state.add_variable(f"stateEstimate.{var}", "float")
            status = LogConfig("swarmctl-status", s.status_period_ms)
            status.add_variable("pm.vbat", "float")
            status.add_variable("pm.batteryLevel", "uint8_t")
            status.add_variable("stateEstimate.yaw", "float")
            if cf.log.toc.get_element_by_complete_name("supervisor.info") is not None:
                status.add_variable("supervisor.info", "uint16_t")  # firmware of 2023 and later
            for block, cb in ((state, self._on_state), (status, self._on_status)):
                cf.log.add_config(block)
                block.data_received_cb.add_callback(cb)
                block.start()
        except (KeyError, AttributeError) as exc:
            self.close()
            raise LinkError(
                f"{self.uri}: the Crazyflie lacks a log variable or parameter swarmctl needs: {exc}"
            ) from None
        while self._v.t_us < 0 or self._v.battery_pct < 0:
            if time.monotonic() > deadline:
                self.close()
                raise LinkTimeout(f"{self.uri}: no state estimate in the log within {s.connect_timeout:g} s")
            time.sleep(0.01)
        for target, name in ((self._worker, "crazyflie-link"), (self._feed_reader, "crazyflie-feed")):
            if target == self._feed_reader and self._feed is None:
                continue
            thread = threading.Thread(target=target, name=f"{name}-{self.sysid}", daemon=True)
            thread.start()
            self._threads.append(thread)

    def _set_param(self, name: str, value: int, deadline: float) -> None:
        cf = self._cf
        cf.param.set_value(name, str(value))
        group, key = name.split(".")
        while float(cf.param.values.get(group, {}).get(key, "nan")) != value:
            if time.monotonic() > deadline:
                raise LinkTimeout(f"{self.uri}: could not set {name} = {value}")
            time.sleep(0.01)

    def _on_lost(self, uri: str, msg: str) -> None:
        _log.warning("%s: link lost: %s", self.uri, str(msg).splitlines()[0] if msg else "")
        self._dead.set()

    # ------------------------------------------------------------------ what arrives (cflib's threads)

    def _push(self, msgs: Sequence[Any], packed: bool = False) -> None:
        """Hand messages to :meth:`drain` (and the tlog); ``packed``: they came packed off the feed."""
        with self._lock:
            bufs = []
            for msg in msgs:
                buf = msg.get_msgbuf() if packed else msg.pack(self._mav)
                bufs.append(bytes(buf))
            self._inbox.extend(msgs)
            self.stats.packets_in += len(bufs)
            self.stats.bytes_in += sum(map(len, bufs))
            if self.tlog is not None and bufs:
                self.tlog.write_many(bufs)
            if not self._signalled:
                self._signalled = True
                try:
                    self._wake_w.send(b"\0")
                except OSError:
                    pass

    def _on_state(self, timestamp_ms: int, data: dict[str, float], _cfg: Any) -> None:
        v = self._v
        now = time.monotonic()
        with self._lock:
            t_ms = int(timestamp_ms)
            if v.t_us >= 0:
                last_ms = v.t_us // 1000
                # The log stamp is 24-bit milliseconds: unwrap it (it wraps every 4.7 hours).
                t_ms += (last_ms >> 24) << 24
                if t_ms < last_ms - (1 << 23):
                    t_ms += 1 << 24
            v.t_us = t_ms * 1000
            v.pos = (data["stateEstimate.x"], data["stateEstimate.y"], data["stateEstimate.z"])
            v.vel = (data["stateEstimate.vx"], data["stateEstimate.vy"], data["stateEstimate.vz"])
            v.last_state = now
            offset = self._wall() * 1e6 - v.t_us
            if v.clock_offset_us is None or offset < v.clock_offset_us:
                v.clock_offset_us = offset
            x, y, z = v.pos
            vx, vy, vz = v.vel
            msg = self._mav.local_position_ned_encode(t_ms & 0xFFFFFFFF, x, -y, -z, vx, -vy, -vz)
            self._push([msg])

    def _on_status(self, _timestamp_ms: int, data: dict[str, float], _cfg: Any) -> None:
        v = self._v
        with self._lock:
            v.vbat = float(data["pm.vbat"])
            v.battery_pct = int(data["pm.batteryLevel"])
            v.yaw_deg = float(data["stateEstimate.yaw"])
            bits = data.get("supervisor.info")
            if bits is not None:
                was = v.sup_bits
                v.sup_bits = int(bits)
                if v.sup_bits & SUP_IS_LOCKED and not (was or 0) & SUP_IS_LOCKED:
                    self._text("Crazyflie locked (emergency stop): reboot it", SEVERITY_CRITICAL)
                    self._disarmed("motors stopped by the Crazyflie")

    def _feed_reader(self) -> None:
        feed = self._feed
        assert feed is not None
        fd = feed.fileno()
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([fd], [], [], 0.2)
            except (OSError, ValueError):
                return  # closed under us
            if not ready:
                continue
            try:
                msgs = feed.drain()
            except OSError:
                return
            if not msgs:
                continue
            if self._feed_arrival:
                self._restamp(msgs)
            self._push(msgs, packed=True)

    def _restamp(self, msgs: Sequence[Any]) -> None:
        offset = self._v.clock_offset_us
        if offset is None:
            return
        t_us = int(self._wall() * 1e6 - offset)
        for msg in msgs:
            if isinstance(msg, HotFrame):
                if msg.has("time_usec"):
                    msg.set("time_usec", t_us)
            elif hasattr(msg, "time_usec"):
                msg.time_usec = t_us

    # ------------------------------------------------------------------ synthesised messages

    def _alive(self, now: float) -> bool:
        return not self._dead.is_set() and now - self._v.last_state <= self.settings.link_timeout

    def _heartbeat(self) -> Any:
        v = self._v
        main, sub = cmds.PX4_MODES[v.mode]
        base = cmds.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (cmds.MAV_MODE_FLAG_SAFETY_ARMED if v.armed else 0)
        locked = v.sup_bits is not None and v.sup_bits & SUP_IS_LOCKED
        status = MAV_STATE_CRITICAL if locked else MAV_STATE_ACTIVE if v.armed else MAV_STATE_STANDBY
        return self._mav.heartbeat_encode(MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4, base, main << 16 | sub << 24, status)

    def _status_messages(self) -> list[Any]:
        v = self._v
        bits = v.sup_bits
        healthy = bits is None or not bits & (SUP_IS_LOCKED | SUP_IS_TUMBLED | SUP_IS_CRASHED)
        armable = healthy and (bits is None or bool(bits & (SUP_CAN_BE_ARMED | SUP_IS_ARMED)))
        present = SENSOR_GYRO | SENSOR_ACCEL | SENSOR_AHRS | SENSOR_PREARM
        health = (SENSOR_GYRO | SENSOR_ACCEL | SENSOR_AHRS if healthy else 0) | (SENSOR_PREARM if armable else 0)
        mv = int(round(v.vbat * 1000.0)) if math.isfinite(v.vbat) else 0xFFFF
        return [
            self._mav.sys_status_encode(present, present, health, 0, mv, -1, v.battery_pct, 0, 0, 0, 0, 0, 0),
            self._mav.extended_sys_state_encode(0, v.landed),
        ]

    def _battery(self) -> Any:
        v = self._v
        mv = int(round(v.vbat * 1000.0)) if math.isfinite(v.vbat) else 0xFFFF
        cells = [mv] + [0xFFFF] * 9  # one LiPo cell
        return self._mav.battery_status_encode(0, 0, 0, 0x7FFF, cells, -1, -1, -1, v.battery_pct)

    def _home(self) -> Any:
        lat, lon, alt = self.settings.home
        return self._mav.home_position_encode(
            int(round(lat * 1e7)),
            int(round(lon * 1e7)),
            int(round(alt * 1000.0)),
            0.0,
            0.0,
            0.0,
            [1.0, 0.0, 0.0, 0.0],
            0.0,
            0.0,
            0.0,
        )

    def _ack(self, command: int, result: int) -> None:
        self._push([self._mav.command_ack_encode(command, result, 0, 0, GROUND_SYSID, GROUND_COMPID)])

    def _text(self, text: str, severity: int = SEVERITY_INFO) -> None:
        self._push([self._mav.statustext_encode(severity, text.encode("ascii", "replace")[:50].ljust(50, b"\0"))])

    def _changed(self) -> None:
        self._push([self._heartbeat(), *self._status_messages()])

    # ------------------------------------------------------------------ the state machine (link thread)

    def _worker(self) -> None:
        next_hb = next_status = next_home = 0.0
        was_alive = True
        while not self._stop.wait(0.02):
            now = time.monotonic()
            with self._lock:
                alive = self._alive(now)
                if alive != was_alive:
                    _log.warning("%s: %s", self.uri, "link back" if alive else "link silent: no state estimate")
                    was_alive = alive
                if not alive:
                    continue  # a silent vehicle stays silent: the flight sequence must see it
                try:
                    self._tick(now)
                except Exception:  # a failing cflib call must not end the thread that keeps the vehicle safe
                    _log.exception("%s: link thread", self.uri)
                if now >= next_hb:
                    next_hb = now + 1.0
                    self._push([self._heartbeat()])
                if now >= next_status:
                    next_status = now + 1.0
                    self._push(self._status_messages())
                if now >= next_home:
                    next_home = now + 2.0
                    self._push([self._home(), self._battery()])

    def _tick(self, now: float) -> None:
        v, s, cf = self._v, self.settings, self._cf
        height = v.pos[2]
        if v.deadman_on and now - v.last_deadman >= s.deadman_period:
            cf.supervisor.send_emergency_stop_watchdog()
            v.last_deadman = now
        if v.mode == "TAKEOFF":
            if v.landed == LANDED_TAKEOFF and height > 0.1:
                v.landed = LANDED_IN_AIR
                self._changed()
            if now >= v.takeoff_end:
                v.mode = "HOLD"  # the hold point is the takeoff's goal: low-level setpoints take over at once
                v.last_hold_sent = -math.inf
                self._changed()
        elif v.mode == "OFFBOARD" and now - v.last_ground_sp > self.failsafe["offboard_loss"]:
            if self.failsafe["offboard_action"] == "land":
                self._text("Failsafe: offboard setpoints lost, landing", SEVERITY_CRITICAL)
                self._land(now)
            else:
                self._hold_here()
                self._text("Failsafe: offboard setpoints lost, holding", SEVERITY_CRITICAL)
        elif v.mode == "LAND":
            settled = height < 0.05 and abs(v.vel[2]) < 0.15
            if v.landed == LANDED_LANDING and (settled or (now > v.land_end + 1.0 and height < 0.15)):
                cf.commander.send_stop_setpoint()
                v.landed, v.touchdown = LANDED_ON_GROUND, now
                self._text("Landing detected")
                self._changed()
            elif v.landed == LANDED_ON_GROUND and v.armed and now - v.touchdown >= 0.5:
                self._disarmed("Disarmed by landing")
        if v.mode == "HOLD" and v.armed and v.hold is not None and v.landed == LANDED_IN_AIR:
            quiet = now - v.last_ground_sp > s.hold_after
            if quiet and now - v.last_hold_sent >= s.hold_period:
                x, y, z = v.hold
                cf.commander.send_position_setpoint(x, y, z, v.yaw_deg)
                v.last_hold_sent = now
        action = self.failsafe["ground_action"]
        lost = v.last_gcs_heartbeat > -math.inf and now - v.last_gcs_heartbeat > self.failsafe["ground_loss"]
        if lost and not v.ground_lost and action != "disabled" and v.armed and v.landed != LANDED_ON_GROUND:
            v.ground_lost = True  # once per silence: a new ground HEARTBEAT re-arms it
            if action == "hold":
                self._text("Failsafe: ground station lost, holding", SEVERITY_CRITICAL)
                if v.mode not in ("HOLD", "LAND"):
                    self._hold_here()
            elif v.mode != "LAND":
                self._text("Failsafe: ground station lost, landing", SEVERITY_CRITICAL)
                self._land(now)

    def _hold_here(self) -> None:
        v = self._v
        z = v.altitude_sp if math.isfinite(v.altitude_sp) else v.pos[2]
        v.hold = (v.pos[0], v.pos[1], z)
        v.mode = "HOLD"
        v.last_hold_sent = -math.inf
        self._changed()

    def _disarmed(self, why: str) -> None:
        v = self._v
        if not v.armed:
            return
        v.armed, v.mode, v.hold = False, "HOLD", None
        v.takeoff_end = v.land_end = math.inf
        if self._alive(time.monotonic()):
            self._cf.supervisor.send_arming_request(False)
        self._text(why)
        self._changed()

    def _land(self, now: float) -> None:
        v, cf = self._v, self._cf
        height = max(0.0, v.pos[2])
        duration = max(1.0, height / self.settings.land_speed)
        cf.commander.send_notify_setpoint_stop(100)  # the high-level commander may take over at once
        cf.high_level_commander.land(0.0, duration, yaw=None)
        v.mode, v.landed, v.land_end, v.hold = "LAND", LANDED_LANDING, now + duration, None
        self._changed()

    # ------------------------------------------------------------------ what the ground sends

    def send(self, specs: Sequence[MessageSpec]) -> None:
        now = time.monotonic()
        with self._lock:
            if self.tlog is not None:
                bufs = [self._encode_ground(name, fields) for name, fields in specs]
                self.tlog.write_many([b for b in bufs if b])
            self.stats.packets_out += len(specs)
            if self._cf is None or not self._alive(now):
                return  # a dead radio carries nothing
            for name, fields in specs:
                try:
                    if name == "HEARTBEAT":
                        self._v.last_gcs_heartbeat, self._v.ground_lost = now, False
                    elif name == "COMMAND_LONG":
                        self._command(fields, now)
                    elif name == "SET_POSITION_TARGET_LOCAL_NED":
                        self._setpoint(fields, now)
                    elif name == "PARAM_SET":
                        self._param_set(fields)
                    # The lockstep acks have no Crazyflie meaning: dropped.
                except Exception:
                    _log.exception("%s: cannot translate %s", self.uri, name)

    def _encode_ground(self, name: str, fields: dict[str, Any]) -> bytes:
        try:
            return bytes(getattr(self._ground, name.lower() + "_encode")(**fields).pack(self._ground))
        except Exception:
            return b""

    def _command(self, f: dict[str, Any], now: float) -> None:
        v, cf = self._v, self._cf
        command = int(f["command"])
        p = [f[f"param{k}"] for k in range(1, 8)]
        if command == cmds.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] >= 0.5:
                bits = v.sup_bits or 0
                if bits & SUP_IS_LOCKED:
                    self._text("Arming denied: the Crazyflie is locked, reboot it", SEVERITY_CRITICAL)
                    return self._ack(command, RESULT_DENIED)
                if v.landed != LANDED_ON_GROUND and not v.armed:
                    self._text("Arming denied: not on the ground", SEVERITY_CRITICAL)
                    return self._ack(command, RESULT_DENIED)
                cf.supervisor.send_arming_request(True)
                v.armed = True
                v.deadman_on = v.deadman_on or self.settings.deadman
                self._ack(command, RESULT_ACCEPTED)
                return self._changed()
            forced = int(p[1]) == cmds.FORCE_ARM_MAGIC
            if v.landed != LANDED_ON_GROUND and not forced:
                self._text("Disarming denied: in the air", SEVERITY_CRITICAL)
                return self._ack(command, RESULT_DENIED)
            cf.commander.send_stop_setpoint()
            self._ack(command, RESULT_ACCEPTED)
            return self._disarmed("Disarmed by command")
        if command == cmds.MAV_CMD_NAV_TAKEOFF:
            if not v.armed or v.landed != LANDED_ON_GROUND:
                self._text(
                    "Takeoff denied: " + ("not armed" if not v.armed else "not on the ground"), SEVERITY_CRITICAL
                )
                return self._ack(command, RESULT_DENIED)
            altitude = p[6] - self.settings.home[2] if math.isfinite(p[6]) else 1.0
            duration = max(1.0, (altitude - max(0.0, v.pos[2])) / self.settings.takeoff_speed)
            cf.high_level_commander.takeoff(altitude, duration, yaw=None)
            v.mode, v.landed, v.takeoff_end = "TAKEOFF", LANDED_TAKEOFF, now + duration
            v.hold, v.altitude_sp = (v.pos[0], v.pos[1], altitude), altitude
            self._ack(command, RESULT_ACCEPTED)
            return self._changed()
        if command == cmds.MAV_CMD_NAV_LAND:
            if v.landed == LANDED_ON_GROUND or v.mode == "LAND":
                return self._ack(command, RESULT_ACCEPTED)
            self._ack(command, RESULT_ACCEPTED)
            return self._land(now)
        if command == cmds.MAV_CMD_DO_SET_MODE:
            return self._ack(command, self._set_mode(int(p[1]), int(p[2]), now))
        if command == cmds.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id, interval = int(p[0]), p[1]
            off = interval < 0
            return self._ack(command, RESULT_ACCEPTED if off or msg_id in SYNTHESISED else RESULT_UNSUPPORTED)
        if command == cmds.MAV_CMD_REQUEST_MESSAGE:
            msg_id = int(p[0])
            if msg_id not in SYNTHESISED:
                return self._ack(command, RESULT_UNSUPPORTED)
            self._ack(command, RESULT_ACCEPTED)
            if msg_id in (242, 147):
                return self._push([self._home() if msg_id == 242 else self._battery()])
            return self._changed()
        self._ack(command, RESULT_UNSUPPORTED)

    def _set_mode(self, main: int, sub: int, now: float) -> int:
        v = self._v
        name = cmds.px4_mode_name(main << 16 | sub << 24)
        airborne = v.armed and v.landed == LANDED_IN_AIR
        if name == "OFFBOARD":
            if not airborne or now - v.last_ground_sp > 0.5:
                self._text(
                    "Offboard denied: " + ("not flying" if not airborne else "no setpoint stream"), SEVERITY_CRITICAL
                )
                return RESULT_DENIED
            v.mode = "OFFBOARD"
        elif name == "HOLD":
            if airborne and v.mode != "HOLD":
                self._hold_here()
        elif name == "LAND":
            if v.landed != LANDED_ON_GROUND and v.mode != "LAND":
                self._land(now)
        else:
            self._text(f"Crazyflie: no {name} mode", SEVERITY_WARNING)
            return RESULT_DENIED
        self._changed()
        return RESULT_ACCEPTED

    def _param_set(self, f: dict[str, Any]) -> None:
        """The PX4 failsafe parameters the flight sets from the profile's ``failsafe`` section configure
        the link's own failsafes (COM_OF_LOSS_T, COM_OBL_RC_ACT: offboard loss; COM_DL_LOSS_T, NAV_DLL_ACT:
        ground loss; a return becomes a landing); the others are echoed and not applied. Answered with
        the PARAM_VALUE PX4 would send."""
        raw = f["param_id"]
        name = (raw.decode("ascii", "replace") if isinstance(raw, bytes) else str(raw)).rstrip("\0")
        wire, kind = float(f["param_value"]), int(f["param_type"])
        value = cmds.param_from_wire(wire, kind)
        if name == "COM_OF_LOSS_T":
            self.failsafe["offboard_loss"] = value
        elif name == "COM_OBL_RC_ACT":
            self.failsafe["offboard_action"] = "hold" if int(value) == 5 else "land"
        elif name == "COM_DL_LOSS_T":
            self.failsafe["ground_loss"] = value
        elif name == "NAV_DLL_ACT":
            self.failsafe["ground_action"] = {0: "disabled", 1: "hold"}.get(int(value), "land")
        self._params[name] = (wire, kind)
        msg = self._mav.param_value_encode(
            name.encode("ascii")[:16], wire, kind, len(self._params), len(self._params) - 1
        )
        self._push([msg])

    def _setpoint(self, f: dict[str, Any], now: float) -> None:
        v, cf, s = self._v, self._cf, self.settings
        if not v.armed or v.mode == "LAND" or v.landed == LANDED_ON_GROUND:
            return  # nothing flies on the ground or while landing
        mask = int(f["type_mask"])
        pos_given = not mask & 0b111
        vel_given = not mask & 0b11000
        if mask & 0b111000000 != 0b111000000:
            if "acceleration" not in v.warned:
                v.warned.add("acceleration")
                self._text("Crazyflie: acceleration setpoints unsupported", SEVERITY_WARNING)
            return
        if pos_given and mask & 0b111000 == 0b111000:
            # A hold: also cuts a high-level takeoff short, which is how it ends soonest.
            x, y, z = float(f["x"]), -float(f["y"]), -float(f["z"])
            cf.commander.send_position_setpoint(x, y, z, v.yaw_deg)
            v.altitude_sp, v.hold, v.last_ground_sp = z, (x, y, z), now
            if v.mode == "TAKEOFF":
                v.mode = "HOLD"
                self._changed()
            return
        if vel_given and v.mode == "OFFBOARD" and not mask & 0b100:
            target = -float(f["z"])
            vz = max(-s.max_vz, min(s.max_vz, s.z_gain * (target - v.pos[2])))
            cf.commander.send_velocity_world_setpoint(float(f["vx"]), -float(f["vy"]), vz, 0.0)
            v.altitude_sp, v.last_ground_sp = target, now

    # ------------------------------------------------------------------ the Link protocol

    def drain(self) -> list[Any]:
        try:
            while self._wake_r.recv(4096):
                pass
        except (BlockingIOError, InterruptedError, OSError):
            pass
        with self._lock:
            out, self._inbox = self._inbox, []
            self._signalled = False
        return out

    def fileno(self) -> int | None:
        return self._wake_r.fileno()

    def flush(self) -> None:
        with self._lock:
            if self.tlog is not None:
                self.tlog.flush()

    def close(self) -> None:
        """Land a vehicle still in the air (the high-level commander, the dead-man pings continuing
        meanwhile), stop its motors, then close cflib's link, the feed and the tlog."""
        if self._closed:
            return
        self._closed = True
        cf = self._cf
        try:
            if cf is not None and self._alive(time.monotonic()):
                self._land_before_close(cf)
        finally:
            self._stop.set()
            for thread in self._threads:
                thread.join(timeout=2.0)
            if cf is not None:
                try:
                    _stop_incoming(cf)
                    cf.close_link()  # sends a zero-thrust setpoint first: the motors stop
                except Exception:
                    _log.exception("%s: closing cflib's link", self.uri)
            self._cf = None
            if self._feed is not None:
                self._feed.close()
            with self._lock:
                if self.tlog is not None:
                    self.tlog.close()
            self._wake_r.close()
            self._wake_w.close()

    def _land_before_close(self, cf: Any) -> None:
        with self._lock:
            v = self._v
            if not v.armed or v.landed == LANDED_ON_GROUND:
                return
            _log.warning("%s: closing while in the air: landing first", self.uri)
            if v.mode != "LAND":
                self._land(time.monotonic())
            end = v.land_end + 1.5
        while time.monotonic() < end:
            with self._lock:
                if v.landed == LANDED_ON_GROUND or not v.armed or not self._alive(time.monotonic()):
                    break
            time.sleep(0.05)  # the link thread keeps pinging the watchdog and detects the touchdown
        cf.commander.send_stop_setpoint()


def fleet_targets(loaded: Any) -> list[tuple[str, int, str | None]]:
    """(cflib URI, MAVLink system id, sensor feed) of each vehicle of a mission that names its
    Crazyflies (a :class:`~swarmctl.config.loader.LoadedMission`): the ``vehicles.fleet`` URLs, or
    ``udp://127.0.0.1:base_port + i`` (the emulator's Crazyflie personality started apart); the feeds
    are the fleet's ``feed`` URLs, else :func:`default_feed`'s."""
    base = loaded.mission.vehicles.base_port
    out = []
    for i, vehicle in enumerate(loaded.fleet):
        uri = f"udp://127.0.0.1:{base + i}" if base is not None else vehicle.url
        if uri is None:
            raise ConfigError(f"vehicle {i + 1} has no url", source=str(loaded.path), key="vehicles.fleet")
        sysid = int(vehicle.sysid) if vehicle.sysid is not None else i + 1
        out.append((str(uri), sysid, vehicle.feed or default_feed(str(uri), i)))
    return out


def open_fleet(loaded: Any, run_dir: Path | None, wall_clock: Callable[[], float] = time.time) -> list[CrazyflieLink]:
    """The connected links of a mission's Crazyflies (:func:`fleet_targets`), a tlog each in ``run_dir``."""
    return open_links(fleet_targets(loaded), run_dir, wall_clock)


def make_links(
    targets: Sequence[tuple[str, int, str | None]],
    run_dir: Path | None,
    wall_clock: Callable[[], float] = time.time,
    settings: CrazyflieSettings | None = None,
) -> list[CrazyflieLink]:
    """A link per (URI, system id, feed), feeds bound, not connected yet (:func:`connect_links`); a tlog
    per vehicle in ``run_dir``. Raises ConfigError without cflib and LinkError (with the vehicle's id)
    when a feed port is taken, after closing the others."""
    require_cflib()
    links: list[CrazyflieLink] = []
    try:
        for k, (uri, sysid, feed) in enumerate(targets):
            tlog = None if run_dir is None else run_dir / f"vehicle{k + 1}.tlog"
            try:
                links.append(
                    CrazyflieLink(uri, sysid=sysid, feed=feed, tlog=tlog, wall_clock=wall_clock, settings=settings)
                )
            except LinkError as exc:
                raise LinkError(exc.reason, vehicle=k + 1) from None
    except BaseException:
        for link in links:
            link.close()
        raise
    return links


def connect_links(links: Sequence[CrazyflieLink]) -> None:
    """Connect every link at once (each downloads its TOCs); raises the first LinkError (with the
    vehicle's id) after closing every link."""

    def one(k: int) -> None:
        try:
            links[k].open()
        except LinkError as exc:
            raise type(exc)(exc.reason, vehicle=k + 1) from None

    error: BaseException | None = None
    with ThreadPoolExecutor(max_workers=max(1, len(links)), thread_name_prefix="crazyflie-connect") as pool:
        for fut in [pool.submit(one, k) for k in range(len(links))]:
            try:
                fut.result()
            except BaseException as exc:  # keep the first error; every link is closed below
                error = error or exc
    if error is not None:
        close_links(links)
        raise error


def close_links(links: Sequence[CrazyflieLink]) -> None:
    """Close every link at once: cflib's teardown waits up to 2 s per link for its receive threads."""
    if not links:
        return
    with ThreadPoolExecutor(max_workers=len(links), thread_name_prefix="crazyflie-close") as pool:
        for fut in [pool.submit(link.close) for link in links]:
            fut.result()


def open_links(
    targets: Sequence[tuple[str, int, str | None]],
    run_dir: Path | None,
    wall_clock: Callable[[], float] = time.time,
    settings: CrazyflieSettings | None = None,
) -> list[CrazyflieLink]:
    """:func:`make_links` then :func:`connect_links`: the connected links, in order."""
    links = make_links(targets, run_dir, wall_clock, settings)
    connect_links(links)
    return links
