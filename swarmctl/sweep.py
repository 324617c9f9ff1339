"""Monte Carlo sweeps: one mission over seeds and a grid of settings, on local processes (headless, or
over MAVLink against the built-in emulator).

``swarmctl sweep MISSION --seeds 100 --set controller.kp=0.5,0.9,1.5 --workers 2`` runs every
(grid point, seed) once and writes, in its directory:

* ``runs.csv``: one row per run (the settings, the seed, each error's tail mean and settle time, the
  tail's minimum separation, the wall time, ``ok`` or the error), appended and flushed as each run
  ends. A sweep started again on the same directory reads it and runs only what is missing, so an
  interrupted sweep goes on where it stopped and a finished run is never run twice.
* ``summary.csv``: per grid point, the median and the 95th percentile of every error's tail mean, and
  the median settle time of the tracking error.
* ``errors.png``: the distributions of the tail means per grid point (box plots).

Each run is ``run_headless`` of the mission with the settings applied as if written in the file, so
they go through the same validation (a bad key or value is an error naming it, before anything runs).
"""

from __future__ import annotations

import copy
import csv
import itertools
import json
import math
import os
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from .config.loader import load_mission, read_yaml
from .errors import ConfigError

ERRORS = ("tracking", "formation", "relative_localization", "target_position", "target_velocity")
"""The error series whose tail means and settle times each run reports (``metrics.json: errors``)."""


@dataclass(frozen=True)
class Setting:
    """One ``--set KEY=V1,V2,...``: a dotted mission key and the values it takes in the grid."""

    key: str
    values: tuple[Any, ...]

    @staticmethod
    def parse(text: str) -> Setting:
        """``controller.kp=0.5,0.9`` -> Setting("controller.kp", (0.5, 0.9)); each value is read as YAML
        (numbers, ``true``, ``null``, strings)."""
        key, sep, rest = text.partition("=")
        key = key.strip()
        if not sep or not key or not rest.strip():
            raise ValueError(f"--set {text!r}: expected KEY=VALUE[,VALUE...], e.g. controller.kp=0.5,0.9")
        values = tuple(yaml.safe_load(v) for v in rest.split(","))
        return Setting(key, values)


def grid(settings: Sequence[Setting]) -> list[dict[str, Any]]:
    """Every combination of the settings' values (one empty point without settings), in order."""
    return [dict(zip([s.key for s in settings], combo, strict=True))
            for combo in itertools.product(*(s.values for s in settings))]


def overrides_for(raw: dict[str, Any], point: dict[str, Any], seed: int) -> dict[str, Any]:
    """Top-level overrides for ``load_mission`` that set each dotted key of ``point`` in the mission's
    own data ``raw`` (its other keys kept) and the seed."""
    out: dict[str, Any] = {"seed": seed}
    for key, value in point.items():
        parts = key.split(".")
        top = parts[0]
        if len(parts) == 1:
            out[top] = value
            continue
        section = out.get(top, copy.deepcopy(raw.get(top, {})))
        if not isinstance(section, dict):
            raise ConfigError(f"--set {key}: {top} is not a section", key=key)
        node = section
        for part in parts[1:-1]:
            child = node.get(part)
            if child is None:
                child = node[part] = {}
            if not isinstance(child, dict):
                raise ConfigError(f"--set {key}: {part} is not a section", key=key)
            node = child
        node[parts[-1]] = value
        out[top] = section
    return out


def run_key(point: dict[str, Any], seed: int) -> str:
    """What identifies a run in ``runs.csv`` (the settings, sorted, and the seed)."""
    return json.dumps({"settings": point, "seed": seed}, sort_keys=True)


