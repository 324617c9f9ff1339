"""The dashboard as a viewer draws it: a short real run, its dashboard.rrd opened in rerun's native
viewer running headless (offscreen, on the CPU), the picture checked pixel by pixel.

The viewer is driven with ``rerun.experimental.ViewerClient`` (time cursor set and paused, the
screenshot taken once it has stopped changing) through the helpers of
``tools/dashboard_screenshot.py``. It needs a Vulkan driver, the Debian packages
``mesa-vulkan-drivers libvulkan1`` (``.ci/run`` installs them): without them these tests fail
and say so.
"""

from __future__ import annotations

import importlib.util
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest

from swarmctl.config import load_mission
from swarmctl.dashboard.blueprint import BLOCKED_COLOR, vehicle_colors
from swarmctl.runtime.sim import run_headless

ROOT = Path(__file__).resolve().parents[2]
MISSION = ROOT / "missions" / "track.yaml"
DURATION_S = 20
TOLERANCE = 30
"""Max per-channel difference (0..255) for a pixel to count as a vehicle's colour."""
MIN_PIXELS = 150
"""Pixels of each vehicle colour the top view must show (a point of radius 0.45 m alone is ~300)."""


def _load_tool() -> ModuleType:
    path = ROOT / "tools" / "dashboard_screenshot.py"
    spec = importlib.util.spec_from_file_location("dashboard_screenshot", path)
    assert spec is not None and spec.loader is not None, path
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up by name
    spec.loader.exec_module(module)
    return module


tool = _load_tool()


@dataclass
class Rendered:
    run_dir: Path
    positions: np.ndarray
    """(T, n, 2) the vehicles' true positions, m."""
    viewer: Any
    """tool.NativeViewer with the run's dashboard.rrd open, or None (then ``error`` says why)."""
    error: str | None


@pytest.fixture(scope="module")
def rendered(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Rendered]:
    run_dir = tmp_path_factory.mktemp("dashboard") / "run"
    result = run_headless(load_mission(MISSION, {"duration": DURATION_S}), run_dir)
    viewer = tool.NativeViewer(run_dir / "dashboard.rrd")
    try:
        try:
            viewer.start()
        except tool.ScreenshotError as e:
            # reported by each test as a failure (not a setup error, not a skip)
            yield Rendered(run_dir, result.arrays["p"], None, str(e))
            return
        yield Rendered(run_dir, result.arrays["p"], viewer, None)
    finally:
        viewer.stop()


def _viewer(r: Rendered) -> Any:
    if r.viewer is None:
        pytest.fail(f"cannot render the dashboard: {r.error}")
    return r.viewer


def problems_reported(shot: Any) -> list[tuple[str, str, str]]:
    return [(v.name, r.severity, r.summary) for v in shot.state.views for r in v.reports]


def assert_not_blank(rgb: np.ndarray) -> None:
    packed = rgb.reshape(-1, 3).astype(np.uint32) @ np.array([1 << 16, 1 << 8, 1], dtype=np.uint32)
    distinct = len(np.unique(packed))
    assert distinct >= 1000, f"the screenshot has only {distinct} distinct colours"
    assert rgb.std() >= 10, f"the screenshot is nearly uniform (std {rgb.std():.1f})"


def vehicle_pixels(rgb: np.ndarray, n: int) -> list[int]:
    """Pixels close to each vehicle colour in the top view: the left 3/5 of the window (the
    blueprint's column shares 3:2), without the top bar and the time panel."""
    h, w, _ = rgb.shape
    top = rgb[int(0.06 * h):int(0.93 * h), :int(0.58 * w)].astype(np.int16)
    return [int((np.abs(top - c.astype(np.int16)).max(axis=-1) <= TOLERANCE).sum()) for c in vehicle_colors(n)]


def blocked_pixels(rgb: np.ndarray) -> int:
    """Pixels of the blocked lines of sight (red, brighter than vehicle 3's) in the top view."""
    h, w, _ = rgb.shape
    top = rgb[int(0.06 * h):int(0.93 * h), :int(0.58 * w)].astype(np.int16)
    return int((np.abs(top - np.array(BLOCKED_COLOR, dtype=np.int16)).max(axis=-1) <= 20).sum())


