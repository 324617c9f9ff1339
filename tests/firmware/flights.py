"""Fly ``swarmctl fly`` against real firmware: start a fleet on private ports, write the mission, run the CLI.

One flight costs its boot (PX4 SIH about 5 s; ArduCopter's EKF about 40 s before it can arm), the takeoff
(15-20 s), the formation and the landing (25 s): two to three minutes of wall time. Each instance runs from its
own fresh working directory and is stopped by its PID (:mod:`.launch`).
"""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .launch import (
    FirmwareInstance,
    Home,
    pick_arducopter_instance,
    pick_px4_offset,
    pick_udp_ports,
    release,
    start_arducopter,
    start_px4,
    wait_ready,
)
from .missions import ardupilot_mission, px4_mission

FLY_TIMEOUT_S = 900.0


@dataclass
class Fleet:
    """Running instances and the mission that flies them."""

    kind: str
    instances: list[FirmwareInstance]
    mission: Path

    def stop(self) -> None:
        for inst in self.instances:
            inst.stop()


@contextlib.contextmanager
def px4_fleet(root: Path, work: Path, n: int, duration: float, **changes: Any) -> Iterator[Fleet]:
    """``n`` PX4 SIH instances at the mission's initial positions and the mission (truth from SIH)."""
    offset = pick_px4_offset(n)
    api = [f"udpin:127.0.0.1:{14540 + offset + i}" for i in range(n)]
    mission, homes = px4_mission(work / "mission.yaml", api, 19410 + offset, duration, **_sized(n, changes))
    try:
        with _running([lambda i=i: start_px4(root, work, i, offset, homes[i]) for i in range(n)]) as started:
            yield Fleet("px4", started, mission)
    finally:
        release(offsets=[offset])


@contextlib.contextmanager
def arducopter_fleet(root: Path, work: Path, n: int, duration: float, **changes: Any) -> Iterator[Fleet]:
    """``n`` ArduCopter SITL instances at the mission's initial positions; the truth on each one's SERIAL1."""
    ports = pick_udp_ports(n)
    numbers: list[int] = []
    for _ in range(n):
        numbers.append(pick_arducopter_instance(numbers[-1] + 1 if numbers else 10))
    api = [f"udpin:127.0.0.1:{p}" for p in ports]
    truth = [f"tcp:127.0.0.1:{5762 + 10 * k}" for k in numbers]
    mission, homes = ardupilot_mission(work / "mission.yaml", api, truth, duration, **_sized(n, changes))
    try:
        with _running([lambda i=i: start_arducopter(root, work, i, ports[i], homes[i], numbers[i])
                       for i in range(n)]) as started:
            yield Fleet("arducopter", started, mission)
    finally:
        release(udp_ports=ports, instances=numbers)


@contextlib.contextmanager
def _running(starters: Sequence[Callable[[], FirmwareInstance]]) -> Iterator[list[FirmwareInstance]]:
    """Start every instance, wait until each is up, and stop them all on the way out, whatever happens."""
    started: list[FirmwareInstance] = []
    try:
        for start in starters:
            started.append(start())
        for inst in started:
            wait_ready(inst, 60.0)
        yield started
    finally:
        for inst in started:
            inst.stop()


def _sized(n: int, changes: dict[str, Any]) -> dict[str, Any]:
    if n == 4:
        return changes
    from .missions import track_doc

    vehicles = track_doc()["vehicles"]
    vehicles["count"] = n
    vehicles["initial_positions"] = vehicles["initial_positions"][:n]
    return {"vehicles": vehicles, **changes}


@dataclass
class FlyRun:
    returncode: int
    run_dir: Path
    stdout: str
    stderr: str

    @property
    def metrics(self) -> dict[str, Any]:
        return dict(json.loads((self.run_dir / "metrics.json").read_text()))

    @property
    def events(self) -> list[dict[str, Any]]:
        return [json.loads(line) for line in (self.run_dir / "events.jsonl").read_text().splitlines() if line]

    def vehicle_events(self, name: str) -> list[int]:
        return sorted(e["vehicle"] for e in self.events if e["event"] == name and "vehicle" in e)


def fly(mission: Path, run_dir: Path, *args: str) -> FlyRun:
    """``swarmctl fly MISSION --realtime --out RUN_DIR --quiet ARGS`` as a user runs it."""
    argv = [sys.executable, "-m", "swarmctl", "fly", str(mission), "--realtime", "--out", str(run_dir), "--quiet",
            *args]
    done = subprocess.run(argv, capture_output=True, text=True, timeout=FLY_TIMEOUT_S)
    return FlyRun(done.returncode, run_dir, done.stdout, done.stderr)


PHASES = ("connected", "preflight_ok", "arm", "takeoff", "at_altitude", "offboard", "land", "landed", "disarmed")


def assert_flown(run: FlyRun, n: int, phases: Sequence[str] = PHASES, *, unsafe_ok: bool = False) -> None:
    """Exit 0 (``unsafe_ok``: or 3, with the unsafe passes in metrics.json), every vehicle through every phase,
    the formation started and ended."""
    unsafe = unsafe_ok and run.returncode == 3 and bool(run.metrics.get("unsafe_passes"))
    assert run.returncode == 0 or unsafe, (run.returncode, run.stderr[-2000:])
    for phase in phases:
        assert run.vehicle_events(phase) == list(range(1, n + 1)), (phase, run.vehicle_events(phase))
    names = [e["event"] for e in run.events]
    assert "formation_start" in names and "formation_end" in names


Homes = list[Home]
