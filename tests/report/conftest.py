"""Real run directories for the report tests: short simulated runs, made once per session."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from swarmctl.runtime.sim import run_headless
from tests.conftest import mission

DURATION = 30.0
"""s: long enough to include the occlusion window of track_occlusion (27.3 s to 34.2 s)."""


def simulate(run_dir: Path, seed: int) -> Path:
    run_headless(mission("track_occlusion", duration=DURATION, seed=seed), run_dir)
    return run_dir


@pytest.fixture(scope="session")
def occ_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return simulate(tmp_path_factory.mktemp("runs") / "seed1", 1)


@pytest.fixture(scope="session")
def occ_run_seed2(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return simulate(tmp_path_factory.mktemp("runs") / "seed2", 2)


@pytest.fixture(scope="session")
def occ_figures(occ_run: Path, tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """paths.png and errors.png of ``occ_run``, rendered once for the tests that only look at them."""
    from swarmctl.report.figures import render_figures
    from swarmctl.rundir import load_run

    return render_figures(load_run(occ_run), tmp_path_factory.mktemp("figures"))


@pytest.fixture
def partial_run(occ_run: Path, tmp_path: Path) -> Path:
    """A copy of ``occ_run`` as a kill leaves it: no metrics.json, timeseries.csv cut inside a row."""
    run_dir = tmp_path / "partial"
    shutil.copytree(occ_run, run_dir, ignore=shutil.ignore_patterns("figures", "*.rrd"))
    (run_dir / "metrics.json").unlink()
    ts = run_dir / "timeseries.csv"
    data = ts.read_bytes()
    cut = len(data) // 2
    while data[cut - 1 : cut] == b"\n":  # cut inside a row, not just after one
        cut += 1
    ts.write_bytes(data[:cut])
    return run_dir
