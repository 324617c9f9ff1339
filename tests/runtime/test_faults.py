"""Injected faults (``faults:`` in the mission) and how the swarm rides them out, headless and over MAVLink."""

from __future__ import annotations

import numpy as np

from swarmctl.runtime.sim import run_headless
from tests.conftest import PAPER_CONTROLLER, mission

NLOS = [{"kind": "uwb_outliers", "probability": 0.05, "bias": 2.0}]


def test_uwb_outliers_are_gated_out_of_the_relative_localization() -> None:
    gated = run_headless(mission("track", faults=NLOS)).metrics["errors"]
    ungated = run_headless(mission("track", faults=NLOS, estimator={"rlse": {"outlier_gate": None}})).metrics["errors"]
    clean = run_headless(mission("track")).metrics["errors"]
    g, u, c = (e["relative_localization"]["tail_mean"] for e in (gated, ungated, clean))
    msg = f"5 % of ranges +2 m: rel-loc tail mean {g:.3f} m gated, {u:.3f} m ungated, {c:.3f} m without outliers"
    assert g < 0.5 and u > 4 * g, msg
    assert abs(g - c) < 0.05, msg  # the gate makes the outliers cost next to nothing
    assert gated["tracking"]["tail_mean"] < 0.1 and ungated["tracking"]["tail_mean"] > 0.2, msg


def test_thirty_percent_message_loss_keeps_tracking() -> None:
    lossy = run_headless(mission("track", faults=[{"kind": "message_loss", "probability": 0.3}]))
    e = lossy.metrics["errors"]
    assert e["tracking"]["tail_mean"] < 0.2, e
    sent, delivered = lossy.metrics["messages"]["sent"], lossy.metrics["messages"]["delivered"]
    # Binomial: each of the `sent` messages is lost with p = 0.3, so the loss ratio is within 4 sigma.
    assert abs(1 - delivered / sent - 0.3) < 4 * np.sqrt(0.3 * 0.7 / sent), (sent, delivered)


def test_a_fault_window_is_a_window_and_changes_no_other_random_stream() -> None:
    window = [{"kind": "uwb_outliers", "probability": 1.0, "bias": 2.0, "start": 50.0, "end": 60.0,
               "vehicles": [2]},
              {"kind": "message_loss", "probability": 0.5, "start": 100.0, "end": 110.0}]
    base = run_headless(mission("track"))
    hit = run_headless(mission("track", faults=window))
    t = np.arange(base.series["tracking"].shape[0]) * 0.1
    # Before the first window the two runs are the same to the bit: the faults draw from their own stream.
    before = t < 50.0
    for name in base.series:
        assert np.array_equal(base.series[name][before], hit.series[name][before]), name
    assert not np.array_equal(base.series["relative_localization"][(t >= 50) & (t < 61)],
                              hit.series["relative_localization"][(t >= 50) & (t < 61)])
    # Every range vehicle 2 took in the window was an outlier, and the gate kept them out.
    assert hit.series["relative_localization"][(t >= 50) & (t < 65)].max() < 1.0
    assert hit.metrics["messages"]["delivered"] < base.metrics["messages"]["delivered"]


def test_the_emulator_injects_the_same_outliers_and_the_gate_holds_over_mavlink(tmp_path) -> None:
    from swarmctl.runtime.fly import run_fly

    gated = run_fly(mission("track", duration=60, faults=NLOS), tmp_path / "gated")
    ungated = run_fly(mission("track", duration=60, faults=NLOS, estimator={"rlse": {"outlier_gate": None}}),
                      tmp_path / "ungated")
    assert gated.error is None and ungated.error is None
    g = gated.metrics["errors"]["relative_localization"]["tail_mean"]
    u = ungated.metrics["errors"]["relative_localization"]["tail_mean"]
    assert g < 0.5 and u > 4 * g, (g, u)


