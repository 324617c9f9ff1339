"""The mission file schema (``missions/*.yaml``); see docs/missions.md.

Types and ranges are checked by the models; relations between keys (counts, the graph's
Assumption 1, Theorem 2) by :func:`consistency`, which reports the key path of each problem.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import AliasChoices, BeforeValidator, Field, field_serializer, model_validator

from ..core import graph
from .types import Bool, Int, NonNeg, NonNegInt, Num, Pos, PosInt, Section, Str, Vec2

LinkBackend = Literal["pymavlink", "mavsdk"]
"""How swarmctl drives a MAVLink vehicle's commands (docs/flying.md): its own pymavlink sequence or MAVSDK's."""


class VehicleEntry(Section):
    """One vehicle's own settings (``vehicles.fleet``). They win over the mission's ``vehicles`` keys,
    which win over the vehicle's profile, which wins over the defaults (docs/missions.md)."""

    id: PosInt
    """Vehicle id, from 1 (the order of ``initial_positions``)."""
    url: Str | None = None
    """``udpin:HOST:PORT``, ``udpout:HOST:PORT``, ``tcp:HOST:PORT``, ``serial:DEVICE[:BAUD]`` (``swarmctl fly`` and
    ``swarmctl agent`` reach the vehicle there); None: the built-in SITL."""
    sysid: Annotated[Int, Field(ge=1, le=254)] | None = None
    """MAVLink system id of the autopilot; None: the first autopilot heard on the link."""
    profile: Str | None = None
    """This vehicle's profile (name or path); None: ``vehicles.profile``."""
    altitude: Pos | None = None
    """Flight altitude, m; None: ``vehicles.altitude``, else the profile's."""
    link: LinkBackend | None = None
    """None: ``vehicles.link``, else the profile's."""
    mesh: Str | None = None
    """``HOST:PORT`` where this vehicle's agent (``swarmctl agent``) takes its neighbours' messages; None: the
    mesh layout of ``comms.mesh`` (docs/deploy.md)."""
    feed: Str | None = None
    """``udpin:HOST:PORT`` where the vehicle's swarm sensors arrive when they are not on its autopilot link:
    UWB_RANGE(_SET) and TARGET_DETECTION in the swarmctl dialect, sent with the vehicle's system id (a UWB
    module's or a camera's bridge on the companion computer; a Crazyflie's feed). None: the autopilot link
    (the emulator), or for a Crazyflie its default feed (docs/hardware.md)."""


class VehiclesConfig(Section):
    profile: Str = "generic_quad"
    """Profile name (``vehicles/<name>.yaml``) or a path to a profile file."""
    count: Annotated[Int, Field(ge=1, le=4096)]
    initial_positions: tuple[Vec2, ...]
    """World-frame start positions, m (simulation only; never given to an agent)."""
    altitude: Pos | tuple[Pos, ...] | None = None
    """Flight altitude, m: one for all, one per vehicle, or the profile's default."""
    link: LinkBackend | None = None
    """None: each vehicle's profile decides (pymavlink unless it says otherwise)."""
    fleet: tuple[VehicleEntry, ...] | None = Field(None, validation_alias=AliasChoices("fleet", "links"))
    """Per-vehicle settings (``links`` is the older name of this list). With ``url`` on every vehicle,
    ``swarmctl fly`` flies those vehicles; without any, the built-in SITL."""
    base_port: Annotated[Int, Field(ge=1024, le=65535)] | None = None
    """Vehicle i (from 0) listens on ``udpin:127.0.0.1:base_port + i``, sysid i + 1 (PX4 SITL: 14540)."""

    def entry(self, vid: int) -> VehicleEntry | None:
        """The ``fleet`` entry of vehicle ``vid`` (from 1), if it has one."""
        for e in self.fleet or ():
            if e.id == vid:
                return e
        return None

    @property
    def external(self) -> bool:
        """True when the mission names its vehicles' links (real vehicles, or an emulator started apart)."""
        return self.base_port is not None or any(e.url is not None for e in self.fleet or ())


class TopologyConfig(Section):
    kind: Literal["ring", "complete", "circulant", "custom"] = "ring"
    weight: Annotated[Pos, Field(le=1e3)] = 1.0 / 3.0
    """a_ij of every edge."""
    target_weight: Annotated[Pos, Field(le=1e3)] = 1.0 / 3.0
    """a_i0 of every vehicle."""
    offsets: tuple[PosInt, ...] | None = None
    adjacency: tuple[tuple[NonNeg, ...], ...] | None = None
    rewire: Bool = True
    """Range and estimate the graph's bypass edges (a ring's i ~ i±2) too, and use one while a vehicle it
    passes through is silent, so that a lost vehicle leaves the others connected (docs/safety.md)."""


class ConstantVelocity(Section):
    kind: Literal["constant_velocity"]
    velocity: Vec2
    """m/s."""


class RotatingAcceleration(Section):
    """u_0,k = R(2 pi k / period_steps) [0, magnitude] (paper, simulation 2)."""

    kind: Literal["rotating_acceleration"]
    magnitude: NonNeg
    period_steps: PosInt
    initial_velocity: Vec2 = (0.0, 0.0)


class Circle(Section):
    """A circle path starting at ``target.initial_position``; negative speed runs clockwise."""

    kind: Literal["circle"]
    center: Vec2
    radius: Pos
    speed: Num


class Waypoints(Section):
    kind: Literal["waypoints"]
    points: Annotated[tuple[Vec2, ...], Field(min_length=1)]
    speed: Pos
    loop: Bool = False


Motion = Annotated[ConstantVelocity | RotatingAcceleration | Circle | Waypoints, Field(discriminator="kind")]


