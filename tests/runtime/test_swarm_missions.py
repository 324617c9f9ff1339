"""The large-swarm missions (``missions/swarm16.yaml``, ``missions/swarm64.yaml``; docs/large-swarms.md):
n = 16 headless with both engines and over MAVLink against the lockstep emulator, n = 64 headless (its
MAVLink flight is left to the benchmark); and the design rules they are built on."""

from __future__ import annotations

import json
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from swarmctl.config import LoadedMission
from swarmctl.core import graph, pattern
from swarmctl.runtime.fly import FlyResult, run_fly
from swarmctl.runtime.sim import RunResult, run_headless
from tests.conftest import mission

_headless: dict[tuple[str, str], RunResult] = {}


def _sim(name: str, engine: str = "compiled") -> RunResult:
    """Each mission and engine flown once per session."""
    if (name, engine) not in _headless:
        _headless[name, engine] = run_headless(mission(name), engine=engine)
    return _headless[name, engine]


@pytest.fixture(scope="module")
def flown16(tmp_path_factory: pytest.TempPathFactory) -> FlyResult:
    """swarm16 over MAVLink: the built-in emulator as a child process, lockstep, private loopback ports."""
    return run_fly(mission("swarm16"), tmp_path_factory.mktemp("swarm16") / "run")


def _meets_the_mission_bounds(m: dict[str, Any], lm: LoadedMission, settle_s: float) -> None:
    """Converged: formation tail mean < 0.1 rho, settled early; never closer than the mission's safe distance
    (no emergency stop could have cut the run short); on the circle, outside the collision field; tracking
    bounded; the phases evenly spread."""
    mi = lm.mission
    e = m["errors"]
    msg = json.dumps({k: e[k] for k in ("formation", "tracking", "relative_localization")})
    assert m["duration_s"] == mi.duration, m["duration_s"]
    assert e["formation"]["tail_mean"] < 0.1 * mi.formation.radius, msg
    assert e["formation"]["settle_s"] is not None and e["formation"]["settle_s"] < settle_s, msg
    assert m["min_separation_m"] > mi.safe_distance(), m["min_separation_m"]
    assert m["tail_min_separation_m"] > mi.controller.collision.d_safe, m["tail_min_separation_m"]
    assert e["tracking"]["tail_mean"] < 0.05 and e["tracking"]["tail_max"] < 0.1, msg
    assert m["phase_spread_error_rad"] < 1e-6


def test_swarm16_headless_converges_and_keeps_its_distance() -> None:
    r = _sim("swarm16")
    m = r.metrics
    assert m["engine"] == "compiled" and m["vehicles"] == 16
    _meets_the_mission_bounds(m, mission("swarm16"), settle_s=20.0)
    # Measured (seed 1): formation 0.127 m of rho = 12 m, settled at 9.9 s; closest 2.91 m (safe distance
    # 2 m, collision field 3 m); 4.45 m apart on the circle; tracking 0.010 m; RLSE 0.35 m.
    assert m["errors"]["relative_localization"]["tail_mean"] < 0.5
    assert m["errors"]["target_position"]["tail_mean"] < 0.1
    assert not [ev for ev in r.events if ev["event"] == "emergency_stop"]


def test_swarm16_numpy_core_flies_the_same_numbers() -> None:
    a, b = _sim("swarm16").metrics, _sim("swarm16", "numpy").metrics
    assert b["engine"] == "numpy"
    for series, values in a["errors"].items():
        for key in ("tail_mean", "tail_max", "final"):
            assert b["errors"][series][key] == pytest.approx(values[key], rel=1e-9, abs=1e-12), (series, key)
    assert b["min_separation_m"] == pytest.approx(a["min_separation_m"], rel=1e-9)


def test_swarm16_over_mavlink_lockstep_meets_the_same_bounds(flown16: FlyResult) -> None:
    r = flown16
    m = r.metrics
    assert r.error is None and m["flight"]["completed"], m["flight"]
    assert m["transport"] == "mavlink-lockstep" and m["ground_truth"]
    assert m["flight"]["missing_measurements"] == {"delta": 0, "range": 0}
    assert m["flight"]["target_clock_offset_steps"] == [0] and m["flight"]["visibility_mismatches"] == 0
    _meets_the_mission_bounds(m, mission("swarm16"), settle_s=20.0)
    # Measured (seed 1): formation 0.024 m, settled at 9.4 s; closest 2.99 m; tracking 0.0015 m (the
    # emulator's own noise model is quieter than the headless world's).
    assert not [ev for ev in r.events if ev["event"] == "emergency_stop"]


def test_swarm64_headless_converges_and_keeps_its_distance() -> None:
    r = _sim("swarm64")
    m = r.metrics
    assert m["vehicles"] == 64
    _meets_the_mission_bounds(m, mission("swarm64"), settle_s=30.0)
    # Measured (seed 1): formation 0.283 m of rho = 48 m, settled at 17.1 s; closest 2.46 m; tracking
    # 0.015 m; RLSE 1.17 m (the pattern turns 64 times slower than track.yaml's per edge).
    assert m["errors"]["relative_localization"]["tail_mean"] < 2.0
    assert m["errors"]["target_position"]["tail_mean"] < 0.25


