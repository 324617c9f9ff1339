"""The paper's six scenarios, headless, with their error series asserted against bounds."""

import json

import numpy as np
import pytest

from swarmctl.runtime.sim import run_headless
from tests.conftest import mission

NOISE_FREE = {
    "sensors": {"odometry_noise": 0.0, "range_noise": 0.0, "target_noise": 0.0, "camera_fov_deg": 90},
    "world": {"process_noise": 0.0},
}


def _errors(result, name):
    return result.metrics["errors"][name]


def test_noise_free_track_is_exact():
    r = run_headless(mission("track", duration=200, **NOISE_FREE))
    rel = r.series["relative_localization"]
    assert rel[-1000:].max() < 1e-6  # the RLSE is exact once excited
    assert _errors(r, "tracking")["final"] < 0.05
    assert _errors(r, "target_position")["final"] < 1e-6
    assert r.metrics["phase_spread_error_rad"] < 1e-6


def test_track_with_noise_meets_the_bounds():
    r = run_headless(mission("track"))
    e = r.metrics["errors"]
    msg = json.dumps(e)
    assert e["tracking"]["tail_mean"] < 0.1, msg
    assert e["formation"]["tail_mean"] < 0.35, msg
    assert e["relative_localization"]["tail_mean"] < 0.4, msg
    assert e["target_position"]["tail_mean"] < 0.25, msg
    assert r.metrics["tail_min_separation_m"] > 4.0  # the even spread gives rho sqrt(2) = 5.66 m
    assert r.metrics["phase_spread_error_rad"] < 1e-3
    assert e["tracking"]["settle_s"] is not None and e["tracking"]["settle_s"] < 90


def test_track_varying_stays_bounded():
    r = run_headless(mission("track_varying"))
    assert _errors(r, "tracking")["tail_max"] < 1.0
    assert r.metrics["duration_s"] == 200


def test_varying_targets_settle_against_theorem_3s_lag_bound():
    """A varying target holds the tracking error near T U_0 / (1 - sigma_max) (Theorem 3); the tracking
    and formation errors settle against the threshold plus that lag, and within the bound. Measured
    (seed 1): track_varying lag 0.654 m, tracking tail max 0.426 m, settled at 21.2 s (the bare 0.4 m
    threshold: 197.9 s of 200); lab_varying lag 0.146 m, tracking settled at 19.2 s."""
    for name, lag, settled_by in (("track_varying", 0.654, 40.0), ("lab_varying", 0.146, 40.0)):
        r = run_headless(mission(name))
        m, e = r.metrics, r.metrics["errors"]
        assert m["lag_bound_m"] == pytest.approx(lag, abs=0.001), name
        base = e["target_position"]["settle_threshold"]
        assert e["tracking"]["settle_threshold"] == pytest.approx(base + m["lag_bound_m"]), name
        assert e["tracking"]["tail_max"] < m["lag_bound_m"] + base, name  # inside the ultimate bound
        assert e["tracking"]["settle_s"] is not None and e["tracking"]["settle_s"] < settled_by, (name, e)
    steady = run_headless(mission("track", duration=60))
    assert steady.metrics["lag_bound_m"] == 0.0  # constant velocity: Theorem 2, no lag
    assert steady.metrics["errors"]["tracking"]["settle_threshold"] == 0.4


def test_track_occlusion_keeps_tracking_through_the_window():
    r = run_headless(mission("track_occlusion"))
    t = np.arange(r.series["tracking"].shape[0]) * 0.1
    inside = (t >= 27.3) & (t < 34.2)
    assert r.metrics["occluded_steps"] == int(inside.sum()) == 69
    visible = r.arrays["visible"]
    assert not visible[inside][:, 2:].any() and visible[inside][:, :2].all()
    err = r.series["target_position"]
    assert err[inside].max() < 1.0
    after = (t >= 40) & (t < 60)
    assert err[after].mean() < 0.25  # recovered after the window
    assert _errors(r, "target_position")["tail_mean"] < 0.25


@pytest.mark.parametrize("name", ["lab_constant", "lab_varying", "lab_occlusion"])
def test_lab_missions_converge_with_the_collision_term(name):
    r = run_headless(mission(name))
    e = r.metrics["errors"]
    msg = json.dumps(e)
    assert e["tracking"]["tail_mean"] < 0.1, msg  # a quarter of rho = 0.4 m
    assert e["formation"]["tail_mean"] < 0.25, msg
    assert e["relative_localization"]["tail_mean"] < 0.1, msg
    assert e["target_position"]["tail_mean"] < 0.05, msg
    assert r.metrics["min_separation_m"] > 0.3