class TargetConfig(Section):
    initial_position: Vec2 = (0.0, 0.0)
    motion: Motion
    process_noise: NonNeg = 0.0
    """Variance of the target's random acceleration, m^2 s^-4 (0: none)."""


class FormationConfig(Section):
    radius: Pos
    """rho, m."""
    phase_step: Annotated[Num, Field(gt=-np.pi, lt=np.pi)]
    """delta theta, rad per step; negative = clockwise."""
    coupling: tuple[Num, ...] | None = None
    """K_1..K_n; None = the paper's rule K_l = 1 (l < n), K_n = -1, applied to the vehicles seen."""
    phase_graph: Literal["complete", "topology"] = "complete"
    phase_init: Literal["bearing", "random"] = "bearing"
    phase_weight: Pos | None = None
    """a_ij in the oscillator for the complete phase graph (default: topology.weight)."""
    phase_max_age: Pos = 1.0
    """s: relayed phases older than this leave the oscillator sum."""
    safe_distance: Pos | None = None
    """m: warn when two desired positions come closer (default: collision d_safe, else radius / 2)."""


class RlseConfig(Section):
    forgetting: Annotated[Num, Field(gt=0, lt=1)] = 0.9
    gamma0: Pos = 1.0
    gamma_max: Pos = 1000.0
    outlier_gate: Pos | None = 1.0
    """Skip a range whose RLSE innovation exceeds this many times its consistency bound (docs/safety.md);
    null: use every range, as the paper."""


class DkfConfig(Section):
    consensus_gain: NonNeg | None = None
    """epsilon of the consensus term (default: CONSENSUS_BUDGET / degree, 0.1 on a ring)."""
    p0: Pos = 1.0
    target_process_noise: NonNeg = 0.04
    vehicle_process_noise: NonNeg = 0.001
    warm_start: Bool = True
    indirect_weighting: Literal["adaptive", "paper"] = "adaptive"
    """How much an aligned neighbour measurement counts: by its learnt error, or like a direct one (paper)."""
    min_measurement_std: Pos = 0.001
    """m: floor of the noise std the filter assumes (noise-free missions still need R > 0)."""
    consensus_gate: Pos | None = 10.0
    """m: a neighbour whose aligned target estimate is farther than this from the agent's own prediction
    is left out of its consensus and indirect measurements (null: every neighbour counts, as the paper)."""


class EstimatorConfig(Section):
    rlse: RlseConfig = RlseConfig()
    dkf: DkfConfig = DkfConfig()
    message_max_age: Pos = 0.5
    """s: older neighbour messages are ignored."""
    screen: Bool = True
    """Refuse impossible odometry jumps and target detections far from the DKF's prediction
    (core.agent.screen); false: take every measurement, as the paper."""


class CollisionConfig(Section):
    k1: Pos
    k2: Pos
    d_safe: Pos
    """m: where the repulsive field acts (the proximity sensing reaches 2 d_safe)."""
    u_max: Pos
    """U_safe, m/s^2."""
    priority: Bool = True
    """Cancel the closing part of the command near a vehicle (false: the paper's plain sum)."""
    yield_distance: Annotated[Num, Field(gt=0, le=1)] = 0.75
    """The yield acts within yield_distance * d_safe (looking two periods ahead); the paper's field acts
    within d_safe."""


class ControllerConfig(Section):
    kp: Pos = 0.9
    kv: Pos = 0.5
    u_max: Pos = 0.7
    """U_trac, m/s^2."""
    setpoint: Literal["acceleration", "velocity"] | None = None
    """None: the vehicle profile's preference."""
    velocity_compensation: Bool = True
    """Velocity setpoints lead by T / (1 - exp(-T / tau)) so the profile's first-order velocity loop realises
    u_i (false: the paper's v_hat + T u, of which the vehicle realises only the share 1 - exp(-T / tau))."""
    collision: CollisionConfig | None = None
    range_gate: Pos | None = 0.1
    """An edge enters u_trac only while | |p_hat_ij| - d_ij | <= range_gate * d_ij (null: always, as the paper)."""
    formation_gate: Pos | None = 10.0
    """m: an edge enters u_trac only while |p_hat_ij - (p*_i - p*_j)| <= formation_gate, so that a vehicle far
    out of place (back from an absence) flies back to its slot instead of pulling its neighbours to it (null:
    always, as the paper). Keep it above the formation errors of the start: about 2 rho on track.yaml."""
    allow_unproven_gains: Bool = False


class GeodeticOrigin(Section):
    """Where the world frame's origin is on the globe (x north, y east, altitude up from ``alt``)."""

    lat: Annotated[Num, Field(ge=-90, le=90)]
    """deg."""
    lon: Annotated[Num, Field(ge=-180, le=180)]
    """deg."""
    alt: Annotated[Num, Field(ge=-1000, le=1e5)] = 0.0
    """m AMSL: the ground of the world frame."""


