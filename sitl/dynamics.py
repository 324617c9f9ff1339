"""Vehicle dynamics: the discrete double integrator of eq. ``dynamic`` over a vehicle axis (n, 2),
in the horizontal plane of the world frame (m, m/s, m/s^2)."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


def clamp_norm(x: FloatArray, bound: float) -> FloatArray:
    """Scale rows of x (n, 2) down to norm <= bound."""
    if np.abs(x).max(initial=0.0) * 1.4142135623730951 <= bound:   # every row surely inside: skip the norms
        return x
    norm = np.hypot(x[:, 0], x[:, 1])
    return x * (bound / np.maximum(norm, bound))[:, None]


def step(
    position: FloatArray,
    velocity: FloatArray,
    setpoint: FloatArray,
    *,
    kind: str,
    period_s: float,
    substeps: int,
    max_speed: float,
    max_accel: float,
    time_constant_s: float,
    accel_noise: FloatArray | None,
) -> tuple[FloatArray, FloatArray]:
    """Advance every vehicle by one period T.

    With ``substeps == 1`` and an acceleration setpoint this is exactly eq. ``dynamic``:
    p += T v, v += T (u + w). A velocity setpoint is tracked first-order with time constant tau
    (exact for a held setpoint while the acceleration limit is not reached), like a PX4 velocity loop.
    ``accel_noise`` (n, 2) is w, m/s^2, held over the period (None: no noise).
    """
    dt = period_s / substeps
    gain = (1.0 - math.exp(-dt / time_constant_s)) / dt
    p, v = position, velocity
    for _ in range(substeps):
        a = setpoint if kind == "acceleration" else gain * (setpoint - v)
        a = clamp_norm(a, max_accel)
        p = p + dt * v
        v = clamp_norm(v + dt * (a if accel_noise is None else a + accel_noise), max_speed)
    return p, v
