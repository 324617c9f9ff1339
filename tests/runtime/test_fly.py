"""``swarmctl fly`` over real MAVLink against the built-in emulator (a child process, private loopback ports).

Lockstep runs meet the headless scenario bounds; the comparison with the headless run of the same seed
is bounded (and explained in docs/flying.md); a real-time run keeps its 10 Hz loop; Ctrl-C lands.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from swarmctl.mavlink import dialect
from swarmctl.rundir import load_run
from swarmctl.runtime.fly import FlyResult, run_fly
from swarmctl.runtime.sim import run_headless
from tests.conftest import MISSIONS, ROOT, free_port_block, mission

T = 0.1
PER_VEHICLE = [
    "connected",
    "failsafe_params",
    "preflight_ok",
    "arm",
    "takeoff",
    "at_altitude",
    "offboard",
    "land",
    "landed",
    "disarmed",
]
_cache: dict[str, FlyResult] = {}


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> Any:
    """fly(name, **overrides): each distinct run once per module, in its own run directory."""
    base = tmp_path_factory.mktemp("fly")

    def fly(name: str, realtime: bool = False, **overrides: Any) -> FlyResult:
        key = json.dumps([name, realtime, overrides], sort_keys=True)
        if key not in _cache:
            out = base / f"run{len(_cache)}"
            _cache[key] = run_fly(mission(name, **overrides), out, overrides=overrides, realtime=realtime)
        return _cache[key]

    yield fly
    _cache.clear()


def _completed(r: FlyResult, slip_steps: int = 0) -> None:
    """A finished flight whose measurements line up with the truth: exactly in lockstep; in real time the
    control ticks and the emulator's step boundaries may slip by ``slip_steps`` periods on a loaded host."""
    m = r.metrics
    assert r.error is None and m["flight"]["completed"], m["flight"]
    assert m["ground_truth"] and m["flight"]["missing_measurements"] == {"delta": 0, "range": 0}
    offsets = m["flight"]["target_clock_offset_steps"]
    assert offsets and all(abs(o) <= slip_steps for o in offsets), offsets
    if slip_steps == 0:
        assert m["flight"]["visibility_mismatches"] == 0


def test_lockstep_track_meets_the_headless_bounds(runs: Any) -> None:
    r = runs("track")
    _completed(r)
    e = r.metrics["errors"]
    msg = json.dumps(e)
    assert r.metrics["transport"] == "mavlink-lockstep" and r.metrics["duration_s"] == 150
    assert e["tracking"]["tail_mean"] < 0.1, msg
    assert e["formation"]["tail_mean"] < 0.35, msg
    assert e["relative_localization"]["tail_mean"] < 0.4, msg
    assert e["target_position"]["tail_mean"] < 0.25, msg
    assert r.metrics["tail_min_separation_m"] > 4.0
    assert r.metrics["phase_spread_error_rad"] < 1e-3
    assert e["tracking"]["settle_s"] is not None and e["tracking"]["settle_s"] < 90


def test_lockstep_track_varying_stays_bounded(runs: Any) -> None:
    r = runs("track_varying")
    _completed(r)
    assert r.metrics["errors"]["tracking"]["tail_max"] < 1.0 and r.metrics["duration_s"] == 200


def test_lockstep_track_occlusion_keeps_tracking_through_the_window(runs: Any) -> None:
    r = runs("track_occlusion")
    _completed(r)
    t = np.arange(r.series["tracking"].shape[0]) * T
    inside = (t >= 27.3) & (t < 34.2)
    assert r.metrics["occluded_steps"] == int(inside.sum()) == 69
    visible = r.arrays["visible"]
    assert not visible[inside][:, 2:].any() and visible[inside][:, :2].all()
    err = r.series["target_position"]
    assert err[inside].max() < 1.0
    assert err[(t >= 40) & (t < 60)].mean() < 0.25
    assert r.metrics["errors"]["target_position"]["tail_mean"] < 0.25