class SensorsConfig(Section):
    odometry_noise: NonNeg = 0.01
    range_noise: NonNeg = 0.01
    target_noise: NonNeg = 0.01
    camera_fov_deg: Annotated[Num, Field(gt=0, lt=180)] = 90.0
    uwb_message: Literal["set", "single"] = "set"
    """How the UWB modules report over MAVLink: one UWB_RANGE_SET per ranging round (all peers), or
    one UWB_RANGE per peer (swarmctl reads both)."""
    source: Literal["world", "px4_sih", "ardupilot_sitl"] = "world"
    """Who makes the swarm sensors: ``world``, the built-in world or emulator; else swarmctl's sensor bridge
    makes them from a truth source with this section's noise models (docs/missions.md, "Sensors")."""
    origin: GeodeticOrigin | None = None
    """The world frame's geodetic origin, for the SITL truth sources (their truth is geodetic)."""
    truth_base_port: Annotated[Int, Field(ge=1024, le=65535)] = 19410
    """``px4_sih``: vehicle i's SIH truth link (HIL_STATE_QUATERNION) arrives on UDP 127.0.0.1:truth_base_port+i
    (PX4 sends it to 19410 + PX4_PORT_OFFSET + instance)."""
    truth_urls: tuple[Str, ...] = ()
    """``ardupilot_sitl``: one MAVLink URL per vehicle where its SIM_STATE is read (e.g. the SITL's SERIAL1,
    ``tcp:127.0.0.1:5762``); empty: requested on each vehicle's own link."""
    feed_base_port: Annotated[Int, Field(ge=1024, le=65535)] = 47700
    """The bridge sends vehicle i's measurements to UDP 127.0.0.1:feed_base_port+i (its ``vehicles.fleet``
    entry's ``feed`` wins), where ``fly`` or ``agent`` listens."""


class Obstacle(Section):
    center: Vec2
    radius: Pos


class Occlusion(Section):
    vehicles: Annotated[tuple[PosInt, ...], Field(min_length=1)]
    """Vehicle ids, from 1."""
    start: NonNeg
    end: Pos


class WorldConfig(Section):
    obstacles: tuple[Obstacle, ...] = ()
    occlusions: tuple[Occlusion, ...] = ()
    process_noise: NonNeg = 0.001
    """Q_i: variance of the vehicles' random acceleration, m^2 s^-4."""
    substeps: PosInt = 1
    origin_spread: NonNeg = 100.0
    """m: each vehicle's odometry origin is uniform in +-spread (agents never learn it)."""


class MeshConfig(Section):
    """The swarm network between companion-side agents (``swarmctl agent``, docs/deploy.md)."""

    host: Str = "127.0.0.1"
    """Where agent i listens when its ``vehicles.fleet`` entry gives no ``mesh`` address (loopback: every agent on
    one machine, as in the tests)."""
    base_port: Annotated[Int, Field(ge=1024, le=65535)] = 47600
    """Agent i (from 0) listens on ``host:base_port + i`` (a private range, away from MAVLink's 14540-14600)."""
    barrier_timeout: Annotated[Pos, Field(le=3600)] = 60.0
    """s (wall): the start barrier gives up when a neighbour is still unheard after this long."""
    step_wait: Annotated[Pos, Field(le=60)] = 2.0
    """s (wall), lockstep only: how long an agent waits for a neighbour's message of the current step before
    it goes on without it (a killed neighbour must not stop the swarm)."""
    phase_chunks_per_step: PosInt | None = None
    """AGENT_PHASES messages (16 phase-table entries each) an agent sends per step, in turn; None: the whole
    table every step. Fewer keep large swarms' traffic bounded, at the price of older relayed phases: keep
    ``formation.phase_max_age`` above diameter x ceil(N / 16 / this) steps (docs/large-swarms.md)."""


class CommsConfig(Section):
    drop: Annotated[Num, Field(ge=0, lt=1)] = 0.0
    latency_steps: NonNegInt = 0
    mesh: MeshConfig = MeshConfig()


class _TimedFault(Section):
    start: NonNeg = 0.0
    """s of mission time."""
    end: Pos | None = None
    """s; null: to the end of the mission."""

    def active(self, t: float) -> bool:
        return self.start <= t and (self.end is None or t < self.end)


class _VehicleFault(_TimedFault):
    vehicles: tuple[PosInt, ...] | None = None
    """The vehicles it hits (ids from 1); null: all."""


class _RandomFault(_VehicleFault):
    probability: Annotated[Num, Field(gt=0, le=1)]
    """Per measurement or message, in the window."""


class UwbOutliers(_RandomFault):
    """Non-line-of-sight UWB ranges: each range the vehicles measure reads ``bias`` m long."""

    kind: Literal["uwb_outliers"]
    bias: Num = 2.0
    """m, added to the true range (NLOS: the pulse takes a longer path)."""


class MessageLoss(_TimedFault):
    """Inter-agent messages are lost with ``probability`` (instead of ``comms.drop``) in the window."""

    kind: Literal["message_loss"]
    probability: Annotated[Num, Field(ge=0, lt=1)]


class DetectionOutliers(_RandomFault):
    """False target detections: the camera reports the target ``bias`` m away, in a random direction
    (a reflection, another object)."""

    kind: Literal["detection_outliers"]
    bias: Pos = 2.0


class VehicleLost(Section):
    """At ``at`` s vehicle ``vehicle`` is lost: it stops dead, leaves the world (no ranges, no camera,
    no messages) and the others carry on without it; at ``returns_at`` s (null: never) it is back
    where it stopped (headless only)."""

    kind: Literal["vehicle_lost"]
    vehicle: PosInt
    at: NonNeg
    returns_at: Pos | None = None


class MessageCorruption(_RandomFault):
    """Messages of the vehicles arrive with impossible content (NaN or 1e12 estimates): a faulty sender
    or a corrupted frame."""

    kind: Literal["message_corruption"]


class MessageReplay(_RandomFault):
    """A message of the vehicles is replaced by that sender's message of ``age`` steps earlier (a
    replay or a reordering)."""

    kind: Literal["message_replay"]
    age: PosInt = 5


class OcclusionFault(_VehicleFault):
    """The cameras of the vehicles cannot see the target in the window."""

    kind: Literal["occlusion"]


class OdometryDropout(_VehicleFault):
    """The vehicles get no odometry displacement delta_i in the window (headless only)."""

    kind: Literal["odometry_dropout"]


