"""Every speed figure of docs/performance.md in one command: headless, lockstep MAVLink, real-time
MAVLink and the dashboard, as a table on stdout, ``benchmarks/results/all.json`` and a plot.

Run: ``python benchmarks/run.py [--quick] [--only headless lockstep realtime dashboard]``.

* **headless** (``swarmctl sim``, n = 4, 16, 64, 256): the real-time factor of the compiled loop, and in
  the same run its baselines: the Python loop with the compiled agents, and the numpy agents (n <= 64).
  The cost per agent and step, µs, is the loop's wall time per step over n.
* **lockstep** (``swarmctl fly`` against the built-in emulator, n = 4, 16, 64): the real-time factor,
  the wall time per step of swarmctl's work and of its wait for the emulator, the CPU per step of each
  side, MAVLink packets per second; the ratio to headless.
* **realtime** (``swarmctl fly --realtime``, 60 s of formation at 10 Hz, n rising): late ticks (a tick
  that starts more than T late), the p99 lateness, and the CPU per vehicle of each side. The largest n
  with zero late ticks and p99 <= 20 ms is the figure; the emulator and swarmctl share the 2 cores.
* **dashboard** (n = 64): a headless run recording ``dashboard.rrd`` against the same run without.

n = 4 is ``missions/track.yaml``; n = 16 and 64 are ``missions/swarm16.yaml`` and ``missions/swarm64.yaml``;
other n follow the same rules (``bench_headless.scaled_mission``, docs/large-swarms.md). Lockstep runs
both port layouts (a port per vehicle, as PX4 SITL, and one shared port, as a swarm radio network);
real time runs the shared port. Not a test: it prints and writes figures, it asserts nothing.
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

from benchmarks.bench_fly import fly_once  # noqa: E402
from benchmarks.bench_headless import scaled_mission  # noqa: E402
from swarmctl.config import load_mission  # noqa: E402
from swarmctl.dashboard import DashboardOptions  # noqa: E402
from swarmctl.runtime import sim  # noqa: E402
from swarmctl.runtime.fly import run_fly  # noqa: E402
from swarmctl.runtime.sim import run_headless  # noqa: E402

SECTIONS = ("headless", "lockstep", "realtime", "dashboard")
LATE_P99_S = 0.020
"""The real-time criterion's p99 lateness bound, s (besides zero ticks later than T)."""


def mission_for(n: int, tmp: Path, duration: float | None = None) -> Path:
    """The mission flown at size n (see the module docstring), with ``duration`` if given."""
    shipped = ROOT / "missions" / f"swarm{n}.yaml"
    if n in (16, 64) and shipped.exists():
        if duration is None:
            return shipped
        import yaml

        doc = yaml.safe_load(shipped.read_text())
        doc["duration"] = duration
        path = tmp / f"swarm{n}-{duration:g}.yaml"
        path.write_text(yaml.safe_dump(doc))
        return path
    return scaled_mission(n, tmp, duration)


def _best_wall(lm: Any, repeat: int, **kw: Any) -> float:
    return min(run_headless(lm, **kw).metrics["wall_s"] for _ in range(repeat))


def headless(sizes: list[int], repeat: int, tmp: Path) -> list[dict[str, Any]]:
    rows = []
    for n in sizes:
        lm = load_mission(mission_for(n, tmp))
        steps, sim_s = lm.mission.steps, lm.mission.steps * lm.mission.period
        run_headless(lm, engine="compiled")  # compile and warm the caches outside the figures
        wall = _best_wall(lm, repeat, engine="compiled")
        python_loop = None
        if sim.rollout is not None and sim.rollout.eligible(lm, "compiled"):
            saved, sim.rollout = sim.rollout, None
            try:
                python_loop = _best_wall(lm, 1 if n > 64 else repeat, engine="compiled")
            finally:
                sim.rollout = saved
        numpy_wall = _best_wall(lm, 1, engine="numpy") if n <= 64 else None
        row = {
            "n": n, "mission": lm.mission.name, "steps": steps, "wall_s": round(wall, 4),
            "realtime_factor": round(sim_s / wall, 1),
            "us_per_agent_step": round(wall / steps / n * 1e6, 2),
            "python_loop_realtime_factor": None if python_loop is None else round(sim_s / python_loop, 1),
            "numpy_realtime_factor": None if numpy_wall is None else round(sim_s / numpy_wall, 1),
        }
        rows.append(row)
        print(f"headless n={n:4d}  {row['realtime_factor']:9.1f}x  {row['us_per_agent_step']:8.2f} us/agent/step  "
              f"(Python loop {row['python_loop_realtime_factor']}x, numpy agents "
              f"{'not run above n = 64' if numpy_wall is None else str(row['numpy_realtime_factor']) + 'x'})",
              flush=True)
    return rows


