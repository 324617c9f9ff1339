"""The simulated world: vehicles, the target, private odometry frames and the sensors.

One :class:`World` advances every vehicle with eq. ``dynamic`` and measures what each agent may know.
The ground truth stays here; :meth:`World.sense` returns only sensor data.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from swarmctl.config.mission import Mission
from swarmctl.config.vehicle import VehicleProfile
from swarmctl.core.agent import Measurements

from . import dynamics, sensors
from .faults import Faults, fault_rng
from .sensors import bypass_rng
from .target import Target

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Draws:
    """What a world takes from its random streams, and where its target goes, over the next S steps:
    the compiled headless loop (:mod:`swarmctl.fast.rollout`) gets them in one piece. Drawing S steps
    at once gives the same numbers as S draws of one step.

    Attributes
    ----------
    sense : (S, n, 4 + D') float
        Per step: odometry (2), detection (2) and range noise of the graph's own D' slots, m.
    bypass : (S, n, D - D') float
        Range noise of the bypass slots, m.
    accel : (S, n, 2) float
        Process noise w, m/s^2 (zeros when Q_i = 0).
    target_p, target_v : (S, 2) float
        The target's position (m) and velocity (m/s) at each step, world frame.
    """

    sense: FloatArray
    bypass: FloatArray
    accel: FloatArray
    target_p: FloatArray
    target_v: FloatArray


def noise_applied(mission: Mission, *, sensors_by: str, vehicles_by: str | None) -> dict[str, dict[str, Any]]:
    """metrics.json's ``noise``: each of the mission's noise models and who applied it.

    ``sensors_by`` applied the range and camera noise (std m); ``vehicles_by`` the odometry noise
    (std m per step, on each displacement delta_i,k) and the process noise w (variance Q_i,
    (m/s^2)^2), or None when the vehicles are real firmware: their odometry is their own estimator's
    and their disturbances their simulator's, and the mission's figures were not applied (null).
    """
    s, q = mission.sensors, mission.world.process_noise
    own = "autopilot"
    return {
        "odometry": {"std_m": s.odometry_noise if vehicles_by else None, "applied_by": vehicles_by or own},
        "process": {"q": q if vehicles_by else None, "applied_by": vehicles_by or own},
        "range": {"std_m": s.range_noise, "applied_by": sensors_by},
        "camera": {"std_m": s.target_noise, "applied_by": sensors_by},
    }


class World:
    """Ground truth and sensors of one mission at period T.

    Attributes
    ----------
    position, velocity : (n, 2) float
        True horizontal state, world frame, m and m/s.
    altitude : (n,) float
        Flight altitude, m.
    target : Target
    visible : (n,) bool
        Whether each camera saw the target at the last :meth:`sense`.
    """

    def __init__(self, mission: Mission, profile: VehicleProfile, rng: np.random.Generator) -> None:
        self.mission = mission
        self.profile = profile
        n = mission.vehicles.count
        self.n = n
        self.k = 0
        self.period_s = mission.period
        streams = rng.spawn(4)
        self._rng_dyn, self._rng_sense, self._rng_target, rng_setup = streams
        self.altitude = mission.altitudes(profile.altitude)
        self._p3 = np.column_stack([np.array(mission.vehicles.initial_positions, dtype=float), self.altitude])
        self.velocity = np.zeros((n, 2))
        spread = mission.world.origin_spread
        self.origin = rng_setup.uniform(-spread, spread, (n, 2))
        self.target = Target(mission.target, mission.period, self._rng_target)
        table = mission.slots()
        self.nbr, self.nbr_used = table.ids, table.used
        self._primary_slots = table.primary_slots
        obstacles = mission.world.obstacles
        self._centers = np.array([o.center for o in obstacles], dtype=float).reshape(-1, 2)
        self._radii = np.array([o.radius for o in obstacles], dtype=float)
        self._odom_prev = self.odometry()
        self.visible = np.zeros(n, dtype=bool)
        s = mission.sensors
        d_slots = self._primary_slots
        self._noise_shape = (n, 4 + d_slots)
        self._noise_scale = np.array(
            [s.odometry_noise] * 2 + [s.target_noise] * 2 + [s.range_noise] * d_slots
        )
        # The bypass edges' range noise has its own stream: the graph's own edges see the same noise
        # with or without them.
        self._rng_bypass = bypass_rng(mission.seed)
        self._bypass_shape = (n, self.nbr.shape[1] - d_slots)
        self._footprint2 = sensors.footprint_radius(self.altitude, s.camera_fov_deg) ** 2
        self.kind = mission.controller.setpoint or profile.setpoint
        # The proximity sensor sees twice as far as d_safe, so that closing speeds are known in time.
        col = mission.controller.collision
        self._collision_reach = 2.0 * col.d_safe if col else None
        self.faults = Faults(mission, fault_rng(mission.seed))
        self.alive: NDArray[np.bool_] | None = None
        """(n,) vehicles in the world at the last sense (None: all)."""

    @property
    def time_s(self) -> float:
        return self.k * self.period_s

    @property
    def position(self) -> FloatArray:
        """(n, 2) true horizontal positions, world frame, m (a view)."""
        return self._p3[:, :2]

    def position3(self) -> FloatArray:
        """(n, 3) positions with altitude, world frame, m (the world's own buffer: do not modify)."""
        return self._p3

    def odometry(self) -> FloatArray:
        """Each vehicle's position in its own private odometry frame (n, 2), m."""
        return self.position - self.origin

    @property
    def collision_reach(self) -> float | None:
        """How far the proximity sensor sees, m (None: the mission has no collision term)."""
        return self._collision_reach

    def odometry_previous(self) -> FloatArray:
        """(n, 2) the odometry positions at the last sense, m (the world's own buffer: the compiled
        headless loop advances it in place)."""
        return self._odom_prev

    def camera_and_obstacles(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """The squared camera footprint radii (n,), m^2, and the obstacles' centres (M, 2) and radii (M,), m."""
        return self._footprint2, self._centers, self._radii

    def occluded(self) -> NDArray[np.bool_] | None:
        """(n,) vehicles inside an occlusion window now (None: no window is defined)."""
        return self.faults.occluded(self.time_s)

    def sense(self) -> Measurements:
        """What every agent measures at step k (eq. ``measurements``)."""
        # One draw per step for every sensor keeps the stream reproducible whatever is visible.
        noise = self._rng_sense.standard_normal(self._noise_shape) * self._noise_scale
        shift = self.faults.origin_shift(self.time_s)
        if shift is not None:  # a reset of the odometry frame: the next displacement carries the jump
            self.origin = self.origin - shift
        odom = self.odometry()
        delta = odom - self._odom_prev + noise[:, 0:2]
        self._odom_prev = odom
        lost = self.faults.odometry_lost(self.time_s)
        if lost is not None:
            delta = np.where(lost[:, None], np.nan, delta)
        p3 = self._p3
        range_noise = noise[:, 4:]
        if self._bypass_shape[1]:
            extra = self._rng_bypass.standard_normal(self._bypass_shape) * self.mission.sensors.range_noise
            range_noise = np.hstack([range_noise, extra])
        d = self.faults.ranges(sensors.ranges(p3, self.nbr, self.nbr_used, range_noise), self.time_s)
        self.alive = self.faults.alive(self.time_s)
        if self.alive is not None:  # a lost vehicle neither ranges nor is ranged, nor flies odometry
            d = np.where(self.alive[:, None] & self.alive[self.nbr], d, np.nan)
            delta = np.where(self.alive[:, None], delta, np.nan)
        p0 = self.target.position
        rel = self.position - p0[None, :]
        self.visible = sensors.sees(
            rel, self._footprint2, self.position, p0, self._centers, self._radii, self.occluded()
        )
        if self.alive is not None:
            self.visible = self.visible & self.alive
        prox = sensors.proximity(p3, self._collision_reach) if self._collision_reach else None
        return Measurements(
            delta=delta,
            ranges=d,
            target=np.where(self.visible[:, None], self.faults.detections(rel + noise[:, 2:4], self.time_s), np.nan),
            target_valid=self.visible,
            proximity=prox,
        )

    def draws(self, steps: int) -> Draws:
        """The next ``steps`` steps' noise and target path, drawn now (the streams and the target move
        on as if those steps had been sensed and flown). Only for a world without faults."""
        sense = self._rng_sense.standard_normal((steps, *self._noise_shape)) * self._noise_scale
        if self._bypass_shape[1]:
            bypass = self._rng_bypass.standard_normal((steps, *self._bypass_shape)) * self.mission.sensors.range_noise
        else:
            bypass = np.zeros((steps, self.n, 0))
        q = self.mission.world.process_noise
        accel = self._rng_dyn.normal(0.0, np.sqrt(q), (steps, self.n, 2)) if q > 0 else np.zeros((steps, self.n, 2))
        tp, tv = np.empty((steps, 2)), np.empty((steps, 2))
        for s in range(steps):
            tp[s], tv[s] = self.target.position, self.target.velocity
            self.target.step()
        return Draws(sense=sense, bypass=bypass, accel=accel, target_p=tp, target_v=tv)

    def step(self, setpoint: FloatArray) -> None:
        """Apply the setpoints (n, 2) of ``self.kind`` for one period and advance the target."""
        q = self.mission.world.process_noise
        noise = self._rng_dyn.normal(0.0, np.sqrt(q), (self.n, 2)) if q > 0 else None
        frozen = None if self.alive is None else ~self.alive
        before = self._p3[:, :2].copy() if frozen is not None and frozen.any() else None
        self._p3[:, :2], self.velocity = dynamics.step(
            self.position,
            self.velocity,
            setpoint,
            kind=self.kind,
            period_s=self.period_s,
            substeps=self.mission.world.substeps,
            max_speed=self.profile.max_speed,
            max_accel=self.profile.max_accel,
            time_constant_s=self.profile.velocity_time_constant,
            accel_noise=noise,
        )
        if before is not None and frozen is not None:  # a lost vehicle stopped dead where it was
            self.velocity[frozen] = 0.0
            self._p3[frozen, :2] = before[frozen]
        self.target.step()
        self.k += 1
