"""Vectorised point-mass multicopter model with PX4-like cascaded position/velocity control.

All arrays have the vehicle on axis 0. Positions are NED metres relative to each vehicle's own home
(its local origin), velocities m/s, accelerations m/s^2 (kinematic: gravity already compensated, so
zero means hover), yaw radians from north. Integration is semi-implicit Euler; the ground is z = 0.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

GRAVITY = 9.80665  # m/s^2
VEL_GAIN = 3.0  # 1/s, velocity loop gain (emulator choice; PX4's MPC_XY_VEL_P_ACC is similar in effect)
YAW_GAIN = 2.8  # 1/s, PX4 MC_YAW_P default


@dataclass
class Limits:
    """Per-vehicle controller limits and gains, each shape (n,)."""

    vel_xy: np.ndarray  # m/s, maximum horizontal speed
    vel_up: np.ndarray  # m/s, maximum climb rate
    vel_down: np.ndarray  # m/s, maximum descent rate
    acc_xy: np.ndarray  # m/s^2, maximum horizontal acceleration
    acc_up: np.ndarray  # m/s^2, maximum upward acceleration
    acc_down: np.ndarray  # m/s^2, maximum downward acceleration
    pos_gain_xy: np.ndarray  # 1/s
    pos_gain_z: np.ndarray  # 1/s
    yaw_rate: np.ndarray  # rad/s, maximum yaw rate


def _zero_nan(x: np.ndarray) -> np.ndarray:
    """NaN -> 0 (cheaper than np.nan_to_num, which also handles infinities we never have)."""
    return np.where(x == x, x, 0.0)


def wrap_pi(angle: np.ndarray) -> np.ndarray:
    """Wrap angles to [-pi, pi)."""
    return (angle + np.pi) % (2.0 * np.pi) - np.pi


def _limit_xy(vec: np.ndarray, limit: np.ndarray) -> np.ndarray:
    """Scale the horizontal part of (n,3) ``vec`` so its norm is at most ``limit``; NaN axes stay NaN."""
    x = _zero_nan(vec[:, 0])
    y = _zero_nan(vec[:, 1])
    norm = np.hypot(x, y)
    scale = np.where(norm > limit, limit / np.maximum(norm, 1e-12), 1.0)
    out = vec.copy()
    out[:, 0] *= scale
    out[:, 1] *= scale
    return out


def _kernel() -> Callable[..., None] | None:
    """The compiled twin of :meth:`PointMassSwarm.step` (None without numba)."""
    try:
        from sitl.mavlink.physics_kernel import step_kernel
    except ImportError:
        return None
    return step_kernel  # type: ignore[no-any-return]


class PointMassSwarm:
    """State of n point-mass vehicles and their controllers.

    ``engine``: ``numpy`` (the reference), ``compiled`` (:mod:`sitl.mavlink.physics_kernel`, needs
    numba) or ``auto`` (compiled when numba is installed); both give the same numbers.
    """

    def __init__(self, n: int, yaw: np.ndarray | None = None, engine: str = "auto") -> None:
        if engine not in ("auto", "numpy", "compiled"):
            raise ValueError(f"engine must be auto, numpy or compiled, got {engine!r}")
        self._kernel = None if engine == "numpy" else _kernel()
        if engine == "compiled" and self._kernel is None:
            raise ImportError("the compiled physics needs numba (pip install 'swarmctl[fast]')")
        self.n = n
        self.p = np.zeros((n, 3))
        self.v = np.zeros((n, 3))
        self.a = np.zeros((n, 3))  # acceleration applied in the last step
        self.yaw = np.zeros(n) if yaw is None else wrap_pi(np.asarray(yaw, dtype=np.float64).copy())
        self.yaw_rate = np.zeros(n)
        self.on_ground = np.ones(n, dtype=bool)
        self.disturbance: np.ndarray | None = None
        """(n, 2) north/east m/s^2 added to a flying vehicle's acceleration, held until changed (None: none);
        it is not part of ``a``, the controller's acceleration."""
        self._calm = np.zeros((n, 2))
        if self._kernel is not None:
            self._warm_up()

    def _warm_up(self) -> None:
        """Load the compiled kernel now (a few hundred ms from numba's cache), not in the first tick."""
        one = PointMassSwarm(1, engine="numpy")
        one._kernel = self._kernel
        lim = Limits(*(np.ones(1) for _ in range(9)))
        nan3 = np.full((1, 3), np.nan)
        one.step(0.01, np.ones(1, dtype=bool), np.zeros(1, dtype=bool), nan3, nan3, nan3, np.full(1, np.nan),
                 np.zeros(1), lim)

    def control(
        self,
        pos_sp: np.ndarray,
        vel_sp: np.ndarray,
        acc_sp: np.ndarray,
        limits: Limits,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Acceleration command and the velocity setpoint actually tracked, both (n,3).

        Per axis: a finite position setpoint is tracked with the velocity setpoint as feed-forward,
        else a finite velocity setpoint, else the acceleration setpoint; acceleration setpoints are
        always feed-forward. An axis with nothing at all is braked to zero velocity.
        """
        gains = np.stack([limits.pos_gain_xy, limits.pos_gain_xy, limits.pos_gain_z], axis=1)
        pos_ok = np.isfinite(pos_sp)
        vel_cmd = np.where(
            pos_ok, gains * (np.where(pos_ok, pos_sp, 0.0) - self.p) + _zero_nan(vel_sp), vel_sp
        )
        vel_cmd = _limit_xy(vel_cmd, limits.vel_xy)
        vel_cmd[:, 2] = np.clip(vel_cmd[:, 2], -limits.vel_up, limits.vel_down)  # NaN passes through
        vel_ok = np.isfinite(vel_cmd)
        acc = np.where(
            vel_ok, VEL_GAIN * (np.where(vel_ok, vel_cmd, 0.0) - self.v) + _zero_nan(acc_sp), acc_sp
        )
        acc = np.where(np.isfinite(acc), acc, -VEL_GAIN * self.v)
        acc = _limit_xy(acc, limits.acc_xy)
        acc[:, 2] = np.clip(acc[:, 2], -limits.acc_up, limits.acc_down)
        return acc, vel_cmd

    def step(
        self,
        dt: float,
        controlled: np.ndarray,
        frozen: np.ndarray,
        pos_sp: np.ndarray,
        vel_sp: np.ndarray,
        acc_sp: np.ndarray,
        yaw_sp: np.ndarray,
        yaw_rate_sp: np.ndarray,
        limits: Limits,
    ) -> np.ndarray:
        """Advance every vehicle by ``dt`` seconds; returns the tracked velocity setpoint (n,3).

        ``controlled`` (n,) selects vehicles whose motors run (armed, not terminated); the others fall
        under gravity. ``frozen`` (n,) marks vehicles held by ground friction (landed and not climbing).
        """
        if self._kernel is not None:
            return self._step_compiled(
                dt, controlled, frozen, pos_sp, vel_sp, acc_sp, yaw_sp, yaw_rate_sp, limits
            )
        acc, vel_cmd = self.control(pos_sp, vel_sp, acc_sp, limits)
        gravity = np.array([0.0, 0.0, GRAVITY])
        acc = np.where(controlled[:, None], acc, gravity[None, :])
        # Standing on the ground: the ground reaction cancels any downward acceleration.
        resting = self.on_ground & (acc[:, 2] >= 0.0)
        acc[resting, 2] = 0.0
        hold = frozen & self.on_ground & (acc[:, 2] >= 0.0)
        acc[hold, :] = 0.0

        v = self.v + acc * dt
        if self.disturbance is not None:
            v[:, :2] += np.where((controlled & ~hold)[:, None], self.disturbance * dt, 0.0)
        v[hold, :] = 0.0
        # Speed limits apply to powered flight only (a free fall is not limited).
        limited = _limit_xy(v, np.where(controlled, limits.vel_xy * 1.001, np.inf))
        limited[:, 2] = np.where(
            controlled,
            np.clip(limited[:, 2], -limits.vel_up * 1.001, np.maximum(limits.vel_down * 1.001, 0.0)),
            v[:, 2],
        )
        v = limited
        p = self.p + v * dt
        ground = p[:, 2] >= 0.0
        p[ground, 2] = 0.0
        v[ground, 2] = np.minimum(v[ground, 2], 0.0)
        self.p = p
        self.v = v
        self.a = acc
        self.on_ground = ground

        # Yaw: track an absolute yaw if given, else a yaw rate, else keep the heading.
        yaw_ok = np.isfinite(yaw_sp)
        rate = np.where(
            yaw_ok,
            YAW_GAIN * wrap_pi(np.where(yaw_ok, yaw_sp, 0.0) - self.yaw),
            _zero_nan(yaw_rate_sp),
        )
        rate = np.where(controlled & ~hold, np.clip(rate, -limits.yaw_rate, limits.yaw_rate), 0.0)
        self.yaw_rate = rate
        self.yaw = wrap_pi(self.yaw + rate * dt)
        return vel_cmd

    def _step_compiled(self, dt: float, controlled: np.ndarray, frozen: np.ndarray, pos_sp: np.ndarray,
                       vel_sp: np.ndarray, acc_sp: np.ndarray, yaw_sp: np.ndarray, yaw_rate_sp: np.ndarray,
                       limits: Limits) -> np.ndarray:
        n = self.n
        p, v, a, vel_cmd = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3))
        yaw, rate, ground = np.empty(n), np.empty(n), np.empty(n, dtype=bool)
        assert self._kernel is not None
        self._kernel(self.p, self.v, self.yaw, self.on_ground, float(dt), controlled, frozen, pos_sp, vel_sp,
                     acc_sp, yaw_sp, yaw_rate_sp, limits.vel_xy, limits.vel_up, limits.vel_down,
                     limits.acc_xy, limits.acc_up, limits.acc_down, limits.pos_gain_xy, limits.pos_gain_z,
                     limits.yaw_rate, self.wind(), p, v, a, yaw, rate, ground, vel_cmd)
        self.p, self.v, self.a, self.yaw, self.yaw_rate, self.on_ground = p, v, a, yaw, rate, ground
        return vel_cmd

    def wind(self) -> np.ndarray:
        """:attr:`disturbance` as the compiled kernels take it: (n, 2), zeros for none."""
        return self._calm if self.disturbance is None else self.disturbance

    def attitude(self) -> tuple[np.ndarray, np.ndarray]:
        """Roll and pitch (rad) a multicopter needs for the current acceleration (zero at rest)."""
        ax, ay = self.a[:, 0], self.a[:, 1]
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        forward = c * ax + s * ay
        right = -s * ax + c * ay
        roll = np.arctan2(right, GRAVITY)
        pitch = -np.arctan2(forward, GRAVITY)
        return roll, pitch