def test_a_lab_mission_flies_with_velocity_setpoints_and_the_collision_term(runs: Any) -> None:
    """Crazyflie profile, 1 m altitude, velocity setpoints, the collision term fed by each vehicle's
    OBSTACLE_DISTANCE: the built-in emulator flies any profile as PX4."""
    r = runs("lab_constant")
    _completed(r)
    e = r.metrics["errors"]
    assert e["tracking"]["tail_mean"] < 0.1 and e["formation"]["tail_mean"] < 0.25, json.dumps(e)
    assert e["relative_localization"]["tail_mean"] < 0.1 and e["target_position"]["tail_mean"] < 0.05
    assert r.metrics["tail_min_separation_m"] > 0.3
    # The proximity sensor keeps them apart, if less than headless (0.33 m): the autopilot's velocity loop
    # realises the collision term later. Measured 0.309 m (0.109 m with the profile's former tau = 0.1 s); the
    # lab's 0.08 m emergency stop never trips.
    assert not any(ev["event"] in ("collision_term_off", "emergency_stop") for ev in r.events)
    assert np.nanmin(r.series["min_separation"]) > 0.1
    log = dialect.mavlink_connection(str(r.run_dir / "vehicle2.tlog"))  # type: ignore[operator]
    masks = set()
    while (m := log.recv_match(type="SET_POSITION_TARGET_LOCAL_NED")) is not None:
        masks.add(m.type_mask)
        if m.type_mask == 3523:
            assert m.z == pytest.approx(-1.0) and m.vz == 0.0 and math.hypot(m.vx, m.vy) <= 1.0 + 1e-6
    log.close()
    assert masks == {3576, 3523}  # the hold before Offboard, then velocities (the profile's max 1 m/s)


def test_the_run_directory_holds_events_and_a_tlog_per_vehicle(runs: Any) -> None:
    r = runs("track")
    run_dir = r.run_dir
    assert run_dir is not None
    for name in ("mission.yaml", "metrics.json", "timeseries.csv", "events.jsonl"):
        assert (run_dir / name).is_file(), name
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert metrics["transport"] == "mavlink-lockstep" and set(metrics["errors"]) == set(r.metrics["errors"])
    events = [json.loads(line) for line in (run_dir / "events.jsonl").read_text().splitlines()]
    kinds = [e["event"] for e in events]
    assert kinds.count("formation_start") == kinds.count("formation_end") == 1
    for vid in range(1, 5):
        mine = [e for e in events if e.get("vehicle") == vid]
        assert [e["event"] for e in mine] == PER_VEHICLE
        assert all(a["t"] <= b["t"] for a, b in zip(mine, mine[1:], strict=False))
    start = next(e for e in events if e["event"] == "formation_start")
    end = next(e for e in events if e["event"] == "formation_end")
    assert end["t"] - start["t"] == pytest.approx(150.0, abs=1e-6)  # 1500 periods of the emulator clock
    lines = (run_dir / "timeseries.csv").read_text().splitlines()
    assert len(lines) == 1501 and "v4_target_x" in lines[0]
    for vid in range(1, 5):
        log = dialect.mavlink_connection(str(run_dir / f"vehicle{vid}.tlog"))
        counts: dict[str, int] = {}
        setpoints = ranges = 0
        last = 0.0
        while (m := log.recv_match()) is not None:
            counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
            assert m._timestamp >= last
            last = m._timestamp
            if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and m.type_mask == 3387:
                setpoints += 1
                assert m.target_system == vid and m.z == pytest.approx(-15.0)
            if m.get_type() == "HEARTBEAT" and m.autopilot == 12:
                assert m.get_srcSystem() == vid
            if m.get_type() == "UWB_RANGE_SET":
                ranges += m.count
        log.close()
        # one UWB_RANGE_SET per period (sensors.uwb_message: set) holding the ring's two ranges and more
        assert setpoints == 1500 and counts["UWB_RANGE_SET"] >= 1500 and counts["SWARM_STEP_ACK"] > 1500
        assert ranges >= 2 * counts["UWB_RANGE_SET"]
        assert counts["COMMAND_ACK"] >= 5 and counts["TARGET_DETECTION"] >= 1500


