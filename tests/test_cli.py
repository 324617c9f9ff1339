"""The command line as a user runs it."""

import json
import subprocess
import sys

import pytest

from swarmctl import __version__
from swarmctl.cli import main
from tests.conftest import MISSIONS


def test_version_and_help(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0 and capsys.readouterr().out.strip() == f"swarmctl {__version__}"
    for argv in (["--help"], ["sim", "--help"], ["check", "--help"]):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 0
        assert "usage: swarmctl" in capsys.readouterr().out


def test_check_prints_the_derived_quantities(capsys):
    assert main(["check", str(MISSIONS / "track.yaml")]) == 0
    out = capsys.readouterr().out
    assert "eigenvalues of L_f (with the target links): 0.3333 0.9999 0.9999 1.666" in out
    assert "k_p T = 0.09 < k_v < 4/(lambda_n T U_trac) = 34.29" in out
    assert "circling speed v_c = 2 rho sin(dtheta/2) / T = 2 m/s" in out
    assert "needed speed v_max0 + v_c = 1 + 2 = 3 m/s; profile max_speed 10 m/s: OK" in out


def test_check_warns_about_the_papers_phase_graph(tmp_path, capsys):
    text = (
        (MISSIONS / "track.yaml")
        .read_text()
        .replace("  phase_step: 0.05", "  phase_step: 0.05\n  phase_graph: topology")
    )
    path = tmp_path / "ring.yaml"
    path.write_text(text)
    assert main(["check", str(path)]) == 0
    assert "warning: formation.phase_graph" in capsys.readouterr().out


def test_sim_writes_the_run_directory(tmp_path, capsys):
    out = tmp_path / "run"
    assert (
        main(["sim", str(MISSIONS / "track.yaml"), "--duration", "20", "--seed", "3", "--out", str(out)]) == 0
    )
    text = capsys.readouterr().out
    assert "track-constant: 4 vehicles, 20 s simulated" in text and f"run directory: {out}" in text
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["seed"] == 3 and metrics["duration_s"] == 20 and metrics["transport"] == "headless"
    assert set(metrics["errors"]) == {
        "tracking",
        "relative_localization",
        "target_position",
        "target_velocity",
        "formation",
    }
    assert {"final", "tail_mean", "tail_max", "settle_s"} == set(metrics["errors"]["tracking"])
    header = (out / "timeseries.csv").read_text().splitlines()[0].split(",")
    assert header[:3] == ["step", "t", "err_tracking"] and "v4_target_x" in header
    assert len((out / "timeseries.csv").read_text().splitlines()) == 201
    resolved = (out / "mission.yaml").read_text()
    assert resolved.startswith("# Resolved from") and "seed: 3" in resolved and "gamma_max: 1000.0" in resolved
    assert (out / "vehicles" / "generic_quad.yaml").is_file()
    # the run directory's mission flies again, to the same numbers
    again = tmp_path / "again"
    assert main(["sim", str(out / "mission.yaml"), "--out", str(again), "--quiet"]) == 0
    m2 = json.loads((again / "metrics.json").read_text())
    assert m2["errors"] == metrics["errors"] and m2["seed"] == 3


def test_sim_json_mode(tmp_path, capsys):
    assert (
        main(
            ["sim", str(MISSIONS / "lab_constant.yaml"), "--duration", "5", "--json", "--out", str(tmp_path)]
        )
        == 0
    )
    assert json.loads(capsys.readouterr().out)["mission"] == "lab-constant"


def test_bad_arguments_exit_2(capsys):
    for argv in (["sim", "x.yaml", "--duration", "-3"], ["sim", "x.yaml", "--seed", "abc"], ["fly-away"]):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2
        assert "Traceback" not in capsys.readouterr().err


def test_console_script_runs():
    proc = subprocess.run(
        [sys.executable, "-m", "swarmctl", "--version"], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0 and proc.stdout.strip() == f"swarmctl {__version__}"
