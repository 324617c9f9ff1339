"""Ground-truth sources for real firmware: where the sensor bridge learns where every vehicle really is.

A source reads each vehicle's true state from outside the autopilot's estimator and puts it in the world frame
of the mission (x north, y east from ``sensors.origin``, z down from its altitude: NED, m), with the vehicle's
own clock beside it, so that the bridge can stamp measurements as the vehicle's own sensors would be stamped.

- :class:`Px4SihTruth`: PX4's SIH simulator sends its true state on its display link, HIL_STATE_QUATERNION
  at 25 Hz (lat, lon in 1e-7 deg, alt in mm, velocities in cm/s; its ``time_usec`` is 0), and
  HIL_ACTUATOR_CONTROLS at about 125 Hz, whose ``time_usec`` is PX4's clock. Vehicle i's arrive on UDP
  ``127.0.0.1:truth_base_port + i``.
- :class:`ArduPilotSitlTruth`: ArduPilot SITL's SIM_STATE (the simulator's position and NED velocity,
  ``lat_int``/``lon_int`` in 1e-7 deg; no timestamp), requested with SET_MESSAGE_INTERVAL on a MAVLink link of
  the vehicle (``sensors.truth_urls``, e.g. its SERIAL1 TCP port), with ATTITUDE beside it for the clock.

Both are read by :meth:`poll` (non-blocking) and sampled by :meth:`at` at a wall instant, extrapolated from the
newest sample with its velocity (at most :data:`MAX_AGE_S`). A sample's age is counted on the vehicle's clock from
the stamp of the clock message just before it in the stream (HIL_ACTUATOR_CONTROLS, ATTITUDE), not from when the
bridge read it: the bridge reads once a tick, so by arrival a 25 Hz sample's time is only known to within 40 ms,
which at the circling's 2 m/s put up to 8 cm of time jitter into the ranges made from it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from ..config.mission import GeodeticOrigin
from ..errors import LinkError
from ..link import commands as cmds
from ..link.base import VehicleAddress
from ..link.decode import local_offset_m
from ..link.mavlink_link import MavlinkLink, open_link
from ..link.timebase import ClockOffset

MAX_AGE_S = 0.25
"""s: a truth sample older than this (its vehicle or its link went quiet) is not extrapolated."""
BRIDGE_SOURCE = (245, 191)
"""(sysid, compid) the bridge speaks as on a truth link: the ground station's system, an onboard-computer
component. It sends no HEARTBEAT, so it never keeps an ArduPilot GCS failsafe from engaging."""
MSG_ATTITUDE, MSG_SIM_STATE = 30, 108
TRUTH_HZ = 25.0
REQUEST_AGAIN_S = 2.0
"""s: an ArduPilot truth link silent this long is asked for its streams again (the firmware was still booting)."""

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class TruthSample:
    """One vehicle's true state: ``wall`` s (arrival), ``p`` (3,) world NED m, ``v`` (3,) NED m/s, and ``vehicle_us``
    the vehicle's clock when it was taken, µs (None: not known; the arrival counts)."""

    wall: float
    p: tuple[float, float, float]
    v: tuple[float, float, float]
    vehicle_us: float | None = None


class TruthSource(Protocol):
    """What the sensor bridge reads (see the module docstring)."""

    n: int

    def poll(self, wall: float) -> None:
        """Read what arrived (no waiting); ``wall`` is now, s."""
        ...

    def at(self, wall: float) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
        """(p (n, 3) world NED m, v (n, 3) NED m/s, known (n,)) at wall time ``wall`` s."""
        ...

    def vehicle_us(self, i: int, wall: float) -> int | None:
        """Vehicle ``i``'s clock (µs since its boot) at wall time ``wall`` s; None until it was heard."""
        ...

    def close(self) -> None: ...


def geodetic_to_world(lat_deg: float, lon_deg: float, alt_m: float, origin: GeodeticOrigin) -> tuple[float, float,
                                                                                                       float]:
    """World NED (m) of a geodetic point: north and east from ``origin`` (local tangent plane), down from its
    altitude."""
    n, e = local_offset_m(lat_deg, lon_deg, origin.lat, origin.lon)
    return n, e, -(alt_m - origin.alt)


