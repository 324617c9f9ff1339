"""The sensor bridge: the swarm sensors of vehicles that have none, made from a truth source.

Real PX4 and ArduPilot send no UWB_RANGE_SET or TARGET_DETECTION. For vehicles flown in a simulator (PX4 SIH,
ArduPilot SITL), swarmctl makes those measurements itself, as the paper's own
experiment made them from OptiTrack: every tick it reads where each vehicle truly is (:mod:`.sources`), applies
the mission's sensor models with the mission's seed (the emulator's provider, :class:`WorldSensors`: the same
ranges, camera, occlusions, faults and noise streams), stamps each vehicle's measurements with that vehicle's own
clock, and sends them in the project's dialect, as that vehicle (its sysid, component 191), to the vehicle's
sensor feed (``udpout:127.0.0.1:feed``), where ``fly`` or ``agent`` reads them exactly as the emulator's.

The mission clock (target motion, occlusion windows) starts when every vehicle is under swarmctl's control:
``fly`` says so (:meth:`SensorBridge.start_mission`); ``swarmctl sensors`` alone starts it once every vehicle
is airborne at 80 % of its altitude. Every tick's truth is recorded with its wall time (:meth:`truth`), so the
run directory gets the same truth and error figures as an emulator run.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sitl.mavlink.px4 import MODE_INDEX, Mode
from sitl.mavlink.sensing import OBSTACLE_FRAME, OBSTACLE_SENSOR_TYPE, SECTOR_DEG, obstacle_distances
from sitl.mavlink.world_sensors import WorldSensors

from ..config.loader import LoadedMission
from ..errors import ConfigError
from ..link.base import MessageSpec
from ..link.mavlink_link import MavlinkLink, open_link
from ..link.url import parse_url
from .sources import ArduPilotSitlTruth, Px4SihTruth, TruthSource

FEED_COMPID = 191
"""MAV_COMP_ID_ONBOARD_COMPUTER: the measurements come from the companion computer's side of a vehicle."""
RANGE_SET_SIZE = 20
AIRBORNE_FRACTION = 0.8
"""``swarmctl sensors`` alone: the mission clock starts once every vehicle is this high (of its altitude)."""
_OFFBOARD = MODE_INDEX[Mode.OFFBOARD]
_HOLD = MODE_INDEX[Mode.HOLD]


class _Control:
    """The provider's view of the vehicles (:class:`WorldSensors` reads the flight status and velocities)."""

    def __init__(self, n: int) -> None:
        self.in_control = np.zeros(n, dtype=bool)
        self.v = np.zeros((n, 3))

    def flight_status(self) -> tuple[NDArray[np.int64], NDArray[np.bool_]]:
        mode = np.where(self.in_control, _OFFBOARD, _HOLD).astype(np.int64)
        return mode, self.in_control.copy()

    def velocities(self) -> NDArray[np.float64]:
        return self.v.copy()

    # Faults that act on the vehicles themselves cannot be injected into real ones (fly refuses them).
    def cut_link(self, i: int, up: bool = True, down: bool = True) -> None:
        return None

    def restore_link(self, i: int) -> None:
        return None

    def set_battery(self, i: int, remaining_pct: float) -> None:
        return None


def _sending_url(loaded: LoadedMission, i: int) -> str:
    """The bridge's side of vehicle i's feed (the loader's ``feed``: its ``vehicles.fleet`` entry's, else
    ``udpin:127.0.0.1:feed_base_port + i``): the reader's ``udpin:HOST:PORT`` is sent to as ``udpout``."""
    feed = loaded.fleet[i].feed
    u = None if feed is None else parse_url(feed)
    if u is None or u.kind not in ("udpin", "udpout"):
        raise ConfigError(f"the sensor bridge sends to a UDP feed, got {feed!r}", source=str(loaded.path),
                          key="vehicles.fleet[].feed")
    return f"udpout:{u.host}:{u.port}"


