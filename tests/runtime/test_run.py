"""RunOutput: a send spread over many calls (the lockstep flight's budget) writes what one call writes."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from sitl.world import World
from swarmctl.dashboard import DashboardOptions
from swarmctl.runtime.run import RunOutput, SwarmAgents
from swarmctl.runtime.sim import seeds
from tests.conftest import mission
from tests.dashboard.test_recording import read_rrd

STEPS = 60


class _Run:
    """A headless flight stepped by hand, its agents recording."""

    def __init__(self) -> None:
        self.loaded = mission("track_occlusion", duration=STEPS * 0.1)
        m = self.loaded.mission
        rng_world, rng_comms, agent_seed = seeds(m.seed)
        self.world = World(m, self.loaded.profile, rng_world)
        self.agents = SwarmAgents(self.loaded, rng_comms, agent_seed, m.steps, "numpy")

    def steps(self, count: int) -> None:
        w = self.world
        for _ in range(count):
            cmd = self.agents.step(w.sense(), w.alive, p=w.position, v=w.velocity, alt=w.altitude,
                                   p0=w.target.position, v0=w.target.velocity, visible=w.visible)
            w.step(cmd.accel)


def _slow_wall() -> Callable[[], float]:
    clock = [0.0]

    def wall() -> float:
        clock[0] += 1.0  # every part "takes" a second: a call with a budget below that runs one part
        return clock[0]

    return wall


def test_a_budgeted_send_takes_many_calls_and_writes_the_same_files(tmp_path: Path) -> None:
    run = _Run()
    run.steps(STEPS)
    loaded, agents = run.loaded, run.agents
    whole = RunOutput(loaded, agents, tmp_path / "whole", None, DashboardOptions(), lambda: 0.0)
    whole.poll()
    assert whole.sent == STEPS  # one call sent everything

    parts = RunOutput(loaded, agents, tmp_path / "parts", None, DashboardOptions(), _slow_wall())
    calls = 0
    while parts.sent < STEPS:
        parts.poll(budget_s=0.5)
        calls += 1
        assert calls < 1000
    # the CSV in chunks of PART_VALUES values, then a part per dashboard entity
    assert calls > 10
    for out in (whole, parts):
        out.finish({"ok": True})
        out.close()

    assert (tmp_path / "parts" / "timeseries.csv").read_text() == (tmp_path / "whole" / "timeseries.csv").read_text()
    a, b = read_rrd(tmp_path / "whole" / "dashboard.rrd"), read_rrd(tmp_path / "parts" / "dashboard.rrd")
    assert sorted(a) == sorted(b)
    for entity in a:
        if entity.endswith("#static") or "step" not in a[entity].column_names:
            continue
        assert np.array_equal(a[entity]["step"].to_numpy(), b[entity]["step"].to_numpy()), entity
        for column in a[entity].column_names:
            if column.startswith(("Points2D:", "Scalars:", "LineStrips2D:", "Arrows2D:")):
                assert a[entity][column].to_pylist() == b[entity][column].to_pylist(), (entity, column)


def test_force_finishes_a_send_in_progress_and_the_steps_recorded_since(tmp_path: Path) -> None:
    run = _Run()
    run.steps(STEPS // 2)
    out = RunOutput(run.loaded, run.agents, tmp_path / "run", None, DashboardOptions(), _slow_wall())
    out.poll(budget_s=0.5)  # a send of the first half started: one part done
    assert out.sent == 0
    run.steps(STEPS - STEPS // 2)
    out.poll(force=True)
    assert out.sent == STEPS
    out.close()
    rows = (tmp_path / "run" / "timeseries.csv").read_text().splitlines()
    assert [int(float(r.split(",")[0])) for r in rows[1:]] == list(range(STEPS))


def test_a_lockstep_start_that_times_out_says_what_it_waited_for() -> None:
    from types import SimpleNamespace

    from swarmctl.runtime.fly import _engage_problem

    def vehicle(vid: int, step: int | None, repeats: int) -> SimpleNamespace:
        tel = SimpleNamespace(step=None if step is None else SimpleNamespace(step=step), step_repeats=repeats)
        return SimpleNamespace(vid=vid, tel=tel)

    vehicles = [vehicle(1, None, 0), vehicle(2, 7, 0), vehicle(3, 9, 2)]
    text = _engage_problem(vehicles, [(-1, -1), (7, 0), (9, 1)], 10.0)  # type: ignore[arg-type]
    assert text.startswith("lockstep start: waited 10 s for every vehicle's SWARM_STEP to repeat")
    assert "no SWARM_STEP from vehicle 1 (is the emulator running" in text
    assert "vehicle 2 never repeated a step" in text and "vehicle 3" not in text.split("never repeated")[0][-12:]
    assert "different steps [7, 9]" in text
