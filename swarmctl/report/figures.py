"""Paper-style figures of a run (section VI of the paper): the paths and the five errors over time.

Figures are built on :class:`matplotlib.figure.Figure` with an explicit Agg canvas, never through
pyplot, so rendering changes no global matplotlib state and needs no display. The PNGs carry no
software/version metadata, so the same :class:`RunData` always gives byte-identical files.

Sizes (at :data:`DPI` = 100): ``paths.png`` 1200 x 1000 px, ``errors.png`` and the comparison
1600 x 1000 px (width x height).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, PathPatch
from matplotlib.path import Path as MplPath
from numpy.typing import NDArray

from ..dashboard.blueprint import PALETTE as VEHICLE_PALETTE
from ..rundir.reader import RunData
from ..runtime.metrics import SERIES

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

DPI = 100
PATHS_SIZE_PX = (1200, 1000)
"""Width, height of ``paths.png``."""
ERRORS_SIZE_PX = (1600, 1000)
"""Width, height of ``errors.png`` and of the comparison figure."""

SYMBOLS = {
    "tracking": r"$\|\mathbf{e}_t\|$ (m)",
    "relative_localization": r"$\max\,\|\tilde{\mathbf{p}}_{ij}\|$ (m)",
    "target_position": r"$\max\,\|\tilde{\mathbf{p}}_{i0}\|$ (m)",
    "target_velocity": r"$\max\,\|\tilde{\mathbf{v}}_{0}\|$ (m/s)",
    "formation": r"$\max\,\|\mathbf{e}_{pi}\|$ (m)",
}
"""The y label of each paper error (matplotlib mathtext, no LaTeX needed)."""

PALETTE = tuple("#{:02x}{:02x}{:02x}".format(*rgb) for rgb in VEHICLE_PALETTE.tolist())
"""The dashboard's vehicle colours: a vehicle looks the same in both."""
OCCLUSION_GREEN = "#2ca02c"
TARGET_COLOUR = "#000000"
CENTRE_COLOUR = "#7f7f7f"
OBSTACLE_COLOUR = "#a0a0a0"


def vehicle_colour(i: int) -> str:
    """The colour of vehicle index ``i`` (from 0) in every figure, and of run ``i`` in a comparison."""
    return PALETTE[i % len(PALETTE)]


def _new_figure(size_px: tuple[int, int], **margins: float) -> Figure:
    # Fixed margins rather than constrained layout: the size never changes, and layout would double the time.
    fig = Figure(figsize=(size_px[0] / DPI, size_px[1] / DPI), dpi=DPI)
    fig.subplots_adjust(**({"left": 0.07, "right": 0.98, "top": 0.95, "bottom": 0.06, "hspace": 0.1} | margins))
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: Path) -> Path:
    # No "Software" chunk: it names the matplotlib version, and the bytes must not depend on it.
    fig.savefig(path, format="png", dpi=DPI, metadata={"Software": None})
    return path


def _nanmean(x: FloatArray, axis: int) -> FloatArray:
    """Mean over ``axis`` ignoring NaN, NaN where all are NaN (np.nanmean warns there)."""
    ok = np.isfinite(x)
    count = ok.sum(axis=axis)
    total = np.where(ok, x, 0.0).sum(axis=axis)
    return np.divide(total, count, out=np.full(total.shape, np.nan), where=count > 0)


