"""``swarmctl fly missions/track.yaml`` against real PX4 SIH and real ArduCopter SITL, with the sensor bridge.

Four vehicles of each firmware fly the paper's track mission in real time (90 s of formation), the swarm sensors
made by swarmctl from the simulators' truth (``sensors.source``): every phase, exit 0, the error figures of the
paper against bounds, the whole-run separation, the measurements that went missing. A second flight follows on
the same boot (PX4 stays in Offboard after a landing; ArduCopter re-homes at every arming). Then link cuts
through a relay: a short one of the uplink (the offboard-loss failsafe) and a long one (the data-link-loss
failsafe), each classified from the vehicle's state and rejoined as docs/safety.md says.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from .flights import FLY_TIMEOUT_S, FlyRun, arducopter_fleet, assert_flown, fly, px4_fleet
from .relay import Relay

pytestmark = pytest.mark.firmware

N = 4
FORMATION_S = 90.0
# missions/track.yaml as shipped: collision avoidance on and k_v 1 (inside Theorem 2's interval, 0.09 < k_v < 34).
# Without the collision term the start passes two vehicles within centimetres while the relative estimates
# converge; with the paper's k_v 0.5 the slowest formation mode keeps 17 deg of phase margin, which a real
# autopilot's latency (about 0.15 s here) nearly takes (PX4 SIH: tracking 0.52 m, formation 0.81 m against
# 0.43 m and 0.69 m with 1.0).
FLEETS: dict[str, Callable[..., Any]] = {"px4": px4_fleet, "arducopter": arducopter_fleet}


START_SEPARATION_XFAIL = ("ArduCopter's start: 4 s into the formation, while the relative estimates converge, "
                          "the paper's start sends the four towards the target's point and two pass closer than "
                          "1 m (measured 0.04-0.69 m; its velocity loop lags 0.33 s and the collision yield comes "
                          "late); after the start they stay over 5 m apart. The run says so (unsafe, exit 3); "
                          "the bound is issue 17's, still open")


def _check_track(run: FlyRun) -> dict[str, Any]:
    assert_flown(run, N, unsafe_ok=True)  # exit 3: a pass inside safety.min_separation, judged below
    m = run.metrics
    assert m["ground_truth"] is True and m["flight"]["completed"] is True
    e = m["errors"]
    assert e["tracking"]["tail_mean"] < 0.5, e["tracking"]
    assert e["formation"]["tail_mean"] < 1.0, e["formation"]
    assert m["tail_min_separation_m"] >= 1.0, m["tail_min_separation_m"]
    steps = m["flight"]["formation_steps"]
    assert steps == round(FORMATION_S / 0.1)
    missing = m["flight"]["missing_measurements"]
    assert missing["delta"] < 0.01 * steps * N and missing["range"] < 0.01 * steps * N * 2, missing
    bridge = m["flight"]["sensor_bridge"]
    assert bridge["ticks"] > steps and bridge["skipped"] < 0.01 * bridge["ticks"], bridge
    return m


@pytest.mark.parametrize("kind", ["px4", "arducopter"])
def test_track_twice_on_one_boot(kind: str, autopilots: Path, fw_work: Path) -> None:
    with FLEETS[kind](autopilots, fw_work, N, FORMATION_S) as fleet:
        first = fly(fleet.mission, fw_work / "first")
        second = fly(fleet.mission, fw_work / "second", "--duration", "15")
    m = _check_track(first)
    # The second flight arms from where the first left it (PX4: Offboard, so it goes to Hold first).
    assert_flown(second, N)
    assert second.metrics["ground_truth"] is True
    if kind == "px4":
        assert second.vehicle_events("mode") == [1, 2, 3, 4], "PX4 left in OFFBOARD must be put in Hold"
    # (The mission's target starts again at the world origin, 90 m behind where the swarm landed: the second
    # flight shows the sequence, not the tracking. ArduCopter's re-homing is tests/mavlink/test_link_decode.py.)
    assert second.metrics["flight"]["formation_steps"] == 150
    print(json.dumps({kind: {k: v["tail_mean"] for k, v in m["errors"].items()}, "min_sep": m["min_separation_m"]}))
    # The whole run, the start included: 1 m on PX4 SIH (1.69-1.83 m measured); not yet on ArduCopter, reported as
    # an expected failure with its figure every run (and a pass the day it holds).
    if kind == "arducopter" and m["min_separation_m"] < 1.0:
        pytest.xfail(f"whole-run separation {m['min_separation_m']:.2f} m < 1.0 m: {START_SEPARATION_XFAIL}")
    assert m["min_separation_m"] >= 1.0, m["min_separation_m"]


def _events(run_dir: Path) -> list[dict[str, Any]]:
    path = run_dir / "events.jsonl"
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.endswith("}")]


def _wait_for(run_dir: Path, done: Callable[[list[dict[str, Any]]], bool], proc: subprocess.Popen[str],
              timeout_s: float) -> list[dict[str, Any]]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        ev = _events(run_dir)
        if done(ev):
            return ev
        if proc.poll() is not None:
            break
        time.sleep(0.2)
    pytest.fail(f"not seen within {timeout_s:g} s; events: {[e['event'] for e in _events(run_dir)][-15:]}")


@pytest.fixture
def relays() -> Iterator[list[Relay]]:
    made: list[Relay] = []
    yield made
    for r in made:
        r.close()


@pytest.mark.parametrize("kind", ["px4", "arducopter"])
def test_offboard_and_data_link_loss_on_real_firmware(kind: str, autopilots: Path, fw_work: Path,
                                                     relays: list[Relay]) -> None:
    """Vehicle 2's uplink is cut for 3 s (longer than the offboard-loss timeout, 1 s), vehicle 3's for 12 s (longer
    than the data-link-loss timeout, 5 s), through relays on their links."""
    import yaml

    from tests.conftest import free_port_block

    with FLEETS[kind](autopilots, fw_work, N, 110.0) as fleet:
        doc = yaml.safe_load(fleet.mission.read_text())
        base = free_port_block(N)
        for i, entry in enumerate(doc["vehicles"]["fleet"]):
            if entry["id"] in (2, 3):
                vehicle_port = int(entry["url"].rsplit(":", 1)[1])
                relays.append(Relay(vehicle_port, base + i))
                entry["url"] = f"udpin:127.0.0.1:{base + i}"
        fleet.mission.write_text(yaml.safe_dump(doc, sort_keys=False))
        run_dir = fw_work / "run"
        argv = [sys.executable, "-m", "swarmctl", "fly", str(fleet.mission), "--realtime", "--out", str(run_dir),
                "--quiet"]
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            _wait_for(run_dir, lambda ev: any(e["event"] == "formation_start" for e in ev), proc, 240.0)
            time.sleep(15.0)
            relays[0].cut(up=True, down=False)
            time.sleep(3.0)
            relays[0].restore()
            time.sleep(10.0)
            relays[1].cut(up=True, down=False)
            time.sleep(12.0)
            relays[1].restore()
            _, err = proc.communicate(timeout=FLY_TIMEOUT_S)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    ev = _events(run_dir)
    # Exit 3: the flight completed but came closer than safety.min_separation; on ArduCopter that is its start
    # (test_track_twice_on_one_boot reports it); this test is about the failsafes.
    unsafe = proc.returncode == 3 and kind == "arducopter" and any(e["event"] == "unsafe" for e in ev)
    assert proc.returncode == 0 or unsafe, err[-2000:]

    def of(vehicle: int, name: str) -> list[dict[str, Any]]:
        return [e for e in ev if e.get("vehicle") == vehicle and e["event"] == name]

    assert not of(1, "vehicle_lost") and not of(4, "vehicle_lost")
    if kind == "px4":
        # PX4 holds after COM_OF_LOSS_T: a failsafe (CRITICAL), classified as a lost link, and it rejoins.
        lost = of(2, "vehicle_lost")
        assert lost and lost[0]["rejoin"] is True and "offboard or data link lost" in lost[0]["reason"], lost
        assert of(2, "failsafe")[0]["cause"] == "link"
        assert of(2, "vehicle_rejoined")
    else:
        # ArduCopter's guided timeout stops it and holds, silently, in GUIDED: nothing to classify, it flies on.
        assert not of(2, "vehicle_lost")
    # The long cut: the data-link-loss failsafe (PX4: Hold, then Land; ArduCopter: Land), a lost link, rejoined.
    lost = of(3, "vehicle_lost")
    assert lost and lost[0]["rejoin"] is True, lost
    assert of(3, "failsafe")[0]["cause"] == "link"
    assert of(3, "rejoin_start"), [e["event"] for e in ev if e.get("vehicle") == 3]
    modes = {e.get("mode") for e in of(3, "failsafe")}
    assert modes & {"LAND", "HOLD"}, modes