def open_source(loaded: LoadedMission, sysids: Sequence[int], wall: Callable[[], float]) -> TruthSource:
    """The mission's truth source (``sensors.source``)."""
    s = loaded.mission.sensors
    if s.origin is None:  # the schema requires it for these sources: a mission built in code may lack it
        raise ConfigError(f"required for sensors.source: {s.source}", source=str(loaded.path), key="sensors.origin")
    if s.source == "px4_sih":
        return Px4SihTruth(s.truth_base_port, sysids, s.origin, wall)
    if s.source == "ardupilot_sitl":
        if not s.truth_urls:
            raise ConfigError("ardupilot_sitl needs sensors.truth_urls here (a MAVLink URL per vehicle where its "
                              "SIM_STATE is read, e.g. tcp:127.0.0.1:5762)", source=str(loaded.path),
                              key="sensors.truth_urls")
        return ArduPilotSitlTruth(s.truth_urls, sysids, s.origin, wall)
    raise ConfigError(f"sensors.source {s.source} has no truth source", source=str(loaded.path), key="sensors.source")


class SensorBridge:
    """Turns a truth source into every vehicle's swarm sensors (see the module docstring).

    Parameters
    ----------
    loaded
        The mission (its sensors, target, faults, seed and graph).
    source
        Where the truth comes from.
    feeds
        Per vehicle, the link the measurements go out on (sending as that vehicle).
    sysids
        Per vehicle, its MAVLink system id (the peers of UWB_RANGE_SET are named by it).
    """

    def __init__(self, loaded: LoadedMission, source: TruthSource, feeds: Sequence[MavlinkLink],
                 sysids: Sequence[int]) -> None:
        m = loaded.mission
        self.n = m.vehicles.count
        self.period_s = m.period
        self.source = source
        self.feeds = list(feeds)
        self.sysids = np.asarray(sysids, dtype=np.int64)
        self.sensors = WorldSensors(m, loaded.profile, vehicle_noise=False)  # the autopilots have their own
        self._control = _Control(self.n)
        self.sensors.attach(self._control)
        self.altitudes = np.asarray(m.altitudes(loaded.profile.altitude), dtype=float)
        self.k = 0
        self.walls: list[float] = []
        """Wall time of every tick sensed (the truth's rows)."""
        self.stamps: list[list[int]] = []
        """Per row, every vehicle's stamp (its µs) of that tick's measurements."""
        self.skipped = 0
        """Ticks with a vehicle whose truth was not known (nothing sent for them)."""
        self.sent = 0
        self.auto_start = False
        """Start the mission clock once every vehicle is airborne (``swarmctl sensors`` alone)."""

    def start_mission(self, in_control: Sequence[bool] | None = None) -> None:
        """Every vehicle (or those flagged) is under swarmctl's control: the mission clock starts at the next
        tick at which all are."""
        self._control.in_control[:] = True if in_control is None else np.asarray(in_control, dtype=bool)

    def step(self, wall: float) -> bool:
        """Sense at wall time ``wall`` (s) and send each vehicle's measurements; False when the truth of some
        vehicle is not known (nothing is sent then)."""
        self.source.poll(wall)
        p, v, known = self.source.at(wall)
        clocks = [self.source.vehicle_us(i, wall) for i in range(self.n)]
        stamps = [t for t in clocks if t is not None]
        if not known.all() or len(stamps) < self.n:
            self.skipped += 1
            return False
        if self.auto_start and not self._control.in_control.all():
            if (-p[:, 2] >= AIRBORNE_FRACTION * self.altitudes).all():
                self.start_mission()
        self._control.v = v
        frame = self.sensors.sense(self.k, p)
        self.walls.append(wall)
        self.stamps.append(stamps)
        self.k += 1
        reach = frame.proximity_reach
        distances = None
        if frame.proximity is not None:
            distances = obstacle_distances(frame.proximity, max(1, int(reach * 100.0 + 1e-6)))
        for i, feed in enumerate(self.feeds):
            t_us = stamps[i]
            specs: list[MessageSpec] = []
            meas = list(frame.ranges[i])
            for start in range(0, len(meas), RANGE_SET_SIZE):
                part = meas[start:start + RANGE_SET_SIZE]
                peers = [int(self.sysids[int(peer)]) for peer, _, _ in part]
                ranges = [float(r) for _, r, _ in part]
                pad = RANGE_SET_SIZE - len(part)
                specs.append(("UWB_RANGE_SET", {
                    "time_usec": t_us, "count": len(part), "peer_sysid": peers + [0] * pad,
                    "range": ranges + [float("nan")] * pad, "range_std": float(part[0][2]), "flags": 1}))
            if frame.target_valid[i]:
                rel = frame.target_ned[i]
                specs.append(("TARGET_DETECTION", {
                    "time_usec": t_us, "x": float(rel[0]), "y": float(rel[1]), "z": float(rel[2]),
                    "position_std": float(frame.target_std[i]), "flags": 1}))
            if distances is not None:
                specs.append(("OBSTACLE_DISTANCE", {
                    "time_usec": t_us, "sensor_type": OBSTACLE_SENSOR_TYPE, "distances": distances[i].tolist(),
                    "increment": int(SECTOR_DEG), "min_distance": 0, "max_distance": max(1, int(reach * 100.0)),
                    "increment_f": SECTOR_DEG, "angle_offset": 0.0, "frame": OBSTACLE_FRAME}))
            try:
                feed.send(specs)
                self.sent += len(specs)
            except OSError:
                pass  # a reader that is not there yet (or gone): the next tick sends again
        return True

    def truth(self) -> dict[str, Any]:
        """The emulator's truth layout (:meth:`WorldSensors.truth`) plus ``wall_s`` (S,) of every row, ``stamps_us``
        (S, n) each vehicle's stamp and ``t_us`` (S,) vehicle 1's."""
        out = self.sensors.truth()
        out["wall_s"] = np.asarray(self.walls, dtype=np.float64)
        stamps = np.asarray(self.stamps, dtype=np.int64).reshape(-1, self.n)
        out["stamps_us"] = stamps
        out["t_us"] = stamps[:, 0]  # vehicle 1's clock: what the formation's epochs are kept in
        return out

    def save_truth(self, path: Path) -> None:
        """Write :meth:`truth` (plus ``period_s``) as ``.npz``, atomically."""
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez(tmp, period_s=np.array(self.period_s), **self.truth())
        os.replace(tmp, path)

    def close(self) -> None:
        self.source.close()
        for feed in self.feeds:
            feed.close()


