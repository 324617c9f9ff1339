"""One vehicle's distributed agent, or a batch of them: the block diagram of the paper (Fig. 2).

A step k has two halves, because the paper's correction at k uses the neighbours' messages of the
same step (delta_j,k, q_j0,k and x_bar_j0,k):

1. :func:`prepare` (own measurements at k) -> the outgoing :class:`~.messages.AgentMessage`;
2. the runtime delivers the neighbours' messages (in-process bus, MAVLink mesh, ...);
3. :func:`update` (own measurements, inbox) -> the setpoint :class:`Command` for [k, k+1).

Agent b reads only its own measurements and the messages in its own inbox row: the batch axis
exists for speed (a ground station runs the whole swarm at once), never to share information.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from . import controller, pattern, relative_localization, target_filter
from .controller import CollisionParams
from .messages import AgentMessage, Inbox, plausible  # noqa: F401 - an engine's message check (runtime.bus)
from .target_filter import V0, VI, P

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True, slots=True, kw_only=True)
class AgentParams:
    """Everything an agent batch needs; built from a mission by :mod:`swarmctl.runtime.params`.

    Shapes: B agents in the batch, D neighbour slots, N vehicles in the swarm.
    """

    period_s: float
    """T, s."""
    n_total: int
    """N: size of the swarm (phase table width)."""
    index: IntArray
    """(B,) vehicle index of each agent (0-based)."""
    nbr: IntArray
    """(B, D) neighbour vehicle index per slot."""
    nbr_weight: FloatArray
    """(B, D) a_ij per slot (0 = unused)."""
    nbr_used: BoolArray
    """(B, D) slot in use."""
    target_weight: FloatArray
    """(B,) a_i0."""
    altitude_m: FloatArray
    """(B,) own flight altitude, m (UWB ranges are 3-D; the estimator works in the plane)."""
    nbr_altitude_m: FloatArray
    """(B, D) neighbours' altitudes, m (from the mission)."""
    forgetting: float
    """RLSE beta."""
    gamma0: float
    """RLSE Gamma_0 = gamma0 I."""
    gamma_max: float
    """Bound on trace(Gamma)."""
    consensus_gain: float
    """DKF epsilon."""
    consensus_gate: float | None = None
    """m: neighbours whose aligned target estimate is farther than this from the agent's own prediction
    are left out of its DKF (once it has an estimate of its own); None: all count (the paper)."""
    p0: float
    """DKF P_0 = p0 I."""
    transition: FloatArray
    """(3, 3) A per axis."""
    process_noise: FloatArray
    """(3, 3) Q per axis."""
    std_target: float
    """Camera noise std used by the filter, m."""
    std_delta: float
    """Odometry noise std used by the filter, m."""
    warm_start: bool
    """Initialise x_hat from the first target measurement."""
    message_max_age: int
    """Steps after which a neighbour's message is ignored."""
    radius_m: float
    """rho."""
    phase_step_rad: float
    """delta theta (negative: clockwise)."""
    coupling: FloatArray | None
    """(L,) K_l, or None for the paper's rule applied to the vehicles currently seen."""
    phase_weights: FloatArray
    """(B, N) a_ij of the phase graph (0 on the own entry)."""
    phase_max_age: int
    """Steps after which a relayed phase is dropped from the oscillator sum."""
    phase_init: str
    """``bearing`` or ``random``."""
    kp: float
    kv: float
    u_trac: float
    """U_trac, m/s^2."""
    collision: CollisionParams | None
    max_speed: float
    """Vehicle limit, m/s."""
    max_accel: float
    """Vehicle limit, m/s^2."""
    velocity_lead_s: float = 0.1
    """Velocity setpoints are v_hat_i + velocity_lead_s * u_i: T in the paper; T / (1 - exp(-T / tau)) when
    the vehicle's first-order velocity loop (time constant tau) is compensated, so that it realises u_i."""
    accel_gain: float = 1.0
    """Share of the commanded u_i the vehicle realises within one period: 1 for acceleration setpoints,
    1 - exp(-T / tau) for velocity setpoints tracked by a first-order loop (the DKF's B u_i,k-1)."""
    adaptive_indirect: bool = True
    """Weight indirect target measurements by their learnt error (False: the paper's R_j0 = R)."""
    range_gate: float | None = None
    """Use an edge in the controller only while | |p_hat_ij| - d_ij | <= range_gate * d_ij (None: always)."""
    formation_gate: float | None = None
    """m: use an edge in the controller only while |p_hat_ij - (p*_i - p*_j)| <= formation_gate (None: always)."""
    outlier_gate: float | None = None
    """RLSE consistency gate (relative_localization.update); None: every range is used (the paper)."""
    std_range: float = 0.0
    """UWB range noise std assumed by the gate, m."""
    screen: bool = True
    """Refuse impossible measurements before they reach the filters (:func:`screen`)."""
    dz2: FloatArray | None = None
    """(B, D) squared altitude difference to each neighbour, m^2; None when all fly at one altitude."""
    nbr_primary: BoolArray | None = None
    """(B, D) slot is an edge of the estimation graph (the others are its bypass edges); None: all are."""
    nbr_through: BoolArray | None = None
    """(B, D, D) bypass slot d is reached through primary slot e (:func:`graph.slot_table`); None: no
    bypass slots. A bypass slot serves the DKF, the consensus and the phase relay only while a vehicle
    it passes through is silent; its RLSE runs whenever its messages arrive, so it is ready."""

    @property
    def edge_slots(self) -> BoolArray:
        """(B, D) the slots that are edges of the estimation graph (not bypass edges): what the paper's
        relative-localisation error and the dashboard's graph are about."""
        return self.nbr_used if self.nbr_primary is None else self.nbr_primary

    @property
    def rows(self) -> IntArray:
        """(B, 1) row index for gathers."""
        return np.arange(self.batch)[:, None]

    @property
    def cols(self) -> IntArray:
        """(1, N) vehicle index for gathers."""
        return np.arange(self.n_total)[None, :]

    def gains_for(self, seen: IntArray) -> FloatArray:
        """K_l for agents that see ``seen`` (B,) phases: one shared row when all see the whole swarm."""
        if bool((seen == self.n_total).all()):
            return pattern.default_coupling(self.n_total)
        return pattern.coupling_rows(seen, self.n_total)

    @property
    def batch(self) -> int:
        return int(self.index.shape[0])

    def select(self, rows: IntArray) -> AgentParams:
        """The parameters of a sub-batch (for example one agent: ``rows = [b]``)."""
        per_row = {
            "index",
            "nbr",
            "nbr_weight",
            "nbr_used",
            "target_weight",
            "altitude_m",
            "nbr_altitude_m",
            "phase_weights",
            "dz2",
            "nbr_primary",
            "nbr_through",
        }
        kw = {}
        for name in self.__dataclass_fields__:
            value = getattr(self, name)
            kw[name] = value[rows] if name in per_row and value is not None else value
        return AgentParams(**kw)


