"""``swarmctl agent``: one vehicle's agent on its companion computer (docs/deploy.md).

The agent runs the same flight sequence (:mod:`.flight`) and formation step (:class:`.fly.Formation`)
as ``swarmctl fly``, for its own vehicle only: its own MAVLink link to its autopilot, its own sensors
(UWB ranges and target detections from that link), and one agent of the core. Its neighbours'
messages come over the swarm network (:mod:`swarmctl.link.mesh`) instead of the in-process bus; there
is no central process.

* :class:`MeshBus` is the agent's bus: each step it sends its message to the agents that listen to it
  and waits (lockstep: up to ``comms.mesh.step_wait`` of wall time; real time: a share of the period)
  for its neighbours' messages of the same step. A neighbour that misses a step is not waited for again
  until it is heard, so a dead agent costs its neighbours one wait, and the core's staleness rules
  (bypass edges, phase ages) close the formation around it.
* :class:`StartBarrier`: before arming, and again before the switch to Offboard, every agent announces
  that it is ready and relays what it heard (AGENT_READY, a bitmask of the swarm); the first agent that
  knows all are ready sets the start a few periods ahead, and that start spreads with the bitmask, so
  every agent arms, and switches to Offboard (its formation step 0 follows), at the same flight time.
  In lockstep that is the emulator's clock; in real time the wall clock, which must be synchronised
  (NTP, PTP).
* :class:`PartWriter`: the agent's run-directory part ``agent-<id>/`` (events, the recorder's arrays,
  its tlog); ``swarmctl report RUN_DIR`` merges the parts of one flight (:func:`merge_parts`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import select
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sitl.mavlink.config import EmulatorConfig

from ..config.loader import LoadedMission
from ..config.mission import HEADLESS_ONLY
from ..core import graph
from ..core.agent import AgentParams
from ..core.messages import SENDER, STAMP, AgentMessage, Inbox, empty_messages, plausible
from ..errors import ConfigError, LinkTimeout, SwarmctlError
from ..link import history
from ..link.autopilot import for_vehicle
from ..link.base import GROUND_COMPID, GROUND_SYSID
from ..link.feed import WithFeed
from ..link.mavlink_link import open_link
from ..link.mesh import Mesh, PeerTable, chunks_at, state_specs
from ..link.signing import mission_signing
from ..link.telemetry import VehicleTelemetry
from ..rundir.writer import FLUSH_S, resolved_mission, write_mission
from .clock import Clock, MonotonicClock
from .flight import Flight, FlightConfig, Tick, VehicleIO, stream_plan
from .fly import (
    REALTIME_MARGIN_S,
    REALTIME_POSITION_HZ,
    Formation,
    LockstepLoop,
    RealtimeLoop,
    drive,
    flight_config,
    hold_in_place,
    idle_measurements,
    loop_stats,
    own_failsafe,
)
from .params import agent_params
from .run import SwarmAgents, run_metrics
from .sim import seeds

SITL_BASE_PORT = 14540
"""Without a URL, agent K reaches vehicle K of ``swarmctl sitl`` on udpin:127.0.0.1:14540 + K - 1."""
REALTIME_MESH_WAIT = 0.3
"""Real time: share of the period an agent waits for its neighbours' messages of the step."""
AGENT_FAULTS = ("controller_stopped",)
"""Faults an agent injects itself; the others belong to the emulator's world (``swarmctl sitl``)."""
PART_PREFIX = "agent-"


def sysid_of(loaded: LoadedMission, j: int) -> int:
    """System id of vehicle j (from 0): its ``vehicles.fleet`` sysid, else j + 1 (the emulator's)."""
    sysid = loaded.fleet[j].sysid
    return sysid if sysid is not None else j + 1


def listeners(params: AgentParams, j: int) -> list[int]:
    """The vehicles whose agents hold agent j in a neighbour slot (graph edges and bypass edges)."""
    return sorted({int(i) for i, d in zip(*np.nonzero(params.nbr_used), strict=True) if params.nbr[i, d] == j})


