"""``swarmctl fly``: the mission over MAVLink, one link per vehicle, every agent in this process.

With no vehicle URLs in the mission the built-in emulator starts as a child process
(:mod:`.sitl_child`) and the run is compared with its ground truth; otherwise the links of
``vehicles.links`` / ``vehicles.base_port`` are used (real PX4 vehicles, or an emulator started
with ``swarmctl sitl``).

Two loops drive the flight sequence (:mod:`.flight`) once per period T:

* **lockstep** (the built-in emulator's default): tick k is the emulator's SWARM_STEP(k); the run
  reads that step's telemetry and sensors, sends the setpoints, then SWARM_STEP_ACK(k) on every
  vehicle's link; the world waits for it, so the run is deterministic and as fast as both sides are.
* **real time**: ticks every T on the (injected) wall clock; the formation samples each vehicle's
  data at its own epochs, one period apart on the vehicle's clock.

Measurement intake at mission step k, epoch tau_k: delta_i = p_i(tau_k) - p_i(tau_k - T) from the
LOCAL_POSITION_NED history (x = north, y = east); d_ij from UWB_RANGE taken in (tau_k - T, tau_k];
q_i0 = -(north, east) of TARGET_DETECTION, used only if younger than one period.
"""

from __future__ import annotations

import contextlib
import dataclasses
import gc
import math
import os
import random
import selectors
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sitl.mavlink.config import EmulatorConfig

from .. import mavlink as swarm_mavlink
from ..config.loader import LoadedMission
from ..config.mission import HEADLESS_ONLY
from ..config.vehicle import VehicleProfile
from ..core.agent import AgentParams, Measurements
from ..dashboard import DashboardOptions
from ..errors import ConfigError, FlightAborted, LinkError, LinkTimeout, SwarmctlError
from ..link import commands as cmds
from ..link import history, mavsdk_backend
from ..link.autopilot import Autopilot, for_vehicle
from ..link.base import GROUND_COMPID, GROUND_SYSID, Link, VehicleAddress
from ..link.crazyflie import open_fleet
from ..link.feed import WithFeed
from ..link.mavlink_link import MavlinkLink, open_link
from ..link.network import NetworkTransport
from ..link.signing import mission_signing
from ..link.telemetry import VehicleTelemetry
from ..rundir.writer import OutputFailures
from ..truth.bridge import SensorBridge, open_bridge
from .clock import Clock, MonotonicClock
from .crazyflie_child import CrazyflieProcess
from .flight import Flight, FlightConfig, VehicleIO, preflight_problems, stream_plan
from .metrics import closest_pair
from .run import RunOutput, SwarmAgents, run_metrics
from .sim import RunResult, seeds
from .sitl_child import EmulatorProcess, open_child_link

PROXIMITY_SECTORS = 72
"""OBSTACLE_DISTANCE sectors (5 deg each) the telemetry decodes into proximity vectors."""
HEARTBEAT_S = 1.0
"""Wall seconds between this process's HEARTBEATs."""
LOCKSTEP_STEP_TIMEOUT_S = 10.0
"""Wall seconds without a lockstep tick before the link counts as lost."""
SENSOR_GRACE_STEPS = 30
"""Formation steps (3 s at T = 0.1 s) after which a swarm that has received no range and no detection at all
is an error, not a flight: it would fly its odometry alone, every error figure unknown."""
REALTIME_MARGIN_S = 0.025
"""Real time: ticks run this long after the vehicles' sensor epoch, so the epoch's data has arrived
(and before the next position burst, half a period later at REALTIME_POSITION_HZ)."""
REALTIME_POSITION_HZ = 20.0
"""Real time: LOCAL_POSITION_NED rate asked of each vehicle. Two samples per control period are
enough for the interpolated odometry at the epochs; more is the largest share of the ground's intake
(at 50 Hz, 10,000 packets/s for 200 vehicles)."""
SPIN_S = 0.002
"""Lockstep: how long (wall s) a wait for the next step polls without sleeping before it blocks: from the
start of the wait while the emulator answers within it (its typical answer, SPIN_SMOOTHING), else once one
link has the step (the emulator sends a step's datagrams back to back). A sleeping process costs the
sender a wake-up, each way a few tens of µs in a virtual machine: as long as the emulator's step at n = 4."""
SPIN_SMOOTHING = 0.1
"""Weight of the newest wait in the emulator's typical answer."""
OUTPUT_BUDGET_S = 0.25e-3
"""Lockstep: wall seconds a tick spends on the run's output (timeseries.csv, the dashboard) after its
setpoints are out, while the emulator steps (about 0.35 ms at n = 4); a send takes many ticks."""


@dataclass(frozen=True)
class VehicleRow:
    """One vehicle in the preflight table and the dashboard's status view."""

    vid: int
    link: str
    """``ok``, ``waiting`` (nothing heard yet) or ``silent 2.1 s`` (heartbeat age)."""
    mode: str
    armed: bool
    estimator: str
    """``ok``, or why the vehicle's state estimate is not usable (no status, a sensor, no home)."""
    packets: int


@dataclass(frozen=True)
class FlyStatus:
    """What the progress line shows (called once per tick)."""

    phase: str
    flight_s: float
    step: int
    steps: int
    realtime_factor: float
    tracking_est_m: float
    """|mean_i p_hat_i0|: the tracking error as the agents estimate it (the truth is the world's)."""
    modes: tuple[str, ...]
    vehicles: tuple[VehicleRow, ...] = ()
    eta_s: float = math.nan
    """Wall seconds to the end of the formation at the current pace."""

    @property
    def offboard(self) -> int:
        """Vehicles in external control (PX4 OFFBOARD, ArduCopter GUIDED)."""
        return sum(1 for mode in self.modes if mode in ("OFFBOARD", "GUIDED"))


def vehicle_rows(vehicles: Sequence[VehicleIO], now_wall: float, cfg: FlightConfig) -> tuple[VehicleRow, ...]:
    """The state of every vehicle as its telemetry shows it at wall time ``now_wall`` (s)."""
    rows = []
    for v in vehicles:
        tel = v.tel
        if tel.heartbeat is None:
            link = "waiting"
        else:
            age = now_wall - tel.heartbeat_wall
            link = "ok" if age < 1.5 else f"silent {age:.1f} s"
        problems = [why for check, why in preflight_problems(tel, cfg, v.autopilot)
                    if check in ("status", "estimator", "home")]
        rows.append(VehicleRow(v.vid, link, tel.mode or "?", tel.armed, problems[0] if problems else "ok",
                               v.link.stats.packets_in))
    return tuple(rows)


def status_markdown(rows: Sequence[VehicleRow]) -> str:
    """The vehicle table of the dashboard's status view."""
    lines = ["| vehicle | link | mode | armed | estimator | packets in |", "|---|---|---|---|---|---|"]
    lines += [f"| {r.vid} | {r.link} | {r.mode} | {'yes' if r.armed else 'no'} | {r.estimator} | {r.packets} |"
              for r in rows]
    return "\n".join(lines)


@dataclass(frozen=True)
class FlyResult(RunResult):
    """A run's outputs, plus how the flight ended (``error`` None: every phase completed)."""

    error: SwarmctlError | None = None
    interrupted: bool = False


Progress = Callable[[FlyStatus], None]
LOADING_PHASE = "loading the compiled agents (the first run after an install compiles them: about 30 s)"
"""The phase shown before the links open, while numba loads (or, once per install, compiles) the agents."""


