"""The run directory: ``mission.yaml`` (resolved), ``metrics.json``, ``timeseries.csv``, ``events.jsonl``."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numpy.typing import NDArray

from ..config.loader import LoadedMission
from .metrics import SERIES

FloatArray = NDArray[np.float64]


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def resolved_mission(loaded: LoadedMission, overrides: dict[str, Any]) -> dict[str, Any]:
    """The mission with every default filled in (a valid mission file), its profile and its origin."""
    doc = loaded.mission.model_dump(mode="json")
    doc["vehicles"]["profile"] = loaded.profile.name
    return {"mission": doc, "profile": loaded.profile.model_dump(mode="json", exclude_none=True),
            "source": str(loaded.path), "profile_source": str(loaded.profile_path), "overrides": overrides}


def write_mission(run_dir: Path, doc: dict[str, Any]) -> None:
    """``mission.yaml`` (runnable again: ``swarmctl sim RUN_DIR/mission.yaml``) and the profile it used in
    ``vehicles/<name>.yaml`` beside it, where the profile lookup finds it (after ``$SWARMCTL_VEHICLES``)."""
    header = (f"# Resolved from {doc['source']} (overrides: {json.dumps(doc['overrides'])}); vehicle profile "
              f"{doc['profile']['name']} from {doc['profile_source']}, copied to vehicles/.\n")
    vehicles = run_dir / "vehicles"
    vehicles.mkdir(exist_ok=True)
    _atomic_write(vehicles / f"{doc['profile']['name']}.yaml", yaml.safe_dump(doc["profile"], sort_keys=False))
    _atomic_write(run_dir / "mission.yaml", header + yaml.safe_dump(doc["mission"], sort_keys=False))


def write_metrics(run_dir: Path, metrics: dict[str, Any]) -> None:
    _atomic_write(run_dir / "metrics.json", json.dumps(metrics, indent=2) + "\n")


def write_events(run_dir: Path, events: list[dict[str, Any]]) -> None:
    with open(run_dir / "events.jsonl", "w", encoding="utf-8") as fh:
        for ev in events:
            fh.write(json.dumps(ev) + "\n")


def timeseries_table(a: dict[str, FloatArray], series: dict[str, FloatArray], period_s: float
                     ) -> tuple[list[str], FloatArray]:
    """Column names and a (steps, columns) table of every vehicle's true and estimated states.

    Per vehicle i (id from 1): true ``x, y, vx, vy`` (world frame), the target estimate
    ``target_x, target_y`` (world frame: p_i - p_hat_i0) and ``target_vx, target_vy``, the phase
    ``theta``, the commands ``ax_cmd, ay_cmd, vx_cmd, vy_cmd`` and ``visible``.
    """
    steps, n = a["p"].shape[:2]
    cols: list[FloatArray] = [np.arange(steps, dtype=float), np.arange(steps) * period_s]
    names = ["step", "t"]
    for s in (*SERIES, "min_separation"):
        names.append(f"err_{s}")
        cols.append(series[s])
    names += ["target_true_x", "target_true_y", "target_true_vx", "target_true_vy"]
    cols += [a["p0"][:, 0], a["p0"][:, 1], a["v0"][:, 0], a["v0"][:, 1]]
    est_target = a["p"] - a["x_hat"][..., 0:2]
    for i in range(n):
        per = {
            "x": a["p"][:, i, 0], "y": a["p"][:, i, 1], "vx": a["v"][:, i, 0], "vy": a["v"][:, i, 1],
            "target_x": est_target[:, i, 0], "target_y": est_target[:, i, 1],
            "target_vx": a["x_hat"][:, i, 2], "target_vy": a["x_hat"][:, i, 3],
            "theta": a["theta"][:, i], "ax_cmd": a["accel"][:, i, 0], "ay_cmd": a["accel"][:, i, 1],
            "vx_cmd": a["vel_sp"][:, i, 0], "vy_cmd": a["vel_sp"][:, i, 1], "visible": a["visible"][:, i],
        }
        for key, col in per.items():
            names.append(f"v{i + 1}_{key}")
            cols.append(col)
    return names, np.column_stack(cols)


def write_timeseries(run_dir: Path, names: list[str], table: FloatArray) -> None:
    np.savetxt(run_dir / "timeseries.csv", table, delimiter=",", header=",".join(names), comments="",
               fmt="%.9g")
