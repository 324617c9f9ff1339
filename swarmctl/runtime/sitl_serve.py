"""``swarmctl sitl``: the built-in PX4-compatible emulator, alone, for a mission or for N vehicles.

With a mission the vehicles spawn at its ``initial_positions`` (x north, y east) and the world of the
mission (target, sensors, occlusions) feeds UWB_RANGE and TARGET_DETECTION
(:class:`sitl.mavlink.world_sensors.WorldSensors`); without one, N vehicles spawn on a grid and no
swarm sensor is simulated. Real time by default; ``lockstep`` for clients that speak the SWARM_STEP
handshake (``swarmctl fly`` does).
"""

from __future__ import annotations

import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

from sitl.mavlink import ClockMode, EmulatorConfig, PortLayout, serve
from sitl.mavlink.world_sensors import WorldSensors, emulator_config

from ..config import load_mission

PX4_BASE_PORT = 14540
"""PX4 SITL's first API-link client port (vehicle i: 14540 + i)."""


def _watch_stdin(stop: threading.Event) -> None:
    """Set ``stop`` when standard input closes: the parent (``swarmctl fly``) is done or gone."""
    try:
        while sys.stdin.buffer.read(4096):
            pass
    except (OSError, ValueError):
        pass
    stop.set()


def serve_sitl(
    *,
    mission: Path | None = None,
    overrides: dict[str, Any] | None = None,
    vehicles: int | None = None,
    base_port: int = PX4_BASE_PORT,
    lockstep: bool = False,
    truth: Path | None = None,
    exit_with_parent: bool = False,
    duration_s: float | None = None,
    out: Callable[[str], None] = print,
) -> int:
    """Run the emulator until Ctrl-C (or ``duration_s`` wall seconds, or EOF on stdin with
    ``exit_with_parent``); print one connection line per vehicle through ``out``.

    ``truth`` receives the mission world's ground truth (``.npz``, see ``WorldSensors.truth``) on exit.
    Raises ConfigError for a bad mission and OSError when a port cannot be bound.
    """
    clock = ClockMode.LOCKSTEP if lockstep else ClockMode.REALTIME
    world: WorldSensors | None = None
    if mission is not None:
        lm = load_mission(mission, overrides)
        n = lm.mission.vehicles.count
        config = emulator_config(
            lm.mission, lm.profile, ports=PortLayout.from_base(base_port, vehicles=n), clock=clock
        )
        world = WorldSensors(lm.mission, lm.profile)
    else:
        n = int(vehicles or 1)
        config = EmulatorConfig.grid(n, ports=PortLayout.from_base(base_port, vehicles=n), clock=clock)
    stop = threading.Event()
    if exit_with_parent:
        threading.Thread(target=_watch_stdin, args=(stop,), daemon=True, name="parent-watch").start()
    try:
        serve(config, world, duration_s=duration_s, stop_event=stop, out=out)
    finally:
        if world is not None and truth is not None:
            world.save_truth(truth)
    return 0