@dataclass(frozen=True, slots=True)
class Measurements:
    """An agent batch's own sensor data at step k (leading axis B).

    Attributes
    ----------
    delta : (B, 2) float
        delta_i,k: odometry displacement since k-1, m (NaN: dropout).
    ranges : (B, D) float
        UWB range to the neighbour of each slot, m (3-D; NaN: not measured).
    target : (B, 2) float
        q_i0,k = p_i - p_0: the vehicle relative to the target, i.e. minus the camera's target vector, m.
    target_valid : (B,) bool
        The camera sees the target.
    proximity : (B, M, 2) float or None
        Vectors from the vehicle to sensed nearby points (other vehicles), m, NaN-padded.
    """

    delta: FloatArray
    ranges: FloatArray
    target: FloatArray
    target_valid: BoolArray
    proximity: FloatArray | None = None

    def take(self, rows: IntArray) -> Measurements:
        """The measurements of agents ``rows`` only."""
        prox = None if self.proximity is None else self.proximity[rows]
        return Measurements(
            self.delta[rows], self.ranges[rows], self.target[rows], self.target_valid[rows], prox
        )


@dataclass(frozen=True, slots=True)
class Command:
    """The setpoint for [k, k+1) (leading axis B).

    ``accel`` u_i (m/s^2, clamped to max_accel) and ``velocity`` v_hat_i + lead u_i (m/s, clamped to
    max_speed; lead is T, or T / (1 - exp(-T / tau)) to compensate the vehicle's velocity loop); the
    runtime sends the kind the mission chose. ``u_trac`` is the unsaturated consensus
    term (for the saturation diagnostics).
    """

    accel: FloatArray
    velocity: FloatArray
    u_trac: FloatArray