class _Loop:
    """I/O of one tick: drain every link into its telemetry, send every outbox (+ heartbeats)."""

    def __init__(self, vehicles: Sequence[VehicleIO], clock: Clock) -> None:
        self.vehicles = vehicles
        self.clock = clock
        self.selector = selectors.DefaultSelector()
        self.polled = False
        by_fd: dict[int, list[VehicleIO]] = {}  # links on one swarm network share their socket
        for v in vehicles:
            fd = v.link.fileno()
            if fd is None:
                self.polled = True
            else:
                by_fd.setdefault(fd, []).append(v)
        for fd, group in by_fd.items():
            self.selector.register(fd, selectors.EVENT_READ, group)
        self._batch = _batcher(vehicles)
        self.next_heartbeat = -math.inf
        self.next_heartbeat_flight = -math.inf
        self.ticks = 0
        self.intake_s = 0.0
        """Wall s spent draining the links after a poll found data (the intake of what arrived)."""
        self.tick_wall: list[float] = []
        """Wall time spent in each tick's own work (ingest to send), s."""
        # One read for the swarm (this runs in the lockstep's spin): a view of the column of steps when
        # the vehicles are the history's rows in order (fly's case), else the rows picked each time.
        self._steps_of = history.shared(v.tel for v in vehicles)
        self._steps_view = None
        if self._steps_of is not None:
            f, rows = self._steps_of
            if rows == list(range(len(f))):
                self._steps_view = f[:, history.STEP]

    def steps(self) -> list[float]:
        """The latest SWARM_STEP each vehicle's link heard (-1: none)."""
        if self._steps_view is not None:
            return self._steps_view.tolist()  # type: ignore[no-any-return]
        if self._steps_of is not None:  # some rows of a larger history
            f, rows = self._steps_of
            return f[rows, history.STEP].tolist()  # type: ignore[no-any-return]
        return [-1 if v.tel.step is None else v.tel.step.step for v in self.vehicles]

    def ingest(self) -> None:
        """Drain every link into its telemetry."""
        now = self.clock.now()
        for v in self.vehicles:
            v.tel.ingest(v.link.drain(), now)  # also when empty: the intake may have filled the history

    def poll(self, timeout_s: float) -> None:
        """Wait up to ``timeout_s`` for data, then drain the links that have some (one system call)."""
        if self.polled:
            self.ingest()
            return
        events = self.selector.select(max(0.0, timeout_s))
        if events:
            now = self.clock.now()
            for key, _ in events:
                for v in key.data:
                    v.tel.ingest(v.link.drain(), now)
            self.intake_s += self.clock.now() - now

    def wait(self, timeout_s: float) -> None:
        self.poll(timeout_s)

    def flight_time(self) -> float:
        raise NotImplementedError

    def send(self, extra: Callable[[VehicleIO], list[Any]] | None = None) -> None:
        # At least once a second of flight time (the vehicles' link-loss failsafe counts in their own
        # time, which in lockstep runs many times faster than the wall) and of wall time (while lockstep
        # time stands still).
        now, flight = self.clock.now(), self.flight_time()
        heartbeat = now >= self.next_heartbeat or flight >= self.next_heartbeat_flight
        if heartbeat:
            self.next_heartbeat = now + HEARTBEAT_S
            self.next_heartbeat_flight = flight + HEARTBEAT_S
        beat: set[int] = set()  # swarm networks that carried this tick's heartbeat
        with self._batch():
            for v in self.vehicles:
                specs = v.outbox
                v.outbox = []
                if v.muted:  # its controller is stopped: only the lockstep clock's bookkeeping goes out
                    specs = []
                elif heartbeat:
                    # One HEARTBEAT per swarm network: every vehicle on it hears it (it has no target), and
                    # one per vehicle would make each vehicle take in the whole swarm's.
                    net = _network(v)
                    if net is None or net not in beat:
                        specs.append(cmds.gcs_heartbeat())
                        if net is not None:
                            beat.add(net)
                if extra is not None:
                    specs.extend(extra(v))
                if specs:
                    v.link.send(specs)

    def close(self) -> None:
        self.selector.close()


GC_THRESHOLDS = (200_000, 50, 1000)
"""The collector's thresholds during a flight (Python's defaults: 700, 10, 10)."""


@contextlib.contextmanager
def quiet_collector() -> Iterator[None]:
    """The flight loop with the cyclic garbage collector mostly out of the way: what exists before the
    flight (links, histories, compiled code) is frozen out of its scans, and young collections are
    rare. Every sample and message of a flight dies by reference counting; the default thresholds
    made the collector scan the telemetry histories over and over (at 200 vehicles in real time a
    tick took 37 ms on average, 10-12 ms with this; the p99 lateness went from 25-42 ms to 11-19 ms)."""
    before = gc.get_threshold()
    gc.freeze()
    gc.set_threshold(*GC_THRESHOLDS)
    try:
        yield
    finally:
        gc.set_threshold(*before)
        gc.unfreeze()


def _network(v: VehicleIO) -> int | None:
    """The id of the swarm network (one shared socket) the vehicle's link is on, None for its own link."""
    t = getattr(v.link, "transport", None)
    return id(t.hub) if isinstance(t, NetworkTransport) else None


def _batcher(vehicles: Sequence[VehicleIO]) -> Callable[[], contextlib.AbstractContextManager[None]]:
    """What a tick's sends run inside: the swarm network's batch (every vehicle's packets packed into
    few datagrams) when the links share one, else nothing."""
    hubs = {id(t.hub): t.hub for v in vehicles if isinstance(t := getattr(v.link, "transport", None),
                                                               NetworkTransport)}
    if len(hubs) == 1:
        return next(iter(hubs.values())).batch
    return contextlib.nullcontext


def _ack_address(v: VehicleIO) -> VehicleAddress:
    # Target 0/0 means "the vehicle of this link" to the emulator; used until the sysid is known.
    return VehicleAddress(v.link.sysid, 1) if v.link.sysid is not None else VehicleAddress(0, 0)


