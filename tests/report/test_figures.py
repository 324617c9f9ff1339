"""The paper-style figures of a run and the comparison of several: real PNGs, fixed size, not blank,
deterministic, and drawn for cut-short runs and runs without ground truth."""

from __future__ import annotations

import dataclasses
import re
import struct
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from matplotlib.colors import to_rgb
from matplotlib.image import imread

from swarmctl.report.figures import (
    ERRORS_SIZE_PX,
    LEGEND_MAX_VEHICLES,
    LOG_DECADES,
    PATHS_SIZE_PX,
    errors_figure,
    occlusion_intervals,
    paths_figure,
    render_comparison,
    render_figures,
    vehicle_colour,
)
from swarmctl.rundir import load_run

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def png_size(path: Path) -> tuple[int, int]:
    """Width, height from the IHDR chunk (always the first, right after the magic)."""
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC
    assert data[12:16] == b"IHDR"
    width, height = struct.unpack(">II", data[16:24])
    return width, height


def rgb8(path: Path) -> np.ndarray:
    """The (h, w, 3) uint8 RGB of a PNG."""
    return np.round(imread(path)[..., :3] * 255).astype(np.uint8)


def colour_count(rgb: np.ndarray) -> int:
    """Distinct colours of an (h, w, 3) uint8 image (packed to ints: np.unique over rows is slow)."""
    q = rgb.astype(np.uint32)
    return int(np.unique((q[..., 0] << 16) | (q[..., 1] << 8) | q[..., 2]).size)


def has_colour(rgb: np.ndarray, colour: str, tol: int = 5) -> bool:
    """Whether some pixel of an (h, w, 3) uint8 image is within ``tol`` levels of ``colour``."""
    want = np.round(np.array(to_rgb(colour)) * 255).astype(np.int16)
    near = np.ones(rgb.shape[:2], dtype=bool)
    for ch in range(3):  # channel by channel: int16 planes, no (h, w, 3) float temporaries
        near &= np.abs(rgb[..., ch].astype(np.int16) - want[ch]) <= tol
    return bool(near.any())


def test_figures_of_an_occluded_run(occ_run: Path, occ_figures: list[Path]) -> None:
    run = load_run(occ_run)
    paths, errors = occ_figures
    assert [paths.name, errors.name] == ["paths.png", "errors.png"]
    assert png_size(paths) == PATHS_SIZE_PX
    assert png_size(errors) == ERRORS_SIZE_PX

    img = rgb8(paths)
    assert img.shape == (PATHS_SIZE_PX[1], PATHS_SIZE_PX[0], 3)
    assert colour_count(img) > 200
    for i in range(run.n):
        assert has_colour(img, vehicle_colour(i)), f"UAV {i + 1} is not drawn"
    r, g, b = (img[..., ch].astype(np.int16) for ch in range(3))
    assert ((g > r + 25) & (g > b + 25)).sum() > 500, "no green occlusion area"

    eimg = rgb8(errors)
    assert colour_count(eimg) > 100
    assert has_colour(eimg, vehicle_colour(0))


def test_occlusion_windows_cover_the_mission_window(occ_run: Path) -> None:
    run = load_run(occ_run)
    (start, end), *_ = occlusion_intervals(run)
    # The mission hides the target from UAVs 3 and 4 from 27.3 s; the run stops at 30 s.
    assert start == pytest.approx(27.3, abs=0.11)
    assert end == pytest.approx(30.0, abs=0.11)


def test_rendering_is_deterministic(occ_run: Path, occ_figures: list[Path], tmp_path: Path) -> None:
    again = render_figures(load_run(occ_run), tmp_path / "again" / "figures")  # out_dir's parents are created too
    for a, b in zip(occ_figures, again, strict=True):
        assert a.read_bytes() == b.read_bytes(), a.name