class MeshBus:
    """The bus of one companion-side agent (``exchange(outbox, alive) -> inbox``, as :class:`.bus.Bus`).

    Parameters
    ----------
    mesh
        The agent's end of the swarm network.
    params
        The agent's parameters (a batch of one).
    clock
        Wall clock (the waits).
    wait_s
        Longest wait for the neighbours' messages of a step, s.
    chunks_per_step
        AGENT_PHASES sent per step (None: the whole table).
    on_ready
        Called with (vehicle index, frame) for every AGENT_READY (the start barrier's).
    """

    def __init__(self, mesh: Mesh, params: AgentParams, *, clock: Clock, wait_s: float,
                 chunks_per_step: int | None = None, on_ready: Callable[[int, Any], None] | None = None,
                 check: Callable[[AgentMessage], np.ndarray] = plausible) -> None:
        self.mesh, self.clock, self.wait_s = mesh, clock, wait_s
        self.n_total = params.n_total
        self.per_step = chunks_per_step
        self.nbr, used = params.nbr[0], params.nbr_used[0]
        self.slots = [d for d in range(used.shape[0]) if used[d]]
        self.senders = sorted({int(self.nbr[d]) for d in self.slots})
        self.table = PeerTable(self.n_total, self.senders)
        self.inbox: Inbox = empty_messages((1, used.shape[0]), self.n_total)
        self.on_ready = on_ready
        self._check = check
        self.silent: set[int] = set()
        """Neighbours that missed a step: not waited for until they are heard again (in the step before)."""
        self.sent = 0
        self.delivered = 0
        self.rejected_implausible = 0
        self.rejected_stale = 0
        self.waited_s = 0.0
        """Wall time spent waiting for neighbours, s."""

    def pump(self) -> None:
        """Take whatever arrived (never blocks)."""
        for j, frame in self.mesh.drain():
            if frame.get_type() == "AGENT_READY":
                if self.on_ready is not None:
                    self.on_ready(j, frame)
            elif j in self.table.chunk_step:
                self.table.take(j, frame)

    def _complete(self, j: int, k: int) -> bool:
        return self.table.complete(j, k, chunks_at(k, self.n_total, self.per_step, j))

    def exchange(self, outbox: AgentMessage, alive: np.ndarray | None = None) -> Inbox:
        """Send this step's message; wait for the neighbours' of the same step; return the inbox (1, D)."""
        row = outbox.data[0]
        k = int(row[STAMP])
        me = int(row[SENDER])
        self.mesh.send(state_specs(row, self.n_total, chunks_at(k, self.n_total, self.per_step, me)))
        self.sent += len(self.slots)
        start = self.clock.now()
        deadline = start + self.wait_s
        self.pump()
        # Heard in the last step: alive (in real time its messages may come a little late), wait for it again.
        heard = self.table.heard
        self.silent = {j for j in self.silent if heard.get(j, -1) < k - 1}
        waiting = [j for j in self.senders if j not in self.silent]
        while True:
            self.pump()
            waiting = [j for j in waiting if not self._complete(j, k)]
            remaining = deadline - self.clock.now()
            if not waiting or remaining <= 0:
                break
            select.select([self.mesh.fileno()], [], [], remaining)
        self.waited_s += self.clock.now() - start
        self.silent.update(waiting)
        data = self.inbox.data.copy()
        for d in self.slots:
            got = self.table.rows.get(int(self.nbr[d]))
            if got is None or got[STAMP] == data[0, d, STAMP]:
                continue  # nothing new from that neighbour
            if got[STAMP] < data[0, d, STAMP]:
                self.rejected_stale += 1
                continue
            if not self._check(AgentMessage(got[None], self.n_total))[0]:
                self.rejected_implausible += 1
                continue
            data[0, d] = got
            self.delivered += 1
        self.inbox = AgentMessage(data, self.n_total)
        return self.inbox


