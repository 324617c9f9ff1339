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

from ..errors import CommandRejected, EmergencyStop, FlightAborted, LinkTimeout, PreflightError, SwarmctlError
from ..link import commands as cmds
from ..link import setpoints as sp
from ..link.autopilot import PX4, Autopilot
from ..link.base import Link, MessageSpec, VehicleAddress
from ..link.mavsdk_backend import MavsdkCall, MavsdkLink, wait_call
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
MSG_HEARTBEAT = 0
SYSTEM_STATUS_CRITICAL, SYSTEM_STATUS_EMERGENCY = 5, 6
"""MAV_STATE in HEARTBEAT while a failsafe is engaged (PX4 and ArduCopter)."""
FAILSAFE_TEXT_S = 2.0
"""Wall s: a CRITICAL text this close before a mode change marks it as a failsafe's."""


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
    failsafe_params: tuple[tuple[str, int | float], ...] = ()
    """PX4 parameters set (and read back) in the configuration: the profile's ``failsafe`` section."""
    heartbeat_timeout_s: float = 1.5
    """Flight clock: a vehicle silent this long leaves the formation (mission ``safety``)."""
    telemetry_timeout_s: float = 1.0
    """Flight clock: no position this long while heartbeats arrive: the vehicle leaves and is landed."""
    rejoin: bool = True
    """A vehicle that left because its link failed comes back once it is heard again."""
    rejoin_retry_s: float = 2.0
    """Flight clock: after a failed rejoin, wait this long before the next try."""
    hard_separation_m: float | None = None
    """Two vehicles closer than this (3-D, m) stop the flight: all hold, then land."""
    estop_hold_s: float = 1.0
    """Flight clock: how long everyone holds before the landing of an emergency stop."""
    armable_timeout_s: float = 120.0
    """Flight clock: an autopilot that refuses to arm until its estimator is ready (ArduCopter: about 42 s
    after boot in SITL) is asked again every ``arm_retry_s`` for this long."""
    arm_retry_s: float = 1.0
    estimate_timeout_s: float = 90.0
    """Flight clock: an autopilot whose telemetry comes only on request (ArduPilot) has this long after the
    configuration to report a local position and a home (its EKF origin: about 20 s after boot in SITL)."""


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
        # Asked for at their usual rates, so that every vehicle sends them at the same instants (fewer, larger
        # batches for the emulator). PX4 answers FAILED for HEARTBEAT and keeps its own phase; ArduCopter takes it.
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

    def step(self, k: int, active: Sequence[bool]) -> None:
        """Run mission step ``k`` with the vehicles in the formation (``active``, one per vehicle):
        append each active vehicle's setpoint to its outbox."""
        ...

    def health(self, i: int) -> str | None:
        """Why vehicle ``i``'s estimator cannot be trusted (non-finite, covariance unbounded); None: sane."""
        ...

    def closest(self) -> tuple[float, int, int] | None:
        """(distance m, i, j) of the two closest active vehicles by their own position reports; None: < 2."""
        ...

    def stopped(self, k: int) -> frozenset[int]:
        """Vehicles whose controller is stopped at step ``k`` (a ``controller_stopped`` fault)."""
        ...

    def outside_fence(self, i: int) -> bool:
        """Vehicle ``i`` is outside the mission's geofence by its own position report (False: no fence)."""
        ...

    def odometry_gap(self, i: int) -> float:
        """s for which vehicle ``i``'s odometry has been missing at its epochs (0: it was there last step)."""
        ...


