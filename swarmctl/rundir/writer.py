"""Writing the run directory as the run goes (see :mod:`swarmctl.rundir`).

A run that is killed (even with SIGKILL) leaves a readable directory: ``mission.yaml`` is written
first, ``timeseries.csv`` and ``events.jsonl`` are appended and flushed at least every
:data:`FLUSH_S` of wall time, and ``metrics.json`` is written last, atomically, so its absence means
the run was cut short.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numpy.typing import NDArray

from ..config.loader import LoadedMission
from ..runtime.metrics import SERIES

FloatArray = NDArray[np.float64]


class OutputFailures:
    """The run's files that could not be written (a full disk, a read-only or vanished directory).

    A failed write never ends the run: it is recorded here, once per file, with ``report(path, error)``
    called the first time, and the file is left alone from then on; what it would have held stays in
    memory (the recorder, the events) and is written again, whole, when the run ends
    (:meth:`RunOutput.finish`). ``failed`` maps each file to its error; ``recovered`` lists those that
    the end's rewrite saved after all.
    """

    def __init__(self, report: Callable[[Path, OSError], None] | None = None) -> None:
        self.failed: dict[str, str] = {}
        self.recovered: list[str] = []
        self.report = report

    def __call__(self, path: Path, exc: OSError) -> None:
        key = str(path)
        if key in self.failed:
            return
        self.failed[key] = exc.strerror or str(exc)
        if self.report is not None:
            self.report(path, exc)

    def lost(self) -> dict[str, str]:
        """The files still not written (failed and not recovered)."""
        return {k: v for k, v in self.failed.items() if k not in self.recovered}

    def attempt(self, path: Path, write: Callable[[], None], *, again: bool = False) -> bool:
        """Run ``write`` (which writes ``path``), recording an OSError; False if it failed or ``path`` has
        failed before (``again``: try anyway, and count a success as recovered)."""
        key = str(path)
        if key in self.failed and not again:
            return False
        try:
            write()
        except OSError as exc:
            self(path, exc)
            return False
        if key in self.failed and key not in self.recovered:
            self.recovered.append(key)
        return True


def _atomic_write(path: Path, text: str) -> None:
    # The process id keeps writers of one file apart (the agents of a flight share their mission.yaml).
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)
    except OSError:
        tmp.unlink(missing_ok=True)  # a full disk: leave no half file behind (the old one, if any, stays)
        raise


def resolved_mission(loaded: LoadedMission, overrides: dict[str, Any]) -> dict[str, Any]:
    """The mission with every default filled in (a valid mission file), its profile and its origin."""
    doc = loaded.mission.model_dump(mode="json")
    doc["vehicles"]["profile"] = loaded.profile.name
    # The fleet's own profiles travel with the run too, by name, so that the copy finds them in vehicles/.
    for entry in doc["vehicles"].get("fleet") or ():
        if entry.get("profile") is not None:
            entry["profile"] = loaded.fleet[entry["id"] - 1].profile.name
    others = {v.profile.name: v.profile.model_dump(mode="json", exclude_none=True)
              for v in loaded.fleet if v.profile is not loaded.profile}
    return {"mission": doc, "profile": loaded.profile.model_dump(mode="json", exclude_none=True),
            "fleet_profiles": others, "source": str(loaded.path), "profile_source": str(loaded.profile_path),
            "overrides": overrides}


def write_mission(run_dir: Path, doc: dict[str, Any]) -> None:
    """``mission.yaml`` (runnable again: ``swarmctl sim RUN_DIR/mission.yaml``) and the profile it used in
    ``vehicles/<name>.yaml`` beside it, where the profile lookup finds it (after ``$SWARMCTL_VEHICLES``)."""
    header = (f"# Resolved from {doc['source']} (overrides: {json.dumps(doc['overrides'])}); vehicle profile "
              f"{doc['profile']['name']} from {doc['profile_source']}, copied to vehicles/.\n")
    vehicles = run_dir / "vehicles"
    vehicles.mkdir(exist_ok=True)
    for profile in [doc["profile"], *doc.get("fleet_profiles", {}).values()]:
        _atomic_write(vehicles / f"{profile['name']}.yaml", yaml.safe_dump(profile, sort_keys=False))
    _atomic_write(run_dir / "mission.yaml", header + yaml.safe_dump(doc["mission"], sort_keys=False))


def write_metrics(run_dir: Path, metrics: dict[str, Any]) -> None:
    _atomic_write(run_dir / "metrics.json", json.dumps(metrics, indent=2) + "\n")


PER_VEHICLE = ("x", "y", "vx", "vy", "target_x", "target_y", "target_vx", "target_vy", "theta", "ax_cmd", "ay_cmd",
               "vx_cmd", "vy_cmd", "visible", "alive")
"""The columns of vehicle i in timeseries.csv, named ``v<i>_<column>`` (i from 1)."""


def timeseries_names(n: int) -> list[str]:
    """The header of timeseries.csv for ``n`` vehicles."""
    names = ["step", "t", *(f"err_{s}" for s in (*SERIES, "min_separation"))]
    names += ["target_true_x", "target_true_y", "target_true_vx", "target_true_vy"]
    return names + [f"v{i + 1}_{key}" for i in range(n) for key in PER_VEHICLE]


def timeseries_table(a: dict[str, FloatArray], series: dict[str, FloatArray], period_s: float, k0: int = 0
                     ) -> FloatArray:
    """The (steps, columns) rows of timeseries.csv for recorded steps ``k0``, ``k0 + 1``, ...

    Per vehicle i (id from 1): true ``x, y, vx, vy`` (world frame), the target estimate
    ``target_x, target_y`` (world frame: p_i - p_hat_i0) and ``target_vx, target_vy``, the phase
    ``theta``, the commands ``ax_cmd, ay_cmd, vx_cmd, vy_cmd``, ``visible`` and ``alive`` (0 while the
    vehicle is lost: ``faults``).
    """
    steps, n = a["p"].shape[:2]
    k = np.arange(k0, k0 + steps)
    cols: list[FloatArray] = [k.astype(float), k * period_s]
    cols += [series[s] for s in (*SERIES, "min_separation")]
    cols += [a["p0"][:, 0], a["p0"][:, 1], a["v0"][:, 0], a["v0"][:, 1]]
    est_target = a["p"] - a["x_hat"][..., 0:2]
    for i in range(n):
        per = {
            "x": a["p"][:, i, 0], "y": a["p"][:, i, 1], "vx": a["v"][:, i, 0], "vy": a["v"][:, i, 1],
            "target_x": est_target[:, i, 0], "target_y": est_target[:, i, 1],
            "target_vx": a["x_hat"][:, i, 2], "target_vy": a["x_hat"][:, i, 3],
            "theta": a["theta"][:, i], "ax_cmd": a["accel"][:, i, 0], "ay_cmd": a["accel"][:, i, 1],
            "vx_cmd": a["vel_sp"][:, i, 0], "vy_cmd": a["vel_sp"][:, i, 1], "visible": a["visible"][:, i],
            "alive": a["alive"][:, i],
        }
        cols += [per[key] for key in PER_VEHICLE]
    return np.column_stack(cols)


FLUSH_S = 0.5
"""Wall seconds between two flushes of the incremental files (a kill loses at most this much)."""


PART_VALUES = 500
"""Values of timeseries.csv formatted between two pauses of :meth:`RunWriter.row_parts` (about 0.2 ms)."""


def _format_rows(table: FloatArray) -> str:
    # One format string per row: savetxt's per-value Python loop is several times slower.
    if table.shape[0] == 0:
        return ""
    fmt = ",".join(["%.9g"] * table.shape[1]) + "\n"
    return "".join(fmt % tuple(row) for row in table.tolist())


class RunWriter:
    """The files of one run directory, written as the run goes.

    Parameters
    ----------
    run_dir
        Created if needed.
    loaded, overrides
        The mission as run (``mission.yaml`` is written at once).
    wall_clock
        Unix time, s (injected): stamps each event's ``wall`` field and paces :meth:`due`.
    """

    def __init__(self, run_dir: Path, loaded: LoadedMission, overrides: dict[str, Any] | None,
                 wall_clock: Callable[[], float], failures: OutputFailures | None = None) -> None:
        self.run_dir = run_dir
        self.period_s = loaded.mission.period
        self._wall = wall_clock
        self.failures = failures or OutputFailures()
        """Where a failed write goes once the files are open (before, a failure raises: nothing has flown)."""
        run_dir.mkdir(parents=True, exist_ok=True)
        for stale in ("metrics.json", "timeseries.csv", "events.jsonl"):
            (run_dir / stale).unlink(missing_ok=True)  # a reused directory must not look complete
        write_mission(run_dir, resolved_mission(loaded, overrides or {}))
        self.names = timeseries_names(loaded.mission.vehicles.count)
        # Closed in close(); line buffering would flush every row, so flush() paces the writes instead.
        self._csv_path, self._events_path = run_dir / "timeseries.csv", run_dir / "events.jsonl"
        self._csv = open(self._csv_path, "w", encoding="utf-8")  # noqa: SIM115
        self._csv.write(",".join(self.names) + "\n")
        self._events = open(self._events_path, "w", encoding="utf-8")  # noqa: SIM115
        self.rows_written = 0
        self._flushers: list[Callable[[], None]] = []
        self._last_flush = -math.inf
        self.flush()

    def add_flusher(self, flush: Callable[[], None]) -> None:
        """Also call ``flush`` (a tlog's) on every :meth:`flush` (rerun writes dashboard.rrd on its own)."""
        self._flushers.append(flush)

    def event(self, ev: dict[str, Any]) -> None:
        """Append one event (adds its Unix ``wall`` time, s, if it has none) and write it through."""
        ev.setdefault("wall", round(self._wall(), 3))
        line = json.dumps(ev) + "\n"

        def write() -> None:
            self._events.write(line)
            self._events.flush()

        self.failures.attempt(self._events_path, write)

    def rows(self, arrays: dict[str, FloatArray], series: dict[str, FloatArray]) -> None:
        """Append the next recorded steps (arrays and series cut to those steps)."""
        for _ in self.row_parts(arrays, series):
            pass

    def row_parts(self, arrays: dict[str, FloatArray], series: dict[str, FloatArray]) -> Iterator[None]:
        """:meth:`rows` a few rows at a time (about :data:`PART_VALUES` values), pausing (yielding) after each;
        the steps are appended when it is exhausted."""
        table = timeseries_table(arrays, series, self.period_s, self.rows_written)
        per = max(1, PART_VALUES // max(1, table.shape[1]))
        for r in range(0, table.shape[0], per):
            part = table[r : r + per]
            self.failures.attempt(self._csv_path, lambda part=part: self._csv.write(_format_rows(part)))
            self.rows_written += part.shape[0]
            yield

    def due(self) -> bool:
        """True when the last flush is :data:`FLUSH_S` old."""
        return self._wall() - self._last_flush >= FLUSH_S

    def flush(self) -> None:
        """Push every file's buffer to the operating system (it survives the death of this process)."""
        self.failures.attempt(self._csv_path, self._csv.flush)
        self.failures.attempt(self._events_path, self._events.flush)
        for flush in self._flushers:
            flush()
        self._last_flush = self._wall()

    def replace_timeseries(self, arrays: dict[str, FloatArray], series: dict[str, FloatArray]) -> None:
        """Rewrite timeseries.csv whole (atomically), e.g. once the ground truth of a flight is known, or
        after a failed write (the recorder holds every step)."""
        _close_quietly(self._csv)
        table = timeseries_table(arrays, series, self.period_s)
        text = ",".join(self.names) + "\n" + _format_rows(table)
        self.failures.attempt(self._csv_path, lambda: _atomic_write(self._csv_path, text), again=True)
        self.rows_written = table.shape[0]
        self._csv = _reopen(self._csv_path, self.failures)

    def replace_events(self, events: list[dict[str, Any]]) -> None:
        """Rewrite events.jsonl whole (atomically), e.g. merged and sorted at the end of a flight, or after a
        failed write."""
        _close_quietly(self._events)
        for ev in events:
            ev.setdefault("wall", round(self._wall(), 3))
        text = "".join(json.dumps(ev) + "\n" for ev in events)
        self.failures.attempt(self._events_path, lambda: _atomic_write(self._events_path, text), again=True)
        self._events = _reopen(self._events_path, self.failures)

    def finish(self, metrics: dict[str, Any]) -> None:
        """Flush everything, then write metrics.json: the mark of a complete run (its ``outputs`` block says
        which files failed, as far as metrics.json itself can be written)."""
        self.flush()
        if self.failures.failed:
            metrics["outputs"] = {"failed": dict(self.failures.failed), "recovered": list(self.failures.recovered)}
        self.failures.attempt(self.run_dir / "metrics.json", lambda: write_metrics(self.run_dir, metrics), again=True)

    def close(self) -> None:
        _close_quietly(self._csv)
        _close_quietly(self._events)


def _close_quietly(fh: Any) -> None:
    """Close a file whose last buffered write may fail again (a full disk): that failure is already known."""
    try:
        fh.close()
    except OSError:
        pass


def _reopen(path: Path, failures: OutputFailures) -> Any:
    """``path`` opened for appending, or a sink that drops what is written when it cannot be (still full)."""
    try:
        return open(path, "a", encoding="utf-8")  # noqa: SIM115 (closed in RunWriter.close)
    except OSError as exc:
        failures(path, exc)
        return open(os.devnull, "w", encoding="utf-8")  # noqa: SIM115