class OriginJump(Section):
    """At ``at`` s the private odometry frame of ``vehicles`` (null: all) jumps by ``offset`` m, as a
    GPS-aided estimator does when it resets (headless only)."""

    kind: Literal["origin_jump"]
    at: NonNeg
    offset: Vec2
    vehicles: tuple[PosInt, ...] | None = None


class MessageLatency(_TimedFault):
    """Inter-agent messages arrive ``steps`` periods late (instead of ``comms.latency_steps``) in the window."""

    kind: Literal["message_latency"]
    steps: Annotated[Int, Field(ge=0, le=100)]


class LinkCut(_TimedFault):
    """The MAVLink link of ``vehicles`` is cut in the window: ``up`` (nothing from swarmctl reaches the
    vehicle), ``down`` (nothing from the vehicle reaches swarmctl) or ``both`` (fly only)."""

    kind: Literal["link_cut"]
    vehicles: Annotated[tuple[PosInt, ...], Field(min_length=1)]
    direction: Literal["up", "down", "both"] = "both"


class ControllerStopped(Section):
    """At ``at`` s the controller of ``vehicle`` stops (a crashed process): no setpoints, heartbeats or
    agent messages from it; at ``restarts_at`` s (null: never) it starts again from scratch (fly only)."""

    kind: Literal["controller_stopped"]
    vehicle: PosInt
    at: NonNeg
    restarts_at: Pos | None = None


class LowBattery(Section):
    """At ``at`` s the batteries of ``vehicles`` read ``remaining`` per cent (a failing cell; fly only:
    the vehicle's low-battery failsafe reacts)."""

    kind: Literal["low_battery"]
    vehicles: Annotated[tuple[PosInt, ...], Field(min_length=1)]
    at: NonNeg
    remaining: Annotated[Num, Field(ge=0, le=100)]


HEADLESS_ONLY = ("odometry_dropout",)
"""Fault kinds ``swarmctl fly`` cannot inject: over MAVLink a vehicle without odometry leaves the formation and
holds, where the headless agent dead-reckons (``origin_jump`` is the emulator's: its reported position jumps)."""
MAVLINK_ONLY = ("link_cut", "controller_stopped", "low_battery")
"""Fault kinds that need a MAVLink vehicle's link and failsafes: ``swarmctl sim`` refuses them."""

Fault = Annotated[UwbOutliers | DetectionOutliers | MessageLoss | MessageLatency | MessageCorruption | MessageReplay
                  | OcclusionFault | OdometryDropout | OriginJump | VehicleLost | LinkCut | ControllerStopped
                  | LowBattery,
                  Field(discriminator="kind")]
"""Timed fault events of a mission (docs/safety.md)."""


class FenceCircle(Section):
    center: Vec2
    """World frame (x north, y east), m."""
    radius: Annotated[Pos, Field(le=1e6)]


class GeofenceConfig(Section):
    """Keep-in region of every vehicle, world frame (the emulator enforces it as PX4 does an uploaded
    fence; the action is the profile's ``failsafe.geofence_action``)."""

    circle: FenceCircle | None = None
    polygon: Annotated[tuple[Vec2, ...], Field(min_length=3, max_length=256)] | None = None
    """Vertices in order (x north, y east), m."""
    min_altitude: NonNeg | None = None
    """m above home; only checked once the vehicle is airborne above it."""
    max_altitude: Annotated[Pos, Field(le=1e5)] | None = None
    """m above home."""

    def outside(self, x: float, y: float, altitude: float) -> bool:
        """(``x``, ``y``) world m, ``altitude`` m above home lie outside the keep-in region (the circle, the
        polygon by the even-odd rule, or above ``max_altitude``; ``min_altitude`` needs the climb's history)."""
        if self.circle is not None:
            cx, cy = self.circle.center
            if math.hypot(x - cx, y - cy) > self.circle.radius:
                return True
        if self.polygon is not None:
            inside = False
            pts = self.polygon
            for (x0, y0), (x1, y1) in zip(pts, pts[1:] + pts[:1], strict=True):
                if (y0 > y) != (y1 > y) and x < x0 + (y - y0) * (x1 - x0) / (y1 - y0):
                    inside = not inside
            if not inside:
                return True
        return self.max_altitude is not None and altitude > self.max_altitude


class SafetyConfig(Section):
    """The swarm side's health monitor and separation guard (docs/safety.md)."""

    heartbeat_timeout: Annotated[Pos, Field(le=60)] = 1.5
    """s without a HEARTBEAT after which a vehicle is declared lost and leaves the formation."""
    telemetry_timeout: Annotated[Pos, Field(le=60)] = 1.0
    """s without a position while heartbeats arrive: the vehicle is unhealthy, leaves and is landed."""
    rejoin: Bool = True
    """A vehicle lost by silence rejoins when it is heard again (after a preflight; re-armed if needed)."""
    min_separation: NonNeg | None = None
    """m: two vehicles closer than this make an ``unsafe`` event, a line in the summary and a non-zero exit
    status (the run goes on); null: twice the largest airframe ``span`` of the fleet's profiles; 0: off."""
    hard_separation: NonNeg | None = None
    """m: two vehicles closer than this stop everything (all hold, then land); null: no emergency stop."""
    on_output_failure: Literal["continue", "land"] = "continue"
    """A file of the run directory that cannot be written (a full disk): ``continue`` the flight, what the file
    would hold kept in memory and written again at the end; or ``land`` every vehicle. Either way it is
    reported once, with the file's name, and the exit status is 4 if it is still lost at the end."""
    max_covariance: Annotated[Pos, Field(le=1e12)] = 1e4
    """m^2: a target covariance trace above this (or a non-finite estimate) marks the estimator insane."""


