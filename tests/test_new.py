"""``swarmctl new N``: a mission for N vehicles from the rules of docs/large-swarms.md that passes check and flies."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from swarmctl.cli import main
from swarmctl.config import load_mission
from swarmctl.config.scaling import rules
from swarmctl.runtime.sim import run_headless

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("n", [2, 4, 7, 16, 64, 256])
def test_every_size_passes_check(n: int, tmp_path: Path) -> None:
    out = tmp_path / f"s{n}.yaml"
    assert main(["new", str(n), "--out", str(out)]) == 0
    assert main(["check", str(out)]) == 0
    lm = load_mission(out)
    m = lm.mission
    assert m.vehicles.count == n and len(m.vehicles.initial_positions) == n
    # the rules: neighbours >= 4.7 m apart on the circle, the camera sees 1.25 rho, the circling within the budget
    import math

    assert 2 * m.formation.radius * math.sin(math.pi / n) >= 4.7 or m.formation.radius == 4.0
    assert m.vehicles.altitude >= 1.25 * m.formation.radius - 1e-9
    v_c = 2 * m.formation.radius * math.sin(m.formation.phase_step / 2) / m.period
    assert 1.0 + v_c <= lm.profile.max_speed / 2 + 1e-9
    assert v_c**2 / m.formation.radius <= lm.profile.max_accel - 2.0 - 2.0 + 1e-6
    text = out.read_text()
    for r in rules(n, max_speed=lm.profile.max_speed, max_accel=lm.profile.max_accel):
        assert f"# {r.key} = " in text  # the header names the rule behind each derived value


def test_a_new_mission_of_sixteen_flies_and_keeps_its_distance(tmp_path: Path) -> None:
    out = tmp_path / "s16.yaml"
    assert main(["new", "16", "--out", str(out), "--duration", "60"]) == 0
    r = run_headless(load_mission(out))
    e = r.metrics["errors"]
    assert e["formation"]["tail_mean"] < 0.3 and e["tracking"]["tail_mean"] < 0.05, json.dumps(e)
    assert e["formation"]["settle_s"] is not None and r.metrics["min_separation_m"] > 2.0
    assert r.metrics["phase_groups"] == 16 and r.metrics["unsafe_passes"] == 0


def test_stdout_options_and_bad_input(tmp_path: Path) -> None:
    run = subprocess.run([sys.executable, "-m", "swarmctl", "new", "8", "--graph", "complete", "--radius", "10",
                          "--name", "octet"], capture_output=True, text=True, cwd=tmp_path)
    assert run.returncode == 0, run.stderr
    doc = yaml.safe_load(run.stdout)
    assert doc["name"] == "octet" and doc["topology"]["kind"] == "complete" and doc["formation"]["radius"] == 10
    assert not list(tmp_path.iterdir())  # nothing written without --out
    for args, text in ((["1"], "N: a formation needs at least 2 vehicles"),
                       (["8", "--radius", "-1"], "--radius: must be > 0 m"),
                       (["8", "--out", str(tmp_path / "no" / "x.yaml")], "--out: no such directory"),
                       (["8", "--profile", "nonesuch"], "nonesuch")):
        bad = subprocess.run([sys.executable, "-m", "swarmctl", "new", *args], capture_output=True, text=True,
                             cwd=tmp_path)
        assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1 and text in bad.stderr, bad.stderr
        assert "Traceback" not in bad.stderr
