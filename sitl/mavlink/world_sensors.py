"""A mission's world behind the emulator: the target, the swarm sensors and the ground truth.

:class:`WorldSensors` is the emulator's swarm sensor hook (:mod:`sitl.mavlink.sensing`) for a mission:
it owns the target (:class:`sitl.target.Target`), draws the sensor noise and applies the sensor
models of :mod:`sitl.sensors` exactly as :class:`sitl.world.World` does, and records what the
metrics need (true positions, velocities, the target, visibility) at every step period.

Frames: mission world x is NED north, y is NED east, altitude is -z (the ground is z = 0); the
emulator spawns vehicle i at ``initial_positions[i]`` (its home, the origin of its local NED frame).

The mission clock (target motion, occlusion windows, faults) starts at the first step period in which
every vehicle is armed in Offboard, i.e. when the swarm takes control; until then the target waits at
its initial position. From that step on, the noise comes from the same generators, in the same order,
as a headless run of the mission with the same seed (:func:`swarmctl.runtime.sim.seeds`), so a lockstep
flight sees the headless run's noise: range and camera noise in the sensor messages, and (unless
``vehicle_noise`` is off, as for real autopilots) the odometry noise as a drift of the reported position
and the process noise as a disturbance of the vehicle (``SwarmSensorFrame.odometry_drift``,
``disturbance``).

With a collision term in the mission (``controller.collision``) every frame also carries the proximity
sensor of :class:`sitl.world.World`: ``sitl.sensors.proximity`` of the true positions with reach
2 d_safe (the emulator sends it as OBSTACLE_DISTANCE, :mod:`sitl.mavlink.sensing`). It is exact, as the
headless one: no noise and no draw from any generator, so the other sensors' noise streams are the same
with or without it.

The mission's MAVLink faults act on the emulator at mission time t = k * period (k = mission step;
nothing before the clock starts), on the schedule of :class:`sitl.faults.Faults`: ``link_cut`` cuts a
vehicle's link (:meth:`Emulator.cut_link`), ``vehicle_lost`` cuts it both ways and takes the vehicle
out of the sensor world (no ranges to or from it, no detection of the target) while its autopilot flies
on its own failsafes, ``low_battery`` sets its battery (:meth:`Emulator.set_battery`).
"""

from __future__ import annotations

import copy
import json
import os
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from sitl import sensors
from sitl.faults import Faults, fault_rng
from sitl.mavlink.config import ClockMode, EmulatorConfig, Geofence, PortLayout, VehicleProfile
from sitl.mavlink.px4 import MODE_INDEX, MODES, Mode
from sitl.mavlink.sensing import RangeTable, SwarmSensorFrame, obstacle_distances
from sitl.target import Target
from sitl.world import noise_applied
from swarmctl.config.mission import Mission
from swarmctl.config.vehicle import VehicleProfile as Airframe
from swarmctl.runtime.sim import seeds

try:  # the per-period sensor models in compiled loops (numba), bit for bit numpy's; else numpy
    from sitl.mavlink import sensing_kernel as _kernel
except ImportError:  # pragma: no cover - numba is optional
    _kernel = None  # type: ignore[assignment]

FloatArray = NDArray[np.float64]
_ALTITUDE_UP = np.array([1.0, 1.0, -1.0])
"""World NED (z down) to World.position3's (x, y, altitude up): exact, a sign flip."""

MODE_NAMES: tuple[str, ...] = (*(m.name for m in MODES), "UNKNOWN")
"""Names of the truth's ``mode`` codes: PX4 mode names (HOLD, LAND, OFFBOARD, ...) by index; the last,
UNKNOWN, is recorded when no emulator is attached."""
_UNKNOWN_MODE = len(MODES)
_OFFBOARD = MODE_INDEX[Mode.OFFBOARD]


class _Vehicles(Protocol):
    """What the provider reads from and does to the emulator it is attached to (``sitl.mavlink.Emulator``)."""

    def flight_status(self) -> tuple[np.ndarray, np.ndarray]: ...

    def velocities(self) -> np.ndarray: ...

    def cut_link(self, i: int, up: bool = True, down: bool = True) -> None: ...

    def restore_link(self, i: int) -> None: ...

    def set_battery(self, i: int, remaining_pct: float) -> None: ...