class MetricsConfig(Section):
    tail_fraction: Annotated[Num, Field(gt=0, le=1)] = 0.25
    settle_threshold: Pos | None = None
    """m; None = 0.1 x formation radius."""


def _signing_key(value: Any) -> str:
    from ..link.signing import key_problem

    problem = key_problem(value)
    if problem is not None:
        raise ValueError(problem)  # the message never quotes the value
    return str(value).strip()


def _env_name(value: Any) -> str:
    from ..link.signing import env_name_problem

    problem = env_name_problem(value)
    if problem is not None:
        raise ValueError(problem)
    return str(value)


class SecurityConfig(Section):
    """MAVLink 2 message signing (docs/safety.md): one key source at most."""

    signing_key: Annotated[str, BeforeValidator(_signing_key)] | None = Field(default=None, repr=False)
    """64 hex digits (32 bytes), quoted. Never written to the run directory (its mission.yaml gets null)."""
    signing_key_file: Str | None = None
    """A file holding 64 hex digits or 32 raw bytes (relative paths: from the mission file's directory)."""
    signing_key_env: Annotated[str, BeforeValidator(_env_name)] | None = None
    """The name of an environment variable holding 64 hex digits."""
    require_signing: Bool = False
    """Unsigned (or badly signed, or replayed) packets are dropped: by the built-in emulator and by swarmctl."""

    @field_serializer("signing_key")
    def _hide_key(self, value: str | None) -> None:
        return None  # a dump (run directory, child emulator's copy, metrics) never holds the key

    @model_validator(mode="after")
    def _one_source(self) -> SecurityConfig:
        given = [k for k in ("signing_key", "signing_key_file", "signing_key_env") if getattr(self, k) is not None]
        if len(given) > 1:
            raise ValueError(f"give at most one of signing_key, signing_key_file, signing_key_env (got {len(given)})")
        return self

    @property
    def has_key(self) -> bool:
        return any(v is not None for v in (self.signing_key, self.signing_key_file, self.signing_key_env))


class Mission(Section):
    name: Str
    seed: NonNegInt = 0
    duration: Annotated[Pos, Field(le=1e7)]
    """s."""
    period: Annotated[Pos, Field(le=10)] = 0.1
    """T, s."""
    vehicles: VehiclesConfig
    topology: TopologyConfig = TopologyConfig()
    target: TargetConfig
    formation: FormationConfig
    estimator: EstimatorConfig = EstimatorConfig()
    controller: ControllerConfig = ControllerConfig()
    sensors: SensorsConfig = SensorsConfig()
    world: WorldConfig = WorldConfig()
    comms: CommsConfig = CommsConfig()
    faults: tuple[Fault, ...] = ()
    metrics: MetricsConfig = MetricsConfig()
    security: SecurityConfig = SecurityConfig()
    geofence: GeofenceConfig | None = None
    safety: SafetyConfig = SafetyConfig()

    @property
    def steps(self) -> int:
        """Number of control steps, round(duration / period)."""
        return int(round(self.duration / self.period))

    def adjacency(self) -> np.ndarray:
        """A_f (n, n) of the sensing/communication graph."""
        n, t = self.vehicles.count, self.topology
        if t.kind == "ring":
            return graph.ring(n, t.weight)
        if t.kind == "complete":
            return graph.complete(n, t.weight)
        if t.kind == "circulant":
            return graph.circulant(n, list(t.offsets or ()), t.weight)
        return np.asarray(t.adjacency, dtype=float) * t.weight

    def slots(self) -> graph.SlotTable:
        """The agents' neighbour slots: the graph's edges, then (``topology.rewire``) its bypass edges."""
        return graph.slot_table(self.adjacency(), self.topology.rewire)

    def target_weights(self) -> np.ndarray:
        """a_i0 (n,)."""
        return np.full(self.vehicles.count, self.topology.target_weight)

    def altitudes(self, default: float) -> np.ndarray:
        """Flight altitude per vehicle (n,), m."""
        alt = self.vehicles.altitude
        if alt is None:
            alt = default
        return np.broadcast_to(np.asarray(alt, dtype=float), (self.vehicles.count,)).copy()

    def settle_threshold(self) -> float:
        """m: ``metrics.settle_threshold``, else 0.1 rho (the estimation series' threshold)."""
        return self.metrics.settle_threshold or 0.1 * self.formation.radius

    def target_accel_bound(self) -> float | None:
        """U_0, m/s^2: the largest ||u_0,k|| of the target's motion (0 at constant velocity, v^2 / r on a
        circle); None for waypoints, whose corners turn the velocity within one step (no bound)."""
        motion = self.target.motion
        if isinstance(motion, ConstantVelocity):
            return 0.0
        if isinstance(motion, RotatingAcceleration):
            return motion.magnitude
        if isinstance(motion, Circle):
            return motion.speed**2 / motion.radius
        return None

    def lag_bound(self) -> float | None:
        """m: Theorem 3's ultimate bound T U_0 / (1 - sigma_max) for this mission's gains, graph and target
        (eta = 0: the settle threshold stands for the noise); None when U_0 is unknown."""
        u0 = self.target_accel_bound()
        if u0 is None:
            return None
        if u0 == 0.0:
            return 0.0
        c = self.controller
        eig = graph.eigenvalues_f(self.adjacency(), self.target_weights())
        radius = graph.theorem2(c.kp, c.kv, self.period, c.u_max, eig).spectral_radius
        return graph.theorem3_bound(radius, self.period, u0)

    def consensus_gain(self) -> float:
        """epsilon of the DKF's consensus: ``estimator.dkf.consensus_gain``, else CONSENSUS_BUDGET over
        the sensing graph's largest degree (the paper's 0.1 on its ring; docs/large-swarms.md)."""
        gain = self.estimator.dkf.consensus_gain
        if gain is not None:
            return gain
        degree = int((self.adjacency() > 0).sum(axis=1).max()) if self.vehicles.count > 1 else 1
        return CONSENSUS_BUDGET / max(degree, 1)

    def phase_weight(self) -> float:
        """a_ij of the oscillator's complete phase graph: ``formation.phase_weight``, else
        ``topology.weight`` held to (n - 1) a T <= PHASE_STEP_BUDGET, the paper's own n = 4 setting, so
        that the even spread stays stable as n grows (docs/large-swarms.md)."""
        f, n = self.formation, self.vehicles.count
        if f.phase_weight is not None:
            return f.phase_weight
        if n < 2:
            return self.topology.weight
        return min(self.topology.weight, PHASE_STEP_BUDGET / ((n - 1) * self.period))

    def safe_distance(self) -> float:
        if self.formation.safe_distance is not None:
            return self.formation.safe_distance
        if self.controller.collision is not None:
            return self.controller.collision.d_safe
        return 0.5 * self.formation.radius


