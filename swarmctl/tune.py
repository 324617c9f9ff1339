"""Gain tuning: ``swarmctl tune MISSION`` searches the controller's gains k_p, k_v, U_trac and the
oscillator's coupling gain for the shortest settle time, over several seeds (docs/sweeps.md).

The search space is the box of :class:`Box`: k_p, U_trac and the coupling gain on log scales, and
k_v as a fraction (log scale) of the Theorem 2 interval that the mission's validation enforces for that
k_p and U_trac, so that every candidate is a valid mission. U_trac is at most what the vehicle's
``max_accel`` leaves once the controller's other terms are added: the circling acceleration u* of the
pattern and U_safe of the collision term (``core.agent``: accel = pi_U_trac(u_trac) + u* + pi_U_safe(u_safe),
then clamped to max_accel). The coupling gain is ``formation.phase_weight``, the a_ij of the oscillator's
complete phase graph: the oscillator applies K_l a_ij, so a common scale of the K_l is exactly this
weight, and the K_l themselves keep the paper's rule (re-applied as vehicles leave and join).

Each candidate is flown over the same seeds (common random numbers: the objective of a candidate is
deterministic) through :class:`swarmctl.sweep.RunPool`, i.e. ``swarmctl sim`` of the mission with the
candidate's gains. The search is scipy's differential evolution on the unit box, seeded from the
mission's seed, with a Latin hypercube first generation that holds the mission's own gains; a candidate
that breaks a constraint scores ``INFEASIBLE`` plus its relative violation, above every one that keeps
them.
"""

from __future__ import annotations

import copy
import math
import os
import shutil
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from .config.loader import LoadedMission, load_mission, load_profile, read_yaml
from .core import graph, pattern
from .errors import ConfigError, SwarmctlError
from .sweep import FINISHED, RunPool, overrides_for

OBJECTIVES = ("settle", "tail", "both")
"""``settle``: the median settle time; ``tail``: the median tracking tail mean; ``both``: their sum, each
divided by the mission's own value."""
TAIL_FLOOR_M = 0.03
"""m: a tail limit is the mission's own median tail mean, or this if larger (the issue's 0.03 m)."""
INFEASIBLE = 1e6
"""Score of a candidate that breaks a constraint (plus its relative violation): above any feasible score."""
MARGIN = 0.02
"""Relative distance kept from the ends of the Theorem 2 interval (the validation's inequalities are strict)."""
MIN_U_TRAC = 0.05
"""m/s^2: the smallest U_trac the vehicle's acceleration limit must leave room for."""
KP_RANGE = (0.2, 5.0)
"""1/s^2: k_p's search range (widened to hold the mission's own k_p)."""
PHASE_WEIGHT_RANGE = (0.05, 1.0)
"""The coupling gain's search range (widened to hold the mission's own)."""
U_LOW = 0.5
"""U_trac's range is U_LOW * limit .. limit, widened down to hold the mission's own U_trac."""
GAINS = ("controller.kp", "controller.kv", "controller.u_max", "formation.phase_weight")
"""The mission keys tuned, in the order of a candidate's vector."""


@dataclass(frozen=True)
class Gains:
    """One candidate: k_p (1/s^2), k_v (1/s), U_trac (m/s^2) and the coupling gain a_ij of the oscillator."""

    kp: float
    kv: float
    u_max: float
    phase_weight: float

    def rounded(self) -> Gains:
        """Four significant digits: what is flown is what the tuned file says."""
        return Gains(*(float(f"{v:.4g}") for v in self.values()))

    def values(self) -> tuple[float, float, float, float]:
        return (self.kp, self.kv, self.u_max, self.phase_weight)

    def point(self) -> dict[str, float]:
        """The dotted mission keys and values (as ``swarmctl sweep --set`` takes them)."""
        return dict(zip(GAINS, self.values(), strict=True))