def _runs(mask: BoolArray) -> list[tuple[int, int]]:
    """The maximal stretches [k0, k1] (inclusive) where ``mask`` (steps,) is True."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1
    return [(int(a), int(b)) for a, b in zip(starts, ends, strict=True)]


def _cut_short(run: RunData) -> str:
    return f"cut short at t = {run.steps * run.loaded.mission.period:.1f} s"


def occluded_steps(run: RunData) -> BoolArray:
    """(steps,) True where some vehicle could not see the target or a mission occlusion window is open."""
    t = run.t
    mask = ~run.visible.all(axis=1)
    for occ in run.loaded.mission.world.occlusions:
        mask |= (t >= occ.start) & (t < occ.end)
    return mask


def occlusion_intervals(run: RunData) -> list[tuple[float, float]]:
    """The merged time intervals (s) of :func:`occluded_steps`; a step k covers [t_k, t_k + T)."""
    period = run.loaded.mission.period
    return [(float(run.t[a]), float(run.t[b] + period)) for a, b in _runs(occluded_steps(run))]


# --- paths.png --------------------------------------------------------------------------------------


MAX_DISCS = 400
"""Most discs in one occlusion area (a long window is subsampled; consecutive discs still overlap)."""


def _occlusion_area(ax: Axes, path: FloatArray, radius: float, label: str | None) -> None:
    """Fill, in green, the union of the discs of ``radius`` (m) centred on ``path`` (k, 2): the area
    the formation circle swept while the target was hidden.

    One compound path: Agg fills it with the non-zero rule, so overlapping discs are not darker
    (every circle is drawn counter-clockwise).
    """
    path = path[np.isfinite(path).all(axis=1)]
    if path.shape[0] == 0:
        return
    path = path[:: -(-path.shape[0] // MAX_DISCS)]
    discs = MplPath.make_compound_path(*(MplPath.circle(tuple(c), radius) for c in path))
    ax.add_patch(PathPatch(discs, facecolor=OCCLUSION_GREEN, alpha=0.25, edgecolor="none", zorder=0.5, label=label))


LEGEND_MAX_VEHICLES = 12
"""Up to this many vehicles each gets a legend entry in its palette colour; more are coloured by id along a colour
bar (viridis), since the palette repeats every 8 and a legend of 64 entries covers the picture."""
START_MIN_S, START_MAX_S = 10.0, 60.0
"""The start panel shows the first max(10 s, formation settle + 5 s) of the run, at most 60 s."""


def _colours(n: int) -> list[Any]:
    """Per vehicle index: the palette colour (n <= LEGEND_MAX_VEHICLES) or its viridis colour by id."""
    if n <= LEGEND_MAX_VEHICLES:
        return [vehicle_colour(i) for i in range(n)]
    from matplotlib import colormaps

    cmap = colormaps["viridis"]
    return [cmap(i / max(n - 1, 1)) for i in range(n)]


def _window(run: RunData, which: str) -> slice:
    """The steps of the start panel (the transient) or of the end panel (the last revolution of the pattern)."""
    m, steps = run.loaded.mission, run.steps
    period = m.period
    if which == "start":
        settle = _settle(run.metrics, "formation")
        span = START_MIN_S if settle is None else min(max(START_MIN_S, settle + 5.0), START_MAX_S)
        return slice(0, max(2, min(steps, int(round(span / period)) + 1)))
    turn = 2.0 * np.pi / max(abs(m.formation.phase_step), 1e-9) * period
    return slice(max(0, steps - max(2, int(round(turn / period)))), steps)


def _draw_world(ax: Axes, run: RunData, window: slice, colours: Sequence[Any], *, relative: bool) -> None:
    """The UAV paths (with their blind stretches), the formation centre, the target and the desired circle at the
    window's last target point, over the steps of ``window``, m: in the world frame with the occlusion areas and
    obstacles, or (``relative``) relative to the target, where the formation's circle stands still."""
    m = run.loaded.mission
    truth = bool(np.isfinite(run.target).any())
    target = (run.target if truth else _nanmean(run.target_estimates, axis=1))[window]
    pos = run.positions[window]
    lw = 1.5 if relative else 0.9
    if relative:
        pos = pos - target[:, None, :]
        target = np.zeros_like(target)
    else:
        for a, b in _runs(occluded_steps(run)[window]):
            _occlusion_area(ax, target[a : b + 1], m.formation.radius, "occlusion")
        for ob in m.world.obstacles:
            ax.add_patch(Circle(tuple(ob.center), ob.radius, facecolor=OBSTACLE_COLOUR, edgecolor="#505050",
                                zorder=1, label="obstacle"))
    if np.isfinite(pos).any():
        vis = run.visible[window]
        ms = 7 if relative and run.n <= LEGEND_MAX_VEHICLES else 3
        for i in range(run.n):
            p = pos[:, i]
            ax.plot(p[:, 0], p[:, 1], color=colours[i], lw=lw, label=f"UAV {i + 1}", zorder=3)
            blind = np.where((~vis[:, i])[:, None], p, np.nan)
            if np.isfinite(blind).any():
                ax.plot(blind[:, 0], blind[:, 1], color=OCCLUSION_GREEN, lw=3 * lw + 2, alpha=0.6,
                        solid_capstyle="round", zorder=2, label="UAV cannot see the target")
            if window.start == 0:
                ax.plot(*p[0], marker="o", color=colours[i], ms=ms, zorder=4, linestyle="none")
            if window.stop == run.steps:
                ax.plot(*p[-1], marker="s", color=colours[i], ms=ms, zorder=4, linestyle="none")
        centre = _nanmean(pos, axis=1)
        ax.plot(centre[:, 0], centre[:, 1], color=CENTRE_COLOUR, lw=lw, ls="--", label="formation centre", zorder=3)
    ax.plot(target[:, 0], target[:, 1], color=TARGET_COLOUR, lw=lw + 0.5,
            label="target" if truth else "target (estimated)", zorder=3)
    finite = np.flatnonzero(np.isfinite(target).all(axis=1))
    if finite.size:
        first, last = target[finite[0]], target[finite[-1]]
        if window.start == 0:
            ax.plot(*first, marker="o", color=TARGET_COLOUR, ms=8, zorder=4, linestyle="none")
        if window.stop == run.steps:
            ax.plot(*last, marker="s", color=TARGET_COLOUR, ms=8, zorder=4, linestyle="none")
        ax.add_patch(Circle(tuple(last), m.formation.radius, fill=False, edgecolor=TARGET_COLOUR, ls=":", lw=1.2,
                            zorder=2, label=rf"desired circle, $\rho$ = {m.formation.radius:g} m"))
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.set_xlabel("x − x₀ (m)" if relative else "x (m)")
    ax.set_ylabel("y − y₀ (m)" if relative else "y (m)")