class _Links:
    """One MAVLink link per vehicle, read without blocking; samples kept per vehicle."""

    def __init__(self, links: Sequence[MavlinkLink], wall: Callable[[], float]) -> None:
        self.links = list(links)
        self.n = len(self.links)
        self.clocks = [ClockOffset() for _ in self.links]
        self.latest: list[TruthSample | None] = [None] * self.n
        self.stamp_us: list[float | None] = [None] * self.n
        """Per vehicle, the stamp of its newest clock message, µs of its clock: a truth sample after it was taken
        then (the firmware sends both from one loop)."""
        self._wall = wall

    def at(self, wall: float) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
        p = np.full((self.n, 3), np.nan)
        v = np.full((self.n, 3), np.nan)
        known = np.zeros(self.n, dtype=bool)
        for i, s in enumerate(self.latest):
            if s is None:
                continue
            now_us = self.clocks[i].vehicle_us(wall * 1e6)
            age = wall - s.wall if s.vehicle_us is None or now_us is None else (now_us - s.vehicle_us) * 1e-6
            if not -MAX_AGE_S <= age <= MAX_AGE_S:
                continue
            p[i] = np.add(s.p, np.multiply(s.v, age))
            v[i] = s.v
            known[i] = True
        return p, v, known

    def vehicle_us(self, i: int, wall: float) -> int | None:
        got = self.clocks[i].vehicle_us(wall * 1e6)
        return None if got is None else int(got)

    def close(self) -> None:
        for link in self.links:
            link.close()


def _open(urls: Sequence[str], sysids: Sequence[int], wall: Callable[[], float]) -> list[MavlinkLink]:
    links: list[MavlinkLink] = []
    try:
        for url, sysid in zip(urls, sysids, strict=True):
            links.append(open_link(url, sysid=sysid, wall_clock=wall, source=BRIDGE_SOURCE))
    except LinkError:
        for link in links:
            link.close()
        raise
    return links


class Px4SihTruth(_Links):
    """PX4 SIH's truth links (see the module docstring): vehicle i on ``udpin:127.0.0.1:base_port + i``."""

    def __init__(self, base_port: int, sysids: Sequence[int], origin: GeodeticOrigin,
                 wall: Callable[[], float]) -> None:
        urls = [f"udpin:127.0.0.1:{base_port + i}" for i in range(len(sysids))]
        super().__init__(_open(urls, sysids, wall), wall)
        self.origin = origin

    def poll(self, wall: float) -> None:
        for i, link in enumerate(self.links):
            for msg in link.drain():
                kind = msg.get_type()
                if kind == "HIL_ACTUATOR_CONTROLS" and msg.time_usec > 0:
                    self.clocks[i].update(wall * 1e6, float(msg.time_usec))
                    self.stamp_us[i] = float(msg.time_usec)
                elif kind == "HIL_STATE_QUATERNION":
                    p = geodetic_to_world(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3, self.origin)
                    self.latest[i] = TruthSample(wall, p, (msg.vx * 0.01, msg.vy * 0.01, msg.vz * 0.01),
                                                 self.stamp_us[i])


class ArduPilotSitlTruth(_Links):
    """ArduPilot SITL's SIM_STATE on one MAVLink link per vehicle (see the module docstring)."""

    def __init__(self, urls: Sequence[str], sysids: Sequence[int], origin: GeodeticOrigin,
                 wall: Callable[[], float]) -> None:
        super().__init__(_open(urls, sysids, wall), wall)
        self.origin = origin
        self.sysids = list(sysids)
        self._asked = [-math.inf] * self.n

    def _ask(self, i: int, wall: float) -> None:
        target = VehicleAddress(self.sysids[i])
        self.links[i].send([cmds.command_long(target, cmds.set_message_interval(MSG_SIM_STATE, TRUTH_HZ)),
                            cmds.command_long(target, cmds.set_message_interval(MSG_ATTITUDE, TRUTH_HZ))])
        self._asked[i] = wall

    def poll(self, wall: float) -> None:
        for i, link in enumerate(self.links):
            for msg in link.drain():
                take(self, i, msg, wall)
            last = self.latest[i]
            heard = -math.inf if last is None else last.wall
            if wall - max(heard, self._asked[i]) > REQUEST_AGAIN_S:
                self._ask(i, wall)


def take(source: ArduPilotSitlTruth, i: int, msg: Any, wall: float) -> None:
    """Apply one message of vehicle ``i``'s truth link: SIM_STATE (the truth) and ATTITUDE (its clock)."""
    kind = msg.get_type()
    if kind == "ATTITUDE":
        source.clocks[i].update(wall * 1e6, float(msg.time_boot_ms) * 1e3)
        source.stamp_us[i] = float(msg.time_boot_ms) * 1e3
    elif kind == "SIM_STATE":
        lat = msg.lat_int * 1e-7 if getattr(msg, "lat_int", 0) else float(msg.lat)
        lon = msg.lon_int * 1e-7 if getattr(msg, "lon_int", 0) else float(msg.lon)
        p = geodetic_to_world(lat, lon, float(msg.alt), source.origin)
        source.latest[i] = TruthSample(wall, p, (float(msg.vn), float(msg.ve), float(msg.vd)), source.stamp_us[i])


__all__ = [
    "ArduPilotSitlTruth",
    "Px4SihTruth",
    "TruthSample",
    "TruthSource",
    "geodetic_to_world",
]