@dataclass(frozen=True)
class Box:
    """The search space: ``kp``, ``u_max`` and ``phase_weight`` ranges (log scales) and, for each k_p and
    U_trac, k_v in the Theorem 2 interval k_p T < k_v < min(4 / (lambda_n T U_trac), 2 / (lambda_n T) + k_p T / 2)
    (the second bound: the unsaturated error dynamics stay stable), shrunk by ``MARGIN``.

    ``lambda_n``: the largest eigenvalue of L_f; ``period_s``: T; ``u_limit``: the largest U_trac the
    vehicle's max_accel allows (m/s^2); ``tune_coupling``: False when the phase graph is the sensing
    graph (its weights are topology.weight, which the controller uses too: not a gain of its own).
    """

    kp: tuple[float, float]
    u_max: tuple[float, float]
    phase_weight: tuple[float, float]
    lambda_n: float
    period_s: float
    u_limit: float
    tune_coupling: bool = True

    def kv_range(self, kp: float, u_max: float) -> tuple[float, float]:
        """(low, high) of k_v for these k_p and U_trac, 1/s."""
        chk = graph.theorem2(kp, 0.0, self.period_s, u_max, np.array([self.lambda_n]))
        return chk.kv_low * (1.0 + MARGIN), min(chk.kv_high, chk.kv_exact_high) * (1.0 - MARGIN)

    def gains(self, x: Sequence[float]) -> Gains:
        """The candidate of a point x (4,) of the unit box, rounded (:meth:`Gains.rounded`)."""
        kp = _log_between(self.kp, x[0])
        u = _log_between(self.u_max, x[2])
        w = _log_between(self.phase_weight, x[3]) if self.tune_coupling else self.phase_weight[0]
        g = Gains(float(f"{kp:.4g}"), 0.0, float(f"{u:.4g}"), float(f"{w:.4g}"))
        kv = _log_between(self.kv_range(g.kp, g.u_max), x[1])
        return Gains(g.kp, kv, g.u_max, g.phase_weight).rounded()

    def unit(self, g: Gains) -> np.ndarray | None:
        """The point of the unit box (4,) of ``g``; None when ``g`` lies outside the box (by more than the
        rounding of :meth:`gains` moves a point at its edges)."""
        x = np.array([_log_fraction(self.kp, g.kp), _log_fraction(self.kv_range(g.kp, g.u_max), g.kv),
                      _log_fraction(self.u_max, g.u_max),
                      _log_fraction(self.phase_weight, g.phase_weight) if self.tune_coupling else 0.0])
        tol = 1e-3
        return np.clip(x, 0.0, 1.0) if bool(np.all((x >= -tol) & (x <= 1.0 + tol))) else None

    def contains(self, g: Gains) -> bool:
        """Whether ``g`` is in the box (k_v inside its interval, U_trac within the acceleration limit)."""
        return self.unit(g) is not None


def _log_between(bounds: tuple[float, float], x: float) -> float:
    lo, hi = bounds
    return float(lo * (hi / lo) ** float(np.clip(x, 0.0, 1.0)))


def _log_fraction(bounds: tuple[float, float], v: float) -> float:
    lo, hi = bounds
    if hi <= lo:
        return 0.0 if math.isclose(v, lo, rel_tol=1e-3) else -1.0
    return float(np.log(v / lo) / np.log(hi / lo)) if v > 0 else -1.0


def circling_accel(lm: LoadedMission) -> float:
    """|u*| (m/s^2): the pattern's feed-forward acceleration, rho (2 sin(delta theta / 2) / T)^2."""
    f = lm.mission.formation
    _, _, u = pattern.desired(np.zeros(1), radius_m=f.radius, phase_step_rad=f.phase_step, period_s=lm.mission.period)
    return float(np.hypot(*u[0]))


def baseline_gains(lm: LoadedMission) -> Gains:
    """The mission's own gains (its coupling gain: formation.phase_weight or its default, Mission.phase_weight)."""
    c, m = lm.mission.controller, lm.mission
    return Gains(c.kp, c.kv, c.u_max, m.phase_weight())


