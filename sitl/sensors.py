"""Sensor models over a vehicle axis. Each takes the truth and an injected random generator and
returns only what the real sensor would give (noise std in m)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


def ranges(position3: FloatArray, nbr: NDArray[np.int64], used: BoolArray, noise: FloatArray) -> FloatArray:
    """UWB ranges d_ij (n, D), m: 3-D distances to the neighbour of each slot plus ``noise`` (n, D), m.

    NaN in unused slots; a range is never negative.
    """
    diff = position3[:, None, :] - position3[nbr]
    d = np.abs(np.sqrt((diff * diff).sum(axis=-1)) + noise)
    return d if used.all() else np.where(used, d, np.nan)


def footprint_radius(altitude_m: FloatArray, fov_deg: float) -> FloatArray:
    """Ground radius (n,) seen by a downward camera with full field of view ``fov_deg``."""
    return altitude_m * np.tan(np.radians(0.5 * fov_deg))


def blocked_by(position: FloatArray, target: FloatArray, centers: FloatArray, radii: FloatArray) -> BoolArray:
    """True (n,) where the 2-D segment vehicle -> target passes through any cylinder (M,) obstacle."""
    if centers.shape[0] == 0:
        return np.zeros(position.shape[0], dtype=bool)
    seg = target[None, :] - position
    length2 = np.maximum(np.einsum("nk,nk->n", seg, seg), 1e-300)
    rel = centers[None, :, :] - position[:, None, :]
    s = np.clip(np.einsum("nmk,nk->nm", rel, seg) / length2[:, None], 0.0, 1.0)
    closest = position[:, None, :] + s[..., None] * seg[:, None, :]
    gap = np.linalg.norm(closest - centers[None], axis=-1)
    return np.any(gap < radii[None, :], axis=1)


def visible(
    position: FloatArray,
    altitude_m: FloatArray,
    target: FloatArray,
    fov_deg: float,
    centers: FloatArray,
    radii: FloatArray,
    occluded: BoolArray | None,
) -> BoolArray:
    """Camera sees the target (n,): inside the footprint, line of sight clear, not in an occlusion window
    (``occluded`` None: no window)."""
    footprint = footprint_radius(altitude_m, fov_deg)
    return sees(position - target[None, :], footprint * footprint, position, target, centers, radii, occluded)


def sees(
    rel: FloatArray,
    footprint2: FloatArray,
    position: FloatArray,
    target: FloatArray,
    centers: FloatArray,
    radii: FloatArray,
    occluded: BoolArray | None,
) -> BoolArray:
    """:func:`visible` from the vehicle-to-target offsets ``rel`` (n, 2) and squared footprint radii (n,)."""
    seen = (rel * rel).sum(axis=1) <= footprint2
    if centers.shape[0]:
        seen &= ~blocked_by(position, target, centers, radii)
    if occluded is not None:
        seen &= ~occluded
    return seen


def proximity(position3: FloatArray, reach: float) -> FloatArray:
    """Vectors (n, n, 2) from each vehicle to every other vehicle within ``reach`` m (3-D), NaN else.

    Stands in for the paper's omnidirectional range perception used by the collision-free term.
    """
    diff = position3[None, :, :] - position3[:, None, :]
    dist = np.linalg.norm(diff, axis=-1)
    near = (dist <= reach) & ~np.eye(position3.shape[0], dtype=bool)
    return np.where(near[..., None], diff[..., :2], np.nan)


BYPASS_STREAM = 5
"""Spawn index of the bypass edges' range noise under the mission seed (3 and 4 are the faults')."""


def bypass_rng(seed: int) -> np.random.Generator:
    """The generator of the bypass edges' range noise (``topology.rewire``), apart from every other stream."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(BYPASS_STREAM,)))
