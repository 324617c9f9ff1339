"""Relative localization between vehicles: the recursive least squares estimator (eq. ``estimator``).

For every neighbour edge (i, j), agent i estimates p_ij = p_i - p_j (m, in the common orientation
the paper assumes) from

- the relative displacement delta_ij,k = delta_i,k - delta_j,k (m, eq. ``measurements``), and
- the UWB ranges d_ij,k and d_ij,k-1 (m),

through the linear regression y_ij,k = delta_ij,k^T p_ij,k-1 with
y_ij,k = 1/2 (d_ij,k^2 - d_ij,k-1^2 - ||delta_ij,k||^2).

Arrays carry a leading batch axis B (vehicles handled by this process) and a neighbour-slot axis D.

Deviation from the paper (documented in docs/algorithm.md): with forgetting factor beta < 1 the gain
Gamma grows like beta^-k along directions that are not excited (vehicles at rest, or moving in
parallel). Its trace is therefore clamped to ``gamma_max``, the usual cure for covariance wind-up;
under persistent excitation the clamp is inactive and the update is exactly the paper's.

Outlier gate (an addition, docs/safety.md): a range that is not line of sight reads long, by metres,
and enters y_ij twice (as d_ij,k, then as d_ij,k-1). Whatever the estimate, the innovation
y - delta^T p_hat = delta^T (p - p_hat) + noise is bounded by |delta| (d + |p_hat|) (Cauchy-Schwarz,
|p - p_hat| <= |p| + |p_hat|) plus the range noise, about 2 d sigma_d. An innovation beyond
``gate`` times that bound cannot come from the model: the edge skips the correction (and only
propagates) for that step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True, slots=True)
class RlseState:
    """RLSE state of every edge of a batch.

    Attributes
    ----------
    p_hat : (B, D, 2) float
        Estimate of p_ij = p_i - p_j, m.
    gamma : (B, D, 2, 2) float
        Gain matrix Gamma_ij (symmetric positive definite), m^-2.
    d_prev : (B, D) float
        Last range d_ij,k-1, m (NaN when unknown).
    """

    p_hat: FloatArray
    gamma: FloatArray
    d_prev: FloatArray


def init(batch: int, slots: int, gamma0: float) -> RlseState:
    """Zero estimates, Gamma_ij,0 = gamma0 I, no previous range."""
    gamma = np.zeros((batch, slots, 2, 2))
    gamma[..., 0, 0] = gamma0
    gamma[..., 1, 1] = gamma0
    return RlseState(p_hat=np.zeros((batch, slots, 2)), gamma=gamma, d_prev=np.full((batch, slots), np.nan))


def regressand(d: FloatArray, d_prev: FloatArray, delta_ij: FloatArray) -> FloatArray:
    """y_ij,k (B, D) in m^2 from ranges (B, D) and relative displacements (B, D, 2)."""
    return 0.5 * (d * d - d_prev * d_prev - np.einsum("bdk,bdk->bd", delta_ij, delta_ij))


def update(
    state: RlseState,
    delta_ij: FloatArray,
    d: FloatArray,
    correct: BoolArray,
    *,
    forgetting: float,
    gamma_max: float,
    gate: float | None = None,
    range_std: float = 0.0,
) -> RlseState:
    """One step of eq. ``estimator`` for every edge.

    Parameters
    ----------
    state : RlseState
        Estimates at k-1.
    delta_ij : (B, D, 2) float
        delta_i,k - delta_j,k, m. Where the neighbour's displacement did not arrive the caller passes a
        prediction of it and sets ``correct`` False: the estimate is then only propagated.
    d : (B, D) float
        Range d_ij,k, m; NaN when not measured.
    correct : (B, D) bool
        Apply the correction (needs delta_j,k, d_ij,k and d_ij,k-1).
    forgetting : float
        beta in (0, 1).
    gamma_max : float
        Upper bound on trace(Gamma) (anti wind-up).
    gate : float or None
        Reject a correction whose innovation exceeds ``gate`` times the consistency bound
        |delta_ij| (d + |p_hat|) + 2 d range_std (m^2); None: never (the paper).
    range_std : float
        UWB range noise std, m.
    """
    p_prev, gamma = state.p_hat, state.gamma
    ok = correct & np.isfinite(d * state.d_prev)
    g_delta = (gamma @ delta_ij[..., None])[..., 0]
    denom = forgetting + (delta_ij * g_delta).sum(axis=-1)
    new_gamma = gamma - g_delta[..., :, None] * (g_delta / denom[..., None])[..., None, :]
    trace = new_gamma[..., 0, 0] + new_gamma[..., 1, 1]
    # Forgetting multiplies any rounding asymmetry by 1/beta each step: keep Gamma exactly symmetric.
    new_gamma = (new_gamma + np.swapaxes(new_gamma, -1, -2)) * (
        0.5 * np.minimum(1.0 / forgetting, gamma_max / trace)
    )[..., None, None]
    y = regressand(d, state.d_prev, delta_ij)
    raw = y - (delta_ij * p_prev).sum(axis=-1)
    if gate is not None:
        norm_delta = np.sqrt((delta_ij * delta_ij).sum(axis=-1))
        norm_p = np.sqrt((p_prev * p_prev).sum(axis=-1))
        bound = norm_delta * (d + norm_p) + 2.0 * d * range_std
        ok = ok & ~(np.abs(raw) > gate * bound)  # NaN-safe: a NaN raw is already not ok
    innovation = np.where(ok, raw, 0.0)
    p_new = p_prev + delta_ij + (new_gamma @ delta_ij[..., None])[..., 0] * innovation[..., None]
    return RlseState(p_hat=p_new, gamma=np.where(ok[..., None, None], new_gamma, gamma), d_prev=d)


def where(mask: BoolArray, a: RlseState, b: RlseState) -> RlseState:
    """Edge-wise ``mask ? a : b`` (mask (B, D))."""
    return RlseState(
        p_hat=np.where(mask[..., None], a.p_hat, b.p_hat),
        gamma=np.where(mask[..., None, None], a.gamma, b.gamma),
        d_prev=np.where(mask, a.d_prev, b.d_prev),
    )
