"""A flight killed with SIGKILL leaves a run directory that can be read and reported."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader
from rerun.error_utils import RerunWarning

from swarmctl.mavlink import mavlink_connection
from swarmctl.rundir import load_run
from tests.conftest import MISSIONS

LOSS_S = 1.0
"""At most this much of the flight may be missing from the files after the kill (wall s)."""


def _events(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().split("\n")[:-1] if line]


def _rows(path: Path) -> int:
    return max(0, path.read_text().count("\n") - 1) if path.is_file() else 0


def _processes_mentioning(text: str) -> list[int]:
    out = []
    for pid in os.listdir("/proc"):
        if pid.isdigit():
            try:
                cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            except OSError:
                continue
            if text in cmd:
                out.append(int(pid))
    return out


def _last_tlog_stamp(path: Path) -> float:
    conn = mavlink_connection(str(path))
    last = -1.0
    try:
        while (msg := conn.recv_match()) is not None:
            last = msg._timestamp
    finally:
        conn.close()
    return last


@pytest.mark.realtime
def test_kill_9_mid_flight_leaves_a_readable_run(tmp_path: Path) -> None:
    run_dir = tmp_path / "killed"
    proc = subprocess.Popen(
        [sys.executable, "-m", "swarmctl", "fly", str(MISSIONS / "track.yaml"), "--realtime", "--duration", "120",
         "--out", str(run_dir), "--quiet"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )
    try:
        deadline = time.monotonic() + 90.0
        start = None
        while time.monotonic() < deadline and proc.poll() is None:
            start = next((e for e in _events(run_dir / "events.jsonl") if e["event"] == "formation_start"), None)
            if start is not None and _rows(run_dir / "timeseries.csv") >= 30:
                break
            time.sleep(0.1)
        assert proc.poll() is None, proc.communicate()[1].decode()
        assert start is not None, "the formation never started"
        time.sleep(1.5)  # fly on: the kill lands between two flushes
        killed_at = time.time()
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate()

    # The flight ran at 10 Hz from formation_start: this many steps were done when it was killed. Step 0
    # runs at formation_start itself, and the tick after it is moved to the sensors' epoch (RealtimeLoop.
    # realign), up to one period early: at most two steps more than the wall time says.
    flown = (killed_at - start["wall"]) / 0.1
    assert not (run_dir / "metrics.json").exists()
    rows = _rows(run_dir / "timeseries.csv")
    assert flown - LOSS_S / 0.1 - 1 <= rows <= flown + 2, (rows, flown)

    run = load_run(run_dir)
    assert not run.complete and run.steps == rows and "cut short" in run.notes[0]
    assert np.array_equal(run.columns["step"], np.arange(rows))
    # The vehicles' own position reports are in the rows (the truth would have come at the end).
    assert np.isfinite(run.positions).all() and np.isnan(run.target).all()
    events = [e["event"] for e in run.events]
    assert events.count("offboard") == 4 and "formation_start" in events

    for i in range(1, 5):
        stamp = _last_tlog_stamp(run_dir / f"vehicle{i}.tlog")
        assert stamp >= killed_at - LOSS_S, (i, killed_at - stamp)

    # The recording has no footer (the kill came before it), but every chunk written before reads back.
    with pytest.warns(RerunWarning, match="no footer"):
        reader = RrdReader(run_dir / "dashboard.rrd")
    chunks = [c for c in reader.stream() if c.entity_path == "/world/vehicles" and not c.is_static]
    vehicles = sum(c.num_rows for c in chunks)
    assert all("wall" in c.timeline_names for c in chunks)  # a real-time flight has a wall-clock timeline
    assert vehicles >= flown - LOSS_S / 0.1 - 1, (vehicles, flown)

    print(f"killed after {flown:.1f} steps: {rows} CSV rows, {vehicles} dashboard rows, tlogs "
          f"{killed_at - min(_last_tlog_stamp(run_dir / f'vehicle{i}.tlog') for i in range(1, 5)):.2f} s behind")
    report = subprocess.run([sys.executable, "-m", "swarmctl", "report", str(run_dir)], capture_output=True,
                            text=True, timeout=120)
    assert report.returncode == 0, report.stderr
    assert "cut short" in report.stdout
    assert (run_dir / "figures" / "errors.png").stat().st_size > 10_000

    # The emulator child notices that its parent is gone and exits.
    deadline = time.monotonic() + 15.0
    while _processes_mentioning(str(run_dir)) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not _processes_mentioning(str(run_dir))
