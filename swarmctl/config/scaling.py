"""A mission for n vehicles from the rules of docs/large-swarms.md (``swarmctl new``).

:func:`scaled_mission` turns n, a graph kind, an optional radius and a vehicle profile into a mission document
(the YAML mapping ``load_mission`` reads) for ``track.yaml``'s task: one target at a constant 1 m/s, T = 0.1 s,
the paper's noise. Each value is derived from n by one rule, and :func:`rules` says which, with the number it
gave; ``benchmarks/bench_headless.py`` scales its missions with the same function.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

GRAPHS = ("circulant", "ring", "complete")
NEIGHBOUR_GAP_M = 4.71
"""m between neighbours on the circle: 1.57 d_safe of the collision term (docs/large-swarms.md: closer, a vehicle
out of order cannot pass the others to its slot)."""
MIN_RADIUS_M = 4.0
"""track.yaml's rho: the paper's four vehicles need no more."""
TARGET_SPEED = 1.0
"""m/s, the target's constant velocity (along x)."""
CIRCLING_MAX = 4.0
"""m/s: the largest circling speed v_c the rules take (v_0 + v_c <= max_speed / 2 besides)."""
GRID_M = 4.0
"""m between take-off points."""
PERIOD_S = 0.1
D_SAFE, U_SAFE, U_TRAC = 3.0, 2.0, 2.0
"""The collision term's d_safe (m) and U_safe, and U_trac (m/s^2): U_trac = U_safe, so that neither can
deadlock the other."""


@dataclass(frozen=True)
class Rule:
    """One derived value: the mission key, the value, and the rule that gave it."""

    key: str
    value: Any
    why: str


