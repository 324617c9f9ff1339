"""Cooperative estimation of the target: the distributed Kalman filter (eqs. ``predictDKF``,
``z_x_change``, ``correctDKF``).

State of agent i, in its own frame (common orientation, no common origin)::

    x_i0 = [p_i0 (2), v_0^i (2), v_i (2)]        p_i0 = p_i - p_0 (m), velocities in m/s

Measurement ``z_i0 = [q_i0, delta_i]`` with ``H = [[I, 0, 0], [0, 0, T I]]``. A neighbour j's
measurement and prediction are aligned into i's frame with the RLSE output p_hat_ij (eq. ``z_x_change``).

Two facts keep this cheap without changing the filter:

- A, B, G, H, Q and R act on the x and y axes identically and separately, and P_0 = p0 I, so the
  6 x 6 covariance is always ``kron(P3, I2)``: the code stores the 3 x 3 ``P3`` over
  [p, v_0, v_i] shared by both axes, and the state as (B, 3, 2) rows [p, v_0, v_i], columns [x, y].
- The information-form correction of eq. ``correctDKF`` equals the gain form
  ``K = P^- H^T (Lambda H P^- H^T + I)^-1 Lambda`` with Lambda the summed information of the
  sources, so only a 2 x 2 inverse is needed (test_target_filter checks it against the 6-state
  information form written out).

Process noise (documented deviation): the paper's ``G Q_i0 G^T`` with ``G = B`` puts noise only on
v_i, so v_0 would be modelled as exactly constant and a manoeuvring target could not be followed.
Here the target acceleration noise Q_0 enters through ``G_0 = [-T^2/2, T, 0]`` and the vehicle's
through ``G_i = [T^2/2, 0, T]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

P = slice(0, 2)
"""Columns of p_i0 in a flat (..., 6) state."""
V0 = slice(2, 4)
"""Columns of v_0^i in a flat state."""
VI = slice(4, 6)
"""Columns of v_i in a flat state."""


def transition(period_s: float) -> FloatArray:
    """A3 (3, 3) per axis: p_i0 += T (v_i - v_0)."""
    return np.array([[1.0, -period_s, period_s], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])


def process_noise(period_s: float, q_target: float, q_vehicle: float) -> FloatArray:
    """Q3 (3, 3) per axis = q_0 g_0 g_0^T + q_i g_i g_i^T (variances of accelerations, m^2 s^-4)."""
    t = period_s
    g0 = np.array([-0.5 * t * t, t, 0.0])
    gi = np.array([0.5 * t * t, 0.0, t])
    return q_target * np.outer(g0, g0) + q_vehicle * np.outer(gi, gi)


def full_covariance(cov3: FloatArray) -> FloatArray:
    """The 6 x 6 covariance (B, 6, 6) of the flat state from P3 (B, 3, 3)."""
    return np.einsum("bij,kl->bikjl", cov3, np.eye(2)).reshape(cov3.shape[0], 6, 6)


def predict(
    x: FloatArray, cov: FloatArray, u_prev: FloatArray, a: FloatArray, q: FloatArray, period_s: float
) -> tuple[FloatArray, FloatArray]:
    """Eq. ``predictDKF``: x_bar = A x_hat + B u_{k-1}, P^- = A P^+ A^T + Q.

    x (B, 6) flat, cov (B, 3, 3), u_prev (B, 2) m/s^2 -> (x_bar (B, 6), P^- (B, 3, 3)).
    """
    x3 = x.reshape(-1, 3, 2)
    x_bar = np.matmul(a, x3)
    x_bar[:, 2] += period_s * u_prev
    return x_bar.reshape(-1, 6), a @ cov @ a.T + q


@dataclass(frozen=True, slots=True)
class Neighbours:
    """What agent i knows from its neighbours' messages at step k, already aligned into i's frame.

    Attributes
    ----------
    q_aligned : (B, D, 2) float
        q_j0 + p_hat_ij: the indirect measurement of p_i0, m (0 where not valid).
    q_valid : (B, D) bool
        Neighbour j saw the target (and its message is usable).
    q_precision : (B, D) float
        1 / variance of each indirect measurement, m^-2 (the paper: 1 / sigma_q^2, as a direct one).
    target_aligned : (B, D, 4) float
        [p_bar_j0 + p_hat_ij, v_bar_0^j]: j's prediction of the target part of x_i0 (0 where not usable).
    usable : (B, D) bool
        Message present and young enough for the consensus term and the delta count.
    """

    q_aligned: FloatArray
    q_valid: BoolArray
    q_precision: FloatArray
    target_aligned: FloatArray
    usable: BoolArray


def correct(
    x_bar: FloatArray,
    cov_bar: FloatArray,
    q_own: FloatArray,
    q_own_valid: BoolArray,
    delta_own: FloatArray,
    have_delta: BoolArray,
    nbrs: Neighbours,
    *,
    period_s: float,
    std_q: float,
    std_delta: float,
    consensus_gain: float,
) -> tuple[FloatArray, FloatArray]:
    """Eq. ``correctDKF``.

    Every source s in N_i ∪ {i} adds H^T R_s^-1 H to the information and H^T R_s^-1 (z_s - H x_bar) to
    the correction. A source that did not see the target drops its position part; its delta part (which
    is agent i's own delta_i, eq. ``z_x_change``) stays while its message is usable. With no
    position source at all the target part gets no position information: it moves only through the
    consensus term and its covariance with v_i (corrected by delta). A NaN delta_own
    (odometry dropout) removes every delta part.

    Parameters
    ----------
    x_bar : (B, 6)
        Prediction x_bar_i0,k (flat).
    cov_bar : (B, 3, 3)
        P^-_i,k per axis.
    q_own : (B, 2) float
        q_i0,k = p_i - p_0 measured by i's camera, m (ignored where not valid).
    q_own_valid : (B,) bool
    delta_own : (B, 2) float
        delta_i,k, m.
    have_delta : (B,) bool
        delta_own was measured (False: odometry dropout).
    nbrs : Neighbours
    period_s, std_q, std_delta, consensus_gain : float
        T (s), measurement standard deviations (m), epsilon.

    Returns
    -------
    x_hat : (B, 6), cov : (B, 3, 3)
    """
    t = period_s
    w_own = q_own_valid / (std_q * std_q)
    w_nbr = nbrs.q_valid * nbrs.q_precision
    lam_q = w_own + w_nbr.sum(axis=1)
    n_d = np.where(have_delta, 1.0 + nbrs.usable.sum(axis=1), 0.0)
    lam_d = n_d / (std_delta * std_delta)

    # M = Lambda H P H^T + I (2 x 2) and its inverse in closed form.
    p00, p02, p22 = cov_bar[:, 0, 0], cov_bar[:, 0, 2], cov_bar[:, 2, 2]
    m00 = lam_q * p00 + 1.0
    m01 = lam_q * t * p02
    m10 = lam_d * t * p02
    m11 = lam_d * t * t * p22 + 1.0
    det = m00 * m11 - m01 * m10
    # K (B, 3, 2) = P H^T M^-1 Lambda, with P H^T = [P[:, 0], T P[:, 2]].
    ph0, ph1 = cov_bar[:, :, 0], t * cov_bar[:, :, 2]
    k0 = (ph0 * m11[:, None] - ph1 * m10[:, None]) * (lam_q / det)[:, None]
    k1 = (ph1 * m00[:, None] - ph0 * m01[:, None]) * (lam_d / det)[:, None]
    gain = np.stack([k0, k1], axis=2)
    cov = cov_bar - gain[:, :, 0:1] * cov_bar[:, None, 0, :] - gain[:, :, 1:2] * (t * cov_bar[:, None, 2, :])
    cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))

    x3 = x_bar.reshape(-1, 3, 2)
    q_sum = np.where(q_own_valid[:, None], q_own, 0.0) * w_own[:, None] + (
        nbrs.q_aligned * w_nbr[..., None]
    ).sum(1)
    resid = np.empty((x_bar.shape[0], 2, 2))
    resid[:, 0] = q_sum / np.where(lam_q > 0, lam_q, 1.0)[:, None] - x3[:, 0]
    resid[:, 1] = delta_own - t * x3[:, 2]
    diff = nbrs.target_aligned.sum(axis=1) - nbrs.usable.sum(axis=1)[:, None] * x_bar[:, :4]
    x_hat = x_bar + np.matmul(gain, resid).reshape(-1, 6)
    x_hat[:, :4] += consensus_gain * diff
    return x_hat, cov