def _legend(ax: Axes, sources: Sequence[Axes], colours: Sequence[Any], n: int) -> None:
    """The legend of every panel in ``ax`` (axis off): one entry per label, the vehicles first (or a colour bar
    of their ids for large swarms), then the world, then the start and end markers."""
    ax.axis("off")
    seen: dict[str, Any] = {}
    for src in sources:
        for handle, name in zip(*src.get_legend_handles_labels(), strict=True):
            seen.setdefault(name, handle)
    uavs = [f"UAV {i + 1}" for i in range(n)]
    rank = {"obstacle": 3, "occlusion": 2, "UAV cannot see the target": 2}
    world = sorted((k for k in seen if k not in uavs), key=lambda k: rank.get(k, 1 if k.startswith("desired") else 0))
    names = ([k for k in uavs if k in seen] if n <= LEGEND_MAX_VEHICLES else []) + world
    handles = [seen[k] for k in names]
    handles += [Line2D([], [], marker="o", color="k", ls="none", label="start"),
                Line2D([], [], marker="s", color="k", ls="none", label="end")]
    ax.legend(handles=handles, labels=names + ["start", "end"], loc="upper left", fontsize=8, frameon=False)
    if n > LEGEND_MAX_VEHICLES:
        from matplotlib import colormaps
        from matplotlib.cm import ScalarMappable
        from matplotlib.colors import Normalize

        bar = ax.inset_axes((0.1, 0.02, 0.12, 0.45))
        ax.figure.colorbar(ScalarMappable(Normalize(1, n), colormaps["viridis"]), cax=bar, label="UAV id")