def _hops(adjacency: np.ndarray) -> np.ndarray:
    """Hop distance (n, n) of the graph: how many steps a relayed phase takes."""
    a = adjacency != 0
    n = a.shape[0]
    dist = np.full((n, n), -1)
    for s in range(n):
        dist[s, s] = 0
        queue = deque([s])
        while queue:
            u = queue.popleft()
            for v in np.flatnonzero(a[u] & (dist[s] < 0)):
                dist[s, v] = dist[s, u] + 1
                queue.append(v)
    return dist


def _oscillator(n: int, weight: float, hops: np.ndarray, steps: int, seed: int = 0) -> float:
    """The complete phase graph alone (eq. oscillator, the paper's gains for n) from random phases, each
    agent using theta_j of ``hops[i, j]`` steps ago advanced by hops * dtheta, as the relay delivers it.
    Returns the final spread error, rad."""
    dth, t = 0.01, 0.1
    theta = np.random.default_rng(seed).uniform(0.0, 2.0 * np.pi, n)
    past = deque([theta] * (int(hops.max()) + 1), maxlen=int(hops.max()) + 1)
    weights = np.full((n, n), weight)
    np.fill_diagonal(weights, 0.0)
    gains = pattern.default_coupling(n)
    cols = np.arange(n)[None, :]
    for _ in range(steps):
        stacked = np.stack(past)  # stacked[-1 - h]: the phases h steps ago
        others = stacked[-1 - hops, cols] + hops * dth
        theta = pattern.advance(theta, others, weights, gains, phase_step_rad=dth, period_s=t)
        past.append(theta)
    return pattern.spread_error(theta)


@pytest.mark.parametrize("name", ["swarm16", "swarm64"])
def test_the_missions_follow_the_large_swarm_rules(name: str) -> None:
    """docs/large-swarms.md: the rules each large-swarm mission's values come from."""
    lm = mission(name)
    mi, prof = lm.mission, lm.profile
    n, t = mi.vehicles.count, mi.period
    rho, dth = mi.formation.radius, mi.formation.phase_step
    a = mi.adjacency()
    degree = int((a[0] != 0).sum())
    hops = _hops(a)
    # Oscillator: 2 (n-1) a T < 1 holds whatever the relay's delays; here (n-1) a T = 0.1, as the paper's n = 4.
    assert (n - 1) * mi.formation.phase_weight * t == pytest.approx(0.1, rel=1e-3)
    # Every relayed phase arrives before it ages out.
    assert hops.max() < mi.formation.phase_max_age / t
    # DKF consensus: epsilon x degree as the paper's ring (0.1 x 2).
    assert mi.estimator.dkf.consensus_gain * degree == pytest.approx(0.2, rel=2e-3)
    # RLSE memory spans 1.5 rad of the pattern's turn.
    assert dth / (1.0 - mi.estimator.rlse.forgetting) == pytest.approx(1.5, rel=0.03)
    # Neighbours on the circle 1.5 d_safe apart or more; the circling speed leaves half the profile's.
    chord = 2.0 * rho * np.sin(np.pi / n)
    assert chord >= 1.5 * mi.controller.collision.d_safe and chord >= 3.0
    assert 1.0 + pattern.circling_speed(rho, dth, t) <= 0.5 * prof.max_speed + 1e-3
    # The camera sees the target from the circle with room for the transient's overshoot.
    assert mi.vehicles.altitude * np.tan(np.radians(mi.sensors.camera_fov_deg / 2)) >= 1.2 * rho
    # Theorem 2's unsaturated error dynamics are stable with these gains and this graph.
    c = mi.controller
    assert graph.theorem2(c.kp, c.kv, t, c.u_max, graph.eigenvalues_f(a, mi.target_weights())).spectral_radius < 1


@pytest.mark.parametrize("name", ["swarm16", "swarm64"])
def test_the_phase_weight_bound_with_the_relays_delays(name: str) -> None:
    """Linearised at the even spread, the paper's gains give every mode the factor 1 - 2 n a T per step, so
    without delays the spread is stable iff n a T < 1; with the relay's delays 2 (n-1) a T < 1 suffices. The
    mission's a converges on its own graph's delays; the default a = topology.weight = 1/3 does not at n = 64."""
    lm = mission(name)
    n, w = lm.mission.vehicles.count, lm.mission.formation.phase_weight
    hops = _hops(lm.mission.adjacency())
    assert _oscillator(n, w, hops, steps=150) < 1e-6
    default = lm.mission.topology.weight
    if n * default * lm.mission.period > 1.0:
        assert _oscillator(n, default, hops, steps=100) > 0.5  # measured 3.0 rad at n = 64


def test_the_bound_is_where_the_spread_turns_unstable() -> None:
    """No delays, n = 32: just inside n a T < 1 the spread converges, just outside it flips between two
    states each step (measured: spread error 0.035 rad at 100 and at 200 steps)."""
    n, t = 32, 0.1
    flat = np.zeros((n, n), dtype=np.int64)
    assert _oscillator(n, 0.9 / (n * t), flat, steps=100) < 1e-9
    assert _oscillator(n, 1.1 / (n * t), flat, steps=100) > 0.01


def test_the_missions_are_valid_for_swarmctl_check(capsys: pytest.CaptureFixture[str]) -> None:
    from swarmctl.cli import main

    for name in ("swarm16", "swarm64"):
        assert main(["check", str(Path(mission(name).path))]) == 0
    out = capsys.readouterr().out
    assert out.count(": valid (") == 2 and "warning" not in out