@dataclass(frozen=True, slots=True)
class OwnHistory:
    """A ring of an agent batch's own last H steps, one row per step (B, H, 3 + D): the displacement
    (x, y, m), whether it was measured (1/0), and the plane ranges to each neighbour slot (m, NaN
    unknown). Step k sits in row k mod H."""

    data: FloatArray

    @property
    def size(self) -> int:
        return int(self.data.shape[1])

    @classmethod
    def empty(cls, batch: int, slots: int, size: int) -> OwnHistory:
        data = np.full((batch, size, 3 + slots), np.nan)
        data[:, :, :3] = 0.0
        return cls(data)

    def record(self, k: int, delta: FloatArray, have: BoolArray, ranges: FloatArray) -> OwnHistory:
        """A copy holding step k's values."""
        data = self.data.copy()
        row = data[:, k % self.size]
        row[:, 0:2], row[:, 2], row[:, 3:] = delta, have, ranges
        return OwnHistory(data)

    def at(self, step: FloatArray) -> tuple[FloatArray, BoolArray, FloatArray]:
        """Values at ``step`` (B, D) per edge: displacement (B, D, 2), measured (B, D), range (B, D)."""
        i = np.mod(step, self.size).astype(np.int64)
        rows = np.arange(self.data.shape[0])[:, None]
        cols = np.arange(self.data.shape[2] - 3)[None, :]
        picked = self.data[rows, i]                                          # (B, D, 3 + D)
        return picked[..., 0:2], picked[..., 2] > 0.5, self.data[rows, i, 3 + cols]

    def since(self, step: FloatArray, k: int) -> FloatArray:
        """Sum (B, D, 2) of the displacements of steps step+1 .. k for each edge."""
        held = k - np.mod(k - np.arange(self.size), self.size)             # the step in each ring row
        newer = (held[None, None, :] > step[..., None]).astype(float)       # (B, D, H)
        return np.einsum("bdh,bhk->bdk", newer, self.data[..., 0:2])


