"""swarmctl tune: the search box keeps every candidate valid, the tuned file keeps the mission's text, a small
search beats the mission's gains on a short mission, bad input is one line and exit 2."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from swarmctl.config import load_mission
from swarmctl.config.loader import read_yaml
from swarmctl.core import graph
from swarmctl.errors import ConfigError
from swarmctl.sweep import one_run, overrides_for
from swarmctl.tune import (
    Gains,
    circling_accel,
    edited_yaml,
    search_box,
    tune,
    write_tuned,
)
from tests.conftest import MISSIONS, ROOT

TRACK = MISSIONS / "track.yaml"


def test_every_point_of_the_box_is_a_valid_mission_within_the_acceleration_limit() -> None:
    lm = load_mission(TRACK)
    box = search_box(lm, 3.0)
    u_star = circling_accel(lm)
    assert u_star == pytest.approx(4 * (2 * np.sin(0.025) / 0.1) ** 2)  # rho (2 sin(dtheta / 2) / T)^2, ~1 m/s^2
    u_safe = lm.mission.controller.collision.u_max  # the collision term's share of the budget
    assert box.u_limit == pytest.approx(3.0 - u_star - u_safe) and box.contains(Gains(0.9, 1.0, 1.0, 0.3333))
    raw = read_yaml(TRACK)
    eig = graph.eigenvalues_f(lm.mission.adjacency(), lm.mission.target_weights())
    rng = np.random.default_rng(7)
    for x in [np.zeros(4), np.ones(4), *rng.random((40, 4))]:
        g = box.gains(x)
        assert g.u_max + u_star + u_safe <= 3.0 + 1e-9
        chk = graph.theorem2(g.kp, g.kv, 0.1, g.u_max, eig)
        assert chk.ok and chk.spectral_radius < 1.0, g
        load_mission(TRACK, overrides_for(raw, g.point(), 1))  # the mission's own validation agrees
        assert np.allclose(box.unit(g), x, atol=2e-3)  # rounding to 4 digits moves a point but little
    with pytest.raises(ConfigError, match=r"--max-accel: max_accel: 2 m/s\^2 leaves no room for U_trac"):
        search_box(lm, 2.0, source="--max-accel")


def test_the_tuned_file_is_the_mission_with_its_keys_replaced() -> None:
    text = ("name: x  # the name\ncontroller:\n  kp: 0.9     # k_p\n  kv: 0.5\n\n  # a comment\n"
            "formation:\n  radius: 4   # rho\nmetrics: {tail_fraction: 0.25}\n")
    out = edited_yaml(text, {"controller.kp": 2.5, "controller.u_max": 0.9, "formation.phase_weight": 0.5,
                             "sensors.range_noise": 0.02}, "# tuned\n")
    assert out.startswith("# tuned\nname: x  # the name\ncontroller:\n  kp: 2.5     # k_p\n  kv: 0.5\n  u_max: 0.9\n")
    assert "  radius: 4   # rho\n  phase_weight: 0.5\n" in out and "# a comment" in out
    assert yaml.safe_load(out)["sensors"] == {"range_noise": 0.02}
    flow = edited_yaml("controller: {kp: 0.9, kv: 0.5}\n", {"controller.kp": 2.0})  # re-dumped: same data
    assert yaml.safe_load(flow) == {"controller": {"kp": 2.0, "kv": 0.5}}


def test_a_small_search_beats_the_missions_gains_within_the_constraints(tmp_path: Path) -> None:
    short = tmp_path / "short.yaml"
    short.write_text(TRACK.read_text().replace("duration: 150 ", "duration: 40  "))
    profile = tmp_path / "short-tuned-profile.yaml"
    r = tune(short, budget=16, seeds=2, workers=2, max_accel=3.0, profile_out=profile)  # 5 x 3 generations
    g, ev = r.best.evaluation.gains, r.best.evaluation
    assert r.improved and len(r.candidates) == 15 and r.box.contains(g)
    assert not r.limits.violations(ev) and r.best.score == ev.median("settle")  # feasible: scored by settle time
    assert ev.median("settle") < r.baseline.median("settle") - 5.0
    assert ev.median("tracking_tail_mean") <= max(r.baseline.median("tracking_tail_mean"), 0.03)
    out = write_tuned(r, short, tmp_path / "short-tuned.yaml", profile)
    lm = load_mission(out)  # Theorem 2 and the rest of the validation
    c = lm.mission.controller
    assert (c.kp, c.kv, c.u_max, lm.mission.formation.phase_weight) == g.values()
    assert lm.profile.max_accel == 3.0 and c.u_max + circling_accel(lm) + c.collision.u_max <= 3.0
    text = out.read_text()
    assert "# U_trac, m/s^2" in text and "# rho, m" in text and text.count("\n") >= short.read_text().count("\n")
    again = one_run(str(out), {"seed": r.seeds[0]})  # the file flies as the candidate did
    assert again["tracking_tail_mean"] == ev.rows[0]["tracking_tail_mean"]


def test_bad_input_is_one_line_naming_file_and_key_and_exit_2(tmp_path: Path) -> None:
    for args, text in (([str(tmp_path / "none.yaml")], "none.yaml: no such file"),
                       ([str(TRACK), "--max-accel", "1"], "--max-accel: max_accel: 1 m/s^2 leaves no room"),
                       ([str(TRACK), "--out", str(tmp_path / "no" / "x.yaml")], "no: --out: no such directory"),
                       ([str(TRACK), "--out", str(TRACK)], "would overwrite the mission")):
        p = subprocess.run([sys.executable, "-m", "swarmctl", "tune", *args], cwd=tmp_path, capture_output=True,
                           text=True)
        assert p.returncode == 2, p.stderr
        assert len(p.stderr.strip().splitlines()) == 1 and text in p.stderr and "Traceback" not in p.stderr
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").iterdir())  # no empty output left
    assert ROOT.is_dir()


def test_tune_on_a_dask_cluster_finds_what_the_local_engine_finds(tmp_path: Path) -> None:
    """--engine dask (a LocalCluster of two workers on loopback): the same candidates, scores and winner."""
    short = tmp_path / "short.yaml"
    short.write_text(TRACK.read_text().replace("duration: 150 ", "duration: 20  "))
    local = tune(short, budget=5, seeds=1, workers=1)
    remote = tune(short, budget=5, seeds=1, workers=2, engine="dask")
    assert [c.evaluation.gains for c in remote.candidates] == [c.evaluation.gains for c in local.candidates]
    assert [c.score for c in remote.candidates] == [c.score for c in local.candidates]
    assert remote.best.evaluation.gains == local.best.evaluation.gains
