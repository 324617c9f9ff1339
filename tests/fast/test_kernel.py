"""The compiled kernel computes what the numpy core computes, step by step."""

import numpy as np
import pytest

from swarmctl.core import agent, pattern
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
    """The parallel kernel (16 blocks of agents over the threads) gives the serial kernel's numbers."""
    n = 64
    ring = [[6.0 * float(np.cos(a)), 6.0 * float(np.sin(a))] for a in np.linspace(0, 2 * np.pi, n, endpoint=False)]
    lm, world, p, bus, seed = _swarm(
        "track", duration=3,
        vehicles={"profile": "generic_quad", "count": n, "initial_positions": ring, "altitude": 15},
        # diameter 7: within phase_max_age, every agent knows all 64 phases after a few steps
        topology={"kind": "circulant", "offsets": [1, 8], "weight": 0.2, "target_weight": 0.2},
        formation={"radius": 30, "phase_step": 0.005, "phase_weight": 1 / 63})
    assert kernel.update_kernel(kernel.PARALLEL_FROM) is kernel._update_parallel
    # numba's cache file is named after the qualified name, and its key ignores parallel=True: under one
    # name the two kernels would load each other's compiled code (kernel._twin)
    assert kernel._update_parallel.py_func.__qualname__ != kernel._update.py_func.__qualname__
    assert kernel._update_parallel.targetoptions["parallel"] and not kernel._update.targetoptions.get("parallel")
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
    assert kernel.coupling_tables(n, None)[2][n]  # the agents read the table of n phases


def _ring(n, radius=30.0):
    return [[radius * float(np.cos(a)), radius * float(np.sin(a))]
            for a in np.linspace(0, 2 * np.pi, n, endpoint=False)]


# gains K_1..K_L of the tables below: the default rule (c phases known), and two fixed couplings
GAINS = {
    **{f"default {c}": pattern.default_coupling(c) for c in (3, 4, 5, 6, 7, 16, 40, 64, 255, 256)},
    "decaying 40": np.array([(-1.0) ** (lv // 7) * 2.0 / lv for lv in range(1, 41)]),
    "random 128": np.random.default_rng(1).uniform(-1.5, 1.5, 128),
}


def _points():
    """Phase differences (rad): a spread over four turns, and both sides of 0, pi and 2 pi (where f'
    is largest, and where the table's reduction to [0, pi] folds)."""
    near = np.concatenate([-np.geomspace(1e-3, 1e-12, 25), [0.0], np.geomspace(1e-12, 1e-3, 25)])
    spread = np.random.default_rng(0).uniform(-4 * np.pi, 4 * np.pi, 1500)
    return np.concatenate([spread, *(c + near for c in (0.0, np.pi, -np.pi, 2 * np.pi, -2 * np.pi, 4 * np.pi))])


@pytest.mark.parametrize("name", GAINS)
def test_the_table_is_the_exact_sum(name):
    """f(x) = sum_l K_l / l sin(l x) read from its table (kernel._build_table) is the sum to 1e-12."""
    gains = GAINS[name]
    tab = np.zeros(kernel._pieces(gains.size) * kernel._TAB_NC)
    kernel._build_table(gains, tab)
    x = _points()
    harmonics = np.arange(1, gains.size + 1)
    exact = np.sin(x[:, None] * harmonics) @ (gains / harmonics)
    one, t_s, i_s = np.ones(1), np.empty(1), np.empty(1)
    table = np.array([kernel._table_sum(tab, x[i:i + 1], one.copy(), 1, t_s, i_s) for i in range(x.size)])
    np.testing.assert_allclose(table, exact, rtol=0, atol=1e-12)
    # the pairs in one call: the weighted sum of the same values
    w = np.linspace(-1.0, 1.0, x.size)
    total = kernel._table_sum(tab, x.copy(), w.copy(), x.size, np.empty(x.size), np.empty(x.size))
    assert total == pytest.approx(float(w @ exact), abs=1e-12 * x.size)


def test_which_gains_take_a_table():
    """The default rule's gains for c phases from TABLE_FROM on, a fixed coupling from that degree on:
    the choice depends on the gains alone."""
    n = 40
    _, start, built = kernel._coupling_tables.__wrapped__(n, None)
    sizes = np.diff(start)
    assert not sizes[:kernel.TABLE_FROM].any() and sizes[kernel.TABLE_FROM:n + 1].all() and sizes[n + 1] == 0
    assert not built.any()  # built when an agent first needs one
    short = np.zeros(n)
    short[:kernel.TABLE_FROM - 1] = 1.0
    long = GAINS["decaying 40"]
    for gains, tabulated in ((short, False), (long, True)):
        sizes = np.diff(kernel.coupling_tables(n, gains)[1])
        assert not sizes[:n + 1].any() and bool(sizes[n + 1]) is tabulated


def test_a_table_is_the_same_whatever_was_built_before():
    """The tables are pure: built in any order, alone or with others, by the kernel or directly, they hold
    the same numbers."""
    n = 40
    a = kernel._coupling_tables.__wrapped__(n, None)
    b = kernel._coupling_tables.__wrapped__(n, None)
    kernel._ensure_tables(np.array([40.0, 7.0, 40.0, 23.0]), kernel._EMPTY1, False, *a)
    for key in (23.0, 7.0, 40.0, 3.0):
        kernel._ensure_tables(np.array([key]), kernel._EMPTY1, False, *b)
    for key in (7, 23, 40):
        tab_a, tab_b = (t[0][t[1][key]:t[1][key + 1]] for t in (a, b))
        direct = np.zeros(tab_a.size)
        kernel._build_table(pattern.default_coupling(key), direct)
        np.testing.assert_array_equal(tab_a, tab_b)
        np.testing.assert_array_equal(tab_a, direct)
    np.testing.assert_array_equal(a[2], b[2])
    assert not a[2][3]  # below TABLE_FROM: no table, the sum


@pytest.mark.parametrize("coupling", ["default", "fixed"])
def test_kernel_matches_the_core_with_tables(coupling):
    """n = 40 (the agents know 40 phases after a few steps: the tables' path) against the numpy core."""
    n = 40
    fixed = {"coupling": GAINS["decaying 40"].tolist()} if coupling == "fixed" else {}
    lm, world, p, bus, seed = _swarm(
        "track", duration=3,
        vehicles={"profile": "generic_quad", "count": n, "initial_positions": _ring(n, 6.0), "altitude": 15},
        topology={"kind": "circulant", "offsets": [1, 3, 9], "weight": 0.2, "target_weight": 0.2},
        formation={"radius": 30, "phase_step": 0.005, "phase_weight": 1 / 39, **fixed})
    s = agent.init(p, seed)
    for _ in range(lm.mission.steps):
        meas = world.sense()
        s1, m1 = agent.prepare(p, s, meas)
        inbox = bus.exchange(m1)
        a1, c1 = agent.update(p, s1, meas, inbox)
        a2, c2 = kernel.update(p, s1, meas, inbox)
        for field in ("theta", "phase_theta", "phase_stamp", "x", "p_ij"):
            np.testing.assert_allclose(getattr(a2, field), getattr(a1, field), rtol=0, atol=1e-9, err_msg=field)
        for field in ("accel", "velocity"):
            np.testing.assert_allclose(getattr(c2, field), getattr(c1, field), rtol=0, atol=1e-9, err_msg=field)
        s = a1
        world.step(c1.accel)
    built = kernel.coupling_tables(n, p.coupling)[2]
    assert built[n + 1] if coupling == "fixed" else built[n]