def paths_figure(run: RunData) -> Figure:
    """The paths figure (1200 x 1000 px), world frame, m: see :func:`render_figures`."""
    fig = _new_figure(PATHS_SIZE_PX)
    m = run.loaded.mission
    colours = _colours(run.n)
    truth = bool(np.isfinite(run.target).any())
    has_pos = bool(np.isfinite(run.positions).any())
    # The whole run as a strip as tall as its paths are wide (most runs go far in one direction), then the
    # start's transient and the last revolution large enough to read, and the legend beside them.
    pts = np.concatenate([run.positions.reshape(-1, 2), run.target.reshape(-1, 2)])
    pts = pts[np.isfinite(pts).all(axis=1)]
    span = np.ptp(pts, axis=0) + 2.0 * m.formation.radius if pts.size else np.array([1.0, 1.0])
    width_px = 0.90 * PATHS_SIZE_PX[0]
    height = float(np.clip(span[1] / span[0] * width_px, 170.0, 430.0)) / PATHS_SIZE_PX[1]
    overview = fig.add_axes((0.08, 0.94 - height, 0.90, height))
    start = fig.add_axes((0.08, 0.06, 0.34, 0.80 - height))
    end = fig.add_axes((0.47, 0.06, 0.30, 0.80 - height))
    key = fig.add_axes((0.79, 0.06, 0.20, 0.80 - height))
    _draw_world(overview, run, slice(0, run.steps), colours, relative=False)
    w_start, w_end = _window(run, "start"), _window(run, "end")
    _draw_world(start, run, w_start, colours, relative=True)
    _draw_world(end, run, w_end, colours, relative=True)
    t = run.t
    if run.steps:
        start.set_title(f"the start, relative to the target: t = 0 to {t[w_start.stop - 1]:.0f} s", fontsize=10)
        end.set_title(f"the last turn, relative to the target: t = {t[w_end.start]:.0f} to {t[-1]:.0f} s",
                      fontsize=10)
    _legend(key, (overview, start, end), colours, run.n)
    title = f"{m.name}: paths of the target and the UAVs"
    unknown = [what for what, known in (("the target path is the UAVs' mean estimate", truth),
                                        ("the UAVs' true paths are unknown", has_pos)) if not known]
    if unknown:
        title += f"\n(no ground truth: {'; '.join(unknown)})"
    if not run.complete:
        title += f" ({_cut_short(run)})"
    overview.set_title(title)
    return fig


# --- errors.png -------------------------------------------------------------------------------------


def _shade(ax: Axes, intervals: Sequence[tuple[float, float]], label: str | None) -> None:
    for j, (a, b) in enumerate(intervals):
        ax.axvspan(
            a, b, facecolor=OCCLUSION_GREEN, alpha=0.2, edgecolor="none", zorder=0, label=label if j == 0 else None
        )


def _settle(metrics: dict[str, Any], name: str) -> float | None:
    errors = metrics.get("errors")
    if not errors or name not in errors:
        return None
    s = errors[name].get("settle_s")
    return None if s is None else float(s)


LOG_DECADES = 5
"""Decades below the largest error the log axes show: the millimetre tails under metres of start transient."""


def _positive(x: FloatArray) -> FloatArray:
    """``x`` with its zeros (a noise-free run's exact estimates) as NaN: a log axis has no place for them."""
    return np.where(x > 0, x, np.nan)


def _log_axis(ax: Axes, *series: FloatArray) -> None:
    """A log y axis from the smallest positive value (at most LOG_DECADES below the largest) to the largest."""
    ax.set_yscale("log")
    values = np.concatenate([np.ravel(np.asarray(x, dtype=float)) for x in series])
    values = values[np.isfinite(values) & (values > 0)]
    if values.size:
        top = float(values.max())
        ax.set_ylim(max(float(values.min()), top * 10.0**-LOG_DECADES) / 1.5, top * 1.5)
    ax.grid(True, which="major", alpha=0.3)
    ax.grid(True, which="minor", alpha=0.1)


def _threshold(metrics: dict[str, Any], name: str, default: float) -> float:
    """The series' settle threshold of metrics.json (with a varying target's lag), else ``default``."""
    errors = metrics.get("errors") or {}
    value = errors.get(name, {}).get("settle_threshold")
    return default if value is None else float(value)