def test_occlusion_odometry_dropout_and_origin_jump_are_ridden_out() -> None:
    faults = [
        {"kind": "occlusion", "start": 60.0, "end": 66.0},  # nobody sees the target for 6 s
        {"kind": "odometry_dropout", "vehicles": [1], "start": 80.0, "end": 83.0},
        {"kind": "origin_jump", "at": 100.0, "offset": [5.0, -3.0], "vehicles": [3]},
    ]
    r = run_headless(mission("track", faults=faults))
    t = np.arange(r.series["tracking"].shape[0]) * 0.1
    blind = (t >= 60) & (t < 66)
    assert not r.arrays["visible"][blind].any() and r.arrays["visible"][(t >= 50) & (t < 60)].all()
    assert r.metrics["occluded_steps"] == int(blind.sum())
    # Blind, the DKF predicts with the target model: the estimate drifts but the swarm keeps tracking.
    assert r.series["target_position"][blind].max() < 1.0
    assert r.series["tracking"][(t >= 66) & (t < 100)].max() < 1.0
    # A jump of vehicle 3's private frame looks like a 5.8 m step: the RLSE gate refuses it, so the
    # relative positions stay sane and the run converges again.
    assert r.series["relative_localization"][(t >= 100) & (t < 110)].max() < 1.5
    e = r.metrics["errors"]
    assert e["tracking"]["tail_mean"] < 0.1 and e["relative_localization"]["tail_mean"] < 0.5, e


def test_fly_refuses_faults_it_cannot_inject(tmp_path) -> None:
    import pytest

    from swarmctl.errors import ConfigError
    from swarmctl.runtime.fly import run_fly

    with pytest.raises(ConfigError, match=r"faults\[0\]\.kind: odometry_dropout cannot be injected"):
        run_fly(mission("track", faults=[{"kind": "odometry_dropout", "start": 1.0}]), tmp_path / "run")


def test_false_target_detections_are_refused_by_the_screen() -> None:
    false = [{"kind": "detection_outliers", "probability": 0.05, "bias": 2.0}]
    screened = run_headless(mission("track", faults=false)).metrics["errors"]["target_position"]["tail_mean"]
    raw = run_headless(mission("track", faults=false, estimator={"screen": False})).metrics["errors"]
    clean = run_headless(mission("track")).metrics["errors"]["target_position"]["tail_mean"]
    msg = f"5 % false detections 2 m off: target error {screened:.3f} m screened, " \
          f"{raw['target_position']['tail_mean']:.3f} m unscreened, {clean:.3f} m without them"
    assert screened < clean + 0.01 and raw["target_position"]["tail_mean"] > 3 * screened, msg


def _phase_gap_error(theta: np.ndarray, alive: np.ndarray) -> float:
    """Largest deviation (rad) of the phase gaps of the vehicles in the world from 2 pi / their number."""
    a = np.sort(np.mod(theta[alive], 2 * np.pi))
    gaps = np.diff(np.concatenate([a, a[:1] + 2 * np.pi]))
    return float(np.abs(gaps - 2 * np.pi / a.size).max())


def test_a_lost_vehicle_leaves_the_formation_which_respreads_and_takes_it_back() -> None:
    lost = [{"kind": "vehicle_lost", "vehicle": 2, "at": 60.0, "returns_at": 120.0}]
    for engine in ("numpy", "compiled"):
        r = run_headless(mission("track", duration=230.0, faults=lost), engine=engine)
        t = np.arange(r.series["tracking"].shape[0]) * 0.1
        alive = r.arrays["alive"] > 0.5
        assert alive[(t >= 60) & (t < 120)].sum(axis=1).max() == 3 and alive[t >= 120].all()
        theta = r.arrays["theta"]
        # Three spread evenly (gaps 2 pi / 3 +- 0.05 rad) within 30 s, and the tracking error of the three
        # back under 0.3 m within 40 s.
        for k in np.flatnonzero((t >= 90) & (t < 120)):
            assert _phase_gap_error(theta[k], alive[k]) < 0.05, (engine, t[k])
        assert r.series["tracking"][(t >= 100) & (t < 120)].max() < 0.3, engine
        # Back at 120 s (where it stopped, 60 m behind): four evenly spread again within 40 s.
        for k in np.flatnonzero((t >= 160) & (t < 170)):
            assert _phase_gap_error(theta[k], alive[k]) < 0.05, (engine, t[k])
        # While it was away nobody heard from it, and its own camera and ranges were off.
        assert not r.arrays["visible"][(t >= 60) & (t < 120), 1].any()
        # It comes back 60 m behind the swarm with filters 60 m stale. Its agent restarts them
        # (SwarmAgents.readmit); the others' consensus and formation gates keep its stale view and its
        # distance out of their own filters and commands, so nobody is dragged away, and the four are
        # together again (centre within 0.3 m of the target) within 100 s. Without the gates the swarm
        # followed it: tracking error 25-36 m from 120 s to the end.
        tracking = r.series["tracking"]
        assert tracking[(t >= 120) & (t < 140)].max() < 16.0, engine  # ~ its own 60 m / 4 vehicles
        assert tracking[t >= 220].max() < 0.3, engine
        assert np.nanmin(r.series["min_separation"][t >= 120]) > 0.5, engine