class VehicleIO:
    """One vehicle for the sequence: its link, telemetry, outbox and flight plan.

    ``index`` is 0-based, ``vid`` = index + 1 the mission's vehicle id; ``altitude_m`` the flight
    altitude above home; ``autopilot`` the vehicle's autopilot (:mod:`swarmctl.link.autopilot`);
    ``failsafe_params`` its own failsafe parameters (None: ``FlightConfig.failsafe_params``).
    """

    def __init__(
        self,
        index: int,
        link: Link,
        telemetry: VehicleTelemetry,
        altitude_m: float,
        autopilot: Autopilot = PX4,
        failsafe_params: tuple[tuple[str, int | float], ...] | None = None,
    ) -> None:
        self.index = index
        self.vid = index + 1
        self.link = link
        self.tel = telemetry
        self.altitude_m = float(altitude_m)
        self.autopilot = autopilot
        self.failsafe_params = failsafe_params
        self.arm_done = False
        """Its arming was accepted once (the others of a mixed swarm arm after it)."""
        self.outbox: list[MessageSpec] = []
        self.hold: tuple[float, float, float] | None = None
        """Local NED position streamed as a setpoint every tick (before Offboard, while others catch up)."""
        self.offboard_wall = math.inf
        """Wall time of the accepted switch to external control (later heartbeats must show that mode)."""
        self.texts_seen = 0
        """STATUSTEXTs already checked for failsafe reports."""
        self.critical_wall = -math.inf
        """Wall time of its latest CRITICAL (or worse) STATUSTEXT under swarmctl's control."""
        self.member = "active"
        """In the formation phase: ``active``, ``lost`` (may rejoin), ``rejoining``, ``retired`` (out for
        the rest of the flight) or ``stopped`` (its controller is not running)."""
        self.why = ""
        """Why it left the formation."""
        self.may_rejoin = False
        self.rejoin: Tick | None = None
        self.rejoin_after = -math.inf
        """Flight time before which no rejoin is tried."""
        self.muted = False
        """Nothing is sent to the vehicle (its controller is stopped); lockstep acknowledgements still go."""
        self.home_z = 0.0
        """The home's local NED z (m) when it took off (HOME_POSITION): the altitude's zero."""
        self.heard_t = math.nan
        """Flight time at which the latest HEARTBEAT was first seen."""
        self.position_t = math.nan
        """Flight time at which the latest position was first seen."""
        self._hb_wall = -1.0
        self._positions_taken = 0

    @property
    def address(self) -> VehicleAddress:
        if self.link.sysid is None:
            raise LinkTimeout("no autopilot heard yet", vehicle=self.vid)
        return VehicleAddress(self.link.sysid)

    @property
    def z_down_m(self) -> float:
        """The altitude setpoint, local NED z (m): ``altitude_m`` above the home, where the autopilot's
        takeoff goes (PX4 climbs to home + altitude AMSL; the home need not be the local origin)."""
        return self.home_z - self.altitude_m

    def notice(self, now: float) -> None:
        """Stamp what arrived since the last tick with the flight time ``now`` (s)."""
        if self.tel.heartbeat_wall != self._hb_wall:
            self._hb_wall = self.tel.heartbeat_wall
            self.heard_t = now
        taken = self.tel.positions.taken
        if taken != self._positions_taken:
            self._positions_taken = taken
            self.position_t = now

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
    barrier: Callable[[str], Tick] | None = None
    """Agents on several computers (``swarmctl agent``): ``barrier("arm")`` before arming,
    ``barrier("offboard")`` before the switch to Offboard and ``barrier("formation")`` before the formation
    return once every agent of the swarm is there."""

    def __post_init__(self) -> None:
        self._wall0 = self.clock.now()
        self._landing: str | None = None

    def request_landing(self, reason: str) -> None:
        """Land every vehicle at the next tick, as on Ctrl-C but with ``reason`` as the flight's error (a
        failed output under ``safety.on_output_failure: land``)."""
        if self._landing is None:
            self._landing = reason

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
            yield from self._meet("arm")
            yield from self._together("arm", self._arm)
            yield from self._together("takeoff", self._takeoff)
            # Every agent switches in the same tick, as one process does: the formation, and the emulator's
            # mission clock (it starts once all are in Offboard), then begin together.
            yield from self._meet("offboard")
            yield from self._together("offboard", self._offboard)
            yield from self._meet("formation")
            yield from self._formation()
        except SwarmctlError as exc:
            self.error = exc
            self.event(
                "error" if not isinstance(exc, FlightAborted) else "abort",
                kind="error",
                message=str(exc),
                vehicle_id=getattr(exc, "vehicle", None),
            )
            if isinstance(exc, EmergencyStop):
                yield from self._hold_everyone()
        for v in self.vehicles:
            v.hold = None
            v.muted = False
        yield from self._together("land", self._land, stop_on_error=False)

    def _meet(self, phase: str) -> Tick:
        """Wait at the swarm's start barrier (agents in other processes), holding what is held."""
        if self.barrier is None:
            return
        self.phase = f"barrier_{phase}"
        gen = self.barrier(phase)
        while True:
            self._check_stop()
            try:
                next(gen)
            except StopIteration:
                break
            self._keepalive()
            yield
        self.event("barrier", phase=phase)

    def _check_stop(self) -> None:
        if self.stop.is_set():
            raise FlightAborted("interrupted: landing every vehicle")
        if self._landing is not None:
            raise FlightAborted(f"{self._landing}: landing every vehicle")

    def _keepalive(self) -> None:
        for v in self.vehicles:
            if v.hold is not None and not v.muted:
                v.outbox.append(sp.position_setpoint(v.hold, v.boot_ms(), v.address))

    def _hold_everyone(self) -> Tick:
        """Emergency stop, first half: every vehicle in the formation holds where it is (position
        setpoints in Offboard act at once, a mode switch would wait for its ACK)."""
        self.phase = "emergency_stop"
        for v in self.vehicles:
            if v.member in ("active", "rejoining") and v.tel.positions:
                ned = v.tel.positions[-1].ned
                v.hold = (ned[0], ned[1], v.z_down_m)
        start = self.flight_time()
        while self.flight_time() - start < self.cfg.estop_hold_s:
            self._keepalive()
            yield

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

    def _act(self, v: VehicleIO, req: cmds.CommandRequest, mavsdk: Callable[[MavsdkLink], MavsdkCall]) -> Tick:
        """``req`` as a COMMAND_LONG, or for a vehicle with ``link: mavsdk`` its MAVSDK call ``mavsdk(link)``,
        polled once per tick like the COMMAND_ACK (swarmctl/link/mavsdk_backend.py)."""
        if isinstance(v.link, MavsdkLink):
            yield from wait_call(mavsdk(v.link), v.vid, self.clock.now, lambda: self._why(v))
        else:
            yield from self.command(v, req)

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
        # An autopilot that streams nothing unasked (ArduPilot) is connected once it is heard.
        while v.tel.heartbeat is None or not (v.tel.positions or v.autopilot.streams_on_request):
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
            # PX4 answers FAILED for HEARTBEAT, which it sends at 1 Hz whatever is asked: nothing is missing.
            if result != 0 and hz > 0 and msg_id != MSG_HEARTBEAT:
                self.event("stream_unsupported", v, kind="warning", message_id=msg_id)
        params = self.cfg.failsafe_params if v.failsafe_params is None else v.failsafe_params
        for name, value in params:
            yield from self._set_param(v, name, value)
        if params:
            self.event("failsafe_params", v, params=dict(params))
        # PX4 streams HOME_POSITION too; the request only makes it come sooner (older PX4: UNSUPPORTED).
        yield from self.command(v, cmds.request_message(MSG_HOME_POSITION), accept=(0, 1, 2, 3, 4))
        if v.autopilot.streams_on_request:
            yield from self._wait_estimate(v)
            return
        asked = self.flight_time()
        while v.tel.home is None:
            self._check_link(v)
            if self.flight_time() - asked > self.cfg.home_timeout_s:
                raise PreflightError(
                    "no HOME_POSITION: the estimator has no home yet", vehicle=v.vid, check="home"
                )
            yield

    def _wait_estimate(self, v: VehicleIO) -> Tick:
        """Until the vehicle reports a local position and a home (its EKF origin), asking for the home again
        every few seconds (ArduPilot sends it once when it is set)."""
        asked = start = self.flight_time()
        while v.tel.home is None or not v.tel.positions:
            self._check_link(v)
            now = self.flight_time()
            if now - start > self.cfg.estimate_timeout_s:
                what = "LOCAL_POSITION_NED" if not v.tel.positions else "HOME_POSITION"
                raise PreflightError(f"no {what} within {self.cfg.estimate_timeout_s:g} s: the estimator has no "
                                     "origin", vehicle=v.vid, check="home")
            if v.tel.home is None and now - asked > self.cfg.home_timeout_s:
                asked = now
                v.outbox.append(cmds.command_long(v.address, cmds.request_message(MSG_HOME_POSITION)))
            yield
        self.event("estimate", v, t_wait_s=round(self.flight_time() - start, 3))

    def _set_param(self, v: VehicleIO, name: str, value: int | float) -> Tick:
        """PARAM_SET until the vehicle's PARAM_VALUE reports ``value`` (resent like a command)."""
        v.tel.params.pop(name, None)
        attempt = 0
        v.outbox.append(v.autopilot.param_set(v.address, name, value))
        sent = self.clock.now()
        while True:
            yield
            got = v.tel.params.get(name)
            if got is not None and abs(got - value) <= 1e-6 * max(1.0, abs(value)):
                return
            if self.clock.now() - sent >= self.cfg.command_timeout_s:
                attempt += 1
                if attempt > self.cfg.command_retries:
                    said = "no PARAM_VALUE" if got is None else f"it reports {got:g}"
                    raise PreflightError(f"could not set {name} = {value} ({said})", vehicle=v.vid, check="failsafe")
                v.outbox.append(v.autopilot.param_set(v.address, name, value))
                sent = self.clock.now()

    def _preflight(self, v: VehicleIO) -> Tick:
        yield from self._hold_on_the_ground(v)
        # The statuses stream at 1 Hz: give them one period to arrive after the configuration.
        start = self.flight_time()
        while v.tel.sys_status is None or v.tel.landed_state is None:
            self._check_link(v)
            if self.flight_time() - start > 3.0:
                missing = "SYS_STATUS" if v.tel.sys_status is None else "EXTENDED_SYS_STATE"
                raise PreflightError(f"no {missing}", vehicle=v.vid, check="status")
            yield
        problems = preflight_problems(v.tel, self.cfg, v.autopilot)
        if problems:
            check, message = problems[0]
            raise PreflightError(f"preflight check failed: {message}", vehicle=v.vid, check=check)
        battery = v.tel.battery.remaining_pct if v.tel.battery is not None else v.tel.sys_status.remaining_pct
        self.event("preflight_ok", v, battery_pct=battery)

    def _hold_on_the_ground(self, v: VehicleIO) -> Tick:
        """PX4 stays in Offboard after a landing's auto-disarm (and after a failsafe landing); there its pre-arm
        check fails and arming is refused without a setpoint stream: put it in Hold, as on a fresh boot, before
        the checks."""
        ap = v.autopilot
        if not ap.control_before_arm and v.tel.mode == ap.external_mode and not v.tel.armed:
            yield from self.command(v, ap.set_mode(ap.hold_mode))
            self.event("mode", v, mode=ap.hold_mode)
            start = self.flight_time()
            while v.tel.mode == ap.external_mode or v.tel.sys_status_wall < v.tel.heartbeat_wall:
                self._check_link(v)  # its next HEARTBEAT and SYS_STATUS show the new mode's checks
                if self.flight_time() - start > 3.0:
                    break
                yield

    def _arm(self, v: VehicleIO) -> Tick:
        ap = v.autopilot
        if ap.control_before_arm and v.tel.mode != ap.external_mode:
            yield from self.command(v, ap.set_mode(ap.external_mode))  # ArduCopter takes off in GUIDED only
            self.event("mode", v, mode=ap.external_mode)
        if not ap.arm_until_armable:
            # In a mixed swarm the others wait for the vehicles whose estimator is slow (ArduCopter): an armed
            # PX4 disarms itself after COM_DISARM_PRFLT (10 s) on the ground, before the takeoff.
            while not all(o.arm_done for o in self.vehicles if o.autopilot.arm_until_armable):
                self._check_link(v)
                yield
            yield from self._act(v, cmds.arm(), lambda m: m.arm())
            v.arm_done = True
            self.event("arm", v)
            return
        attempts = yield from self._arm_when_armable(v)
        v.arm_done = True
        self.event("arm", v, attempts=attempts)

    def _arm_when_armable(self, v: VehicleIO) -> Tick:
        """Arm, asking again every ``arm_retry_s`` while the vehicle answers FAILED (or TEMPORARILY_REJECTED)
        because its estimator is not ready, up to ``armable_timeout_s`` of flight time; returns the attempts."""
        start = self.flight_time()
        attempts = 0
        while True:
            attempts += 1
            result = yield from self.command(v, cmds.arm(), accept=(0, 1, 4))
            if result == 0:
                return attempts
            if self.flight_time() - start > self.cfg.armable_timeout_s:
                said = cmds.MAV_RESULT.get(result, str(result))
                raise CommandRejected(
                    f"COMPONENT_ARM_DISARM refused for {self.cfg.armable_timeout_s:g} s ({attempts} tries, "
                    f"last {said}){self._why(v)}", vehicle=v.vid, command="COMPONENT_ARM_DISARM", result=said)
            again = self.flight_time() + self.cfg.arm_retry_s
            while self.flight_time() < again:
                self._check_link(v)
                yield

    def _takeoff(self, v: VehicleIO) -> Tick:
        if v.tel.home is None:
            raise PreflightError("no home position", vehicle=v.vid, check="home")
        v.home_z = v.tel.home.local_ned[2]
        yield from self._act(
            v, v.autopilot.takeoff(v.tel.home.alt_amsl_m, v.altitude_m), lambda m: m.takeoff(v.altitude_m)
        )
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
        """Hand the vehicle to the swarm's setpoints: PX4 Offboard once the hold setpoint streams; ArduCopter
        is in GUIDED since before it armed, and selecting it again marks the hand-over (no change for it)."""
        ap = v.autopilot
        if not ap.control_before_arm:
            start = self.flight_time()
            while self.flight_time() - start < self.cfg.offboard_stream_s:
                yield  # the hold setpoint streams meanwhile (keepalive)
        yield from self._act(v, ap.set_mode(ap.external_mode), lambda m: m.start_offboard(v.hold))
        v.offboard_wall = self.clock.now()
        self.event("offboard", v)

    def _formation(self) -> Tick:
        self.phase = "formation"
        drive = self.formation
        now = self.flight_time()
        for v in self.vehicles:
            v.hold = None
            v.member = "active"
            v.notice(now)
        self.event("formation_start", step=0)
        drive.start()
        for k in range(drive.steps):
            self._check_stop()
            now = self.flight_time()
            self._controllers(drive.stopped(k))
            for v in self.vehicles:
                v.notice(now)
                self._monitor(v, now)
            self._step_rejoins()
            active = [v.member == "active" for v in self.vehicles]
            if not any(active):
                why = "; ".join(f"vehicle {v.vid}: {v.why}" for v in self.vehicles if v.why)
                raise FlightAborted(f"every vehicle has left the formation ({why}): landing")
            drive.step(k, active)
            self._check_separation()
            self._keepalive()
            self.formation_step = k
            yield
        self.event("formation_end", step=self.formation_step)

    # ------------------------------------------------------------------ health and membership

    def _monitor(self, v: VehicleIO, now: float) -> None:
        """Health of one vehicle (heartbeat and telemetry age, failsafe reports, mode, estimator); a
        vehicle in the formation that fails leaves it, a lost one that is heard again starts its rejoin."""
        if v.member == "active":
            problem = self._problem(v, now)
            if problem is not None:
                self._leave(v, *problem)
        elif v.member == "lost" and v.may_rejoin and self.cfg.rejoin and now >= v.rejoin_after:
            fresh = now - v.heard_t < self.cfg.heartbeat_timeout_s and now - v.position_t < self.cfg.telemetry_timeout_s
            if fresh and v.tel.heartbeat is not None:
                v.member = "rejoining"
                v.rejoin = self._rejoin(v)
                self.event("rejoin_start", v, mode=v.tel.mode, armed=v.tel.armed, landed=v.tel.landed_state)
        else:
            v.texts_seen = len(v.tel.statustexts)  # reports from outside the formation are not new failsafes

    def _problem(self, v: VehicleIO, now: float) -> tuple[str, bool, bool] | None:
        """(why, land it, may rejoin) for a vehicle in the formation that must leave; None: healthy."""
        cfg = self.cfg
        silent = now - v.heard_t
        if silent > cfg.heartbeat_timeout_s:
            # It may still hear us (a one-way cut): then a LAND reaches it. It rejoins once heard again.
            return f"no HEARTBEAT for {silent:.1f} s", True, True
        stale = now - v.position_t
        if stale > cfg.telemetry_timeout_s and v.heard_t > v.position_t:  # heartbeats, but no positions
            return f"no position for {stale:.1f} s", True, False
        gap = self.formation.odometry_gap(v.index)
        if gap > cfg.telemetry_timeout_s:
            # Positions arrive, but not around its epochs (its clock and ours disagree): its agent would fly
            # open loop. It holds where it is and may rejoin.
            self._hold_here(v)
            return f"no odometry at its epochs for {gap:.1f} s", False, True
        texts = v.tel.statustexts
        for wall, text in texts[v.texts_seen :]:
            if wall >= v.offboard_wall and text.severity <= 2:  # CRITICAL and worse: reported, not parsed
                self.event("failsafe_text", v, kind="warning", text=text.text, severity=text.severity)
                v.critical_wall = wall
        v.texts_seen = len(texts)
        hb = v.tel.heartbeat
        external = v.autopilot.external_mode
        if hb is not None and v.tel.heartbeat_wall > v.offboard_wall and hb.mode != external:
            cause = self._cause(v)
            self.event("failsafe", v, kind="warning", mode=hb.mode, cause=cause)
            if cause == "battery":
                return f"failsafe: battery low (now {hb.mode})", False, False  # it lands itself
            if cause == "geofence":  # PX4 holds on a breach: swarmctl lands it
                return f"failsafe: outside the geofence (now {hb.mode})", True, False
            if cause == "link":
                # Our setpoints or heartbeats stopped reaching it (a cut uplink): it holds, or lands after the
                # data-link-loss delay; it rejoins once we reach it again.
                return f"failsafe: offboard or data link lost (now {hb.mode})", False, True
            # Someone else switched it (a pilot, another ground station): leave it to them.
            return f"left {'Offboard' if external == 'OFFBOARD' else external} (now {hb.mode})", False, False
        insane = self.formation.health(v.index)
        if insane is not None:
            return f"estimator: {insane}", True, False
        return None

    def _cause(self, v: VehicleIO) -> str:
        """Why a vehicle left external control, from its state (never from the words of a text, which differ
        between autopilots and releases): ``battery`` (its battery is low or unhealthy), ``geofence`` (a
        failsafe while its own position is outside the mission's fence), ``link`` (any other failsafe: PX4
        and ArduCopter report CRITICAL in HEARTBEAT, or send a CRITICAL text, when one engages; with swarmctl
        in charge that is its setpoints or its heartbeats no longer arriving) or ``operator`` (no failsafe:
        someone switched it)."""
        tel = v.tel
        if tel.battery_low():
            return "battery"
        hb = tel.heartbeat
        failsafe = hb is not None and hb.system_status in (SYSTEM_STATUS_CRITICAL, SYSTEM_STATUS_EMERGENCY)
        if not failsafe and v.critical_wall >= v.offboard_wall:
            failsafe = tel.heartbeat_wall - v.critical_wall <= FAILSAFE_TEXT_S
        if not failsafe:
            return "operator"
        return "geofence" if self.formation.outside_fence(v.index) else "link"

    @staticmethod
    def _hold_here(v: VehicleIO) -> None:
        if v.tel.positions:
            ned = v.tel.positions[-1].ned
            v.hold = (ned[0], ned[1], v.z_down_m)

    def _leave(self, v: VehicleIO, why: str, land: bool, may_rejoin: bool) -> None:
        held = v.hold if v.member == "active" else None  # a hold set by _problem stays: it streams in place
        v.member, v.why, v.may_rejoin = "lost", why, may_rejoin
        v.hold = held
        v.rejoin_after = self.flight_time() + (self.cfg.rejoin_retry_s if held is not None else 0.0)
        self.event("vehicle_lost", v, kind="warning", reason=why, land=land, rejoin=may_rejoin and self.cfg.rejoin)
        if land and v.link.sysid is not None and not v.muted:
            v.outbox.append(cmds.command_long(v.address, v.autopilot.land()))  # once: it lands only if it hears

    def _controllers(self, stopped: frozenset[int]) -> None:
        """Apply ``controller_stopped`` faults: a stopped controller sends nothing; restarted, it rejoins."""
        for v in self.vehicles:
            if v.index in stopped and v.member != "stopped":
                if v.rejoin is not None:
                    v.rejoin.close()
                    v.rejoin = None
                v.member, v.why, v.muted, v.hold = "stopped", "controller stopped", True, None
                self.event("controller_stopped", v, kind="warning")
            elif v.index not in stopped and v.member == "stopped":
                v.member, v.muted, v.may_rejoin = "lost", False, True
                v.rejoin_after = self.flight_time()
                self.event("controller_restarted", v)

    def _step_rejoins(self) -> None:
        for v in self.vehicles:
            if v.member != "rejoining" or v.rejoin is None:
                continue
            try:
                next(v.rejoin)
            except StopIteration:
                v.member, v.why, v.rejoin, v.hold = "active", "", None, None
                v.texts_seen = len(v.tel.statustexts)
                self.event("vehicle_rejoined", v)
            except SwarmctlError as exc:
                v.rejoin, v.hold = None, None
                if isinstance(exc, PreflightError):
                    v.member, v.why = "retired", str(exc)
                    self.event("vehicle_retired", v, kind="warning", reason=str(exc))
                else:
                    v.member = "lost"
                    v.rejoin_after = self.flight_time() + self.cfg.rejoin_retry_s
                    self.event("rejoin_failed", v, kind="warning", message=str(exc))

    def _rejoin(self, v: VehicleIO) -> Tick:
        """Bring a vehicle back: from the air straight to Offboard; otherwise down, disarmed, the preflight
        again, arm, take off, Offboard."""
        tel = v.tel
        landing = ("LAND", "RTL", "SMART_RTL", "TERMINATION")
        flying = tel.armed and tel.landed_state == "IN_AIR" and tel.mode not in landing
        if flying and tel.positions:
            ned = tel.positions[-1].ned
            v.hold = (ned[0], ned[1], v.z_down_m)
        else:
            yield from self._wait(
                v, "still not on the ground and disarmed",
                lambda: not tel.armed and tel.landed_state == "ON_GROUND",
                40.0 + v.altitude_m / self.cfg.land_speed_m_s,
            )
            yield from self._hold_on_the_ground(v)
            problems = preflight_problems(tel, self.cfg, v.autopilot)
            if problems:
                raise PreflightError(f"cannot rejoin: {problems[0][1]}", vehicle=v.vid, check=problems[0][0])
            yield from self._arm(v)
            yield from self._takeoff(v)
        yield from self._offboard(v)

    def _check_separation(self) -> None:
        limit = self.cfg.hard_separation_m
        if limit is None:
            return
        closest = self.formation.closest()
        if closest is not None and closest[0] < limit:
            d, i, j = closest
            self.event("emergency_stop", kind="error", distance_m=round(d, 3), vehicles=[i + 1, j + 1])
            raise EmergencyStop(
                f"vehicles {i + 1} and {j + 1} are {d:.2f} m apart (hard limit {limit:g} m): "
                "every vehicle holds, then lands"
            )

    def _land(self, v: VehicleIO) -> Tick:
        tel = v.tel
        if tel.heartbeat is None or v.link.sysid is None:
            return  # never heard: nothing to land
        if v.member == "lost" and self.flight_time() - v.heard_t > self.cfg.heartbeat_timeout_s:
            # Unreachable: its own failsafes (offboard loss, then link loss) bring it down.
            self.event("not_landed", v, kind="warning", reason=f"unreachable ({v.why}); its failsafe lands it")
            return
        if not tel.armed:
            return
        on_ground = tel.landed_state == "ON_GROUND"
        if on_ground:
            yield from self._act(v, cmds.disarm(), lambda m: m.disarm())
            self.event("disarm", v)
            yield from self._wait(v, "still armed after disarming", lambda: not tel.armed, 5.0)
            self.event("disarmed", v)
            return
        yield from self._act(v, v.autopilot.land(), lambda m: m.land())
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
                yield from self._act(v, cmds.disarm(), lambda m: m.disarm())
                self.event("disarm", v)
                yield from self._wait(v, "still armed after disarming", lambda: not tel.armed, 5.0)
                break
            yield
        self.event("disarmed", v)


