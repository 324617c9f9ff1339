"""The mission's injected faults (``faults:``, docs/safety.md) as the world applies them.

Each fault draws from its own generator, seeded from the mission seed and apart from every sensor
and dynamics stream, so adding a fault changes nothing else of a run.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

FAULT_STREAM = 3
"""Spawn index of the faults' generator under the mission seed (0..2 are the world, comms and agents)."""


def fault_rng(seed: int) -> np.random.Generator:
    """The faults' generator of a mission seed: ``SeedSequence(seed).spawn(4)[3]``, without the others."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(FAULT_STREAM,)))


EPS_T = 1e-9
"""s: mission times k * period are compared with this slack (0.1 * 3 is 0.30000000000000004)."""


class Faults:
    """The sensor faults of ``mission`` (a Mission), applied at mission time ``t`` (message loss is the
    bus's: swarmctl.runtime.run.SwarmAgents), and the schedule of its MAVLink faults (link cuts, lost
    vehicles, low batteries) that the emulator's world applies (sitl.mavlink.world_sensors)."""

    def __init__(self, mission: Any, rng: np.random.Generator) -> None:
        self.uwb = [f for f in mission.faults if f.kind == "uwb_outliers"]
        self.false_detections = [f for f in mission.faults if f.kind == "detection_outliers"]
        self._windows = [(o.vehicles, o.start, o.end) for o in mission.world.occlusions]
        self._windows += [(f.vehicles, f.start, f.end) for f in mission.faults if f.kind == "occlusion"]
        self.dropouts = [f for f in mission.faults if f.kind == "odometry_dropout"]
        self.jumps = [f for f in mission.faults if f.kind == "origin_jump"]
        self.losses = [f for f in mission.faults if f.kind == "vehicle_lost"]
        self.cuts = [f for f in mission.faults if f.kind == "link_cut"]
        self.batteries = sorted((f for f in mission.faults if f.kind == "low_battery"), key=lambda f: f.at)
        self.n = mission.vehicles.count
        self.period_s = mission.period
        self._rng = rng
        self.outliers = 0
        """Ranges made non-line-of-sight so far."""

    def ranges(self, d: FloatArray, t: float) -> FloatArray:
        """UWB ranges (n, D), m, with the outliers active at ``t`` added (NaN slots stay NaN)."""
        if not self.uwb:
            return d
        draw = self._rng.random((len(self.uwb), *d.shape))  # one draw per fault per step: reproducible
        out = d
        for f, u in zip(self.uwb, draw, strict=True):
            if not f.active(t):
                continue
            hit = u < f.probability
            if f.vehicles is not None:
                who = np.zeros(self.n, dtype=bool)
                who[np.array(f.vehicles) - 1] = True
                hit &= who[:, None]
            hit &= np.isfinite(d)
            self.outliers += int(hit.sum())
            out = np.where(hit, out + f.bias, out)
        return out

    def detections(self, rel: FloatArray, t: float) -> FloatArray:
        """Camera vectors (n, 2 or 3) with the false detections active at ``t`` moved ``bias`` m in the
        horizontal plane, in a random direction."""
        if not self.false_detections:
            return rel
        draw = self._rng.random((len(self.false_detections), self.n, 2))
        out = rel.copy()
        for f, u in zip(self.false_detections, draw, strict=True):
            if not f.active(t):
                continue
            hit = (u[:, 0] < f.probability) & self._who(f.vehicles)
            angle = 2.0 * np.pi * u[:, 1]
            out[hit, 0] += f.bias * np.cos(angle[hit])
            out[hit, 1] += f.bias * np.sin(angle[hit])
            self.outliers += int(hit.sum())
        return out

    def _who(self, vehicles: tuple[int, ...] | None) -> NDArray[np.bool_]:
        out = np.zeros(self.n, dtype=bool)
        if vehicles is None:
            out[:] = True
        else:
            out[np.array(vehicles) - 1] = True
        return out

    def occluded(self, t: float) -> NDArray[np.bool_] | None:
        """(n,) vehicles whose camera is blocked at ``t``: ``world.occlusions`` and ``occlusion`` faults
        (None: the mission has neither)."""
        if not self._windows or t < 0:
            return None
        out = np.zeros(self.n, dtype=bool)
        for vehicles, start, end in self._windows:
            if start <= t and (end is None or t < end):
                out |= self._who(vehicles)
        return out

    def odometry_lost(self, t: float) -> NDArray[np.bool_] | None:
        """(n,) vehicles without an odometry displacement at ``t`` (None: none)."""
        active = [f for f in self.dropouts if f.active(t)]
        if not active:
            return None
        out = np.zeros(self.n, dtype=bool)
        for f in active:
            out |= self._who(f.vehicles)
        return out

    def origin_shift(self, t: float) -> FloatArray | None:
        """(n, 2) jumps of the odometry origins in the step that ends at ``t`` (None: none)."""
        due = [f for f in self.jumps if t - self.period_s < f.at <= t + 1e-9]
        if not due:
            return None
        out = np.zeros((self.n, 2))
        for f in due:
            out[self._who(f.vehicles)] += np.array(f.offset)
        return out

    def alive(self, t: float) -> NDArray[np.bool_] | None:
        """(n,) vehicles in the world at ``t`` (None: every vehicle, always)."""
        if not self.losses:
            return None
        out = np.ones(self.n, dtype=bool)
        for f in self.losses:
            if f.at <= t + EPS_T and (f.returns_at is None or t + EPS_T < f.returns_at):
                out[f.vehicle - 1] = False
        return out

    def link_cut(self, t: float) -> tuple[NDArray[np.bool_], NDArray[np.bool_]] | None:
        """(up, down), each (n,): vehicles whose MAVLink uplink (to the vehicle) / downlink (from it) is
        cut at ``t``, by ``link_cut`` windows and by ``vehicle_lost`` (both ways). None: the mission has
        neither fault."""
        if not self.cuts and not self.losses:
            return None
        up = np.zeros(self.n, dtype=bool)
        down = np.zeros(self.n, dtype=bool)
        for f in self.cuts:
            if f.start <= t + EPS_T and (f.end is None or t + EPS_T < f.end):
                who = self._who(f.vehicles)
                if f.direction in ("up", "both"):
                    up |= who
                if f.direction in ("down", "both"):
                    down |= who
        alive = self.alive(t)
        if alive is not None:
            up |= ~alive
            down |= ~alive
        return up, down

    def battery(self, t: float) -> FloatArray | None:
        """(n,) remaining battery, per cent, set by the latest ``low_battery`` fault due by ``t`` (NaN: none
        yet). None: the mission has no such fault."""
        if not self.batteries:
            return None
        out = np.full(self.n, np.nan)
        for f in self.batteries:  # in time order: a later fault overrides an earlier one
            if f.at <= t + EPS_T:
                out[self._who(f.vehicles)] = f.remaining
        return out