def test_corrupt_and_replayed_neighbour_messages_are_dropped_and_counted() -> None:
    faults = [{"kind": "message_corruption", "probability": 0.2, "vehicles": [2]},
              {"kind": "message_replay", "probability": 0.1, "age": 5, "vehicles": [3]}]
    clean = run_headless(mission("track")).metrics["messages"]
    assert clean["rejected_implausible"] == clean["rejected_stale"] == 0
    for engine in ("numpy", "compiled"):
        r = run_headless(mission("track", faults=faults), engine=engine)
        msgs, steps = r.metrics["messages"], 1500
        # Vehicles 2 and 3 each talk to every slot that holds them: two ring neighbours and one bypass edge.
        slots = mission("track").mission.slots()
        hearers = [int(((slots.ids == v) & slots.used).sum()) for v in (1, 2)]
        assert hearers == [3, 3]
        expect_bad, expect_old = 0.2 * steps * hearers[0], 0.1 * steps * hearers[1]
        assert abs(msgs["rejected_implausible"] - expect_bad) < 0.15 * expect_bad, (engine, msgs)
        assert abs(msgs["rejected_stale"] - expect_old) < 0.2 * expect_old, (engine, msgs)
        assert msgs["delivered"] == msgs["sent"] - msgs["rejected_implausible"] - msgs["rejected_stale"]
        e = r.metrics["errors"]
        assert e["tracking"]["tail_mean"] < 0.2 and e["relative_localization"]["tail_mean"] < 0.5, (engine, e)
        assert np.isfinite(r.arrays["x_hat"]).all()  # nothing impossible got into any estimate


def test_the_compiled_screen_and_message_check_match_the_core() -> None:
    from swarmctl.core import agent, messages
    from swarmctl.fast import kernel
    from swarmctl.runtime.run import SwarmAgents
    from swarmctl.runtime.sim import seeds

    lm = mission("track", faults=[{"kind": "detection_outliers", "probability": 0.3, "bias": 3.0},
                                  {"kind": "origin_jump", "at": 5.0, "offset": [9.0, 0.0]}])
    rng_world, rng_comms, seed = seeds(lm.mission.seed)
    from sitl.world import World

    world = World(lm.mission, lm.profile, rng_world)
    swarm = SwarmAgents(lm, rng_comms, seed, 200, "numpy")
    refused_c = refused_k = None
    changed = 0
    for _ in range(200):
        meas = world.sense()
        a, refused_c = agent.screen(swarm.params, swarm.state, meas, refused_c)
        b, refused_k = kernel.screen(swarm.params, swarm.state, meas, refused_k)
        for x, y in ((a.delta, b.delta), (a.target, b.target), (a.target_valid, b.target_valid)):
            np.testing.assert_array_equal(x, y)
        np.testing.assert_array_equal(refused_c, refused_k)
        changed += int((a.target_valid != meas.target_valid).sum() + np.isnan(a.delta).any(axis=1).sum())
        cmd = swarm.step(meas, world.alive, p=world.position, v=world.velocity, alt=world.altitude,
                         p0=world.target.position, v0=world.target.velocity, visible=world.visible)
        world.step(cmd.accel)
    assert changed > 10  # the screen did refuse things on this run
    rng = np.random.default_rng(3)
    for _ in range(200):
        data = rng.normal(0, 10, (6, messages.width(6)))
        data[rng.random(data.shape) < 0.02] = np.nan
        data[rng.random(data.shape) < 0.01] = 1e9
        data[:, messages.STAMP] = rng.integers(-1, 5, 6)
        m = messages.AgentMessage(data, 6)
        np.testing.assert_array_equal(messages.plausible(m), kernel.plausible(m))


def test_sim_refuses_faults_that_need_mavlink_vehicles() -> None:
    import pytest

    from swarmctl.errors import ConfigError

    for i, fault in enumerate(({"kind": "link_cut", "vehicles": [1], "start": 5.0, "end": 8.0},
                               {"kind": "controller_stopped", "vehicle": 2, "at": 5.0},
                               {"kind": "low_battery", "vehicles": [1], "at": 5.0, "remaining": 5})):
        faults = [{"kind": "message_loss", "probability": 0.1}] * i + [fault]
        with pytest.raises(ConfigError, match=rf"faults\[{i}\]\.kind: {fault['kind']} needs MAVLink vehicles"):
            run_headless(mission("track", faults=faults))