def test_the_dashboard_of_a_flight_has_its_status_and_the_truth_merged_at_the_end(runs: Any) -> None:
    from tests.dashboard.test_recording import read_rrd

    r = runs("track")
    assert r.run_dir is not None
    data = read_rrd(r.run_dir / "dashboard.rrd")
    run = load_run(r.run_dir)
    # Live rows: where each vehicle's telemetry put it (its estimate: the truth plus the odometry drift), then
    # the truth.
    vehicles = data["/world/vehicles"]
    assert vehicles.num_rows == 2 * 1500
    # sorted by step (stably): each step's live row, then its truth row
    xy = vehicles["Points2D:positions"].combine_chunks().flatten().flatten().to_numpy().reshape(1500, 2, 4, 2)
    np.testing.assert_allclose(xy[:, 1], run.positions, atol=1e-4)
    # The drift is the running sum of the 0.01 m odometry noise: inside 4 sigma sqrt(k) per axis, plus a
    # sample behind at most; and the estimate is not the truth.
    off = np.abs(xy[:, 0] - run.positions)
    assert (off <= 0.05 + 4 * 0.01 * np.sqrt(np.arange(1, 1501))[:, None, None]).all()
    assert off.max() > 0.1
    assert data["/world/target/true"].num_rows == 1500  # known only at the end, sent then
    tracking = data["/errors/tracking"]["Scalars:scalars"].combine_chunks().flatten().to_numpy()
    np.testing.assert_allclose(tracking, run.series["tracking"], rtol=1e-7, atol=1e-9)
    table = data["/status/vehicles"]["TextDocument:text"].combine_chunks().flatten().to_pylist()
    assert len(table) >= 300  # twice a second of flight time
    assert any("| 4 | ok | OFFBOARD | yes |" in text for text in table)
    log = " ".join(data["/status/events"]["TextLog:text"].combine_chunks().flatten().to_pylist())
    assert "vehicle 3: offboard" in log and "formation_start" in log
    figures = sorted(p.name for p in (r.run_dir / "figures").iterdir())
    assert figures == ["errors.png", "paths.png"]


def test_same_seed_as_headless_sees_the_same_noise(runs: Any) -> None:
    """The emulator applies the mission's odometry, process, range and camera noise from the headless
    world's streams: estimation agrees step by step to millimetres, the formation by the integration."""
    h = run_headless(mission("track"))
    f = runs("track")
    tail = slice(-375, None)
    for name, bound in (
        ("tracking", 0.005),
        ("relative_localization", 0.005),
        ("target_position", 0.002),
        ("target_velocity", 0.015),
        ("formation", 0.08),
    ):
        diff = float(np.abs(h.series[name] - f.series[name])[tail].mean())
        assert diff < bound, (name, diff)
    # The relative localization is the noise's witness: 0.28 m with the odometry noise, 0.1 m without.
    assert f.metrics["errors"]["relative_localization"]["tail_mean"] > 0.2
    for kind, figure in (("odometry", "std_m"), ("process", "q"), ("range", "std_m"), ("camera", "std_m")):
        assert (f.metrics["noise"][kind]["applied_by"], h.metrics["noise"][kind]["applied_by"]) == ("emulator", "world")
        assert f.metrics["noise"][kind][figure] == h.metrics["noise"][kind][figure] > 0
    # The oscillators only see relayed phases: they agree to the float32 of the first camera bearing.
    assert np.abs(f.arrays["theta"] - h.arrays["theta"]).max() < 1e-6


EMULATOR_NOISE = {
    "sensors": {"odometry_noise": 0.0, "range_noise": 0.01, "target_noise": 0.01, "camera_fov_deg": 90},
    "world": {"process_noise": 0.0},
}


def test_with_the_emulators_noise_model_only_the_physics_differs(runs: Any) -> None:
    h = run_headless(mission("track", **EMULATOR_NOISE))
    f = runs("track", **EMULATOR_NOISE)
    _completed(f)
    tail = slice(-375, None)

    def diff(name: str) -> float:
        return float(np.abs(h.series[name] - f.series[name])[tail].mean())

    # Estimation sees the same ranges, camera and odometry: it agrees to a few millimetres.
    assert diff("relative_localization") < 0.002 and diff("target_position") < 0.002
    assert diff("target_velocity") < 0.005 and diff("tracking") < 0.005
    # The formation itself differs by the emulator's integration (semi-implicit, 100 Hz, PX4 limits).
    assert 0.005 < diff("formation") < 0.06
    assert np.abs(f.arrays["theta"] - h.arrays["theta"]).max() < 1e-6
    # Exactly: over a step the emulator moves T v + 0.55 T^2 u (ten 10 ms semi-implicit Euler ticks), the
    # headless double integrator T v (eq. dynamic): a lead of 0.55 T^2 u that the agents' model leaves out.
    p, v, u = f.arrays["p"], f.arrays["v"], f.arrays["accel"]
    delta = p[1:] - p[:-1]
    assert np.abs(delta - (T * v[:-1] + 0.55 * T * T * u[:-1])).max() < 1e-6
    assert np.abs(delta - T * v[:-1]).max() > 2e-3


def test_lockstep_runs_are_deterministic(runs: Any) -> None:
    a, b = runs("track", duration=20), runs("track", duration=20, seed=1)  # two runs, same numbers
    assert a.run_dir != b.run_dir
    assert (a.run_dir / "timeseries.csv").read_bytes() == (b.run_dir / "timeseries.csv").read_bytes()  # type: ignore