def test_lab_occlusion_hides_the_target_from_vehicle_2_at_the_start():
    r = run_headless(mission("lab_occlusion", duration=20))
    visible = r.arrays["visible"]
    assert not visible[0, 1] and visible[0, [0, 2, 3]].all()
    assert r.metrics["occluded_steps"] > 0


def _without_wall(metrics):
    return {k: v for k, v in metrics.items() if k not in ("wall_s", "realtime_factor")}


def test_same_seed_same_metrics_and_different_seed_differs(tmp_path):
    a = run_headless(mission("track", duration=40), tmp_path / "a")
    run_headless(mission("track", duration=40), tmp_path / "b")
    c = run_headless(mission("track", duration=40, seed=2), tmp_path / "c")
    ja, jb, jc = (json.loads((tmp_path / x / "metrics.json").read_text()) for x in "abc")
    assert _without_wall(ja) == _without_wall(jb)
    assert _without_wall(ja) != _without_wall(jc)
    assert (tmp_path / "a" / "timeseries.csv").read_bytes() == (
        tmp_path / "b" / "timeseries.csv"
    ).read_bytes()
    assert a.metrics["seed"] == 1 and c.metrics["seed"] == 2


@pytest.mark.parametrize("profile", ["generic_quad", "px4_x500"])
def test_velocity_setpoints_track_as_well_as_accelerations(profile):
    """The vehicle's first-order velocity loop is compensated (controller.velocity_compensation)."""
    vehicles = {"profile": profile, "count": 4, "initial_positions": [[1, -3], [-3, 1], [-1, 2], [-2, -1]],
                "altitude": 15}
    controller = {"kp": 0.9, "kv": 0.5, "u_max": 0.7, "setpoint": "velocity"}
    r = run_headless(mission("track", vehicles=vehicles, controller=controller))
    e = r.metrics["errors"]
    assert e["tracking"]["tail_mean"] < 0.1 and e["formation"]["tail_mean"] < 0.35, json.dumps(e)


def test_a_path_graph_without_regular_degree_runs_finite():
    """Unused neighbour slots (degrees 1 and 2) must not leak NaN into any estimate."""
    adjacency = [[0, 1, 0, 0], [1, 0, 1, 0], [0, 1, 0, 1], [0, 0, 1, 0]]
    r = run_headless(mission("track", duration=60, topology={"kind": "custom", "adjacency": adjacency,
                                                             "weight": 0.3333, "target_weight": 0.3333}))
    assert all(np.isfinite(v).all() for v in r.series.values())
    assert np.isfinite(r.arrays["x_hat"]).all() and np.isfinite(r.arrays["p_hat"]).all()
    assert r.metrics["errors"]["tracking"]["tail_mean"] < 0.5


def test_bearing_phase_init_waits_for_the_first_sighting():
    """Vehicle 2 of lab_occlusion is behind the cylinder at the start: its phase becomes the bearing of
    its first target measurement, whenever that comes (formation.phase_init: bearing)."""
    r = run_headless(mission("lab_occlusion", duration=15))
    seen = r.arrays["visible"][:, 1] > 0.5
    first = int(np.argmax(seen))
    assert first > 0 and not seen[:first].any()
    rel = r.arrays["p"][first, 1] - r.arrays["p0"][first]
    bearing = np.mod(np.arctan2(rel[1], rel[0]), 2 * np.pi)
    assert abs(np.angle(np.exp(1j * (r.arrays["theta"][first, 1] - bearing)))) < 0.01
    assert abs(np.angle(np.exp(1j * (r.arrays["theta"][first - 1, 1] - bearing)))) > 0.05


@pytest.mark.parametrize("latency", [1, 3])
def test_late_messages_do_not_stop_relative_localization(latency):
    """The RLSE runs at the time of the neighbour's newest displacement and is moved forward to now."""
    perfect = run_headless(mission("track")).metrics["errors"]
    late = run_headless(mission("track", comms={"drop": 0.0, "latency_steps": latency})).metrics["errors"]
    assert late["relative_localization"]["tail_mean"] < 1.2 * perfect["relative_localization"]["tail_mean"]
    assert late["tracking"]["tail_mean"] < 0.1
