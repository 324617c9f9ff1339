"""Faults injected into MAVLink flights against the built-in emulator (lockstep): what the vehicles
do (the emulator's truth: modes per step) and what the swarm does (events, the recorded formation)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from sitl.mavlink.world_sensors import load_truth
from swarmctl.runtime.fly import FlyResult, run_fly
from tests.conftest import mission
from tests.runtime.test_faults import _phase_gap_error

T = 0.1


def _fly(tmp_path: Path, name: str, duration: float, faults: list[dict[str, Any]]) -> tuple[FlyResult, dict]:
    r = run_fly(mission("track", duration=duration, faults=faults), tmp_path / name)
    truth = load_truth(tmp_path / name / "sitl" / "truth.npz")
    return r, truth


def _modes(truth: dict, until: float) -> tuple[np.ndarray, np.ndarray]:
    """(mission time s per emulator step, mode names (S, n)) in the formation: from the mission's start to
    ``until`` s (then everyone lands)."""
    names = np.asarray(truth["mode_names"])
    k = truth["mission_step"]
    keep = (k >= 0) & (k * T < until - 1e-9)
    return k[keep] * T, names[truth["mode"][keep]]


def _events(r: FlyResult, name: str, vehicle: int | None = None) -> list[dict]:
    return [e for e in r.events if e["event"] == name and (vehicle is None or e.get("vehicle") == vehicle)]


def _formation_t0(r: FlyResult) -> float:
    return next(e["t"] for e in r.events if e["event"] == "formation_start")


def test_a_link_cut_for_3_s_holds_that_vehicle_which_rejoins_and_nobody_else_notices(tmp_path: Path) -> None:
    cut = {"kind": "link_cut", "vehicles": [2], "start": 30.0, "end": 33.0, "direction": "both"}
    r, truth = _fly(tmp_path, "cut", 80.0, [cut])
    assert r.error is None and r.metrics["flight"]["completed"], r.metrics["flight"]
    t, mode = _modes(truth, 80.0)
    hold = t[(t >= 30.0) & (mode[:, 1] == "HOLD")]
    assert hold.size and hold[0] - 30.0 <= 1.0 + 0.5, hold[:3]  # COM_OF_LOSS_T + 0.5 s
    back = t[(t >= 33.0) & (mode[:, 1] == "OFFBOARD")]
    assert back.size and back[0] - 33.0 < 3.0, back[:3]
    assert (mode[t >= back[0], 1] == "OFFBOARD").all()  # and it stays in the formation
    others = mode[:, [0, 2, 3]]
    assert (others == "OFFBOARD").all()  # no other vehicle is affected at any step
    lost, rejoined = _events(r, "vehicle_lost"), _events(r, "vehicle_rejoined", 2)
    assert [e["vehicle"] for e in lost] == [2] and "no HEARTBEAT" in lost[0]["reason"] and len(rejoined) == 1
    t0 = _formation_t0(r)
    # Heartbeats come at 1 Hz: the last one before the cut is up to 1 s old when it starts.
    assert 30.0 + 1.5 - 1.0 <= lost[0]["t"] - t0 <= 30.0 + 1.5 + 0.2 and rejoined[0]["t"] - t0 - 33.0 < 3.0
    # The formation pays for it: holding 3 s, vehicle 2 falls about 100 deg behind its slot (the pattern turns
    # at 29 deg/s), and with the paper's gains the swarm's centre is back within 0.3 m of the target about
    # 33 s after the link returns (measured: last above 0.3 m at 66.0 s, peak 3.2 m).
    series = r.series["tracking"]
    ts = np.arange(series.shape[0]) * T
    assert series[ts >= 33.0 + 40.0].max() < 0.3


def test_a_vehicle_lost_over_mavlink_leaves_lands_by_its_failsafe_and_rejoins(tmp_path: Path) -> None:
    lost = {"kind": "vehicle_lost", "vehicle": 2, "at": 60.0, "returns_at": 120.0}
    r, truth = _fly(tmp_path, "lost", 240.0, [lost])
    assert r.error is None and r.metrics["flight"]["completed"], r.metrics["flight"]
    t, mode = _modes(truth, 240.0)
    gone = (t >= 60.0) & (t < 120.0)
    # Its autopilot flies on alone: Hold after the offboard timeout, Land after the link-loss timeout (5 s) and
    # PX4's failsafe-action delay (COM_FAIL_ACT_T, 5 s).
    assert "HOLD" in mode[gone, 1] and "LAND" in mode[gone, 1]
    land = t[gone & (mode[:, 1] == "LAND")][0]
    assert 60.0 + 10.0 - 1.0 <= land <= 60.0 + 10.0 + 0.5, land  # the last 1 Hz heartbeat came before the cut
    assert (mode[:, [0, 2, 3]] == "OFFBOARD").all()
    rejoined = _events(r, "vehicle_rejoined", 2)
    assert len(rejoined) == 1 and any(e["event"] == "arm" for e in _events(r, "arm", 2)[1:])  # re-armed
    t0 = _formation_t0(r)
    back = rejoined[0]["t"] - t0
    assert 120.0 < back < 150.0, back
    k = np.arange(r.arrays["theta"].shape[0])
    ts = k * T
    alive = r.arrays["alive"] > 0.5
    assert alive[(ts >= 60.0 + 1.5 + 0.2) & (ts < 120.0)].sum(axis=1).max() == 3  # declared lost by then
    # The three spread evenly within 30 s and track; after its return, the four spread evenly again.
    for i in np.flatnonzero((ts >= 90.0) & (ts < 120.0)):
        assert _phase_gap_error(r.arrays["theta"][i], alive[i]) < 0.05, ts[i]
    assert r.series["tracking"][(ts >= 100.0) & (ts < 120.0)].max() < 0.3
    for i in np.flatnonzero(ts >= back + 40.0):
        assert alive[i].all() and _phase_gap_error(r.arrays["theta"][i], alive[i]) < 0.05, ts[i]
    # It took off where it had landed, far behind the swarm: the gates keep the others from following
    # it, and the four are together again (centre within 0.3 m of the target) within 100 s of its return
    # (measured: 95 s).
    assert r.series["tracking"][ts >= back + 100.0].max() < 0.3
    assert np.nanmin(r.series["min_separation"][ts >= 60.0]) > 1.0


def test_a_stopped_controller_and_a_low_battery(tmp_path: Path) -> None:
    faults = [{"kind": "controller_stopped", "vehicle": 3, "at": 30.0, "restarts_at": 40.0},
              {"kind": "low_battery", "vehicles": [4], "at": 30.0, "remaining": 5.0}]
    r, truth = _fly(tmp_path, "stopped", 180.0, faults)
    assert r.error is None and r.metrics["flight"]["completed"], r.metrics["flight"]
    t, mode = _modes(truth, 180.0)
    # Vehicle 3 hears nothing more: Hold after COM_OF_LOSS_T, Land after COM_DL_LOSS_T (5 s) and COM_FAIL_ACT_T (5 s).
    v3 = mode[:, 2]
    hold = t[(t >= 30.0) & (v3 == "HOLD")][0]
    land = t[(t >= 30.0) & (v3 == "LAND")][0]
    assert hold - 30.0 <= 1.5 and 39.0 <= land <= 40.5, (hold, land)  # the last heartbeat: up to 1 s before
    # Vehicle 4's battery is critical: it lands at once and stays out (the preflight refuses it).
    v4 = mode[:, 3]
    assert t[(t >= 30.0) & (v4 == "LAND")][0] - 30.0 <= 0.2
    assert not _events(r, "vehicle_rejoined", 4) and "battery" in _events(r, "vehicle_lost", 4)[0]["reason"]
    # Restarted at 40 s, vehicle 3's controller waits for the landing, re-arms, takes off and rejoins.
    assert len(_events(r, "vehicle_rejoined", 3)) == 1
    assert (mode[:, [0, 1]] == "OFFBOARD").all()
    # Vehicle 3 took off where it had landed, 40 m behind: the three are together again within 100 s of its
    # rejoin (measured: last above 0.3 m at 155.6 s), and nobody came closer than 0.5 m (measured 0.58 m).
    ts = np.arange(r.series["tracking"].shape[0]) * T
    back = _events(r, "vehicle_rejoined", 3)[0]["t"] - _formation_t0(r)
    assert r.series["tracking"][ts >= back + 100.0].max() < 0.3
    assert np.nanmin(r.series["min_separation"][ts >= 30.0]) > 0.5


def test_an_origin_jump_over_mavlink_is_ridden_out_as_headless(tmp_path: Path) -> None:
    """The emulator jumps vehicle 3's reported position by 5.8 m at 60 s, as the headless world jumps its
    odometry frame: the agents' screen refuses the displacement the same way, step by step."""
    from swarmctl.runtime.sim import run_headless

    faults = [{"kind": "origin_jump", "at": 60.0, "offset": [5.0, -3.0], "vehicles": [3]}]
    r, truth = _fly(tmp_path, "jump", 90.0, faults)
    h = run_headless(mission("track", duration=90.0, faults=faults))
    assert r.error is None and r.metrics["flight"]["completed"]
    t = np.arange(r.series["relative_localization"].shape[0]) * T
    after = (t >= 60) & (t < 70)
    rel_f, rel_h = r.series["relative_localization"], h.series["relative_localization"]
    assert rel_f[after].max() < 1.5 and np.abs(rel_f - rel_h)[after].mean() < 0.01
    assert r.metrics["errors"]["tracking"]["tail_mean"] < 0.1
    # The truth did not jump: only the vehicle's report of it (its estimate) did.
    p = truth["p"][truth["mission_step"] >= 0]
    assert np.abs(np.diff(p[:, 2, :2], axis=0)).max() < 0.5
