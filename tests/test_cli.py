"""The command line as a user runs it."""

import json
import subprocess
import sys

import pytest

from swarmctl import __version__
from swarmctl.cli import main
from tests.conftest import MISSIONS, free_port_block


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
    assert "eigenvalues of L_f (with the target links): 0.3333 0.9999 0.9999 1.667" in out
    assert "k_p T = 0.09 < k_v < 4/(lambda_n T U_trac) = 24" in out
    assert "circling speed v_c = 2 rho sin(dtheta/2) / T = 2 m/s" in out
    assert "needed speed v_max0 + v_c = 1 + 2 = 3 m/s; profile max_speed 10 m/s: OK" in out
    assert ("safety: lost after 1.5 s without a heartbeat, rejoin on, unsafe below 1 m (twice the airframe span), "
            "emergency stop off, graph re-wiring on") in out
    assert ("vehicle failsafes (set before arming): COM_OF_LOSS_T 1, COM_OBL_RC_ACT 5, COM_DL_LOSS_T 5, "
            "NAV_DLL_ACT 3, COM_LOW_BAT_ACT 2, GF_ACTION 2") in out


def test_check_names_the_autopilots_own_failsafe_parameters(capsys):
    """An ArduCopter mission's failsafes are ArduCopter parameters (check once printed PX4's names for it)."""
    assert main(["check", str(MISSIONS / "track_ardupilot.yaml")]) == 0
    out = capsys.readouterr().out
    assert ("vehicle failsafes (set before arming): GUID_TIMEOUT 1, MAV_GCS_SYSID 245, FS_GCS_ENABLE 5, "
            "FS_GCS_TIMEOUT 5, BATT_FS_CRT_ACT 1, FENCE_ACTION 4") in out
    assert "COM_OF_LOSS_T" not in out