Problem = tuple[str, str]
"""(key path, what is wrong)."""

CONSENSUS_BUDGET = 0.2
"""epsilon times the degree of the default consensus gain: the paper's ring (0.1 x 2). Noise-free, 0.25
already diverges."""
PHASE_STEP_BUDGET = 0.1
"""(n - 1) a T of the default phase weight: the paper's ring of four (a = 1/3, T = 0.1 s)."""


def _link_problems(v: VehiclesConfig) -> list[Problem]:
    """Per-vehicle settings: ids within 1..count and not repeated, a URL for every vehicle or for none,
    parseable mesh addresses, distinct system ids (the URLs' grammar depends on the vehicle's profile: the
    loader checks them)."""
    from ..link.url import parse_url  # the URL grammar lives with the links

    n = v.count
    with_url = [e for e in v.fleet or () if e.url is not None]
    if with_url and v.base_port is not None:
        return [("vehicles.base_port", "give either vehicle URLs (vehicles.fleet) or vehicles.base_port, not both")]
    if v.base_port is not None and v.base_port + n - 1 > 65535:
        return [("vehicles.base_port", f"base_port + count - 1 must be <= 65535, got {v.base_port + n - 1}")]
    problems: list[Problem] = []
    seen: set[int] = set()
    for k, e in enumerate(v.fleet or ()):
        if not 1 <= e.id <= n or e.id in seen:
            why = "is repeated" if e.id in seen else f"is out of range (vehicle ids run from 1 to {n})"
            problems.append((f"vehicles.fleet[{k}].id", f"id {e.id} {why}"))
        seen.add(e.id)
        if e.feed is not None:
            try:
                parse_url(e.feed)
            except ValueError as exc:
                problems.append((f"vehicles.fleet[{k}].feed", str(exc)))
        if e.mesh is not None and not _host_port(e.mesh):
            problems.append((f"vehicles.fleet[{k}].mesh", f"must be HOST:PORT with a port in 1..65535, got {e.mesh!r}"))
    lacking = sorted(set(range(1, n + 1)) - {e.id for e in with_url}) if with_url else []
    if lacking:
        problems.append(("vehicles.fleet", f"give a url for every vehicle or for none: vehicle {lacking[0]} has none"))
    sysids = [e.sysid for e in v.fleet or () if e.sysid is not None]
    for s in sorted(set(sysids)):
        if sysids.count(s) > 1:
            problems.append(("vehicles.fleet", f"sysid {s} is given to more than one vehicle"))
            break
    return problems


def _host_port(text: str) -> bool:
    host, sep, port = text.rpartition(":")
    return bool(sep and host and port.isdigit() and 1 <= int(port) <= 65535)


def _sensor_source_problems(m: Mission) -> list[Problem]:
    """A truth source has what it needs: an origin for the geodetic SITL truth, a URL per vehicle, ports in
    range, external vehicles."""
    from ..link.url import parse_url  # the URL grammar lives with the links

    s, n = m.sensors, m.vehicles.count
    out: list[Problem] = []
    if s.source in ("px4_sih", "ardupilot_sitl") and s.origin is None:
        out.append(("sensors.origin", f"required for sensors.source: {s.source} (the world frame's lat, lon, alt)"))
    if s.truth_urls and s.source != "ardupilot_sitl":
        out.append(("sensors.truth_urls", f"only used with sensors.source: ardupilot_sitl, not {s.source}"))
    if s.truth_urls and len(s.truth_urls) != n:
        out.append(("sensors.truth_urls", f"has {len(s.truth_urls)} URLs but vehicles.count is {n}"))
    for k, url in enumerate(s.truth_urls):
        try:
            parse_url(url)
        except ValueError as exc:
            out.append((f"sensors.truth_urls[{k}]", str(exc)))
    if s.truth_base_port + n - 1 > 65535:
        out.append(("sensors.truth_base_port", f"truth_base_port + count - 1 must be <= 65535, got "
                                               f"{s.truth_base_port + n - 1}"))
    if s.feed_base_port + n - 1 > 65535:
        out.append(("sensors.feed_base_port", f"feed_base_port + count - 1 must be <= 65535, got "
                                              f"{s.feed_base_port + n - 1}"))
    if s.source != "world" and not m.vehicles.external:
        out.append(("sensors.source", f"{s.source} makes the sensors of external vehicles (vehicles.fleet urls or "
                                      "vehicles.base_port); the built-in emulator makes its own: use world"))
    return out


RLSE_MEMORY_RAD = 0.5
"""Least turn of the pattern (rad) the RLSE's forgetting should keep in memory (docs/large-swarms.md)."""


