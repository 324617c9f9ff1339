"""The flight sequence (issue 3 section 2), as generators stepped once per control tick.

Per vehicle: wait for the heartbeat and the first telemetry; configure the streams; preflight
checks (autopilot type, estimator, home, battery, armable); arm; take off to the mission altitude;
stream setpoints, then switch to Offboard. The vehicles go through each phase together: nobody arms
before every vehicle passed its checks, and the formation starts only when every vehicle hovers at
its altitude in Offboard. After the formation (or on any error, a failsafe or Ctrl-C) every vehicle
lands and the sequence waits for the disarms.

Nothing here does I/O or reads a clock of its own: the runner (:mod:`.fly`) drains the links into
the telemetry, calls ``next()`` on :meth:`Flight.run` once per tick, and sends what the vehicles'
outboxes hold. Wall-clock timeouts (commands, link loss) use the injected clock; phase timeouts use
the flight clock (the emulator's time in lockstep, so a slow machine never times out a takeoff).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Generator, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

from ..errors import CommandRejected, FlightAborted, LinkTimeout, PreflightError, SwarmctlError
from ..link import commands as cmds
from ..link import setpoints as sp
from ..link.base import Link, MessageSpec, VehicleAddress
from ..link.telemetry import VehicleTelemetry
from .clock import Clock

Tick = Generator[None, None, Any]
"""A phase: yields once per control tick until it is done (its return value is the result)."""

MAV_AUTOPILOT_PX4 = 12
MULTICOPTER_TYPES = frozenset({2, 3, 4, 13, 14, 15})
"""MAV_TYPE quadrotor, coaxial, helicopter, hexa-, octo-, tricopter."""
SENSOR_GYRO, SENSOR_ACCEL = 0x1, 0x2
SENSOR_AHRS = 0x200000
SENSOR_PREARM_CHECK = 0x10000000
MSG_HOME_POSITION = 242


@dataclass(frozen=True, slots=True, kw_only=True)
class FlightConfig:
    """Timeouts (s) and thresholds of the sequence."""

    connect_timeout_s: float = 30.0
    """Wall: first HEARTBEAT and position of every vehicle."""
    link_timeout_s: float = 5.0
    """Wall: silence after which a vehicle counts as lost."""
    command_timeout_s: float = 0.5
    """Wall: wait for a COMMAND_ACK before resending (MAVSDK's 0.5 s)."""
    command_retries: int = 3
    home_timeout_s: float = 5.0
    """Flight clock: HOME_POSITION after the request."""
    takeoff_speed_m_s: float = 0.5
    """Slowest climb rate expected; the takeoff timeout is 20 s + altitude / this."""
    land_speed_m_s: float = 0.3
    """Slowest descent expected; the landing timeout is 30 s + altitude / this."""
    altitude_tolerance_m: float = 0.3
    """|z + altitude| below which the takeoff is done (and |vz| below ``settled_speed_m_s``)."""
    settled_speed_m_s: float = 0.3
    offboard_stream_s: float = 0.5
    """Flight clock: setpoints streamed before switching to Offboard (PX4 wants a live stream)."""
    disarm_wait_s: float = 5.0
    """Flight clock: after touchdown, wait this long for the auto-disarm before commanding it."""
    min_battery_pct: int = 30
    """Preflight: refuse to arm below this charge (when the vehicle reports it)."""
    streams_hz: tuple[tuple[int, float], ...] = ()
    """(message id, rate Hz; 0 = off) to request with SET_MESSAGE_INTERVAL before the preflight."""


def stream_plan(position_hz: float) -> tuple[tuple[int, float], ...]:
    """Rates for a flight: positions at ``position_hz``, the few states the sequence reads slowly, and
    the telemetry nobody reads off (it costs both sides time, and lockstep runs as fast as they are)."""
    return (
        (32, position_hz),  # LOCAL_POSITION_NED: the odometry delta source
        (331, 0.0),  # ODOMETRY (same content, heavier)
        (33, 0.0),
        (30, 0.0),
        (31, 0.0),
        (141, 0.0),
        (24, 0.0),
        (74, 0.0),
        (85, 0.0),
        (2, 0.0),
        (49, 0.0),
        (1, 1.0),  # SYS_STATUS: preflight health and battery
        (245, 1.0),  # EXTENDED_SYS_STATE: landed state
        (147, 0.5),  # BATTERY_STATUS
        # Asked for at their usual rates, so that every vehicle sends them at the same instants
        # (fewer, larger batches for the emulator; harmless for PX4).
        (0, 1.0),  # HEARTBEAT
        (242, 0.5),  # HOME_POSITION
    )


class StopFlag(Protocol):
    """Set by the runner on Ctrl-C; the sequence then lands everyone."""

    def is_set(self) -> bool: ...


class FormationDriver(Protocol):
    """The runner's side of the formation: measurement intake, agents, setpoints."""

    steps: int

    def start(self) -> None:
        """Called at the tick of step 0 (every vehicle in Offboard)."""
        ...

    def step(self, k: int) -> None:
        """Run mission step ``k``: append each vehicle's setpoint to its outbox."""
        ...


class VehicleIO:
    """One vehicle for the sequence: its link, telemetry, outbox and flight plan.

    ``index`` is 0-based, ``vid`` = index + 1 the mission's vehicle id; ``altitude_m`` the flight
    altitude above home.
    """

    def __init__(self, index: int, link: Link, telemetry: VehicleTelemetry, altitude_m: float) -> None:
        self.index = index
        self.vid = index + 1
        self.link = link
        self.tel = telemetry
        self.altitude_m = float(altitude_m)
        self.outbox: list[MessageSpec] = []
        self.hold: tuple[float, float, float] | None = None
        """Local NED position streamed as a setpoint every tick (before Offboard, while others catch up)."""
        self.offboard_wall = math.inf
        """Wall time of the accepted Offboard switch (later heartbeats must show OFFBOARD)."""
        self.texts_seen = 0
        """STATUSTEXTs already checked for failsafe reports."""

    @property
    def address(self) -> VehicleAddress:
        if self.link.sysid is None:
            raise LinkTimeout("no autopilot heard yet", vehicle=self.vid)
        return VehicleAddress(self.link.sysid)

    @property
    def z_down_m(self) -> float:
        """The altitude setpoint, NED z from home."""
        return -self.altitude_m

    def boot_ms(self) -> int:
        """The vehicle's clock (from its last position), for setpoint stamps."""
        last = self.tel.positions[-1] if self.tel.positions else None
        return 0 if last is None else last.t_us // 1000


@dataclass
class Flight:
    """The sequence of every vehicle; :meth:`run` yields once per tick.

    Parameters
    ----------
    vehicles
        One :class:`VehicleIO` per vehicle, in id order.
    clock
        Wall clock (command and link timeouts).
    flight_time
        The flight clock, s (the emulator's time in lockstep, wall time in real time).
    formation
        The runner's formation step.
    stop
        Set on Ctrl-C.
    cfg
        Timeouts and thresholds.
    """

    vehicles: Sequence[VehicleIO]
    clock: Clock
    flight_time: Callable[[], float]
    formation: FormationDriver
    stop: StopFlag
    cfg: FlightConfig = field(default_factory=FlightConfig)
    events: list[dict[str, Any]] = field(default_factory=list)
    on_event: Callable[[dict[str, Any]], None] | None = None
    """Called with every event as it happens (the runner appends it to events.jsonl at once)."""
    phase: str = "connect"
    error: SwarmctlError | None = None
    formation_step: int = -1
    """Last mission step run (-1: none)."""

    def __post_init__(self) -> None:
        self._wall0 = self.clock.now()

    # ------------------------------------------------------------------ events

    def event(self, name: str, vehicle: VehicleIO | None = None, **extra: Any) -> None:
        """Record an event at the current flight time (``t``, s) and wall time since start (``wall_s``)."""
        ev: dict[str, Any] = {
            "t": round(self.flight_time(), 6),
            "wall_s": round(self.clock.now() - self._wall0, 6),
            "kind": extra.pop("kind", "info"),
            "event": name,
        }
        if vehicle is not None:
            ev["vehicle"] = vehicle.vid
        ev.update(extra)
        self.events.append(ev)
        if self.on_event is not None:
            self.on_event(ev)

    # ------------------------------------------------------------------ the whole flight

    def run(self) -> Tick:
        """The flight: every phase, the formation, then the landing (also after an error)."""
        try:
            yield from self._together("connect", self._connect)
            yield from self._together("configure", self._configure)
            yield from self._together("preflight", self._preflight)
            yield from self._together("arm", self._arm)
            yield from self._together("takeoff", self._takeoff)
            yield from self._together("offboard", self._offboard)
            yield from self._formation()
        except SwarmctlError as exc:
            self.error = exc
            self.event(
                "error" if not isinstance(exc, FlightAborted) else "abort",
                kind="error",
                message=str(exc),
                vehicle_id=getattr(exc, "vehicle", None),
            )
        for v in self.vehicles:
            v.hold = None
        yield from self._together("land", self._land, stop_on_error=False)

    def _check_stop(self) -> None:
        if self.stop.is_set():
            raise FlightAborted("interrupted: landing every vehicle")

    def _keepalive(self) -> None:
        for v in self.vehicles:
            if v.hold is not None:
                v.outbox.append(sp.position_setpoint(v.hold, v.boot_ms(), v.address))

    def _together(self, phase: str, body: Callable[[VehicleIO], Tick], stop_on_error: bool = True) -> Tick:
        """Run ``body`` for every vehicle in parallel, one step each per tick, until all are done."""
        self.phase = phase
        active = {v.vid: body(v) for v in self.vehicles}
        while active:
            if stop_on_error:
                self._check_stop()
            for vid in list(active):
                try:
                    next(active[vid])
                except StopIteration:
                    del active[vid]
                except SwarmctlError as exc:
                    if stop_on_error:
                        for gen in active.values():
                            gen.close()
                        raise
                    del active[vid]
                    self.event("error", kind="error", message=str(exc), vehicle_id=vid)
                    if self.error is None:
                        self.error = exc
            self._keepalive()
            if active:
                yield

    # ------------------------------------------------------------------ commands

    def command(self, v: VehicleIO, req: cmds.CommandRequest, *, accept: tuple[int, ...] = (0,)) -> Tick:
        """Send ``req`` and wait for its COMMAND_ACK, resending every ``command_timeout_s`` (wall).

        Returns the MAV_RESULT; raises CommandRejected for a result outside ``accept`` and LinkTimeout
        when every retry went unanswered.
        """
        cfg = self.cfg
        while v.tel.take_ack(req.command) is not None:
            pass  # answers to an earlier command of this kind are not ours
        attempt = 0
        v.outbox.append(cmds.command_long(v.address, req, attempt))
        sent = self.clock.now()
        while True:
            yield
            ack = v.tel.take_ack(req.command)
            if ack is not None and ack.result != cmds.MAV_RESULT_IN_PROGRESS:
                if ack.result not in accept:
                    result = cmds.MAV_RESULT.get(ack.result, str(ack.result))
                    raise CommandRejected(
                        f"{req.name} refused: {result}{self._why(v)}",
                        vehicle=v.vid,
                        command=req.name,
                        result=result,
                    )
                return ack.result
            if self.clock.now() - sent >= cfg.command_timeout_s:
                attempt += 1
                if attempt > cfg.command_retries:
                    raise LinkTimeout(f"no COMMAND_ACK for {req.name} after {attempt} tries", vehicle=v.vid)
                v.outbox.append(cmds.command_long(v.address, req, attempt))
                sent = self.clock.now()

    @staticmethod
    def _why(v: VehicleIO) -> str:
        """The vehicle's latest warning text, which usually says why it refused."""
        for _, text in reversed(v.tel.statustexts[-5:]):
            if text.severity <= 4:
                return f" ({text.text})"
        return ""

    def _wait(self, v: VehicleIO, what: str, done: Callable[[], bool], timeout_s: float) -> Tick:
        """Yield until ``done()``; after ``timeout_s`` of flight time raise LinkTimeout("<what> within")."""
        start = self.flight_time()
        while not done():
            self._check_link(v)
            if self.flight_time() - start > timeout_s:
                raise LinkTimeout(f"{what} within {timeout_s:.3g} s", vehicle=v.vid)
            yield

    def _check_link(self, v: VehicleIO) -> None:
        if v.tel.last_wall >= 0 and self.clock.now() - v.tel.last_wall > self.cfg.link_timeout_s:
            raise LinkTimeout(f"link lost: nothing heard for {self.cfg.link_timeout_s:g} s", vehicle=v.vid)

    # ------------------------------------------------------------------ phases

    def _connect(self, v: VehicleIO) -> Tick:
        start = self.clock.now()
        while v.tel.heartbeat is None or not v.tel.positions:
            if self.clock.now() - start > self.cfg.connect_timeout_s:
                what = "no HEARTBEAT" if v.tel.heartbeat is None else "no LOCAL_POSITION_NED"
                where = getattr(v.link, "name", "its link")
                raise LinkTimeout(f"{what} within {self.cfg.connect_timeout_s:g} s on {where}", vehicle=v.vid)
            yield
        self.event("connected", v, sysid=v.link.sysid, mode=v.tel.mode)

    def _configure(self, v: VehicleIO) -> Tick:
        for msg_id, hz in self.cfg.streams_hz:
            # A stream the autopilot will not set is not fatal: the sequence works at any position rate.
            result = yield from self.command(v, cmds.set_message_interval(msg_id, hz), accept=(0, 1, 2, 3, 4))
            if result != 0 and hz > 0:
                self.event("stream_unsupported", v, kind="warning", message_id=msg_id)
        # PX4 streams HOME_POSITION too; the request only makes it come sooner (older PX4: UNSUPPORTED).
        yield from self.command(v, cmds.request_message(MSG_HOME_POSITION), accept=(0, 1, 2, 3, 4))
        asked = self.flight_time()
        while v.tel.home is None:
            self._check_link(v)
            if self.flight_time() - asked > self.cfg.home_timeout_s:
                raise PreflightError(
                    "no HOME_POSITION: the estimator has no home yet", vehicle=v.vid, check="home"
                )
            yield

    def _preflight(self, v: VehicleIO) -> Tick:
        # The statuses stream at 1 Hz: give them one period to arrive after the configuration.
        start = self.flight_time()
        while v.tel.sys_status is None or v.tel.landed_state is None:
            self._check_link(v)
            if self.flight_time() - start > 3.0:
                missing = "SYS_STATUS" if v.tel.sys_status is None else "EXTENDED_SYS_STATE"
                raise PreflightError(f"no {missing}", vehicle=v.vid, check="status")
            yield
        problems = preflight_problems(v.tel, self.cfg)
        if problems:
            check, message = problems[0]
            raise PreflightError(f"preflight check failed: {message}", vehicle=v.vid, check=check)
        battery = v.tel.battery.remaining_pct if v.tel.battery is not None else v.tel.sys_status.remaining_pct
        self.event("preflight_ok", v, battery_pct=battery)

    def _arm(self, v: VehicleIO) -> Tick:
        yield from self.command(v, cmds.arm())
        self.event("arm", v)

    def _takeoff(self, v: VehicleIO) -> Tick:
        assert v.tel.home is not None  # the preflight made sure
        yield from self.command(v, cmds.takeoff(v.tel.home.alt_amsl_m + v.altitude_m))
        self.event("takeoff", v, altitude_m=v.altitude_m)
        tol, slow = self.cfg.altitude_tolerance_m, self.cfg.settled_speed_m_s

        def reached() -> bool:
            last = v.tel.positions[-1]
            return abs(last.ned[2] - v.z_down_m) < tol and abs(last.vel[2]) < slow

        yield from self._wait(
            v, f"not at {v.altitude_m:g} m", reached, 20.0 + v.altitude_m / self.cfg.takeoff_speed_m_s
        )
        last = v.tel.positions[-1]
        v.hold = (last.ned[0], last.ned[1], v.z_down_m)
        self.event("at_altitude", v, z_m=round(last.ned[2], 3))

    def _offboard(self, v: VehicleIO) -> Tick:
        start = self.flight_time()
        while self.flight_time() - start < self.cfg.offboard_stream_s:
            yield  # the hold setpoint streams meanwhile (keepalive)
        yield from self.command(v, cmds.set_mode("OFFBOARD"))
        v.offboard_wall = self.clock.now()
        self.event("offboard", v)

    def _formation(self) -> Tick:
        self.phase = "formation"
        drive = self.formation
        for v in self.vehicles:
            v.hold = None
        self.event("formation_start", step=0)
        drive.start()
        for k in range(drive.steps):
            self._check_stop()
            for v in self.vehicles:
                self._check_link(v)
                self._check_failsafe(v)
            drive.step(k)
            self.formation_step = k
            yield
        self.event("formation_end", step=self.formation_step)

    def _check_failsafe(self, v: VehicleIO) -> None:
        texts = v.tel.statustexts
        for wall, text in texts[v.texts_seen :]:
            if wall >= v.offboard_wall and text.severity <= 2:  # CRITICAL and worse: PX4's failsafe reports
                self.event("failsafe", v, kind="warning", text=text.text, severity=text.severity)
        v.texts_seen = len(texts)
        hb = v.tel.heartbeat
        if hb is not None and v.tel.heartbeat_wall > v.offboard_wall and hb.mode != "OFFBOARD":
            self.event("failsafe", v, kind="warning", mode=hb.mode)
            raise FlightAborted(f"left Offboard (now {hb.mode}): landing every vehicle", vehicle=v.vid)

    def _land(self, v: VehicleIO) -> Tick:
        tel = v.tel
        if tel.heartbeat is None or v.link.sysid is None:
            return  # never heard: nothing to land
        if not tel.armed:
            return
        on_ground = tel.landed_state == "ON_GROUND"
        if on_ground:
            yield from self.command(v, cmds.disarm())
            self.event("disarm", v)
            yield from self._wait(v, "still armed after disarming", lambda: not tel.armed, 5.0)
            self.event("disarmed", v)
            return
        yield from self.command(v, cmds.land())
        self.event("land", v)
        yield from self._wait(
            v,
            "did not land",
            lambda: tel.landed_state == "ON_GROUND",
            30.0 + v.altitude_m / self.cfg.land_speed_m_s,
        )
        self.event("landed", v)
        touchdown = self.flight_time()
        while tel.armed:
            self._check_link(v)
            if self.flight_time() - touchdown > self.cfg.disarm_wait_s:
                # PX4 auto-disarms a couple of seconds after landing; if it did not, ask once.
                yield from self.command(v, cmds.disarm())
                self.event("disarm", v)
                yield from self._wait(v, "still armed after disarming", lambda: not tel.armed, 5.0)
                break
            yield
        self.event("disarmed", v)


def preflight_problems(tel: VehicleTelemetry, cfg: FlightConfig) -> list[tuple[str, str]]:
    """(check, reason) for every preflight check ``tel`` fails; empty when the vehicle may arm.

    Checks: PX4 autopilot and a multicopter; gyro, accelerometer and (if reported) attitude estimate
    healthy, and a local position published; home known; battery above ``cfg.min_battery_pct`` (if
    reported); on the ground, disarmed, and PX4's own pre-arm check passing.
    """
    out: list[tuple[str, str]] = []
    hb, st = tel.heartbeat, tel.sys_status
    if hb is None or st is None:
        return [("status", "no HEARTBEAT or SYS_STATUS yet")]
    if hb.autopilot != MAV_AUTOPILOT_PX4:
        out.append(
            ("autopilot", f"autopilot type {hb.autopilot}, swarmctl fly needs PX4 ({MAV_AUTOPILOT_PX4})")
        )
    if hb.vehicle_type not in MULTICOPTER_TYPES:
        out.append(("autopilot", f"vehicle type {hb.vehicle_type} is not a multicopter"))
    for bit, name in (
        (SENSOR_GYRO, "gyroscope"),
        (SENSOR_ACCEL, "accelerometer"),
        (SENSOR_AHRS, "attitude estimate"),
    ):
        if st.present & bit and not st.health & bit:
            out.append(("estimator", f"{name} unhealthy"))
    if not st.present & SENSOR_GYRO or not st.present & SENSOR_ACCEL:
        out.append(("estimator", "no gyroscope/accelerometer reported"))
    if not tel.positions:
        out.append(("estimator", "no local position estimate"))
    if tel.home is None:
        out.append(("home", "no home position"))
    battery = tel.battery.remaining_pct if tel.battery is not None else st.remaining_pct
    if 0 <= battery < cfg.min_battery_pct:
        out.append(("battery", f"battery at {battery} % (< {cfg.min_battery_pct} %)"))
    if hb.armed:
        out.append(("armable", "already armed (another controller may be flying it)"))
    if tel.landed_state not in (None, "ON_GROUND"):
        out.append(("armable", f"not on the ground ({tel.landed_state})"))
    if st.present & SENSOR_PREARM_CHECK and not st.health & SENSOR_PREARM_CHECK:
        out.append(("armable", f"PX4 pre-arm check failing (mode {hb.mode})"))
    return out
