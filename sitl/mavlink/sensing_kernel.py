"""Numba-compiled twins of the per-period sensor models :class:`sitl.mavlink.world_sensors.WorldSensors`
applies (optional: needs numba).

In a lockstep flight the world senses once per step; for a few vehicles the numpy models spend their
time dispatching a few dozen tiny array operations, for many the (n, n) proximity arrays. These
kernels run the same floating-point operations in the same order, element by element, as
:func:`sitl.sensors.ranges`, :func:`sitl.sensors.visible` without obstacles (the target's offsets and
the footprint test) and :func:`sitl.sensors.proximity`, so the results are bit for bit those of numpy
(tests/sitl/test_sensing_kernel.py compares them on random inputs). Obstacles' line-of-sight test
(an einsum) stays in numpy.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def ranges(
    p3: np.ndarray,
    nbr: np.ndarray,
    used: np.ndarray,
    noise: np.ndarray,
    first: int,
    extra: np.ndarray,
    scale: float,
    out: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """:func:`sitl.sensors.ranges` of ``p3`` (n, 3) m to the slots ``nbr`` (n, D) with the range noise
    ``scale * [noise[:, first:], extra]`` (the primary slots' standard normals, then the bypass slots'),
    into ``out`` (n, D) m: NaN in unused slots."""
    n, slots = nbr.shape
    primary = noise.shape[1] - first
    for i in range(n):
        for k in range(slots):
            j = nbr[i, k]
            dx = p3[i, 0] - p3[j, 0]
            dy = p3[i, 1] - p3[j, 1]
            dz = p3[i, 2] - p3[j, 2]
            w = scale * (noise[i, first + k] if k < primary else extra[i, k - primary])
            d = abs(math.sqrt(dx * dx + dy * dy + dz * dz) + w)
            out[i, k] = d if used[i, k] else np.nan


@njit(cache=True)
def camera(
    p: np.ndarray,
    target: np.ndarray,
    tan_half_fov: float,
    noise: np.ndarray,
    scale: float,
    seen: np.ndarray,
    rel: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """The target camera of vehicles at world ``p`` (n, 3) (z down) looking at ``target`` (2,) without
    obstacles: ``seen`` (n,) the footprint test of :func:`sitl.sensors.visible` (altitude ``-z`` times
    ``tan_half_fov``), ``rel`` (n, 3) the camera vector ``target - xy - scale * noise[:, 2:4]`` and the
    altitude."""
    n = p.shape[0]
    for i in range(n):
        alt = -p[i, 2]
        footprint = alt * tan_half_fov
        dx = p[i, 0] - target[0]
        dy = p[i, 1] - target[1]
        seen[i] = dx * dx + dy * dy <= footprint * footprint
        rel[i, 0] = (target[0] - p[i, 0]) - scale * noise[i, 2]
        rel[i, 1] = (target[1] - p[i, 1]) - scale * noise[i, 3]
        rel[i, 2] = alt


@njit(cache=True)
def proximity(p3: np.ndarray, reach: float, out: np.ndarray) -> None:  # pragma: no cover - compiled
    """:func:`sitl.sensors.proximity`: ``out[i, j]`` (n, n, 2) the horizontal vector from vehicle i to j if
    they are within ``reach`` m (3-D) and i != j, else NaN."""
    n = p3.shape[0]
    for i in range(n):
        for j in range(n):
            dx = p3[j, 0] - p3[i, 0]
            dy = p3[j, 1] - p3[i, 1]
            dz = p3[j, 2] - p3[i, 2]
            if i != j and math.sqrt(dx * dx + dy * dy + dz * dz) <= reach:
                out[i, j, 0] = dx
                out[i, j, 1] = dy
            else:
                out[i, j, 0] = np.nan
                out[i, j, 1] = np.nan


@njit(cache=True)
def finite_points(
    vectors: np.ndarray, rows: np.ndarray, cols: np.ndarray, north: np.ndarray, east: np.ndarray
) -> int:  # pragma: no cover - compiled
    """The sensed points of ``vectors`` (n, M, 2) whose north and east are both finite, row by row, as
    ``np.nonzero`` orders them: their vehicle ``rows``, point ``cols`` and coordinates (each output at least
    n * M long); returns how many."""
    n, m, _ = vectors.shape
    k = 0
    for i in range(n):
        for j in range(m):
            x = vectors[i, j, 0]
            y = vectors[i, j, 1]
            if x - x == 0.0 and y - y == 0.0:  # finite (NaN and inf give NaN)
                rows[k] = i
                cols[k] = j
                north[k] = x
                east[k] = y
                k += 1
    return k


@njit(cache=True)
def scatter_min(out: np.ndarray, index: np.ndarray, values: np.ndarray) -> None:  # pragma: no cover - compiled
    """``np.minimum.at(out, index, values)`` for a flat integer ``out``."""
    for k in range(index.shape[0]):
        i = index[k]
        if values[k] < out[i]:
            out[i] = values[k]