PHASE_CODES = {"arm": 1, "offboard": 2}
FORMATION_LEAD_S = 0.8
"""Real time: the formation begins this long after the Offboard start (the switch streams setpoints for
``offboard_stream_s`` = 0.5 s, then waits a tick or two for its acknowledgement; the emulator's mission
clock starts once every vehicle is in Offboard, so the world leads the formation by about a step)."""


class StartBarrier:
    """Every agent of the swarm at the same phase before any goes on (see the module docstring).

    Parameters
    ----------
    mesh
        Where AGENT_READY goes (to this agent's listeners; they relay it on).
    me, n
        This agent's vehicle index and the swarm size.
    now
        The shared time base, s: the emulator's flight time in lockstep, Unix time in real time.
    lead_s
        How far ahead of the moment all are known ready the phase starts (longer than the time the
        news takes to cross the graph).
    timeout_s
        Wall time after which a missing agent fails the barrier.
    clock
        Wall clock.
    pump
        Takes the mesh's arrivals (the bus's :meth:`MeshBus.pump`).
    """

    def __init__(self, mesh: Mesh, me: int, n: int, *, now: Callable[[], float], lead_s: float, timeout_s: float,
                 clock: Clock, pump: Callable[[], None], realtime: bool = False,
                 snap: Callable[[float], float] = lambda t: t) -> None:
        self.mesh, self.me, self.n, self.realtime = mesh, me, n, realtime
        self.snap = snap
        """Moves a proposed Offboard start so that the formation's start falls mid-way between two sensor
        epochs: every agent then takes the same epoch for its step 0, whatever its clock estimate's error."""
        self.formation_wall: float | None = None
        """Real time: the Unix time at which every agent's formation begins (its step 0's epoch is the
        vehicle's last sensor epoch before it)."""
        self.now, self.lead_s, self.timeout_s, self.clock, self.pump = now, lead_s, timeout_s, clock, pump
        self.ready = dict.fromkeys(PHASE_CODES.values(), 0)
        self.go: dict[int, float | None] = dict.fromkeys(PHASE_CODES.values())

    def take(self, j: int, frame: Any) -> None:
        """One AGENT_READY of agent ``j``."""
        p = int(frame.phase)
        if p not in self.ready:
            return
        self.ready[p] |= int.from_bytes(bytes(frame.ready), "little") & ((1 << self.n) - 1)
        if frame.go_usec:
            go = frame.go_usec * 1e-6
            have = self.go[p]
            self.go[p] = go if have is None else min(have, go)

    def _announce(self, p: int) -> None:
        go = self.go[p]
        bits = self.ready[p].to_bytes(32, "little")
        self.mesh.send([("AGENT_READY", {"phase": p, "ready": list(bits),
                                          "go_usec": 0 if go is None else int(round(go * 1e6))})])

    def wait(self, phase: str) -> Tick:
        """Yield once per tick until the phase starts; raises LinkTimeout when an agent stays unheard.

        ``formation`` needs no messages: in real time it begins FORMATION_LEAD_S after the Offboard start,
        on every agent at once (:attr:`formation_wall`); in lockstep the Offboard start already aligned it.
        """
        if phase == "formation":
            go = self.go[PHASE_CODES["offboard"]]
            if not self.realtime or go is None:
                return
            self.formation_wall = go + FORMATION_LEAD_S
            while self.now() < self.formation_wall:
                yield
            return
        p = PHASE_CODES[phase]
        everyone = (1 << self.n) - 1
        self.ready[p] |= 1 << self.me
        started = self.clock.now()
        while True:
            self.pump()
            now = self.now()
            if self.ready[p] == everyone and self.go[p] is None:
                self.go[p] = self.snap(now + self.lead_s) if phase == "offboard" else now + self.lead_s
            self._announce(p)
            go = self.go[p]
            if go is not None and now >= go - 1e-9:
                return
            if self.clock.now() - started > self.timeout_s:
                missing = [i + 1 for i in range(self.n) if not self.ready[p] >> i & 1]
                raise LinkTimeout(f"start barrier ({phase}): the agents of vehicle(s) {missing} were not heard "
                                  f"within {self.timeout_s:g} s", vehicle=self.me + 1)
            yield