def lockstep(sizes: list[int], repeat: int, tmp: Path, headless_rows: list[dict[str, Any]],
             duration_large: float) -> list[dict[str, Any]]:
    rows = []
    by_n = {r["n"]: r for r in headless_rows}
    for n in sizes:
        path = mission_for(n, tmp, None if n <= 16 else duration_large)
        for shared in (False, True):
            runs = [fly_once(path, tmp / f"lockstep-{n}-{shared}-{k}", shared_port=shared)
                    for k in range(repeat if n <= 16 else 1)]
            best = max(runs, key=lambda r: r["realtime_factor"])
            best["n"] = n
            best["ports"] = "shared" if shared else "per vehicle"
            best["realtime_factor_all_runs"] = [r["realtime_factor"] for r in runs]
            h = by_n.get(n)
            best["headless_over_lockstep"] = (None if h is None
                                              else round(h["realtime_factor"] / best["realtime_factor"], 1))
            rows.append(best)
            ratio = "" if h is None else f"; headless is {best['headless_over_lockstep']}x faster"
            print(f"lockstep n={n:4d} ({best['ports']:>11})  {best['realtime_factor']:7.1f}x  wall per step: "
                  f"swarmctl {best['swarmctl_busy_ms_per_step']} ms, waiting {best['waiting_ms_per_step']} ms; CPU: "
                  f"swarmctl {best['swarmctl_ms_per_step']} ms/step, emulator {best['emulator_ms_per_step']} ms/step, "
                  f"{best['packets_per_s']:.0f} packets/s ({best['packets_per_step']}/step){ratio}", flush=True)
    return rows


def realtime_once(n: int, tmp: Path, seconds: float) -> dict[str, Any]:
    lm = load_mission(mission_for(n, tmp, seconds))
    r = run_fly(lm, tmp / f"realtime-{n}", realtime=True, dashboard=DashboardOptions(record=False), shared_port=True)
    m = r.metrics
    loop = m["loop"].get("formation", {})
    cpu = m["cpu"]
    wall = m["wall_s"]
    row = {
        "n": n, "ok": r.error is None, "formation_s": seconds, "ticks": loop.get("ticks"),
        "late_ticks": loop.get("later_than_period"), "p99_late_ms": round(1e3 * loop.get("p99_late_s", np.nan), 2),
        "max_late_ms": round(1e3 * loop.get("max_late_s", np.nan), 2),
        "swarmctl_cpu_ms_per_vehicle_s": round(1e3 * cpu["swarmctl_formation_s"] / wall / n, 3),
        "emulator_cpu_ms_per_vehicle_s": None if cpu["emulator_formation_s"] is None
        else round(1e3 * cpu["emulator_formation_s"] / wall / n, 3),
        "swarmctl_core_share": round(cpu["swarmctl_formation_s"] / wall, 3),
        "emulator_core_share": None if cpu["emulator_formation_s"] is None
        else round(cpu["emulator_formation_s"] / wall, 3),
        "packets_per_s": m["mavlink"]["formation_packets_per_s"],
    }
    row["keeps_10hz"] = bool(row["ok"] and row["late_ticks"] == 0 and row["p99_late_ms"] <= 1e3 * LATE_P99_S)
    return row


def realtime(sizes: list[int], tmp: Path, seconds: float) -> dict[str, Any]:
    rows = []
    for n in sizes:
        row = realtime_once(n, tmp, seconds)
        rows.append(row)
        print(f"realtime n={n:4d}  late ticks {row['late_ticks']}, p99 {row['p99_late_ms']} ms, max "
              f"{row['max_late_ms']} ms; CPU per vehicle: swarmctl {row['swarmctl_cpu_ms_per_vehicle_s']} ms/s, "
              f"emulator {row['emulator_cpu_ms_per_vehicle_s']} ms/s (cores: {row['swarmctl_core_share']} + "
              f"{row['emulator_core_share']}) -> {'keeps 10 Hz' if row['keeps_10hz'] else 'misses'}", flush=True)
    passing = [r["n"] for r in rows if r["keeps_10hz"]]
    return {"rows": rows, "largest_n": max(passing) if passing else None}


def dashboard(n: int, tmp: Path, repeat: int) -> dict[str, Any]:
    lm = load_mission(mission_for(n, tmp))
    run_headless(lm, tmp / "dash-warm", dashboard=DashboardOptions(record=True))
    on = min(_timed_run(lm, tmp / f"dash-on-{k}", True) for k in range(repeat))
    off = min(_timed_run(lm, tmp / f"dash-off-{k}", False) for k in range(repeat))
    row = {"n": n, "with_dashboard_s": round(on, 3), "without_s": round(off, 3), "ratio": round(on / off, 3)}
    print(f"dashboard n={n}: whole run with the recording {on:.3f} s, without {off:.3f} s ({row['ratio']}x)",
          flush=True)
    return row


