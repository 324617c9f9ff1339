"""A mission's world behind the emulator: the target, the swarm sensors and the ground truth.

:class:`WorldSensors` is the emulator's swarm sensor hook (:mod:`sitl.mavlink.sensing`) for a mission:
it owns the target (:class:`sitl.target.Target`), draws the sensor noise and applies the sensor
models of :mod:`sitl.sensors` exactly as :class:`sitl.world.World` does, and records what the
metrics need (true positions, velocities, the target, visibility) at every step period.

Frames: mission world x is NED north, y is NED east, altitude is -z (the ground is z = 0); the
emulator spawns vehicle i at ``initial_positions[i]`` (its home, the origin of its local NED frame).

The mission clock (target motion, occlusion windows) starts at the first step period in which every
vehicle is armed in Offboard, i.e. when the swarm takes control; until then the target waits at its
initial position. From that step on, the noise comes from the same generators, in the same order, as
a headless run of the mission with the same seed (:func:`swarmctl.runtime.sim.seeds`), so a lockstep
flight sees the headless run's range and camera noise.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from sitl import sensors
from sitl.faults import Faults, fault_rng
from sitl.mavlink.config import ClockMode, EmulatorConfig, PortLayout, VehicleProfile
from sitl.mavlink.px4 import Mode
from sitl.mavlink.sensing import SwarmSensorFrame
from sitl.target import Target
from swarmctl.config.mission import Mission
from swarmctl.config.vehicle import VehicleProfile as Airframe
from swarmctl.core import graph
from swarmctl.runtime.sim import seeds

FloatArray = NDArray[np.float64]


class _Vehicles(Protocol):
    """What the provider reads from the emulator it is attached to (``sitl.mavlink.Emulator``)."""

    def vehicle(self, i: int) -> Any: ...

    def velocities(self) -> np.ndarray: ...


def emulator_config(
    mission: Mission, airframe: Airframe, *, ports: PortLayout, clock: ClockMode, **kwargs: Any
) -> EmulatorConfig:
    """The emulator for a mission: one vehicle per ``initial_positions`` entry (x north, y east),
    sysids 1..n, the mission period as step period and the vehicle profile's limits as airframe caps."""
    n = mission.vehicles.count
    caps = VehicleProfile(max_speed_xy=airframe.max_speed, max_acc_xy=airframe.max_accel)
    return EmulatorConfig(
        spawn_world=tuple((float(x), float(y)) for x, y in mission.vehicles.initial_positions),
        ports=ports,
        clock=clock,
        step_period_s=mission.period,
        profiles=(caps,) * n,
        **kwargs,
    )