def one_run(mission: str, overrides: dict[str, Any], transport: str = "headless") -> dict[str, Any]:
    """One run (in a worker process): its row of ``runs.csv`` without the settings. ``transport``
    ``headless`` is ``swarmctl sim``; ``mavlink`` is ``swarmctl fly`` against its own built-in emulator
    (lockstep, on private loopback ports of its own, so that runs in parallel never share one)."""
    row: dict[str, Any] = {}
    try:
        lm = load_mission(mission, overrides)
        if transport == "mavlink":
            from .runtime.fly import run_fly

            r: Any = run_fly(lm, None)
            if r.error is not None:
                raise r.error
        else:
            from .runtime.sim import run_headless

            r = run_headless(lm, None)
    except Exception as exc:  # one failed run is a row, not the end of the sweep
        row["status"] = f"error: {type(exc).__name__}: {exc}".replace("\n", " ")
        return row
    m = r.metrics
    for name in ERRORS:
        e = (m.get("errors") or {}).get(name) or {}
        row[f"{name}_tail_mean"] = e.get("tail_mean")
        row[f"{name}_settle_s"] = e.get("settle_s")
    row["tail_min_separation_m"] = m.get("tail_min_separation_m")
    row["wall_s"] = m.get("wall_s")
    row["status"] = "ok"
    return row


def columns(settings: Sequence[Setting]) -> list[str]:
    """The columns of ``runs.csv``."""
    errs = [f"{n}_{k}" for n in ERRORS for k in ("tail_mean", "settle_s")]
    return ["key", *[s.key for s in settings], "seed", *errs, "tail_min_separation_m", "wall_s", "status"]


def read_runs(path: Path) -> list[dict[str, str]]:
    """The rows of an existing ``runs.csv`` (a partial last line, from a killed sweep, is dropped)."""
    if not path.is_file():
        return []
    text = path.read_text()
    if text and not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
    return list(csv.DictReader(text.splitlines()))


