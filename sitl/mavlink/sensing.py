"""Swarm sensor hook: what the emulator sends as UWB_RANGE and TARGET_DETECTION every period.

The emulator calls ``provider.sense(step, positions_world)`` once per step period with the true
vehicle positions in the common world frame (x north, y east, z down, metres; row i is vehicle i) and
sends what the returned :class:`SwarmSensorFrame` says. Noise, dropouts and range limits are the
provider's business; the emulator only transports the measurements.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

RangeMeasurement = tuple[int, float, float]
"""(peer vehicle index, range m, range standard deviation m)."""


@dataclass(frozen=True)
class SwarmSensorFrame:
    """Measurements of one period for n vehicles.

    ``ranges[i]`` lists vehicle i's UWB ranges as (peer index, range m, std m);
    ``target_ned[i]`` is the target's position relative to vehicle i (target minus vehicle, NED
    axes, m), sent only where ``target_valid[i]``; ``target_std[i]`` its per-axis standard deviation
    (m, NaN if unknown).
    """

    ranges: Sequence[Sequence[RangeMeasurement]]
    target_ned: np.ndarray
    target_valid: np.ndarray
    target_std: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.ranges)
        if self.target_ned.shape != (n, 3):
            raise ValueError(f"target_ned must be ({n}, 3), got {self.target_ned.shape}")
        if self.target_valid.shape != (n,) or self.target_std.shape != (n,):
            raise ValueError("target_valid and target_std must have shape (n,)")

    @staticmethod
    def empty(n: int) -> SwarmSensorFrame:
        """A frame with no measurement at all."""
        return SwarmSensorFrame(
            ranges=tuple(() for _ in range(n)),
            target_ned=np.zeros((n, 3)),
            target_valid=np.zeros(n, dtype=bool),
            target_std=np.full(n, np.nan),
        )


@runtime_checkable
class SwarmSensorProvider(Protocol):
    """Anything with a ``sense`` method; plugged into :class:`sitl.mavlink.Emulator`.

    A provider that also has an ``attach(emulator)`` method is handed the emulator at construction
    (e.g. :class:`sitl.mavlink.world_sensors.WorldSensors` reads the vehicles' modes and velocities).
    """

    def sense(self, step: int, positions_world: np.ndarray) -> SwarmSensorFrame: ...


class ExactSensors:
    """Noise-free reference provider: every pairwise range and a fixed target.

    ``target_world`` is the target's (3,) world position (None: no target);
    ``max_range`` (m) drops pairs farther apart (and is the detection range of the target);
    ``range_std``/``target_std`` are only reported, not applied.
    """

    def __init__(
        self,
        target_world: np.ndarray | Sequence[float] | None = None,
        max_range: float = float("inf"),
        range_std: float = 0.1,
        target_std: float = 0.5,
    ) -> None:
        self._target = None if target_world is None else np.asarray(target_world, dtype=np.float64).reshape(3)
        self.max_range = float(max_range)
        self.range_std = float(range_std)
        self.target_std = float(target_std)

    def sense(self, step: int, positions_world: np.ndarray) -> SwarmSensorFrame:
        p = np.asarray(positions_world, dtype=np.float64)
        n = p.shape[0]
        d = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=2)
        ranges: list[list[RangeMeasurement]] = []
        for i in range(n):
            peers = np.nonzero((d[i] <= self.max_range) & (np.arange(n) != i))[0]
            ranges.append([(int(j), float(d[i, j]), self.range_std) for j in peers])
        if self._target is None:
            rel = np.zeros((n, 3))
            valid = np.zeros(n, dtype=bool)
        else:
            rel = self._target[None, :] - p
            valid = np.linalg.norm(rel, axis=1) <= self.max_range
        return SwarmSensorFrame(
            ranges=ranges, target_ned=rel, target_valid=valid, target_std=np.full(n, self.target_std)
        )
