"""Monte Carlo sweeps: one mission over seeds and a grid of settings, on local processes or a Dask
cluster (headless, or over MAVLink against the built-in emulator).

``swarmctl sweep MISSION --seeds 100 --set controller.kp=0.5,0.9,1.5 --workers 2`` runs every
(grid point, seed) once and writes, in its directory:

* ``runs.csv``: one row per run (its key: the mission's version, the settings and the seed; each error's
  tail mean and settle time, the whole-run and tail minimum separations, the passes inside
  ``safety.min_separation``, the wall time, and ``ok``, ``unsafe`` or the error), appended and flushed as
  each run ends. A sweep started again on the same directory reads it and runs only what is missing, so
  an interrupted sweep goes on where it stopped and a finished run is never run twice; one whose mission
  changed since is refused (``--new-series`` runs the new version beside the old rows).
* ``summary.csv``: per grid point, the median and the 95th percentile of every error's tail mean, the
  median settle times of the tracking and formation errors, the smallest separation and the unsafe runs.
* ``errors.png``: the distributions of the tail means per grid point (box plots).
* ``runs.parquet``: the rows of ``runs.csv`` as a typed table, rewritten when the sweep ends (only when
  pyarrow is installed; rerun-sdk brings it). ``runs.csv`` stays the table a resumed sweep reads.

:class:`RunPool` is where the runs go: this process, local processes (``engine="local"``) or the workers
of a Dask distributed cluster (``engine="dask"``: an existing scheduler, or a LocalCluster on loopback),
each row handed back as its run ends. ``swarmctl tune`` evaluates its candidates through it too.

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
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from .config.loader import load_mission, read_yaml, yaml_value
from .errors import ConfigError, SwarmctlError

ERRORS = ("tracking", "formation", "relative_localization", "target_position", "target_velocity")
"""The error series whose tail means and settle times each run reports (``metrics.json: errors``)."""
ENGINES = ("local", "dask")
"""Where a sweep's runs go: local processes (``concurrent.futures``) or a Dask distributed cluster."""


class EngineError(SwarmctlError):
    """The cluster failed (unreachable scheduler, no workers, a lost worker): not the fault of a run, so
    nothing is written for the runs it lost and a sweep started again runs them."""


@dataclass(frozen=True)
class Setting:
    """One ``--set KEY=V1,V2,...``: a dotted mission key and the values it takes in the grid."""

    key: str
    values: tuple[Any, ...]

    @staticmethod
    def parse(text: str) -> Setting:
        """``controller.kp=0.5,0.9`` -> Setting("controller.kp", (0.5, 0.9)); each value is read as YAML
        (numbers, ``true``, ``null``, strings, ``[1, 4]`` lists: the commas inside brackets are the list's)."""
        key, sep, rest = text.partition("=")
        key = key.strip()
        if not sep or not key or not rest.strip():
            raise ValueError(f"--set {text!r}: expected KEY=VALUE[,VALUE...], e.g. controller.kp=0.5,0.9")
        values = []
        for part in _top_level(rest):
            try:
                values.append(yaml_value(part))
            except yaml.YAMLError:
                raise ValueError(f"--set {key}: {part!r} is not a YAML value (a list is written [1, 4])") from None
        return Setting(key, tuple(values))


def _top_level(text: str) -> list[str]:
    """``text`` split at the commas outside brackets and braces."""
    parts, depth, start = [], 0, 0
    for i, ch in enumerate(text):
        if ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            parts.append(text[start:i])
            start = i + 1
    parts.append(text[start:])
    return parts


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


def run_key(point: dict[str, Any], seed: int, mission: str) -> str:
    """What identifies a run in ``runs.csv``: the version of the mission (:func:`mission_hash`), the
    settings, sorted, and the seed."""
    return json.dumps({"mission": mission, "settings": point, "seed": seed}, sort_keys=True)


