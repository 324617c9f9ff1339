"""swarmctl sweep: the grid, the runs it makes (equal to single runs), resuming, bad settings."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest

import swarmctl.sweep as sweep_module
from swarmctl.config.loader import read_yaml
from swarmctl.runtime.sim import run_headless
from swarmctl.sweep import Setting, Sweep, grid, overrides_for
from tests.conftest import MISSIONS, ROOT, mission

LAB = MISSIONS / "lab_constant.yaml"


def test_settings_make_a_grid_of_nested_overrides() -> None:
    s = [Setting.parse("controller.kp=0.5,0.9"), Setting.parse("estimator.rlse.forgetting=0.9,0.95,0.99")]
    points = grid(s)
    assert len(points) == 6 and points[0] == {"controller.kp": 0.5, "estimator.rlse.forgetting": 0.9}
    raw = read_yaml(LAB)
    o = overrides_for(raw, points[-1], seed=7)
    assert o["seed"] == 7 and o["controller"]["kp"] == 0.9 and o["estimator"]["rlse"]["forgetting"] == 0.99
    assert o["controller"]["collision"] == raw["controller"]["collision"]  # the rest of the section is kept
    assert Setting.parse("formation.phase_init=random,bearing").values == ("random", "bearing")
    with pytest.raises(ValueError, match="expected KEY=VALUE"):
        Setting.parse("controller.kp")
    # a list is one value: its commas are its own
    assert Setting.parse("topology.offsets=[1, 4],[1,2, 6]").values == ([1, 4], [1, 2, 6])
    with pytest.raises(ValueError, match=r"topology.offsets: '\[1' is not a YAML value"):
        Setting.parse("topology.offsets=[1")


def test_a_sweep_runs_every_point_and_seed_as_single_runs_would(tmp_path: Path) -> None:
    settings = (Setting("controller.kp", (0.5, 0.9)), Setting("duration", (10,)))
    rows = Sweep(LAB, settings, (1, 2), tmp_path / "s", workers=2).run()
    assert len(rows) == 4 and all(r["status"] == "ok" for r in rows)
    row = next(r for r in rows if r["controller.kp"] == "0.9" and r["seed"] == "2")
    direct = run_headless(mission("lab_constant", duration=10, seed=2,
                                  controller={**read_yaml(LAB)["controller"], "kp": 0.9})).metrics["errors"]
    for name in sweep_module.ERRORS:
        assert float(row[f"{name}_tail_mean"]) == pytest.approx(direct[name]["tail_mean"], rel=1e-12), name
    summary = list(csv.DictReader((tmp_path / "s" / "summary.csv").read_text().splitlines()))
    assert [(s["controller.kp"], s["runs"]) for s in summary] == [("0.5", "2"), ("0.9", "2")]
    assert (tmp_path / "s" / "errors.png").stat().st_size > 10_000


def test_an_interrupted_sweep_runs_only_what_is_missing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    settings = (Setting("duration", (5,)),)
    out = tmp_path / "s"
    Sweep(LAB, settings, (1, 2, 3), out).run()
    path = out / "runs.csv"
    lines = path.read_text().splitlines(keepends=True)
    # Killed while writing the third run's row: two complete rows and a cut one.
    path.write_text("".join(lines[:3]) + lines[3][:40])
    ran: list[int] = []
    real = sweep_module.one_run

    def counting(mission_path: str, overrides: dict, transport: str = "headless") -> dict:
        ran.append(overrides["seed"])
        return real(mission_path, overrides, transport)

    monkeypatch.setattr(sweep_module, "one_run", counting)
    rows = Sweep(LAB, settings, (1, 2, 3), out).run()
    assert ran == [3] and [r["seed"] for r in rows] == ["1", "2", "3"]
    assert path.read_text().splitlines()[:3] == [line.rstrip("\n") for line in lines[:3]]  # kept as they were
    ran.clear()
    Sweep(LAB, settings, (1, 2, 3), out).run()
    assert ran == []  # a finished run is never run again


def test_a_bad_setting_is_one_line_and_exit_2(tmp_path: Path) -> None:
    for setting, text in (("controller.kpp=1", "controller.kpp"), ("controller.kp=-1", "controller.kp"),
                          ("controller.kp", "expected KEY=VALUE")):
        p = subprocess.run([sys.executable, "-m", "swarmctl", "sweep", str(LAB), "--seeds", "1", "--set", setting,
                            "--out", str(tmp_path / "x")], cwd=ROOT, capture_output=True, text=True)
        assert p.returncode == 2, p.stderr
        assert len(p.stderr.strip().splitlines()) == 1 and text in p.stderr and "Traceback" not in p.stderr


def test_a_sweep_over_mavlink_flies_each_run_against_its_own_emulator(tmp_path: Path) -> None:
    from swarmctl.runtime.fly import run_fly

    settings = (Setting("duration", (10,)),)
    rows = Sweep(MISSIONS / "track.yaml", settings, (1, 2), tmp_path / "m", workers=2, transport="mavlink").run()
    assert [r["status"] for r in rows] == ["ok", "ok"]
    direct = run_fly(mission("track", duration=10, seed=2)).metrics["errors"]  # lockstep: the same numbers
    row = rows[1]
    for name in sweep_module.ERRORS:
        assert float(row[f"{name}_tail_mean"]) == pytest.approx(direct[name]["tail_mean"], rel=1e-9), name


def test_a_dask_sweep_has_the_rows_of_a_local_one_and_resumes(tmp_path: Path) -> None:
    """--engine dask on a LocalCluster of two workers (on loopback): the same rows as the local engine for the
    same plan; started again, it runs nothing (and starts no cluster: no progress line)."""
    import pyarrow.parquet as pq  # rerun-sdk depends on pyarrow, so a sweep always writes runs.parquet

    seed = read_yaml(LAB)["seed"]
    settings = (Setting("controller.kp", (0.5, 0.9)), Setting("duration", (10,)))
    local = Sweep(LAB, settings, (seed, seed + 1), tmp_path / "local").run()
    cmd = [sys.executable, "-m", "swarmctl", "sweep", str(LAB), "--seeds", "2", "--set", "controller.kp=0.5,0.9",
           "--set", "duration=10", "--engine", "dask", "--workers", "2", "--out", str(tmp_path / "dask")]
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    path = tmp_path / "dask" / "runs.csv"
    remote = {r["key"]: r for r in csv.DictReader(path.read_text().splitlines())}
    assert sorted(remote) == sorted(r["key"] for r in local) and all(r["status"] == "ok" for r in local)
    for row in local:
        other = remote[row["key"]]
        assert {k: v for k, v in row.items() if k != "wall_s"} == {k: v for k, v in other.items() if k != "wall_s"}
    table = pq.read_table(tmp_path / "dask" / "runs.parquet")
    assert table.num_rows == 4 and str(table.schema.field("tracking_tail_mean").type) == "double"
    before = path.read_bytes()
    again = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert again.returncode == 0, again.stderr
    assert path.read_bytes() == before and "sweep: " not in again.stderr  # nothing ran


def test_the_local_path_never_imports_dask(tmp_path: Path) -> None:
    code = ("import sys; from pathlib import Path; from swarmctl.cli import parser; from swarmctl.sweep import "
            f"Setting, Sweep; parser(); Sweep(Path({str(LAB)!r}), (Setting('duration', (2,)),), (1, 2), "
            f"Path({str(tmp_path)!r})).run(); assert not {{'dask', 'distributed'}} & set(sys.modules)")
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    p = subprocess.run([sys.executable, "-m", "swarmctl", "sweep", str(LAB), "--scheduler", "tcp://127.0.0.1:8786",
                        "--out", str(tmp_path / "x")], cwd=ROOT, capture_output=True, text=True)
    assert p.returncode == 2 and p.stderr.strip() == "swarmctl: error: --scheduler needs --engine dask"


def test_a_resume_with_a_changed_mission_is_refused_unless_a_new_series(tmp_path: Path) -> None:
    """Edited between two starts on one --out, the mission's runs would pool two versions (issue 18)."""
    mission_file = tmp_path / "lab.yaml"
    mission_file.write_text(LAB.read_text().replace("duration: 120 ", "duration: 5   "))
    out = tmp_path / "s"
    first = Sweep(mission_file, (), (1, 2), out).run()
    assert len(first) == 2
    mission_file.write_text(mission_file.read_text().replace("kv: ", "kv: 0.1 #", 1))
    cmd = [sys.executable, "-m", "swarmctl", "sweep", str(mission_file), "--seeds", "2", "--out", str(out), "--quiet"]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert "runs.csv: holds runs of another version of" in p.stderr and "--new-series" in p.stderr
    p = subprocess.run([*cmd, "--new-series"], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    rows = list(csv.DictReader((out / "runs.csv").read_text().splitlines()))
    assert len(rows) == 4 and len({json.loads(r["key"])["mission"] for r in rows}) == 2  # both kept, apart
    summary = list(csv.DictReader((out / "summary.csv").read_text().splitlines()))
    assert [s["runs"] for s in summary] == ["2"]  # the new version's own runs
    assert float(summary[0]["min_separation_min_m"]) > 0 and summary[0]["formation_settle_median_s"]
    # this version's series resumes without the flag (nothing left to run); the first is not pooled with it
    assert len(Sweep(mission_file, (), (1, 2), out).run()) == 2


def test_a_run_closer_than_the_limit_is_an_unsafe_row_counted_in_the_summary(tmp_path: Path) -> None:
    settings = (Setting("duration", (5,)), Setting("safety.min_separation", (0, 5.0)))
    rows = Sweep(LAB, settings, (1,), tmp_path / "s").run()
    assert [(r["safety.min_separation"], r["status"]) for r in rows] == [("0", "ok"), ("5.0", "unsafe")]
    assert int(rows[1]["unsafe_passes"]) >= 1
    summary = list(csv.DictReader((tmp_path / "s" / "summary.csv").read_text().splitlines()))
    assert [(s["unsafe"], s["failed"]) for s in summary] == [("0", "0"), ("1", "0")]
    assert summary[1]["tracking_median"] == summary[0]["tracking_median"]  # an unsafe run's figures still count
