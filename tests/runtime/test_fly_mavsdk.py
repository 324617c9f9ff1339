"""``swarmctl fly`` with ``link: mavsdk``: MAVSDK arms, takes off, switches to Offboard and lands; the flight
meets the pymavlink link's bounds with the very same numbers in lockstep, and a refusal surfaces as the same
error (docs/flying.md, "MAVSDK or pymavlink")."""

from __future__ import annotations

from collections.abc import Generator
from typing import Any

import pytest
import yaml

import tests.runtime.test_fly as pymavlink_flights
from swarmctl.errors import CommandRejected
from swarmctl.link import commands as cmds
from swarmctl.runtime.flight import Flight, VehicleIO
from swarmctl.runtime.fly import FlyResult, run_fly
from tests.conftest import MISSIONS, mission

pytest.importorskip("mavsdk")


def _with_link(name: str, link: str, **overrides: Any) -> Any:
    doc = yaml.safe_load((MISSIONS / f"{name}.yaml").read_text())
    return mission(name, vehicles={**doc["vehicles"], "link": link}, **overrides)


@pytest.fixture(scope="module")
def track() -> dict[str, FlyResult]:
    """track.yaml in lockstep over each link (no run directory: the figures are not under test here)."""
    return {link: run_fly(_with_link("track", link), None) for link in ("mavsdk", "pymavlink")}


def _events(r: FlyResult) -> list[tuple[Any, ...]]:
    """(flight time from the first event, s, event, vehicle): the emulator idles on the wall clock until the
    lockstep starts, later when MAVSDK connects first, so only the times from there on compare."""
    t0 = r.events[0]["t"]
    return [(round(e["t"] - t0, 6), e["event"], e.get("vehicle")) for e in r.events]


def test_lockstep_track_with_mavsdk_meets_the_bounds_of_the_pymavlink_link(track: dict[str, FlyResult]) -> None:
    r = track["mavsdk"]
    pymavlink_flights.test_lockstep_track_meets_the_headless_bounds(lambda _name: r)
    for vid in range(1, 5):
        assert [e for t, e, v in _events(r) if v == vid] == pymavlink_flights.PER_VEHICLE


def test_mavsdk_and_pymavlink_fly_the_same_formation_in_lockstep(track: dict[str, FlyResult]) -> None:
    a, b = track["mavsdk"].metrics, track["pymavlink"].metrics
    for key in ("errors", "tail_min_separation_m", "phase_spread_error_rad", "occluded_steps"):
        assert a.get(key) == b.get(key), key  # exactly: the commands act at the same instants
    flight = ("formation_steps", "target_clock_offset_steps", "missing_measurements")
    assert {k: a["flight"][k] for k in flight} == {k: b["flight"][k] for k in flight}
    # Up to the formation's end the events are the same to the microsecond. The landing's are seen through the
    # 1 Hz HEARTBEAT (armed, landed), whose phase PX4 will not set (SET_MESSAGE_INTERVAL for HEARTBEAT is FAILED
    # on real PX4, and so on the emulator): they agree within one heartbeat period.
    ea, eb = _events(track["mavsdk"]), _events(track["pymavlink"])
    end = next(k for k, e in enumerate(ea) if e[1] == "formation_end") + 1
    assert ea[:end] == eb[:end]
    after_a, after_b = ({e[1:]: e[0] for e in ev[end:]} for ev in (ea, eb))
    assert sorted(after_a, key=str) == sorted(after_b, key=str)
    assert max(abs(after_a[k] - after_b[k]) for k in after_a) <= 1.0
    assert abs(a["flight"]["sim_s"] - b["flight"]["sim_s"]) <= 1.0
    assert (track["mavsdk"].series["tracking"] == track["pymavlink"].series["tracking"]).all()


def test_a_refused_arm_surfaces_as_the_same_error_as_over_pymavlink(monkeypatch: pytest.MonkeyPatch) -> None:
    preflight = Flight._preflight

    def then_land_mode(self: Flight, v: VehicleIO) -> Generator[None, None, Any]:
        yield from preflight(self, v)
        if v.vid == 2:  # PX4 refuses to arm in Land (pymavlink: TEMPORARILY_REJECTED)
            yield from self.command(v, cmds.set_mode("LAND"))

    monkeypatch.setattr(Flight, "_preflight", then_land_mode)
    r = run_fly(_with_link("track", "mavsdk"), None)
    err = r.error
    assert isinstance(err, CommandRejected)
    assert (err.vehicle, err.command, err.result) == (2, "COMPONENT_ARM_DISARM", "COMMAND_DENIED")
    assert str(err) == (
        "vehicle 2: COMPONENT_ARM_DISARM refused: COMMAND_DENIED (MAVSDK Action.arm()) "
        "(Arming denied: mode LAND prevents arming)"
    )
    assert not r.metrics["flight"]["completed"] and r.metrics["flight"]["formation_steps"] == 0
    kinds = [e for _, e, _ in _events(r)]
    assert "error" in kinds and "takeoff" not in kinds and r.metrics["flight"]["phase"] == "land"
