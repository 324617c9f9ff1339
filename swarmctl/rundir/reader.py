"""Reading a run directory back, complete or cut short (``swarmctl report``, ``compare``, the tests).

A run killed mid-flight has no ``metrics.json``, and its last CSV row or event line may be cut in
the middle: :func:`load_run` drops a partial last line and recomputes the metrics from the rows
that are there, marking the run ``complete = False``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..config.loader import LoadedMission, load_mission
from ..errors import ConfigError
from ..runtime.metrics import SERIES, summarize

FloatArray = NDArray[np.float64]


def _whole_lines(path: Path) -> list[str]:
    """The complete lines of a text file (a last line without its newline was cut by a kill)."""
    text = path.read_text(encoding="utf-8", errors="replace")
    lines = text.split("\n")
    return [line for line in lines[:-1] if line]  # the piece after the last newline is partial or empty


@dataclass(frozen=True)
class RunData:
    """One run directory in memory.

    ``columns`` maps each timeseries.csv column to its (steps,) values; :meth:`vehicle` and the
    properties give the common (steps, n, 2) views, world frame, m.
    """

    path: Path
    loaded: LoadedMission
    columns: dict[str, FloatArray]
    metrics: dict[str, Any]
    events: list[dict[str, Any]]
    complete: bool
    notes: list[str] = field(default_factory=list)
    """Why the run is incomplete or a file could not be read, for the user."""

    @property
    def n(self) -> int:
        return self.loaded.mission.vehicles.count

    @property
    def steps(self) -> int:
        return int(self.columns["step"].shape[0])

    @property
    def t(self) -> FloatArray:
        """Mission time of each step, s."""
        return self.columns["t"]

    def vehicle(self, key: str) -> FloatArray:
        """Column ``v<i>_<key>`` of every vehicle, (steps, n)."""
        return np.stack([self.columns[f"v{i + 1}_{key}"] for i in range(self.n)], axis=1)

    @property
    def positions(self) -> FloatArray:
        """True vehicle positions p_i, (steps, n, 2) (NaN when nobody knew the truth)."""
        return np.stack([self.vehicle("x"), self.vehicle("y")], axis=-1)

    @property
    def target_estimates(self) -> FloatArray:
        """Each vehicle's estimate of the target position, p_i - p_hat_i0, (steps, n, 2)."""
        return np.stack([self.vehicle("target_x"), self.vehicle("target_y")], axis=-1)

    @property
    def target(self) -> FloatArray:
        """True target position p_0, (steps, 2)."""
        return np.stack([self.columns["target_true_x"], self.columns["target_true_y"]], axis=-1)

    @property
    def visible(self) -> NDArray[np.bool_]:
        """Whether vehicle i saw the target at step k, (steps, n)."""
        return self.vehicle("visible") > 0.5

    @property
    def series(self) -> dict[str, FloatArray]:
        """The five paper errors and the minimum separation, each (steps,)."""
        return {name: self.columns[f"err_{name}"] for name in (*SERIES, "min_separation")}


def load_run(run_dir: str | Path) -> RunData:
    """Read ``run_dir``; raises ConfigError (one line, naming the file) if it is not a run directory."""
    path = Path(run_dir)
    mission_file = path / "mission.yaml"
    if not mission_file.is_file():
        raise ConfigError("not a run directory (no mission.yaml)", source=str(path))
    loaded = load_mission(mission_file)
    ts = path / "timeseries.csv"
    if not ts.is_file():
        raise ConfigError("no timeseries.csv: the run wrote no steps", source=str(path))
    lines = _whole_lines(ts)
    if not lines:
        raise ConfigError("empty file", source=str(ts))
    names = lines[0].split(",")
    rows = [line.split(",") for line in lines[1:]]
    rows = [r for r in rows if len(r) == len(names)]  # a row cut by a kill
    table = np.array(rows, dtype=np.float64).reshape(len(rows), len(names))
    columns = {name: table[:, j] for j, name in enumerate(names)}
    events = []
    notes: list[str] = []
    ev_file = path / "events.jsonl"
    if ev_file.is_file():
        for line in _whole_lines(ev_file):
            try:
                events.append(json.loads(line))
            except json.JSONDecodeError:
                notes.append(f"{ev_file}: skipped a line that is not JSON")
    metrics_file = path / "metrics.json"
    complete = metrics_file.is_file()
    if complete:
        metrics = json.loads(metrics_file.read_text(encoding="utf-8"))
    else:
        m = loaded.mission
        notes.append(f"the run was cut short: no metrics.json; {table.shape[0]} of {m.steps} steps "
                     f"({table.shape[0] * m.period:.1f} s of {m.duration:g} s) recorded")
        metrics = partial_metrics(loaded, columns)
    return RunData(path=path, loaded=loaded, columns=columns, metrics=metrics, events=events,
                   complete=complete, notes=notes)


def partial_metrics(loaded: LoadedMission, columns: dict[str, FloatArray]) -> dict[str, Any]:
    """The metrics of the recorded rows of a run that did not finish (no wall time is known)."""
    m = loaded.mission
    steps = int(columns["step"].shape[0])
    series = {name: columns[f"err_{name}"] for name in (*SERIES, "min_separation")}
    known = steps > 0 and bool(np.isfinite(series["tracking"]).any())
    summary: dict[str, Any] = (
        summarize(series, tail_fraction=m.metrics.tail_fraction, settle_threshold=m.settle_threshold(),
                  period_s=m.period, lag_m=m.lag_bound())
        if known
        else {"errors": None, "min_separation_m": None, "tail_min_separation_m": None}
    )
    visible = np.stack([columns[f"v{i + 1}_visible"] for i in range(m.vehicles.count)], axis=1)
    return {
        "mission": m.name,
        "seed": m.seed,
        "vehicles": m.vehicles.count,
        "duration_s": round(steps * m.period, 9),
        "period_s": m.period,
        "complete": False,
        **summary,
        "occluded_steps": int((visible < 0.5).any(axis=1).sum()) if steps else 0,
    }