def key_mission(key: str) -> str | None:
    """The mission version a ``runs.csv`` key was run with (None: a key of an older swarmctl, without it)."""
    try:
        return json.loads(key).get("mission")
    except (ValueError, AttributeError):
        return None


def mission_hash(path: str | os.PathLike[str]) -> str:
    """12 hex digits that change with anything that changes a run of the mission at ``path``: the resolved
    mission (defaults filled in) and every vehicle's profile, the seed left out (each run sets its own)."""
    import hashlib

    lm = load_mission(path)
    doc = {"mission": lm.mission.model_dump(mode="json", exclude={"seed"}),
           "profiles": [v.profile.model_dump(mode="json") for v in lm.fleet]}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()[:12]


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
    row["min_separation_m"] = m.get("min_separation_m")
    row["tail_min_separation_m"] = m.get("tail_min_separation_m")
    row["unsafe_passes"] = m.get("unsafe_passes")
    row["wall_s"] = m.get("wall_s")
    row["status"] = "unsafe" if m.get("unsafe_passes") else "ok"
    return row


def columns(settings: Sequence[Setting]) -> list[str]:
    """The columns of ``runs.csv``."""
    errs = [f"{n}_{k}" for n in ERRORS for k in ("tail_mean", "settle_s")]
    return ["key", *[s.key for s in settings], "seed", *errs, "min_separation_m", "tail_min_separation_m",
            "unsafe_passes", "wall_s", "status"]


FINISHED = ("ok", "unsafe")
"""The statuses of a run that flew to its end (its figures count; ``unsafe``: closer than safety.min_separation)."""


def read_runs(path: Path) -> list[dict[str, str]]:
    """The rows of an existing ``runs.csv`` (a partial last line, from a killed sweep, is dropped)."""
    if not path.is_file():
        return []
    text = path.read_text()
    if text and not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
    return list(csv.DictReader(text.splitlines()))


def _can_load(mission: str) -> tuple[str, str]:
    """(swarmctl version, problem or "") of loading ``mission`` here: what a Dask worker reports before it
    is given runs (it needs swarmctl and the mission file, at the same path, as this process)."""
    from . import __version__

    try:
        load_mission(mission)
    except Exception as exc:  # any problem is reported by the client, naming the worker
        return __version__, f"{type(exc).__name__}: {exc}"
    return __version__, ""


