"""Ground target motion models (paper section VI: constant velocity, rotating acceleration; lab: a
circle path), plus waypoints. Positions in the world frame, m; velocities m/s."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from swarmctl.config.mission import Circle, ConstantVelocity, RotatingAcceleration, TargetConfig, Waypoints

FloatArray = NDArray[np.float64]


class Target:
    """The target's true state, advanced one period T per :meth:`step`."""

    def __init__(self, cfg: TargetConfig, period_s: float, rng: np.random.Generator) -> None:
        self._cfg = cfg
        self._t = period_s
        self._rng = rng
        self.k = 0
        self.position = np.array(cfg.initial_position, dtype=float)
        motion = cfg.motion
        self._waypoint = 0
        if isinstance(motion, ConstantVelocity):
            self.velocity = np.array(motion.velocity, dtype=float)
        elif isinstance(motion, RotatingAcceleration):
            self.velocity = np.array(motion.initial_velocity, dtype=float)
        elif isinstance(motion, Circle):
            rel = self.position - np.array(motion.center)
            self._angle = float(np.arctan2(rel[1], rel[0]))
            self.velocity = self._circle_velocity(motion)
        else:
            self.velocity = self._waypoint_velocity(motion)

    def _circle_velocity(self, c: Circle) -> FloatArray:
        return c.speed * np.array([-np.sin(self._angle), np.cos(self._angle)])

    def _waypoint_velocity(self, w: Waypoints) -> FloatArray:
        if self._waypoint >= len(w.points):
            return np.zeros(2)
        delta = np.array(w.points[self._waypoint]) - self.position
        dist = float(np.hypot(*delta))
        return np.zeros(2) if dist < 1e-12 else w.speed * delta / dist

    def step(self) -> None:
        """Advance to k+1 with eq. ``dynamic`` (i = 0) or the path's kinematics."""
        t, motion = self._t, self._cfg.motion
        q = self._cfg.process_noise
        if q == 0 and isinstance(motion, ConstantVelocity):
            self.position = self.position + t * self.velocity
            self.k += 1
            return
        noise = self._rng.normal(0.0, np.sqrt(q), 2) if q > 0 else 0.0
        if isinstance(motion, Circle):
            self._angle += motion.speed / motion.radius * t
            self.position = np.array(motion.center) + motion.radius * np.array(
                [np.cos(self._angle), np.sin(self._angle)]
            )
            self.velocity = self._circle_velocity(motion)
        elif isinstance(motion, Waypoints):
            self._step_waypoints(motion)
        else:
            u = np.zeros(2)
            if isinstance(motion, RotatingAcceleration):
                a = 2.0 * np.pi * self.k / motion.period_steps
                u = np.array([-np.sin(a), np.cos(a)]) * motion.magnitude
            self.position = self.position + t * self.velocity
            self.velocity = self.velocity + t * (u + noise)
        self.k += 1

    def _step_waypoints(self, w: Waypoints) -> None:
        budget = w.speed * self._t
        while budget > 0 and self._waypoint < len(w.points):
            goal = np.array(w.points[self._waypoint], dtype=float)
            delta = goal - self.position
            dist = float(np.hypot(*delta))
            if dist > budget:
                self.position = self.position + delta * (budget / dist)
                break
            self.position = goal
            budget -= dist
            self._waypoint += 1
            if w.loop and self._waypoint == len(w.points):
                self._waypoint = 0
        self.velocity = self._waypoint_velocity(w)


def max_speed(cfg: TargetConfig, period_s: float, steps: int) -> float:
    """v_max0 (m/s): the largest noise-free target speed over ``steps`` periods."""
    noiseless = cfg.model_copy(update={"process_noise": 0.0})
    tgt = Target(noiseless, period_s, np.random.default_rng(0))
    best = float(np.hypot(*tgt.velocity))
    for _ in range(steps):
        tgt.step()
        best = max(best, float(np.hypot(*tgt.velocity)))
    return best
