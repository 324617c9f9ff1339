"""Configuration of the multi-vehicle emulator: ports, clock, spawn positions, per-vehicle profiles."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import Enum

import numpy as np

AUTOPILOTS = ("px4", "ardupilot")
"""The emulator's personalities."""


class ClockMode(Enum):
    """How simulated time advances."""

    REALTIME = "realtime"
    """The emulator's own loop follows the wall clock."""
    LOCKSTEP = "lockstep"
    """Time moves only in :meth:`Emulator.advance`; each step period ends with the SWARM_STEP handshake."""


@dataclass(frozen=True)
class PortLayout:
    """UDP ports of vehicle i (0-based); the defaults are PX4 SITL's.

    API link: the vehicle binds ``bind_host:api_bind_base+i`` and sends to
    ``remote_host:api_remote_base+i`` (clients listen there, MAVSDK ``udpin://``). GCS link (only if
    ``gcs``): binds ``gcs_bind_base+i`` and sends to ``remote_host:gcs_remote_port`` (shared by all).
    Every link also answers whoever sends to it.
    """

    bind_host: str = "127.0.0.1"
    remote_host: str = "127.0.0.1"
    api_bind_base: int = 14580
    api_remote_base: int = 14540
    gcs: bool = False
    gcs_bind_base: int = 18570
    gcs_remote_port: int = 14550
    shared: bool = False
    """One API port for the whole swarm, like a radio network carrying every vehicle's MAVLink: every
    vehicle binds ``api_bind_base`` and sends to ``api_remote_base``; packets are told apart by system
    id (what arrives goes to the vehicle its target_system names, or to all), and a flush packs every
    vehicle's packets together into few datagrams."""

    def api_bind(self, i: int) -> int:
        return self.api_bind_base + (0 if self.shared else i)

    def api_remote(self, i: int) -> int:
        return self.api_remote_base + (0 if self.shared else i)

    def gcs_bind(self, i: int) -> int:
        return self.gcs_bind_base + i

    @staticmethod
    def from_base(base_port: int, gcs: bool = False, vehicles: int = 1, shared: bool = False) -> PortLayout:
        """Clients listen on ``base_port + i``, the emulator binds ``base_port + 40 + i`` (PX4's spacing),
        or ``base_port + vehicles + i`` for more than 40 vehicles (so the two ranges never overlap);
        ``shared``: every vehicle on ``base_port`` and ``base_port + max(40, vehicles)``."""
        return PortLayout(api_remote_base=base_port, api_bind_base=base_port + max(40, vehicles), gcs=gcs,
                          shared=shared)


@dataclass(frozen=True)
class VehicleProfile:
    """Airframe limits of one vehicle that cap the PX4 parameters (None: the parameter alone applies).

    The effective limit is ``min(parameter, profile)``: a profile models a weaker airframe, the
    parameter the controller setting a client can change.
    """

    max_speed_xy: float | None = None  # m/s
    max_acc_xy: float | None = None  # m/s^2


