"""Mission + vehicle profile -> the core's :class:`~swarmctl.core.agent.AgentParams`."""

from __future__ import annotations

import numpy as np

from ..config.mission import Mission
from ..config.vehicle import VehicleProfile
from ..core import graph, target_filter
from ..core.agent import AgentParams
from ..core.controller import CollisionParams


def agent_params(mission: Mission, profile: VehicleProfile) -> AgentParams:
    """Parameters of every agent of the swarm (batch = all n vehicles, in id order).

    Use :meth:`AgentParams.select` for a sub-batch (one companion computer runs ``select([i])``).
    """
    n, t = mission.vehicles.count, mission.period
    adj = mission.adjacency()
    table = mission.slots()
    nbr, weight, used = table.ids, table.weights, table.used
    alt = mission.altitudes(profile.altitude)
    f, est, c, s = mission.formation, mission.estimator, mission.controller, mission.sensors
    if f.phase_graph == "complete":
        phase_w = graph.complete(n, mission.phase_weight())
    else:
        phase_w = adj.copy()
    floor = est.dkf.min_measurement_std
    # A first-order velocity loop realises the share a = 1 - exp(-T / tau) of a velocity step per period:
    # either the setpoint leads by T / a so that u_i is realised (compensated), or the DKF predicts a u_i.
    kind = c.setpoint or profile.setpoint
    realised = float(1.0 - np.exp(-t / profile.velocity_time_constant))
    if kind == "acceleration":
        lead, gain = t, 1.0
    elif c.velocity_compensation:
        lead, gain = t / realised, 1.0
    else:
        lead, gain = t, realised
    col = c.collision
    return AgentParams(
        period_s=t,
        n_total=n,
        index=np.arange(n, dtype=np.int64),
        nbr=nbr,
        nbr_weight=weight,
        nbr_used=used,
        nbr_primary=None if table.through is None else table.primary,
        nbr_through=table.through,
        target_weight=mission.target_weights(),
        altitude_m=alt,
        nbr_altitude_m=np.where(used, alt[nbr], alt[:, None]),
        forgetting=est.rlse.forgetting,
        gamma0=est.rlse.gamma0,
        gamma_max=est.rlse.gamma_max,
        consensus_gain=mission.consensus_gain(),
        consensus_gate=est.dkf.consensus_gate,
        p0=est.dkf.p0,
        transition=target_filter.transition(t),
        process_noise=target_filter.process_noise(t, est.dkf.target_process_noise, est.dkf.vehicle_process_noise),
        std_target=max(s.target_noise, floor),
        std_delta=max(s.odometry_noise, floor),
        warm_start=est.dkf.warm_start,
        message_max_age=int(np.floor(est.message_max_age / t + 1e-9)),
        radius_m=f.radius,
        phase_step_rad=f.phase_step,
        coupling=None if f.coupling is None else np.array(f.coupling, dtype=float),
        phase_weights=phase_w,
        phase_max_age=int(np.floor(f.phase_max_age / t + 1e-9)),
        phase_init=f.phase_init,
        kp=c.kp,
        kv=c.kv,
        u_trac=c.u_max,
        collision=None if col is None else CollisionParams(k1=col.k1, k2=col.k2, d_safe=col.d_safe, u_max=col.u_max,
                                                        priority=col.priority, yield_distance=col.yield_distance),
        max_speed=profile.max_speed,
        max_accel=profile.max_accel,
        velocity_lead_s=lead,
        accel_gain=gain,
        adaptive_indirect=est.dkf.indirect_weighting == "adaptive",
        range_gate=c.range_gate,
        formation_gate=c.formation_gate,
        outlier_gate=est.rlse.outlier_gate,
        std_range=max(s.range_noise, floor),
        screen=est.screen,
        dz2=None if np.all(alt == alt[0]) else np.where(used, (alt[:, None] - alt[nbr]) ** 2, 0.0),
    )