class LockstepLoop(_Loop):
    """Ticks on the emulator's SWARM_STEP; acknowledges each step on every link after its setpoints."""

    def __init__(
        self,
        vehicles: Sequence[VehicleIO],
        clock: Clock,
        alive: Callable[[], bool] | None = None,
        step_timeout_s: float = LOCKSTEP_STEP_TIMEOUT_S,
    ) -> None:
        super().__init__(vehicles, clock)
        self.alive = alive
        self.step_timeout_s = step_timeout_s
        self.step = -1
        self.t_us = 0
        self.answer_s = 0.0
        """The emulator's typical answer to our acknowledgement (wall s): :meth:`wait_step`'s time, smoothed."""
        self.waited_s = 0.0
        """Wall s spent in :meth:`wait_step` so far, its intake of the datagrams aside: the emulator's steps
        and the transport both ways."""

    def flight_time(self) -> float:
        return self.t_us * 1e-6

    def engage(self) -> int:
        """Register with the emulator and wait until it waits for us; returns the step it waits at.

        Any SWARM_STEP_ACK registers a client, but SWARM_STEPs sent before the registration took effect
        come from a world that does not wait: acting on one would let commands land in the middle of a
        step. A step heard twice on every link is the emulator repeating it because it waits for this
        client (it repeats every 0.5 s), so from there on every step is ours.
        """
        tels = [v.tel for v in self.vehicles]
        seen: list[tuple[int, int]] = [(-1, -1)] * len(tels)
        deadline = self.clock.now() + self.step_timeout_s
        next_ack = -math.inf
        while True:
            if self.clock.now() >= next_ack:
                # Again and again: a udpin link can answer only once the vehicle has spoken.
                next_ack = self.clock.now() + 0.2
                for v in self.vehicles:
                    v.link.send([cmds.step_ack(_ack_address(v), 0)])
            self.ingest()
            for i, t in enumerate(tels):
                if t.step is not None and seen[i][0] != t.step.step:
                    seen[i] = (t.step.step, t.step_repeats)  # a new step: count its repeats from here
            steps = {t.step.step for t in tels if t.step is not None}
            if (
                len(steps) == 1
                and all(t.step is not None for t in tels)
                and all(t.step_repeats > seen[i][1] for i, t in enumerate(tels))
            ):
                return steps.pop()
            if self.clock.now() > deadline:
                raise LinkTimeout(_engage_problem(self.vehicles, seen, self.step_timeout_s))
            self.wait(0.05)

    def wait_step(self, last: int) -> int:
        """Block until every link heard the same SWARM_STEP newer than ``last``; returns it."""
        tels = [v.tel for v in self.vehicles]
        repeats = [t.step_repeats for t in tels]
        start, intake = self.clock.now(), self.intake_s
        deadline = start + self.step_timeout_s
        next_check = start + 0.5
        spin_until = start + SPIN_S if self.answer_s < SPIN_S else None
        self.poll(0.0)
        while True:
            steps = self.steps()
            lo = min(steps)
            if lo > last and lo == max(steps):
                waited = self.clock.now() - start
                self.waited_s += waited - (self.intake_s - intake)
                self.answer_s += SPIN_SMOOTHING * (waited - self.answer_s)
                return int(lo)
            if max(steps) > last and spin_until is None:
                spin_until = self.clock.now() + SPIN_S  # the rest of the step's datagrams are on their way
            if spin_until is not None and self.clock.now() < spin_until:
                os.sched_yield()
                self.poll(0.0)
                continue
            for i, t in enumerate(tels):
                if t.step_repeats != repeats[i]:
                    repeats[i] = t.step_repeats
                    if t.step is not None and t.step.step == last:  # our ack was lost: send it again
                        v = self.vehicles[i]
                        v.link.send([cmds.step_ack(_ack_address(v), last)])
            now = self.clock.now()
            if now > deadline:
                behind = [v.vid for v, s in zip(self.vehicles, steps, strict=True) if s <= last]
                raise LinkTimeout(
                    f"no lockstep tick (SWARM_STEP) for {self.step_timeout_s:g} s from vehicle(s) "
                    f"{behind or [v.vid for v in self.vehicles]}; is the emulator in lockstep mode? "
                    "(use --realtime for real vehicles)"
                )
            if now > next_check:
                next_check = now + 0.5
                if self.alive is not None and not self.alive():
                    raise LinkError(
                        "the built-in emulator exited (see sitl/emulator.log in the run directory)"
                    )
            self.poll(0.05)

    def run(self, flight: Any, on_tick: Callable[[], None]) -> None:
        s = self.engage()
        while True:
            start = self.clock.now()
            self.step = s
            tel0 = self.vehicles[0].tel
            assert tel0.step is not None
            self.t_us = tel0.step.t_us
            try:
                next(flight)
            except StopIteration:
                return
            self.send(lambda v, s=s: [cmds.step_ack(_ack_address(v), s)])  # after the step's setpoints
            self.ticks += 1
            self.tick_wall.append(self.clock.now() - start)
            on_tick()
            s = self.wait_step(s)

    def drain_until(self, done: Callable[[], bool], timeout_s: float) -> None:
        """Keep acknowledging steps (the emulator finishes its step before it can exit) until ``done()``."""
        last = self.step - 1  # the step that ended the flight was never acknowledged
        tels = [v.tel for v in self.vehicles]
        deadline = self.clock.now() + timeout_s
        while not done() and self.clock.now() < deadline:
            self.ingest()
            for v, t in zip(self.vehicles, tels, strict=True):
                if t.step is not None and t.step.step > last:
                    v.link.send([cmds.step_ack(_ack_address(v), t.step.step)])
            last = max([last] + [t.step.step for t in tels if t.step is not None])
            self.wait(0.02)


class RealtimeLoop(_Loop):
    """Ticks every T on the wall clock; records how late each tick started."""

    def __init__(self, vehicles: Sequence[VehicleIO], clock: Clock, period_s: float) -> None:
        super().__init__(vehicles, clock)
        self.period_s = period_s
        self.t0 = clock.now()
        self.lateness: list[float] = []
        """Per tick: start - scheduled start, s."""
        self.phase_of_tick: list[str] = []
        self.realign: float | None = None
        """Set by the formation: wall time of the next tick (aligns the ticks to the sensor epochs)."""
        self.sense: Callable[[], object] | None = None
        """Run at the start of every tick, before the links are read (the sensor bridge's measurements, which
        then arrive on the vehicles' feeds before the formation samples them)."""

    def flight_time(self) -> float:
        return self.clock.now() - self.t0

    def run(self, flight: Any, on_tick: Callable[[], None], phase: Callable[[], str]) -> None:
        t_next = self.clock.now()
        while True:
            while True:
                remaining = t_next - self.clock.now()
                if remaining <= 0:
                    break
                self.wait(remaining)  # drains the links that have data (all of them when polled)
            start = self.clock.now()
            self.lateness.append(start - t_next)
            if self.sense is not None:
                self.sense()
                self.ingest()  # every link: the feeds have no socket of their own in the selector
            else:
                self.poll(0.0)
            try:
                next(flight)
            except StopIteration:
                return
            self.phase_of_tick.append(phase())
            self.send()
            self.ticks += 1
            self.tick_wall.append(self.clock.now() - start)
            on_tick()
            if self.realign is not None:
                t_next, self.realign = self.realign, None
            else:
                t_next += self.period_s
            if self.clock.now() - t_next > self.period_s:
                t_next = self.clock.now()  # hopelessly behind (machine paused): restart the schedule here


