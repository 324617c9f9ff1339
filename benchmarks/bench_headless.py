"""Headless speed: real-time factor of ``swarmctl sim`` and the agents' cost per vehicle and step.

Run: ``python benchmarks/bench_headless.py [--sizes 4 16 64] [--repeat 3] [--json out.json]``.
n = 4 is ``missions/track.yaml`` itself; larger n follow ``missions/swarm64.yaml`` and the rules of
docs/large-swarms.md (:func:`scaled_mission`). Prints a table; not a test.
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
from swarmctl.config import load_mission  # noqa: E402
from swarmctl.fast import engine  # noqa: E402
from swarmctl.runtime.bus import Bus  # noqa: E402
from swarmctl.runtime.params import agent_params  # noqa: E402
from swarmctl.runtime.sim import run_headless, seeds  # noqa: E402


def circulant_offsets(n: int, degree_half: int, tries: int = 400) -> list[int]:
    """Offsets of a circulant graph on n vertices with ``degree_half`` offsets (degree twice that) and a
    small diameter: 1 and a seeded random search for the rest (docs/large-swarms.md: the diameter must
    stay under phase_max_age / T)."""
    def diameter(offs: list[int]) -> int:
        dist = np.full(n, -1)
        dist[0] = 0
        frontier = [0]
        while frontier:
            nxt = []
            for v in frontier:
                for o in offs:
                    for w in ((v + o) % n, (v - o) % n):
                        if dist[w] < 0:
                            dist[w] = dist[v] + 1
                            nxt.append(w)
            frontier = nxt
        return int(dist.max())

    rng = np.random.default_rng(n)
    best = list(range(1, degree_half + 1))
    best_d = diameter(best)
    for _ in range(tries):
        cand = sorted({1, *rng.choice(np.arange(2, n // 2), degree_half - 1, replace=False).tolist()})
        if len(cand) == degree_half and (d := diameter(cand)) < best_d:
            best, best_d = cand, d
    return best


def scaled_mission(n: int, tmp: Path, duration: float | None = None) -> Path:
    """``missions/track.yaml`` for n vehicles (n = 4: the file itself), with the rules of
    docs/large-swarms.md (``missions/swarm64.yaml`` is n = 64 of them): a radius that keeps neighbours
    4.7 m apart on the circle, a 4 m/s circling speed, (n - 1) a T = 0.1 (the default phase weight),
    a small-diameter circulant graph with epsilon x degree = 0.2, an RLSE memory of 1.5 rad of the
    turn, a camera that sees the circle, and a take-off grid 4 m apart over the target."""
    if n == 4:
        doc = yaml.safe_load((ROOT / "missions" / "track.yaml").read_text())
        if duration is None:
            return ROOT / "missions" / "track.yaml"
        doc["duration"] = duration
        path = tmp / "track_n4.yaml"
        path.write_text(yaml.safe_dump(doc))
        return path
    doc = yaml.safe_load((ROOT / "missions" / "swarm64.yaml").read_text())
    side = int(np.ceil(np.sqrt(n)))
    grid = [[4.0 * (i % side) - 2.0 * (side - 1) + 0.5, 4.0 * (i // side) - 2.0 * (side - 1)] for i in range(n)]
    radius = 4.71 / (2.0 * np.sin(np.pi / n))
    step = 2.0 * np.arcsin(4.0 * doc["period"] / (2.0 * radius))
    half = 2 if n <= 32 else (3 if n <= 96 else 4)
    doc["name"] = f"swarm{n}"
    if duration is not None:
        doc["duration"] = duration
    doc["vehicles"].update(count=n, initial_positions=grid, altitude=float(np.ceil(1.25 * radius)))
    doc["topology"].update(offsets=circulant_offsets(n, half))
    doc["formation"].update(radius=round(float(radius), 3), phase_step=round(float(step), 6))
    doc["formation"].pop("phase_weight", None)  # the default: (n - 1) a T = 0.1
    doc["estimator"]["rlse"]["forgetting"] = round(float(1.0 - step / 1.5), 6)
    doc["estimator"]["dkf"].pop("consensus_gain", None)  # the default: 0.2 / degree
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
