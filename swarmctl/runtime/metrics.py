"""The paper's error series (section VI) from the ground truth and the agents' estimates, and their
summaries for ``metrics.json``.

The recorder stores raw per-step arrays; the series are computed once, vectorised over time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..core.pattern import spread_error
from ..core.target_filter import V0, P

try:
    from ..fast.rollout import separations
except ImportError:  # numba is optional
    separations = None

FloatArray = NDArray[np.float64]

SERIES = ("tracking", "relative_localization", "target_position", "target_velocity", "formation")
"""The paper's five errors, in the order of its figures."""


def desired_min_separation(theta: FloatArray, radius_m: float) -> float:
    """Smallest distance (m) between two desired positions on the circle, for phases (n,)."""
    if theta.shape[0] < 2:
        return float("inf")
    t = np.sort(np.mod(theta, 2.0 * np.pi))
    gaps = np.diff(np.concatenate([t, t[:1] + 2.0 * np.pi]))
    return float(2.0 * radius_m * np.sin(0.5 * np.min(gaps)))


def desired_separation(theta: FloatArray, radius_m: float) -> FloatArray:
    """Smallest distance (m) between two desired positions per step, for phases (steps, n)."""
    if theta.shape[1] < 2:
        return np.full(theta.shape[0], np.inf)
    t = np.sort(np.mod(theta, 2.0 * np.pi), axis=1)
    gaps = np.diff(np.concatenate([t, t[:, :1] + 2.0 * np.pi], axis=1), axis=1)
    return 2.0 * radius_m * np.sin(0.5 * gaps.min(axis=1))


def separation_events(theta: FloatArray, radius_m: float, safe_m: float, period_s: float, *, k0: int = 0,
                      was_close: bool = False) -> list[dict[str, Any]]:
    """The monitor of desired positions: a warning each time two come closer than ``safe_m``, and an
    info event when they part again (``theta`` (steps, n), the phases the agents used at steps k0, ...;
    ``was_close``: the state before k0, for a run fed in pieces)."""
    gap = desired_separation(theta, radius_m)
    close = gap < safe_m
    events = []
    changes = np.flatnonzero(np.diff(np.concatenate([[was_close], close]).astype(np.int8)))
    for j in changes:
        on = bool(close[j])
        k = k0 + int(j)
        events.append({"t": round(float(k * period_s), 6), "step": k, "kind": "warning" if on else "info",
                       "event": "desired_positions_too_close" if on else "desired_positions_clear",
                       "distance_m": round(float(gap[j]), 4), "safe_distance_m": safe_m})
    return events


def visibility_events(visible: FloatArray, period_s: float, *, k0: int = 0,
                      before: NDArray[np.bool_] | None = None) -> list[dict[str, Any]]:
    """Each vehicle losing and regaining sight of the target (``visible`` (steps, n) at steps k0, ...;
    ``before`` (n,): the state before k0, all seeing by default), in step order."""
    seen = visible > 0.5
    prev = np.ones(seen.shape[1], dtype=bool) if before is None else before
    change = np.diff(np.concatenate([prev[None], seen]).astype(np.int8), axis=0)
    events = []
    for j, i in zip(*np.nonzero(change), strict=True):
        k = k0 + int(j)
        lost = change[j, i] < 0
        events.append({"t": round(float(k * period_s), 6), "step": k, "kind": "warning" if lost else "info",
                       "event": "target_lost" if lost else "target_seen", "vehicle": int(i) + 1})
    return events