@pytest.mark.realtime
def test_realtime_keeps_its_10_hz_loop_and_converges_as_in_lockstep(runs: Any) -> None:
    # 35 s: the formation has settled (about 21 s in), so the last 5 s compare two settled flights.
    rt = runs("track", realtime=True, duration=35)
    _completed(rt, slip_steps=1)
    loop = rt.metrics["loop"]["formation"]
    assert rt.metrics["transport"] == "mavlink-realtime" and loop["ticks"] == 350
    assert loop["later_than_period"] == 0 and loop["max_late_s"] < T
    ls = runs("track", duration=35)
    # A loaded host may slip the target's clock by a period against the swarm's: |v_0| T = 0.1 m of tracking.
    slip = max(abs(o) for o in rt.metrics["flight"]["target_clock_offset_steps"]) * 1.0 * T
    for name, tol in (
        ("tracking", 0.1 + slip),
        ("formation", 0.15),
        ("relative_localization", 0.05),
        ("target_position", 0.05),
    ):
        # Means over the last 5 s: a single sample mid-transient moves with a one-period slip.
        rt_tail, ls_tail = rt.series[name][-50:].mean(), ls.series[name][-50:].mean()
        assert abs(rt_tail - ls_tail) < tol, (name, rt_tail, ls_tail)
    form = rt.series["formation"]
    assert form[-20:].mean() < 0.5 * form[:20].mean()  # converging


# ---------------------------------------------------------------------------- the command line


def _env() -> dict[str, str]:
    return dict(os.environ, PYTHONPATH=str(ROOT))


def _swarmctl(*args: str, **kw: Any) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "swarmctl", *args],
        cwd=ROOT,
        env=_env(),
        text=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        **kw,
    )


