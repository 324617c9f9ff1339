"""The separation study of docs/safety.md: the whole-run closest approach of two vehicles over seeds, for
the shipped missions and for topologies no mission ships (rings of 6 to 16, complete graphs, trees),
with the tracking and formation tails beside it.

Run: ``python benchmarks/separation.py [--seeds 20] [--transport headless|mavlink] [--workers 2]
[--only NAME ...]``. Prints one line per case and writes ``benchmarks/results/separation.json``
(``separation-mavlink.json`` over MAVLink). Not a test: it asserts nothing; the bounds are asserted in
``tests/runtime/test_separation.py``.

The unseen cases are ``missions/track.yaml`` (its collision term and gains) for n vehicles, with the
rules of docs/large-swarms.md where n asks for them: a radius that keeps neighbours on the circle
1.5 d_safe apart (at least track's 4 m), the circling speed of track.yaml (2 m/s), (n - 1) a T = 0.1,
epsilon x degree = 0.2, an RLSE memory of 1.5 rad of the turn, a camera that sees the circle, and a
take-off grid 2.5 m apart over the target's start, shifted so that no two vehicles share a bearing.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from swarmctl.config import load_mission  # noqa: E402
from swarmctl.sweep import FINISHED, RunPool  # noqa: E402

SHIPPED = ("track", "track_occlusion", "track_varying", "track_ardupilot", "lab_constant", "lab_occlusion",
           "lab_varying", "lab_crazyflie", "swarm16")
UNSEEN = {"ring6": ("ring", 6), "ring8": ("ring", 8), "ring12": ("ring", 12), "ring16": ("ring", 16),
          "complete4": ("complete", 4), "complete6": ("complete", 6), "complete8": ("complete", 8),
          "tree6": ("tree", 6), "tree10": ("tree", 10)}


def unseen_mission(kind: str, n: int, out: Path) -> Path:
    """``missions/track.yaml`` for n vehicles on graph ``kind`` (ring, complete or tree), written to ``out``."""
    doc = yaml.safe_load((ROOT / "missions" / "track.yaml").read_text())
    period, d_safe = doc["period"], doc["controller"]["collision"]["d_safe"]
    radius = max(4.0, 1.5 * d_safe / (2.0 * math.sin(math.pi / n)))
    circling = 2.0 * doc["formation"]["radius"] * math.sin(doc["formation"]["phase_step"] / 2) / period
    step = 2.0 * math.asin(circling * period / (2.0 * radius))
    side = math.ceil(math.sqrt(n))
    grid = [[2.5 * (i % side) - 1.25 * (side - 1) + 0.5, 2.5 * (i // side) - 1.25 * (side - 1) + 0.3]
            for i in range(n)]
    doc["name"] = f"{kind}{n}"
    doc["vehicles"].update(count=n, initial_positions=grid, altitude=float(max(15, math.ceil(1.25 * radius))))
    weight = doc["topology"]["weight"]
    if kind == "tree":  # a binary tree: vehicle i (from 0) hangs under (i - 1) // 2
        adj = np.zeros((n, n))
        for i in range(1, n):
            adj[i, (i - 1) // 2] = adj[(i - 1) // 2, i] = weight
        doc["topology"] = {"kind": "custom", "adjacency": adj.tolist(), "target_weight": weight}
    else:
        doc["topology"]["kind"] = kind
    doc["formation"].update(radius=round(radius, 3), phase_step=round(step, 6),
                            phase_weight=round(0.1 / ((n - 1) * period), 6))
    doc["estimator"]["rlse"]["forgetting"] = round(1.0 - step / 1.5, 6)
    doc["estimator"]["dkf"].pop("consensus_gain", None)  # the default: 0.2 / degree
    path = out / f"{kind}{n}.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    load_mission(path)  # valid before anything flies
    return path


def study(path: Path, seeds: range, transport: str, workers: int) -> dict[str, Any]:
    """The case's figures over ``seeds``: worst and median closest approach, unsafe runs, tails."""
    lm = load_mission(path)
    rows = [row for _, row in RunPool(path, workers=workers, transport=transport).runs(
        [{"seed": s} for s in seeds])]
    done = [r for r in rows if r["status"] in FINISHED]
    sep = np.array([r["min_separation_m"] for r in done], dtype=float)
    track = np.array([r["tracking_tail_mean"] for r in done], dtype=float)
    form = np.array([r["formation_tail_mean"] for r in done], dtype=float)
    return {"n": lm.mission.vehicles.count, "radius_m": lm.mission.formation.radius, "runs": len(rows),
            "failed": len(rows) - len(done), "limit_m": lm.separation_limit(),
            "unsafe": sum(r["status"] == "unsafe" for r in done),
            "min_separation_worst_m": float(sep.min()), "min_separation_median_m": float(np.median(sep)),
            "tracking_tail_median_m": float(np.median(track)), "tracking_tail_worst_m": float(track.max()),
            "formation_tail_median_m": float(np.median(form)), "formation_tail_worst_m": float(form.max())}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=20, help="seeds 0 .. N-1 (default 20)")
    ap.add_argument("--transport", choices=("headless", "mavlink"), default="headless")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--only", nargs="*", help="case names (default: all; over MAVLink the shipped missions)")
    args = ap.parse_args()
    names = args.only or (list(SHIPPED) + ([] if args.transport == "mavlink" else list(UNSEEN)))
    results: dict[str, Any] = {}
    print(f"{'case':18s}{'n':>4s}{'rho':>7s}{'limit':>7s}{'worst':>8s}{'median':>8s}{'unsafe':>8s}"
          f"{'track med':>11s}{'worst':>8s}{'form med':>10s}{'worst':>8s}{'wall':>7s}")
    with tempfile.TemporaryDirectory() as tmp:
        for name in names:
            path = ROOT / "missions" / f"{name}.yaml" if name in SHIPPED else unseen_mission(*UNSEEN[name], Path(tmp))
            t0 = time.perf_counter()
            r = results[name] = study(path, range(args.seeds), args.transport, args.workers)
            r["wall_s"] = round(time.perf_counter() - t0, 1)
            print(f"{name:18s}{r['n']:4d}{r['radius_m']:7.3g}{r['limit_m']:7.3g}{r['min_separation_worst_m']:8.3f}"
                  f"{r['min_separation_median_m']:8.3f}{r['unsafe']:5d}/{r['runs'] - r['failed']:<2d}"
                  f"{r['tracking_tail_median_m']:11.4f}{r['tracking_tail_worst_m']:8.4f}"
                  f"{r['formation_tail_median_m']:10.4f}{r['formation_tail_worst_m']:8.4f}{r['wall_s']:7.1f}",
                  flush=True)
    out = ROOT / "benchmarks" / "results" / ("separation.json" if args.transport == "headless"
                                             else "separation-mavlink.json")
    out.write_text(json.dumps({"seeds": args.seeds, "transport": args.transport, "cases": results}, indent=1) + "\n")
    print(f"written: {out.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