def search_box(lm: LoadedMission, max_accel: float, *, source: str | None = None) -> Box:
    """The box for ``lm`` on a vehicle of acceleration limit ``max_accel`` (m/s^2). Raises ConfigError
    (naming ``source``, default the profile file, and max_accel) when that leaves no room for U_trac."""
    m = lm.mission
    u_safe = m.controller.collision.u_max if m.controller.collision is not None else 0.0
    u_star = circling_accel(lm)
    limit = max_accel - u_star - u_safe
    if limit < MIN_U_TRAC:
        raise ConfigError(f"{max_accel:g} m/s^2 leaves no room for U_trac: the controller adds the circling "
                          f"acceleration {u_star:.3g} m/s^2" + (f" and U_safe {u_safe:g} m/s^2" if u_safe else "")
                          + f", and U_trac needs at least {MIN_U_TRAC:g}",
                          source=source or str(lm.profile_path), key="max_accel")
    base = baseline_gains(lm)
    lam = float(np.max(graph.eigenvalues_f(m.adjacency(), m.target_weights())))
    coupling = m.formation.phase_graph == "complete"
    kp = (min(KP_RANGE[0], base.kp), max(KP_RANGE[1], base.kp))
    u = (min(U_LOW * limit, base.u_max), limit)
    w = (min(PHASE_WEIGHT_RANGE[0], base.phase_weight), max(PHASE_WEIGHT_RANGE[1], base.phase_weight)) \
        if coupling else (base.phase_weight, base.phase_weight)
    box = Box(kp, u, w, lam, m.period, limit, coupling)
    while True:  # a long period (or a large lambda_n) narrows the interval: keep it a real one at the top
        lo, hi = box.kv_range(box.kp[1], box.u_max[1])
        if hi > 2.0 * lo or box.kp[1] <= 2.0 * box.kp[0]:
            break
        box = Box((box.kp[0], 0.5 * box.kp[1]), u, w, lam, m.period, limit, coupling)
    return box


@dataclass
class Evaluation:
    """A candidate flown over the seeds: per-seed figures (arrays (seeds,)), from ``runs.csv``-like rows."""

    gains: Gains
    rows: list[dict[str, Any]]
    duration_s: float

    def _col(self, name: str) -> np.ndarray:
        return np.array([_float(r.get(name)) for r in self.rows])

    @property
    def failed(self) -> int:
        return sum(r.get("status") not in FINISHED for r in self.rows)

    @property
    def settle(self) -> np.ndarray:
        """s per seed: the later of the tracking and formation settle times (never settled: the duration)."""
        t = np.nan_to_num(self._col("tracking_settle_s"), nan=self.duration_s)
        f = np.nan_to_num(self._col("formation_settle_s"), nan=self.duration_s)
        return np.maximum(t, f)

    def median(self, name: str) -> float:
        """Median over the seeds of a column (``settle`` for :attr:`settle`); NaN when a run failed."""
        v = self.settle if name == "settle" else self._col(name)
        return float(np.median(v)) if v.size and np.isfinite(v).all() else math.nan

    def worst(self, name: str) -> float:
        """Largest value over the seeds (smallest for a separation)."""
        v = self.settle if name == "settle" else self._col(name)
        if not v.size or not np.isfinite(v).all():
            return math.nan
        return float(v.min() if "separation" in name else v.max())


def _float(v: Any) -> float:
    try:
        return float(v) if v not in (None, "", "None") else math.nan
    except (TypeError, ValueError):
        return math.nan