class Formation:
    """The formation step of the flight: measurements from telemetry, the agents, the setpoints."""

    def __init__(
        self,
        loaded: LoadedMission,
        vehicles: Sequence[VehicleIO],
        agents: SwarmAgents,
        loop: LockstepLoop | RealtimeLoop,
        clock: Clock,
        child_cpu: Callable[[], float | None] | None = None,
        reference: tuple[float, float] | None = None,
        sysid_of: Callable[[int], int | None] | None = None,
    ) -> None:
        """``reference``: latitude and longitude (deg) of the display frame's origin (the built-in
        emulator's world origin); None: vehicle 1's home. ``sysid_of``: the system id of vehicle j (from 0),
        whose UWB ranges the agents take; None: the id its link learnt (every vehicle is in ``vehicles``)."""
        m = loaded.mission
        self.steps = m.steps
        self.period_us = int(round(m.period * 1e6))
        self.kind = m.controller.setpoint or loaded.profile.setpoint
        self.vehicles = vehicles
        self.agents = agents
        self.loop = loop
        self.clock = clock
        self.nbr, self.used = agents.params.nbr, agents.params.nbr_used
        self.epoch0: list[int] = []
        self.epochs: list[int] = []
        """Vehicle 1's epoch of every step run, vehicle µs (the truth is looked up there)."""
        self.peer: list[list[int | None]] = []
        self.wall_start = math.nan
        self.waited_start = math.nan
        self.waited_end = math.nan
        self.wall_end = math.nan
        self.cpu_start = math.nan
        self.cpu_end = math.nan
        self.child_cpu = child_cpu
        self.child_cpu_start: float | None = None
        self.child_cpu_end: float | None = None
        self.packets_start = 0
        self.packets_end = 0
        self.flight_t: list[float] = []
        """Flight time of every step run, s."""
        self.missing = {"delta": 0, "range": 0}
        """Measurements that should have been there but were not (each counts one vehicle-step)."""
        self.reference = reference
        n = len(vehicles)
        self.home_ne = np.full((n, 2), np.nan)
        """Each vehicle's home in the display frame (north, east), m, from HOME_POSITION."""
        self._pos = np.full((n, 2), np.nan)
        self._vel = np.full((n, 2), np.nan)
        self._alt = np.full(n, np.nan)
        self._vertical: list[tuple[float, float] | None] = [None] * n
        """Each vehicle's (z m, vz m/s) NED at its epoch, for autopilots that hold the altitude from it."""
        self.max_covariance = m.safety.max_covariance
        self._health_of: Any = None
        """The agents' state that _finite and _trace describe (health is computed once per step)."""
        self._finite: list[bool] = []
        self._trace: list[float] = []
        self.proximity = m.controller.collision is not None
        """The collision term needs each vehicle's proximity sensor (OBSTACLE_DISTANCE, 72 sectors)."""
        self.stops = [f for f in m.faults if f.kind == "controller_stopped"]
        self.fence = m.geofence
        """The mission's keep-in region, world frame (the display frame with the built-in emulator or a truth
        source), for telling a geofence failsafe from the others."""
        self.sysid_of = sysid_of or (lambda j: self.vehicles[j].link.sysid)
        self.start_wall: Callable[[], float | None] = lambda: None
        """Real time, agents in several processes: the Unix time at which the swarm's formation begins; step 0
        is then every vehicle's last sensor epoch before it (one clock grid: the same step on every agent)."""
        self._row = {v.index: r for r, v in enumerate(vehicles)}
        together = history.shared(v.tel for v in vehicles)
        self._history = None if together is None else together[0]
        """The vehicles' one history array (None: each has its own)."""
        self._rows = np.array([v.tel.row for v in vehicles], dtype=np.int64)
        shape = (n, self.nbr.shape[1], self.proximity)
        self._samples = [history.sample_buffers(*shape), history.sample_buffers(*shape)]
        self._turn = 0
        self._peers = np.full(self.nbr.shape, -1, dtype=np.int64)
        """Per vehicle and neighbour slot, the sysid whose range the agents take (-1: none); set by start()."""
        self.last_epochs: list[int] = []
        self.odometry_gap_s = np.zeros(n)
        """Per vehicle, s since its odometry was last there at its epoch (a vehicle without leaves: never open loop)."""
        self.sensed_start = 0
        """Ranging rounds and detections the swarm had when the formation started."""
        self.on_start: Callable[[], object] | None = None
        """Called when the formation starts (the sensor bridge starts its mission clock)."""

    def start(self) -> None:
        n = len(self.vehicles)
        homes = [v.tel.home for v in self.vehicles]
        ref = self.reference or ((homes[0].lat_deg, homes[0].lon_deg) if homes[0] is not None else None)
        for i, home in enumerate(homes):
            if home is not None and ref is not None:
                # The local frame's origin, not the home: ArduCopter moves its home to every arming place.
                self.home_ne[i] = home.origin_offset_m(*ref)
        self.peer = [
            [self.sysid_of(int(self.nbr[i, d])) if self.used[i, d] else None for d in range(self.nbr.shape[1])]
            for i in range(n)
        ]
        self._peers = np.array([[-1 if p is None else p for p in row] for row in self.peer], dtype=np.int64
                               ).reshape(self.nbr.shape)
        if isinstance(self.loop, LockstepLoop):
            self.epoch0 = [self.loop.t_us] * n
        else:
            self.epoch0 = [self._latest_epoch(v) for v in self.vehicles]
            agreed = self.start_wall()
            if agreed is not None:
                agreed -= self.clock.wall() - self.clock.now()  # on the clock the telemetry is stamped with
            for i, v in enumerate(self.vehicles):
                offset = v.tel.clock_offset_us
                if agreed is not None and offset is not None:
                    at = int((agreed - REALTIME_MARGIN_S) * 1e6 - offset)  # that instant on the vehicle's clock
                    self.epoch0[i] = min(self.epoch0[i], at - at % self.period_us)
            tel = self.vehicles[0].tel
            if tel.clock_offset_us is not None:
                # Tick when the epoch's data is in: a period after epoch 0 (on the wall clock) plus a margin.
                self.loop.realign = (
                    self.epoch0[0] + self.period_us + tel.clock_offset_us
                ) * 1e-6 + REALTIME_MARGIN_S
        self.sensed_start = self._sensed()
        if self.on_start is not None:
            self.on_start()
        self.wall_start = self.clock.now()
        self.waited_start = self.waited_end = getattr(self.loop, "waited_s", math.nan)
        self.cpu_start = time.process_time()
        self.packets_start = self._packets()
        if self.child_cpu is not None:
            self.child_cpu_start = self.child_cpu()

    def _packets(self) -> int:
        return sum(v.link.stats.packets_in + v.link.stats.packets_out for v in self.vehicles)

    def _latest_epoch(self, v: VehicleIO) -> int:
        tel = v.tel
        if tel.ranges:
            return tel.ranges[-1].t_us  # the sensors' epoch (the emulator's step boundary)
        if tel.detections:
            return tel.detections[-1].t_us
        return tel.positions[-1].t_us

    @property
    def tracking_est_m(self) -> float:
        """|mean_i p_hat_i0|, m: the tracking error as the agents see it (computed on demand)."""
        if not self.epochs:
            return math.nan
        est = self.agents.state.x[:, 0:2].mean(axis=0)
        return float(math.hypot(est[0], est[1]))

    def measurements(self, epochs: Sequence[int], active: np.ndarray | None = None) -> Measurements:
        """Each active vehicle's odometry delta, ranges and detection at its epoch (the others: NaN), sampled
        from the histories in one call (:func:`~swarmctl.link.history.sample`)."""
        n = len(self.vehicles)
        alive = np.ones(n, dtype=bool) if active is None else np.asarray(active, dtype=bool)
        at = np.asarray(epochs, dtype=np.int64)
        if self._history is not None:
            # Into arrays made once, two sets in turn: what the agents keep of a step (its proximity
            # reading) stays intact through the next one.
            self._turn ^= 1
            got = self._samples[self._turn]
            history.sample_into(self._history, self._rows, at, float(self.period_us), self._peers, alive,
                                self.proximity, *got)
        else:  # histories of their own: one call per vehicle
            parts = [history.sample(v.tel.history.f, np.array([v.tel.row]), at[i : i + 1], float(self.period_us),
                                    self._peers[i : i + 1], alive[i : i + 1], self.proximity)
                     for i, v in enumerate(self.vehicles)]
            got = tuple(np.concatenate([p[k] for p in parts]) for k in range(6)) + (sum(p[6] for p in parts),)
        delta, ranges, target, valid, prox, state, missing = got
        self.missing["delta"] += int(missing[0])
        self.missing["range"] += int(missing[1])
        # where the vehicles say they are, for the dashboard (the truth comes later)
        self._pos = self.home_ne + state[:, 0:2]
        self._vel = state[:, 3:5]
        self._alt = -state[:, 2]
        known = np.isfinite(state[:, 2]).tolist()
        z, vz = state[:, 2].tolist(), state[:, 5].tolist()
        self._vertical = [(z[i], vz[i]) if known[i] else None for i in range(n)]
        return Measurements(delta=delta, ranges=ranges, target=target, target_valid=valid,
                            proximity=prox if self.proximity else None)

    def _newest(self, ring: int) -> NDArray[np.float64]:
        """(n,) the newest sample time of ``ring`` per vehicle, its µs (-inf: none)."""
        if self._history is not None:
            return history.newest_times(self._history, self._rows, ring)
        return np.concatenate([history.newest_times(v.tel.history.f, np.array([v.tel.row]), ring)
                               for v in self.vehicles])

    def _sensed(self) -> int:
        """Ranging rounds and detections the swarm's histories ever took."""
        if self._history is not None:
            f, rows = self._history, self._rows
            return int(history.taken(f, rows, history.RNG).sum() + history.taken(f, rows, history.DET).sum())
        return sum(int(history.taken(v.tel.history.f, np.array([v.tel.row]), ring).sum())
                   for v in self.vehicles for ring in (history.RNG, history.DET))

    def _epochs(self, k: int) -> list[int]:
        """Each vehicle's epoch of step ``k``, its own µs. Lockstep: the emulator's step boundaries. Real time:
        the stamp of its newest sensor round, when it is about one period after the last epoch, else the last
        epoch plus a period. The sensors are stamped on the vehicle's clock (by its own modules, the emulator or
        the sensor bridge), which need not run at the wall clock's rate (PX4 SIH's lockstep clock ran 0.4-1.4 %
        slow on a loaded host): epochs of epoch0 + k T would then run ahead of the data and every measurement
        would go missing."""
        if k == 0 or not self.last_epochs or isinstance(self.loop, LockstepLoop):
            out = [t0 + k * self.period_us for t0 in self.epoch0]
        else:
            T = self.period_us
            out = []
            for last, t in zip(self.last_epochs, self._newest(history.RNG).tolist(), strict=True):
                out.append(int(t) if last + T // 2 < t <= last + T + T // 2 else last + T)
        self.last_epochs = out
        return out

    def step(self, k: int, active: Sequence[bool]) -> None:
        epochs = self._epochs(k)
        alive = np.asarray(active, dtype=bool)
        meas = self.measurements(epochs, alive)
        odometry = np.isfinite(meas.delta).all(axis=1)
        self.odometry_gap_s = np.where(odometry | ~alive, 0.0, self.odometry_gap_s + self.period_us * 1e-6)
        if k == SENSOR_GRACE_STEPS and self._sensed() == self.sensed_start:
            raise FlightAborted(
                f"no swarm sensors: no UWB range and no target detection reached any vehicle in the first "
                f"{SENSOR_GRACE_STEPS * self.period_us * 1e-6:g} s of the formation (real PX4 and ArduPilot make "
                "none: set sensors.source to px4_sih, ardupilot_sitl or give each vehicle a feed, docs/flying.md)")
        cmd = self.agents.step(meas, None if alive.all() else alive, visible=meas.target_valid, p=self._pos,
                               v=self._vel, alt=self._alt, p0=np.nan, v0=np.nan, wall=self.clock.wall())
        self.epochs.append(epochs[0])
        for i, v in enumerate(self.vehicles):
            if not alive[i]:
                continue
            stamp = epochs[i] // 1000
            ap, vertical = v.autopilot, self._vertical[i]
            if self.kind == "acceleration":
                spec = ap.acceleration_setpoint(cmd.accel[i], v.z_down_m, vertical, stamp, v.address)
            else:
                spec = ap.velocity_setpoint(cmd.velocity[i], v.z_down_m, vertical, stamp, v.address)
            v.outbox.append(spec)
        self.flight_t.append(self.loop.flight_time())
        self.wall_end = self.clock.now()
        self.waited_end = getattr(self.loop, "waited_s", math.nan)
        self.cpu_end = time.process_time()
        self.packets_end = self._packets()
        if k == self.steps - 1 and self.child_cpu is not None:
            self.child_cpu_end = self.child_cpu()


    def health(self, i: int) -> str | None:
        state = self.agents.state
        if self._health_of is not state:  # once per step for the whole batch, not per vehicle
            self._health_of = state
            self._finite = np.isfinite(state.x).all(axis=1).tolist()
            self._trace = np.trace(state.cov, axis1=1, axis2=2).tolist()
        row = self._row[i]  # vehicle index -> the agent batch's row (they differ on a companion computer)
        if not self._finite[row]:
            return "non-finite target estimate"
        trace = self._trace[row]
        if not trace <= self.max_covariance:  # NaN fails too
            return f"target covariance trace {trace:.3g} m^2 above {self.max_covariance:g}"
        return None

    def closest(self) -> tuple[float, int, int] | None:
        return closest_pair(np.column_stack([self._pos, self._alt]))  # the vehicles' own reports

    def odometry_gap(self, i: int) -> float:
        return float(self.odometry_gap_s[self._row[i]])

    def outside_fence(self, i: int) -> bool:
        pos, alt = self._pos[i], float(self._alt[i])
        if self.fence is None or not (np.isfinite(pos).all() and math.isfinite(alt)):
            return False
        return self.fence.outside(float(pos[0]), float(pos[1]), alt)

    def stopped(self, k: int) -> frozenset[int]:
        t = k * self.period_us * 1e-6
        return frozenset(f.vehicle - 1 for f in self.stops
                         if f.at <= t + 1e-9 and (f.restarts_at is None or t + 1e-9 < f.restarts_at))


def drive(loop: LockstepLoop | RealtimeLoop, flight: Flight, on_tick: Callable[[], None]) -> SwarmctlError | None:
    """Run the flight's sequence on ``loop`` (the collector kept quiet); returns the loop's own failure, if any
    (the sequence's failures are ``flight.error``)."""
    gen = flight.run()
    try:
        with quiet_collector():
            if isinstance(loop, LockstepLoop):
                loop.run(gen, on_tick)
            else:
                loop.run(gen, on_tick, lambda: flight.phase)
    except SwarmctlError as exc:  # the loop itself failed: no more ticks, nothing more can be flown
        flight.event("error", kind="error", message=str(exc))
        gen.close()
        return exc
    return None


def idle_measurements(params: AgentParams, proximity: bool) -> Measurements:
    """A batch's measurements of a step with nothing measured (to load a compiled engine)."""
    b, d = params.batch, params.nbr.shape[1]
    return Measurements(
        delta=np.zeros((b, 2)),
        ranges=np.full((b, d), np.nan),
        target=np.full((b, 2), np.nan),
        target_valid=np.zeros(b, dtype=bool),
        proximity=np.full((b, PROXIMITY_SECTORS, 2), np.nan) if proximity else None,
    )


def _fill_truth(
    agents: SwarmAgents, truth: dict[str, np.ndarray], epochs: Sequence[int], period_us: int
) -> dict[str, Any]:
    """Copy the world's truth at the recorded steps' epochs into the recorder; returns alignment facts.

    The emulator's truth has a row at every step boundary of its clock (``step``), which a lockstep epoch is.
    The sensor bridge's has a row per tick, stamped on vehicle 1's clock (``t_us``), which need not fall on
    the epochs (a tick it skipped, a clock that drifts): its positions and velocities are interpolated at each
    epoch, the rest taken from the nearest row within half a period."""
    rec = agents.rec
    count = rec.count
    at = np.asarray(epochs[:count], dtype=np.float64)
    if "t_us" in truth:
        stamps = np.asarray(truth["t_us"], dtype=np.float64)
        if count == 0 or len(stamps) < 2 or at[0] < stamps[0] - period_us / 2 or at[-1] > stamps[-1] + period_us / 2:
            return {"ground_truth": False, "missing_steps": count}
        after = np.clip(np.searchsorted(stamps, at), 1, len(stamps) - 1)
        r = np.where(at - stamps[after - 1] <= stamps[after] - at, after - 1, after)
        far = int((np.abs(stamps[r] - at) > period_us / 2).sum())

        def interp(name: str) -> NDArray[np.float64]:
            x = np.asarray(truth[name], dtype=np.float64)
            flat = x.reshape(len(stamps), -1)
            out = np.column_stack([np.interp(at, stamps, flat[:, c]) for c in range(flat.shape[1])])
            return out.reshape((count, *x.shape[1:]))

        p, v, p0, v0 = interp("p"), interp("v"), interp("p0"), interp("v0")
        extra: dict[str, Any] = {"steps_without_a_truth_row": far}
    else:  # the emulator's: by its step, every period_us of its clock
        index = {int(s): row for row, s in enumerate(truth["step"])}
        rows = [index.get(int(round(t / period_us))) for t in epochs[:count]]
        if count == 0 or any(row is None for row in rows):
            return {"ground_truth": False, "missing_steps": sum(row is None for row in rows)}
        r = np.array(rows, dtype=np.int64)
        p, v, p0, v0 = truth["p"][r], truth["v"][r], truth["p0"][r], truth["v0"][r]
        extra = {}
    rec.arrays["p"][:count] = p[..., :2]  # world x = north, y = east
    rec.arrays["alt"][:count] = -p[..., 2]
    rec.arrays["v"][:count] = v[..., :2]
    rec.arrays["p0"][:count] = p0
    rec.arrays["v0"][:count] = v0
    offset = truth["mission_step"][r] - np.arange(count)
    seen = rec.arrays["visible"][:count] > 0.5
    return {
        "ground_truth": True,
        "target_clock_offset_steps": sorted({int(x) for x in offset}),
        "visibility_mismatches": int((seen != truth["visible"][r]).sum()),
        **extra,
    }


def _links_of(loaded: LoadedMission, run_dir: Path | None, clock: Clock) -> list[Link]:
    """Every vehicle's link (its ``vehicles.fleet`` url), with its sensor feed beside it where it has one."""
    signing = mission_signing(loaded.mission.security, loaded.path)  # MAVLink 2 signing (docs/safety.md)
    links: list[Link] = []
    try:
        for i, v in enumerate(loaded.fleet):
            if v.url is None:
                raise ConfigError("an external vehicle needs a url", source=str(loaded.path), key="vehicles.fleet")
            tlog = None if run_dir is None else run_dir / f"vehicle{i + 1}.tlog"
            link = open_link(v.url, sysid=v.sysid, tlog=tlog, wall_clock=clock.wall, signing=signing)
            if v.feed is not None:
                try:
                    feed = open_link(v.feed, sysid=v.sysid, wall_clock=clock.wall)
                except LinkError:
                    link.close()
                    raise
                links.append(WithFeed(link, feed))
            else:
                links.append(link)
    except LinkError as exc:
        for done in links:
            done.close()
        raise LinkError(str(exc), vehicle=len(links) + 1) from None
    return links


def hold_in_place(vehicles: Sequence[VehicleIO]) -> None:
    """Ask every vehicle to hold where it is (PX4 Hold), once, without waiting: the operator aborted."""
    for v in vehicles:
        try:
            v.link.send([cmds.command_long(v.address, v.autopilot.set_mode(v.autopilot.hold_mode))])
        except (OSError, SwarmctlError):
            pass  # best effort: a vehicle we cannot reach runs into its offboard-loss failsafe


def loop_stats(loop: LockstepLoop | RealtimeLoop, period_s: float) -> dict[str, Any]:
    work = np.array(loop.tick_wall) if loop.tick_wall else np.zeros(1)
    out: dict[str, Any] = {
        "ticks": loop.ticks,
        "mean_tick_work_s": round(float(work.mean()), 6),
        "max_tick_work_s": round(float(work.max()), 6),
    }
    if isinstance(loop, RealtimeLoop) and loop.lateness:
        late = np.array(loop.lateness[: len(loop.phase_of_tick)])
        formation = (
            late[np.array([ph == "formation" for ph in loop.phase_of_tick], dtype=bool)]
            if len(late)
            else late
        )
        for name, values in (("all", late), ("formation", formation)):
            if values.size:
                out[name] = {
                    "ticks": int(values.size),
                    "max_late_s": round(float(values.max()), 6),
                    "p99_late_s": round(float(np.quantile(values, 0.99)), 6),
                    "mean_late_s": round(float(values.mean()), 6),
                    "later_than_period": int((values > period_s).sum()),
                }
    return out


def _type_counts(vehicles: Sequence[VehicleIO]) -> dict[str, int]:
    out: dict[str, int] = {}
    for v in vehicles:
        for kind, count in v.tel.counts.items():
            out[kind] = out.get(kind, 0) + count
    return dict(sorted(out.items()))


EXPECTED_UNASKED = frozenset({
    "HEARTBEAT", "COMMAND_ACK", "STATUSTEXT", "PARAM_VALUE", "HOME_POSITION", "AUTOPILOT_VERSION", "UWB_RANGE",
    "UWB_RANGE_SET", "TARGET_DETECTION", "OBSTACLE_DISTANCE", "SWARM_STEP", "SWARM_STEP_ACK"})
"""Messages that come without a stream request: answers, texts, the swarm sensors, the lockstep clock."""


def _unrequested(by_type: dict[str, int], streams_hz: Sequence[tuple[int, float]], wall_s: float) -> dict[str, Any]:
    """The telemetry the vehicles sent though the stream plan did not ask for it (PX4 keeps about 95 messages/s of
    streams that SET_MESSAGE_INTERVAL does not turn off), counted: ``unrequested_by_type`` and its rate."""
    dialect = swarm_mavlink.load()
    asked = {dialect.mavlink_map[mid].msgname for mid, hz in streams_hz if hz > 0 and mid in dialect.mavlink_map}
    extra = {k: c for k, c in by_type.items() if k not in asked and k not in EXPECTED_UNASKED}
    return {"unrequested_by_type": extra,
            "unrequested_per_s": round(sum(extra.values()) / wall_s, 1) if wall_s > 0 else None}


def _merge_events(
    flight: Flight, monitor: list[dict[str, Any]], formation: Formation
) -> list[dict[str, Any]]:
    """Flight events and the monitors' (their ``t`` becomes ``mission_t``), by flight time."""
    out = list(flight.events)
    for ev in monitor:
        k = int(ev["step"])
        moved = {
            "t": round(formation.flight_t[k], 6) if k < len(formation.flight_t) else None,
            "mission_t": ev["t"],
            **{key: v for key, v in ev.items() if key != "t"},
        }
        out.append(moved)
    return sorted(out, key=lambda e: (e["t"] is None, e["t"] or 0.0))


def flight_config(loaded: LoadedMission) -> FlightConfig:
    """The sequence's settings from the mission's ``safety`` section and the profile's ``failsafe``."""
    safety, failsafe = loaded.mission.safety, loaded.profile.failsafe
    return FlightConfig(
        failsafe_params=() if failsafe is None else tuple(failsafe.px4_params().items()),
        heartbeat_timeout_s=safety.heartbeat_timeout,
        telemetry_timeout_s=safety.telemetry_timeout,
        rejoin=safety.rejoin,
        hard_separation_m=safety.hard_separation,
    )


def vehicle_profiles(loaded: LoadedMission) -> list[VehicleProfile]:
    """Each vehicle's profile: its ``vehicles.fleet`` entry's, else the mission's."""
    n = loaded.mission.vehicles.count
    return [v.profile for v in loaded.fleet] if len(loaded.fleet) == n else [loaded.profile] * n


def own_failsafe(
    loaded: LoadedMission, profile: VehicleProfile, autopilot: Autopilot
) -> tuple[tuple[str, int | float], ...] | None:
    """A vehicle's failsafe parameters when they are not the flight's (a PX4 of the mission's profile: None)."""
    if autopilot.name == "px4" and profile is loaded.profile:
        return None
    return () if profile.failsafe is None else tuple(autopilot.failsafe_params(profile.failsafe).items())


def run_fly(
    loaded: LoadedMission,
    run_dir: Path | None = None,
    *,
    overrides: dict[str, Any] | None = None,
    realtime: bool = False,
    stop: threading.Event | None = None,
    clock: Clock | None = None,
    progress: Progress | None = None,
    engine: str = "auto",
    config: FlightConfig | None = None,
    port_rng: random.Random | None = None,
    dashboard: DashboardOptions | None = None,
    shared_port: bool = False,
    on_output_failure: Callable[[Path, OSError], None] | None = None,
) -> FlyResult:
    """Fly ``loaded`` over MAVLink (see the module docstring) and write the run directory.

    ``stop`` (set it on Ctrl-C) lands every vehicle and ends the run early; ``clock`` is injected for
    tests; ``config`` overrides the sequence's timeouts (its ``streams_hz`` empty: the default plan);
    ``dashboard`` says where the rerun dashboard goes (default: ``dashboard.rrd`` in ``run_dir``).
    ``shared_port``: the built-in emulator's vehicles share one UDP port, as on a swarm radio network
    (:mod:`swarmctl.link.network`; a ground HEARTBEAT then reaches every vehicle), else each has its
    own as in PX4 SITL.
    A file of the run directory that cannot be written (a full disk) never stops the flight's control: it is
    reported once to ``on_output_failure(path, error)``, and the flight goes on or lands every vehicle as
    ``safety.on_output_failure`` says; ``FlyResult.outputs_lost`` is what the end could not write either.
    Returns the metrics and how the flight ended; raises ConfigError for settings fly cannot use and
    LinkError when the links cannot be opened. A KeyboardInterrupt (second Ctrl-C) kills the
    emulator child and propagates at once.
    """
    m = loaded.mission
    n = m.vehicles.count
    clock = clock or MonotonicClock()
    stop = stop or threading.Event()
    external = m.vehicles.external
    # Crazyflies fly through cflib on the wall clock (it has no lockstep): real ones always, the emulator's
    # Crazyflie personality in real time; lockstep keeps the PX4 stand-in with the Crazyflie's limits.
    cflib = loaded.profile.autopilot == "crazyflie" and (external or realtime)
    realtime = realtime or cflib
    for i, fault in enumerate(m.faults):
        if fault.kind in HEADLESS_ONLY or external:
            where = "real vehicles" if external else (
                "the emulator (over MAVLink a vehicle without odometry leaves the formation and holds)")
            raise ConfigError(f"{fault.kind} cannot be injected into {where}; use swarmctl sim",
                              source=str(loaded.path), key=f"faults[{i}].kind")
    if run_dir is not None:
        run_dir.mkdir(parents=True, exist_ok=True)
    _, rng_comms, agent_seed = seeds(m.seed)
    agents = SwarmAgents(loaded, rng_comms, agent_seed, m.steps, engine)
    flight_ref: list[Flight] = []

    def output_failed(path: Path, exc: OSError) -> None:
        if on_output_failure is not None:
            on_output_failure(path, exc)
        if m.safety.on_output_failure == "land" and flight_ref:
            flight_ref[0].request_landing(f"cannot write {path.name} ({exc.strerror or exc})")

    out = RunOutput(loaded, agents, run_dir, overrides, dashboard or DashboardOptions(), clock.wall, mavlink=True,
                    realtime=realtime, on_output_failure=output_failed)
    # A compiled engine loads in the first call: do it now, not in the first formation step.
    if progress is not None and agents.engine_name == "compiled":  # numba compiles once, then caches
        progress(FlyStatus(LOADING_PHASE, 0.0, -1, m.steps, math.nan, math.nan, ()))
    agents.warm_up(idle_measurements(agents.params, m.controller.collision is not None))
    history.warm_up()  # the measurements' sampling (Formation.measurements)
    child: EmulatorProcess | None = None
    bridge: SensorBridge | None = None
    wall_start = clock.now()
    # The emulator's files (its log, the truth) are written outside the run directory and copied in at the end:
    # a run directory on a full disk must not stop the vehicles' stand-in, nor lose the truth.
    tmp = tempfile.TemporaryDirectory(prefix="swarmctl-fly-")
    work = Path(tmp.name)
    try:
        if cflib:
            child = None if external else CrazyflieProcess(loaded, work, rng=port_rng)
            links = open_fleet(loaded, run_dir, clock.wall) if child is None else child.start(
                run_dir=run_dir, wall_clock=clock.wall)
        elif external:
            links = _links_of(loaded, run_dir, clock)
            if m.sensors.source != "world":
                bridge = open_bridge(loaded, [v.sysid or v.id for v in loaded.fleet], clock.wall)
        else:
            child = EmulatorProcess(loaded, work, lockstep=not realtime, rng=port_rng, shared_port=shared_port)
            links = child.start(open_child_link(run_dir, clock.wall))
    except BaseException:
        out.close()
        tmp.cleanup()
        raise
    closers: list[Callable[[], None]] = [link.close for link in links]
    if bridge is not None:
        closers.append(bridge.close)
    vehicles: list[VehicleIO] = []
    for link in links:
        out.add_flusher(link.flush)
        if link.tlog is not None:
            link.tlog.on_failure = out.failures
    try:
        # The vehicles with link: mavsdk get MAVSDK on their link, connected before the flight starts.
        links, close_mavsdk = mavsdk_backend.attach(loaded, links, lockstep=not realtime)
        closers.append(close_mavsdk)
        own = (GROUND_SYSID, GROUND_COMPID)
        altitudes = m.altitudes(loaded.profile.altitude)
        profiles = vehicle_profiles(loaded)
        autopilots = [for_vehicle(p) for p in profiles]
        swarm_history = history.History(n)  # one array: the formation step samples the whole swarm in one call
        vehicles = [
            VehicleIO(i, links[i], VehicleTelemetry(f"vehicle {i + 1}", own, autopilots[i], swarm_history, i),
                      altitudes[i], autopilots[i], own_failsafe(loaded, profiles[i], autopilots[i]))
            for i in range(n)
        ]
        for v in vehicles:
            if isinstance(v.link, MavlinkLink):  # not one MAVSDK drives: it needs every message
                v.link.route_hot(v.tel)
        cfg = config or flight_config(loaded)
        if not cfg.streams_hz:
            cfg = dataclasses.replace(cfg, streams_hz=stream_plan(REALTIME_POSITION_HZ if realtime else 10.0))
        loop: LockstepLoop | RealtimeLoop
        if realtime:
            loop = RealtimeLoop(vehicles, clock, m.period)
            if bridge is not None:
                loop.sense = lambda: bridge.step(clock.wall())
        else:
            loop = LockstepLoop(vehicles, clock, alive=child.alive if child is not None else None)
        closers.append(loop.close)
        origin = m.sensors.origin
        formation = Formation(
            loaded, vehicles, agents, loop, clock, child_cpu=child.cpu_now if child else None,
            reference=(EmulatorConfig.ref_lat_deg, EmulatorConfig.ref_lon_deg) if not external
            else (origin.lat, origin.lon) if bridge is not None and origin is not None else None,
        )
        if bridge is not None:
            formation.on_start = bridge.start_mission
        flight = Flight(vehicles, clock, loop.flight_time, formation, stop, cfg, on_event=out.event)
        flight_ref.append(flight)
        sim0: list[float] = []
        wall0: list[float] = []
        """Flight and wall clocks at the first tick (the flight proper starts there)."""

        rows: list[Any] = [(), -math.inf]
        """The vehicle table and the flight time it was made (rebuilt twice a flight second)."""

        output_budget = math.inf if realtime else OUTPUT_BUDGET_S

        def on_tick() -> None:
            now = clock.now()
            if not sim0:
                sim0.append(loop.flight_time())
                wall0.append(now)
            out.poll(budget_s=output_budget)
            if loop.flight_time() - rows[1] >= 0.5:
                rows[:] = [vehicle_rows(vehicles, now, cfg), loop.flight_time()]
                out.status(status_markdown(rows[0]), max(0, out.sent - 1))
            if progress is not None:
                k = flight.formation_step
                elapsed = now - formation.wall_start if k >= 0 else math.nan
                rtf = (k + 1) * m.period / elapsed if k >= 0 and elapsed > 0 else math.nan
                eta = (m.steps - k - 1) * m.period / rtf if k >= 0 and rtf > 0 else math.nan
                progress(FlyStatus(flight.phase, loop.flight_time(), k, m.steps, rtf, formation.tracking_est_m,
                                   tuple(v.tel.mode or "?" for v in vehicles), rows[0], eta))

        loop_error = drive(loop, flight, on_tick)
        sim_end, wall_end = loop.flight_time(), clock.now()
        out.poll(force=True)  # every live row out before the truth overwrites the recorder
        if child is not None:
            if isinstance(loop, LockstepLoop) and loop_error is None:
                child.request_stop()
                loop.drain_until(child.reap, timeout_s=10.0)
            child.stop()
    except BaseException as exc:  # a second Ctrl-C, or a bug: stop the emulator now (it would go with us anyway)
        if isinstance(exc, KeyboardInterrupt):
            hold_in_place(vehicles)
        if child is not None:
            child.kill()
        out.close()  # what was recorded so far stays readable
        if run_dir is not None:
            _keep_emulator_files(work, run_dir / "sitl", out.failures)
        tmp.cleanup()
        raise
    finally:
        for close in reversed(closers):
            close()
    error = loop_error or flight.error
    interrupted = stop.is_set()

    truth_info: dict[str, Any] = {"ground_truth": False}
    noise = None
    if child is not None and child.truth_path.exists():
        from sitl.mavlink.world_sensors import load_truth, truth_noise

        truth = load_truth(child.truth_path)
        truth_info = _fill_truth(agents, truth, formation.epochs, formation.period_us)
        noise = truth_noise(truth)
    elif bridge is not None:
        truth = bridge.truth()
        bridge.save_truth(work / "truth.npz")  # copied into the run directory below
        truth_info = _fill_truth(agents, truth, formation.epochs, formation.period_us)
        noise = bridge.sensors.noise
        truth_info["sensor_bridge"] = {"source": m.sensors.source, "ticks": bridge.k, "skipped": bridge.skipped,
                                       "messages": bridge.sent}
    if run_dir is not None:
        _keep_emulator_files(work, run_dir / "sitl", out.failures)
    tmp.cleanup()
    steps = agents.rec.count
    formation_wall = formation.wall_end - formation.wall_start if steps else 0.0
    transport = "crazyflie-realtime" if cflib else "mavlink-realtime" if realtime else "mavlink-lockstep"
    metrics, series, arrays, monitor = run_metrics(
        loaded, agents, transport=transport, wall_s=formation_wall, ground_truth=truth_info["ground_truth"],
        noise=noise,
    )
    # The live monitor sent its events as they happened; the separation's need the truth, known only now.
    events = _merge_events(flight, out.monitor + [ev for ev in monitor if ev["event"] == "unsafe"], formation)
    sim_total = sim_end - (sim0[0] if sim0 else sim_end)
    wall_total = wall_end - (wall0[0] if wall0 else wall_start)
    packets_in = sum(v.link.stats.packets_in for v in vehicles)
    packets_out = sum(v.link.stats.packets_out for v in vehicles)
    metrics["ground_truth"] = truth_info.pop("ground_truth")
    metrics["flight"] = {
        "completed": error is None,
        "error": None if error is None else str(error),
        "interrupted": interrupted,
        "phase": flight.phase,
        "formation_steps": steps,
        "sim_s": round(sim_total, 6),
        "wall_s": round(wall_total, 6),
        "realtime_factor": round(sim_total / wall_total, 3) if wall_total > 0 else None,
        "missing_measurements": formation.missing,
        **truth_info,
    }
    formation_packets = formation.packets_end - formation.packets_start
    metrics["mavlink"] = {
        "packets_in": packets_in,
        "packets_out": packets_out,
        "formation_packets_per_s": round(formation_packets / formation_wall, 1)
        if formation_wall > 0
        else None,
        "foreign_dropped": sum(v.link.stats.foreign for v in vehicles),
        "by_type": _type_counts(vehicles),
        **_unrequested(_type_counts(vehicles), cfg.streams_hz, wall_total),
    }
    child_cpu = None
    if formation.child_cpu_start is not None and formation.child_cpu_end is not None:
        child_cpu = round(formation.child_cpu_end - formation.child_cpu_start, 6)
    metrics["cpu"] = {
        "swarmctl_formation_s": round(formation.cpu_end - formation.cpu_start, 6) if steps else None,
        "emulator_formation_s": child_cpu,
        "emulator_total_s": None if child is None or child.cpu_s is None else round(child.cpu_s, 6),
        # Lockstep: the wall time swarmctl waited for the emulator's steps in the formation (their work and the
        # transport both ways; its own intake of their datagrams aside). Its CPU time includes the polling part
        # of those waits (SPIN_S).
        "swarmctl_waiting_formation_s": round(formation.waited_end - formation.waited_start, 6)
        if steps and isinstance(loop, LockstepLoop) else None,
    }
    metrics["loop"] = loop_stats(loop, m.period)
    if metrics["ground_truth"]:
        out.finish(metrics, series=series, arrays=arrays, events=events)
    else:
        out.finish(metrics, events=events)
    return FlyResult(
        metrics=metrics,
        series=series,
        arrays=arrays,
        events=events,
        run_dir=run_dir,
        outputs_lost=out.failures.lost(),
        error=error,
        interrupted=interrupted,
    )


def _engage_problem(vehicles: Sequence[VehicleIO], seen: Sequence[tuple[int, int]], timeout_s: float) -> str:
    """What a lockstep start waited for and did not get, per vehicle: no SWARM_STEP at all (the emulator is not
    up, not in lockstep, or not on this port), a step not repeated (the emulator does not wait for us), or
    different steps on different links."""
    silent, moving, steps = [], [], set()
    for v, (_, repeats) in zip(vehicles, seen, strict=True):
        t = v.tel
        if t.step is None:
            silent.append(f"vehicle {v.vid}")
        else:
            steps.add(t.step.step)
            if t.step_repeats <= repeats:
                moving.append(f"vehicle {v.vid}")
    parts = []
    if silent:
        parts.append(f"no SWARM_STEP from {', '.join(silent)} (is the emulator running, on these ports, in lockstep "
                     "mode? real vehicles: --realtime)")
    if moving:
        parts.append(f"{', '.join(moving)} never repeated a step (the emulator does not wait for this client)")
    if len(steps) > 1:
        parts.append(f"the links are at different steps {sorted(steps)}")
    return (f"lockstep start: waited {timeout_s:g} s for every vehicle's SWARM_STEP to repeat, the sign that the "
            f"emulator waits for this client: " + "; ".join(parts or ["no step heard twice on every link"]))


def _keep_emulator_files(work: Path, dest: Path, failures: OutputFailures) -> None:
    """Copy the emulator's files (``emulator.log``, ``truth.npz``, its mission copy) into the run directory."""
    import shutil

    for src in sorted(p for p in work.iterdir() if p.is_file()):
        target = dest / src.name

        def copy(src: Path = src, target: Path = target) -> None:
            dest.mkdir(exist_ok=True)
            shutil.copyfile(src, target)

        failures.attempt(target, copy)
