"""Sensor models over a vehicle axis. Each takes the truth and an injected random generator and
returns only what the real sensor would give (noise std in m)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


def ranges(position3: FloatArray, nbr: NDArray[np.int64], used: BoolArray, std: float,
           rng: np.random.Generator) -> FloatArray:
    """UWB ranges d_ij (n, D), m: 3-D distances to the neighbour of each slot plus N(0, std^2).

    NaN in unused slots.
    """
    diff = position3[:, None, :] - position3[nbr]
    d = np.sqrt(np.einsum("ndk,ndk->nd", diff, diff))
    d = np.abs(d + rng.normal(0.0, std, d.shape)) if std > 0 else d
    return np.where(used, d, np.nan)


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


def visible(position: FloatArray, altitude_m: FloatArray, target: FloatArray, fov_deg: float,
            centers: FloatArray, radii: FloatArray, occluded: BoolArray) -> BoolArray:
    """Camera sees the target (n,): inside the footprint, line of sight clear, not in an occlusion window."""
    dist = np.linalg.norm(position - target[None, :], axis=1)
    inside = dist <= footprint_radius(altitude_m, fov_deg)
    return inside & ~blocked_by(position, target, centers, radii) & ~occluded


def proximity(position3: FloatArray, reach: float) -> FloatArray:
    """Vectors (n, n, 2) from each vehicle to every other vehicle within ``reach`` m (3-D), NaN else.

    Stands in for the paper's omnidirectional range perception used by the collision-free term.
    """
    diff = position3[None, :, :] - position3[:, None, :]
    dist = np.linalg.norm(diff, axis=-1)
    near = (dist <= reach) & ~np.eye(position3.shape[0], dtype=bool)
    return np.where(near[..., None], diff[..., :2], np.nan)
