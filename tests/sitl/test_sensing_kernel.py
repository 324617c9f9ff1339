"""The compiled sensor models (sitl/mavlink/sensing_kernel.py) give numpy's numbers bit for bit, alone and
inside WorldSensors (frames of whole missions with and without the kernels)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from sitl import sensors
from sitl.mavlink import world_sensors
from sitl.mavlink.world_sensors import WorldSensors
from tests.conftest import mission

kernel = pytest.importorskip("sitl.mavlink.sensing_kernel")


def _positions(rng: np.random.Generator, n: int) -> np.ndarray:
    """World NED positions of every scale, with a duplicate vehicle and a NaN one (a lost estimate)."""
    p = rng.normal(size=(n, 3)) * rng.choice([1e-3, 1.0, 7.0, 1e4])
    p[:, 2] = -np.abs(p[:, 2])
    if n > 2:
        p[1] = p[0]
        p[2, 1] = np.nan
    return p


def test_ranges_camera_and_proximity_are_numpys(rng: np.random.Generator) -> None:
    for _ in range(300):
        n = int(rng.integers(1, 40))
        slots, bypass = int(rng.integers(1, 8)), int(rng.integers(0, 3))
        p = _positions(rng, n)
        p3 = p * [1.0, 1.0, -1.0]
        nbr = rng.integers(0, n, size=(n, slots + bypass))
        used = rng.random((n, slots + bypass)) < 0.8
        noise = rng.standard_normal((n, 4 + slots))
        extra = rng.standard_normal((n, bypass))
        scale = float(rng.choice([0.0, 0.05, 0.3]))
        got = np.empty(nbr.shape)
        kernel.ranges(p3, nbr, used, noise, 4, extra, scale, got)
        want = sensors.ranges(p3, nbr, used, np.concatenate((scale * noise[:, 4:], scale * extra), axis=1))
        np.testing.assert_array_equal(got, want)

        fov = float(rng.uniform(10.0, 120.0))
        target = rng.normal(size=2) * 5.0
        seen, rel = np.empty(n, dtype=bool), np.empty((n, 3))
        kernel.camera(p, target, float(np.tan(np.radians(0.5 * fov))), noise, scale, seen, rel)
        no_obstacles = np.zeros((0, 2)), np.zeros(0)
        np.testing.assert_array_equal(seen, sensors.visible(p[:, :2], p3[:, 2], target, fov, *no_obstacles, None))
        np.testing.assert_array_equal(rel[:, :2], target[None, :] - p[:, :2] - scale * noise[:, 2:4])
        np.testing.assert_array_equal(rel[:, 2], p3[:, 2])

        reach = float(rng.choice([0.5, 3.0, 1e5]))
        prox = np.empty((n, n, 2))
        kernel.proximity(p3, reach, prox)
        np.testing.assert_array_equal(prox, sensors.proximity(p3, reach))


def _frames(ws: WorldSensors, steps: int, seed: int) -> list[Any]:
    rng = np.random.default_rng(seed)
    n = ws.n
    start = np.column_stack([np.array(ws.mission.vehicles.initial_positions, dtype=float), np.full(n, -15.0)])
    out = []
    for k in range(steps):
        p = start + rng.normal(0.0, 0.3 * (1 + k % 7), (n, 3))
        frame = ws.sense(100 + k, p)
        out.append((np.array(frame.ranges.ranges), frame.target_ned, frame.target_valid, frame.proximity))
    return out


@pytest.mark.parametrize(
    ("name", "overrides"),
    [
        ("track", {}),
        ("track_occlusion", {}),
        ("lab_occlusion", {}),  # an obstacle: the camera's line of sight stays numpy's
        ("swarm16", {}),  # a collision term: the proximity sensor
        ("track", {"vehicles": {"count": 6, "initial_positions": [[1, -3], [-3, 1], [-1, 2], [-2, -1], [2, 2],
                                                                   [3, -1]], "altitude": 15},
                   "topology": {"kind": "ring", "weight": 0.3333, "target_weight": 0.3333, "rewire": True},
                   "faults": [{"kind": "vehicle_lost", "vehicle": 2, "at": 1.0}]}),  # bypass slots, a loss
    ],
)
def test_world_sensors_frames_are_the_same_with_the_kernels(
    name: str, overrides: dict[str, Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    lm = mission(name, **overrides)
    compiled = _frames(WorldSensors(lm.mission, lm.profile), 40, 5)
    monkeypatch.setattr(world_sensors, "_kernel", None)
    reference = _frames(WorldSensors(lm.mission, lm.profile), 40, 5)
    for got, want in zip(compiled, reference, strict=True):
        for a, b in zip(got, want, strict=True):
            np.testing.assert_array_equal(a, b)


def test_obstacle_distances_are_numpys(rng: np.random.Generator, monkeypatch: pytest.MonkeyPatch) -> None:
    from sitl.mavlink import sensing

    cases = []
    for _ in range(200):
        n, m = int(rng.integers(1, 30)), int(rng.integers(2, 30))
        v = rng.normal(size=(n, m, 2)) * rng.choice([0.01, 1.0, 5.0, 1e3])
        v[rng.random((n, m)) < 0.5] = np.nan
        v[rng.random((n, m, 2)) < 0.05] = np.inf
        v[rng.random((n, m)) < 0.05] = 0.0  # straight above or below
        cases.append((v, int(rng.integers(1, 2000))))
    compiled = [sensing.obstacle_distances(v, cm) for v, cm in cases]
    monkeypatch.setattr(sensing, "_kernel", None)
    for (v, cm), got in zip(cases, compiled, strict=True):
        np.testing.assert_array_equal(got, sensing.obstacle_distances(v, cm))