def geofence(mission: Mission) -> Geofence | None:
    """The emulator's fence from ``mission.geofence`` (world frame, altitudes above home; None: none)."""
    g = mission.geofence
    if g is None:
        return None
    return Geofence(
        circle_center=None if g.circle is None else (float(g.circle.center[0]), float(g.circle.center[1])),
        circle_radius=None if g.circle is None else float(g.circle.radius),
        polygon=None if g.polygon is None else tuple((float(x), float(y)) for x, y in g.polygon),
        min_altitude=None if g.min_altitude is None else float(g.min_altitude),
        max_altitude=None if g.max_altitude is None else float(g.max_altitude),
    )


def emulator_config(
    mission: Mission, airframe: Airframe, *, ports: PortLayout, clock: ClockMode, **kwargs: Any
) -> EmulatorConfig:
    """The emulator for a mission: one vehicle per ``initial_positions`` entry (x north, y east),
    sysids 1..n, the mission period as step period, the vehicle profile's limits as airframe caps and
    the mission's geofence."""
    n = mission.vehicles.count
    caps = VehicleProfile(max_speed_xy=airframe.max_speed, max_acc_xy=airframe.max_accel)
    kwargs.setdefault("geofence", geofence(mission))
    kwargs.setdefault("uwb_set", mission.sensors.uwb_message == "set")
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
    proximity_reach
        Range of the proximity sensor, m: None is the mission's (2 d_safe with a collision term, as
        World; else no proximity sensor), a positive value always sends it, 0 never.
    """

    def __init__(self, mission: Mission, airframe: Airframe, proximity_reach: float | None = None, *,
                 vehicle_noise: bool = True) -> None:
        self.mission = mission
        if proximity_reach is None:  # as World: the sensor sees twice as far as d_safe
            col = mission.controller.collision
            proximity_reach = 2.0 * col.d_safe if col is not None else 0.0
        if not (proximity_reach >= 0.0 and np.isfinite(proximity_reach)):
            raise ValueError(f"proximity_reach must be >= 0 m, got {proximity_reach}")
        self.proximity_reach: float | None = float(proximity_reach) if proximity_reach > 0.0 else None
        """Range of the proximity sensor sent as OBSTACLE_DISTANCE, m (None: none)."""
        self.n = mission.vehicles.count
        self.period_s = mission.period
        # The same split as World: (dynamics, sensing, target, setup) from the world generator.
        self._rng_dyn, self._rng_sense, rng_target, rng_setup = seeds(mission.seed)[0].spawn(4)
        self._rng_idle = rng_setup.spawn(1)[0]  # noise before the mission starts: leaves the others untouched
        self.target = Target(mission.target, mission.period, rng_target)
        self.faults = Faults(mission, fault_rng(mission.seed))
        # The agents' slots: the graph's edges, then (topology.rewire) its bypass edges, as World ranges them.
        table = mission.slots()
        self.nbr, self.used = table.ids, table.used
        self._primary_slots = table.primary_slots
        self._rng_bypass = sensors.bypass_rng(mission.seed)  # the bypass edges' own noise stream, as World's
        self._bypass_shape = (self.n, self.nbr.shape[1] - table.primary_slots)
        obstacles = mission.world.obstacles
        self._centers = np.array([o.center for o in obstacles], dtype=float).reshape(-1, 2)
        self._radii = np.array([o.radius for o in obstacles], dtype=float)
        self._target_std = np.full(self.n, mission.sensors.target_noise)
        self._no_velocity = np.full((self.n, 3), np.nan)
        # sitl.sensors.footprint_radius's factor, computed as it computes it (the compiled camera uses it).
        self._tan_half_fov = float(np.tan(np.radians(0.5 * mission.sensors.camera_fov_deg)))
        self._no_bypass = np.zeros((self.n, 0))
        self._emulator: _Vehicles | None = None
        self.start_step: int | None = None
        """Emulator step at which the mission clock started (None: not yet)."""
        self._rows: list[tuple[Any, ...]] = []
        self._cut = np.zeros((self.n, 2), dtype=bool)  # (up, down) applied to the emulator
        self._battery = np.full(self.n, np.nan)  # per cent applied to the emulator (NaN: untouched)
        self._no_status = (np.full(self.n, _UNKNOWN_MODE, dtype=np.int64), np.zeros(self.n, dtype=bool))
        self.vehicle_noise = vehicle_noise
        """Whether the frames carry the odometry drift and process noise (an emulator applies them; a real
        autopilot, fed by :mod:`swarmctl.truth`, has its own)."""
        self.noise = noise_applied(mission, sensors_by="emulator" if vehicle_noise else "sensor bridge",
                                   vehicles_by="emulator" if vehicle_noise else None)
        """metrics.json's ``noise`` for a flight in this world (:func:`sitl.world.noise_applied`)."""
        self._drift = np.zeros((self.n, 2))
        self._sqrt_q = float(np.sqrt(mission.world.process_noise))

    def attach(self, emulator: _Vehicles) -> None:
        """Read modes and velocities from ``emulator``; without it the mission starts at the first period."""
        self._emulator = emulator

    def warm_up(self) -> None:
        """Sense one frame with a copy of this provider (this one, its generators and its emulator are left
        alone): the compiled sensor models load, or compile on a cold numba cache (seconds), before a
        real-time vehicle has a rate to keep."""
        twin = copy.deepcopy(self, {id(self._emulator): None})
        spread = np.column_stack([np.arange(self.n, dtype=float), np.zeros(self.n), np.full(self.n, -1.0)])
        frame = twin.sense(0, spread)
        if frame.proximity is not None:
            obstacle_distances(frame.proximity, max(1, int(frame.proximity_reach * 100.0)))

    def _apply_faults(self, emu: _Vehicles, t: float) -> None:
        """Bring the emulator's link cuts and batteries to the mission's schedule at mission time ``t``."""
        cut = self.faults.link_cut(t)
        if cut is not None:
            want = np.column_stack(cut)
            for i in np.nonzero((want != self._cut).any(axis=1))[0].tolist():
                up, down = bool(want[i, 0]), bool(want[i, 1])
                if up or down:
                    emu.cut_link(i, up, down)
                else:
                    emu.restore_link(i)
            self._cut = want
        battery = self.faults.battery(t)
        if battery is not None:
            for i in np.nonzero(np.isfinite(battery) & (battery != self._battery))[0].tolist():
                emu.set_battery(i, float(battery[i]))
                self._battery[i] = battery[i]

    def sense(self, step: int, positions_world: np.ndarray) -> SwarmSensorFrame:
        """Sensor frame of emulator step ``step`` from the true positions (n, 3), world NED, m."""
        emu = self._emulator
        mode, armed = self._no_status if emu is None else emu.flight_status()
        if self.start_step is None and (emu is None or bool((armed & (mode == _OFFBOARD)).all())):
            self.start_step = step  # the swarm took control: every vehicle armed in Offboard
        k = -1 if self.start_step is None else step - self.start_step
        t = k * self.period_s
        alive = None
        if k >= 0:
            alive = self.faults.alive(t)
            if emu is not None:
                self._apply_faults(emu, t)
        while self.target.k < k:
            self.target.step()
        s = self.mission.sensors
        rng = self._rng_sense if k >= 0 else self._rng_idle
        # One draw per step, shaped as World.sense's: odometry (2), camera (2), ranges.
        noise = rng.standard_normal((self.n, 4 + self._primary_slots))
        drift = disturbance = None
        if self.vehicle_noise and k >= 0:
            # World.sense adds the odometry noise to each displacement: the reported position carries
            # their sum, so that two consecutive reports differ by the headless delta_i,k.
            self._drift += s.odometry_noise * noise[:, 0:2]
            shift = self.faults.origin_shift(t)
            if shift is not None:  # origin_jump: the estimate resets by the offset, as World's origin moves
                self._drift += shift
            drift = self._drift.copy()
            if self._sqrt_q > 0.0:  # World.step's draw of w for this period, from the same stream
                disturbance = self._rng_dyn.normal(0.0, self._sqrt_q, (self.n, 2))
        p = np.ascontiguousarray(positions_world, dtype=np.float64)
        xy = p[:, :2]
        p3 = p * _ALTITUDE_UP  # altitude up, as World.position3 (only differences of it matter)
        alt = p3[:, 2]
        extra = self._no_bypass
        if self._bypass_shape[1]:
            extra = (self._rng_bypass if k >= 0 else self._rng_idle).standard_normal(self._bypass_shape)
        if _kernel is not None:
            d = np.empty(self.nbr.shape)
            _kernel.ranges(p3, self.nbr, self.used, noise, 4, extra, float(s.range_noise), d)
        else:
            range_noise = s.range_noise * noise[:, 4:]
            if extra.shape[1]:
                range_noise = np.concatenate((range_noise, s.range_noise * extra), axis=1)
            d = sensors.ranges(p3, self.nbr, self.used, range_noise)
        if k >= 0:
            d = self.faults.ranges(d, t)
        if alive is not None:  # a lost vehicle neither ranges nor is ranged (as World.sense)
            d = np.where(alive[:, None] & alive[self.nbr], d, np.nan)
        p0 = self.target.position.copy()
        occluded = self.faults.occluded(t)
        if _kernel is not None and not len(self._radii):  # no obstacle: the camera in one compiled pass
            visible = np.empty(self.n, dtype=bool)
            rel = np.empty((self.n, 3))
            _kernel.camera(p, p0, self._tan_half_fov, noise, float(s.target_noise), visible, rel)
            if occluded is not None:
                visible &= ~occluded
        else:
            visible = sensors.visible(xy, alt, p0, s.camera_fov_deg, self._centers, self._radii, occluded)
            rel = np.empty((self.n, 3))
            rel[:, :2] = p0[None, :] - xy - s.target_noise * noise[:, 2:4]  # minus the headless q_i0 noise
            rel[:, 2] = alt  # the target is on the ground, z = 0
        if alive is not None:
            visible = visible & alive
        if k >= 0:
            # the camera vector points at the target (p_0 - p_i): a false one is off by the same bias
            rel = self.faults.detections(rel, t)
        ranges = RangeTable(self.nbr, d, s.range_noise)  # the slots with a range (not NaN), in slot order
        vel = emu.velocities() if emu is not None else self._no_velocity
        self._rows.append((step, k, p3, vel, p0, self.target.velocity.copy(), visible, mode, armed))
        reach = self.proximity_reach
        # Exact and drawn from no generator (as World.sense); every vehicle, a lost one too, is still there.
        prox = None
        if reach is not None:
            if _kernel is not None:
                prox = np.empty((self.n, self.n, 2))
                _kernel.proximity(p3, reach, prox)
            else:
                prox = sensors.proximity(p3, reach)
        return SwarmSensorFrame(
            ranges=ranges,
            target_ned=rel,
            target_valid=visible,
            target_std=self._target_std,
            proximity=prox,
            proximity_reach=reach or 0.0,
            odometry_drift=drift,
            disturbance=disturbance,
        )

    def truth(self) -> dict[str, np.ndarray]:
        """Per emulator step: ``step`` (S,), ``mission_step`` (S,; -1 before the start), ``p``/``v`` (S, n, 3)
        world NED m and m/s, ``p0``/``v0`` (S, 2) target world x/y, ``visible`` (S, n), ``mode`` (S, n)
        codes into ``mode_names`` (e.g. ``mode_names[mode[s, i]] == "HOLD"``) and ``armed`` (S, n), read
        at the step boundary after the step's failsafes; ``noise`` (0-d str) the JSON of :attr:`noise`."""
        n = self.n
        names = np.array(MODE_NAMES)
        noise = np.array(json.dumps(self.noise))  # a str array: read back without pickle
        if not self._rows:
            return {
                "step": np.zeros(0, dtype=np.int64),
                "mission_step": np.zeros(0, dtype=np.int64),
                "p": np.zeros((0, n, 3)),
                "v": np.zeros((0, n, 3)),
                "p0": np.zeros((0, 2)),
                "v0": np.zeros((0, 2)),
                "visible": np.zeros((0, n), dtype=bool),
                "mode": np.zeros((0, n), dtype=np.int64),
                "armed": np.zeros((0, n), dtype=bool),
                "mode_names": names,
                "noise": noise,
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
            "mode": np.stack(cols[7]).astype(np.int64),
            "armed": np.stack(cols[8]),
            "mode_names": names,
            "noise": noise,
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


def truth_noise(truth: dict[str, np.ndarray]) -> dict[str, Any] | None:
    """The ``noise`` of a truth (:attr:`WorldSensors.noise`), None in a file written before it was kept."""
    return json.loads(str(truth["noise"])) if "noise" in truth else None