def open_bridge(loaded: LoadedMission, sysids: Sequence[int], wall: Callable[[], float]) -> SensorBridge:
    """The mission's bridge: its truth source and a sending link per vehicle feed."""
    source = open_source(loaded, sysids, wall)
    feeds: list[MavlinkLink] = []
    try:
        for i, sysid in enumerate(sysids):
            feeds.append(open_link(_sending_url(loaded, i), sysid=sysid, wall_clock=wall,
                                   source=(sysid, FEED_COMPID)))
    except BaseException:
        source.close()
        for f in feeds:
            f.close()
        raise
    return SensorBridge(loaded, source, feeds, sysids)


def run_bridge(loaded: LoadedMission, *, duration_s: float | None = None, truth: Path | None = None,
               stop: Callable[[], bool] = lambda: False, wall: Callable[[], float] = time.time,
               sleep: Callable[[float], object] = time.sleep, out: Callable[[str], object] = print) -> SensorBridge:
    """``swarmctl sensors``: the bridge alone, one tick every period on the wall clock (on its grid: ticks at
    whole multiples of T of Unix time) until ``stop()`` or ``duration_s``; the mission clock starts once every
    vehicle is airborne. Writes ``truth`` (``.npz``) at the end."""
    sysids = [v.sysid or v.id for v in loaded.fleet]
    bridge = open_bridge(loaded, sysids, wall)
    bridge.auto_start = True
    period = loaded.mission.period
    started = wall()
    out(f"sensor bridge: {loaded.mission.sensors.source} -> " + ", ".join(
        f"vehicle {v.id}: {v.feed}" for v in loaded.fleet))
    try:
        while not stop() and (duration_s is None or wall() - started < duration_s):
            now = wall()
            sleep(max(0.0, (now // period + 1) * period - now))
            bridge.step(wall())
    finally:
        bridge.close()
        if truth is not None:
            bridge.save_truth(truth)
    out(f"sensor bridge: {bridge.k} ticks sensed, {bridge.skipped} without every vehicle's truth, "
        f"{bridge.sent} messages sent")
    return bridge


__all__ = ["SensorBridge", "open_bridge", "open_source", "run_bridge"]
