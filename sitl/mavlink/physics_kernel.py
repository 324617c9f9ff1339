"""A numba-compiled twin of :meth:`sitl.mavlink.physics.PointMassSwarm.step` (optional: needs numba).

For a handful of vehicles the numpy model spends its time dispatching ~90 tiny array operations per
physics tick; in lockstep the emulator runs ten ticks per step, so that overhead bounds the real-time
factor. This kernel runs the same equations as explicit per-vehicle loops, operation for operation in
the same order (tests/sitl/test_physics_kernel.py checks it against the numpy model). The numpy model
stays the reference; :class:`~sitl.mavlink.physics.PointMassSwarm` uses this one when numba is there.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from sitl.mavlink.physics import GRAVITY, VEL_GAIN, YAW_GAIN

_PI = math.pi
_TWO_PI = 2.0 * math.pi


@njit(cache=True, inline="always")
def _zn(x: float) -> float:  # pragma: no cover - compiled
    return x if x == x else 0.0


@njit(cache=True, inline="always")
def _clip(x: float, lo: float, hi: float) -> float:  # pragma: no cover - compiled
    # np.clip(x, lo, hi) = minimum(maximum(x, lo), hi), NaN propagating
    if x != x:
        return x
    y = lo if x < lo else x
    return hi if y > hi else y


@njit(cache=True, inline="always")
def _scale(x: float, y: float, limit: float) -> float:  # pragma: no cover - compiled
    # _limit_xy: the factor applied to the horizontal axes (NaN axes count as zero)
    norm = math.hypot(_zn(x), _zn(y))
    if norm > limit:
        return limit / max(norm, 1e-12)
    return 1.0


@njit(cache=True, inline="always")
def _wrap(a: float) -> float:  # pragma: no cover - compiled
    return (a + _PI) % _TWO_PI - _PI


@njit(cache=True)
def step_kernel(
    p,
    v,
    yaw,
    on_ground,
    dt,
    controlled,
    frozen,
    pos_sp,
    vel_sp,
    acc_sp,
    yaw_sp,
    yaw_rate_sp,
    vel_xy,
    vel_up,
    vel_down,
    acc_xy,
    acc_up,
    acc_down,
    gain_xy,
    gain_z,
    yaw_rate_max,
    dist,
    p_out,
    v_out,
    a_out,
    yaw_out,
    rate_out,
    ground_out,
    vel_cmd_out,
):  # pragma: no cover - compiled
    """One tick for every vehicle; writes the new state into the ``*_out`` arrays (same shapes). ``dist`` (n, 2)
    is the horizontal disturbance added to a flying vehicle's acceleration, m/s^2."""
    n = p.shape[0]
    for i in range(n):
        # ---- control(): position -> velocity -> acceleration, per axis
        vc = np.empty(3)
        for k in range(3):
            g = gain_z[i] if k == 2 else gain_xy[i]
            ps = pos_sp[i, k]
            if ps == ps and math.isfinite(ps):
                vc[k] = g * (ps - p[i, k]) + _zn(vel_sp[i, k])
            else:
                vc[k] = vel_sp[i, k]
        s = _scale(vc[0], vc[1], vel_xy[i])
        vc[0] *= s
        vc[1] *= s
        vc[2] = _clip(vc[2], -vel_up[i], vel_down[i])
        acc = np.empty(3)
        for k in range(3):
            if math.isfinite(vc[k]):
                acc[k] = VEL_GAIN * (vc[k] - v[i, k]) + _zn(acc_sp[i, k])
            else:
                acc[k] = acc_sp[i, k]
            if not math.isfinite(acc[k]):
                acc[k] = -VEL_GAIN * v[i, k]
        s = _scale(acc[0], acc[1], acc_xy[i])
        acc[0] *= s
        acc[1] *= s
        acc[2] = _clip(acc[2], -acc_up[i], acc_down[i])
        # ---- step(): motors, ground, integration
        if not controlled[i]:
            acc[0] = 0.0
            acc[1] = 0.0
            acc[2] = GRAVITY
        if on_ground[i] and acc[2] >= 0.0:
            acc[2] = 0.0
        hold = frozen[i] and on_ground[i] and acc[2] >= 0.0
        if hold:
            acc[0] = 0.0
            acc[1] = 0.0
            acc[2] = 0.0
        nv = np.empty(3)
        for k in range(3):
            nv[k] = 0.0 if hold else v[i, k] + acc[k] * dt
        if controlled[i] and not hold:
            nv[0] += dist[i, 0] * dt
            nv[1] += dist[i, 1] * dt
        limit = vel_xy[i] * 1.001 if controlled[i] else np.inf
        s = _scale(nv[0], nv[1], limit)
        nv[0] *= s
        nv[1] *= s
        if controlled[i]:
            nv[2] = _clip(nv[2], -vel_up[i] * 1.001, max(vel_down[i] * 1.001, 0.0))
        for k in range(3):
            p_out[i, k] = p[i, k] + nv[k] * dt
        ground = p_out[i, 2] >= 0.0
        if ground:
            p_out[i, 2] = 0.0
            nv[2] = min(nv[2], 0.0)
        for k in range(3):
            v_out[i, k] = nv[k]
            a_out[i, k] = acc[k]
            vel_cmd_out[i, k] = vc[k]
        ground_out[i] = ground
        # ---- yaw: an absolute yaw if given, else a yaw rate, else keep the heading
        ys = yaw_sp[i]
        if math.isfinite(ys):
            rate = YAW_GAIN * _wrap(ys - yaw[i])
        else:
            rate = _zn(yaw_rate_sp[i])
        if controlled[i] and not hold:
            rate = _clip(rate, -yaw_rate_max[i], yaw_rate_max[i])
        else:
            rate = 0.0
        rate_out[i] = rate
        yaw_out[i] = _wrap(yaw[i] + rate * dt)