class WorldSensors:
    """Swarm sensor provider and ground-truth recorder of one mission (see the module docstring).

    Parameters
    ----------
    mission, airframe
        The validated mission and its vehicle profile.
    """

    def __init__(self, mission: Mission, airframe: Airframe) -> None:
        self.mission = mission
        self.n = mission.vehicles.count
        self.period_s = mission.period
        # The same split as World: (dynamics, sensing, target, setup) from the world generator.
        _, self._rng_sense, rng_target, rng_setup = seeds(mission.seed)[0].spawn(4)
        self._rng_idle = rng_setup.spawn(1)[0]  # noise before the mission starts: leaves the others untouched
        self.target = Target(mission.target, mission.period, rng_target)
        self.faults = Faults(mission, fault_rng(mission.seed))
        self.nbr, _, self.used = graph.neighbour_table(mission.adjacency())
        obstacles = mission.world.obstacles
        self._centers = np.array([o.center for o in obstacles], dtype=float).reshape(-1, 2)
        self._radii = np.array([o.radius for o in obstacles], dtype=float)
        self._peers = [[int(j) for j in row] for row in self.nbr]
        self._target_std = np.full(self.n, mission.sensors.target_noise)
        self._no_velocity = np.full((self.n, 3), np.nan)
        self._emulator: _Vehicles | None = None
        self.start_step: int | None = None
        """Emulator step at which the mission clock started (None: not yet)."""
        self._rows: list[tuple[Any, ...]] = []

    def attach(self, emulator: _Vehicles) -> None:
        """Read modes and velocities from ``emulator``; without it the mission starts at the first period."""
        self._emulator = emulator

    def _swarm_in_control(self) -> bool:
        emu = self._emulator
        if emu is None:
            return True
        for i in range(self.n):
            state = emu.vehicle(i)
            if not state.armed or state.mode != Mode.OFFBOARD:
                return False
        return True

    def sense(self, step: int, positions_world: np.ndarray) -> SwarmSensorFrame:
        """Sensor frame of emulator step ``step`` from the true positions (n, 3), world NED, m."""
        if self.start_step is None and self._swarm_in_control():
            self.start_step = step
        k = -1 if self.start_step is None else step - self.start_step
        while self.target.k < k:
            self.target.step()
        s = self.mission.sensors
        rng = self._rng_sense if k >= 0 else self._rng_idle
        # One draw per step, shaped as World.sense's (its odometry columns stay unused: the
        # autopilot's odometry is the emulator's exact state).
        noise = rng.standard_normal((self.n, 4 + self.nbr.shape[1]))
        p = np.asarray(positions_world, dtype=np.float64)
        xy = p[:, :2]
        p3 = p.copy()
        p3[:, 2] = -p[:, 2]  # altitude up, as World.position3 (only differences of it matter)
        alt = p3[:, 2]
        d = sensors.ranges(p3, self.nbr, self.used, s.range_noise * noise[:, 4:])
        if k >= 0:
            d = self.faults.ranges(d, k * self.period_s)
        p0 = self.target.position.copy()
        visible = sensors.visible(
            xy, alt, p0, s.camera_fov_deg, self._centers, self._radii, self.faults.occluded(k * self.period_s)
        )
        rel = np.empty((self.n, 3))
        rel[:, :2] = p0[None, :] - xy - s.target_noise * noise[:, 2:4]  # minus the headless q_i0 noise
        rel[:, 2] = alt  # the target is on the ground, z = 0
        if k >= 0:
            # the camera vector points at the target (p_0 - p_i): a false one is off by the same bias
            rel = self.faults.detections(rel, k * self.period_s)
        std = s.range_noise
        ranges = [
            [(j, r, std) for j, r in zip(peers, row, strict=True) if r == r]  # NaN: slot unused
            for peers, row in zip(self._peers, d.tolist(), strict=True)
        ]
        vel = self._emulator.velocities() if self._emulator is not None else self._no_velocity
        self._rows.append((step, k, p3, vel, p0, self.target.velocity.copy(), visible))
        return SwarmSensorFrame(
            ranges=ranges, target_ned=rel, target_valid=visible, target_std=self._target_std
        )

    def truth(self) -> dict[str, np.ndarray]:
        """Per emulator step: ``step`` (S,), ``mission_step`` (S,; -1 before the start), ``p``/``v`` (S, n, 3)
        world NED m and m/s, ``p0``/``v0`` (S, 2) target world x/y, ``visible`` (S, n)."""
        n = self.n
        if not self._rows:
            return {
                "step": np.zeros(0, dtype=np.int64),
                "mission_step": np.zeros(0, dtype=np.int64),
                "p": np.zeros((0, n, 3)),
                "v": np.zeros((0, n, 3)),
                "p0": np.zeros((0, 2)),
                "v0": np.zeros((0, 2)),
                "visible": np.zeros((0, n), dtype=bool),
            }
        cols = list(zip(*self._rows, strict=True))
        p = np.stack(cols[2])
        p[..., 2] *= -1.0  # the rows keep altitude up; the truth is world NED
        return {
            "step": np.array(cols[0], dtype=np.int64),
            "mission_step": np.array(cols[1], dtype=np.int64),
            "p": p,
            "v": np.stack(cols[3]),
            "p0": np.stack(cols[4]),
            "v0": np.stack(cols[5]),
            "visible": np.stack(cols[6]),
        }

    def save_truth(self, path: Path) -> None:
        """Write :meth:`truth` (plus ``period_s``) as an ``.npz`` file, atomically."""
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez(tmp, period_s=np.array(self.period_s), **self.truth())
        os.replace(tmp, path)


def load_truth(path: Path) -> dict[str, np.ndarray]:
    """Read a file written by :meth:`WorldSensors.save_truth`."""
    with np.load(path) as data:
        return {k: data[k] for k in data.files}