def _wait_for_event(path: Path, event: str, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists() and any(
            json.loads(line).get("event") == event for line in path.read_text().splitlines() if line.strip()
        ):
            return
        time.sleep(0.05)
    raise AssertionError(f"no {event} in {path} within {timeout_s} s")


def _children(pid: int) -> list[int]:
    try:
        return [int(x) for x in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


@pytest.mark.parametrize(("sig", "code"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_ctrl_c_or_sigterm_lands_every_vehicle_writes_the_outputs_and_exits(tmp_path: Path, sig: int,
                                                                            code: int) -> None:
    out = tmp_path / "run"
    proc = _swarmctl("fly", str(MISSIONS / "track.yaml"), "--duration", "3000", "--out", str(out))
    try:
        _wait_for_event(out / "events.jsonl", "formation_start")
        time.sleep(0.3)
        proc.send_signal(sig)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == code, stderr
    assert "landing every vehicle" in stderr and "interrupted: every vehicle landed" in stderr
    assert "Traceback" not in stderr and "flight interrupted" in stdout
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["flight"]["interrupted"] and 0 < metrics["flight"]["formation_steps"] < 30000
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    for vid in range(1, 5):
        assert [e["event"] for e in events if e.get("vehicle") == vid][-3:] == ["land", "landed", "disarmed"]


def test_a_second_ctrl_c_holds_every_vehicle_and_aborts_at_once(tmp_path: Path) -> None:
    out = tmp_path / "run"
    proc = _swarmctl("fly", str(MISSIONS / "track.yaml"), "--duration", "3000", "--out", str(out))
    try:
        _wait_for_event(out / "events.jsonl", "formation_start")
        child = _children(proc.pid)
        assert len(child) == 1  # the emulator
        proc.send_signal(signal.SIGINT)
        time.sleep(0.2)
        proc.send_signal(signal.SIGINT)
        start = time.monotonic()
        _, stderr = proc.communicate(timeout=30)
        took = time.monotonic() - start
    finally:
        proc.kill()
    assert proc.returncode == 130 and "swarmctl: interrupted" in stderr and took < 5.0
    # Before going, it asked every vehicle to hold where it is (PX4 Hold: DO_SET_MODE main 4, sub 3).
    for vid in range(1, 5):
        log = dialect.mavlink_connection(str(out / f"vehicle{vid}.tlog"))
        last = None
        while (m := log.recv_match(type="COMMAND_LONG")) is not None:
            last = m
        log.close()
        assert last is not None and (last.command, last.param2, last.param3) == (176, 4.0, 3.0), vid
        assert last.target_system == vid
    assert (
        not Path(f"/proc/{child[0]}").exists() or "Z" in Path(f"/proc/{child[0]}/stat").read_text().split()[2]
    )


def test_fly_and_sitl_help_and_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from swarmctl.cli import main

    for argv in (["fly", "--help"], ["sitl", "--help"]):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 0 and "usage: swarmctl" in capsys.readouterr().out
    assert main(["sitl"]) == 2 and "give a MISSION or --vehicles N" in capsys.readouterr().err
    doc = yaml.safe_load((MISSIONS / "track.yaml").read_text())
    doc["vehicles"]["fleet"] = [
        {"id": i, "url": "udpin:127.0.0.1:14540" if i > 1 else "http://x"} for i in range(1, 5)
    ]
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(doc))
    assert main(["fly", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "vehicles.fleet[0].url: unknown link URL 'http://x'" in err
    doc["vehicles"]["profile"] = "ardupilot_copter"
    doc["vehicles"]["fleet"] = None
    doc["vehicles"]["link"] = "mavsdk"  # MAVSDK drives PX4 only: refused on loading, before any process starts
    bad.write_text(yaml.safe_dump(doc))
    assert main(["fly", str(bad), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "vehicles.link: vehicle 1: link: mavsdk drives PX4 vehicles" in err
    assert not (tmp_path / "r").exists()


def test_sitl_serves_n_vehicles_until_ctrl_c() -> None:
    base = free_port_block(2)
    proc = _swarmctl("sitl", "--vehicles", "2", "--base-port", str(base))
    try:
        assert proc.stdout is not None
        lines = [proc.stdout.readline() for _ in range(3)]
        assert "2 vehicle(s), real time" in lines[0]
        assert f"udpin://127.0.0.1:{base + 1}" in lines[2] and f"vehicle at 127.0.0.1:{base + 41}" in lines[2]
        listener = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        listener.bind(("127.0.0.1", base + 1))
        listener.settimeout(5.0)
        msgs = dialect.load().MAVLink(None).parse_buffer(listener.recv(65535))
        listener.close()
        assert msgs and {m.get_srcSystem() for m in msgs} == {2}
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=20)
    finally:
        proc.kill()
    assert proc.returncode == 0


def _fly_external_sitl(doc: dict[str, Any], tmp_path: Path, *sitl_args: str) -> Any:
    """``swarmctl sitl SITL_ARGS --lockstep`` on the mission's base port, flown 10 s by run_fly from this process."""
    base = doc["vehicles"]["base_port"]
    sitl = _swarmctl("sitl", *sitl_args, "--lockstep", "--base-port", str(base))
    try:
        assert sitl.stdout is not None and "lockstep" in sitl.stdout.readline()
        r = run_fly(mission("track", duration=10, vehicles={**doc["vehicles"]}), tmp_path / "run")
        sitl.send_signal(signal.SIGINT)
        sitl.communicate(timeout=20)
    finally:
        sitl.kill()
    return r


def test_fly_an_external_lockstep_emulator_by_base_port(tmp_path: Path) -> None:
    base = free_port_block(4)
    doc = yaml.safe_load((MISSIONS / "track.yaml").read_text())
    doc["vehicles"]["base_port"] = base
    doc["duration"] = 10
    path = tmp_path / "external.yaml"
    path.write_text(yaml.safe_dump(doc))
    r = _fly_external_sitl(doc, tmp_path, str(path), "--truth", str(tmp_path / "t.npz"))
    assert (
        r.error is None and r.metrics["flight"]["completed"] and r.metrics["transport"] == "mavlink-lockstep"
    )
    assert r.metrics["ground_truth"] is False and r.metrics["errors"] is None  # the truth is the emulator's
    assert r.metrics["flight"]["formation_steps"] == 100 and (tmp_path / "t.npz").is_file()
    assert (tmp_path / "run" / "timeseries.csv").read_text().count("\n") == 101


def test_a_swarm_without_swarm_sensors_is_an_error_not_a_flight(tmp_path: Path) -> None:
    """Real PX4 and ArduPilot send no UWB ranges or detections: 4 vehicles of ``swarmctl sitl --vehicles 4``
    (no mission: no target, no sensors) fly the formation's first 3 s, then the flight ends with an error,
    every vehicle lands and nothing is reported as completed (a user once got "flight completed" and null
    error figures)."""
    base = free_port_block(4)
    doc = yaml.safe_load((MISSIONS / "track.yaml").read_text())
    doc["vehicles"]["base_port"] = base
    doc["duration"] = 10
    r = _fly_external_sitl(doc, tmp_path, "--vehicles", "4")
    assert r.error is not None and "no swarm sensors" in str(r.error)
    assert r.metrics["flight"]["completed"] is False and r.metrics["flight"]["formation_steps"] == 30
    landed = {e["vehicle"] for e in r.events if e["event"] == "disarmed"}
    assert landed == {1, 2, 3, 4}
