"""The compiled kernel computes what the numpy core computes, step by step."""

import numpy as np
import pytest

from swarmctl.core import agent
from swarmctl.fast import engine, kernel
from swarmctl.runtime.sim import run_headless
from tests.conftest import mission
from tests.core.test_agent import _swarm

CASES = {
    "track": {},
    "lab_occlusion": {},  # collision term, velocity setpoints, obstacle
    # lossy, late messages; NLOS range outliers that the RLSE gate rejects
    "track_occlusion": {"comms": {"drop": 0.3, "latency_steps": 1},
                        "faults": [{"kind": "uwb_outliers", "probability": 0.05, "bias": 2.0}]},
    "track_varying": {
        "estimator": {"dkf": {"indirect_weighting": "paper"}},
        "controller": {"range_gate": None},
    },
}


@pytest.mark.parametrize("name", CASES)
def test_kernel_matches_the_core_every_step(name):
    lm, world, p, bus, seed = _swarm(name, duration=40, **CASES[name])
    s = agent.init(p, seed)
    for _ in range(lm.mission.steps):
        meas = world.sense()
        s1, m1 = agent.prepare(p, s, meas)
        s2, m2 = kernel.prepare(p, s, meas)
        np.testing.assert_allclose(m2.data, m1.data, rtol=0, atol=1e-9)
        inbox = bus.exchange(m1)
        a1, c1 = agent.update(p, s1, meas, inbox)
        a2, c2 = kernel.update(p, s1, meas, inbox)
        for field in ("x", "cov", "theta", "phase_theta", "phase_stamp", "ind_var", "p_ij", "rlse_stamp"):
            np.testing.assert_allclose(
                getattr(a2, field), getattr(a1, field), rtol=0, atol=1e-9, err_msg=field
            )
        np.testing.assert_allclose(a2.rlse.p_hat, a1.rlse.p_hat, rtol=0, atol=1e-9)
        np.testing.assert_allclose(a2.history.data, a1.history.data, rtol=0, atol=1e-9)
        np.testing.assert_allclose(a2.rlse.d_prev, a1.rlse.d_prev, rtol=0, atol=1e-9)
        np.testing.assert_allclose(a2.rlse.gamma, a1.rlse.gamma, rtol=0, atol=1e-9)
        for field in ("accel", "velocity", "u_trac"):
            np.testing.assert_allclose(
                getattr(c2, field), getattr(c1, field), rtol=0, atol=1e-9, err_msg=field
            )
        s = a1
        world.step(c1.velocity if world.kind == "velocity" else c1.accel)


def test_both_engines_give_the_same_metrics():
    a = run_headless(mission("track", duration=60), engine="numpy").metrics
    b = run_headless(mission("track", duration=60), engine="compiled").metrics
    assert a["engine"] == "numpy" and b["engine"] == "compiled"
    for name, e in a["errors"].items():
        for key in ("final", "tail_mean", "tail_max"):
            assert b["errors"][name][key] == pytest.approx(e[key], abs=1e-9)


def test_engine_selection():
    assert engine("numpy") is agent
    assert engine("compiled") is kernel
    assert engine("auto") is kernel  # numba is part of the test install


def test_the_parallel_kernel_is_the_serial_one():
    """Large batches spread their agents over the cores (kernel.update_kernel): the same numbers."""
    n = 64
    ring = [[6.0 * float(np.cos(a)), 6.0 * float(np.sin(a))] for a in np.linspace(0, 2 * np.pi, n, endpoint=False)]
    lm, world, p, bus, seed = _swarm(
        "track", duration=3,
        vehicles={"profile": "generic_quad", "count": n, "initial_positions": ring, "altitude": 15},
        topology={"kind": "circulant", "offsets": [1, 2], "weight": 0.2, "target_weight": 0.2},
        formation={"radius": 30, "phase_step": 0.005, "phase_weight": 1 / 63,
                       "phase_max_age": 1.6})  # diameter 16: the relay needs 16 steps
    assert kernel.update_kernel(p.batch) is kernel._update_parallel
    s = agent.init(p, seed)
    for _ in range(lm.mission.steps):
        meas = world.sense()
        s1, msg = kernel.prepare(p, s, meas)
        inbox = bus.exchange(msg)
        args = (float(s1.k), inbox.data, s1.rlse.p_hat, s1.rlse.gamma, s1.rlse.d_prev, s1.rlse_stamp,
                s1.history.data, s1.x_bar, s1.cov_bar, s1.u_prev, meas.target, meas.target_valid, meas.delta,
                meas.ranges, s1.ind_var, s1.phase_theta, s1.phase_stamp, s1.theta, kernel._EMPTY3, kernel._EMPTY3,
                False, False, s1.initialised, *kernel.update_constants(p))
        serial, parallel = kernel._update(*args), kernel._update_parallel(*args)
        for a, b in zip(serial, parallel, strict=True):
            np.testing.assert_array_equal(a, b)
        s, cmd = kernel.update(p, s1, meas, inbox)
        world.step(cmd.accel)
