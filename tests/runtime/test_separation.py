"""Separation as a safety property (docs/safety.md, "Separation"): the whole-run closest approach with its
time and pair, an ``unsafe`` event per pass inside ``safety.min_separation``, the exit status, and the shipped
missions' separation over seeds."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from swarmctl.runtime.metrics import separation_safety
from swarmctl.runtime.sim import run_headless
from tests.conftest import MISSIONS, PAPER_CONTROLLER, mission


def _arrays(p: np.ndarray, alive: np.ndarray | None = None) -> dict[str, np.ndarray]:
    a = {"p": p, "alt": np.full(p.shape[:2], 15.0)}
    if alive is not None:
        a["alive"] = alive
    return a


def test_each_pass_inside_the_limit_is_one_event_naming_its_closest_moment_and_pair() -> None:
    steps = 12
    p = np.zeros((steps, 3, 2))
    p[:, 1, 1] = 5.0
    p[:, 2, 0] = [5, 4, 3, 0.5, 0.3, 0.6, 3, 3, 0.9, 3, 3, 3]  # vehicle 3 passes vehicle 1 twice
    sep = np.array([min(np.hypot(*(p[k, i] - p[k, j])) for i, j in ((0, 1), (0, 2), (1, 2))) for k in range(steps)])
    figures, events = separation_safety(_arrays(p), sep, 1.0, 0.1)
    assert figures == {"min_separation_t_s": 0.4, "min_separation_vehicles": [1, 3], "min_separation_limit_m": 1.0,
                       "unsafe_passes": 2}
    assert [(e["step"], e["closest_t"], e["distance_m"], e["vehicles"], e["duration_s"]) for e in events] == [
        (3, 0.4, 0.3, [1, 3], 0.3), (8, 0.8, 0.9, [1, 3], 0.1)]
    assert all(e["event"] == "unsafe" and e["kind"] == "error" and e["limit_m"] == 1.0 for e in events)
    assert separation_safety(_arrays(p), sep, 0.0, 0.1)[1] == []  # 0: the limit is off
    # a lost vehicle is out of the world: its position is no pass
    alive = np.ones((steps, 3))
    alive[:, 2] = 0.0
    figures, events = separation_safety(_arrays(p, alive), np.full(steps, 5.0), 1.0, 0.1)
    assert events == [] and figures["min_separation_vehicles"] == [1, 2]


def test_a_near_collision_is_an_unsafe_event_a_summary_line_and_exit_status_3(tmp_path: Path) -> None:
    """track.yaml as it was shipped (the paper's k_v and U_trac, no collision term): seed 2 passes 6 mm apart."""
    mission_file = tmp_path / "paper.yaml"
    text = (MISSIONS / "track.yaml").read_text()
    mission_file.write_text(text.replace("duration: 150 ", "duration: 20  "))
    args = [sys.executable, "-m", "swarmctl", "sim", str(mission_file), "--seed", "2", "--no-record", "--out",
            str(tmp_path / "r"),
            "--set", "controller.kv=0.5", "--set", "controller.u_max=0.7", "--set", "controller.collision=null"]
    p = subprocess.run(args, capture_output=True, text=True, timeout=300)
    assert p.returncode == 3, p.stdout + p.stderr
    m = json.loads((tmp_path / "r" / "metrics.json").read_text())
    assert m["min_separation_m"] < 0.05 and m["min_separation_t_s"] == pytest.approx(2.8)
    assert m["min_separation_vehicles"] == [1, 3] and m["unsafe_passes"] >= 1 and m["min_separation_limit_m"] == 1.0
    events = [json.loads(line) for line in (tmp_path / "r" / "events.jsonl").read_text().splitlines()]
    unsafe = [e for e in events if e["event"] == "unsafe"]
    assert len(unsafe) == m["unsafe_passes"] and unsafe[0]["vehicles"] == [1, 3]
    assert "error: unsafe: " in p.stdout and "at t = 2.8 s (vehicles 1 and 3)" in p.stdout
    # the same flight with the shipped defaults: no pass, exit 0
    args = args[:-6]
    args[args.index(str(tmp_path / "r"))] = str(tmp_path / "r2")
    p = subprocess.run(args, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "error: unsafe" not in p.stdout


def test_the_limit_is_twice_the_airframe_span_unless_the_mission_sets_it() -> None:
    assert mission("track").separation_limit() == 1.0  # generic_quad: 0.5 m
    assert mission("lab_constant").separation_limit() == pytest.approx(0.184)  # Crazyflie: 92 mm
    assert mission("track", safety={"min_separation": 2.5}).separation_limit() == 2.5
    r = run_headless(mission("track", duration=10, safety={"min_separation": 3.0}))
    assert r.metrics["unsafe_passes"] >= 1  # the start: four vehicles within 2.24 m of each other


TRACK_MISSIONS = ("track", "track_occlusion", "track_varying", "track_ardupilot")
LAB_MISSIONS = ("lab_constant", "lab_occlusion", "lab_varying", "lab_crazyflie")


@pytest.mark.parametrize("name", TRACK_MISSIONS + LAB_MISSIONS)
def test_shipped_missions_keep_their_separation_on_every_seed(name: str) -> None:
    """Seeds 0-19, headless: >= 1.0 m on the track missions (rho = 4 m), >= 0.2 m on the lab missions."""
    bound = 1.0 if name.startswith("track") else 0.2
    worst = []
    for seed in range(20):
        r = run_headless(mission(name, seed=seed))
        worst.append(r.metrics["min_separation_m"])
        assert r.metrics["unsafe_passes"] == 0, (seed, r.metrics["min_separation_m"])
    assert min(worst) >= bound, worst


def test_the_papers_literal_ring_is_flagged_in_the_results_not_only_in_check() -> None:
    """formation.phase_graph: topology settles into two clusters on the ring of four: two pairs share a point."""
    from swarmctl.report.text import metrics_lines
    from swarmctl.runtime.metrics import phase_groups

    assert phase_groups(np.array([0.0, 0.01, np.pi, np.pi + 0.02])) == 2
    assert phase_groups(np.array([0.0, np.pi / 2, np.pi, 3 * np.pi / 2])) == 4
    assert phase_groups(np.array([0.0, 2 * np.pi - 0.01])) == 1  # across 0
    literal = run_headless(mission("track", formation={"radius": 4, "phase_step": 0.05, "phase_graph": "topology"},
                                   controller=PAPER_CONTROLLER))
    m = literal.metrics
    assert m["phase_groups"] == 2 and m["unsafe_passes"] >= 1
    assert any("the phases ended in 2 groups for 4 vehicles" in line for line in metrics_lines(m))
    assert run_headless(mission("track")).metrics["phase_groups"] == 4
