"""``swarmctl fly`` of the lab mission with Crazyflies: the real cflib (its UDP driver, connect, TOCs, log
blocks, params, commander, high-level commander, supervisor) against the emulator's Crazyflie personality,
in real time, through the unchanged flight sequence.

The bounds are those measured on this 20 s flight (docs/hardware.md): five runs on a 2-core machine gave
formation tail means 0.26-0.33 m, tracking 0.14-0.17 m, relative localization 0.007-0.009 m, target
position 0.002 m and a minimum separation of 0.18-0.24 m (0.49-0.54 m over the tail); headless the same
mission gives 0.30, 0.21, 0.021, 0.003 and 0.31 m. Real time is not reproducible: the bounds have margins.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

pytest.importorskip("cflib")

from swarmctl.errors import ConfigError  # noqa: E402
from swarmctl.mavlink import dialect  # noqa: E402
from swarmctl.runtime.fly import run_fly  # noqa: E402
from tests.conftest import MISSIONS, mission  # noqa: E402

PER_VEHICLE = ["connected", "preflight_ok", "arm", "takeoff", "at_altitude", "offboard", "land", "landed", "disarmed"]


@pytest.mark.realtime
def test_four_crazyflies_fly_the_lab_mission_through_cflib(tmp_path: Path) -> None:
    r = run_fly(mission("lab_crazyflie"), tmp_path / "run", realtime=True)
    m = r.metrics
    assert r.error is None and m["flight"]["completed"], m["flight"]
    assert m["transport"] == "crazyflie-realtime" and m["ground_truth"] and m["flight"]["formation_steps"] == 200
    # The personality sees the Offboard switch only with the first velocity setpoints: the mission clock
    # (the target's) starts a step or two after the agents' step 0, three on a slow machine.
    assert all(-3 <= o <= 0 for o in m["flight"]["target_clock_offset_steps"]), m["flight"]
    e = m["errors"]
    msg = json.dumps(e)
    assert e["formation"]["tail_mean"] < 0.5, msg  # 0.26-0.33 measured: 20 s is short of convergence (rho 0.4)
    assert e["tracking"]["tail_mean"] < 0.3, msg  # 0.14-0.17
    assert e["relative_localization"]["tail_mean"] < 0.03, msg  # 0.007-0.009
    assert e["target_position"]["tail_mean"] < 0.01, msg  # 0.002
    assert m["min_separation_m"] > 0.12 and m["tail_min_separation_m"] > 0.35  # 0.18-0.24, 0.49-0.54
    assert not any(ev["event"] in ("emergency_stop", "vehicle_lost", "error") for ev in r.events)
    for vid in range(1, 5):
        mine = [ev["event"] for ev in r.events if ev.get("vehicle") == vid]
        assert [ev for ev in mine if ev in PER_VEHICLE] == PER_VEHICLE, (vid, mine)
    # The run directory holds what each link synthesised, the sensor feed and what the ground sent.
    log = dialect.mavlink_connection(str(r.run_dir / "vehicle3.tlog"))  # type: ignore[operator]
    kinds: dict[str, int] = {}
    while (msg_ := log.recv_match()) is not None:
        kinds[msg_.get_type()] = kinds.get(msg_.get_type(), 0) + 1
    log.close()
    assert kinds["LOCAL_POSITION_NED"] > 20 * 40 and kinds["UWB_RANGE_SET"] > 200 and kinds["OBSTACLE_DISTANCE"] > 200
    assert kinds["SET_POSITION_TARGET_LOCAL_NED"] > 200 and kinds["HEARTBEAT"] > 20


def test_without_cflib_flying_crazyflies_is_a_one_line_input_error(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from swarmctl.cli import main

    monkeypatch.setitem(sys.modules, "cflib", None)
    with pytest.raises(ConfigError, match="need cflib"):
        run_fly(mission("lab_crazyflie", duration=1), tmp_path / "direct", realtime=True)
    path = str(MISSIONS / "lab_crazyflie.yaml")
    assert main(["fly", path, "--realtime", "--quiet", "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pip install 'swarmctl[crazyflie]'" in err[0]
