"""Dashboard cost: what recording the rerun dashboard adds per control step, on and off, by swarm size.

Run: ``python benchmarks/bench_dashboard.py [--sizes 4 16 64] [--steps 600] [--json out.json]``.

For each n it records a real headless run (``bench_headless.scaled_mission``), then replays its
recorded steps into a fresh :class:`swarmctl.dashboard.Dashboard` writing a ``.rrd`` file:

* **per step** (a real-time flight: one call per control step), the mean, p99 and max time of a call;
* **batched** (a headless run or a lockstep flight: a few calls a second), the cost per step.

The budget of the issue is 5 % of the control period T = 0.1 s, i.e. 5 ms per step at 64 vehicles.
It also times whole ``sim`` runs with the dashboard recorded and with it off (``--no-record``: nothing
is built). Prints a table; not a test.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.bench_headless import scaled_mission  # noqa: E402
from swarmctl.config import load_mission  # noqa: E402
from swarmctl.dashboard import Dashboard, DashboardOptions, Scene  # noqa: E402
from swarmctl.runtime import metrics as mx  # noqa: E402
from swarmctl.runtime.params import agent_params  # noqa: E402
from swarmctl.runtime.sim import run_headless  # noqa: E402


def replay_cost(lm, arrays: dict[str, np.ndarray], out: Path, batch: int) -> np.ndarray:
    """Seconds per call of Dashboard.steps over the run, ``batch`` steps per call."""
    params = agent_params(lm.mission, lm.profile)
    series = mx.error_series(arrays, params.nbr, params.nbr_used, lm.mission.formation.radius)
    dash = Dashboard(Scene.of(lm, params.nbr, params.nbr_used, mavlink=False), DashboardOptions(), out)
    steps = arrays["theta"].shape[0]
    times = []
    try:
        for k0 in range(0, steps, batch):
            a = {k: v[k0:k0 + batch] for k, v in arrays.items()}
            s = {k: v[k0:k0 + batch] for k, v in series.items()}
            start = time.perf_counter()
            dash.steps(a, s, k0)
            times.append(time.perf_counter() - start)
    finally:
        dash.close()
    return np.array(times)


def run_wall(lm, run_dir: Path, record: bool) -> float:
    start = time.perf_counter()
    run_headless(lm, run_dir, dashboard=DashboardOptions(record=record))
    return time.perf_counter() - start


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[4, 16, 64])
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        for n in args.sizes:
            lm = load_mission(scaled_mission(n, tmp), {"duration": args.steps * 0.1})
            arrays = run_headless(lm).arrays
            run_wall(lm, tmp / f"warm{n}", True)  # imports rerun and matplotlib outside the timing
            per_step = replay_cost(lm, arrays, tmp / f"n{n}_step.rrd", 1)
            batched = replay_cost(lm, arrays, tmp / f"n{n}_batch.rrd", 50)
            on = run_wall(lm, tmp / f"on{n}", True)
            off = run_wall(lm, tmp / f"off{n}", False)
            rows.append({
                "n": n,
                "per_step_mean_ms": float(per_step.mean() * 1e3),
                "per_step_p99_ms": float(np.quantile(per_step, 0.99) * 1e3),
                "per_step_max_ms": float(per_step.max() * 1e3),
                "per_step_share_of_T": float(per_step.mean() / 0.1),
                "batched_us_per_step": float(batched.sum() / args.steps * 1e6),
                "rrd_bytes_per_step": (tmp / f"n{n}_step.rrd").stat().st_size / args.steps,
                "sim_wall_on_s": on,
                "sim_wall_off_s": off,
            })
            r = rows[-1]
            print(f"n={n:3d}  one call per step: mean {r['per_step_mean_ms']:.2f} ms "
                  f"(p99 {r['per_step_p99_ms']:.2f}, max {r['per_step_max_ms']:.2f}) = "
                  f"{100 * r['per_step_share_of_T']:.2f} % of T;  batched: {r['batched_us_per_step']:.0f} µs/step;  "
                  f"{r['rrd_bytes_per_step'] / 1e3:.1f} kB/step;  sim {args.steps * 0.1:g} s with the dashboard "
                  f"{on:.2f} s, without {off:.2f} s", flush=True)
    doc = {"machine": {"cpu": platform.processor() or platform.machine(), "python": platform.python_version()},
           "steps": args.steps, "rows": rows}
    if args.json:
        args.json.write_text(json.dumps(doc, indent=2) + "\n")


if __name__ == "__main__":
    main()