@dataclass(slots=True)  # not frozen: it is built twice a step, and frozen init costs 20 setattr calls
class AgentState:
    """State of an agent batch between steps. Treat it as immutable: every step returns a new one.

    Attributes
    ----------
    k : int
        The next step to run.
    rlse : RlseState
        Edge estimates p_hat_ij (B, D, 2).
    x, cov : (B, 6), (B, 3, 3)
        DKF posterior x_hat_i0,k-1 and P^+ (per axis, see :mod:`.target_filter`).
    x_bar, cov_bar : (B, 6), (B, 3, 3)
        DKF prediction for step k (set by :func:`prepare`).
    initialised : (B,) bool
        Warm start done.
    theta : (B,) float
        theta_i,k, rad (NaN before the first step with ``phase_init: bearing``).
    theta_fallback : (B,) float
        Random phase flown until the vehicle first sees the target (``phase_init: bearing``).
    phase_theta, phase_stamp : (B, N)
        Phase table (rad, step of validity; -1 unknown).
    u_prev : (B, 2) float
        u_i,k-1, m/s^2.
    seq : (B,) int
        Last message sequence number.
    ind_var : (B, D) float
        Learnt variance of each neighbour's aligned target measurement, m^2 (NaN: not yet).
    proximity : (B, M, 2) float or None
        The previous proximity reading (for closing speeds).
    phase_pending : (B,) bool
        ``phase_init: bearing`` and the vehicle has not seen the target yet.
    history : OwnHistory
        The own displacements and ranges of the last steps (for late neighbour messages).
    rlse_stamp : (B, D) float
        The step each edge's RLSE state ``rlse`` belongs to (-1: no message yet).
    p_ij : (B, D, 2) float
        The relative positions the agent uses at its last step: ``rlse.p_hat`` moved forward to that step.
    """

    k: int
    rlse: relative_localization.RlseState
    x: FloatArray
    cov: FloatArray
    x_bar: FloatArray
    cov_bar: FloatArray
    initialised: BoolArray
    theta: FloatArray
    theta_fallback: FloatArray
    phase_theta: FloatArray
    phase_stamp: FloatArray
    u_prev: FloatArray
    seq: IntArray
    ind_var: FloatArray
    proximity: FloatArray | None = None
    phase_pending: BoolArray | None = None
    history: OwnHistory | None = None
    rlse_stamp: FloatArray | None = None
    p_ij: FloatArray | None = None

    def prepared(self, *, x_bar: FloatArray, cov_bar: FloatArray, seen: BoolArray, theta: FloatArray,
                 phase_theta: FloatArray, phase_stamp: FloatArray, pending: BoolArray) -> AgentState:
        """The state after :func:`prepare`: the prediction, the phase and table, the next sequence number."""
        return AgentState(
            k=self.k, rlse=self.rlse, x=self.x, cov=self.cov, x_bar=x_bar, cov_bar=cov_bar,
            initialised=self.initialised | seen, theta=theta, theta_fallback=self.theta_fallback,
            phase_theta=phase_theta, phase_stamp=phase_stamp, u_prev=self.u_prev, seq=self.seq + 1,
            ind_var=self.ind_var, proximity=self.proximity, phase_pending=pending, history=self.history,
            rlse_stamp=self.rlse_stamp, p_ij=self.p_ij,
        )

    def updated(self, *, rlse: relative_localization.RlseState, x: FloatArray, cov: FloatArray,
                theta: FloatArray, phase_theta: FloatArray, phase_stamp: FloatArray, u_prev: FloatArray,
                ind_var: FloatArray, proximity: FloatArray | None, history: OwnHistory,
                rlse_stamp: FloatArray, p_ij: FloatArray) -> AgentState:
        """The state after :func:`update`, ready for step k + 1."""
        return AgentState(
            k=self.k + 1, rlse=rlse, x=x, cov=cov, x_bar=self.x_bar, cov_bar=self.cov_bar,
            initialised=self.initialised, theta=theta, theta_fallback=self.theta_fallback,
            phase_theta=phase_theta, phase_stamp=phase_stamp, u_prev=u_prev, seq=self.seq, ind_var=ind_var,
            proximity=proximity, phase_pending=self.phase_pending, history=history, rlse_stamp=rlse_stamp,
            p_ij=p_ij,
        )


def init(p: AgentParams, seed: int) -> AgentState:
    """Initial state (paper section VI: x_hat = 0, P = p0 I, Gamma = gamma0 I, random phases).

    Each vehicle's random phase comes from its own generator seeded with (seed, vehicle index), so an
    agent starts the same whether it runs alone on a companion computer or in a batch.
    """
    b, d, n = p.batch, p.nbr.shape[1], p.n_total
    fallback = np.array([np.random.default_rng([seed, int(i)]).uniform(0.0, 2.0 * np.pi) for i in p.index])
    theta = fallback.copy() if p.phase_init == "random" else np.full(b, np.nan)
    cov = np.broadcast_to(p.p0 * np.eye(3), (b, 3, 3)).copy()
    return AgentState(
        k=0,
        rlse=relative_localization.init(b, d, p.gamma0),
        x=np.zeros((b, 6)),
        cov=cov,
        x_bar=np.zeros((b, 6)),
        cov_bar=cov.copy(),
        initialised=np.full(b, not p.warm_start),
        theta=theta,
        theta_fallback=fallback,
        phase_theta=np.full((b, n), np.nan),
        phase_stamp=np.full((b, n), -1.0),
        u_prev=np.zeros((b, 2)),
        seq=np.full(b, -1, dtype=np.int64),
        ind_var=np.full((b, d), np.nan),
        phase_pending=np.full(b, p.phase_init == "bearing"),
        history=OwnHistory.empty(b, d, p.message_max_age + 1),
        rlse_stamp=np.full((b, d), -1.0),
        p_ij=np.zeros((b, d, 2)),
    )


