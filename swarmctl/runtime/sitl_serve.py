"""``swarmctl sitl``: the built-in PX4-compatible emulator, alone, for a mission or for N vehicles.

With a mission the vehicles spawn at its ``initial_positions`` (x north, y east) and the world of the
mission (target, sensors, occlusions) feeds UWB_RANGE and TARGET_DETECTION
(:class:`sitl.mavlink.world_sensors.WorldSensors`); without one, N vehicles spawn on a grid and no
swarm sensor is simulated. Real time by default; ``lockstep`` for clients that speak the SWARM_STEP
handshake (``swarmctl fly`` does).

Signing (docs/safety.md): a key from ``--signing-key-file``/``--signing-key-env`` or the mission's
``security`` section makes the vehicles sign what they send and verify signed packets;
``--require-signing`` (or ``security.require_signing``) drops everything else.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

from sitl.mavlink import ClockMode, EmulatorConfig, PortLayout, serve
from sitl.mavlink.serve import watch_parent
from sitl.mavlink.world_sensors import WorldSensors, emulator_config

from ..config import load_mission
from ..errors import ConfigError
from ..link.signing import SigningConfig, mission_signing, read_key_env, read_key_file

PX4_BASE_PORT = 14540
"""PX4 SITL's first API-link client port (vehicle i: 14540 + i)."""



def _personality(autopilot: str) -> str:
    """The emulator personality of a profile's ``autopilot``: Crazyflies fly the PX4 stand-in."""
    return "ardupilot" if autopilot == "ardupilot" else "px4"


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
    signing_key_file: Path | None = None,
    signing_key_env: str | None = None,
    require_signing: bool = False,
    shared_port: bool = False,
    autopilot: str = "px4",
    arming_delay_s: float | None = None,
    out: Callable[[str], None] = print,
) -> int:
    """Run the emulator until Ctrl-C (or ``duration_s`` wall seconds, or EOF on stdin with
    ``exit_with_parent``); print one connection line per vehicle through ``out``.

    ``truth`` receives the mission world's ground truth (``.npz``, see ``WorldSensors.truth``) on exit.
    The key options override the mission's key; ``require_signing`` or the mission's makes it required.
    Each vehicle of a mission has the personality of its profile (``autopilot: ardupilot``: ArduCopter,
    else PX4); without a mission every vehicle has ``autopilot``'s. ``arming_delay_s``: the ArduCopter
    arming delay in sim s (None: the emulator's default, 42 s as SITL).
    Raises ConfigError for a bad mission or key and OSError when a port cannot be bound.
    """
    clock = ClockMode.LOCKSTEP if lockstep else ClockMode.REALTIME
    world: WorldSensors | None = None
    signing: SigningConfig | None = None
    if mission is not None:
        lm = load_mission(mission, overrides)
        signing = mission_signing(lm.mission.security, lm.path)
        n = lm.mission.vehicles.count
        profiles = [v.profile for v in lm.fleet] if len(lm.fleet) == n else [lm.profile] * n
        config = emulator_config(
            lm.mission, lm.profile, ports=PortLayout.from_base(base_port, vehicles=n, shared=shared_port),
            clock=clock, autopilots=tuple(_personality(p.autopilot) for p in profiles),
        )
        world = WorldSensors(lm.mission, lm.profile)
    else:
        n = int(vehicles or 1)
        config = EmulatorConfig.grid(n, ports=PortLayout.from_base(base_port, vehicles=n, shared=shared_port),
                                     clock=clock, autopilots=(_personality(autopilot),) * n)
    if arming_delay_s is not None:
        config = replace(config, ardupilot_arming_delay_s=arming_delay_s)
    try:
        if signing_key_file is not None:
            signing = SigningConfig(read_key_file(signing_key_file))
        elif signing_key_env is not None:
            signing = SigningConfig(read_key_env(signing_key_env))
    except (OSError, ValueError) as exc:
        what = "--signing-key-file" if signing_key_file is not None else "--signing-key-env"
        why = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        raise ConfigError(why, source=what) from None
    require = require_signing or (signing is not None and signing.require)
    if require and signing is None:
        raise ConfigError("needs a key: --signing-key-file or --signing-key-env", source="--require-signing")
    if signing is not None:
        config = replace(config, signing_key=signing.key, require_signing=require)
        out(f"signing: {'required' if require else 'on (unsigned packets accepted)'}")
    if truth is not None:
        truth.parent.mkdir(parents=True, exist_ok=True)  # fail now, not after the flight
    stop = threading.Event()
    if exit_with_parent:
        watch_parent(stop)
    previous = None
    if threading.current_thread() is threading.main_thread():
        # A service manager (or a test harness) stops us with SIGTERM: finish as for Ctrl-C, truth written.
        previous = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        serve(config, world, duration_s=duration_s, stop_event=stop, out=out)
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
        if world is not None and truth is not None:
            world.save_truth(truth)
    return 0
