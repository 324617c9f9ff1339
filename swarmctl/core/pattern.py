"""Circular formation pattern: the coupled oscillator (eq. ``oscillator``) and the desired position,
velocity and acceleration relative to the target (eqs. ``desired_pos``, ``desired_vel``, ``desired_acc``).

Phases theta are in rad, measured from the x axis of the common orientation. Arrays have a leading
batch axis B; the phase table has one column per vehicle of the swarm (N).

Deviation (docs/algorithm.md): the paper sums over the sensing graph's neighbours (``topology``).
With its gains K_l = 1 (l < n), K_n = -1 on the ring of four this settles into a two-cluster state
(two vehicles share a phase and collide), so by default every agent couples to every phase it knows
(``complete``), learnt by relaying (id, theta, step) tables; a relayed phase that is h steps old is
extrapolated by h * delta_theta, its nominal advance.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


def circling_speed(radius_m: float, phase_step_rad: float, period_s: float) -> float:
    """v_c (m/s) from 2 rho sin(delta_theta / 2) = T v_c."""
    return 2.0 * radius_m * abs(np.sin(0.5 * phase_step_rad)) / period_s


def default_coupling(n: int) -> FloatArray:
    """The paper's gains (n,): K_l = 1 for l < n, K_n = -1.

    Exception: for n = 2 the rule gives sin(x) - sin(2x)/2, which has no linear term at synchrony
    (x = 0), so two vehicles that start close stay together for minutes; K_2 = 0 there.
    """
    return coupling_rows(np.array([n]), n)[0]


def coupling_rows(active: NDArray[np.int64], n_max: int) -> FloatArray:
    """Default gains per agent (B, n_max) when agent b sees ``active[b]`` phases (itself included).

    K_l = 1 for l < n_b, K_{n_b} = -1 (0 when n_b = 2), 0 beyond: the rule of the paper applied to
    the n it sees, so that the pattern re-spreads when vehicles leave or join.
    """
    harmonic = np.arange(1, n_max + 1)[None, :]
    nb = active[:, None]
    last = np.where(nb > 2, -1.0, 0.0)
    return np.where(harmonic < nb, 1.0, np.where(harmonic == nb, last, 0.0))


def advance(
    theta: FloatArray,
    others: FloatArray,
    weights: FloatArray,
    gains: FloatArray,
    *,
    phase_step_rad: float,
    period_s: float,
) -> FloatArray:
    """Eq. ``oscillator``: theta_i,k+1 = theta_i,k + dtheta + T sum_j sum_l K_l a_ij / l sin(l (theta_i - theta_j)).

    Parameters
    ----------
    theta : (B,) float
        Own phases theta_i,k, rad.
    others : (B, N) float
        The phases theta_j,k each agent uses (any value where the weight is 0), rad.
    weights : (B, N) float
        a_ij of the phase graph, 0 for unknown, stale or own entries.
    gains : (B, L) or (L,) float
        K_1..K_L.

    Returns
    -------
    (B,) float
        theta_i,k+1 wrapped to [0, 2 pi).
    """
    gains = np.broadcast_to(gains, (theta.shape[0], gains.shape[-1]))
    harmonics = np.arange(1, gains.shape[1] + 1, dtype=float)
    diff = theta[:, None] - others
    s = np.sin(diff[:, :, None] * harmonics[None, None, :])
    coupling = np.einsum("bj,bl,bjl->b", weights, gains / harmonics[None, :], s)
    return np.mod(theta + phase_step_rad + period_s * coupling, 2.0 * np.pi)


def desired(
    theta: FloatArray, *, radius_m: float, phase_step_rad: float, period_s: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Desired state of vehicles relative to the target for phases theta (...,).

    Returns p* = rho [cos, sin] (eq. ``desired_pos``, m), v* = (p*_k+1 - p*_k) / T with
    theta_k+1 = theta_k + dtheta (eq. ``desired_vel``, m/s), and u* = (R_dtheta - I) v* / T
    (eq. ``desired_acc``, m/s^2), each of shape (..., 2).
    """
    # A plane vector is a complex number here: R_dtheta is a product with exp(i dtheta).
    step = (np.exp(1j * phase_step_rad) - 1.0) / period_s
    p = radius_m * np.exp(1j * np.asarray(theta, dtype=float))
    v = p * step
    u = v * step
    return as_vectors(p), as_vectors(v), as_vectors(u)


def as_vectors(z: NDArray[np.complex128]) -> FloatArray:
    """View complex numbers (...,) as plane vectors (..., 2) [real, imag] without copying."""
    z = np.ascontiguousarray(z)
    return z.view(np.float64).reshape(*z.shape, 2)


def spread_error(theta: FloatArray) -> float:
    """Largest deviation (rad) of the sorted phase gaps of (n,) phases from 2 pi / n."""
    n = theta.shape[0]
    if n < 2:
        return 0.0
    t = np.sort(np.mod(theta, 2.0 * np.pi))
    gaps = np.diff(np.concatenate([t, t[:1] + 2.0 * np.pi]))
    return float(np.max(np.abs(gaps - 2.0 * np.pi / n)))