ODOMETRY_GATE = 2.0
"""An odometry displacement longer than this many times max_speed T cannot be flown in one period."""
DETECTION_GATE = 18.42
"""chi^2 with 2 degrees of freedom at 0.9999: a target detection this many variances from the
prediction is an outlier."""
DETECTION_MIN_M = 1.0
"""...and at least this far, m: the filter's covariance leaves out the target's unmodelled motion, so
the variance test alone would refuse good detections."""
DETECTION_REACQUIRE = 10
"""After this many detections in a row refused, the next is taken: the estimate, not the camera,
has drifted (a long occlusion)."""


def screen(p: AgentParams, s: AgentState, m: Measurements, refused: IntArray | None = None
           ) -> tuple[Measurements, IntArray]:
    """The measurements with physically impossible ones marked missing, before prepare/update.

    * A displacement delta_i,k longer than ODOMETRY_GATE max_speed T is an odometry reset (a
      GPS-aided estimator jumping) or a glitch, not motion: used, it would shift every relative
      position p_ij of the vehicle by the jump. Missing, it is predicted from the velocity estimate.
    * A target detection q_i0,k whose squared distance to the DKF's prediction
      p_i0 + T (v_i - v_0) exceeds DETECTION_GATE times (P_pp + std_target^2), and DETECTION_MIN_M^2,
      is not the target
      (a reflection, another object): the camera counts as not seeing it. ``refused`` (B,) counts
      each agent's refusals in a row (None: none yet); after DETECTION_REACQUIRE the detection is
      taken whatever it says.

    Returns the screened measurements and the new ``refused``.
    """
    refused = np.zeros(m.delta.shape[0], dtype=np.int64) if refused is None else refused
    if not p.screen:
        return m, refused
    d = m.delta
    limit = ODOMETRY_GATE * p.max_speed * p.period_s
    bad = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] > limit * limit  # NaN compares False: stays missing
    delta = np.where(bad[:, None], np.nan, d) if bad.any() else d
    valid = m.target_valid
    if valid.any():
        x, t = s.x, p.period_s
        pred = x[:, P] + t * (x[:, VI] - x[:, V0])
        miss = m.target - pred
        var = s.cov[:, 0, 0] + p.std_target * p.std_target
        gate = np.maximum(DETECTION_GATE * var, DETECTION_MIN_M * DETECTION_MIN_M)
        far = valid & s.initialised & ((miss * miss).sum(axis=1) > gate)
        far &= refused < DETECTION_REACQUIRE
        refused = np.where(far, refused + 1, 0)
        if far.any():
            valid = valid & ~far
    else:
        refused = np.zeros_like(refused)
    if delta is d and valid is m.target_valid:
        return m, refused
    target = np.where(valid[:, None], m.target, np.nan)
    return Measurements(delta, m.ranges, target, valid, m.proximity), refused