class RunPool:
    """Where runs go, as a context manager: this process (``workers`` 1, engine ``local``), ``workers``
    local processes, or a Dask distributed cluster (engine ``dask``): the scheduler at ``scheduler``
    (``tcp://host:8786``), or without one a LocalCluster of ``workers`` processes bound to 127.0.0.1.

    The processes or the cluster start at the first :meth:`runs` (a resumed sweep with nothing left to
    run starts none) and stay up until :meth:`close`, so that ``swarmctl tune`` pays for them once.
    """

    def __init__(self, mission: str | os.PathLike[str], *, workers: int = 1, transport: str = "headless",
                 engine: str = "local", scheduler: str | None = None) -> None:
        if engine not in ENGINES:
            raise ConfigError(f"--engine: must be one of {', '.join(ENGINES)}, got {engine!r}")
        if scheduler is not None and engine != "dask":
            raise ConfigError("--scheduler needs --engine dask")
        self.mission, self.workers, self.transport = str(mission), workers, transport
        self.engine, self.scheduler = engine, scheduler
        self._local: ProcessPoolExecutor | None = None
        self._client: Any = None
        self._cluster: Any = None

    def __enter__(self) -> RunPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Stop the local processes, or leave the cluster (a LocalCluster of ours is shut down)."""
        if self._local is not None:
            self._local.shutdown(wait=True, cancel_futures=True)
            self._local = None
        if self._client is not None:
            self._client.close()
            self._client = None
        if self._cluster is not None:
            self._cluster.close()
            self._cluster = None

    def runs(self, overrides: Sequence[dict[str, Any]]) -> Iterator[tuple[int, dict[str, Any]]]:
        """Run the mission once per override set; yields (index in ``overrides``, row of :func:`one_run`)
        in the order the runs end. Raises :class:`EngineError` when the processes or the cluster fail."""
        if not overrides:
            return
        if self.engine == "dask":
            yield from self._dask(overrides)
        elif self.workers <= 1:
            for i, o in enumerate(overrides):
                yield i, one_run(self.mission, o, self.transport)
        else:
            yield from self._processes(overrides)

    def _processes(self, overrides: Sequence[dict[str, Any]]) -> Iterator[tuple[int, dict[str, Any]]]:
        if self._local is None:
            self._local = ProcessPoolExecutor(max_workers=self.workers)
        pending: dict[Future[dict[str, Any]], int] = {
            self._local.submit(one_run, self.mission, o, self.transport): i for i, o in enumerate(overrides)
        }
        try:
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in sorted(done, key=pending.__getitem__):  # same-instant ends in plan order
                    i = pending.pop(fut)
                    try:
                        row = fut.result()
                    except Exception as exc:  # BrokenProcessPool: a worker died (killed, out of memory)
                        raise EngineError(f"local engine: a worker process failed: {type(exc).__name__}: "
                                          f"{exc}") from exc
                    yield i, row
        finally:
            for fut in pending:  # stopped early (Ctrl-C, an error): drop what has not started
                fut.cancel()

    def _dask_client(self) -> Any:
        """The Dask client, started on first use: connected to ``scheduler`` or to a LocalCluster of ours."""
        if self._client is not None:
            return self._client
        try:
            from dask.distributed import Client, LocalCluster
        except ImportError as exc:
            raise EngineError(f"--engine dask needs dask[distributed]: pip install 'swarmctl[cluster]' ({exc})"
                              ) from None
        try:
            if self.scheduler is None:
                # Every server binds loopback: the scheduler, the workers and the HTTP endpoint the
                # scheduler always serves (a random port, so concurrent clusters never clash on 8787).
                self._cluster = LocalCluster(n_workers=self.workers, threads_per_worker=1, processes=True,
                                             host="127.0.0.1", dashboard_address="127.0.0.1:0")
                self._client = Client(self._cluster)
            else:
                self._client = Client(self.scheduler, timeout="20s")
                self._client.wait_for_workers(1, timeout=60)
        except (OSError, TimeoutError, RuntimeError, ValueError) as exc:
            self.close()
            where = self.scheduler or "a LocalCluster on 127.0.0.1"
            raise EngineError(f"dask engine: cannot use {where}: {type(exc).__name__}: {exc}".replace("\n", " ")
                              ) from None
        self._check_workers()
        return self._client

    def _check_workers(self) -> None:
        """Every worker must load the mission (swarmctl installed, the file at the same path) and run the
        same swarmctl as this process, or its rows would differ from a local sweep's."""
        from . import __version__

        answers = self._client.run(_can_load, self.mission)
        for worker, (version, problem) in sorted(answers.items()):
            why = problem or (f"runs swarmctl {version}, this process {__version__}" if version != __version__
                              else "")
            if why:
                self.close()
                raise EngineError(f"dask engine: worker {worker} cannot run {self.mission}: {why}".replace("\n", " "))

    def _dask(self, overrides: Sequence[dict[str, Any]]) -> Iterator[tuple[int, dict[str, Any]]]:
        from dask.distributed import as_completed

        client = self._dask_client()
        # pure=False: every submission is a run of its own, never merged with an equal one
        futures = {client.submit(one_run, self.mission, o, self.transport, pure=False): i
                   for i, o in enumerate(overrides)}
        left = set(futures)
        try:
            for fut, row in as_completed(futures, with_results=True):
                left.discard(fut)
                # Released at once: a result held on its worker would be computed again if the worker were lost.
                index = futures.pop(fut)
                fut.release()
                yield index, row
        except Exception as exc:  # KilledWorker, a lost scheduler: one_run itself never raises
            raise EngineError(f"dask engine: {type(exc).__name__}: {exc}".replace("\n", " ")) from exc
        finally:
            if left:
                client.cancel(list(left))


