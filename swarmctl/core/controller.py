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
    priority: bool = True
    """Also cancel the command's closing part near a point (see :func:`yield_to`)."""
    yield_distance: float = 0.75
    """The yield acts on points that are, or within two periods will be, closer than yield_distance * d_safe."""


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
    e_v = np.einsum("bd,bdk->bk", a_ij, v_i[:, None, :] - v_j - v_star_ij) + a_i0[:, None] * (
        v_i - v_0 - v_star_i0
    )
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


def yield_to(
    points: FloatArray, previous: FloatArray | None, accel: FloatArray, distance: float, period_s: float
) -> FloatArray:
    """Remove from ``accel`` (B, 2) what would close on a sensed point that is, or within two periods will
    be, closer than ``distance`` (m).

    The paper adds the bounded repulsion to the bounded tracking term, and with U_safe < U_trac the
    tracking term can still push two vehicles together while the relative estimates are wrong
    (the first seconds, before the RLSE converges). Here the closing speed c of each point comes from
    two consecutive proximity readings (``previous``, same slots), and for every point with
    |r| - 2 T c <= distance the command loses its closing part max(0, a.e + c / T) e, so that the vehicle
    stops closing within a period. Points are handled one after another (exact for one point,
    conservative for several).
    """
    dist = np.hypot(points[..., 0], points[..., 1])
    safe = np.where(np.isfinite(dist) & (dist > 0.0), dist, np.inf)
    unit = np.where(
        np.isfinite(safe)[..., None], points / np.where(np.isfinite(safe), safe, 1.0)[..., None], 0.0
    )
    closing = np.zeros_like(dist)
    if previous is not None:
        rate = ((previous - points) * unit).sum(axis=-1) / period_s  # > 0 while approaching
        closing = np.where(np.isfinite(rate), np.maximum(rate, 0.0), 0.0)
    near = safe - 2.0 * period_s * closing <= distance
    if not near.any():
        return accel
    a = accel.copy()
    for m in np.flatnonzero(near.any(axis=0)):
        e = unit[:, m] * near[:, m, None]
        cut = np.maximum(0.0, (a * e).sum(axis=1) + closing[:, m] / period_s)
        a -= cut[:, None] * e
    return a
