"""What ``sim`` and ``fly`` share: the agents of one ground process with their bus and recorder, the
metrics document of a run and its run directory.

A run records per control step k the agents' estimates and commands and, where it knows it, the
ground truth (true positions and velocities, the target, the camera's visibility). The metrics are
the paper's error series over the recorded steps (:mod:`.metrics`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from .. import fast
from ..config.loader import LoadedMission
from ..core import agent as agent_module
from ..core.agent import Command, Measurements
from ..core.pattern import spread_error
from . import metrics as mx
from . import output
from .bus import Bus
from .params import agent_params

TRUTH = ("p", "v", "alt", "p0", "v0")
"""Recorder arrays that only the world knows."""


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
    """

    def __init__(
        self,
        loaded: LoadedMission,
        rng_comms: np.random.Generator,
        agent_seed: int,
        steps: int,
        engine: str = "auto",
    ) -> None:
        m = loaded.mission
        self.impl = fast.engine(engine)
        self.params = agent_params(m, loaded.profile)
        self.state = self.impl.init(self.params, agent_seed)
        self.bus = Bus(
            self.params.nbr,
            self.params.nbr_used,
            m.vehicles.count,
            drop=m.comms.drop,
            latency_steps=m.comms.latency_steps,
            rng=rng_comms,
        )
        self.rec = mx.Recorder(steps=steps, n=m.vehicles.count, d=self.params.nbr.shape[1])

    @property
    def engine_name(self) -> str:
        return "numpy" if self.impl is agent_module else "compiled"

    def warm_up(self, meas: Measurements) -> None:
        """One throw-away step (prepare and update are pure): loads a compiled engine before timing starts."""
        warm, _ = self.impl.prepare(self.params, self.state, meas)
        self.impl.update(self.params, warm, meas, self.bus.inbox)

    def step(self, meas: Measurements, **truth: Any) -> Command:
        """Run step k for every agent (prepare, bus, update) and record it with ``truth`` (recorder names)."""
        p, impl = self.params, self.impl
        state, msg = impl.prepare(p, self.state, meas)
        inbox = self.bus.exchange(msg)
        theta_k = state.theta
        self.state, cmd = impl.update(p, state, meas, inbox)
        # p_ij: the relative positions the agent used this step (its RLSE moved forward to now).
        p_hat = self.state.p_ij if self.state.p_ij is not None else self.state.rlse.p_hat
        self.rec.record(x_hat=self.state.x, p_hat=p_hat, theta=theta_k, accel=cmd.accel,
                        vel_sp=cmd.velocity, u_trac=cmd.u_trac, **truth)
        return cmd


def run_metrics(
    loaded: LoadedMission, agents: SwarmAgents, *, transport: str, wall_s: float, ground_truth: bool = True
) -> tuple[dict[str, Any], dict[str, np.ndarray], dict[str, np.ndarray], list[dict[str, Any]]]:
    """The metrics document, error series, recorded arrays and monitor events of the recorded steps.

    Without ``ground_truth`` (real vehicles) the error figures are None: they need the true positions.
    """
    m = loaded.mission
    steps = agents.rec.count
    arrays = agents.rec.view()
    events = mx.separation_events(arrays["theta"], m.formation.radius, m.safe_distance(), m.period)
    params = agents.params
    if ground_truth and steps > 0:
        series = mx.error_series(arrays, params.nbr, params.nbr_used, m.formation.radius)
        summary = mx.summarize(
            series,
            tail_fraction=m.metrics.tail_fraction,
            settle_threshold=m.settle_threshold(),
            period_s=m.period,
        )
    else:
        # Nobody knows the truth: keep the columns, as NaN, so the run directory has its usual shape.
        series = {name: np.full(steps, np.nan) for name in (*mx.SERIES, "min_separation")}
        arrays = {k: np.full_like(v, np.nan) if k in TRUTH else v for k, v in arrays.items()}
        summary = {"errors": None, "min_separation_m": None, "tail_min_separation_m": None}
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
        **summary,
        "phase_spread_error_rad": spread_error(agents.state.theta),
        "occluded_steps": int((arrays["visible"] < 0.5).any(axis=1).sum()),
        "desired_separation_warnings": sum(1 for e in events if e["kind"] == "warning"),
        "messages": {"sent": agents.bus.sent, "delivered": agents.bus.delivered},
    }
    return metrics, series, arrays, events


def write_run(
    run_dir: Path,
    loaded: LoadedMission,
    overrides: dict[str, Any] | None,
    metrics: dict[str, Any],
    series: dict[str, np.ndarray],
    arrays: dict[str, np.ndarray],
    events: list[dict[str, Any]],
) -> None:
    """Write mission.yaml, timeseries.csv, events.jsonl and metrics.json (last: it marks a complete run)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    output.write_mission(run_dir, output.resolved_mission(loaded, overrides or {}))
    names, table = output.timeseries_table(arrays, series, loaded.mission.period)
    output.write_timeseries(run_dir, names, table)
    output.write_events(run_dir, events)
    output.write_metrics(run_dir, metrics)