def circulant_offsets(n: int, degree_half: int, tries: int = 400) -> list[int]:
    """Offsets of a circulant graph on n vertices with ``degree_half`` offsets (degree twice that) and a small
    diameter: 1 and a search seeded by n for the rest (the diameter must stay under phase_max_age / T)."""

    def diameter(offsets: list[int]) -> int:
        dist = np.full(n, -1)
        dist[0] = 0
        frontier = [0]
        while frontier:
            nxt = []
            for v in frontier:
                for o in offsets:
                    for w in ((v + o) % n, (v - o) % n):
                        if dist[w] < 0:
                            dist[w] = dist[v] + 1
                            nxt.append(w)
            frontier = nxt
        return int(dist.max())

    best = list(range(1, degree_half + 1))
    if n // 2 - 2 < degree_half - 1:
        return best
    best_d = diameter(best)
    rng = np.random.default_rng(n)
    for _ in range(tries):
        cand = sorted({1, *rng.choice(np.arange(2, n // 2), degree_half - 1, replace=False).tolist()})
        if len(cand) == degree_half and (d := diameter(cand)) < best_d:
            best, best_d = cand, d
    return best


def rules(n: int, *, graph: str = "circulant", radius: float | None = None, max_speed: float = 10.0,
          max_accel: float = 5.0) -> list[Rule]:
    """The derived values for ``n`` vehicles of a profile with ``max_speed`` (m/s) and ``max_accel`` (m/s^2)."""
    if n < 2:
        raise ValueError("n: a formation needs at least 2 vehicles")
    if graph not in GRAPHS:
        raise ValueError(f"graph: one of {', '.join(GRAPHS)}, not {graph!r}")
    out: list[Rule] = []
    if radius is None:
        rho = max(NEIGHBOUR_GAP_M / (2.0 * math.sin(math.pi / n)), MIN_RADIUS_M)
        why = f"neighbours on the circle {NEIGHBOUR_GAP_M} m apart (2 rho sin(pi/n)), at least {MIN_RADIUS_M} m"
    else:
        rho = radius
        why = "given"
    rho = round(rho, 3)
    out.append(Rule("formation.radius", rho, why))
    # v_0 + v_c <= max_speed / 2, and the circling's centripetal rho (v_c / rho)^2 ... = v_c^2 / rho within
    # what U_trac and U_safe leave of max_accel.
    budget = max(max_accel - U_TRAC - U_SAFE, 0.1)
    v_c = min(CIRCLING_MAX, 0.5 * max_speed - TARGET_SPEED, math.sqrt(budget * rho))
    step = round(2.0 * math.asin(v_c * PERIOD_S / (2.0 * rho)), 6)
    out.append(Rule("formation.phase_step", step,
                    f"circling at v_c = {v_c:.3g} m/s: v_0 + v_c <= max_speed / 2 and v_c^2 / rho <= "
                    f"max_accel - U_trac - U_safe"))
    if graph == "circulant" and n >= 7:
        half = 2 if n <= 32 else (3 if n <= 96 else 4)
        offsets = circulant_offsets(n, half)
        out.append(Rule("topology.offsets", offsets,
                        f"circulant of degree {2 * half} with a small diameter (under phase_max_age / T)"))
    beta = round(1.0 - step / 1.5, 6)
    out.append(Rule("estimator.rlse.forgetting", beta, "memory 1 / (1 - beta) spans 1.5 rad of the turn"))
    altitude = float(math.ceil(max(1.25 * rho, 15.0)))
    out.append(Rule("vehicles.altitude", altitude, "a 90 deg camera sees 1.25 rho around (at least 15 m up)"))
    return out


def scaled_mission(n: int, *, graph: str = "circulant", radius: float | None = None, name: str | None = None,
                   profile: str = "generic_quad", max_speed: float = 10.0, max_accel: float = 5.0,
                   seed: int = 1, duration: float = 120.0) -> dict[str, Any]:
    """The mission document for ``n`` vehicles (see the module docstring); ``profile`` names the vehicle profile
    whose ``max_speed`` and ``max_accel`` are given."""
    derived = {r.key: r.value for r in rules(n, graph=graph, radius=radius, max_speed=max_speed,
                                             max_accel=max_accel)}
    side = int(math.ceil(math.sqrt(n)))
    # A grid over the target's start, shifted half a metre in x so that no two vehicles share a bearing from it.
    grid = [[GRID_M * (i % side) - 0.5 * GRID_M * (side - 1) + 0.5, GRID_M * (i // side) - 0.5 * GRID_M * (side - 1)]
            for i in range(n)]
    topology: dict[str, Any] = {"kind": "circulant" if "topology.offsets" in derived else graph,
                                "weight": 0.3333, "target_weight": 0.3333}
    if "topology.offsets" in derived:
        topology["offsets"] = derived["topology.offsets"]
    if graph == "circulant" and n < 7:
        topology["kind"] = "ring"
    return {
        "name": name or f"swarm{n}",
        "seed": seed,
        "duration": duration,
        "period": PERIOD_S,
        "vehicles": {"profile": profile, "count": n, "initial_positions": grid,
                     "altitude": derived["vehicles.altitude"]},
        "topology": topology,
        "target": {"initial_position": [0.0, 0.0], "motion": {"kind": "constant_velocity",
                                                               "velocity": [TARGET_SPEED, 0.0]}},
        "formation": {"radius": derived["formation.radius"], "phase_step": derived["formation.phase_step"],
                      "safe_distance": 2.0},
        "estimator": {"rlse": {"forgetting": derived["estimator.rlse.forgetting"], "gamma0": 1.0},
                      "dkf": {"p0": 1.0, "target_process_noise": 0.04, "vehicle_process_noise": 0.001}},
        "controller": {"kp": 0.9, "kv": 1.0, "u_max": U_TRAC, "setpoint": "acceleration",
                       "collision": {"k1": 30, "k2": D_SAFE**2, "d_safe": D_SAFE, "u_max": U_SAFE,
                                     "yield_distance": 1.0}},
        "sensors": {"odometry_noise": 0.01, "range_noise": 0.01, "target_noise": 0.01, "camera_fov_deg": 90},
        "world": {"process_noise": 0.001},
        "metrics": {"tail_fraction": 0.25},
        "safety": {"hard_separation": 1.0},
    }


def header(n: int, **kwargs: Any) -> str:
    """The comment block of a written mission: what it is and the rule behind each derived value."""
    lines = [f"# {n} vehicles enclose and track a target at a constant 1 m/s: written by swarmctl new from the",
             "# rules of docs/large-swarms.md (k_v 1, U_trac = U_safe = 2 m/s^2, d_safe 3 m, the DKF consensus and",
             "# the phase weight by their defaults: epsilon x degree = 0.2, (n - 1) a T = 0.1).", "#"]
    lines += [f"# {r.key} = {r.value}: {r.why}" for r in rules(n, **kwargs)]
    return "\n".join(lines) + "\n"


__all__ = ["GRAPHS", "Rule", "circulant_offsets", "header", "rules", "scaled_mission"]
