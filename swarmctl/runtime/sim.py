"""Headless runs: the world, the agents and the bus in one process, as fast as the machine allows."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sitl.world import World, noise_applied

from ..config.loader import LoadedMission
from ..config.mission import MAVLINK_ONLY
from ..dashboard import DashboardOptions
from ..errors import ConfigError
from .metrics import closest_pair
from .run import RunOutput, SwarmAgents, run_metrics

try:
    from ..fast import rollout
except ImportError:  # numba is optional: the Python loop runs everything
    rollout = None  # type: ignore[assignment]

PROGRESS_EVERY = 250
"""Steps between two progress reports (the compiled loop's chunk)."""

Progress = Callable[[int, int, float], None]
"""Called as ``progress(step, steps, tracking_m)`` every few hundred steps (``tracking_m``: the
tracking error ||e_t|| at that step, m)."""


@dataclass(frozen=True)
class RunResult:
    """What a run produced: the metrics document, the error series and where it was written."""

    metrics: dict[str, Any]
    series: dict[str, np.ndarray]
    arrays: dict[str, np.ndarray]
    events: list[dict[str, Any]]
    run_dir: Path | None
    outputs_lost: dict[str, str] = field(default_factory=dict)
    """The run directory's files that could not be written, even at the end: {path: error}."""


def seeds(seed: int) -> tuple[np.random.Generator, np.random.Generator, int]:
    """Independent generators for the world and the comms model, and the agents' seed, from the mission seed."""
    world, comms, agents = np.random.SeedSequence(seed).spawn(3)
    return np.random.default_rng(world), np.random.default_rng(comms), int(agents.generate_state(1)[0])


def run_headless(loaded: LoadedMission, run_dir: Path | None = None, *, overrides: dict[str, Any] | None = None,
                 progress: Progress | None = None, engine: str = "auto",
                 dashboard: DashboardOptions | None = None,
                 wall_clock: Callable[[], float] = time.time,
                 on_output_failure: Callable[[Path, OSError], None] | None = None) -> RunResult:
    """Fly ``loaded`` in the simulated world with every agent in this process.

    ``run_dir`` (created if needed) receives the run directory (:mod:`swarmctl.rundir`) as the run
    goes; None writes nothing. ``engine`` picks the agents' implementation
    (:func:`swarmctl.fast.engine`: ``auto``, ``numpy`` or ``compiled``); both give the same numbers.
    ``dashboard`` says where the rerun dashboard goes (default: ``dashboard.rrd`` in ``run_dir``).
    ``progress(step, steps, tracking_m)`` is called every 250 steps. A mission the compiled loop can
    run (:func:`swarmctl.fast.rollout.eligible`) goes 250 steps per compiled call. Raises
    ConfigError for a fault only MAVLink vehicles can have (``MAVLINK_ONLY``). A file that cannot be written
    (a full disk) is reported once to ``on_output_failure(path, error)`` and the run goes on
    (``RunResult.outputs_lost``: what is still lost at the end).
    """
    m, prof = loaded.mission, loaded.profile
    for i, fault in enumerate(m.faults):
        if fault.kind in MAVLINK_ONLY:
            raise ConfigError(f"{fault.kind} needs MAVLink vehicles (their links and failsafes); use swarmctl fly",
                              source=str(loaded.path), key=f"faults[{i}].kind")
    rng_world, rng_comms, agent_seed = seeds(m.seed)
    world = World(m, prof, rng_world)
    agents = SwarmAgents(loaded, rng_comms, agent_seed, m.steps, engine)
    steps = m.steps
    velocity_kind = world.kind == "velocity"
    first = world.sense()
    agents.warm_up(first)
    out = RunOutput(loaded, agents, run_dir, overrides, dashboard or DashboardOptions(), wall_clock,
                    on_output_failure=on_output_failure)
    try:
        start = time.perf_counter()
        limit = m.safety.hard_separation
        stop: dict[str, Any] | None = None
        compiled = rollout is not None and rollout.eligible(loaded, agents.engine_name)
        k = 0
        while k < steps:
            if compiled and k > 0:
                # The whole chunk in one compiled call, up to the next progress report.
                end = min(steps, (k // PROGRESS_EVERY + 1) * PROGRESS_EVERY + 1)
                at = rollout.run(agents, world, k, end, limit)
                k = end - 1 if at is None else at
                stop = None if at is None else _too_close(world, limit or 0.0, at * m.period)
            else:
                meas = first if k == 0 else world.sense()
                cmd = agents.step(meas, world.alive, p=world.position, v=world.velocity, alt=world.altitude,
                                  p0=world.target.position, v0=world.target.velocity, visible=world.visible)
                stop = None if limit is None else _too_close(world, limit, k * m.period)
                if stop is None:
                    world.step(cmd.velocity if velocity_kind else cmd.accel)
            if stop is not None:
                out.event(stop)
                break  # emergency stop: the run ends here (over MAVLink everyone holds, then lands)
            out.poll()
            if progress is not None and k % PROGRESS_EVERY == 0:
                e_t = world.position.mean(axis=0) - world.target.position
                progress(k, steps, float(np.hypot(e_t[0], e_t[1])))
            k += 1
        wall = time.perf_counter() - start
        metrics, series, arrays, events = run_metrics(
            loaded, agents, transport="headless", wall_s=wall,
            noise=noise_applied(m, sensors_by="world", vehicles_by="world"))
        for ev in events:
            if ev["event"] == "unsafe":  # the other monitors' went out live
                out.event(ev)
        if stop is not None:
            events.append(stop)
        out.finish(metrics)
    finally:
        out.close()
    return RunResult(metrics=metrics, series=series, arrays=arrays, events=events, run_dir=run_dir,
                     outputs_lost=out.failures.lost())


def _too_close(world: World, limit: float, t: float) -> dict[str, Any] | None:
    """The separation guard: an ``emergency_stop`` event if two vehicles in the world are closer than
    ``limit`` m, else None."""
    p3 = np.column_stack([world.position, world.altitude])
    if world.alive is not None:
        p3[~world.alive] = np.nan
    closest = closest_pair(p3)
    if closest is None or closest[0] >= limit:
        return None
    d, i, j = closest
    return {"t": round(t, 6), "kind": "error", "event": "emergency_stop", "distance_m": round(d, 3),
            "vehicles": [i + 1, j + 1]}
