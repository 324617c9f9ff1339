"""What ``sim`` and ``fly`` share: the agents of one ground process with their bus and recorder, the
metrics document of a run and its run directory.

A run records per control step k the agents' estimates and commands and, where it knows it, the
ground truth (true positions and velocities, the target, the camera's visibility). The metrics are
the paper's error series over the recorded steps (:mod:`.metrics`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from .. import fast
from ..config.loader import LoadedMission
from ..core import agent as agent_module
from ..core.agent import Command, Measurements
from ..core.pattern import spread_error
from ..dashboard import Dashboard, DashboardOptions, Scene
from ..rundir.writer import FLUSH_S, OutputFailures, RunWriter
from . import metrics as mx
from .bus import Bus, MessageFaults
from .params import agent_params

try:
    from ..fast import rollout
except ImportError:  # numba is optional: the agents' stages run one by one
    rollout = None  # type: ignore[assignment]

TRUTH = ("p0", "v0")
"""Recorder arrays that only the world knows (a flight records the vehicles' own position reports in
``p``, ``v`` and ``alt``, which the world's truth replaces when it has one)."""


class SwarmAgents:
    """Every agent of one ground process (a batch), the in-process bus between them and the recorder.

    Parameters
    ----------
    loaded
        The mission and its vehicle profile.
    rng_comms
        Generator of the bus's comms model (drops).
    agent_seed
        Seed of the agents' random phases.
    steps
        Capacity of the recorder (control steps).
    engine
        :func:`swarmctl.fast.engine` name: ``auto``, ``numpy`` or ``compiled``.
    rows
        The vehicles (indices from 0) whose agents this process runs; None: all of them. A companion
        computer runs one (``swarmctl agent``).
    bus
        Carries the batch's messages (``exchange(outbox, alive) -> inbox``); None: the in-process
        :class:`~.bus.Bus`, which needs the whole swarm in the batch.
    """

    def __init__(
        self,
        loaded: LoadedMission,
        rng_comms: np.random.Generator,
        agent_seed: int,
        steps: int,
        engine: str = "auto",
        *,
        rows: list[int] | None = None,
        bus: Any = None,
    ) -> None:
        m = loaded.mission
        self.impl = fast.engine(engine)
        self.params = agent_params(m, loaded.profile)
        if rows is not None:
            self.params = self.params.select(np.asarray(rows, dtype=np.int64))
        self.state = self.impl.init(self.params, agent_seed)
        self.bus = bus if bus is not None else Bus(
            self.params.nbr,
            self.params.nbr_used,
            m.vehicles.count,
            drop=m.comms.drop,
            latency_steps=m.comms.latency_steps,
            rng=rng_comms,
            check=self.impl.plausible,
            max_latency_steps=max((f.steps for f in m.faults if f.kind == "message_latency"), default=0),
        )
        self.rec = mx.Recorder(steps=steps, n=self.params.batch, d=self.params.nbr.shape[1])
        self._loss = [f for f in m.faults if f.kind == "message_loss"]
        self._late = [f for f in m.faults if f.kind == "message_latency"]
        self.message_faults = MessageFaults(
            m.faults, m.vehicles.count, np.random.default_rng(np.random.SeedSequence(m.seed, spawn_key=(4,)))
        )
        """The mission's message_corruption/_replay faults (their own stream: child 4 of the seed)."""
        self.refused: np.ndarray | None = None
        """Target detections refused in a row, per agent (core.agent.screen)."""
        self._drop = m.comms.drop
        self._latency = m.comms.latency_steps
        self._alive_before: np.ndarray | None = None
        self._fresh = self.impl.init(self.params, agent_seed)
        """A new agent state: what a re-admitted agent's filters restart from."""
        self.fuse = rollout is not None
        """Run a step's stages in one compiled call where :func:`~swarmctl.fast.rollout.fused` allows it (the
        same numbers; tests switch it off to compare)."""
        self._fused_constants: tuple[Any, ...] | None = None
        self._fusable: bool | None = None
        self.fused_outputs: list[tuple[Any, ...]] | None = None
        """The arrays the fused steps write into, in turn (:func:`~swarmctl.fast.rollout.step`)."""

    @property
    def _fused(self) -> bool:
        if not self.fuse or self._loss or self._late or rollout is None:
            return False
        if self._fusable is None:  # what it asks of the engine and the bus does not change in a run
            self._fusable = rollout.fused(self)
        return self._fusable

    def fused_constants(self) -> tuple[Any, ...]:
        """The compiled step's constants (:mod:`swarmctl.fast.rollout`), made once."""
        if self._fused_constants is None:
            assert rollout is not None
            self._fused_constants = rollout._constants(self)
        return self._fused_constants

    @property
    def engine_name(self) -> str:
        return "numpy" if self.impl is agent_module else "compiled"

    def warm_up(self, meas: Measurements) -> None:
        """One throw-away step through every compiled stage of :meth:`step` (screen, prepare, the bus's
        check, update: all pure): loads or compiles a compiled engine before the wall clock matters."""
        p, impl = self.params, self.impl
        refused = None if self.refused is None else self.refused.copy()
        screened, _ = impl.screen(p, self.state, meas, refused)
        warm, msg = impl.prepare(p, self.state, screened)
        impl.plausible(msg)
        impl.update(p, warm, screened, self.bus.inbox)
        mx.min_separation(np.zeros((1, 2, 3)))  # the live errors' separations (compiled with the engine)
        if self._fused:
            rollout.warm_up(self, meas)  # the stages in one call, as step() takes them

    def step(self, meas: Measurements, alive: np.ndarray | None = None, **truth: Any) -> Command:
        """Run step k for every agent (prepare, bus, update) and record it with ``truth`` (recorder names).

        ``alive`` (n,): the vehicles in the world (a lost one's messages go nowhere; None: all).
        """
        p, impl = self.params, self.impl
        if alive is not None or self._alive_before is not None:
            now = np.ones(p.batch, dtype=bool) if alive is None else np.asarray(alive, dtype=bool)
            if self._alive_before is not None and (now & ~self._alive_before).any():
                self.readmit(np.flatnonzero(now & ~self._alive_before))
            self._alive_before = now
        if (self._fused and (alive is None or alive.all())
                and (meas.proximity is None) == (self.state.proximity is None)):
            theta_k, accel, velocity, u_trac = rollout.step(self, meas)
            self.rec.record(x_hat=self.state.x, p_hat=self.state.p_ij, theta=theta_k, accel=accel, vel_sp=velocity,
                            u_trac=u_trac, alive=1.0 if alive is None else alive, **truth)
            return Command(accel=accel, velocity=velocity, u_trac=u_trac)
        meas, self.refused = impl.screen(p, self.state, meas, self.refused)
        state, msg = impl.prepare(p, self.state, meas)
        t = self.rec.count * p.period_s
        if self._loss:  # faults: message_loss windows (the comms model is the bus's)
            self.bus.drop = next((f.probability for f in reversed(self._loss) if f.active(t)), self._drop)
        if self._late:
            self.bus.latency = next((f.steps for f in reversed(self._late) if f.active(t)), self._latency)
        if self.message_faults:
            msg = self.message_faults.apply(msg, t)
        inbox = self.bus.exchange(msg, alive)
        theta_k = state.theta
        self.state, cmd = impl.update(p, state, meas, inbox)
        # p_ij: the relative positions the agent used this step (its RLSE moved forward to now).
        p_hat = self.state.p_ij if self.state.p_ij is not None else self.state.rlse.p_hat
        self.rec.record(x_hat=self.state.x, p_hat=p_hat, theta=theta_k, accel=cmd.accel,
                        vel_sp=cmd.velocity, u_trac=cmd.u_trac, alive=1.0 if alive is None else alive, **truth)
        return cmd


    def readmit(self, rows: np.ndarray) -> None:
        """Agents whose vehicles are back after an absence: what they predicted while cut off is stale
        (the target and the neighbours moved on), so their relative positions (RLSE) and target filter
        restart as at the beginning: the RLSE from zero, the DKF from its next detection or, until then,
        from its neighbours (whose consensus gate keeps the stale estimate out of their own filters).
        Their phase goes on: it advanced at the pattern's rate all along."""
        s, f = self.state, self._fresh

        def reset(now: np.ndarray, start: np.ndarray) -> np.ndarray:
            out = now.copy()  # states are shared, never written in place
            out[rows] = start[rows]
            return out

        rl, start = s.rlse, f.rlse
        s.rlse = dataclasses.replace(rl, p_hat=reset(rl.p_hat, start.p_hat), gamma=reset(rl.gamma, start.gamma),
                                     d_prev=reset(rl.d_prev, start.d_prev))
        s.cov = reset(s.cov, f.cov)
        s.ind_var = reset(s.ind_var, f.ind_var)
        s.initialised = reset(s.initialised, f.initialised)
        if s.rlse_stamp is not None:
            s.rlse_stamp = reset(s.rlse_stamp, np.full_like(s.rlse_stamp, -1.0))


def run_metrics(
    loaded: LoadedMission, agents: SwarmAgents, *, transport: str, wall_s: float, ground_truth: bool = True,
    noise: dict[str, Any] | None = None,
) -> tuple[dict[str, Any], dict[str, np.ndarray], dict[str, np.ndarray], list[dict[str, Any]]]:
    """The metrics document, error series, recorded arrays and monitor events of the recorded steps.

    Without ``ground_truth`` (real vehicles) the error figures are None: they need the true positions.
    ``noise`` is the world's account of the noise models it applied (:func:`sitl.world.noise_applied`;
    None: not known).
    """
    m = loaded.mission
    steps = agents.rec.count
    arrays = agents.rec.view()
    events = mx.separation_events(arrays["theta"], m.formation.radius, m.safe_distance(), m.period)
    events = sorted(events + mx.visibility_events(arrays["visible"], m.period), key=lambda ev: ev["step"])
    params = agents.params
    if ground_truth and steps > 0:
        series = mx.error_series(arrays, params.nbr, params.edge_slots, m.formation.radius)
        summary = mx.summarize(
            series,
            tail_fraction=m.metrics.tail_fraction,
            settle_threshold=m.settle_threshold(),
            lag_m=m.lag_bound(),
            period_s=m.period,
        )
        safety, unsafe = mx.separation_safety(arrays, series["min_separation"], loaded.separation_limit(), m.period)
        summary.update(safety)
        events = sorted(events + unsafe, key=lambda ev: ev["step"])
    else:
        # Nobody knows the truth: keep the columns, as NaN, so the run directory has its usual shape.
        series = {name: np.full(steps, np.nan) for name in (*mx.SERIES, "min_separation")}
        arrays = {k: np.full_like(v, np.nan) if k in TRUTH else v for k, v in arrays.items()}
        summary = {"errors": None, "min_separation_m": None, "tail_min_separation_m": None,
                   "min_separation_limit_m": loaded.separation_limit(), "unsafe_passes": None}
    sim_s = steps * m.period
    metrics: dict[str, Any] = {
        "mission": m.name,
        "seed": m.seed,
        "vehicles": m.vehicles.count,
        "duration_s": round(sim_s, 9),
        "period_s": m.period,
        "transport": transport,
        "engine": agents.engine_name,
        "wall_s": round(wall_s, 6),
        "realtime_factor": round(sim_s / max(wall_s, 1e-9), 3),
        "noise": noise,
        **summary,
        "phase_spread_error_rad": spread_error(agents.state.theta),
        "phase_groups": mx.phase_groups(agents.state.theta),
        "occluded_steps": int((arrays["visible"] < 0.5).any(axis=1).sum()),
        "desired_separation_warnings": sum(1 for e in events if e["event"] == "desired_positions_too_close"),
        "messages": {"sent": agents.bus.sent, "delivered": agents.bus.delivered,
                     "rejected_implausible": agents.bus.rejected_implausible,
                     "rejected_stale": agents.bus.rejected_stale},
    }
    return metrics, series, arrays, events


class RunOutput:
    """Hands the recorded steps to the run directory and the dashboard while the run goes.

    :meth:`poll` (call it after every step; it is cheap) sends the steps recorded since the last
    send every ``interval_s`` of wall time: their rows of timeseries.csv, the separation monitor's
    events and the dashboard's columns, then flushes every file. :meth:`finish` writes what only
    the end knows (metrics.json, the figures). Either half may be off: ``run_dir`` None writes no
    files, a disabled ``dashboard`` builds nothing.
    """

    def __init__(
        self,
        loaded: LoadedMission,
        agents: SwarmAgents,
        run_dir: Path | None,
        overrides: dict[str, Any] | None,
        dashboard: DashboardOptions,
        wall_clock: Callable[[], float],
        *,
        mavlink: bool = False,
        realtime: bool = False,
        on_output_failure: Callable[[Path, OSError], None] | None = None,
    ) -> None:
        m = loaded.mission
        self.loaded, self.agents, self.run_dir = loaded, agents, run_dir
        self.radius, self.safe = m.formation.radius, m.safe_distance()
        self.wall_clock = wall_clock
        self.realtime = realtime
        self.failures = OutputFailures(on_output_failure)
        """The files that could not be written (the run goes on; :meth:`finish` writes them again)."""
        self.events: list[dict[str, Any]] = []
        """Every event sent (what events.jsonl holds, kept to write it again after a failed write)."""
        self.writer = RunWriter(run_dir, loaded, overrides, wall_clock, self.failures) if run_dir is not None \
            else None
        self.dashboard: Dashboard | None = None
        live = bool(dashboard.urls)
        if live or (dashboard.record and run_dir is not None):
            scene = Scene.of(loaded, agents.params.nbr, agents.params.edge_slots, mavlink)
            self.dashboard = Dashboard(scene, dashboard, run_dir / "dashboard.rrd" if run_dir is not None else None)
        self.interval_s = 0.1 if live else FLUSH_S
        self.sent = 0
        self._close = False
        self._seen: np.ndarray | None = None
        self.monitor: list[dict[str, Any]] = []
        """The monitors' events sent so far (separation, visibility), stamped when they happened."""
        self._last = -math.inf
        self._job: Iterator[None] | None = None
        """The send in progress (see :meth:`poll`)."""

    def event(self, ev: dict[str, Any]) -> None:
        """One event of the run, written through at once."""
        self.events.append(ev)
        if self.writer is not None:
            self.writer.event(ev)
        if self.dashboard is not None:
            self.dashboard.event(ev)

    def poll(self, force: bool = False, budget_s: float = math.inf) -> None:
        """Send the new steps if ``interval_s`` has passed (or ``force``: everything recorded so far).

        A send runs in parts: with a ``budget_s`` (wall seconds) this call stops after the part that
        used it up, and the next calls carry on (a lockstep flight spends the time it waits for the
        emulator on it, instead of stalling the emulator for the whole send).
        """
        if self.writer is None and self.dashboard is None:
            return
        start = self.wall_clock()
        if self._job is None:
            if not force and start - self._last < self.interval_s:
                return
            self._last = start
            self._job = self._send()
        end = math.inf if force else start + budget_s
        for _ in self._job:
            if self.wall_clock() >= end:
                return
        self._job = None
        if force and self.agents.rec.count > self.sent:  # recorded while the job ran: send them too
            self.poll(force=True)

    def _send(self) -> Iterator[None]:
        """One send (see :meth:`poll`), pausing between its parts: the steps recorded when it starts."""
        rec, k0 = self.agents.rec, self.sent
        k1 = rec.count
        if k1 > k0:
            a = {k: v[k0:k1] for k, v in rec.arrays.items()}
            params = self.agents.params
            series = mx.error_series(a, params.nbr, params.edge_slots, self.radius)
            events = mx.separation_events(a["theta"], self.radius, self.safe, self.loaded.mission.period, k0=k0,
                                          was_close=self._close)
            self._close = bool(mx.desired_separation(a["theta"][-1:], self.radius)[0] < self.safe)
            events += mx.visibility_events(a["visible"], self.loaded.mission.period, k0=k0, before=self._seen)
            self._seen = a["visible"][-1] > 0.5
            events.sort(key=lambda ev: ev["step"])
            yield
            if self.writer is not None:
                yield from self.writer.row_parts(a, series)
            for ev in events:
                self.event(ev)
            self.monitor += events
            if self.dashboard is not None:
                yield from self.dashboard.step_parts(a, series, k0, a["wall"] if self.realtime else None)
            self.sent = k1
        if self.writer is not None:
            self.writer.flush()

    def status(self, markdown: str, step: int) -> None:
        """The dashboard's vehicle table (MAVLink runs), from step ``step`` on."""
        if self.dashboard is not None:
            self.dashboard.status(markdown, step)

    def add_flusher(self, flush: Callable[[], None]) -> None:
        if self.writer is not None:
            self.writer.add_flusher(flush)

    def finish(
        self,
        metrics: dict[str, Any],
        *,
        series: dict[str, np.ndarray] | None = None,
        arrays: dict[str, np.ndarray] | None = None,
        events: list[dict[str, Any]] | None = None,
    ) -> None:
        """Send the rest; with ``arrays``/``series`` (the ground truth became known at the end) rewrite
        timeseries.csv and send the errors again; with ``events`` rewrite events.jsonl; then
        metrics.json and the figures. A file that failed during the run is written again, whole, from
        memory (``metrics["outputs"]`` says which failed and which that saved)."""
        self.poll(force=True)
        failed = set(self.failures.failed)
        if arrays is None and self.writer is not None and str(self.writer.run_dir / "timeseries.csv") in failed:
            arrays = self.agents.rec.view()
            params = self.agents.params
            series = mx.error_series(arrays, params.nbr, params.edge_slots, self.radius)
        if arrays is not None and series is not None:
            if self.writer is not None:
                self.writer.replace_timeseries(arrays, series)
            if self.dashboard is not None:
                self.dashboard.truth(arrays, series)
        if events is None and self.writer is not None and str(self.writer.run_dir / "events.jsonl") in failed:
            events = self.events
        if events is not None and self.writer is not None:
            self.writer.replace_events(events)
        if self.writer is not None:
            self.writer.finish(metrics)
        self.close()
        if self.run_dir is not None and not self.failures.lost():
            from ..report.figures import render_figures
            from ..rundir import load_run

            figures = self.run_dir / "figures"
            self.failures.attempt(figures, lambda: render_figures(load_run(self.run_dir), figures))

    def close(self) -> None:
        """Close the files and the dashboard (also after a failure: what was sent stays readable)."""
        if self.writer is not None:
            self.writer.close()
            self.writer = None
        if self.dashboard is not None:
            self.dashboard.close()
            self.dashboard = None