def prepare(p: AgentParams, s: AgentState, m: Measurements) -> tuple[AgentState, AgentMessage]:
    """First half of step k: DKF prediction (eq. ``predictDKF``) and the outgoing message."""
    k, t = s.k, p.period_s
    x_bar, cov_bar = target_filter.predict(
        s.x, s.cov, p.accel_gain * s.u_prev, p.transition, p.process_noise, t
    )
    have_delta = np.all(np.isfinite(m.delta), axis=1)
    start = ~s.initialised & m.target_valid
    if start.any():
        x_bar[start, P] = m.target[start]
        x_bar[start, V0] = 0.0
        x_bar[start, VI] = np.where(have_delta[start, None], m.delta[start] / t, 0.0)
    theta = s.theta
    # phase_init bearing: theta_i,0 is the bearing of the first target measurement; until a vehicle first
    # sees the target it flies with its fallback phase.
    pending = s.phase_pending
    if pending.any():
        bearing = np.mod(np.arctan2(m.target[:, 1], m.target[:, 0]), 2.0 * np.pi)
        first = pending & m.target_valid
        theta = np.where(first, bearing, np.where(np.isnan(theta), s.theta_fallback, theta))
        pending = pending & ~m.target_valid
    rows = np.arange(p.batch)
    phase_theta = s.phase_theta.copy()
    phase_stamp = s.phase_stamp.copy()
    phase_theta[rows, p.index] = theta
    phase_stamp[rows, p.index] = k
    seq = s.seq + 1
    msg = AgentMessage.pack(
        sender=p.index,
        seq=seq,
        stamp=np.full(p.batch, k),
        delta=m.delta,
        q=np.where(m.target_valid[:, None], m.target, np.nan),
        q_valid=m.target_valid,
        x_bar=x_bar,
        v_hat_prev=s.x[:, VI],
        theta=theta,
        phase_theta=phase_theta,
        phase_stamp=phase_stamp,
    )
    state = s.prepared(x_bar=x_bar, cov_bar=cov_bar, seen=m.target_valid, theta=theta, phase_theta=phase_theta,
                       phase_stamp=phase_stamp, pending=pending)
    return state, msg


