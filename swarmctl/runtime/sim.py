"""Headless runs: the world, the agents and the bus in one process, as fast as the machine allows."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sitl.world import World

from .. import fast
from ..config.loader import LoadedMission
from ..core import agent as agent_module
from ..core.pattern import spread_error
from . import metrics as mx
from . import output
from .bus import Bus
from .params import agent_params

Progress = Callable[[int, int], None]
"""Called as ``progress(step, steps)`` every few hundred steps."""


@dataclass(frozen=True)
class RunResult:
    """What a run produced: the metrics document, the error series and where it was written."""

    metrics: dict[str, Any]
    series: dict[str, np.ndarray]
    arrays: dict[str, np.ndarray]
    events: list[dict[str, Any]]
    run_dir: Path | None


def seeds(seed: int) -> tuple[np.random.Generator, np.random.Generator, int]:
    """Independent generators for the world and the comms model, and the agents' seed, from the mission seed."""
    world, comms, agents = np.random.SeedSequence(seed).spawn(3)
    return np.random.default_rng(world), np.random.default_rng(comms), int(agents.generate_state(1)[0])


def run_headless(loaded: LoadedMission, run_dir: Path | None = None, *, overrides: dict[str, Any] | None = None,
                 progress: Progress | None = None, engine: str = "auto") -> RunResult:
    """Fly ``loaded`` in the simulated world with every agent in this process.

    ``run_dir`` (created if needed) receives mission.yaml, metrics.json, timeseries.csv and
    events.jsonl; None writes nothing. ``engine`` picks the agents' implementation
    (:func:`swarmctl.fast.engine`: ``auto``, ``numpy`` or ``compiled``); both give the same numbers.
    """
    impl = fast.engine(engine)
    m, prof = loaded.mission, loaded.profile
    rng_world, rng_comms, agent_seed = seeds(m.seed)
    world = World(m, prof, rng_world)
    params = agent_params(m, prof)
    state = impl.init(params, agent_seed)
    bus = Bus(params.nbr, params.nbr_used, m.vehicles.count, drop=m.comms.drop,
              latency_steps=m.comms.latency_steps, rng=rng_comms)
    steps = m.steps
    rec = mx.Recorder(steps=steps, n=m.vehicles.count, d=params.nbr.shape[1])
    velocity_kind = world.kind == "velocity"
    first = world.sense()
    # One throw-away step (prepare and update are pure) loads a compiled engine before the clock starts.
    warm, _ = impl.prepare(params, state, first)
    impl.update(params, warm, first, bus.inbox)
    start = time.perf_counter()
    for k in range(steps):
        meas = first if k == 0 else world.sense()
        state, msg = impl.prepare(params, state, meas)
        inbox = bus.exchange(msg)
        theta_k = state.theta
        state, cmd = impl.update(params, state, meas, inbox)
        rec.record(p=world.position, v=world.velocity, alt=world.altitude, p0=world.target.position,
                   v0=world.target.velocity, x_hat=state.x, p_hat=state.p_ij, theta=theta_k,
                   accel=cmd.accel, vel_sp=cmd.velocity, u_trac=cmd.u_trac, visible=world.visible)
        world.step(cmd.velocity if velocity_kind else cmd.accel)
        if progress is not None and k % 250 == 0:
            progress(k, steps)
    wall = time.perf_counter() - start

    arrays = rec.view()
    events = mx.separation_events(arrays["theta"], m.formation.radius, m.safe_distance(), m.period)
    series = mx.error_series(arrays, params.nbr, params.nbr_used, m.formation.radius)
    summary = mx.summarize(series, tail_fraction=m.metrics.tail_fraction,
                           settle_threshold=m.settle_threshold(), period_s=m.period)
    metrics: dict[str, Any] = {
        "mission": m.name, "seed": m.seed, "vehicles": m.vehicles.count,
        "duration_s": round(steps * m.period, 9), "period_s": m.period, "transport": "headless", "engine": "compiled" if impl is not agent_module else "numpy",
        "wall_s": round(wall, 6), "realtime_factor": round(steps * m.period / max(wall, 1e-9), 3),
        **summary,
        "phase_spread_error_rad": spread_error(state.theta),
        "occluded_steps": int((arrays["visible"] < 0.5).any(axis=1).sum()),
        "desired_separation_warnings": sum(1 for e in events if e["kind"] == "warning"),
        "messages": {"sent": bus.sent, "delivered": bus.delivered},
    }
    if run_dir is not None:
        run_dir.mkdir(parents=True, exist_ok=True)
        output.write_mission(run_dir, output.resolved_mission(loaded, overrides or {}))
        names, table = output.timeseries_table(arrays, series, m.period)
        output.write_timeseries(run_dir, names, table)
        output.write_events(run_dir, events)
        output.write_metrics(run_dir, metrics)
    return RunResult(metrics=metrics, series=series, arrays=arrays, events=events, run_dir=run_dir)
