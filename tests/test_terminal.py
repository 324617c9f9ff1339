"""What a user sees on the terminal: the preflight table, the progress line, plain output in pipes."""

from __future__ import annotations

import math
import subprocess
import sys

from rich.console import Console

from swarmctl.runtime.fly import LOADING_PHASE, FlyStatus, VehicleRow
from swarmctl.terminal import fly_display
from tests.conftest import MISSIONS


def _render(renderable) -> str:
    console = Console(width=140, record=True, force_terminal=False, color_system=None)
    console.print(renderable)
    return console.export_text()


def test_preflight_table_then_the_formation_progress_line() -> None:
    rows = (VehicleRow(1, "ok", "HOLD", False, "ok", 80), VehicleRow(2, "waiting", "?", False, "no home position", 0))
    text = _render(fly_display("track", FlyStatus("preflight", 1.9, -1, 3000, math.nan, math.nan, ("HOLD", "?"), rows)))
    lines = text.splitlines()
    assert lines[0].startswith("track: preflight")
    assert lines[1].split() == ["vehicle", "link", "mode", "armed", "estimator", "packets"]
    assert lines[2].split() == ["1", "ok", "HOLD", "no", "ok", "80"]
    assert lines[3].split()[:4] == ["2", "waiting", "?", "no"] and "no home position" in lines[3]
    st = FlyStatus("formation", 42.0, 299, 3000, 61.5, 0.123, ("OFFBOARD",) * 4, rows, eta_s=4.4)
    line = _render(fly_display("track", st)).strip()
    assert "300/3000" in line and "61.5x" in line and "ETA 4 s" in line and "0.12 m" in line
    assert line.endswith("offboard 4/4")


def test_before_the_links_the_line_is_the_phase_alone() -> None:
    st = FlyStatus(LOADING_PHASE, 0.0, -1, 3000, math.nan, math.nan, ())
    assert _render(fly_display("track", st)).strip() == f"track: {LOADING_PHASE}"


def test_piped_output_is_plain_and_a_run_without_dashboard_never_loads_rerun(tmp_path) -> None:
    code = (
        "import sys; from swarmctl.cli import main; rc = main(sys.argv[1:]); "
        "print('RERUN_LOADED', 'rerun' in sys.modules, file=sys.stderr); sys.exit(rc)"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code, "sim", str(MISSIONS / "track.yaml"), "--duration", "10", "--out",
         str(tmp_path / "run"), "--no-record"],
        capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert "\x1b[" not in proc.stdout and "\x1b[" not in proc.stderr  # no colours, no cursor moves in a pipe
    assert proc.stdout.splitlines()[1].split()[:2] == ["final", "tail"]  # the plain table for scripts
    assert "RERUN_LOADED False" in proc.stderr
    assert not (tmp_path / "run" / "dashboard.rrd").exists()