@dataclass
class Recorder:
    """Per-step truth and estimates of a run with ``n`` vehicles and ``d`` neighbour slots."""

    steps: int
    n: int
    d: int
    count: int = 0
    arrays: dict[str, FloatArray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        s, n, d = self.steps, self.n, self.d
        shapes = {
            "p": (s, n, 2), "v": (s, n, 2), "alt": (s, n), "p0": (s, 2), "v0": (s, 2), "x_hat": (s, n, 6),
            "p_hat": (s, n, d, 2), "theta": (s, n), "accel": (s, n, 2), "vel_sp": (s, n, 2),
            "u_trac": (s, n, 2), "visible": (s, n), "wall": (s,), "alive": (s, n),
        }
        self.arrays = {k: np.zeros(shape) for k, shape in shapes.items()}

    def record(self, **values: Any) -> None:
        """Store one step; keyword names are the array names above."""
        k = self.count
        for name, value in values.items():
            self.arrays[name][k] = value
        self.count = k + 1

    def view(self) -> dict[str, FloatArray]:
        """The arrays cut to the steps recorded so far."""
        return {k: v[: self.count] for k, v in self.arrays.items()}


def error_series(a: dict[str, FloatArray], nbr: NDArray[np.int64], used: NDArray[np.bool_], radius_m: float
                 ) -> dict[str, FloatArray]:
    """The five paper errors and the minimum separation, each (steps,), in m or m/s.

    Over the vehicles in the world (``a["alive"]`` (steps, n), when a vehicle was lost): a lost one
    is not part of the formation, its centre or its separations.
    """
    p, v, p0, v0, x = a["p"], a["v"], a["p0"], a["v0"], a["x_hat"]
    alive = a.get("alive")
    some_lost = alive is not None and bool((alive < 0.5).any())
    if some_lost:
        on = alive > 0.5
        w = on / np.maximum(on.sum(axis=1, keepdims=True), 1)
        centre, centre_v = np.einsum("kn,knc->kc", w, p), np.einsum("kn,knc->kc", w, v)
        edges = used[None] & on[:, :, None] & on[:, nbr]
    else:
        centre, centre_v = p.mean(axis=1), v.mean(axis=1)
        edges = np.broadcast_to(used[None], (p.shape[0], *used.shape))

    def worst(per_vehicle: FloatArray) -> FloatArray:
        return np.where(on, per_vehicle, 0.0).max(axis=1) if some_lost else per_vehicle.max(axis=1)

    e_t = np.concatenate([centre - p0, centre_v - v0], axis=1)
    true_pij = p[:, :, None, :] - p[:, nbr, :]
    rel = np.linalg.norm(a["p_hat"] - true_pij, axis=-1)
    rel = np.where(edges, rel, 0.0).max(axis=(1, 2)) if used.any() else np.zeros(p.shape[0])
    p_i0 = p - p0[:, None, :]
    star = radius_m * np.stack([np.cos(a["theta"]), np.sin(a["theta"])], axis=-1)
    p3 = np.concatenate([p, a["alt"][..., None]], axis=-1)
    if some_lost:
        p3 = np.where(on[..., None], p3, np.nan)
    return {
        "tracking": np.linalg.norm(e_t, axis=1),
        "relative_localization": rel,
        "target_position": worst(np.linalg.norm(x[..., P] - p_i0, axis=-1)),
        "target_velocity": worst(np.linalg.norm(x[..., V0] - v0[:, None, :], axis=-1)),
        "formation": worst(np.linalg.norm(p_i0 - star, axis=-1)),
        "min_separation": min_separation(p3),
    }


def min_separation(p3: FloatArray, block: int = 256) -> FloatArray:
    """Smallest distance between two vehicles per step (m), for positions (steps, n, 3); a vehicle
    whose position is NaN is left out."""
    steps, n = p3.shape[:2]
    if n < 2:
        return np.full(steps, np.inf)
    if separations is not None:
        return separations(np.ascontiguousarray(p3, dtype=float))
    i, j = np.triu_indices(n, 1)
    out = np.empty(steps)
    for s in range(0, steps, block):  # blocks bound the (steps, pairs, 3) temporary
        d = p3[s:s + block, i] - p3[s:s + block, j]
        d2 = np.einsum("kpc,kpc->kp", d, d)
        # NaN rows (a lost vehicle) drop out; a step with no pair left has no separation (inf)
        d2 = np.where(np.isnan(d2), np.inf, d2) if np.isnan(d2).any() else d2
        out[s:s + block] = np.sqrt(d2.min(axis=1))
    return out


def closest_pair(p3: FloatArray) -> tuple[float, int, int] | None:
    """(distance m, i, j) of the two closest vehicles of one step's positions (n, 3), rows with NaN left
    out; None with fewer than two. The separation guard's check (docs/safety.md)."""
    ok = np.flatnonzero(np.isfinite(p3).all(axis=1))
    if len(ok) < 2:
        return None
    q = p3[ok]
    diff = q[:, None, :] - q[None, :, :]
    dist = np.sqrt((diff * diff).sum(axis=-1))
    np.fill_diagonal(dist, np.inf)
    a, b = np.unravel_index(int(np.argmin(dist)), dist.shape)
    return float(dist[a, b]), int(ok[a]), int(ok[b])


def _positions(a: dict[str, FloatArray], k: int) -> FloatArray:
    """Step k's vehicle positions (n, 3), m, the vehicles out of the world (lost) as NaN."""
    p3 = np.column_stack([a["p"][k], a["alt"][k]])
    alive = a.get("alive")
    if alive is not None:
        p3[alive[k] < 0.5] = np.nan
    return p3


def separation_safety(a: dict[str, FloatArray], separation: FloatArray, limit_m: float, period_s: float
                      ) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """The whole run's closest approach (its time and pair) and one ``unsafe`` event per pass of two
    vehicles inside ``limit_m`` (0: no limit), from the recorded truth ``a`` and its ``separation`` (steps,).

    A pass is a run of steps below the limit; its event is stamped where it starts and names the closest
    distance within it, when and between whom (vehicle ids from 1). docs/safety.md, "Separation".
    """
    finite = np.isfinite(separation)
    figures: dict[str, Any] = {"min_separation_t_s": None, "min_separation_vehicles": None,
                               "min_separation_limit_m": limit_m, "unsafe_passes": 0}
    if not finite.any():
        return figures, []

    def closest(k: int) -> tuple[float, list[int]]:
        found = closest_pair(_positions(a, k))  # a finite separation has its pair
        return (math.inf, []) if found is None else (found[0], [found[1] + 1, found[2] + 1])

    k_min = int(np.argmin(np.where(finite, separation, np.inf)))
    figures["min_separation_t_s"] = round(k_min * period_s, 6)
    figures["min_separation_vehicles"] = closest(k_min)[1]
    events = []
    if limit_m > 0:
        inside = np.concatenate([[0], (separation < limit_m).astype(np.int8), [0]])
        edges = np.flatnonzero(np.diff(inside))
        for start, end in zip(edges[::2].tolist(), edges[1::2].tolist(), strict=True):
            k = start + int(np.argmin(separation[start:end]))
            d, pair = closest(k)
            events.append({"t": round(start * period_s, 6), "step": start, "kind": "error", "event": "unsafe",
                           "distance_m": round(d, 4), "closest_t": round(k * period_s, 6), "vehicles": pair,
                           "duration_s": round((end - start) * period_s, 6), "limit_m": limit_m})
    figures["unsafe_passes"] = len(events)
    return figures, events


LAGGING = ("tracking", "formation")
"""The series a varying target holds away from zero (Theorem 3): their settle threshold adds its lag."""


def settle_time(series: FloatArray, threshold: float, period_s: float, hold_steps: int = 0) -> float | None:
    """Earliest time (s) after which ``series`` stays below ``threshold`` to its end; None if it never does,
    or only for the last ``hold_steps`` steps (a stretch too short to call settled: the tail window)."""
    above = np.flatnonzero(series >= threshold)
    if above.size == 0:
        return 0.0
    last = int(above[-1])
    return None if last + 1 > series.shape[0] - max(hold_steps, 1) else round((last + 1) * period_s, 6)


def summarize(series: dict[str, FloatArray], *, tail_fraction: float, settle_threshold: float,
              period_s: float, lag_m: float | None = 0.0) -> dict[str, Any]:
    """The ``errors`` block and separation figures of metrics.json.

    Each series settles below ``settle_threshold`` (m, m/s for the target velocity), the :data:`LAGGING`
    ones below it plus ``lag_m``, the target's lag (m; :meth:`Mission.lag_bound`, None: unknown, 0
    added), and must stay there for at least the tail window.
    """
    steps = series["tracking"].shape[0]
    tail_steps = max(1, int(round(tail_fraction * steps)))
    tail = slice(max(0, steps - tail_steps), steps)
    errors = {}
    for name in SERIES:
        s = series[name]
        threshold = settle_threshold + ((lag_m or 0.0) if name in LAGGING else 0.0)
        errors[name] = {
            "final": float(s[-1]),
            "tail_mean": float(s[tail].mean()),
            "tail_max": float(s[tail].max()),
            "settle_s": settle_time(s, threshold, period_s, tail_steps),
            "settle_threshold": round(threshold, 6),
        }
    sep = series["min_separation"]
    return {
        "errors": errors,
        "lag_bound_m": None if lag_m is None else round(lag_m, 6),
        "min_separation_m": float(sep.min()),
        "tail_min_separation_m": float(sep[tail].min()),
    }


def phase_groups(theta: FloatArray, tol_rad: float = 0.05) -> int:
    """How many distinct desired points the final phases (n,) give: phases closer than ``tol_rad`` (on the
    circle) count once. n for an even spread; fewer when the oscillator settled into clusters (the paper's
    literal ring, ``formation.phase_graph: topology``), where vehicles share a desired point."""
    n = theta.shape[0]
    finite = np.sort(np.mod(theta[np.isfinite(theta)], 2.0 * np.pi))
    if finite.size < 2:
        return int(finite.size)
    gaps = np.diff(np.concatenate([finite, finite[:1] + 2.0 * np.pi]))
    apart = int((gaps > tol_rad).sum())
    return max(1, apart) if finite.size == n else apart + (n - finite.size)


def final_spread_error(theta: FloatArray) -> float:
    """phase_spread_error_rad: largest deviation of the final phase gaps from 2 pi / n."""
    return spread_error(theta)