def test_a_cut_short_run_renders(partial_run: Path, tmp_path: Path) -> None:
    run = load_run(partial_run)
    assert not run.complete
    assert any("cut short" in note for note in run.notes)
    assert 0 < run.steps < run.loaded.mission.steps
    errors = errors_figure(run)
    assert "cut short at t = " in errors.get_suptitle()
    assert "cut short at t = " in paths_figure(run).axes[0].get_title()
    out = render_figures(run, tmp_path / "figures")
    assert [png_size(p) for p in out] == [PATHS_SIZE_PX, ERRORS_SIZE_PX]


def is_truth(column: str) -> bool:
    return column.startswith(("target_true_", "err_")) or re.fullmatch(r"v\d+_(x|y|vx|vy)", column) is not None


def test_without_ground_truth_the_estimated_target_path_is_drawn(occ_run: Path) -> None:
    run = load_run(occ_run)
    # As a flight without the world's positions records it: no true positions, no errors.
    hidden = {k: np.full_like(v, np.nan) if is_truth(k) else v for k, v in run.columns.items()}
    blind = dataclasses.replace(run, columns=hidden, metrics={**run.metrics, "errors": None})
    assert not np.isfinite(blind.target).any() and not np.isfinite(blind.positions).any()
    fig = paths_figure(blind)
    fig.canvas.draw()
    assert "no ground truth" in fig.axes[0].get_title()
    assert "no ground truth" in errors_figure(blind).get_suptitle()


def test_comparison(occ_run: Path, occ_run_seed2: Path, tmp_path: Path) -> None:
    runs = [load_run(occ_run), load_run(occ_run_seed2)]
    out = render_comparison(runs, ["seed 1", "seed 2"], tmp_path / "cmp" / "compare.png")
    assert png_size(out) == ERRORS_SIZE_PX
    img = rgb8(out)
    assert has_colour(img, vehicle_colour(0)) and has_colour(img, vehicle_colour(1))
    with pytest.raises(ValueError):
        render_comparison(runs, ["only one"], tmp_path / "x.png")


def _legend_texts(fig: Any) -> list[str]:
    return [t.get_text() for ax in fig.axes if ax.get_legend() for t in ax.get_legend().get_texts()]


def test_errors_are_on_log_axes_that_show_the_tails(occ_run: Path) -> None:
    run = load_run(occ_run)
    fig = errors_figure(run)
    for ax in fig.axes:
        assert ax.get_yscale() == "log"
        low, high = ax.get_ylim()
        assert 0 < low < high and high / low <= 1.5**2 * 10**LOG_DECADES
    # The tracking tail (centimetres) lies inside the axis, decades under its metres of start transient.
    tail = run.series["tracking"][-50:]
    low, high = fig.axes[0].get_ylim()
    assert low < tail.min() and high > 10 * tail.max()


def test_the_paths_show_the_whole_run_the_start_and_the_last_turn_with_a_legend_beside(occ_run: Path) -> None:
    fig = paths_figure(load_run(occ_run))
    overview, start, end, key = fig.axes
    assert "relative to the target" in start.get_title() and start.get_title().startswith("the start")
    assert end.get_title().startswith("the last turn")
    texts = _legend_texts(fig)
    assert {"UAV 1", "UAV 4", "target", "start", "end"} <= set(texts) and texts.count("UAV 1") == 1
    # The legend has its own panel: it covers none of the paths.
    assert key.get_legend() is not None and all(ax.get_legend() is None for ax in (overview, start, end))


def test_a_large_swarm_gets_a_colour_bar_not_a_legend_of_every_uav(tmp_path: Path) -> None:
    from swarmctl.runtime.sim import run_headless
    from tests.conftest import mission

    run_headless(mission("swarm16", duration=10), tmp_path / "run")
    run = load_run(tmp_path / "run")
    assert run.n > LEGEND_MAX_VEHICLES
    fig = paths_figure(run)
    texts = _legend_texts(fig)
    assert not any(t.startswith("UAV ") and t[4:].isdigit() for t in texts) and "target" in texts
    bars = [bar for ax in fig.axes for bar in ax.child_axes if bar.get_ylabel() == "UAV id"]
    assert len(bars) == 1 and bars[0].get_ylim() == (1.0, float(run.n))
