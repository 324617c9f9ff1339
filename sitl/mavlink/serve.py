"""Run an emulator until stopped: the library entry point behind ``python -m sitl.mavlink``."""

from __future__ import annotations

import argparse
import sys
import threading
import time
from collections.abc import Callable, Sequence

from sitl.mavlink.config import ClockMode, EmulatorConfig, PortLayout
from sitl.mavlink.emulator import Emulator
from sitl.mavlink.sensing import ExactSensors, SwarmSensorProvider


def watch_parent(stop: threading.Event) -> None:
    """Set ``stop`` once standard input closes (the parent that runs this emulator is done or gone); starts
    a daemon thread and returns."""

    def watch() -> None:
        try:
            while sys.stdin.buffer.read(4096):
                pass
        except (OSError, ValueError):
            pass
        stop.set()

    threading.Thread(target=watch, daemon=True, name="parent-watch").start()


def describe(emulator: Emulator) -> list[str]:
    """One human-readable line per vehicle with its connection URLs."""
    lines = []
    for i, urls in enumerate(emulator.urls()):
        line = (
            f"vehicle {i} sysid {urls['sysid']}: MAVSDK {urls['mavsdk']}  mavutil {urls['mavutil']}"
            f"  (vehicle at {urls['vehicle_port']})"
        )
        if "gcs_vehicle_port" in urls:
            line += f"  GCS link from {urls['gcs_vehicle_port']}"
        lines.append(line)
    return lines


def serve(
    config: EmulatorConfig,
    sensors: SwarmSensorProvider | None = None,
    *,
    duration_s: float | None = None,
    stop_event: threading.Event | None = None,
    pace_when_idle: bool = True,
    out: Callable[[str], None] = print,
) -> Emulator:
    """Build an emulator, print its URLs through ``out`` and run it until stopped.

    Stops after ``duration_s`` wall seconds, when ``stop_event`` is set, or on KeyboardInterrupt.
    In lockstep mode the world advances one step period after another as fast as the registered
    clients acknowledge; with no client registered and ``pace_when_idle`` it follows the wall clock
    instead of racing ahead. Returns the (closed) emulator, e.g. to read its stats.
    """
    emulator = Emulator(config, sensors)
    try:
        mode = "lockstep" if config.clock is ClockMode.LOCKSTEP else "real time"
        out(f"swarmctl SITL: {emulator.n} vehicle(s), {mode}, step period {config.step_period_s} s")
        for line in describe(emulator):
            out(line)
        if config.clock is ClockMode.REALTIME:
            emulator.run(duration_s=duration_s, stop_event=stop_event)
        else:
            _run_lockstep(emulator, duration_s, stop_event, pace_when_idle)
    except KeyboardInterrupt:
        pass
    finally:
        emulator.close()
    return emulator


def _run_lockstep(
    emulator: Emulator, duration_s: float | None, stop_event: threading.Event | None, pace: bool
) -> None:
    start = time.monotonic()
    end = float("inf") if duration_s is None else start + duration_s
    base = start - emulator.time_s
    while time.monotonic() < end and not (stop_event is not None and stop_event.is_set()):
        if pace and not emulator.registered_clients():
            wait = base + emulator.time_s + emulator.config.step_period_s - time.monotonic()
            if wait > 0:
                emulator.poll(min(wait, max(0.0, end - time.monotonic())))
                continue
        emulator.step()
        if emulator.registered_clients():
            base = time.monotonic() - emulator.time_s  # resume real-time pacing from here if all leave


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m sitl.mavlink", description="PX4- and ArduCopter-compatible multi-vehicle MAVLink emulator"
    )
    parser.add_argument("--vehicles", "-n", type=int, default=1, help="number of vehicles")
    parser.add_argument(
        "--base-port",
        type=int,
        default=14540,
        help="clients listen on BASE+i; the vehicles bind BASE+40+i (default 14540, as PX4)",
    )
    parser.add_argument("--host", default="127.0.0.1", help="address the vehicles bind (default 127.0.0.1)")
    parser.add_argument("--remote-host", default="127.0.0.1", help="address telemetry is sent to")
    parser.add_argument("--sysid-start", type=int, default=1, help="sysid of vehicle 0")
    parser.add_argument("--gcs", action="store_true", help="also open GCS links (18570+i -> 14550)")
    parser.add_argument("--gcs-port", type=int, default=14550, help="GCS port of the GCS links")
    parser.add_argument("--lockstep", action="store_true", help="lockstep clock with SWARM_STEP handshake")
    parser.add_argument("--period", type=float, default=0.1, help="step period, s (sensor and lockstep rate)")
    parser.add_argument("--ack-timeout", type=float, default=3.0, help="lockstep client drop timeout, wall s")
    parser.add_argument("--rate", type=float, default=100.0, help="physics rate, Hz (>= 50)")
    parser.add_argument("--spacing", type=float, default=3.0, help="spawn grid spacing, m")
    parser.add_argument(
        "--sensors", choices=("none", "exact"), default="none", help="send exact UWB ranges (and a target)"
    )
    parser.add_argument(
        "--target",
        type=float,
        nargs=3,
        metavar=("X", "Y", "Z"),
        default=None,
        help="fixed target, world NED m",
    )
    parser.add_argument("--duration", type=float, default=None, help="stop after this many wall seconds")
    parser.add_argument(
        "--autopilot",
        choices=("px4", "ardupilot"),
        default="px4",
        help="personality of every vehicle: PX4 or ArduCopter (docs/sitl.md)",
    )
    parser.add_argument(
        "--arming-delay",
        type=float,
        default=42.0,
        help="ArduCopter: sim s after boot before the EKF allows arming (default 42, as SITL)",
    )
    return parser


def config_from_args(args: argparse.Namespace) -> EmulatorConfig:
    ports = PortLayout(
        bind_host=args.host,
        remote_host=args.remote_host,
        api_remote_base=args.base_port,
        api_bind_base=args.base_port + 40,
        gcs=args.gcs,
        gcs_remote_port=args.gcs_port,
    )
    return EmulatorConfig.grid(
        args.vehicles,
        spacing=args.spacing,
        sysid_start=args.sysid_start,
        ports=ports,
        clock=ClockMode.LOCKSTEP if args.lockstep else ClockMode.REALTIME,
        step_period_s=args.period,
        ack_timeout_s=args.ack_timeout,
        physics_rate_hz=args.rate,
        autopilots=(args.autopilot,) * args.vehicles,
        ardupilot_arming_delay_s=args.arming_delay,
    )


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    config = config_from_args(args)
    sensors = ExactSensors(target_world=args.target) if args.sensors == "exact" else None
    serve(config, sensors, duration_s=args.duration, out=lambda line: print(line, flush=True))
    return 0
