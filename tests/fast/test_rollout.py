"""The compiled headless loop runs the same run as the step-by-step Python loop, to the last bit."""

import numpy as np
import pytest

from swarmctl.fast import kernel, rollout
from swarmctl.runtime import run, sim
from swarmctl.runtime.sim import run_headless
from tests.conftest import PAPER_CONTROLLER, mission

CASES = {
    "track": ("track", {}),
    # velocity setpoints, the collision term, an obstacle and an occlusion window
    "lab_occlusion": ("lab_occlusion", {}),
    "track_occlusion": ("track_occlusion", {}),
    # process noise in the world and the target, every slot of a circulant graph, bypass edges
    "circulant": ("track_varying", {"topology": {"kind": "circulant", "offsets": [1, 2], "weight": 0.2,
                                                  "target_weight": 0.2},
                                    "vehicles": {"profile": "generic_quad", "altitude": 15, "count": 7,
                                                 "initial_positions": [[1, -3], [-3, 1], [-1, 2],
                                                                                   [-2, -1], [3, 3], [4, -2],
                                                                                   [0, 5]]},
                                    "world": {"process_noise": 0.002},
                                    "formation": {"radius": 5, "phase_step": 0.04, "phase_weight": 0.2}}),
    # the separation guard stops the run at the start (the paper's controller: no collision term; docs/safety.md)
    "stopped": ("track", {"controller": PAPER_CONTROLLER, "safety": {"hard_separation": 0.5}}),
}


def _all(name, overrides, monkeypatch):
    """The run by the compiled loop, by the Python loop with each step in one compiled call
    (rollout.step, what a flight takes), and by the Python loop stage by stage."""
    lm = mission(name, duration=60, **overrides)
    assert rollout.eligible(lm, "compiled")
    fast = run_headless(lm, engine="compiled")
    with monkeypatch.context() as mp:
        mp.setattr(sim, "rollout", None)
        fused = run_headless(lm, engine="compiled")
        init = run.SwarmAgents.__init__

        def staged(self, *args, **kwargs):
            init(self, *args, **kwargs)
            self.fuse = False

        mp.setattr(run.SwarmAgents, "__init__", staged)
        slow = run_headless(lm, engine="compiled")
    return fast, fused, slow


@pytest.mark.parametrize("case", CASES)
def test_the_compiled_loop_is_the_python_loop(case, monkeypatch):
    fast, fused, slow = _all(*CASES[case], monkeypatch)
    assert fast.arrays.keys() == slow.arrays.keys()
    for key in fast.arrays:
        if key == "wall":
            continue
        np.testing.assert_array_equal(fast.arrays[key], slow.arrays[key], err_msg=key)
        np.testing.assert_array_equal(fused.arrays[key], slow.arrays[key], err_msg=key)
    for key in ("errors", "messages", "min_separation_m", "phase_spread_error_rad", "occluded_steps"):
        assert fast.metrics[key] == slow.metrics[key] == fused.metrics[key], key
    assert fast.events == slow.events == fused.events
    if case == "circulant":  # 7 vehicles: the agents' oscillator reads the tables of f (kernel.TABLE_FROM)
        assert kernel.coupling_tables(7, None)[2][kernel.TABLE_FROM:].any()
    if case == "stopped":
        assert fast.events[-1]["event"] == "emergency_stop"
        assert len(fast.arrays["p"]) < 600


def test_faults_that_draw_during_the_run_take_the_python_loop():
    lossy = mission("track", comms={"drop": 0.1})
    late = mission("track", comms={"latency_steps": 1})
    outliers = mission("track", faults=[{"kind": "uwb_outliers", "probability": 0.05, "bias": 2.0}])
    assert not any(rollout.eligible(lm, "compiled") for lm in (lossy, late, outliers))
    assert not rollout.eligible(mission("track"), "numpy")


def test_the_parallel_compiled_loop_is_the_serial_one(monkeypatch):
    """With the parallel kernel (kernel.PARALLEL_FROM lowered), both loops give the serial run's numbers."""
    name, overrides = CASES["circulant"]
    serial = run_headless(mission(name, duration=60, **overrides), engine="compiled")
    monkeypatch.setattr(kernel, "PARALLEL_FROM", 1)
    for got in _all(name, overrides, monkeypatch):  # the compiled loop, the fused steps, the stages
        for key in serial.arrays:
            if key != "wall":
                np.testing.assert_array_equal(got.arrays[key], serial.arrays[key], err_msg=key)