@dataclass(frozen=True)
class Limits:
    """The constraints of every candidate, from the mission's own gains (``baseline``):

    median tail means no worse than the baseline's (tracking and formation, at least ``TAIL_FLOOR_M``),
    the median closest approach of two vehicles over the run no closer than the baseline's (or than the
    mission's safe distance, if that is closer), and for the ``tail`` objective the median settle time no
    longer than the baseline's.
    """

    tracking_tail_m: float
    formation_tail_m: float
    min_separation_m: float
    settle_s: float | None = None

    @staticmethod
    def of(baseline: Evaluation, objective: str, safe_distance_m: float) -> Limits:
        return Limits(
            tracking_tail_m=max(baseline.median("tracking_tail_mean"), TAIL_FLOOR_M),
            formation_tail_m=max(baseline.median("formation_tail_mean"), TAIL_FLOOR_M),
            min_separation_m=min(baseline.median("min_separation_m"), safe_distance_m),
            settle_s=baseline.median("settle") if objective == "tail" else None,
        )

    def violations(self, ev: Evaluation) -> dict[str, float]:
        """Each broken constraint and by how much, relative to its limit (empty: feasible)."""
        out: dict[str, float] = {}
        if ev.failed:
            out["failed runs"] = float(ev.failed)
            return out
        upper = {"tracking_tail_mean": self.tracking_tail_m, "formation_tail_mean": self.formation_tail_m}
        if self.settle_s is not None:
            upper["settle"] = self.settle_s
        for name, limit in upper.items():
            v = ev.median(name)
            if not v <= limit:
                out[name] = (v - limit) / limit if math.isfinite(v) else 1.0
        sep = ev.median("min_separation_m")
        if not sep >= self.min_separation_m:
            out["min_separation_m"] = (self.min_separation_m - sep) / max(self.min_separation_m, 1e-9) \
                if math.isfinite(sep) else 1.0
        return out


def score(ev: Evaluation, baseline: Evaluation, objective: str, limits: Limits) -> float:
    """What the search minimises (see ``OBJECTIVES``); ``INFEASIBLE`` + the violations when one is broken."""
    broken = limits.violations(ev)
    if broken:
        return INFEASIBLE + sum(broken.values())
    if objective == "settle":
        return ev.median("settle")
    if objective == "tail":
        return ev.median("tracking_tail_mean")
    return (ev.median("settle") / max(baseline.median("settle"), 1e-9)
            + ev.median("tracking_tail_mean") / max(baseline.median("tracking_tail_mean"), 1e-12))


@dataclass
class Candidate:
    """An evaluated candidate and its score."""

    evaluation: Evaluation
    score: float
    violations: dict[str, float]


@dataclass
class TuneResult:
    """What ``tune`` found: the mission's own gains and the best candidate over the search seeds, every
    candidate in the order evaluated, and (``validate`` > 0) both again over held-out seeds."""

    objective: str
    box: Box
    limits: Limits
    seeds: tuple[int, ...]
    baseline: Evaluation
    best: Candidate
    candidates: list[Candidate]
    max_accel: float
    validation_seeds: tuple[int, ...] = ()
    validation: tuple[Evaluation, Evaluation] | None = None
    improved: bool = field(init=False)

    def __post_init__(self) -> None:
        self.improved = self.best.evaluation.gains != self.baseline.gains