Job = tuple[str, dict[str, Any], int, dict[str, Any]]
"""A run of a sweep: (key, grid point, seed, overrides)."""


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
    engine: str = "local"
    """``local`` (``workers`` processes) or ``dask`` (a Dask distributed cluster; see :class:`RunPool`)."""
    scheduler: str | None = None
    """The Dask scheduler's address (engine ``dask``); None: a LocalCluster of ``workers`` on loopback."""
    new_series: bool = False
    """Resume on an ``out`` that holds runs of another version of the mission: keep them, apart (else refused)."""

    def plan(self) -> list[Job]:
        """(key, grid point, seed, overrides) of every run, validated (a bad setting raises ConfigError)."""
        raw = read_yaml(self.mission)
        version = mission_hash(self.mission)
        runs = []
        for point in grid(self.settings):
            for seed in self.seeds:
                runs.append((run_key(point, seed, version), point, seed, overrides_for(raw, point, seed)))
        for point in grid(self.settings):  # fail before starting anything: one load per grid point
            load_mission(self.mission, overrides_for(raw, point, self.seeds[0]))
        return runs

    def pool(self) -> RunPool:
        """The :class:`RunPool` of this sweep's engine (a cluster's workers need the mission at the same
        path: it is handed to them absolute)."""
        mission = self.mission.resolve() if self.engine == "dask" else self.mission
        return RunPool(mission, workers=self.workers, transport=self.transport, engine=self.engine,
                       scheduler=self.scheduler)

    def run(self, progress: Callable[[int, int], None] | None = None) -> list[dict[str, str]]:
        """Run what ``runs.csv`` does not hold yet; returns every row, in the plan's order (the file
        has them in the order the runs ended). ``progress(done, total)``."""
        pool = self.pool()  # a bad --engine or --scheduler is refused before anything is written
        self.out.mkdir(parents=True, exist_ok=True)
        plan = self.plan()
        path = self.out / "runs.csv"
        cols = columns(self.settings)
        existing = read_runs(path)
        if existing and list(existing[0].keys()) != cols:
            raise ConfigError("holds another sweep (its columns differ); use another --out", source=str(path))
        version = key_mission(plan[0][0]) if plan else None
        versions = {str(key_mission(r["key"])) for r in existing}
        others = sorted(versions - {str(version)})
        if others and str(version) not in versions and not self.new_series:  # a series of this version resumes
            raise ConfigError(f"holds runs of another version of {self.mission} (mission {', '.join(others)}; now "
                              f"{version}), which a resume would pool with this one's; --new-series runs this "
                              "version beside them, or use another --out", source=str(path))
        if existing:
            text = path.read_text()
            if not text.endswith("\n"):  # a row cut by a kill: drop it, it is run again
                path.write_text(text[: text.rfind("\n") + 1])
        done = {row["key"] for row in existing}
        todo = [p for p in plan if p[0] not in done]
        with pool, path.open("a" if existing else "w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=cols, lineterminator="\n")
            if not existing:
                writer.writeheader()
            count = len(plan) - len(todo)
            for i, row in pool.runs([job[3] for job in todo]):
                key, point, seed, _ = todo[i]
                writer.writerow({"key": key, **point, "seed": seed, **row})
                fh.flush()
                os.fsync(fh.fileno())  # an interrupted sweep loses at most the runs in flight
                count += 1
                if progress is not None:
                    progress(count, len(plan))
        order = {job[0]: i for i, job in enumerate(plan)}
        # This version's runs only: another version's rows (a --new-series) stay in runs.csv, out of the summary.
        rows = sorted((r for r in read_runs(path) if key_mission(r["key"]) == version),
                      key=lambda r: order.get(r["key"], len(order)))  # stable: runs off the plan last
        write_summary(rows, self.settings, self.out)
        write_parquet(rows, self.settings, self.out / "runs.parquet")
        return rows


def write_parquet(rows: Sequence[dict[str, str]], settings: Sequence[Setting], path: Path) -> Path | None:
    """``rows`` of ``runs.csv`` as a typed parquet table at ``path`` (numbers float64 or int64, empty
    cells null; a setting whose values are all numbers is float64, else text); None, and nothing written,
    without pyarrow. Written whole to a temporary file, then renamed: never a half table."""
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return None
    cols = columns(settings)
    text = {"key", "status"}
    data: dict[str, Any] = {}
    for col in cols:
        cells = [r.get(col, "") for r in rows]
        if col == "seed":
            data[col] = pa.array([int(c) for c in cells], pa.int64())
        elif col in text:
            data[col] = pa.array(cells, pa.string())
        else:
            values = [_cell_number(c) for c in cells]
            numeric = all(v is not None or c in ("", "None") for v, c in zip(values, cells, strict=True))
            data[col] = pa.array(values, pa.float64()) if numeric else pa.array(cells, pa.string())
    tmp = path.with_suffix(".parquet.tmp")
    pq.write_table(pa.table(data), tmp)
    tmp.replace(path)
    return path


def _cell_number(text: str | None) -> float | None:
    """A CSV cell as a number; None for an empty cell or text."""
    try:
        return float(text) if text not in (None, "", "None") else None
    except ValueError:
        return None


def _number(text: str | None) -> float:
    try:
        return float(text) if text not in (None, "", "None") else math.nan
    except ValueError:
        return math.nan


def _settle_median(values: Sequence[float]) -> float:
    """The median settle time (s) of runs; a run that never settled (NaN) counts as the longest."""
    v = np.array(values, dtype=float)
    if not v.size:
        return math.nan
    return float(np.median(np.where(np.isnan(v), math.inf, v)))


def summarize(rows: Sequence[dict[str, str]], settings: Sequence[Setting]) -> list[dict[str, Any]]:
    """Per grid point (in the order first seen): runs, failures, unsafe runs, median and p95 of each error's
    tail mean, the median settle times of the tracking and formation errors (a run that never settled counts
    as the longest) and the smallest whole-run separation."""
    keys = [s.key for s in settings]
    groups: dict[tuple[str, ...], list[dict[str, str]]] = {}
    for row in rows:
        groups.setdefault(tuple(row[k] for k in keys), []).append(row)
    out = []
    for point, group in groups.items():
        ok = [r for r in group if r["status"] in FINISHED]
        line: dict[str, Any] = dict(zip(keys, point, strict=True))
        line["runs"], line["failed"] = len(group), len(group) - len(ok)
        line["unsafe"] = sum(r["status"] == "unsafe" for r in ok)
        for name in ERRORS:
            v = np.array([_number(r[f"{name}_tail_mean"]) for r in ok])
            v = v[np.isfinite(v)]
            line[f"{name}_median"] = float(np.median(v)) if v.size else math.nan
            line[f"{name}_p95"] = float(np.percentile(v, 95)) if v.size else math.nan
        for name in ("tracking", "formation"):
            line[f"{name}_settle_median_s"] = _settle_median([_number(r[f"{name}_settle_s"]) for r in ok])
        sep = np.array([_number(r["min_separation_m"]) for r in ok])
        line["min_separation_min_m"] = float(np.nanmin(sep)) if np.isfinite(sep).any() else math.nan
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
        if row["status"] not in FINISHED:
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


__all__ = ["ENGINES", "ERRORS", "EngineError", "RunPool", "Setting", "Sweep", "grid", "one_run", "overrides_for",
           "summarize", "write_parquet", "write_summary"]