def preflight_problems(
    tel: VehicleTelemetry, cfg: FlightConfig, autopilot: Autopilot = PX4
) -> list[tuple[str, str]]:
    """(check, reason) for every preflight check ``tel`` fails; empty when the vehicle may arm.

    Checks: the profile's autopilot (``autopilot``) and a multicopter; gyro, accelerometer and (if
    reported) attitude estimate healthy, and a local position published; home known; battery above
    ``cfg.min_battery_pct`` (if reported); on the ground, disarmed, and the autopilot's own pre-arm check
    passing (not for one that is asked to arm until it can, ArduCopter: its EKF is ready later).
    """
    out: list[tuple[str, str]] = []
    hb, st = tel.heartbeat, tel.sys_status
    if hb is None or st is None:
        return [("status", "no HEARTBEAT or SYS_STATUS yet")]
    if hb.autopilot != autopilot.mav_autopilot:
        label = "PX4" if autopilot.name == "px4" else "ArduPilot"
        out.append(
            ("autopilot", f"autopilot type {hb.autopilot}, swarmctl fly needs {label} ({autopilot.mav_autopilot})")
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
    # PX4 reports its pre-arm check in `health` only (never in `present`: its SYS_STATUS stream); an
    # autopilot that sets neither bit says nothing about it. ArduCopter is asked until it can arm.
    prearm_reported = (st.present | st.health) & SENSOR_PREARM_CHECK or autopilot.name == "px4"
    if prearm_reported and not st.health & SENSOR_PREARM_CHECK and not autopilot.arm_until_armable:
        out.append(("armable", f"PX4 pre-arm check failing (mode {hb.mode})"))
    return out
