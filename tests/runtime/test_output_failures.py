"""A run directory on a disk that fills up (a small tmpfs): the run goes on, each failed file is reported once
with its name, what memory holds is written again at the end, and the exit status says what was lost
(docs/safety.md, "Output failures")."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from swarmctl.dashboard import DashboardOptions
from swarmctl.runtime.fly import FlyStatus, run_fly
from swarmctl.runtime.sim import run_headless
from tests.conftest import MISSIONS, mission


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    """A 4 MB tmpfs (a track.yaml run directory without its dashboard takes about 2 MB)."""
    where = tmp_path / "disk"
    where.mkdir()
    p = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(where)], capture_output=True,
                       text=True)
    if p.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root): {p.stderr.strip()}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], check=False)


def _fill(disk: Path, leave: int = 0) -> Path:
    """Take every free byte of ``disk`` but ``leave`` with one file (removed to free the disk again)."""
    filler = disk / "filler"
    st = os.statvfs(disk)
    with open(filler, "wb", buffering=0) as fh:  # unbuffered: every failed write is seen here
        try:
            fh.write(b"\0" * max(0, st.f_bavail * st.f_frsize - leave))
            while not leave:
                fh.write(b"\0" * 4096)
        except OSError:
            pass
    return filler


def test_a_full_disk_midway_through_sim_is_reported_once_and_nothing_is_lost(small_disk: Path) -> None:
    reports: list[tuple[str, str]] = []
    filler: list[Path] = []

    def progress(step: int, steps: int, tracking: float) -> None:
        if step == 250:
            filler.append(_fill(small_disk))  # the disk fills while the run goes on
        elif step == 1250:
            filler[0].unlink()  # and is freed before its end

    lm = mission("track")
    ticks = iter(range(10**9))  # a wall clock that moves 1 s per reading: the rows go out at every step
    r = run_headless(lm, small_disk / "run", progress=progress, dashboard=DashboardOptions(record=False),
                     wall_clock=lambda: float(next(ticks)),
                     on_output_failure=lambda p, e: reports.append((p.name, e.strerror or "")))
    names = [name for name, _ in reports]
    assert "timeseries.csv" in names and len(names) == len(set(names)), reports  # each file once, by name
    assert all(why == "No space left on device" for _, why in reports)
    assert r.outputs_lost == {}  # the end wrote everything again
    m = json.loads((small_disk / "run" / "metrics.json").read_text())
    assert str(small_disk / "run" / "timeseries.csv") in m["outputs"]["recovered"]
    rows = list(csv.reader((small_disk / "run" / "timeseries.csv").read_text().splitlines()))
    assert len(rows) == 1 + lm.mission.steps
    # the same numbers as a run on a good disk
    clean = run_headless(mission("track"))
    assert m["errors"] == clean.metrics["errors"]
    tracking = np.array([float(row[2]) for row in rows[1:]])
    assert np.allclose(tracking, clean.series["tracking"], rtol=1e-8)


def _fly_cli(disk: Path, *extra: str, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    """``swarmctl fly track.yaml`` with its run directory on ``disk``, of which 300 kB are left free."""
    _fill(disk, leave=300_000)
    return subprocess.run([sys.executable, "-m", "swarmctl", "fly", str(MISSIONS / "track.yaml"), "--out",
                           str(disk / "run"), *extra], capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, "NO_COLOR": "1"})


def _stderr_files(p: subprocess.CompletedProcess[str]) -> list[str]:
    return [line.split("cannot write ", 1)[1].split(":", 1)[0] for line in p.stderr.splitlines()
            if "swarmctl: error: cannot write " in line]


def test_fly_in_lockstep_on_a_full_disk_flies_to_its_end_and_exits_4(small_disk: Path) -> None:
    p = _fly_cli(small_disk)
    assert p.returncode == 4, p.stdout + p.stderr
    assert "flight completed (land)" in p.stdout and "Traceback" not in p.stderr
    failed = _stderr_files(p)
    assert len(failed) == len(set(failed)) and any(f.endswith("timeseries.csv") for f in failed), p.stderr
    lost = [line for line in p.stderr.splitlines() if line.startswith("swarmctl: error: not written: ")]
    assert lost and all("No space left on device" in line for line in lost)


@pytest.mark.realtime
def test_fly_in_real_time_on_a_full_disk_flies_to_its_end_and_exits_4(small_disk: Path) -> None:
    p = _fly_cli(small_disk, "--realtime", "--duration", "15")
    assert p.returncode == 4, p.stdout + p.stderr
    assert "flight completed (land)" in p.stdout and "Traceback" not in p.stderr
    assert any(f.endswith("timeseries.csv") or f.endswith(".tlog") for f in _stderr_files(p)), p.stderr


def test_the_mission_can_land_every_vehicle_on_an_output_failure(small_disk: Path) -> None:
    filled: list[Path] = []

    def progress(st: FlyStatus) -> None:
        if st.phase == "formation" and st.step >= 100 and not filled:
            filled.append(_fill(small_disk))

    lm = mission("track", safety={"on_output_failure": "land"})
    reports: list[Any] = []
    r = run_fly(lm, small_disk / "run", progress=progress, dashboard=DashboardOptions(record=False),
                on_output_failure=lambda p, e: reports.append(p))
    assert reports and r.error is not None and "cannot write" in str(r.error) and "landing every vehicle" in str(
        r.error)
    steps = r.metrics["flight"]["formation_steps"]
    assert 100 <= steps < 200  # it stopped at once
    assert r.metrics["flight"]["phase"] == "land"
    assert r.outputs_lost  # the disk stayed full
