"""Plain-text reports of run directories: one run's metrics (complete or cut short) and several runs
side by side."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from ..rundir.reader import RunData
from ..runtime.metrics import SERIES
from .text import LABELS, fly_lines, metrics_lines

MISSING = "-"


def _num(x: Any, fmt: str = ".4f") -> str:
    return MISSING if x is None else format(float(x), fmt)


def _settle(x: Any) -> str:
    return "never" if x is None else f"{float(x):.4g} s"


def _error(metrics: dict[str, Any], name: str, key: str) -> Any:
    errors = metrics.get("errors") or {}
    return (errors.get(name) or {}).get(key)


def _status(run: RunData) -> str:
    return "complete" if run.complete else f"cut short at {run.steps * run.loaded.mission.period:.1f} s"


def compare_lines(runs: list[RunData], labels: list[str]) -> list[str]:
    """A table with one row per metric (tail mean, tail max and settle time of each paper error, the
    minimum separation, the status and the duration) and one column per run, headed by ``labels``."""
    if len(runs) != len(labels):
        raise ValueError(f"{len(runs)} runs but {len(labels)} labels")
    rows: list[tuple[str, Callable[[RunData], str]]] = []
    for name in SERIES:
        # Bind name now: the lambdas run after the loop.
        rows.append((f"{LABELS[name]} tail mean", lambda r, n=name: _num(_error(r.metrics, n, "tail_mean"))))
        rows.append((f"{LABELS[name]} tail max", lambda r, n=name: _num(_error(r.metrics, n, "tail_max"))))
        rows.append((f"{LABELS[name]} settle", lambda r, n=name: _settle_cell(r, n)))
    rows += [
        ("min separation (m)", lambda r: _num(r.metrics.get("min_separation_m"), ".3f")),
        ("status", _status),
        ("duration (s)", lambda r: _num(r.metrics.get("duration_s", r.steps * r.loaded.mission.period), ".1f")),
        ("seed", lambda r: str(r.loaded.mission.seed)),
    ]
    cells = [[cell(r) for r in runs] for _, cell in rows]
    head = max(len(name) for name, _ in rows) + 2
    widths = [max(len(label), *(len(row[j]) for row in cells)) + 2 for j, label in enumerate(labels)]
    lines = [" " * head + "".join(f"{label:>{w}s}" for label, w in zip(labels, widths, strict=True))]
    for (name, _), row in zip(rows, cells, strict=True):
        lines.append(f"{name:{head}s}" + "".join(f"{c:>{w}s}" for c, w in zip(row, widths, strict=True)))
    return lines


def _settle_cell(run: RunData, name: str) -> str:
    if not run.metrics.get("errors"):
        return MISSING
    return _settle(_error(run.metrics, name, "settle_s"))


def _partial_lines(run: RunData) -> list[str]:
    """What the metrics of a cut-short (or otherwise incomplete) run hold, in metrics_lines' layout."""
    m = run.metrics
    lines = [
        f"{m.get('mission', run.loaded.mission.name)}: {m.get('vehicles', run.n)} vehicles, "
        f"{_num(m.get('duration_s'), 'g')} s recorded, seed {m.get('seed', run.loaded.mission.seed)}"
    ]
    if not m.get("errors"):
        return [*lines, "no ground truth: the errors need the world's positions"]
    lines.append(f"{'':40s}{'final':>10s}{'tail mean':>11s}{'tail max':>10s}{'settle':>10s}")
    for name in SERIES:
        lines.append(
            f"{LABELS[name]:40s}{_num(_error(m, name, 'final')):>10s}"
            f"{_num(_error(m, name, 'tail_mean')):>11s}{_num(_error(m, name, 'tail_max')):>10s}"
            f"{_settle(_error(m, name, 'settle_s')):>10s}"
        )
    lines.append(
        f"min separation {_num(m.get('min_separation_m'), '.3f')} m "
        f"(tail {_num(m.get('tail_min_separation_m'), '.3f')} m), "
        f"occluded steps {m.get('occluded_steps', MISSING)}"
    )
    return lines


def report_lines(run: RunData) -> list[str]:
    """The metrics table of one run, after the reader's notes (why it is incomplete, what was skipped).

    A complete run prints as ``swarmctl sim`` does (:func:`metrics_lines`, or :func:`fly_lines` for a
    flight); a cut-short run, or metrics.json without some keys, prints whatever is there.
    """
    notes = [f"note: {n}" for n in run.notes]
    render = fly_lines if "flight" in run.metrics else metrics_lines
    try:
        body = render(run.metrics)
    except (KeyError, TypeError):  # recomputed partial metrics lack the wall time, transport, ...
        body = _partial_lines(run)
    return notes + body