def update(p: AgentParams, s: AgentState, m: Measurements, inbox: Inbox) -> tuple[AgentState, Command]:
    """Second half of step k: RLSE, DKF correction, oscillator, controller.

    ``inbox`` (B, D) holds the latest message heard from each neighbour slot. A message of age a > 0
    steps (lost or late) still serves the DKF and the controller while a <= ``message_max_age``,
    moved forward by a T (v_bar_j - v_bar_0^j). Each edge's RLSE runs at the step of the neighbour's
    newest delta_j (from the agent's own history of displacements and ranges) and its estimate is then
    moved forward to step k.
    """
    k, t, dth = s.k, p.period_s, p.phase_step_rad
    age = k - inbox.stamp
    fresh = p.nbr_used & (inbox.stamp >= 0) & (age <= p.message_max_age)
    # The graph re-wired around silent neighbours: a bypass slot counts while one it passes through is silent.
    through, primary = p.nbr_through, p.nbr_primary
    rewired = through is not None and primary is not None
    usable = fresh
    if through is not None and primary is not None:
        usable = fresh & (primary | (through & ~fresh[:, None, :]).any(axis=2))
    # Stale slots become zeros, so that they drop out of every weighted sum below.
    nb = AgentMessage(np.where(fresh[..., None], inbox.data, 0.0), p.n_total)
    x_bar_j = nb.x_bar
    v_j, v0_j = x_bar_j[..., VI], x_bar_j[..., V0]

    # eq. estimator, run at the time of each neighbour's newest displacement (messages may be late or lost)
    have_di = np.isfinite(m.delta[:, 0] + m.delta[:, 1])
    delta_i = m.delta if have_di.all() else np.where(have_di[:, None], m.delta, t * s.x_bar[:, VI])
    d_plane = m.ranges if p.dz2 is None else np.sqrt(np.maximum(m.ranges * m.ranges - p.dz2, 0.0))
    hist = s.history.record(k, delta_i, have_di, d_plane)
    stamp_j = np.where(fresh, inbox.stamp, -1.0)
    have_dj = fresh & np.isfinite(nb.delta[..., 0] + nb.delta[..., 1])
    rlse, edge_step = s.rlse, s.rlse_stamp
    # a first message: start just before it
    edge_step = np.where((edge_step < 0) & (stamp_j >= 0), stamp_j - 1.0, edge_step)
    # Advance every edge's estimate, one step at a time, to the newest step with the neighbour's delta_j
    # (or, for an edge silent for a whole history, to the oldest step still held).
    oldest = np.where(edge_step >= 0, k - hist.size + 1.0, edge_step)
    goal = np.maximum(np.where(stamp_j > edge_step, stamp_j, edge_step), oldest)
    while (edge_step < goal).any():
        moving = edge_step < goal
        at = edge_step + 1.0
        d_i, ok_i, d_t = hist.at(at)
        arrived = moving & (at == stamp_j) & have_dj
        delta_j = np.where(arrived[..., None], nb.delta, t * v_j)
        moved = relative_localization.update(rlse, d_i - delta_j, d_t, arrived & ok_i,
                                             forgetting=p.forgetting, gamma_max=p.gamma_max,
                                             gate=p.outlier_gate, range_std=p.std_range)
        rlse = relative_localization.where(moving, moved, rlse)
        edge_step = np.where(moving, at, edge_step)
    # p_ij,k: the estimate at its step moved forward by the own displacements since, and the
    # neighbour's predicted ones.
    p_ij = rlse.p_hat + hist.since(edge_step, k) - ((k - edge_step) * t)[..., None] * v_j

    # eqs. z_x_change and correctDKF
    lag = (age * usable * t)[..., None]
    shift = (lag * (v_j - v0_j) + p_ij) * usable[..., None]
    target_aligned = x_bar_j[..., :4].copy()
    target_aligned[..., P] += shift
    dkf_use = usable
    if p.consensus_gate is not None:
        # A neighbour that sees the target somewhere else entirely (back from an absence with a stale
        # filter, or diverged) must not drag us along; an agent without an estimate of its own takes theirs.
        off = np.hypot(target_aligned[..., 0] - s.x_bar[:, None, 0], target_aligned[..., 1] - s.x_bar[:, None, 1])
        dkf_use = usable & ((off <= p.consensus_gate) | ~s.initialised[:, None])
    if rewired or p.consensus_gate is not None:
        target_aligned = np.where(dkf_use[..., None], target_aligned, 0.0)
    q_valid = dkf_use & nb.q_valid
    q_aligned = np.where(q_valid[..., None], nb.q + shift, 0.0)
    ind_var = s.ind_var
    if p.adaptive_indirect:
        # Learn how far each neighbour's aligned measurement falls from our own direct one: that is
        # the RLSE error the paper's R_j0 leaves out. It is only learnt while both see the target.
        both = q_valid & m.target_valid[:, None]
        err = q_aligned - np.where(m.target_valid[:, None], m.target, 0.0)[:, None, :]
        ind_var = np.where(np.isnan(ind_var), d_plane * d_plane, ind_var)
        ind_var = np.where(both, 0.95 * ind_var + 0.05 * (err * err).sum(axis=-1), ind_var)
        # ind_var is the mean square of a 2-D difference that holds both cameras' noise: per axis the
        # indirect measurement's own variance is ind_var / 2 - sigma_q^2 (at least sigma_q^2).
        # No range yet (NaN): the neighbour's measurement cannot be weighed, so it does not count.
        var = np.maximum(0.5 * ind_var - p.std_target * p.std_target, p.std_target * p.std_target)
        precision = np.nan_to_num(1.0 / var, nan=0.0)
    else:
        precision = np.full(q_valid.shape, 1.0 / (p.std_target * p.std_target))
    nbrs = target_filter.Neighbours(
        q_aligned=q_aligned,
        q_valid=q_valid,
        q_precision=precision,
        target_aligned=target_aligned,
        usable=dkf_use,
    )
    # delta_i,k = T v_i,k-1 under eq. dynamic, while H x_k = T v_i,k = T v_i,k-1 + T^2 u_i,k-1.
    x_hat, cov = target_filter.correct(
        s.x_bar,
        s.cov_bar,
        m.target,
        m.target_valid,
        delta_i + (t * t * p.accel_gain) * s.u_prev,
        have_di,
        nbrs,
        period_s=t,
        std_q=p.std_target,
        std_delta=p.std_delta,
        consensus_gain=p.consensus_gain,
    )

    # eq. oscillator over the relayed phase table: keep, per vehicle, the freshest phase heard
    nb_stamp = np.where(usable[..., None], inbox.phase_stamp, -1.0)
    best = nb_stamp.argmax(axis=1)
    best_stamp = nb_stamp[p.rows, best, p.cols]
    newer = best_stamp > s.phase_stamp
    phase_theta = np.where(newer, inbox.phase_theta[p.rows, best, p.cols], s.phase_theta)
    phase_stamp = np.maximum(best_stamp, s.phase_stamp)
    phase_age = k - phase_stamp
    known = (phase_stamp >= 0) & (phase_age <= p.phase_max_age)
    gains = p.coupling if p.coupling is not None else p.gains_for(known.sum(axis=1))
    others = np.where(known, phase_theta + phase_age * dth, 0.0)
    theta_next = pattern.advance(
        s.theta, others, known * p.phase_weights, gains, phase_step_rad=dth, period_s=t
    )

    # eqs. desired_* and formationtrackingcontrol
    theta_all = np.empty((p.batch, 1 + p.nbr.shape[1]))
    theta_all[:, 0] = s.theta
    theta_all[:, 1:] = nb.theta + age * dth
    p_star, v_star, u_star = pattern.desired(theta_all, radius_m=p.radius_m, phase_step_rad=dth, period_s=t)
    v_i = x_hat[:, VI]
    a_ij = usable * p.nbr_weight
    if p.range_gate is not None:
        # An edge steers the vehicle only once its estimate agrees with the measured range.
        a_ij = a_ij * (np.abs(np.hypot(p_ij[..., 0], p_ij[..., 1]) - d_plane) <= p.range_gate * d_plane)
    p_star_ij = p_star[:, :1] - p_star[:, 1:]
    if p.formation_gate is not None:
        # A neighbour far out of its place comes back on its own: it does not drag this vehicle along.
        out_of_place = np.hypot(p_ij[..., 0] - p_star_ij[..., 0], p_ij[..., 1] - p_star_ij[..., 1])
        a_ij = a_ij * (out_of_place <= p.formation_gate)
    p_i0 = x_hat[:, P]
    if p.formation_gate is not None:
        # Far from its slot (back from an absence), a vehicle approaches no faster than it can brake at
        # U_trac: the target term's position error is shaped as sqrt(2 U_trac d) k_v / k_p beyond the knee.
        e = p_i0 - p_star[:, 0]
        d = np.hypot(e[:, 0], e[:, 1])
        far = d > p.formation_gate
        if far.any():
            want = p.kv * np.sqrt(2.0 * p.u_trac * d) / p.kp
            scale = np.where(far, np.minimum(1.0, want / np.maximum(d, 1e-12)), 1.0)
            p_i0 = p_star[:, 0] + e * scale[:, None]
    u_trac = controller.tracking_term(
        p_ij,
        p_star_ij,
        v_i,
        v_j,
        v_star[:, :1] - v_star[:, 1:],
        a_ij,
        p_i0,
        p_star[:, 0],
        x_hat[:, V0],
        v_star[:, 0],
        p.target_weight,
        kp=p.kp,
        kv=p.kv,
    )
    accel = controller.saturate(u_trac, p.u_trac) + u_star[:, 0]
    if p.collision is not None and m.proximity is not None:
        col = p.collision
        if col.priority:
            accel = controller.yield_to(m.proximity, s.proximity, accel, col.yield_distance * col.d_safe, t)
        accel = accel + controller.saturate(controller.collision_term(m.proximity, col), col.u_max)
    accel = controller.saturate(accel, p.max_accel)
    velocity = controller.saturate(v_i + p.velocity_lead_s * accel, p.max_speed)

    state = s.updated(rlse=rlse, x=x_hat, cov=cov, theta=theta_next, phase_theta=phase_theta,
                      phase_stamp=phase_stamp, u_prev=accel, ind_var=ind_var, proximity=m.proximity, history=hist,
                      rlse_stamp=edge_step, p_ij=p_ij)
    return state, Command(accel=accel, velocity=velocity, u_trac=u_trac)