def population_size(budget: int) -> tuple[int, int]:
    """(population, generations) of differential evolution for ``budget`` candidates: a population of
    max(5, min(12, budget // 5)) (scipy needs at least 5) for budget // population generations."""
    if budget < 5:
        raise ConfigError(f"--budget: must be at least 5 (one population of differential evolution), got {budget}")
    pop = max(5, min(12, budget // 5))
    return pop, budget // pop


class _Evaluator:
    """Flies candidates over the seeds through one :class:`RunPool`, with a cache of the candidates
    already flown (a rounded candidate the search proposes again costs nothing)."""

    def __init__(self, pool: RunPool, raw: dict[str, Any], seeds: Sequence[int], duration_s: float,
                 extra: dict[str, Any]) -> None:
        self.pool, self.raw, self.seeds, self.duration_s, self.extra = pool, raw, tuple(seeds), duration_s, extra
        self.cache: dict[tuple[tuple[int, ...], Gains], Evaluation] = {}

    def __call__(self, candidates: Sequence[Gains], seeds: Sequence[int] | None = None) -> list[Evaluation]:
        seeds = tuple(self.seeds if seeds is None else seeds)
        new = list(dict.fromkeys(g for g in candidates if (seeds, g) not in self.cache))
        jobs = [(g, s) for g in new for s in seeds]
        rows: dict[Gains, list[dict[str, Any]]] = {g: [{}] * len(seeds) for g in new}
        overrides = [overrides_for(self.raw, {**g.point(), **self.extra}, s) for g, s in jobs]
        for i, row in self.pool.runs(overrides):
            g, s = jobs[i]
            rows[g][seeds.index(s)] = row
        for g in new:
            self.cache[(seeds, g)] = Evaluation(g, rows[g], self.duration_s)
        return [self.cache[(seeds, g)] for g in candidates]


def _latin_hypercube(n: int, d: int, rng: np.random.Generator) -> np.ndarray:
    """n points (n, d) of the unit box, one in each of the n slices of every axis (a Latin hypercube)."""
    strata = np.stack([rng.permutation(n) for _ in range(d)], axis=1)
    return (strata + rng.random((n, d))) / n


def tune(mission: str | os.PathLike[str], *, objective: str = "settle", budget: int = 60, seeds: int = 5,
         workers: int = 1, max_accel: float | None = None, validate: int = 0, seed: int | None = None,
         profile_out: Path | None = None, progress: Callable[[int, int, Candidate], None] | None = None,
         engine: str = "local", scheduler: str | None = None) -> TuneResult:
    """Search the gains of ``mission`` (see the module's text); ``budget`` candidates over ``seeds`` seeds
    (the mission's seed and those after it) on ``workers`` local processes, or on a Dask cluster
    (``engine="dask"``: the scheduler at ``scheduler``, else a LocalCluster of ``workers``; its workers need the
    mission, and with ``max_accel`` the temporary profile, at the same absolute paths: :class:`RunPool`).

    ``max_accel`` (m/s^2): tune for the mission's vehicle profile with this acceleration limit (every
    run flies a copy of the profile with it, written to ``profile_out`` when given). ``validate``: fly the
    mission's gains and the best candidate again over that many held-out seeds (those after the search's).
    ``seed``: the search's random seed (default: the mission's). ``progress(done, budget, candidate)``.
    Raises ConfigError for bad input, SwarmctlError when the mission's own gains fail to fly.
    """
    if objective not in OBJECTIVES:
        raise ConfigError(f"--objective: must be one of {', '.join(OBJECTIVES)}, got {objective!r}")
    pop, generations = population_size(budget)
    path = Path(mission)
    lm = load_mission(path)
    raw = read_yaml(path)
    base = baseline_gains(lm)
    accel = lm.profile.max_accel if max_accel is None else max_accel
    box = search_box(lm, accel, source="--max-accel" if max_accel is not None else None)
    m = lm.mission
    run_seeds = tuple(range(m.seed, m.seed + seeds))
    with tempfile.TemporaryDirectory(prefix="swarmctl-tune-") as tmp:
        extra: dict[str, Any] = {}
        if max_accel is not None:
            prof = Path(tmp) / "profile.yaml"
            write_profile(lm, max_accel, prof)
            extra["vehicles.profile"] = str(prof)
        # One load of the mission's own gains as a candidate: a bad key fails here, before any run.
        load_mission(path, overrides_for(raw, {**base.point(), **extra}, m.seed))
        where = path.resolve() if engine == "dask" else path
        with RunPool(where, workers=workers, engine=engine, scheduler=scheduler) as pool:
            evaluate = _Evaluator(pool, raw, run_seeds, m.duration, extra)
            baseline = evaluate([base])[0]
            if baseline.failed:
                why = next(r["status"] for r in baseline.rows if r.get("status") not in FINISHED)
                raise SwarmctlError(f"{path}: the mission's own gains fail to fly: {why}")
            limits = Limits.of(baseline, objective, m.safe_distance())
            candidates: list[Candidate] = []

            def judge(ev: Evaluation) -> Candidate:
                return Candidate(ev, score(ev, baseline, objective, limits), limits.violations(ev))

            best = judge(baseline)

            def population_scores(x: np.ndarray) -> np.ndarray:
                nonlocal best
                gains = [box.gains(x[:, j]) for j in range(x.shape[1])]
                out = []
                for ev in evaluate(gains):
                    c = judge(ev)
                    candidates.append(c)
                    if c.score < best.score:
                        best = c
                    if progress is not None:
                        progress(len(candidates), pop * generations, c)
                    out.append(c.score)
                return np.array(out)

            rng = np.random.default_rng(m.seed if seed is None else seed)
            init = _latin_hypercube(pop, 4, rng)
            x0 = box.unit(base)
            _differential_evolution(population_scores, init, generations - 1, rng, x0)
            validation = None
            held_out = tuple(range(m.seed + seeds, m.seed + seeds + validate))
            if validate > 0:
                before, after = evaluate([base, best.evaluation.gains], held_out)
                validation = (before, after)
        if profile_out is not None and max_accel is not None:
            shutil.copyfile(Path(tmp) / "profile.yaml", profile_out)
    return TuneResult(objective, box, limits, run_seeds, baseline, best, candidates, accel, held_out, validation)


def _differential_evolution(f: Callable[[np.ndarray], np.ndarray], init: np.ndarray, maxiter: int,
                            rng: np.random.Generator, x0: np.ndarray | None) -> None:
    """scipy's differential evolution of ``f`` (a population (4, S) -> scores (S,)) on the unit box from
    the population ``init`` (S, 4), ``x0`` replacing its first member; no polishing (the score is piecewise
    constant: settle times come in steps of T) and no early stop on a flat population's tolerance."""
    import inspect

    from scipy.optimize import differential_evolution

    # scipy >= 1.15 names the generator rng (seed still works); hand it over by the name this scipy has
    key = "rng" if "rng" in inspect.signature(differential_evolution).parameters else "seed"
    differential_evolution(f, [(0.0, 1.0)] * init.shape[1], init=init, maxiter=maxiter, polish=False, tol=0.0,
                           atol=0.0, updating="deferred", vectorized=True, x0=x0, **{key: rng})


# --- the tuned mission file ---------------------------------------------------------------------------------


def _scalar(value: Any) -> str:
    """``value`` as a YAML scalar that reads back as itself (pyyaml's own spelling: 1.0e-05, not 1e-05)."""
    return yaml.safe_dump(value, default_flow_style=True).removesuffix("...\n").strip()


def _set_key(lines: list[str], parts: Sequence[str], value: str) -> list[str] | None:
    """``lines`` with the key ``parts`` (top-level, or section.key of a block section) set to the scalar
    text ``value``, its comment kept; a missing key (or section) is added. None when the file's layout
    is not one this edits (a flow-style section: ``controller: {kp: 0.9}``)."""
    import re

    if len(parts) == 1:
        start, end, indent = 0, len(lines), ""
    elif len(parts) == 2:
        head = [i for i, line in enumerate(lines) if re.match(rf"{re.escape(parts[0])}:\s*(#.*)?$", line.rstrip("\n"))]
        if not head:
            if any(line.startswith(f"{parts[0]}:") for line in lines):
                return None
            tail = [] if not lines or lines[-1].endswith("\n") else ["\n"]
            return [*lines, *tail, f"{parts[0]}:\n", f"  {parts[1]}: {value}\n"]
        start = head[0] + 1
        end = start
        while end < len(lines) and (not lines[end].strip() or lines[end].lstrip().startswith("#")
                                    or lines[end][0] in " \t"):
            end += 1
        body = [line for line in lines[start:end] if line.strip() and not line.lstrip().startswith("#")]
        if not body:
            return [*lines[:start], f"  {parts[1]}: {value}\n", *lines[start:]]
        indent = body[0][: len(body[0]) - len(body[0].lstrip())]
    else:
        return None
    key = re.compile(rf"({re.escape(indent)}{re.escape(parts[-1])}:[ \t]*)([^#\n]*?)([ \t]+#.*)?(\n?)$")
    for i in range(start, end):
        hit = key.match(lines[i])
        if hit is not None and (indent or not lines[i][:1].isspace()):
            old, comment = hit.group(2), hit.group(3) or ""
            if comment:  # keep the comment's column where the new value leaves room
                gap = len(comment) - len(comment.lstrip())
                comment = " " * max(1, len(old) + gap - len(value)) + comment.lstrip()
            lines = list(lines)
            lines[i] = f"{hit.group(1)}{value}{comment}{hit.group(4) or chr(10)}"
            return lines
    last = max((i for i in range(start, end) if lines[i].strip() and not lines[i].lstrip().startswith("#")),
               default=end - 1)
    return [*lines[: last + 1], f"{indent}{parts[-1]}: {value}\n", *lines[last + 1:]]


def _apply(data: dict[str, Any], changes: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(data)
    for dotted, value in changes.items():
        node = out
        *parents, leaf = dotted.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return out


def edited_yaml(text: str, changes: dict[str, Any], header: str = "") -> str:
    """``text`` (a YAML mapping) with each dotted key of ``changes`` set, comments and layout kept; when
    the layout defeats the line edit, the whole document re-dumped (comments then lost). ``header``
    comment lines go first."""
    want = _apply(yaml.safe_load(text), changes)
    if text and not text.endswith("\n"):
        text += "\n"  # a key added after the last line must start a line of its own
    lines: list[str] | None = text.splitlines(keepends=True)
    for dotted, value in changes.items():
        lines = _set_key(lines, dotted.split("."), _scalar(value)) if lines is not None else None
    out = "".join(lines) if lines is not None else None
    if out is None or yaml.safe_load(out) != want:
        out = yaml.safe_dump(want, sort_keys=False)
    return header + out


def write_profile(lm: LoadedMission, max_accel: float, path: Path) -> Path:
    """The mission's vehicle profile with ``max_accel`` (m/s^2) at ``path``, checked by loading it."""
    text = lm.profile_path.read_text(encoding="utf-8")
    header = f"# {lm.profile.name} with max_accel {max_accel:g} m/s^2 (swarmctl tune --max-accel)\n"
    path.write_text(edited_yaml(text, {"max_accel": float(max_accel)}, header), encoding="utf-8")
    load_profile(path)
    return path


def tuned_changes(result: TuneResult, lm: LoadedMission, out: Path, profile: Path | None) -> dict[str, Any]:
    """The keys the tuned file changes: the gains (the coupling gain only if tuned and new), and the
    vehicle profile when it is ``profile`` or would not be found from ``out``'s directory."""
    g = result.best.evaluation.gains
    changes: dict[str, Any] = {"controller.kp": g.kp, "controller.kv": g.kv, "controller.u_max": g.u_max}
    if result.box.tune_coupling and (lm.mission.formation.phase_weight is not None
                                     or g.phase_weight != result.baseline.gains.phase_weight):
        changes["formation.phase_weight"] = g.phase_weight
    here = out.resolve().parent
    if profile is not None:
        changes["vehicles.profile"] = os.path.relpath(profile.resolve(), here)
    else:
        from .config.loader import resolve_profile

        try:
            same = resolve_profile(lm.mission.vehicles.profile, here / out.name).resolve() == lm.profile_path.resolve()
        except ConfigError:
            same = False
        if not same:
            changes["vehicles.profile"] = os.path.relpath(lm.profile_path.resolve(), here)
    return changes


def write_tuned(result: TuneResult, mission: Path, out: Path, profile: Path | None = None) -> Path:
    """The mission file's content with the tuned keys replaced, at ``out``; checked by loading it."""
    lm = load_mission(mission)
    b, a = result.baseline, result.best.evaluation
    header = (f"# Tuned by swarmctl tune from {mission.name} (objective {result.objective}, seeds "
              f"{result.seeds[0]}..{result.seeds[-1]}, max_accel {result.max_accel:g} m/s^2): median settle "
              f"{b.median('settle'):.4g} s -> {a.median('settle'):.4g} s, tracking tail "
              f"{b.median('tracking_tail_mean'):.3g} m -> {a.median('tracking_tail_mean'):.3g} m.\n")
    text = mission.read_text(encoding="utf-8")
    out.write_text(edited_yaml(text, tuned_changes(result, lm, out, profile), header), encoding="utf-8")
    load_mission(out)
    return out


# --- the report ---------------------------------------------------------------------------------------------

ROWS = (
    ("k_p (1/s^2)", "gain", "kp"),
    ("k_v (1/s)", "gain", "kv"),
    ("U_trac (m/s^2)", "gain", "u_max"),
    ("coupling a_ij (phase_weight)", "gain", "phase_weight"),
    ("settle, median (s)", "median", "settle"),
    ("settle, worst (s)", "worst", "settle"),
    ("tracking settle, median (s)", "median", "tracking_settle_s"),
    ("formation settle, median (s)", "median", "formation_settle_s"),
    ("tracking tail mean, median (m)", "median", "tracking_tail_mean"),
    ("tracking tail mean, worst (m)", "worst", "tracking_tail_mean"),
    ("formation tail mean, median (m)", "median", "formation_tail_mean"),
    ("formation tail mean, worst (m)", "worst", "formation_tail_mean"),
    ("closest approach, median (m)", "median", "min_separation_m"),
    ("closest approach, worst (m)", "worst", "min_separation_m"),
)


def table_lines(before: Evaluation, after: Evaluation, title: str) -> list[str]:
    """The before/after table of two evaluations."""
    lines = [title, f"  {'':32} {'before':>10} {'after':>10}"]
    for label, kind, name in ROWS:
        if kind == "gain":
            b, a = getattr(before.gains, name), getattr(after.gains, name)
        else:
            b, a = (getattr(e, kind)(name) for e in (before, after))
        lines.append(f"  {label:32} {b:>10.4g} {a:>10.4g}")
    return lines


def report_lines(result: TuneResult) -> list[str]:
    """What ``swarmctl tune`` prints: the constraints, the search's table and the held-out seeds' table."""
    lim = result.limits
    s = result.seeds
    lines = [f"constraints: tracking tail median <= {lim.tracking_tail_m:.3g} m, formation tail median <= "
             f"{lim.formation_tail_m:.3g} m, median closest approach >= {lim.min_separation_m:.3g} m"
             + (f", median settle <= {lim.settle_s:.4g} s" if lim.settle_s is not None else "")]
    if not result.box.tune_coupling:
        lines.append("the coupling gain is not tuned: the phase graph is the sensing graph (formation.phase_graph: "
                     "topology), whose weights the controller uses too")
    lines += table_lines(result.baseline, result.best.evaluation,
                         f"{len(result.candidates)} candidates over seeds {s[0]}..{s[-1]} ({len(s)} seeds):")
    if result.validation is not None:
        v = result.validation_seeds
        lines += table_lines(*result.validation, f"held-out seeds {v[0]}..{v[-1]} ({len(v)} seeds):")
    return lines


__all__ = ["GAINS", "OBJECTIVES", "Box", "Evaluation", "Gains", "Limits", "TuneResult", "edited_yaml",
           "report_lines", "search_box", "tune", "write_profile", "write_tuned"]