def test_sensors_refuses_a_world_mission_and_needs_an_origin(tmp_path, capsys):
    """swarmctl sensors runs the bridge only for a truth source; a SITL source needs the world's origin."""
    assert main(["sensors", str(MISSIONS / "track.yaml")]) == 2
    assert "sensors.source: is world" in capsys.readouterr().err
    assert main(["check", str(MISSIONS / "track.yaml"), "--set", "sensors.source=px4_sih"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "sensors.origin: required for sensors.source: px4_sih" in err


def test_check_prints_the_geofence_and_the_emergency_stop(tmp_path, capsys):
    import yaml

    doc = yaml.safe_load((MISSIONS / "lab_constant.yaml").read_text())
    doc["geofence"] = {"circle": {"center": [0, 0], "radius": 5}, "max_altitude": 3}
    path = tmp_path / "fenced.yaml"
    path.write_text(yaml.safe_dump(doc))
    assert main(["check", str(path)]) == 0
    out = capsys.readouterr().out
    assert "emergency stop below 0.08 m" in out
    assert "geofence (enforced by the built-in emulator): circle r = 5 m at [0, 0], altitude 0..3 m" in out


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
    assert {"final", "tail_mean", "tail_max", "settle_s", "settle_threshold"} == set(metrics["errors"]["tracking"])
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


def _listening(port: int) -> list[str]:
    """Local addresses (hex, as in /proc/net/tcp) listening on ``port``."""
    out = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with open(table) as fh:
            for line in fh.readlines()[1:]:
                local, state = line.split()[1], line.split()[3]
                if state == "0A" and int(local.rsplit(":", 1)[1], 16) == port:
                    out.append(local.rsplit(":", 1)[0])
    return out


def test_report_and_compare_read_run_directories(tmp_path, capsys, monkeypatch):
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["sim", str(MISSIONS / "track.yaml"), "--duration", "15", "--out", str(a), "--quiet"]) == 0
    assert main(["sim", str(MISSIONS / "track.yaml"), "--duration", "15", "--seed", "2", "--out", str(b),
                 "--quiet", "--no-record"]) == 0
    assert (a / "dashboard.rrd").stat().st_size > 10_000 and not (b / "dashboard.rrd").exists()
    first = (a / "figures" / "errors.png").read_bytes()
    capsys.readouterr()
    assert main(["report", str(a)]) == 0
    out = capsys.readouterr().out
    assert "tracking |e_t| (m)" in out and f"figure: {a / 'figures' / 'paths.png'}" in out
    assert (a / "figures" / "errors.png").read_bytes() == first  # report regenerates the same figure
    assert main(["report", str(a), "--json", "--no-figures"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["complete"] is True and doc["errors"]["tracking"]["tail_mean"] > 0
    figure = tmp_path / "cmp.png"
    assert main(["compare", str(a), str(b), "--labels", "seed1,seed2", "--figure", str(figure)]) == 0
    table = capsys.readouterr().out
    assert "seed1" in table and "seed2" in table and figure.stat().st_size > 10_000
    # Without --figure: into a directory of its own under runs/, never the current directory.
    monkeypatch.chdir(tmp_path)
    assert main(["compare", str(a), str(b)]) == 0
    made = list((tmp_path / "runs").glob("compare-*/compare.png"))
    assert len(made) == 1 and not (tmp_path / "compare.png").exists()
    assert f"figure: {made[0].relative_to(tmp_path)}" in capsys.readouterr().out
    assert main(["compare", str(a), str(b), "--labels", "one"]) == 2
    assert "2 runs" in capsys.readouterr().err
    assert main(["report", str(tmp_path / "nothing")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not a run directory" in err
    assert main(["replay", str(b)]) == 2  # recorded with --no-record
    assert "no dashboard.rrd" in capsys.readouterr().err


def test_viewer_without_display_spawns_nothing_and_never_waits(tmp_path, monkeypatch):
    env = {k: v for k, v in __import__("os").environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    run = tmp_path / "run"
    start = __import__("time").monotonic()
    proc = subprocess.run([sys.executable, "-m", "swarmctl", "sim", str(MISSIONS / "track.yaml"), "--duration", "10",
                           "--out", str(run), "--viewer"], capture_output=True, text=True, timeout=60, env=env)
    elapsed = __import__("time").monotonic() - start
    assert proc.returncode == 0, proc.stderr
    assert "no display" in proc.stderr and "native viewer was not started" in proc.stderr
    assert elapsed < 30 and (run / "dashboard.rrd").is_file()
    replay = subprocess.run([sys.executable, "-m", "swarmctl", "replay", str(run)], capture_output=True, text=True,
                            timeout=60, env=env)
    assert replay.returncode == 1 and "use --serve" in replay.stderr


def test_serve_binds_loopback_and_stops_on_sigterm(tmp_path):
    import signal
    import socket
    import time
    import urllib.request

    def free() -> int:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            return s.getsockname()[1]

    grpc, web = free(), free()
    proc = subprocess.Popen(
        [sys.executable, "-m", "swarmctl", "sim", str(MISSIONS / "track.yaml"), "--duration", "20", "--out",
         str(tmp_path / "run"), "--quiet", "--serve", "--viewer-port", str(grpc), "--web-port", str(web)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        assert proc.stderr is not None
        url = proc.stderr.readline().strip()  # printed when the server is up, before the run
        assert url == f"swarmctl: dashboard: open http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy"
        with urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=10) as page:
            assert page.status == 200 and b"<html" in page.read().lower()
        assert _listening(grpc) == ["0100007F"] and _listening(web) == ["0100007F"]  # 127.0.0.1 only
        waiting = proc.stderr.readline()
        assert "until Ctrl-C" in waiting  # the run is over; the viewer keeps serving it
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
        deadline = time.monotonic() + 10
        while (_listening(web) or _listening(grpc)) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not _listening(web) and not _listening(grpc)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate()


def test_set_overrides_dotted_mission_keys(capsys):
    path = str(MISSIONS / "track.yaml")
    assert main(["check", path, "--set", "vehicles.profile=ardupilot_copter", "--set", "controller.kv=0.6"]) == 0
    out = capsys.readouterr().out
    assert "4 x ardupilot_copter" in out and "k_v = 0.6: satisfied" in out
    assert "1: ardupilot_copter (ardupilot," in out
    for argv, fragment in ((["--set", "controller.kp=fast"], f"{path}: controller.kp: must be a number"),
                           (["--set", "controller.kp=1,2"], "one value per key"),
                           (["--set", "nokey"], "expected KEY=VALUE")):
        assert main(["check", path, *argv]) == 2
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and fragment in err, err


def test_an_unreachable_live_viewer_is_a_plain_warning_not_a_traceback(tmp_path):
    """rerun logs with ANSI colours and its flush raised once the viewer never answered (issue 18)."""
    port = free_port_block(1)  # nobody listens there
    p = subprocess.run([sys.executable, "-m", "swarmctl", "sim", str(MISSIONS / "track.yaml"), "--duration", "3",
                        "--out", str(tmp_path / "r"), "--connect", f"rerun+http://127.0.0.1:{port}/proxy"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert "Traceback" not in p.stderr and "\x1b[" not in p.stderr
    assert "swarmctl: warning: the live dashboard got nothing" in p.stderr
    assert (tmp_path / "r" / "metrics.json").is_file() and (tmp_path / "r" / "dashboard.rrd").stat().st_size > 0