def _timed_run(lm: Any, out: Path, record: bool) -> float:
    start = time.perf_counter()
    run_headless(lm, out, dashboard=DashboardOptions(record=record))
    return time.perf_counter() - start


def plot(doc: dict[str, Any], path: Path) -> None:
    """Real-time factor and CPU against n, log axes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.2))
    h, lk = doc.get("headless", []), doc.get("lockstep", [])
    if h:
        a.plot([r["n"] for r in h], [r["realtime_factor"] for r in h], "o-", label="headless (compiled loop)")
        pl = [r for r in h if r["python_loop_realtime_factor"]]
        a.plot([r["n"] for r in pl], [r["python_loop_realtime_factor"] for r in pl], "s--",
               label="headless, Python loop")
    for ports, mark in (("per vehicle", "^-"), ("shared", "v-")):
        rows = [r for r in lk if r["ports"] == ports]
        if rows:
            a.plot([r["n"] for r in rows], [r["realtime_factor"] for r in rows], mark,
                   label=f"lockstep MAVLink, {ports} port")
    a.axhline(1.0, color="grey", lw=0.8)
    a.set(xscale="log", yscale="log", xlabel="vehicles n", ylabel="real-time factor", title="speed")
    a.legend(fontsize=8)
    if h:
        b.plot([r["n"] for r in h], [r["us_per_agent_step"] for r in h], "o-", label="headless, µs per agent-step")
    sh = [r for r in lk if r["ports"] == "shared"]
    if sh:
        b.plot([r["n"] for r in sh], [1e3 * r["swarmctl_ms_per_step"] / r["n"] for r in sh], "^-",
               label="lockstep swarmctl, µs per vehicle-step")
        b.plot([r["n"] for r in sh], [1e3 * r["emulator_ms_per_step"] / r["n"] for r in sh], "v-",
               label="lockstep emulator, µs per vehicle-step")
    rt = doc.get("realtime", {}).get("rows", [])
    if rt:
        b.plot([r["n"] for r in rt], [r["swarmctl_cpu_ms_per_vehicle_s"] * 100 for r in rt], "x:",
               label="real time swarmctl, µs CPU per vehicle-step")
        b.plot([r["n"] for r in rt], [(r["emulator_cpu_ms_per_vehicle_s"] or np.nan) * 100 for r in rt], "+:",
               label="real time emulator, µs CPU per vehicle-step")
    b.set(xscale="log", yscale="log", xlabel="vehicles n", ylabel="µs", title="CPU per vehicle and step")
    b.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="+", choices=SECTIONS, default=list(SECTIONS))
    ap.add_argument("--quick", action="store_true", help="fewer repeats and sizes (a smoke run, not figures)")
    ap.add_argument("--headless-sizes", type=int, nargs="+", default=[4, 16, 64, 256])
    ap.add_argument("--lockstep-sizes", type=int, nargs="+", default=[4, 16, 64])
    # MAVLink system ids end at 254 (255 is the ground): one network holds at most 253 vehicles
    ap.add_argument("--realtime-sizes", type=int, nargs="+", default=[64, 128, 200, 250])
    ap.add_argument("--realtime-seconds", type=float, default=60.0)
    ap.add_argument("--json", type=Path, default=ROOT / "benchmarks" / "results" / "all.json")
    ap.add_argument("--plot", type=Path, default=ROOT / "docs" / "img" / "performance.png")
    args = ap.parse_args()
    repeat = 1 if args.quick else 3
    if args.quick:
        args.headless_sizes, args.lockstep_sizes, args.realtime_sizes = [4, 16], [4], [16]
        args.realtime_seconds = 10.0
    # A run of some sections keeps the others' figures from the file (each section records its machine).
    doc: dict[str, Any] = json.loads(args.json.read_text()) if args.json.exists() else {}
    machine = {
        "cpu": _cpu_name(), "cores": os.cpu_count(), "python": platform.python_version(), "numpy": np.__version__,
        "date": time.strftime("%Y-%m-%d"),
    }
    doc["machine"] = machine
    doc.setdefault("machines", {}).update({section: machine for section in args.only})
    with tempfile.TemporaryDirectory() as t:
        tmp = Path(t)
        if "headless" in args.only:
            doc["headless"] = headless(args.headless_sizes, repeat, tmp)
        if "lockstep" in args.only:
            same_run = doc["headless"] if "headless" in args.only else []  # ratios within one run only
            doc["lockstep"] = lockstep(args.lockstep_sizes, repeat, tmp, same_run, 60.0)
        if "realtime" in args.only:
            doc["realtime"] = realtime(args.realtime_sizes, tmp, args.realtime_seconds)
        if "dashboard" in args.only:
            doc["dashboard"] = dashboard(64, tmp, repeat)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(doc, indent=2) + "\n")
    plot(doc, args.plot)
    print(f"wrote {args.json} and {args.plot}")
    return 0


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.machine()


if __name__ == "__main__":
    raise SystemExit(main())