def test_top_view_draws_every_vehicle_at_the_last_step(rendered: Rendered) -> None:
    """At the end of the run (what a replay shows first, the swarm 30 m from its start) the picture
    is not blank, the view reports no problem and every vehicle's colour is on the top view."""
    viewer = _viewer(rendered)
    shot = viewer.screenshot()
    rec = viewer.recording(shot.state)
    assert (rec.current_timeline, rec.current_time) == ("step", len(rendered.positions) - 1)
    assert problems_reported(shot) == []
    classes = sorted(v.view_class for v in shot.state.views)
    assert classes.count("2D") == 1 and classes.count("TimeSeries") == 6 and "TextLog" in classes, classes
    rgb = shot.rgb
    assert rgb.shape[:2] == (900, 1600)
    assert_not_blank(rgb)
    counts = vehicle_pixels(rgb, rendered.positions.shape[1])
    assert min(counts) >= MIN_PIXELS, f"pixels per vehicle colour {counts}"
    assert blocked_pixels(rgb) == 0  # everyone sees the target on track.yaml


def test_occluded_lines_of_sight_are_drawn(tmp_path: Path) -> None:
    """Inside track_occlusion's window (27.3 s to 34.2 s) vehicles 3 and 4 cannot see the target:
    the top view draws their blocked lines of sight; before the window it draws none."""
    run_dir = tmp_path / "occ"
    run_headless(load_mission(ROOT / "missions" / "track_occlusion.yaml", {"duration": 36}), run_dir)
    viewer = tool.NativeViewer(run_dir / "dashboard.rrd")
    try:
        try:
            viewer.start()
        except tool.ScreenshotError as e:
            pytest.fail(f"cannot render the dashboard: {e}")
        inside = blocked_pixels(viewer.screenshot(step=300).rgb)
        before = blocked_pixels(viewer.screenshot(step=250).rgb)
    finally:
        viewer.stop()
    assert before == 0 and inside >= 100, (before, inside)


def test_connect_streams_a_run_into_a_running_viewer(tmp_path: Path) -> None:
    """``--connect URL``: a viewer the user started (here headless, on loopback) receives the run live,
    with the blueprint's views, and swarmctl exits without waiting for it."""
    import os
    import signal
    import subprocess
    import time

    problem = tool.vulkan_problem()
    if problem:
        pytest.fail(problem)
    from rerun.experimental import ViewerClient

    port = tool.free_port()
    viewer = subprocess.Popen([tool.rerun_binary(), "--headless", "--bind", "127.0.0.1", "--port", str(port),
                               "--hide-welcome-screen"], env=tool.rerun_env(), stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        url = f"rerun+http://127.0.0.1:{port}/proxy"
        deadline = time.monotonic() + 20
        client = None
        while client is None:
            try:
                client = ViewerClient.connect(url)
            except ConnectionError:
                assert time.monotonic() < deadline, "the viewer did not come up"
                time.sleep(0.1)
        run = subprocess.run([sys.executable, "-m", "swarmctl", "sim", str(MISSION), "--duration", "10", "--out",
                              str(tmp_path / "run"), "--quiet", "--no-record", "--connect", url],
                             capture_output=True, text=True, timeout=60)
        assert run.returncode == 0, run.stderr
        assert not (tmp_path / "run" / "dashboard.rrd").exists()
        deadline = time.monotonic() + 20
        while True:
            state = client.get_state()
            recs = [r for r in state.recordings if "app_id=swarmctl" in r.location]
            step = next((t for r in recs for t in r.timelines if t.name == "step"), None)
            if (step is not None and step.end == 99) or time.monotonic() > deadline:
                break
            time.sleep(0.2)
        assert step is not None and (step.start, step.end) == (0, 99), state
        assert sorted(v.view_class for v in state.views).count("TimeSeries") == 6
        assert all(not v.reports for v in state.views)
    finally:
        os.killpg(viewer.pid, signal.SIGKILL)
        viewer.wait()