@dataclass(frozen=True)
class Geofence:
    """Keep-in fence of every vehicle, enforced as PX4 enforces an uploaded fence (action GF_ACTION).

    Horizontal limits are in the common world frame (x north, y east, m): a circle around
    ``circle_center`` of ``circle_radius`` and/or a ``polygon`` (vertices in order, >= 3). Altitudes
    are m above home (every home is on the ground, z = 0). Every part is optional; a vehicle is
    outside when it violates any given one. ``min_altitude`` counts only once the vehicle has climbed
    above it after takeoff (so taking off and landing never breach it).
    """

    circle_center: tuple[float, float] | None = None
    circle_radius: float | None = None
    polygon: tuple[tuple[float, float], ...] | None = None
    min_altitude: float | None = None
    max_altitude: float | None = None

    def __post_init__(self) -> None:
        if (self.circle_center is None) != (self.circle_radius is None):
            raise ValueError("a geofence circle needs both circle_center and circle_radius")
        if self.circle_center is not None and self.circle_radius is not None:
            center = tuple(float(c) for c in self.circle_center)
            if len(center) != 2 or not all(math.isfinite(c) for c in center):
                raise ValueError("circle_center must be a finite (x, y)")
            if not (self.circle_radius > 0.0 and math.isfinite(self.circle_radius)):
                raise ValueError("circle_radius must be positive")
            object.__setattr__(self, "circle_center", center)
            object.__setattr__(self, "circle_radius", float(self.circle_radius))
        if self.polygon is not None:
            poly = np.asarray(self.polygon, dtype=np.float64)
            if poly.ndim != 2 or poly.shape[0] < 3 or poly.shape[1] != 2 or not np.all(np.isfinite(poly)):
                raise ValueError("polygon must be at least 3 finite (x, y) vertices")
            object.__setattr__(self, "polygon", tuple((float(x), float(y)) for x, y in poly))
        for name in ("min_altitude", "max_altitude"):
            value = getattr(self, name)
            if value is not None and not (value >= 0.0 and math.isfinite(value)):
                raise ValueError(f"{name} must be a finite height >= 0")
        if (
            self.min_altitude is not None
            and self.max_altitude is not None
            and self.max_altitude <= self.min_altitude
        ):
            raise ValueError("max_altitude must be above min_altitude")


