"""``swarmctl fly`` of track.yaml with ArduCopter vehicles (profile ``ardupilot_copter``) against the built-in
emulator's ArduPilot personality, in lockstep: the same error bounds as the PX4 flight (test_fly.py), and the
ArduPilot way of getting there in the tlog and the events (streams asked for, GUIDED before arming, arming
retried through the EKF's 42 s, C-cast parameters, 3135 acceleration targets, never acknowledged).
"""

from __future__ import annotations

import json
from typing import Any

import pytest
import yaml

from swarmctl.mavlink import dialect
from swarmctl.runtime.fly import FlyResult, run_fly
from tests.conftest import MISSIONS, ROOT, mission

PER_VEHICLE = [
    "connected",
    "failsafe_params",
    "estimate",
    "preflight_ok",
    "mode",
    "arm",
    "takeoff",
    "at_altitude",
    "offboard",
    "land",
    "landed",
    "disarmed",
]


def _vehicles() -> dict[str, Any]:
    """track.yaml's vehicles section with the ArduCopter profile."""
    v = yaml.safe_load((MISSIONS / "track.yaml").read_text())["vehicles"]
    return {**v, "profile": "ardupilot_copter"}


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> FlyResult:
    vehicles = _vehicles()
    out = tmp_path_factory.mktemp("fly_ardupilot") / "run"
    return run_fly(mission("track", vehicles=vehicles), out, overrides={"vehicles": vehicles})


def test_track_with_arducopters_meets_the_px4_bounds(flight: FlyResult) -> None:
    r, m = flight, flight.metrics
    assert r.error is None and m["flight"]["completed"], m["flight"]
    assert m["ground_truth"] and m["flight"]["missing_measurements"] == {"delta": 0, "range": 0}
    assert m["flight"]["target_clock_offset_steps"] == [0] and m["flight"]["visibility_mismatches"] == 0
    e = m["errors"]
    msg = json.dumps(e)
    assert m["transport"] == "mavlink-lockstep" and m["duration_s"] == 150
    assert e["tracking"]["tail_mean"] < 0.1, msg
    assert e["formation"]["tail_mean"] < 0.35, msg
    assert e["relative_localization"]["tail_mean"] < 0.4, msg
    assert e["target_position"]["tail_mean"] < 0.25, msg
    assert m["tail_min_separation_m"] > 4.0
    assert m["phase_spread_error_rad"] < 1e-3
    assert e["tracking"]["settle_s"] is not None and e["tracking"]["settle_s"] < 90


def test_the_sequence_waits_for_the_ekf_and_flies_guided(flight: FlyResult) -> None:
    for vid in range(1, 5):
        mine = [ev for ev in flight.events if ev.get("vehicle") == vid]
        assert [ev["event"] for ev in mine] == PER_VEHICLE
        by = {ev["event"]: ev for ev in mine}
        assert by["mode"]["mode"] == "GUIDED" and by["mode"]["t"] < by["arm"]["t"]  # GUIDED before arming
        assert by["arm"]["attempts"] > 5 and 42.0 <= by["arm"]["t"] < 44.0  # refused until the EKF is ready
        assert by["estimate"]["t"] == pytest.approx(20.3, abs=0.5)  # the EKF origin at 20 s
        assert by["failsafe_params"]["params"] == {
            "GUID_TIMEOUT": 1.0,
            "MAV_GCS_SYSID": 245,
            "FS_GCS_ENABLE": 5,
            "FS_GCS_TIMEOUT": 5.0,
            "BATT_FS_CRT_ACT": 1,
            "FENCE_ACTION": 4,
        }


def test_the_tlog_holds_ardupilot_traffic(flight: FlyResult) -> None:
    assert flight.run_dir is not None
    log = dialect.mavlink_connection(str(flight.run_dir / "vehicle3.tlog"))
    masks: dict[int, int] = {}
    acked: set[int] = set()
    autopilots: set[int] = set()
    params = {}
    while (m := log.recv_match()) is not None:
        kind = m.get_type()
        if kind == "SET_POSITION_TARGET_LOCAL_NED":
            masks[m.type_mask] = masks.get(m.type_mask, 0) + 1
            if m.type_mask == 3135:
                assert abs(m.afx) <= 2.5 + 1e-6 and abs(m.afz) <= 2.0  # the lead stays near the profile's limit
        elif kind == "COMMAND_ACK":
            acked.add(m.command)
        elif kind == "HEARTBEAT" and m.get_srcSystem() == 3:
            autopilots.add(m.autopilot)
        elif kind == "PARAM_VALUE":
            params[m.param_id] = (m.param_value, m.param_type)
    log.close()
    assert autopilots == {3}
    assert masks.get(3135) == 1500 and set(masks) <= {3135, 3576}  # accelerations, a few holds before them
    assert acked == {22, 176, 400, 511, 512}  # takeoff, modes, arming, streams, home: setpoints never
    assert params["FS_GCS_ENABLE"] == (5.0, 2) and params["GUID_TIMEOUT"] == (1.0, 9)  # values, C-cast


def test_the_shipped_arducopter_mission_is_track_yaml() -> None:
    """missions/track_ardupilot.yaml is what this test flies: track.yaml with the ArduCopter profile."""
    track = yaml.safe_load((MISSIONS / "track.yaml").read_text())
    ardu = yaml.safe_load((MISSIONS / "track_ardupilot.yaml").read_text())
    assert ardu["vehicles"] == _vehicles()
    assert {k: v for k, v in ardu.items() if k not in ("name", "vehicles")} == {
        k: v for k, v in track.items() if k not in ("name", "vehicles")
    }
    assert (ROOT / "vehicles" / "ardupilot_copter.yaml").is_file()