@njit(cache=True)
def quiet_tick(
    now, armed, landed, on_ground, contact_since, mode, takeoff, rtl, offboard, sp_time, loss_t_us
):  # pragma: no cover - compiled
    """The state machine's guard: True when no rule of ``Emulator._update_state_machine`` can fire.

    Also does that method's first step, the ground-contact timer update, in place. Conservative: it
    answers False whenever a vehicle is armed on (or touching) the ground, idle with a stale landed
    flag, taking off, returning, or past its offboard timeout; then the full state machine runs.
    """
    quiet = True
    for i in range(armed.shape[0]):
        if on_ground[i]:
            if now < contact_since[i]:
                contact_since[i] = now
        else:
            contact_since[i] = now
        if armed[i]:
            if landed[i] or on_ground[i]:
                quiet = False
            m = mode[i]
            if m == takeoff or m == rtl:
                quiet = False
            elif m == offboard and now - sp_time[i] > loss_t_us[i]:
                quiet = False
        elif landed[i] != on_ground[i]:
            quiet = False
    return quiet


@njit(cache=True)
def quiet_ticks(
    p,
    v,
    yaw,
    on_ground,
    controlled,
    frozen,
    pos_sp,
    vel_sp,
    acc_sp,
    yaw_sp,
    yaw_rate_sp,
    vel_xy,
    vel_up,
    vel_down,
    acc_xy,
    acc_up,
    acc_down,
    gain_xy,
    gain_z,
    yaw_rate_max,
    dist,
    tick0,
    t_us0,
    period_us,
    substeps,
    max_ticks,
    min_due,
    armed,
    landed,
    contact_since,
    mode,
    takeoff,
    rtl,
    offboard,
    sp_time,
    loss_t_us,
    p_out,
    v_out,
    a_out,
    yaw_out,
    rate_out,
    ground_out,
    vel_cmd_out,
):  # pragma: no cover - compiled
    """Up to ``max_ticks`` physics ticks with constant setpoints, as long as nothing else happens.

    Each tick is :func:`step_kernel` then :func:`quiet_tick`, exactly as ``Emulator._do_tick`` runs
    them one by one; the batch ends after the first tick that is not quiet, reaches ``min_due`` (a
    stream is due: the caller sends it), or ends a step period (the caller sends the step's
    messages). Returns (ticks run, simulated time µs after the last one, whether it was quiet); the
    state after the last tick is in the ``*_out`` arrays.
    """
    pa, va, ya, ga = p.copy(), v.copy(), yaw.copy(), on_ground.copy()
    t_prev = t_us0
    for j in range(max_ticks):
        tick = tick0 + j + 1
        step = tick // substeps
        sub = tick - step * substeps
        now = step * period_us + (sub * period_us) // substeps
        step_kernel(
            pa,
            va,
            ya,
            ga,
            (now - t_prev) / 1e6,
            controlled,
            frozen,
            pos_sp,
            vel_sp,
            acc_sp,
            yaw_sp,
            yaw_rate_sp,
            vel_xy,
            vel_up,
            vel_down,
            acc_xy,
            acc_up,
            acc_down,
            gain_xy,
            gain_z,
            yaw_rate_max,
            dist,
            p_out,
            v_out,
            a_out,
            yaw_out,
            rate_out,
            ground_out,
            vel_cmd_out,
        )
        quiet = quiet_tick(
            now, armed, landed, ground_out, contact_since, mode, takeoff, rtl, offboard, sp_time, loss_t_us
        )
        if not quiet or now >= min_due or sub == 0 or j == max_ticks - 1:
            return j + 1, now, quiet
        pa[:] = p_out
        va[:] = v_out
        ya[:] = yaw_out
        ga[:] = ground_out
        t_prev = now
    return 0, t_prev, True
