"""Swarm sensor hook: what the emulator sends as UWB_RANGE, TARGET_DETECTION and OBSTACLE_DISTANCE
every period.

The emulator calls ``provider.sense(step, positions_world)`` once per step period with the true
vehicle positions in the common world frame (x north, y east, z down, metres; row i is vehicle i) and
sends what the returned :class:`SwarmSensorFrame` says. Noise, dropouts and range limits are the
provider's business; the emulator only transports the measurements.

The proximity sensor (the collision-free term's omnidirectional range perception, headless
``sitl.sensors.proximity``) goes out as the standard OBSTACLE_DISTANCE (id 330, what PX4's collision
prevention consumes), one per vehicle and period, in :data:`OBSTACLE_FRAME` (MAV_FRAME_LOCAL_NED:
north-aligned, so no yaw is involved): :data:`OBSTACLE_SECTORS` elements of :data:`SECTOR_DEG`, element
j centred on bearing ``j * SECTOR_DEG`` clockwise from north (``angle_offset`` 0) and covering
[centre - 2.5 deg, centre + 2.5 deg); each holds the horizontal distance (cm, rounded) of the nearest
sensed point whose bearing falls in it, ``max_distance + 1`` where none does (:func:`obstacle_distances`).
72 x 5 deg is the whole circle: ``increment_f`` could only give finer angles over a smaller arc.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from sitl import sensors

try:  # compiled loops for the sparse proximity points (numba); else numpy
    from sitl.mavlink import sensing_kernel as _kernel
except ImportError:  # pragma: no cover - numba is optional
    _kernel = None  # type: ignore[assignment]

RangeMeasurement = tuple[int, float, float]
"""(peer vehicle index, range m, range standard deviation m)."""


OBSTACLE_SECTORS = 72
"""Elements of OBSTACLE_DISTANCE.distances (fixed by the message)."""
SECTOR_DEG = 360.0 / OBSTACLE_SECTORS
"""Angular width of one element, deg (5: the whole circle)."""
OBSTACLE_FRAME = 1
"""MAV_FRAME_LOCAL_NED: element 0 is north, angles clockwise (east positive), whatever the yaw."""
OBSTACLE_SENSOR_TYPE = 0
"""MAV_DISTANCE_SENSOR_LASER: the stand-in is a 360 deg scanning rangefinder."""
_SMALL_PROXIMITY = 36
"""Vehicle-point pairs up to which :func:`obstacle_distances` loops in Python."""
MAX_REACH_M = 655.34
"""Longest proximity range that fits (cm in uint16, with max_distance + 1 still below UINT16_MAX)."""


def obstacle_distances(vectors: np.ndarray, max_distance_cm: int) -> np.ndarray:
    """OBSTACLE_DISTANCE.distances (n, 72) uint16 from sensed vectors (n, M, 2) (north, east, m; NaN: none).

    Element j holds the nearest point whose bearing atan2(east, north) lies in
    [5 j - 2.5, 5 j + 2.5) deg (mod 360), as its horizontal distance in cm rounded to the nearest and
    capped at ``max_distance_cm``; ``max_distance_cm + 1`` where no point falls. A point at distance 0
    (straight above or below) lands in element 0 with distance 0.
    """
    n = vectors.shape[0]
    out = np.full((n, OBSTACLE_SECTORS), max_distance_cm + 1, dtype=np.uint16)
    m = vectors.shape[1]
    if n * m <= _SMALL_PROXIMITY:  # a small swarm: a loop over the points beats a dozen array calls
        best: dict[int, int] = {}
        for r, (x, y) in enumerate(vectors.reshape(-1, 2).tolist()):
            if x - x == 0.0 and y - y == 0.0:  # finite (NaN and inf give NaN)
                k = (r // m) * OBSTACLE_SECTORS
                k += math.floor(math.degrees(math.atan2(y, x)) / SECTOR_DEG + 0.5) % OBSTACLE_SECTORS
                cm = min(round(math.hypot(x, y) * 100.0), max_distance_cm)
                if cm < best.get(k, 1 << 30):
                    best[k] = cm
        if best:
            out.reshape(-1)[list(best)] = list(best.values())
        return out
    if _kernel is not None:
        # The sparse points and the per-sector minimum in compiled loops; the distances and bearings of the
        # points stay numpy's (its hypot and arctan2), so the numbers are the same.
        rows = np.empty(n * m, dtype=np.int64)
        north = np.empty(n * m)
        east = np.empty(n * m)
        cols = np.empty(n * m, dtype=np.int64)
        count = _kernel.finite_points(np.ascontiguousarray(vectors, dtype=np.float64), rows, cols, north, east)
        if count == 0:
            return out
        rows, x, y = rows[:count], north[:count], east[:count]
    else:
        north, east = vectors[..., 0], vectors[..., 1]
        rows, cols = np.nonzero(np.isfinite(north) & np.isfinite(east))
        if len(rows) == 0:
            return out
        x, y = north[rows, cols], east[rows, cols]
    cm = np.minimum(np.rint(np.hypot(x, y) * 100.0), max_distance_cm).astype(np.uint16)
    sector = np.floor(np.degrees(np.arctan2(y, x)) / SECTOR_DEG + 0.5).astype(np.int64) % OBSTACLE_SECTORS
    if _kernel is not None:
        _kernel.scatter_min(out.reshape(-1), rows * OBSTACLE_SECTORS + sector, cm)
    else:
        np.minimum.at(out.reshape(-1), rows * OBSTACLE_SECTORS + sector, cm)
    return out


class RangeTable(Sequence[Sequence[RangeMeasurement]]):
    """One period's UWB ranges of n vehicles as arrays, for :attr:`SwarmSensorFrame.ranges`.

    ``peers`` (n, K) are vehicle indices, ``ranges`` (n, K) m the range to that peer (NaN: no range in
    that slot), ``std`` m the standard deviation of every range. As a sequence it is what ``ranges``
    holds: row i lists (peer, range, std) of the slots with a range, in slot order (built when first
    read). The emulator encodes the arrays directly, without the per-range tuples.
    """

    def __init__(self, peers: np.ndarray, ranges: np.ndarray, std: float) -> None:
        if peers.shape != ranges.shape or peers.ndim != 2:
            raise ValueError(f"peers {peers.shape} and ranges {ranges.shape} must be the same (n, K)")
        self.peers = peers
        self.ranges = ranges
        self.std = float(std)
        self._rows: list[list[RangeMeasurement]] | None = None

    def _built(self) -> list[list[RangeMeasurement]]:
        if self._rows is None:
            std = self.std
            self._rows = [
                [(j, r, std) for j, r in zip(peers, row, strict=True) if r == r]  # NaN: slot unused
                for peers, row in zip(self.peers.tolist(), self.ranges.tolist(), strict=True)
            ]
        return self._rows

    def __len__(self) -> int:
        return int(self.ranges.shape[0])

    def __getitem__(self, i: Any) -> Any:
        return self._built()[i]


@dataclass(frozen=True)
class SwarmSensorFrame:
    """Measurements of one period for n vehicles.

    ``ranges[i]`` lists vehicle i's UWB ranges as (peer index, range m, std m) (a :class:`RangeTable`
    holds them as arrays);
    ``target_ned[i]`` is the target's position relative to vehicle i (target minus vehicle, NED
    axes, m), sent only where ``target_valid[i]``; ``target_std[i]`` its per-axis standard deviation
    (m, NaN if unknown). ``proximity`` (n, M, 2), if given, holds vehicle i's sensed points as vectors
    from the vehicle to each point (north, east, m; NaN rows: nothing), as ``sitl.sensors.proximity``;
    it goes out as one OBSTACLE_DISTANCE per vehicle with ``proximity_reach`` (m) as its range.

    Two optional parts act on the vehicles rather than their swarm sensors, from this step on:
    ``odometry_drift`` (n, 2), north/east m, is added to every position the vehicle reports (its
    estimate's accumulated error: LOCAL_POSITION_NED, ODOMETRY), and ``disturbance`` (n, 2),
    north/east m/s^2, is added to an airborne vehicle's acceleration (process noise w).
    """

    ranges: Sequence[Sequence[RangeMeasurement]]
    target_ned: np.ndarray
    target_valid: np.ndarray
    target_std: np.ndarray
    proximity: np.ndarray | None = None
    proximity_reach: float = 0.0
    odometry_drift: np.ndarray | None = None
    disturbance: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = len(self.ranges)
        if self.target_ned.shape != (n, 3):
            raise ValueError(f"target_ned must be ({n}, 3), got {self.target_ned.shape}")
        if self.target_valid.shape != (n,) or self.target_std.shape != (n,):
            raise ValueError("target_valid and target_std must have shape (n,)")
        if self.proximity is not None:
            shape = self.proximity.shape
            if len(shape) != 3 or shape[0] != n or shape[2] != 2:
                raise ValueError(f"proximity must be ({n}, M, 2), got {shape}")
            if not 0.0 < self.proximity_reach <= MAX_REACH_M:
                raise ValueError(f"proximity_reach must be in (0, {MAX_REACH_M}] m, got {self.proximity_reach}")
        for name in ("odometry_drift", "disturbance"):
            value = getattr(self, name)
            if value is not None and (value.shape != (n, 2) or not np.isfinite(value).all()):
                raise ValueError(f"{name} must be finite and ({n}, 2), got {value.shape}")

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
    (e.g. :class:`sitl.mavlink.world_sensors.WorldSensors` reads the vehicles' modes and velocities);
    one with a ``warm_up()`` method is then asked to load what it compiles (before the first tick).
    """

    def sense(self, step: int, positions_world: np.ndarray) -> SwarmSensorFrame: ...


class ExactSensors:
    """Noise-free reference provider: every pairwise range and a fixed target.

    ``target_world`` is the target's (3,) world position (None: no target);
    ``max_range`` (m) drops pairs farther apart (and is the detection range of the target);
    ``range_std``/``target_std`` are only reported, not applied; ``proximity_reach`` (m; None: no
    proximity sensor) adds the exact proximity of every other vehicle within that 3-D distance.
    """

    def __init__(
        self,
        target_world: np.ndarray | Sequence[float] | None = None,
        max_range: float = float("inf"),
        range_std: float = 0.1,
        target_std: float = 0.5,
        proximity_reach: float | None = None,
    ) -> None:
        self._target = None if target_world is None else np.asarray(target_world, dtype=np.float64).reshape(3)
        self.max_range = float(max_range)
        self.range_std = float(range_std)
        self.target_std = float(target_std)
        self.proximity_reach = None if proximity_reach is None else float(proximity_reach)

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
        reach = self.proximity_reach
        return SwarmSensorFrame(
            ranges=ranges,
            target_ned=rel,
            target_valid=valid,
            target_std=np.full(n, self.target_std),
            proximity=None if reach is None else sensors.proximity(p, reach),
            proximity_reach=reach or 0.0,
        )
