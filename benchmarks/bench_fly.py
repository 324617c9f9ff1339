"""Lockstep speed of ``swarmctl fly`` over MAVLink: real-time factor, CPU split, messages per second.

Run: ``python benchmarks/bench_fly.py [--sizes 4 16 64] [--repeat 3] [--emulator-alone] [--json out.json]``.

For each swarm size it flies the mission in lockstep against the built-in emulator (a child process on
private loopback ports), as ``swarmctl fly`` does, and reports:

* ``realtime_factor``: formation seconds simulated per wall second (metrics.json's figure; issue 3
  asks >= 50x for n = 4, aim 100x), and the same for the whole flight (takeoff and landing included);
* the split of a step's wall time: swarmctl's own work, and its wait for the emulator (the emulator's step
  and the transport both ways); and the CPU of each side during the formation, per step (ms), from
  ``time.process_time`` in swarmctl and ``/proc/<pid>/stat`` of the emulator (each side polls without
  sleeping while the other answers quickly, so at n = 4 both are busy all the time);
* MAVLink packets per wall second during the formation (both directions), and per step.

n = 4 is ``missions/track.yaml`` itself; larger n scale it like ``bench_headless.py`` (vehicles on a
disc, a circulant graph with offsets 1 and 2, a radius that keeps neighbours about 3 m apart).
``--emulator-alone`` adds the emulator by itself in real time with PX4's default streams and no client
(the issue's "50 vehicles use <= 25 % of one core"). Prints tables; not a test.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from swarmctl.config import load_mission  # noqa: E402
from swarmctl.runtime.fly import run_fly  # noqa: E402


def scaled_mission(n: int, tmp: Path, duration: float) -> Path:
    """``missions/track.yaml`` for n vehicles, as bench_headless.py scales it, with the duration."""
    from bench_headless import scaled_mission as scale

    return scale(n, tmp, duration)


def fly_once(path: Path, out: Path, shared_port: bool = False) -> dict[str, Any]:
    r = run_fly(load_mission(path), out, shared_port=shared_port)
    m = r.metrics
    steps = m["flight"]["formation_steps"]
    cpu = m["cpu"]
    packets = m["mavlink"]["formation_packets_per_s"]
    return {
        "ok": r.error is None,
        "steps": steps,
        "realtime_factor": m["realtime_factor"],
        "flight_realtime_factor": m["flight"]["realtime_factor"],
        "formation_wall_s": m["wall_s"],
        "swarmctl_ms_per_step": round(1e3 * cpu["swarmctl_formation_s"] / steps, 3),
        "emulator_ms_per_step": None
        if cpu["emulator_formation_s"] is None
        else round(1e3 * cpu["emulator_formation_s"] / steps, 3),
        # The wall split (the CPU times include each side's polling while it waits for the other): swarmctl's
        # own work per step, and its wait for the emulator's step and the transport both ways.
        "swarmctl_busy_ms_per_step": None
        if cpu.get("swarmctl_waiting_formation_s") is None
        else round(1e3 * (m["wall_s"] - cpu["swarmctl_waiting_formation_s"]) / steps, 3),
        "waiting_ms_per_step": None
        if cpu.get("swarmctl_waiting_formation_s") is None
        else round(1e3 * cpu["swarmctl_waiting_formation_s"] / steps, 3),
        "packets_per_s": packets,
        "packets_per_step": round(packets * m["wall_s"] / steps, 1) if packets else None,
        "tracking_tail_mean_m": m["errors"]["tracking"]["tail_mean"] if m["errors"] else None,
    }


def emulator_alone(n: int, seconds: float) -> dict[str, Any]:
    """CPU share of one core of the emulator serving n vehicles in real time, PX4 default streams."""
    from sitl.mavlink import ClockMode, Emulator, EmulatorConfig, PortLayout

    base = 20000 + (os.getpid() * 131 + n * 977) % 10000
    cfg = EmulatorConfig.grid(
        n, ports=PortLayout(api_remote_base=base, api_bind_base=base + max(40, n)), clock=ClockMode.REALTIME
    )
    with Emulator(cfg) as emu:
        emu.run(duration_s=0.5)  # settle (first streams, compiled kernels loaded)
        start_cpu, start_wall = time.process_time(), time.monotonic()
        emu.run(duration_s=seconds)
        cpu, wall = time.process_time() - start_cpu, time.monotonic() - start_wall
        packets = emu.stats.packets_out
    return {
        "n": n,
        "core_share": round(cpu / wall, 4),
        "packets_out_total": packets,
        "seconds": round(wall, 2),
        "overruns": emu.stats.overruns,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[4, 16, 64])
    ap.add_argument("--repeat", type=int, default=3, help="runs per size (the best is reported)")
    ap.add_argument("--duration", type=float, default=150.0, help="formation duration, s (n <= 16)")
    ap.add_argument("--duration-large", type=float, default=60.0, help="formation duration for n > 16, s")
    ap.add_argument("--emulator-alone", action="store_true", help="also the emulator alone in real time")
    ap.add_argument("--alone-sizes", type=int, nargs="+", default=[4, 16, 50, 64])
    ap.add_argument("--json", type=Path, default=ROOT / "benchmarks" / "results" / "fly.json")
    args = ap.parse_args()

    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.sizes:
            duration = args.duration if n <= 16 else args.duration_large
            path = scaled_mission(n, Path(tmp), duration)
            runs = [fly_once(path, Path(tmp) / f"run-{n}-{k}") for k in range(args.repeat if n <= 16 else 1)]
            best = max(runs, key=lambda r: r["realtime_factor"])
            best["n"] = n
            best["duration_s"] = duration
            best["realtime_factor_all_runs"] = [r["realtime_factor"] for r in runs]
            rows.append(best)
            print(
                f"n={n:3d}  {best['realtime_factor']:7.1f}x real time (runs: "
                f"{', '.join(f'{r:.1f}' for r in best['realtime_factor_all_runs'])}; whole flight "
                f"{best['flight_realtime_factor']:.1f}x)  wall per step: swarmctl {best['swarmctl_busy_ms_per_step']} "
                f"ms, waiting for the emulator {best['waiting_ms_per_step']} ms; CPU per step: swarmctl "
                f"{best['swarmctl_ms_per_step']} ms, emulator {best['emulator_ms_per_step']} ms  "
                f"{best['packets_per_s']:.0f} packets/s "
                f"({best['packets_per_step']} per step)",
                flush=True,
            )
    alone: list[dict[str, Any]] = []
    if args.emulator_alone:
        for n in args.alone_sizes:
            row = emulator_alone(n, 10.0)
            alone.append(row)
            print(
                f"emulator alone, real time, PX4 default streams, n={n:3d}: "
                f"{100 * row['core_share']:.1f} % of one core, "
                f"{row['packets_out_total'] / row['seconds']:.0f} packets/s",
                flush=True,
            )
    doc = {
        "benchmark": "fly (lockstep, loopback UDP, built-in emulator as a child process)",
        "machine": {
            "cpu": platform.machine(),
            "cores": os.cpu_count(),
            "python": platform.python_version(),
            "numpy": np.__version__,
        },
        "rows": rows,
        "emulator_alone_realtime": alone,
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(doc, indent=2) + "\n")
    print(f"written: {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
