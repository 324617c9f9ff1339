"""Bounded consensus formation tracking control (eq. ``formationtrackingcontrol``) and the
collision-free term of the experiments section.

All vectors are in the vehicle's frame (common orientation), metres and seconds. Arrays have a
leading batch axis B; neighbour slots are axis D.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class CollisionParams:
    """Vector-field collision term: u_safe = -sum_m k1 exp(-|r_m|^2 / k2) r_m / |r_m| for |r_m| <= d_safe.

    ``k1`` (m/s^2), ``k2`` (m^2), ``d_safe`` (m), ``u_max`` = U_safe (m/s^2).
    """

    k1: float
    k2: float
    d_safe: float
    u_max: float


def saturate(u: FloatArray, bound: float) -> FloatArray:
    """pi_U(u) = min(U, |u|) / |u| * u over the last axis (u = 0 stays 0)."""
    norm = np.hypot(u[..., 0], u[..., 1])
    return u * (bound / np.maximum(norm, bound))[..., None]


def tracking_term(
    p_ij: FloatArray,
    p_star_ij: FloatArray,
    v_i: FloatArray,
    v_j: FloatArray,
    v_star_ij: FloatArray,
    a_ij: FloatArray,
    p_i0: FloatArray,
    p_star_i0: FloatArray,
    v_0: FloatArray,
    v_star_i0: FloatArray,
    a_i0: FloatArray,
    *,
    kp: float,
    kv: float,
) -> FloatArray:
    """u_trac_i (B, 2) of eq. ``formationtrackingcontrol``, before saturation.

    Parameters
    ----------
    p_ij, p_star_ij : (B, D, 2)
        Estimated and desired relative positions p_i - p_j, m.
    v_i : (B, 2)
        Own velocity estimate, m/s.
    v_j, v_star_ij : (B, D, 2)
        Neighbours' velocity estimates and desired relative velocities, m/s.
    a_ij : (B, D)
        Edge weights; 0 for unused slots or neighbours whose message is missing.
    p_i0, p_star_i0, v_0, v_star_i0 : (B, 2)
        Target-relative position estimate and desired value, target velocity estimate, desired
        velocity relative to the target.
    a_i0 : (B,)
        Target weights.
    """
    e_p = np.einsum("bd,bdk->bk", a_ij, p_ij - p_star_ij) + a_i0[:, None] * (p_i0 - p_star_i0)
    e_v = np.einsum("bd,bdk->bk", a_ij, v_i[:, None, :] - v_j - v_star_ij) + a_i0[:, None] * (v_i - v_0 - v_star_i0)
    return -kp * e_p - kv * e_v


def collision_term(points: FloatArray, c: CollisionParams) -> FloatArray:
    """u_safe (B, 2) from sensed points (B, M, 2): vectors from the vehicle to obstacles, m (NaN = none).

    The paper writes the field along r_m (towards the point); as a *collision-free* term it must push
    away, so the sign is negative here (docs/algorithm.md).
    """
    dist = np.sqrt(np.einsum("bmk,bmk->bm", points, points))
    near = np.isfinite(dist) & (dist <= c.d_safe) & (dist > 0.0)
    safe_dist = np.where(near, dist, 1.0)
    mag = np.where(near, c.k1 * np.exp(-(safe_dist**2) / c.k2), 0.0)
    unit = np.where(near[..., None], points / safe_dist[..., None], 0.0)
    return -np.einsum("bm,bmk->bk", mag, unit)