def errors_figure(run: RunData) -> Figure:
    """The five paper errors over mission time, s (1600 x 1000 px): see :func:`render_figures`."""
    fig = _new_figure(ERRORS_SIZE_PX)
    m = run.loaded.mission
    axes = fig.subplots(len(SERIES), 1, sharex=True)
    intervals = occlusion_intervals(run)
    series = run.series
    for k, (ax, name) in enumerate(zip(axes, SERIES, strict=True)):
        _shade(ax, intervals, "occlusion" if k == 0 else None)
        ax.plot(run.t, _positive(series[name]), color=vehicle_colour(0), lw=1.2)
        threshold = _threshold(run.metrics, name, m.settle_threshold())
        ax.axhline(threshold, color="k", ls=":", lw=1, label=f"settle threshold {threshold:.3g}")
        s = _settle(run.metrics, name)
        if s is not None:
            ax.axvline(s, color=vehicle_colour(2), ls="--", lw=1.2, label=f"settled at {s:.1f} s")
        elif run.metrics.get("errors"):
            ax.plot([], [], ls="none", label="never settles")
        ax.set_ylabel(SYMBOLS[name])
        _log_axis(ax, series[name], threshold)
        ax.legend(loc="upper right", fontsize=8)
    if run.steps:
        axes[-1].set_xlim(float(run.t[0]), float(run.t[-1]))
    axes[-1].set_xlabel("t (s)")
    title = f"{m.name}: tracking and estimation errors"
    if not run.metrics.get("errors"):
        title += " (no ground truth: the errors are unknown)"
    if not run.complete:
        title += f" ({_cut_short(run)})"
    fig.suptitle(title)
    return fig


def render_figures(run: RunData, out_dir: Path) -> list[Path]:
    """Write ``paths.png`` (1200 x 1000 px) and ``errors.png`` (1600 x 1000 px) of ``run`` into
    ``out_dir`` (created if needed); returns their paths in that order.

    Paths are in the world frame (m), times are mission time (s). Occlusions are green: the area
    the formation circle (radius rho) swept while some UAV could not see the target, and the
    windows in the error plots.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    return [_save(paths_figure(run), out_dir / "paths.png"), _save(errors_figure(run), out_dir / "errors.png")]


def render_comparison(runs: list[RunData], labels: list[str], out_path: Path) -> Path:
    """Overlay the five errors of several ``runs`` (one colour each, legend ``labels``) in five
    stacked subplots sharing the time axis, s; writes ``out_path`` (1600 x 1000 px) and returns it."""
    if len(runs) != len(labels):
        raise ValueError(f"{len(runs)} runs but {len(labels)} labels")
    if not runs:
        raise ValueError("no runs to compare")
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    fig = _new_figure(ERRORS_SIZE_PX)
    axes = fig.subplots(len(SERIES), 1, sharex=True)
    t_end = max((float(r.t[-1]) for r in runs if r.steps), default=None)
    for ax, name in zip(axes, SERIES, strict=True):
        for j, (run, label) in enumerate(zip(runs, labels, strict=True)):
            c = vehicle_colour(j)
            legend = label if run.complete else f"{label} ({_cut_short(run)})"
            ax.plot(run.t, _positive(run.series[name]), color=c, lw=1.2, label=legend)
            s = _settle(run.metrics, name)
            if s is not None:
                ax.axvline(s, color=c, ls="--", lw=1)
        for thr in sorted({_threshold(r.metrics, name, r.loaded.mission.settle_threshold()) for r in runs}):
            ax.axhline(thr, color="k", ls=":", lw=1)
        ax.set_ylabel(SYMBOLS[name])
        _log_axis(ax, *(r.series[name] for r in runs))
    handles, names = axes[0].get_legend_handles_labels()
    handles += [
        Line2D([], [], color="k", ls="--", label="settle time"),
        Line2D([], [], color="k", ls=":", label="settle threshold"),
    ]
    axes[0].legend(handles=handles, loc="upper right", fontsize=8)
    if t_end is not None:
        axes[-1].set_xlim(0.0, t_end)
    axes[-1].set_xlabel("t (s)")
    fig.suptitle("errors: " + ", ".join(labels))
    return _save(fig, out_path)


__all__ = [
    "DPI",
    "ERRORS_SIZE_PX",
    "PATHS_SIZE_PX",
    "SYMBOLS",
    "errors_figure",
    "occluded_steps",
    "occlusion_intervals",
    "paths_figure",
    "render_comparison",
    "render_figures",
    "vehicle_colour",
]