@dataclass
class Sweep:
    """A sweep of ``mission`` over ``seeds`` and the grid of ``settings``, written to ``out``."""

    mission: Path
    settings: tuple[Setting, ...]
    seeds: tuple[int, ...]
    out: Path
    workers: int = 1
    transport: str = "headless"
    """``headless`` (``swarmctl sim``) or ``mavlink`` (``swarmctl fly`` against the built-in emulator)."""

    def plan(self) -> list[tuple[str, dict[str, Any], int, dict[str, Any]]]:
        """(key, grid point, seed, overrides) of every run, validated (a bad setting raises ConfigError)."""
        raw = read_yaml(self.mission)
        runs = []
        for point in grid(self.settings):
            for seed in self.seeds:
                runs.append((run_key(point, seed), point, seed, overrides_for(raw, point, seed)))
        for point in grid(self.settings):  # fail before starting anything: one load per grid point
            load_mission(self.mission, overrides_for(raw, point, self.seeds[0]))
        return runs

    def run(self, progress: Callable[[int, int], None] | None = None) -> list[dict[str, str]]:
        """Run what ``runs.csv`` does not hold yet; returns every row. ``progress(done, total)``."""
        self.out.mkdir(parents=True, exist_ok=True)
        plan = self.plan()
        path = self.out / "runs.csv"
        cols = columns(self.settings)
        existing = read_runs(path)
        if existing and list(existing[0].keys()) != cols:
            raise ConfigError("holds another sweep (its columns differ); use another --out", source=str(path))
        if existing:
            text = path.read_text()
            if not text.endswith("\n"):  # a row cut by a kill: drop it, it is run again
                path.write_text(text[: text.rfind("\n") + 1])
        done = {row["key"] for row in existing}
        todo = [p for p in plan if p[0] not in done]
        with path.open("a" if existing else "w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=cols, lineterminator="\n")
            if not existing:
                writer.writeheader()
            count = len(plan) - len(todo)
            for (key, point, seed, _), row in self._results(todo):
                writer.writerow({"key": key, **point, "seed": seed, **row})
                fh.flush()
                os.fsync(fh.fileno())  # an interrupted sweep loses at most the runs in flight
                count += 1
                if progress is not None:
                    progress(count, len(plan))
        rows = read_runs(path)
        write_summary(rows, self.settings, self.out)
        return rows

    def _results(self, todo: list[tuple[str, dict[str, Any], int, dict[str, Any]]]
                 ) -> Iterator[tuple[tuple[str, dict[str, Any], int, dict[str, Any]], dict[str, Any]]]:
        if self.workers <= 1:
            for item in todo:
                yield item, one_run(str(self.mission), item[3], self.transport)
            return
        with ProcessPoolExecutor(max_workers=self.workers) as pool:
            futures: list[tuple[tuple[str, dict[str, Any], int, dict[str, Any]], Future[dict[str, Any]]]] = [
                (item, pool.submit(one_run, str(self.mission), item[3], self.transport)) for item in todo
            ]
            for item, fut in futures:
                yield item, fut.result()


def _number(text: str | None) -> float:
    try:
        return float(text) if text not in (None, "", "None") else math.nan
    except ValueError:
        return math.nan


def summarize(rows: Sequence[dict[str, str]], settings: Sequence[Setting]) -> list[dict[str, Any]]:
    """Per grid point (in the order first seen): runs, failures, median and p95 of each error's tail
    mean, the median tracking settle time (NaN runs that never settled count as not settled)."""
    keys = [s.key for s in settings]
    groups: dict[tuple[str, ...], list[dict[str, str]]] = {}
    for row in rows:
        groups.setdefault(tuple(row[k] for k in keys), []).append(row)
    out = []
    for point, group in groups.items():
        ok = [r for r in group if r["status"] == "ok"]
        line: dict[str, Any] = dict(zip(keys, point, strict=True))
        line["runs"], line["failed"] = len(group), len(group) - len(ok)
        for name in ERRORS:
            v = np.array([_number(r[f"{name}_tail_mean"]) for r in ok])
            v = v[np.isfinite(v)]
            line[f"{name}_median"] = float(np.median(v)) if v.size else math.nan
            line[f"{name}_p95"] = float(np.percentile(v, 95)) if v.size else math.nan
        settle = np.array([_number(r["tracking_settle_s"]) for r in ok])
        line["tracking_settle_median_s"] = float(np.median(settle)) if settle.size and np.isfinite(settle).all() \
            else (math.inf if settle.size else math.nan)
        out.append(line)
    return out


def write_summary(rows: Sequence[dict[str, str]], settings: Sequence[Setting], out: Path) -> list[dict[str, Any]]:
    """``summary.csv`` and ``errors.png`` of the rows; returns the summary lines."""
    lines = summarize(rows, settings)
    if not lines:
        return lines
    with (out / "summary.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(lines[0].keys()), lineterminator="\n")
        w.writeheader()
        for line in lines:
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in line.items()})
    _figure(rows, settings, out / "errors.png")
    return lines


def _figure(rows: Sequence[dict[str, str]], settings: Sequence[Setting], path: Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    keys = [s.key for s in settings]
    labels, groups = [], {}
    for row in rows:
        if row["status"] != "ok":
            continue
        point = tuple(row[k] for k in keys)
        if point not in groups:
            groups[point] = []
            labels.append(", ".join(f"{k}={v}" for k, v in zip(keys, point, strict=True)) or "mission")
        groups[point].append(row)
    fig = Figure(figsize=(4 * len(ERRORS), 4.5), dpi=100)
    FigureCanvasAgg(fig)
    for i, name in enumerate(ERRORS):
        ax = fig.add_subplot(1, len(ERRORS), i + 1)
        data = [[_number(r[f"{name}_tail_mean"]) for r in g] for g in groups.values()]
        ax.boxplot([[x for x in d if math.isfinite(x)] or [math.nan] for d in data])
        ax.set_xticks(range(1, len(labels) + 1), labels, rotation=30, ha="right", fontsize=7)
        ax.set_title(f"{name} tail mean", fontsize=9)
        ax.set_ylabel("m" if name != "target_velocity" else "m/s")
    fig.tight_layout()
    fig.savefig(path, metadata={"Software": None})


__all__ = ["ERRORS", "Setting", "Sweep", "grid", "overrides_for", "summarize", "write_summary"]
