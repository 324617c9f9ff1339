"""Headless speed: real-time factor of ``swarmctl sim`` and the agents' cost per vehicle and step.

Run: ``python benchmarks/bench_headless.py [--sizes 4 16 64] [--repeat 3] [--json out.json]``.
n = 4 is ``missions/track.yaml`` itself; larger n are ``swarmctl new n``: the rules of docs/large-swarms.md
(:func:`scaled_mission`). Prints a table; not a test.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sitl.world import World  # noqa: E402
from swarmctl.config import load_mission, scaling  # noqa: E402
from swarmctl.fast import engine  # noqa: E402
from swarmctl.runtime.bus import Bus  # noqa: E402
from swarmctl.runtime.params import agent_params  # noqa: E402
from swarmctl.runtime.sim import run_headless, seeds  # noqa: E402


def scaled_mission(n: int, tmp: Path, duration: float | None = None) -> Path:
    """``missions/track.yaml`` for n vehicles (n = 4: the file itself), else the mission ``swarmctl new n`` writes:
    the rules of docs/large-swarms.md (:mod:`swarmctl.config.scaling`)."""
    if n == 4:
        if duration is None:
            return ROOT / "missions" / "track.yaml"
        doc = yaml.safe_load((ROOT / "missions" / "track.yaml").read_text())
        doc["duration"] = duration
        path = tmp / "track_n4.yaml"
        path.write_text(yaml.safe_dump(doc))
        return path
    doc = scaling.scaled_mission(n, duration=120.0 if duration is None else duration)
    path = tmp / f"swarm{n}-{duration}.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def agent_cost_us(path: Path, steps: int, name: str) -> float:
    """Mean time of prepare + update for the whole swarm per step, µs (world and bus excluded)."""
    agent = engine(name)
    lm = load_mission(path, {"duration": steps * 0.1})
    rng_w, rng_c, seed = seeds(lm.mission.seed)
    world = World(lm.mission, lm.profile, rng_w)
    p = agent_params(lm.mission, lm.profile)
    s = agent.init(p, seed)
    bus = Bus(p.nbr, p.nbr_used, lm.mission.vehicles.count, drop=0.0, latency_steps=0, rng=rng_c)
    spent = 0.0
    for k in range(steps + 1):
        meas = world.sense()
        if k == 0:  # load the compiled engine outside the measurement
            agent.update(p, agent.prepare(p, s, meas)[0], meas, bus.inbox)
            continue
        t0 = time.perf_counter()
        s, msg = agent.prepare(p, s, meas)
        t1 = time.perf_counter()
        inbox = bus.exchange(msg)
        t2 = time.perf_counter()
        s, cmd = agent.update(p, s, meas, inbox)
        spent += (t1 - t0) + (time.perf_counter() - t2)
        world.step(cmd.accel)
    return spent / steps * 1e6


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[4, 16, 64])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--engines", nargs="+", default=["compiled", "numpy"], choices=["compiled", "numpy"])
    ap.add_argument("--json", type=Path, default=ROOT / "benchmarks" / "results" / "headless.json")
    args = ap.parse_args()
    tmp = ROOT / "benchmarks" / "results"
    tmp.mkdir(parents=True, exist_ok=True)
    rows = []
    print(
        f"{'n':>5} {'engine':>9} {'steps':>6} {'wall s':>8} {'RTF':>9} {'agents us/step':>15} {'us/agent/step':>14}"
    )
    for n in args.sizes:
        path = scaled_mission(n, tmp)
        lm = load_mission(path)
        for name in args.engines:
            runs = [run_headless(lm, engine=name).metrics for _ in range(args.repeat)]
            best = min(runs, key=lambda m: m["wall_s"])
            cost = agent_cost_us(path, 500, name)
            row = {
                "n": n,
                "engine": name,
                "steps": lm.mission.steps,
                "wall_s": best["wall_s"],
                "realtime_factor": best["realtime_factor"],
                "agents_us_per_step": round(cost, 1),
                "us_per_agent_step": round(cost / n, 1),
            }
            rows.append(row)
            print(
                f"{n:5d} {name:>9} {row['steps']:6d} {row['wall_s']:8.3f} {row['realtime_factor']:9.1f} "
                f"{row['agents_us_per_step']:15.1f} {row['us_per_agent_step']:14.1f}"
            )
    doc = {
        "benchmark": "headless",
        "machine": {
            "cpu": platform.processor() or platform.machine(),
            "python": platform.python_version(),
            "numpy": np.__version__,
        },
        "rows": rows,
    }
    args.json.write_text(json.dumps(doc, indent=2) + "\n")
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