def test_late_messages_in_a_latency_window_are_ridden_out() -> None:
    # Every neighbour message arrives 5 periods (0.5 s) late from 60 s to 90 s, then on time again.
    late = run_headless(mission("track", faults=[{"kind": "message_latency", "steps": 5, "start": 60.0, "end": 90.0}]))
    base = run_headless(mission("track"))
    t = np.arange(late.series["tracking"].shape[0]) * 0.1
    before, inside = t < 60.0, (t >= 60.0) & (t < 90.0)
    assert np.array_equal(base.series["tracking"][before], late.series["tracking"][before])
    assert not np.array_equal(base.series["target_position"][inside], late.series["target_position"][inside])
    e = late.metrics["errors"]
    assert late.series["tracking"][inside].max() < 0.3 and e["tracking"]["tail_mean"] < 0.1, e["tracking"]
    assert e["target_position"]["tail_mean"] < 0.25, e["target_position"]
    # 5 steps late, every message is held back: the slots keep their older messages meanwhile.
    assert late.metrics["messages"]["delivered"] < base.metrics["messages"]["delivered"]


def test_the_separation_guard_stops_a_run_that_comes_too_close(tmp_path) -> None:
    import json

    # With the paper's controller (no collision term) track.yaml's vehicles pass 0.10 m apart in the start: a
    # 0.5 m hard limit stops the run there; the lab missions (collision term on) never trip their 0.08 m.
    r = run_headless(mission("track", controller=PAPER_CONTROLLER, safety={"hard_separation": 0.5}),
                     tmp_path / "run")
    stops = [e for e in map(json.loads, (tmp_path / "run" / "events.jsonl").read_text().splitlines())
             if e["event"] == "emergency_stop"]
    assert len(stops) == 1 and stops[0]["distance_m"] < 0.5 and len(stops[0]["vehicles"]) == 2
    assert r.series["tracking"].shape[0] == round(stops[0]["t"] / 0.1) + 1 < 1500
    assert [e for e in r.events if e["event"] == "emergency_stop"] == stops
    assert not any(e["event"] == "emergency_stop" for e in run_headless(mission("lab_constant")).events)


SIX = {"count": 6, "initial_positions": [[1, -3], [-3, 1], [-1, 2], [-2, -1], [2, 2], [3, -1]], "altitude": 15}


def test_the_ring_closes_around_lost_vehicles() -> None:
    # Vehicles 2 and 5 of a ring of six are lost at 60 s: the ring splits into 6-1 and 3-4. With the
    # bypass edges (topology.rewire, the default) it closes into the ring 1-3-4-6: the four spread evenly
    # and track; without them each half spreads on its own.
    lost = [{"kind": "vehicle_lost", "vehicle": 2, "at": 60.0}, {"kind": "vehicle_lost", "vehicle": 5, "at": 60.0}]
    out = {}
    for rewire, engine in ((True, "numpy"), (True, "compiled"), (False, "compiled")):
        topology = {"kind": "ring", "weight": 0.3333, "target_weight": 0.3333, "rewire": rewire}
        r = run_headless(mission("track", duration=150.0, vehicles=SIX, faults=lost, topology=topology), engine=engine)
        t = np.arange(r.series["tracking"].shape[0]) * 0.1
        alive = r.arrays["alive"] > 0.5
        gaps = max(_phase_gap_error(r.arrays["theta"][k], alive[k]) for k in np.flatnonzero(t >= 120))
        out[rewire, engine] = (gaps, float(r.series["tracking"][t >= 110].max()), r.metrics["tail_min_separation_m"])
    (gap, track, sep), (gap_c, track_c, _), (gap_split, track_split, sep_split) = out.values()
    msg = f"re-wired: gaps {gap:.3g} rad, tracking {track:.3f} m, sep {sep:.2f} m; split: {gap_split:.3g}, " \
          f"{track_split:.3f}, {sep_split:.2f}"
    assert gap < 0.05 and track < 0.1 and sep > 4.0, msg
    assert abs(gap_c - gap) < 1e-6 and abs(track_c - track) < 1e-6, msg  # the compiled twin agrees
    assert gap_split > 0.5 and track_split > track and sep_split < sep, msg
