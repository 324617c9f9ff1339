"""The recorded dashboard of a real run, read back with rerun's own reader."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pytest
from rerun.chunk import RrdReader

from swarmctl.dashboard.blueprint import vehicle_colors
from swarmctl.dashboard.recording import TRAIL_EVERY
from swarmctl.rundir import load_run
from swarmctl.runtime.sim import run_headless
from tests.conftest import mission

DURATION = 20.0


def read_rrd(path: Path) -> dict[str, pa.Table]:
    """Entity path (``#static`` for static data) -> its rows, concatenated over chunks, by step."""
    parts: dict[str, list[pa.Table]] = defaultdict(list)
    for chunk in RrdReader(path).stream():
        key = chunk.entity_path + ("#static" if chunk.is_static else "")
        parts[key].append(pa.Table.from_batches([chunk.to_record_batch()]))
    out = {}
    for key, tables in parts.items():
        table = pa.concat_tables(tables, promote_options="permissive")
        out[key] = table.sort_by("step") if "step" in table.column_names else table
    return out


@pytest.fixture(scope="module")
def occlusion_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    run_dir = tmp_path_factory.mktemp("dash") / "run"
    # The occlusion window (27.3 s to 34.2 s) must fall inside the run: blocked lines of sight get drawn.
    run_headless(mission("track_occlusion", duration=40.0), run_dir)
    return run_dir


def test_entities_and_rows_per_timeline(occlusion_run: Path) -> None:
    data = read_rrd(occlusion_run / "dashboard.rrd")
    steps = 400
    per_step = [
        "/world/vehicles", "/world/target/true", "/world/target/estimates", "/world/formation/circle",
        "/world/formation/desired", "/world/scale", "/world/axes", "/world/setpoints", "/world/links", "/world/blocked",
        "/errors/tracking", "/errors/relative_localization", "/errors/target_position", "/errors/target_velocity",
        "/errors/formation", "/errors/min_separation", "/vehicles/relative_localization",
        "/vehicles/control_effort", "/vehicles/saturation",
    ]
    for entity in per_step:
        table = data[entity]
        assert table.num_rows == steps, entity
        assert np.array_equal(table["step"].to_numpy(), np.arange(steps)), entity
        # sim_time is a duration timeline: k T in nanoseconds
        assert table["sim_time"].type == pa.duration("ns"), entity
        assert np.array_equal(table["sim_time"].cast(pa.int64()).to_numpy(), np.arange(steps) * 100_000_000)
    trails = data["/world/trails"]
    assert np.array_equal(trails["step"].to_numpy(), np.arange(0, steps, TRAIL_EVERY))
    assert "wall" not in data["/world/vehicles"].column_names  # a headless run has no wall clock
    labels = data["/world/vehicles#static"]["Points2D:labels"].combine_chunks().flatten().to_pylist()
    assert labels == ["1", "2", "3", "4"]
    colors = data["/world/vehicles#static"]["Points2D:colors"].combine_chunks().flatten().to_numpy()
    expected = vehicle_colors(4).astype(np.uint32)
    packed = (expected[:, 0] << 24) | (expected[:, 1] << 16) | (expected[:, 2] << 8) | 255
    assert np.array_equal(colors, packed)


def test_positions_and_errors_match_the_time_series(occlusion_run: Path) -> None:
    data = read_rrd(occlusion_run / "dashboard.rrd")
    run = load_run(occlusion_run)
    xy = data["/world/vehicles"]["Points2D:positions"].combine_chunks().flatten().flatten().to_numpy()
    xy = xy.reshape(run.steps, run.n, 2)
    # The .rrd stores float32; the CSV 9 significant digits.
    np.testing.assert_allclose(xy, run.positions, atol=1e-4)
    target = data["/world/target/true"]["Points2D:positions"].combine_chunks().flatten().flatten().to_numpy()
    np.testing.assert_allclose(target.reshape(run.steps, 2), run.target, atol=1e-4)
    est = data["/world/target/estimates"]["Points2D:positions"].combine_chunks().flatten().flatten().to_numpy()
    np.testing.assert_allclose(est.reshape(run.steps, run.n, 2), run.target_estimates, atol=1e-4)
    for name, series in run.series.items():
        logged = data[f"/errors/{name}"]["Scalars:scalars"].combine_chunks().flatten().to_numpy()
        np.testing.assert_allclose(logged, series, rtol=1e-7, atol=1e-9, err_msg=name)
    # Blocked lines of sight: one 2-point strip per vehicle that cannot see the target, from it to p_0.
    blocked = data["/world/blocked"]["LineStrips2D:strips"]
    counts = np.array([len(row) if row is not None else 0 for row in blocked.to_pylist()])
    assert np.array_equal(counts, (~run.visible).sum(axis=1))
    assert counts[273:342].min() == 2 and counts[:270].max() == 0  # vehicles 3 and 4, 27.3 s to 34.2 s


def blueprint_values(rrd: Path, suffix: str) -> list[Any]:
    """Every non-null value of the blueprint's columns whose name ends in ``suffix``."""
    reader = RrdReader(rrd)
    (bp,) = reader.blueprints()
    out: list[Any] = []
    for chunk in reader.stream(store=bp):
        batch = chunk.to_record_batch()
        for col in batch.schema.names:
            if col.endswith(suffix):
                out += [v for v in batch.column(col).to_pylist() if v is not None]
    return out


def test_blueprint_views(occlusion_run: Path) -> None:
    classes = blueprint_values(occlusion_run / "dashboard.rrd", ":class_identifier")
    names = blueprint_values(occlusion_run / "dashboard.rrd", "ViewBlueprint:display_name")
    flat = [c for row in classes for c in (row if isinstance(row, list) else [row])]
    assert sorted(flat) == sorted(["2D", *["TimeSeries"] * 6, "TextLog"])
    flat_names = [n for row in names for n in (row if isinstance(row, list) else [row])]
    assert any(n.startswith("Swarm (top view") for n in flat_names)
    assert {"Paper errors (m)", "Target velocity error (m/s)", "Min separation (m)"} <= set(flat_names)


def test_top_view_points_y_up(occlusion_run: Path) -> None:
    # rerun draws y down; the mirror on /world makes the top view read like the paper's x-y plots.
    world = read_rrd(occlusion_run / "dashboard.rrd")["/world#static"]
    scale = world["Transform3D:scale"].combine_chunks().flatten().flatten().to_numpy()
    assert np.array_equal(scale, [1.0, -1.0, 1.0])


def test_the_top_view_has_a_scale_bar_and_the_axes_directions(occlusion_run: Path) -> None:
    from swarmctl.dashboard.recording import scale_length

    assert [scale_length(r) for r in (0.4, 1.0, 4.0, 48.0, 0.092)] == [0.2, 1.0, 2.0, 20.0, 0.05]
    data = read_rrd(occlusion_run / "dashboard.rrd")
    run = load_run(occlusion_run)
    bars = data["/world/scale"]["LineStrips2D:strips"].combine_chunks().flatten().flatten().flatten().to_numpy()
    bars = bars.reshape(run.steps, 2, 2)
    np.testing.assert_allclose(bars[:, 1, 0] - bars[:, 0, 0], 2.0, atol=1e-5)  # rho 4 m: a 2 m bar
    label = data["/world/scale#static"]["LineStrips2D:labels"].combine_chunks().flatten().to_pylist()
    assert label == ["2 m"]
    arrows = data["/world/axes"]["Arrows2D:vectors"].combine_chunks().flatten().flatten().to_numpy()
    np.testing.assert_allclose(arrows.reshape(run.steps, 2, 2)[0], [[1.0, 0.0], [0.0, 1.0]])
    # The time panel opens on mission time in seconds.
    timelines = blueprint_values(occlusion_run / "dashboard.rrd", ":timeline")
    assert timelines and all(t in ("sim_time", ["sim_time"]) for t in timelines), timelines