@dataclass(frozen=True)
class EmulatorConfig:
    """Everything needed to build an :class:`~sitl.mavlink.Emulator`.

    ``spawn_world`` gives each vehicle's home in the common world frame (x north, y east, metres;
    rows of 2 or 3 values, z must be 0: everyone starts on the ground). Vehicle i's local NED frame
    has its origin there, and its home latitude/longitude is derived from ``ref_lat_deg``/
    ``ref_lon_deg`` (the world origin) with a local tangent-plane approximation.
    """

    spawn_world: tuple[tuple[float, float], ...]
    spawn_yaw_deg: tuple[float, ...] | None = None
    sysid_start: int = 1
    ports: PortLayout = field(default_factory=PortLayout)
    clock: ClockMode = ClockMode.REALTIME
    physics_rate_hz: float = 100.0
    step_period_s: float = 0.1
    ack_timeout_s: float = 3.0
    ref_lat_deg: float = 47.397742  # PX4 SITL default home (Zurich)
    ref_lon_deg: float = 8.545594
    ref_alt_m: float = 488.0
    params: Mapping[str, float] = field(default_factory=dict)
    vehicle_params: tuple[Mapping[str, float] | None, ...] = ()
    profiles: tuple[VehicleProfile | None, ...] = ()
    api_rates_hz: Mapping[str, float] = field(default_factory=dict)
    """Overrides of default API-link stream rates by message name (0 disables)."""
    gcs_rates_hz: Mapping[str, float] = field(default_factory=dict)
    allowed_client_sysids: frozenset[int] | None = None
    """If set, traffic from any other sysid is ignored."""
    signing_key: bytes | None = field(default=None, repr=False)
    """MAVLink 2 signing key (32 bytes): outgoing packets are signed, signed incoming ones verified."""
    require_signing: bool = False
    """Drop every incoming packet that is not validly signed with ``signing_key`` (and not a replay)."""
    geofence: Geofence | None = None
    """Keep-in fence of every vehicle (GF_MAX_HOR_DIST / GF_MAX_VER_DIST apply with or without it)."""
    uwb_set: bool = False
    """Each vehicle's UWB ranges of a period go out as UWB_RANGE_SET (20 peers a message), not as one
    UWB_RANGE per peer."""
    autopilots: tuple[str, ...] = ()
    """Each vehicle's personality, ``px4`` or ``ardupilot`` (ArduCopter, :mod:`sitl.mavlink.ardupilot`);
    empty: every vehicle is PX4."""
    ardupilot_arming_delay_s: float = 42.0
    """ArduPilot personality: sim s after boot before the EKF has a position and arming is allowed
    (ArduCopter SITL: 41.6 s); GPS and the EKF origin come at the same fractions of it as in SITL."""
    ardupilot_params: tuple[Mapping[str, float] | None, ...] = ()
    """ArduPilot parameters (by their ArduPilot names) per vehicle, zero or one entry per vehicle."""

    def __post_init__(self) -> None:
        spawn = np.asarray(self.spawn_world, dtype=np.float64)
        if spawn.ndim != 2 or spawn.shape[0] < 1 or spawn.shape[1] not in (2, 3):
            raise ValueError("spawn_world must be a non-empty sequence of (x, y) or (x, y, 0) rows")
        if spawn.shape[1] == 3 and np.any(spawn[:, 2] != 0.0):
            raise ValueError("vehicles spawn on the ground: spawn z must be 0")
        if not np.all(np.isfinite(spawn)):
            raise ValueError("spawn_world must be finite")
        object.__setattr__(self, "spawn_world", tuple((float(r[0]), float(r[1])) for r in spawn))
        n = spawn.shape[0]
        if self.spawn_yaw_deg is not None and len(self.spawn_yaw_deg) != n:
            raise ValueError("spawn_yaw_deg needs one value per vehicle")
        if not 1 <= self.sysid_start <= 255 - n:
            raise ValueError("sysids must stay within 1..254")
        if self.physics_rate_hz < 50.0:
            raise ValueError("physics_rate_hz must be at least 50")
        if not (self.step_period_s > 0.0 and math.isfinite(self.step_period_s)):
            raise ValueError("step_period_s must be positive")
        if self.ack_timeout_s <= 0.0:
            raise ValueError("ack_timeout_s must be positive")
        if self.signing_key is not None and len(self.signing_key) != 32:
            raise ValueError("signing_key must have 32 bytes")
        if self.require_signing and self.signing_key is None:
            raise ValueError("require_signing needs a signing_key")
        for name, seq in (("vehicle_params", self.vehicle_params), ("profiles", self.profiles),
                          ("autopilots", self.autopilots), ("ardupilot_params", self.ardupilot_params)):
            if len(seq) not in (0, n):
                raise ValueError(f"{name} needs zero or one entry per vehicle")
        bad = sorted(set(self.autopilots) - set(AUTOPILOTS))
        if bad:
            raise ValueError(f"autopilots must be one of {', '.join(AUTOPILOTS)}, got {bad[0]!r}")
        if not (self.ardupilot_arming_delay_s >= 0.0 and math.isfinite(self.ardupilot_arming_delay_s)):
            raise ValueError("ardupilot_arming_delay_s must be a finite time >= 0")

    @property
    def n_vehicles(self) -> int:
        return len(self.spawn_world)

    @staticmethod
    def grid(n: int, spacing: float = 3.0, **kwargs: object) -> EmulatorConfig:
        """n vehicles on a square grid with ``spacing`` metres between neighbours, first at the origin."""
        cols = max(1, math.ceil(math.sqrt(n)))
        spawn = tuple((float((i // cols) * spacing), float((i % cols) * spacing)) for i in range(n))
        return EmulatorConfig(spawn_world=spawn, **kwargs)  # type: ignore[arg-type]

    def sysids(self) -> list[int]:
        return [self.sysid_start + i for i in range(self.n_vehicles)]

    def autopilot(self, i: int) -> str:
        """Vehicle i's personality (``px4`` unless ``autopilots`` says otherwise)."""
        return self.autopilots[i] if self.autopilots else "px4"


def spawn_array(config: EmulatorConfig) -> np.ndarray:
    """Spawn positions as an (n, 3) world array (z = 0)."""
    xy = np.asarray(config.spawn_world, dtype=np.float64)
    return np.column_stack([xy, np.zeros(len(xy))])


def profile_limits(config: EmulatorConfig) -> tuple[np.ndarray, np.ndarray]:
    """Per-vehicle (max_speed_xy, max_acc_xy) caps from the profiles, +inf where none."""
    n = config.n_vehicles
    speed = np.full(n, np.inf)
    acc = np.full(n, np.inf)
    for i, prof in enumerate(config.profiles):
        if prof is not None:
            if prof.max_speed_xy is not None:
                speed[i] = prof.max_speed_xy
            if prof.max_acc_xy is not None:
                acc[i] = prof.max_acc_xy
    return speed, acc