def _mid_epoch(go: float, v: VehicleIO, period_us: int, clock: Clock) -> float:
    """``go`` (Unix s) moved later so that go + FORMATION_LEAD_S - REALTIME_MARGIN_S lies half a period after a
    sensor epoch of ``v``'s clock (unchanged while the clock's offset is unknown)."""
    offset = v.tel.clock_offset_us  # telemetry is stamped with clock.now(), not Unix time
    if offset is None:
        return go
    at = (go - (clock.wall() - clock.now()) + FORMATION_LEAD_S - REALTIME_MARGIN_S) * 1e6 - offset
    mid = at - at % period_us + period_us / 2
    return go + ((mid if mid >= at else mid + period_us) - at) * 1e-6


def _atomic_bytes(path: Path, write: Callable[[Any], None]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        write(f)
    os.replace(tmp, path)


class PartWriter:
    """One agent's part of a run directory: ``agent-<id>/`` with ``events.jsonl`` (written through),
    ``record.npz`` (the recorder's arrays, replaced every :data:`FLUSH_S`: a kill loses at most that),
    ``part.json`` (how far it got) and its vehicle's tlog; ``mission.yaml`` at the top, as any run."""

    def __init__(self, run_dir: Path, vid: int, loaded: LoadedMission, overrides: dict[str, Any] | None,
                 wall_clock: Callable[[], float]) -> None:
        self.run_dir = run_dir
        self.dir = run_dir / f"{PART_PREFIX}{vid}"
        self.dir.mkdir(parents=True, exist_ok=True)
        for stale in ("record.npz", "part.json", "events.jsonl"):
            (self.dir / stale).unlink(missing_ok=True)
        write_mission(run_dir, resolved_mission(loaded, overrides or {}))  # every agent writes the same
        self.vid = vid
        self._wall = wall_clock
        self._events = open(self.dir / "events.jsonl", "w", encoding="utf-8")  # noqa: SIM115 (closed in close)
        self._last = -math.inf
        self._flushers: list[Callable[[], None]] = []

    def add_flusher(self, flush: Callable[[], None]) -> None:
        """Also call ``flush`` (the vehicle's tlog) whenever the part is saved."""
        self._flushers.append(flush)

    @property
    def tlog(self) -> Path:
        return self.dir / f"vehicle{self.vid}.tlog"

    def event(self, ev: dict[str, Any]) -> None:
        ev.setdefault("wall", round(self._wall(), 3))
        self._events.write(json.dumps(ev) + "\n")
        self._events.flush()

    def save(self, agents: SwarmAgents, formation: Formation, status: dict[str, Any], force: bool = False) -> None:
        """Replace record.npz and part.json (every FLUSH_S, or now with ``force``)."""
        now = self._wall()
        if not force and now - self._last < FLUSH_S:
            return
        self._last = now
        rec = agents.rec
        arrays = {k: v[: rec.count] for k, v in rec.arrays.items()}
        arrays["epochs"] = np.asarray(formation.epochs[: rec.count], dtype=np.int64)
        arrays["theta_final"] = np.asarray(agents.state.theta, dtype=float)
        _atomic_bytes(self.dir / "record.npz", lambda f: np.savez(f, **arrays))
        doc = {"vehicle": self.vid, "steps": rec.count, **status}
        _atomic_bytes(self.dir / "part.json", lambda f: f.write((json.dumps(doc, indent=2) + "\n").encode()))
        for flush in self._flushers:
            flush()

    def close(self) -> None:
        self._events.close()


@dataclass
class AgentResult:
    """How one agent's flight went (its part of the run directory holds the rest)."""

    vehicle: int
    steps: int
    error: SwarmctlError | None
    interrupted: bool
    part: Path | None
    status: dict[str, Any]


def _check_agent_mission(loaded: LoadedMission) -> None:
    for i, fault in enumerate(loaded.mission.faults):
        if fault.kind in HEADLESS_ONLY or fault.kind.startswith("message_"):
            raise ConfigError(f"{fault.kind} cannot be injected by a companion-side agent (its messages cross a real "
                              "network; use swarmctl fly or sim)", source=str(loaded.path), key=f"faults[{i}].kind")


def run_agent(
    loaded: LoadedMission,
    vehicle: int,
    run_dir: Path | None,
    *,
    autopilot: str | None = None,
    mesh: tuple[str, int] | None = None,
    realtime: bool = False,
    overrides: dict[str, Any] | None = None,
    stop: threading.Event | None = None,
    clock: Clock | None = None,
    engine: str = "auto",
    config: FlightConfig | None = None,
) -> AgentResult:
    """Fly vehicle ``vehicle`` (id from 1) of the mission with its own agent (see the module docstring).

    ``autopilot``: the vehicle's MAVLink URL (default: its ``vehicles.fleet`` url, else the one
    ``swarmctl sitl`` serves it on); ``mesh``: the (host, port) this agent listens on (default: the
    mission's). Raises ConfigError for a mission an agent cannot fly and LinkError when a port cannot
    be opened.
    """
    m = loaded.mission
    n = m.vehicles.count
    if not 1 <= vehicle <= n:
        raise ConfigError(f"vehicle ids run from 1 to {n}, got {vehicle}", source="--vehicle")
    _check_agent_mission(loaded)
    me = vehicle - 1
    settings = loaded.fleet[me]
    clock = clock or MonotonicClock()
    stop = stop or threading.Event()
    url = autopilot or settings.url or f"udpin:127.0.0.1:{SITL_BASE_PORT + me}"
    sitl = autopilot is None and settings.url is None
    signing = mission_signing(m.security, loaded.path)
    _, rng_comms, agent_seed = seeds(m.seed)
    full = agent_params(m, loaded.profile)  # the whole swarm's, for the listeners
    own_sysid = sysid_of(loaded, me)
    peers = {sysid_of(loaded, j): j for j in range(n) if j != me}
    destinations = [loaded.fleet[i].mesh for i in listeners(full, me)]
    part = PartWriter(run_dir, vehicle, loaded, overrides, clock.wall) if run_dir is not None else None
    closers: list[Callable[[], None]] = [part.close] if part is not None else []
    try:
        net = Mesh(mesh or settings.mesh, own_sysid, peers, destinations, signing, clock.wall)
    except BaseException:
        for close in closers:
            close()
        raise
    closers.append(net.close)
    barrier_box: list[StartBarrier] = []
    bus = MeshBus(net, full.select(np.array([me])), clock=clock,
                  wait_s=m.comms.mesh.step_wait if not realtime else REALTIME_MESH_WAIT * m.period,
                  chunks_per_step=m.comms.mesh.phase_chunks_per_step,
                  on_ready=lambda j, f: barrier_box[0].take(j, f) if barrier_box else None)
    agents = SwarmAgents(loaded, rng_comms, agent_seed, m.steps, engine, rows=[me], bus=bus)
    # A compiled engine loads in its first call (seconds): now, not in formation step 0, where the
    # emulator would drop a client that long silent.
    agents.warm_up(idle_measurements(agents.params, m.controller.collision is not None))
    history.warm_up()  # the measurements' sampling (Formation.measurements)
    v: VehicleIO | None = None
    try:
        link = open_link(url, sysid=settings.sysid if settings.sysid is not None else (vehicle if sitl else None),
                         tlog=part.tlog if part is not None else None, wall_clock=clock.wall, signing=signing)
        closers.append(link.close)
        if settings.feed is not None:
            feed = open_link(settings.feed, sysid=own_sysid, wall_clock=clock.wall, signing=signing)
            closers.append(feed.close)
            link = WithFeed(link, feed)  # type: ignore[assignment]
        if part is not None:
            part.add_flusher(link.flush)
        profile = settings.profile
        autopilot = for_vehicle(profile)  # PX4 or ArduCopter, as fly
        v = VehicleIO(me, link, VehicleTelemetry(f"vehicle {vehicle}", (GROUND_SYSID, GROUND_COMPID), autopilot),
                      settings.altitude_m, autopilot, own_failsafe(loaded, profile, autopilot))
        cfg = config or flight_config(loaded)
        if not cfg.streams_hz:
            cfg = dataclasses.replace(cfg, streams_hz=stream_plan(REALTIME_POSITION_HZ if realtime else 10.0))
        loop: LockstepLoop | RealtimeLoop = RealtimeLoop([v], clock, m.period) if realtime else LockstepLoop([v], clock)
        closers.append(loop.close)
        formation = Formation(loaded, [v], agents, loop, clock,
                              reference=(EmulatorConfig.ref_lat_deg, EmulatorConfig.ref_lon_deg) if sitl else None,
                              sysid_of=lambda j: sysid_of(loaded, j))
        diameter = graph.diameter(m.adjacency() > 0)
        barrier = StartBarrier(net, me, n, now=clock.wall if realtime else loop.flight_time,
                               lead_s=(diameter + 3) * m.period + (0.5 if realtime else 0.0),
                               timeout_s=m.comms.mesh.barrier_timeout, clock=clock, pump=bus.pump,
                               realtime=realtime, snap=lambda t: _mid_epoch(t, v, formation.period_us, clock))
        barrier_box.append(barrier)
        formation.start_wall = lambda: barrier.formation_wall
        flight = Flight([v], clock, loop.flight_time, formation, stop, cfg,
                        on_event=part.event if part is not None else None, barrier=barrier.wait)

        def status() -> dict[str, Any]:
            return {"phase": flight.phase, "error": None if flight.error is None else str(flight.error),
                    "clock_offset_us": v.tel.clock_offset_us, "formation_wall": barrier.formation_wall,
                    "mesh": {"sent": net.packets_out, "received": net.packets_in, "foreign": net.foreign,
                             "rejected_signing": net.rejected, "waited_s": round(bus.waited_s, 3),
                             "silent": sorted(j + 1 for j in bus.silent)},
                    "bus": {"sent": bus.sent, "delivered": bus.delivered,
                            "rejected_implausible": bus.rejected_implausible, "rejected_stale": bus.rejected_stale}}

        def on_tick() -> None:
            if part is not None:
                part.save(agents, formation, {**status(), "finished": False})

        error = drive(loop, flight, on_tick) or flight.error
        final = {**status(), "finished": True, "completed": error is None, "interrupted": stop.is_set(),
                 "error": None if error is None else str(error), "loop": loop_stats(loop, m.period)}
        if part is not None:
            part.save(agents, formation, final, force=True)
        return AgentResult(vehicle, agents.rec.count, error, stop.is_set(), part.dir if part else None, final)
    except KeyboardInterrupt:  # a second Ctrl-C: hold where it is, once, and abort (what was recorded stays)
        if v is not None:
            hold_in_place([v])
        raise
    finally:
        for close in reversed(closers):
            close()


# ---------------------------------------------------------------------- merging the parts of a flight


def has_parts(run_dir: Path) -> bool:
    """True when ``run_dir`` holds agents' parts (``agent-<id>/record.npz``)."""
    return any(run_dir.glob(f"{PART_PREFIX}*/record.npz"))


class _Counters:
    """The message counters of the merged agents (what the metrics document reports)."""

    def __init__(self, parts: Sequence[dict[str, Any]]) -> None:
        bus = [p.get("bus", {}) for p in parts]
        self.sent = sum(b.get("sent", 0) for b in bus)
        self.delivered = sum(b.get("delivered", 0) for b in bus)
        self.rejected_implausible = sum(b.get("rejected_implausible", 0) for b in bus)
        self.rejected_stale = sum(b.get("rejected_stale", 0) for b in bus)


def merge_parts(run_dir: Path, loaded: LoadedMission, truth_path: Path | None = None) -> dict[str, Any]:
    """Merge the agents' parts of one flight into the run directory's timeseries.csv, events.jsonl and
    metrics.json (``swarmctl report`` then draws the figures); returns the metrics. The ground truth comes
    from ``truth_path`` (default: ``sitl/truth.npz`` in the run directory, what ``swarmctl sitl --truth``
    wrote), when there is one.

    Steps are aligned by their formation step k (the start barrier began every agent's step 0 at the
    same flight time); an agent that stopped early (killed) counts as lost from its last step on.
    """
    from sitl.mavlink.world_sensors import load_truth, truth_noise

    from ..rundir.writer import RunWriter
    from .fly import _fill_truth

    m = loaded.mission
    n = m.vehicles.count
    records: dict[int, dict[str, np.ndarray]] = {}
    docs: dict[int, dict[str, Any]] = {}
    for path in sorted(run_dir.glob(f"{PART_PREFIX}*/record.npz")):
        vid = int(path.parent.name[len(PART_PREFIX):])
        if not 1 <= vid <= n:
            continue
        with np.load(path) as data:
            records[vid - 1] = {k: data[k] for k in data.files}
        meta = path.parent / "part.json"
        docs[vid - 1] = json.loads(meta.read_text()) if meta.is_file() else {}
    _, rng_comms, agent_seed = seeds(m.seed)
    steps = max((len(r["epochs"]) for r in records.values()), default=0)
    agents = SwarmAgents(loaded, rng_comms, agent_seed, max(steps, 1), bus=_Counters(list(docs.values())))
    rec = agents.rec
    for name, arr in rec.arrays.items():
        arr[:] = np.nan if name not in ("alive", "visible") else 0.0
    epochs = np.full(steps, -1, dtype=np.int64)
    theta = np.full(n, np.nan)
    for i, r in records.items():
        count = len(r["epochs"])
        for name, arr in rec.arrays.items():
            if name in r and name not in ("p0", "v0", "wall"):
                arr[:count, i] = r[name][:, 0]
        rec.arrays["wall"][:count] = np.where(np.isnan(rec.arrays["wall"][:count]), r["wall"],
                                              rec.arrays["wall"][:count])
        lacking = epochs[:count] < 0
        epochs[:count][lacking] = r["epochs"][lacking]
        theta[i] = r["theta_final"][0]
    rec.count = steps
    agents.state = dataclasses.replace(agents.state, theta=theta)
    truth_path = truth_path or run_dir / "sitl" / "truth.npz"
    truth: dict[str, Any] = {"ground_truth": False}
    noise = None
    if truth_path.is_file() and steps:
        # Every agent's vehicle is on the emulator's clock: the epoch of step k is the same for all.
        world = load_truth(truth_path)
        truth = _fill_truth(agents, world, epochs.tolist(), int(round(m.period * 1e6)))
        noise = truth_noise(world)
    walls = rec.arrays["wall"][:steps]
    wall_s = float(np.nanmax(walls) - np.nanmin(walls)) if steps and np.isfinite(walls).any() else 0.0
    metrics, series, arrays, monitor = run_metrics(loaded, agents, transport="mavlink-agents", wall_s=wall_s,
                                                   ground_truth=truth["ground_truth"], noise=noise)
    metrics["ground_truth"] = truth.pop("ground_truth")
    metrics["agents"] = {str(i + 1): docs.get(i, {"missing": True}) for i in range(n)}
    metrics["flight"] = {"completed": all(d.get("completed") for d in docs.values()) and len(docs) == n,
                         "formation_steps": steps, **truth}
    events: list[dict[str, Any]] = []
    for i in sorted(docs):
        path = run_dir / f"{PART_PREFIX}{i + 1}" / "events.jsonl"
        if path.is_file():
            events += [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    events = sorted(events + monitor, key=lambda ev: (ev.get("t", ev.get("step", 0) * m.period), ev.get("vehicle", 0)))
    writer = RunWriter(run_dir, loaded, None, time.time)
    try:
        writer.replace_timeseries(arrays, series)
        writer.replace_events(events)
        writer.finish(metrics)
    finally:
        writer.close()
    return metrics
