"""``python -m sitl.crazyflie``: the Crazyflie personality alone, for cflib, cfclient or ``swarmctl fly``.

With ``--mission`` the vehicles spawn at the mission's ``initial_positions`` (x north, y east) and
the mission's world (target, sensor noise, occlusions, faults) feeds the sensor ports
(:class:`sitl.mavlink.world_sensors.WorldSensors`); without one, N vehicles spawn on a grid and
``--sensors exact`` feeds exact ranges (and ``--target``'s detection). It prints one line per vehicle
(``vehicle i sysid s: udp://HOST:PORT  sensor feed udp HOST:PORT``) and runs until Ctrl-C,
``--duration`` or, with ``--exit-with-parent``, the end of its standard input.
"""

from __future__ import annotations

import argparse
import sys
import threading
from collections.abc import Callable, Sequence
from pathlib import Path

from sitl.crazyflie.server import BASE_PORT, CrazyflieSwarm, SwarmConfig
from sitl.mavlink.sensing import ExactSensors, SwarmSensorProvider
from sitl.mavlink.serve import watch_parent


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m sitl.crazyflie",
        description="Simulated Crazyflies that answer CRTP over UDP (cflib's udp:// driver)",
    )
    p.add_argument("--vehicles", "-n", type=int, default=1, help="number of vehicles (without --mission)")
    p.add_argument("--mission", type=Path, help="spawn the mission's vehicles and feed its world's sensors")
    p.add_argument(
        "--base-port",
        type=int,
        default=BASE_PORT,
        help=f"vehicle i answers on BASE+i (default {BASE_PORT}, where cflib's scan looks)",
    )
    p.add_argument(
        "--feed-port", type=int, default=None, help="vehicle i's sensor feed goes to FEED+i (default BASE+100)"
    )
    p.add_argument("--host", default="127.0.0.1", help="address the vehicles bind")
    p.add_argument("--feed-host", default="127.0.0.1", help="address the sensor feeds go to")
    p.add_argument(
        "--require-arming",
        action="store_true",
        help="motors need a supervisor arming request (brushless Crazyflie); default auto-arming",
    )
    p.add_argument("--rate", type=float, default=100.0, help="physics rate, Hz (>= 50)")
    p.add_argument("--period", type=float, default=0.1, help="sensor period, s (without --mission)")
    p.add_argument("--spacing", type=float, default=1.0, help="spawn grid spacing, m (without --mission)")
    p.add_argument(
        "--sensors",
        choices=("none", "exact"),
        default="exact",
        help="without --mission: exact ranges between every pair (and --target), or no feed",
    )
    p.add_argument(
        "--target",
        type=float,
        nargs=3,
        metavar=("X", "Y", "Z"),
        default=None,
        help="a fixed target, world NED m (without --mission)",
    )
    p.add_argument("--duration", type=float, default=None, help="stop after this many wall seconds")
    p.add_argument("--truth", type=Path, default=None, help="with --mission: write the ground truth (.npz) on exit")
    p.add_argument("--exit-with-parent", action="store_true", help="exit when standard input closes")
    return p



def main(argv: Sequence[str] | None = None, out: Callable[[str], None] = lambda s: print(s, flush=True)) -> int:
    args = build_parser().parse_args(argv)
    sensors: SwarmSensorProvider | None = None
    world = None
    common = {
        "base_port": args.base_port,
        "host": args.host,
        "feed_host": args.feed_host,
        "feed_base": args.feed_port,
        "physics_rate_hz": args.rate,
        "require_arming": args.require_arming,
    }
    if args.mission is not None:
        from sitl.mavlink.world_sensors import WorldSensors
        from swarmctl.config import load_mission
        from swarmctl.errors import ConfigError

        try:
            lm = load_mission(args.mission)
        except ConfigError as exc:
            print(f"python -m sitl.crazyflie: error: {exc}", file=sys.stderr)
            return 2
        m = lm.mission
        config = SwarmConfig(
            spawn_world=tuple((float(x), float(y)) for x, y in m.vehicles.initial_positions),
            sensor_period_s=m.period,
            max_speed=lm.profile.max_speed,
            max_accel=lm.profile.max_accel,
            uwb_set=m.sensors.uwb_message == "set",
            **common,  # type: ignore[arg-type]
        )
        sensors = world = WorldSensors(m, lm.profile)
    else:
        config = SwarmConfig.grid(args.vehicles, spacing=args.spacing, sensor_period_s=args.period, **common)  # type: ignore[arg-type]
        if args.sensors == "exact":
            sensors = ExactSensors(target_world=args.target)
    stop = threading.Event()
    if args.exit_with_parent:
        watch_parent(stop)
    try:
        swarm = CrazyflieSwarm(config, sensors)
    except OSError as exc:
        print(f"python -m sitl.crazyflie: error: cannot bind the vehicles' ports: {exc}", file=sys.stderr)
        return 1
    try:
        out(f"swarmctl Crazyflie SITL: {swarm.n} vehicle(s), real time, sensor period {config.sensor_period_s:g} s")
        for line in swarm.describe():
            out(line)
        swarm.run(duration_s=args.duration, stop_event=stop)
    except KeyboardInterrupt:
        pass
    finally:
        swarm.close()
        if world is not None and args.truth is not None:
            world.save_truth(args.truth)
    return 0