def consistency(m: Mission) -> tuple[list[Problem], list[Problem]]:
    """Relations between keys. Returns (errors, warnings), each a list of (key, message)."""
    errors: list[Problem] = []
    warnings: list[Problem] = []
    if m.security.require_signing and not m.security.has_key:
        # A warning, not an error: a run directory's mission.yaml never holds an inline key and must still
        # load for reports; flying it fails (see swarmctl.link.signing.mission_signing).
        warnings.append(
            ("security.require_signing", "needs a key (signing_key, signing_key_file or signing_key_env) to fly")
        )
    host = m.comms.mesh.host
    if not m.security.has_key and host not in ("127.0.0.1", "localhost", "::1") and not host.startswith("127."):
        warnings.append(("comms.mesh.host", f"{host} takes the swarm's messages from the network unsigned: anyone who "
                         "reaches the port can feed the agents (give security.signing_key_file; docs/deploy.md)"))
    n = m.vehicles.count
    if len(m.vehicles.initial_positions) != n:
        errors.append(
            (
                "vehicles.initial_positions",
                f"has {len(m.vehicles.initial_positions)} position(s) but vehicles.count is {n}",
            )
        )
    alt = m.vehicles.altitude
    if isinstance(alt, tuple) and len(alt) != n:
        errors.append(("vehicles.altitude", f"has {len(alt)} values but vehicles.count is {n}"))
    errors.extend(_link_problems(m.vehicles))
    errors.extend(_sensor_source_problems(m))
    if m.comms.mesh.base_port + n - 1 > 65535:
        top = m.comms.mesh.base_port + n - 1
        errors.append(("comms.mesh.base_port", f"base_port + count - 1 must be <= 65535, got {top}"))
    t = m.topology
    if t.kind == "circulant" and not t.offsets:
        errors.append(("topology.offsets", "required for kind: circulant"))
    if t.kind == "custom":
        if t.adjacency is None:
            errors.append(("topology.adjacency", "required for kind: custom"))
        elif len(t.adjacency) != n or any(len(row) != n for row in t.adjacency):
            errors.append(("topology.adjacency", f"must be a {n}x{n} matrix (vehicles.count is {n})"))
    if t.kind != "custom" and t.adjacency is not None:
        errors.append(("topology.adjacency", f"only used with kind: custom, not {t.kind}"))
    if t.kind != "circulant" and t.offsets is not None:
        errors.append(("topology.offsets", f"only used with kind: circulant, not {t.kind}"))
    if m.formation.coupling is not None and len(m.formation.coupling) != n:
        errors.append(
            ("formation.coupling", f"has {len(m.formation.coupling)} gains but vehicles.count is {n}")
        )
    for i, occ in enumerate(m.world.occlusions):
        bad = [v for v in occ.vehicles if v > n]
        if bad:
            errors.append((f"world.occlusions[{i}].vehicles", f"vehicle ids run from 1 to {n}, got {bad[0]}"))
        if occ.end <= occ.start:
            errors.append((f"world.occlusions[{i}].end", f"must be > start ({occ.start}), got {occ.end}"))
    for i, fault in enumerate(m.faults):
        if isinstance(fault, _TimedFault) and fault.end is not None and fault.end <= fault.start:
            errors.append((f"faults[{i}].end", f"must be > start ({fault.start}), got {fault.end}"))
        if isinstance(fault, VehicleLost | ControllerStopped):
            again = "returns_at" if isinstance(fault, VehicleLost) else "restarts_at"
            if fault.vehicle > n:
                errors.append((f"faults[{i}].vehicle", f"vehicle ids run from 1 to {n}, got {fault.vehicle}"))
            back = getattr(fault, again)
            if back is not None and back <= fault.at:
                errors.append((f"faults[{i}].{again}", f"must be > at ({fault.at}), got {back}"))
        bad = [v for v in getattr(fault, "vehicles", None) or () if v > n]
        if bad:
            errors.append((f"faults[{i}].vehicles", f"vehicle ids run from 1 to {n}, got {bad[0]}"))
    g = m.geofence
    if g is not None:
        if g.circle is None and g.polygon is None and g.min_altitude is None and g.max_altitude is None:
            errors.append(("geofence", "give a circle, a polygon or an altitude limit (or leave geofence out)"))
        if g.min_altitude is not None and g.max_altitude is not None and g.max_altitude <= g.min_altitude:
            errors.append(("geofence.max_altitude", f"must be > min_altitude ({g.min_altitude}), got {g.max_altitude}"))
    step = m.formation.phase_step
    if step == 0 or abs(step) > 2 * np.pi / 3:
        errors.append(("formation.phase_step", f"must be non-zero and at most 2 pi / 3 = 2.094 in size, so that the "
                       f"pattern excites the RLSE (paper, eq. PE_v), got {step}"))
    motion = m.target.motion
    if motion.kind == "circle":
        r0 = float(np.hypot(*np.subtract(m.target.initial_position, motion.center)))
        if abs(r0 - motion.radius) > 0.01:
            errors.append(
                (
                    "target.motion.radius",
                    f"target.initial_position is {r0:.3f} m from the centre, "
                    f"so the radius must be {r0:.3f}, got {motion.radius}",
                )
            )
    offsets = m.topology.offsets or ()
    if m.topology.kind == "circulant" and any(o >= n for o in offsets):
        errors.append(("topology.offsets", f"each offset must be below vehicles.count ({n}), got "
                       f"{next(o for o in offsets if o >= n)}"))
    if errors:
        return errors, warnings

    a = m.adjacency()
    if not graph.is_symmetric(a):
        errors.append(("topology.adjacency", "must be symmetric (Assumption 1: an undirected graph)"))
    elif np.any(np.diag(a) != 0):
        errors.append(("topology.adjacency", "must have a zero diagonal (no self-loops)"))
    elif n > 1 and not graph.is_connected(a):
        errors.append(
            (
                "topology.adjacency" if t.kind == "custom" else "topology",
                "the graph is not connected (Assumption 1)",
            )
        )
    elif not graph.is_uniform(a):
        warnings.append(("topology.adjacency", "the weights are not uniform: Assumption 1 does not hold"))
    elif not graph.is_circulant(a):
        warnings.append(
            (
                "topology",
                "the graph is not circulant: Assumption 1 and Lemma 1 do not hold, "
                "Theorem 2 is not proven for it",
            )
        )
    if errors:
        return errors, warnings

    eig = graph.eigenvalues_f(a, m.target_weights())
    c = m.controller
    chk = graph.theorem2(c.kp, c.kv, m.period, c.u_max, eig)
    gain_msg = None
    if not chk.ok:
        gain_msg = (f"violates Theorem 2: need k_p T = {chk.kv_low:.4g} < k_v < 4/(lambda_n T U_trac) = "
                    f"{chk.kv_high:.4g}, got {c.kv}")
    elif chk.spectral_radius >= 1.0:
        gain_msg = (f"satisfies Theorem 2 but the unsaturated error dynamics are unstable (spectral radius "
                    f"{chk.spectral_radius:.4f}): the exact bound is k_v < 2/(lambda_n T) + k_p T/2 = "
                    f"{chk.kv_exact_high:.4g}, got {c.kv}")
    if gain_msg and c.allow_unproven_gains:
        warnings.append(("controller.kv", gain_msg))
    elif gain_msg:
        errors.append(("controller.kv", gain_msg + " (set controller.allow_unproven_gains: true to fly anyway)"))
    degree = int((a > 0).sum(axis=1).max()) if n > 1 else 0
    eps = m.estimator.dkf.consensus_gain
    if eps is not None and eps * degree > CONSENSUS_BUDGET + 1e-9:
        warnings.append(("estimator.dkf.consensus_gain", f"gain x degree = {eps * degree:.3g} > {CONSENSUS_BUDGET}: "
                         f"the target estimates may diverge (leave it out for {CONSENSUS_BUDGET} / degree = "
                         f"{CONSENSUS_BUDGET / max(degree, 1):.4g})"))
    if m.formation.phase_graph == "complete" and n > 1:
        # Linearised at the even spread every mode of the oscillator shrinks by 1 - 2 n a T per step;
        # relay delays leave it stable only while 2 (n - 1) a T < 1 (docs/large-swarms.md).
        a = m.phase_weight()
        key = "formation.phase_weight" if m.formation.phase_weight is not None else "topology.weight"
        if n * a * m.period >= 1.0:
            errors.append((key, f"the oscillator's even spread is unstable: n a T = {n * a * m.period:.3g} "
                           f"must be < 1 (a = {a:.4g}; {PHASE_STEP_BUDGET / ((n - 1) * m.period):.4g} keeps "
                           f"(n - 1) a T = {PHASE_STEP_BUDGET})"))
        elif 2 * (n - 1) * a * m.period >= 1.0:
            warnings.append((key, f"2 (n - 1) a T = {2 * (n - 1) * a * m.period:.3g} >= 1: the even spread may "
                             f"not survive relay delays (a = {a:.4g})"))
    if m.formation.phase_graph == "complete" and n > 1:
        # A phase crosses the graph one hop per message (each hop latency_steps late): the farthest vehicle's
        # is diameter x (1 + latency) steps old, plus the rounds of a chunked mesh table. Older than
        # phase_max_age, it leaves the sum, and the agents' rules use different n (docs/large-swarms.md).
        hops = graph.diameter(m.adjacency(), circulant=True if t.kind in ("ring", "circulant", "complete") else None)
        chunks = m.comms.mesh.phase_chunks_per_step
        refresh = 0 if chunks is None else -(-n // (16 * chunks)) - 1
        oldest = hops * (1 + m.comms.latency_steps) + refresh
        limit = float(np.floor(m.formation.phase_max_age / m.period + 1e-9))  # inf for an absurd period
        if oldest > limit:
            detail = (f"diameter {hops} x (1 + latency_steps {m.comms.latency_steps})"
                      + (f" + {refresh} more rounds of the mesh's phase chunks" if refresh else ""))
            errors.append(("formation.phase_max_age", f"the relayed phases arrive up to {oldest} steps old "
                           f"({detail}) but only {limit:.0f} steps are kept: give at least "
                           f"{oldest * m.period:.3g} s, or a graph of smaller diameter (topology.offsets)"))
    beta = m.estimator.rlse.forgetting
    memory = abs(m.formation.phase_step) / (1.0 - beta)
    if memory < RLSE_MEMORY_RAD - 1e-9:
        warnings.append(("estimator.rlse.forgetting", f"the RLSE remembers |phase_step| / (1 - forgetting) = "
                         f"{memory:.3g} rad of the turn, below {RLSE_MEMORY_RAD}: its relative positions may be "
                         f"poor (1 - |phase_step| / 1.5 = {1 - abs(m.formation.phase_step) / 1.5:.4g} remembers "
                         f"1.5 rad; docs/large-swarms.md)"))
    if m.formation.phase_graph == "topology" and t.kind != "complete":
        warnings.append(
            (
                "formation.phase_graph",
                "'topology' is the paper's literal choice; on a ring of 4 "
                "(or 6) it settles into two clusters and two vehicles share a point",
            )
        )
    return errors, warnings
