"""The headless loop compiled whole: the world, its sensors, every agent and the bus between them,
many steps per call.

:func:`swarmctl.runtime.sim.run_headless` steps a mission in Python: a few dozen numpy calls and two
compiled agent calls per step, about 250 µs at n = 4 of which the agents' arithmetic is a tenth.
For a mission whose world draws nothing that depends on the run (no faults but occlusion windows, a
perfect bus), the noise and the target's path can be drawn before the steps
(:meth:`sitl.world.World.draws`), and the steps then run in one compiled loop: :func:`run`. Each
block below names the function it mirrors; tests/fast/test_rollout.py proves the two loops give the
same numbers.
"""

from __future__ import annotations

import math
import operator
from typing import TYPE_CHECKING, Any

import numpy as np
from numba import njit

from ..core import agent as core
from ..core.messages import PLAUSIBLE_LIMIT, STAMP
from ..core.relative_localization import RlseState
from . import kernel

if TYPE_CHECKING:
    from sitl.world import World

    from ..config.loader import LoadedMission
    from ..runtime.run import SwarmAgents

_CACHE = True

COMPILED_FAULTS = ("occlusion",)
"""Fault kinds the compiled loop can run: they depend on the time alone, not on the run."""


def eligible(loaded: LoadedMission, engine_name: str) -> bool:
    """Whether a headless run of ``loaded`` may take the compiled loop: the compiled engine, no fault
    whose draws depend on the run, and a bus that delivers every message at once."""
    m = loaded.mission
    return (engine_name == "compiled" and m.comms.drop == 0 and m.comms.latency_steps == 0
            and all(f.kind in COMPILED_FAULTS for f in m.faults))


@njit(cache=_CACHE, error_model="numpy")
def _sense(p3, origin, odom_prev, noise, bypass, nbr, used, p0, footprint2, centers, radii, occluded,
           reach):  # pragma: no cover - compiled
    """sitl.world.World.sense without faults, for one step (``odom_prev`` updated in place)."""
    n, d_n = nbr.shape
    d_p = noise.shape[1] - 4
    delta = np.empty((n, 2))
    ranges = np.empty((n, d_n))
    target = np.empty((n, 2))
    visible = np.empty(n, dtype=np.bool_)
    for i in range(n):
        for ax in range(2):
            odom = p3[i, ax] - origin[i, ax]
            delta[i, ax] = odom - odom_prev[i, ax] + noise[i, ax]
            odom_prev[i, ax] = odom
        # sensors.ranges
        for s in range(d_n):
            j = nbr[i, s]
            acc = 0.0
            for ax in range(3):
                df = p3[i, ax] - p3[j, ax]
                acc += df * df
            w = noise[i, 4 + s] if s < d_p else bypass[i, s - d_p]
            ranges[i, s] = abs(math.sqrt(acc) + w) if used[i, s] else np.nan
        # sensors.sees (blocked_by for the obstacles)
        r0, r1 = p3[i, 0] - p0[0], p3[i, 1] - p0[1]
        seen = r0 * r0 + r1 * r1 <= footprint2[i]
        if seen and centers.shape[0] > 0:
            s0, s1 = p0[0] - p3[i, 0], p0[1] - p3[i, 1]
            length2 = max(s0 * s0 + s1 * s1, 1e-300)
            for c in range(centers.shape[0]):
                c0, c1 = centers[c, 0] - p3[i, 0], centers[c, 1] - p3[i, 1]
                f = min(max((c0 * s0 + c1 * s1) / length2, 0.0), 1.0)
                g0 = p3[i, 0] + f * s0 - centers[c, 0]
                g1 = p3[i, 1] + f * s1 - centers[c, 1]
                if math.sqrt(g0 * g0 + g1 * g1) < radii[c]:
                    seen = False
        seen = seen and not occluded[i]
        visible[i] = seen
        target[i, 0] = r0 + noise[i, 2] if seen else np.nan
        target[i, 1] = r1 + noise[i, 3] if seen else np.nan
    # sensors.proximity
    prox = np.full((n, n, 2), np.nan) if reach > 0 else np.empty((1, 1, 2))
    if reach > 0:
        for i in range(n):
            for j in range(n):
                if i == j:
                    continue
                e0, e1, e2 = p3[j, 0] - p3[i, 0], p3[j, 1] - p3[i, 1], p3[j, 2] - p3[i, 2]
                if math.sqrt(e0 * e0 + e1 * e1 + e2 * e2) <= reach:
                    prox[i, j, 0] = e0
                    prox[i, j, 1] = e1
    return delta, ranges, target, visible, prox


@njit(cache=_CACHE, error_model="numpy")
def _clamp(x0, x1, bound):  # pragma: no cover - compiled
    """sitl.dynamics.clamp_norm for one row (the scale is exactly 1 inside the bound)."""
    scale = bound / max(math.hypot(x0, x1), bound)
    return x0 * scale, x1 * scale


@njit(cache=_CACHE, error_model="numpy")
def _fly(p3, vel, setpoint, noise, is_velocity, dt, substeps, gain, max_speed, max_accel):
    # pragma: no cover - compiled
    """sitl.dynamics.step, in place."""
    for i in range(p3.shape[0]):
        v0, v1 = vel[i, 0], vel[i, 1]
        x0, x1 = p3[i, 0], p3[i, 1]
        for _ in range(substeps):
            a0, a1 = (gain * (setpoint[i, 0] - v0), gain * (setpoint[i, 1] - v1)) if is_velocity \
                else (setpoint[i, 0], setpoint[i, 1])
            a0, a1 = _clamp(a0, a1, max_accel)
            x0, x1 = x0 + dt * v0, x1 + dt * v1
            v0, v1 = _clamp(v0 + dt * (a0 + noise[i, 0]), v1 + dt * (a1 + noise[i, 1]), max_speed)
        p3[i, 0], p3[i, 1], vel[i, 0], vel[i, 1] = x0, x1, v0, v1


@njit(cache=_CACHE, error_model="numpy")
def _closest(p3):  # pragma: no cover - compiled
    """runtime.metrics.closest_pair's distance (m) for positions (n, 3); rows with NaN left out."""
    best = np.inf
    for i in range(p3.shape[0]):
        for j in range(i + 1, p3.shape[0]):
            acc = 0.0
            for ax in range(3):
                df = p3[i, ax] - p3[j, ax]
                acc += df * df
            if acc < best * best:  # NaN compares False: a row with NaN never wins
                best = math.sqrt(acc)
    return best


@njit(cache=_CACHE, error_model="numpy")
def separations(p3):  # pragma: no cover - compiled
    """runtime.metrics.min_separation, compiled: the smallest distance between two vehicles per step
    (steps,), m, for positions (steps, n, 3) (NaN rows left out; inf without a pair). At n = 256 the
    numpy version builds every pair of every step: 6 s for 1500 steps."""
    out = np.empty(p3.shape[0])
    for s in range(p3.shape[0]):
        out[s] = _closest(p3[s])
    return out


@njit(cache=_CACHE, error_model="numpy")
def _deliver(data, inbox, nbr, used, ok):  # pragma: no cover - compiled
    """runtime.bus.Bus.exchange with a perfect bus, into ``inbox`` (in place: at n = 256 a copy of
    it is 9 MB a step); returns the counts (sent, delivered, implausible, stale)."""
    sent = delivered = bad = stale = 0
    for b in range(nbr.shape[0]):
        for d in range(nbr.shape[1]):
            if not used[b, d]:
                continue
            sent += 1
            j = nbr[b, d]
            if not ok[j]:
                bad += 1
            elif data[j, STAMP] <= inbox[b, d, STAMP]:
                stale += 1
            else:
                inbox[b, d, :] = data[j, :]
                delivered += 1
    return sent, delivered, bad, stale


_update_kernel = kernel._update


@njit(cache=_CACHE, error_model="numpy", inline="always")  # inlined in _run: a call per step cost 5 %
def _agents(k, delta, ranges, target, valid, prox, has_prox, has_prev, state, inbox, refused, nbr, used, screen,
            prepare_c, n_total, update_c, counts):  # pragma: no cover - compiled
    """SwarmAgents.step's agents and its perfect bus, for step k: agent.screen, prepare (and
    AgentState.prepared), the bus's check and delivery (into ``inbox``, in place; counted into ``counts``:
    sent, delivered, implausible, stale), update (and AgentState.updated). Returns the new state, the
    refusal counts, theta_k (the phases of the step), accel, velocity and u_trac."""
    (x, cov, u_prev, initialised, theta, pending, phase_theta, phase_stamp, seq, p_hat, gamma, d_prev,
     rlse_stamp, hist, ind_var, prox_prev, x_bar, cov_bar, p_ij) = state
    a3, q3, accel_gain, period, fallback, index, screen_c = prepare_c
    # agent.screen
    if screen:
        delta, target, valid, refused, _ = kernel._screen(delta, target, valid, x, cov, initialised, refused,
                                                          *screen_c)
    # agent.prepare (and AgentState.prepared)
    x_bar, cov_bar, theta, phase_theta, phase_stamp, data, pending = kernel._prepare(
        x, cov, u_prev, a3, q3, accel_gain, period, initialised, valid, target, delta, theta, fallback,
        pending, phase_theta, phase_stamp, index, float(k), seq)
    initialised = initialised | valid
    seq = seq + 1
    theta_k = theta
    # the bus
    ok = kernel._plausible(data, n_total, PLAUSIBLE_LIMIT)
    c0, c1, c2, c3 = _deliver(data, inbox, nbr, used, ok)
    counts[0] += c0
    counts[1] += c1
    counts[2] += c2
    counts[3] += c3
    # agent.update (and AgentState.updated)
    args = (float(k), inbox, p_hat, gamma, d_prev, rlse_stamp, hist, x_bar, cov_bar, u_prev, target, valid, delta,
            ranges, ind_var, phase_theta, phase_stamp, theta, prox, prox_prev, has_prox, has_prev, initialised)
    # kernel.update_kernel: _update here, _update_parallel in _agents_parallel (a function argument would
    # not be cached; and a loop that never takes the parallel kernel does not compile it)
    out = _update_kernel(*args, *update_c)
    (p_hat, gamma, d_prev, x, cov, ind_var, theta, phase_theta, phase_stamp, accel, velocity, u_trac, p_ij,
     rlse_stamp, hist) = out
    state = (x, cov, accel, initialised, theta, pending, phase_theta, phase_stamp, seq, p_hat, gamma, d_prev,
             rlse_stamp, hist, ind_var, prox, x_bar, cov_bar, p_ij)
    return state, refused, theta_k, accel, velocity, u_trac


_agents_parallel = njit(cache=_CACHE, error_model="numpy", inline="always")(
    kernel._twin(_agents, "_agents_parallel", _update_kernel=kernel._update_parallel))
"""_agents with the agents' update of kernel._update_parallel (for batches from kernel.PARALLEL_FROM)."""


@njit(cache=_CACHE, error_model="numpy")
def _agents_into(k, delta, ranges, target, valid, prox, has_prox, has_prev, state, inbox, refused, nbr, used, screen,
                 prepare_c, n_total, update_c, counts, out):  # pragma: no cover - compiled
    """_agents with its results copied into arrays the caller made, ``out``: (the next state's 19 arrays
    in _state's order, theta_k, velocity, u_trac); the refusal counts into ``refused`` and accel is the
    state's u_prev. Each new array handed back to Python costs about a microsecond, more than the
    agents' arithmetic at n = 4."""
    st, refused_k, theta_k, accel, velocity, u_trac = _agents(
        k, delta, ranges, target, valid, prox, has_prox, has_prev, state, inbox, refused, nbr, used, screen,
        prepare_c, n_total, update_c, counts)
    s_out, theta_o, velocity_o, u_trac_o = out
    (x, cov, u_prev, initialised, theta, pending, phase_theta, phase_stamp, seq, p_hat, gamma, d_prev,
     rlse_stamp, hist, ind_var, prox_o, x_bar, cov_bar, p_ij) = s_out
    x[:] = st[0]
    cov[:] = st[1]
    u_prev[:] = st[2]
    initialised[:] = st[3]
    theta[:] = st[4]
    pending[:] = st[5]
    phase_theta[:] = st[6]
    phase_stamp[:] = st[7]
    seq[:] = st[8]
    p_hat[:] = st[9]
    gamma[:] = st[10]
    d_prev[:] = st[11]
    rlse_stamp[:] = st[12]
    hist[:] = st[13]
    ind_var[:] = st[14]
    prox_o[:] = st[15]
    x_bar[:] = st[16]
    cov_bar[:] = st[17]
    p_ij[:] = st[18]
    refused[:] = refused_k
    theta_o[:] = theta_k
    velocity_o[:] = velocity
    u_trac_o[:] = u_trac


_agents_parallel_into = njit(cache=_CACHE, error_model="numpy")(
    kernel._twin(_agents_into, "_agents_parallel_into", _agents=_agents_parallel))
"""_agents_into with _agents_parallel."""


@njit(cache=_CACHE, error_model="numpy")
def _run(k0, k1, limit, world, draws, sensing, state, inbox, refused, screen, prepare_c, n_total, update_c,
         rec):
    # pragma: no cover - compiled
    """Steps k0..k1-1 of run_headless's loop (SwarmAgents.step, then World.step). Returns the new
    state, inbox and refusal counts, the bus counts, and the step that tripped the separation guard
    (-1: none)."""
    p3, vel, origin, odom_prev, visible = world
    noise_all, bypass_all, accel_all, tp, tv, occluded_all = draws
    nbr, used, footprint2, centers, radii, reach, is_velocity, dt, substeps, gain, max_speed, max_accel = sensing
    (r_p, r_v, r_alt, r_p0, r_v0, r_x, r_phat, r_theta, r_acc, r_vel, r_utr, r_vis, r_alive) = rec
    counts = np.zeros(4, dtype=np.int64)
    stopped = -1
    has_prox = reach > 0
    for k in range(k0, k1):
        s = k - k0
        p0, v0 = tp[s], tv[s]
        delta, ranges, target, valid, prox = _sense(p3, origin, odom_prev, noise_all[s], bypass_all[s], nbr, used,
                                                    p0, footprint2, centers, radii, occluded_all[s], reach)
        visible[:] = valid
        # SwarmAgents.step (_agents_parallel in _run_parallel)
        state, refused, theta_k, accel, velocity, u_trac = _agents(
            k, delta, ranges, target, valid, prox, has_prox, has_prox, state, inbox, refused, nbr, used, screen,
            prepare_c, n_total, update_c, counts)
        # metrics.Recorder.record
        r_x[k], r_phat[k], r_theta[k] = state[0], state[18], theta_k  # x_hat, p_ij, theta
        r_acc[k], r_vel[k], r_utr[k] = accel, velocity, u_trac
        r_alive[k] = 1.0
        r_p[k], r_v[k], r_alt[k], r_p0[k], r_v0[k] = p3[:, :2], vel, p3[:, 2], p0, v0
        for i in range(visible.shape[0]):
            r_vis[k, i] = 1.0 if visible[i] else 0.0
        # sim._too_close
        if limit > 0 and _closest(p3) < limit:
            stopped = k
            break
        # World.step
        _fly(p3, vel, velocity if is_velocity else accel, accel_all[s], is_velocity, dt, substeps, gain, max_speed,
             max_accel)
    return state, inbox, refused, counts, stopped


_run_parallel = njit(cache=_CACHE, error_model="numpy")(
    kernel._twin(_run, "_run_parallel", _agents=_agents_parallel))
"""_run with the agents' update of kernel._update_parallel (for batches from kernel.PARALLEL_FROM)."""


def _state(s: core.AgentState, proximity: np.ndarray | None) -> tuple[Any, ...]:
    """The agents' state as the compiled loop carries it (``proximity``: the previous reading, or None)."""
    prox_prev = proximity if proximity is not None else np.empty((1, 1, 2))
    return (s.x, s.cov, s.u_prev, s.initialised, s.theta, s.phase_pending, s.phase_theta, s.phase_stamp, s.seq,
            s.rlse.p_hat, s.rlse.gamma, s.rlse.d_prev, s.rlse_stamp, s.history.data, s.ind_var, prox_prev,
            s.x_bar, s.cov_bar, s.p_ij)


def _agent_state(out: tuple[Any, ...], k: int, before: core.AgentState, proximity: bool) -> core.AgentState:
    """The AgentState at step ``k`` from the compiled loop's state ``out``."""
    (x, cov, u_prev, initialised, theta, pending, pt, ps, seq, p_hat, gamma, d_prev, rlse_stamp, hist, ind_var,
     prox, x_bar, cov_bar, p_ij) = out
    return core.AgentState(
        k=k, rlse=RlseState(p_hat=p_hat, gamma=gamma, d_prev=d_prev), x=x, cov=cov, x_bar=x_bar,
        cov_bar=cov_bar, initialised=initialised, theta=theta, theta_fallback=before.theta_fallback, phase_theta=pt,
        phase_stamp=ps, u_prev=u_prev, seq=seq, ind_var=ind_var, proximity=prox if proximity else None,
        phase_pending=pending, history=core.OwnHistory(hist), rlse_stamp=rlse_stamp, p_ij=p_ij)


def _constants(agents: SwarmAgents) -> tuple[Any, ...]:
    """(screen, prepare's constants, n_total, update's constants) of the compiled agents."""
    p, s = agents.params, agents.state
    screen_c = (core.ODOMETRY_GATE * p.max_speed * p.period_s, p.period_s, p.std_target, core.DETECTION_GATE,
                core.DETECTION_MIN_M * core.DETECTION_MIN_M, core.DETECTION_REACQUIRE)
    prepare_c = (p.transition, p.process_noise, p.accel_gain, p.period_s, s.theta_fallback, p.index, screen_c)
    return bool(p.screen), prepare_c, p.n_total, kernel.update_constants(p)


def _count(bus: Any, counts: np.ndarray) -> None:
    sent, delivered, bad, stale = counts.tolist()
    bus.sent += sent
    bus.delivered += delivered
    bus.rejected_implausible += bad
    bus.rejected_stale += stale


def fused(agents: SwarmAgents) -> bool:
    """Whether :func:`step` may run ``agents``' steps: the compiled engine and the in-process bus without
    loss, latency or message faults. (The caller also checks that a step's measurements have a proximity
    reading if and only if the previous step's had: step 0 of a mission with the collision term takes the
    stage-by-stage path.)"""
    from ..runtime.bus import Bus

    bus = agents.bus
    return (agents.engine_name == "compiled" and type(bus) is Bus and bus.drop == 0 and bus.latency == 0
            and not agents.message_faults)


_NO_PROXIMITY = np.empty((1, 1, 2))
"""The proximity argument of a step without one (never read)."""


def _outputs(agents: SwarmAgents, state: tuple[Any, ...], prox: np.ndarray) -> tuple[Any, ...]:
    """Arrays for :func:`_agents_into` to write the next step into, sharing none with ``state`` (the current
    one's; ``prox`` the step's proximity argument): two sets, taken in turn, so that the state a step
    replaces stays intact until the step after (the AgentState of two steps ago is overwritten: nothing
    keeps one that long). A set is (the 19 state arrays, theta_k, velocity, u_trac)."""

    def fresh() -> tuple[Any, ...]:
        n = agents.params.batch
        arrays = tuple(np.empty_like(prox if i == 15 else a) for i, a in enumerate(state))
        return arrays, np.empty(n), np.empty((n, 2)), np.empty((n, 2))

    sets = agents.fused_outputs
    if sets is None or sets[0][0][15].shape != prox.shape:
        sets = agents.fused_outputs = [fresh(), fresh()]
    for out in sets:
        if not any(map(operator.is_, out[0], state)):  # a field's array stays in its field
            return out
    return fresh()  # a state made of both sets (stage-by-stage steps in between)


def _step(agents: SwarmAgents, meas: core.Measurements) -> tuple[Any, ...]:
    """_agents on the agents' state and a copy of their inbox (the state is not written): (state, inbox,
    refusal counts, bus counts, theta_k, accel, velocity, u_trac)."""
    p, s = agents.params, agents.state
    has_prox = meas.proximity is not None
    prox = meas.proximity if has_prox else _NO_PROXIMITY
    refused = np.zeros(p.batch, dtype=np.int64) if agents.refused is None else agents.refused.copy()
    inbox = agents.bus.inbox.data.copy()  # states and inboxes are shared, never written in place
    counts = np.zeros(4, dtype=np.int64)
    state = _state(s, s.proximity)
    out = _outputs(agents, state, prox)
    fn = _agents_parallel_into if kernel.update_kernel(p.batch) is kernel._update_parallel else _agents_into
    fn(s.k, meas.delta, meas.ranges, meas.target, meas.target_valid, prox, has_prox, s.proximity is not None,
       state, inbox, refused, p.nbr, p.nbr_used, *agents.fused_constants(), counts, out)
    new, theta_k, velocity, u_trac = out
    return new, inbox, refused, counts, theta_k, new[2], velocity, u_trac


def warm_up(agents: SwarmAgents, meas: core.Measurements) -> None:
    """Load (or compile) :func:`step`'s kernel with one throw-away step: the agents do not move."""
    _step(agents, meas)


def step(agents: SwarmAgents, meas: core.Measurements) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One step of every agent (screen, prepare, the bus, update) in one compiled call, as
    ``SwarmAgents.step`` runs it stage by stage (:func:`fused` says when it may); the agents and the bus
    move on. Returns (theta_k, accel, velocity, u_trac), valid until the step after next."""
    p, s, bus = agents.params, agents.state, agents.bus
    out, inbox, refused, counts, theta_k, accel, velocity, u_trac = _step(agents, meas)
    agents.state = _agent_state(out, s.k + 1, s, meas.proximity is not None)
    agents.refused = refused
    bus.inbox = type(bus.inbox)(inbox, p.n_total)
    _count(bus, counts)
    return theta_k, accel, velocity, u_trac


def run(agents: SwarmAgents, world: World, k0: int, k1: int, limit: float | None) -> int | None:
    """Run steps k0..k1-1 of a headless mission in one compiled call, as ``agents.step`` and
    ``world.step`` would have (the agents, their bus and recorder, and the world move on).

    Call it for k0 >= 1 (step 0 takes the Python path: it has no previous proximity reading). Returns
    the step at which two vehicles came closer than ``limit`` m (the run must stop there; the world was
    not flown on), else None.
    """
    p, s, bus, rec = agents.params, agents.state, agents.bus, agents.rec
    if rec.count != k0 or s.k != k0 or world.k != k0:
        raise ValueError(f"rollout from step {k0}, but the run is at step {rec.count}")
    steps = k1 - k0
    dr = world.draws(steps)
    occluded = np.zeros((steps, world.n), dtype=bool)
    for i in range(steps):
        o = world.faults.occluded((k0 + i) * world.period_s)
        if o is not None:
            occluded[i] = o
    prof = world.profile
    sub = world.mission.world.substeps
    dt = world.period_s / sub
    gain = (1.0 - math.exp(-dt / prof.velocity_time_constant)) / dt
    reach = world.collision_reach or 0.0
    visible = np.zeros(world.n, dtype=np.bool_)
    w = (world.position3(), world.velocity, world.origin, world.odometry_previous(), visible)
    sensing = (world.nbr, world.nbr_used, *world.camera_and_obstacles(), float(reach),
               world.kind == "velocity", dt, sub, gain, float(prof.max_speed), float(prof.max_accel))
    refused = np.zeros(p.batch, dtype=np.int64) if agents.refused is None else agents.refused
    a = rec.arrays
    rec_t = (a["p"], a["v"], a["alt"], a["p0"], a["v0"], a["x_hat"], a["p_hat"], a["theta"], a["accel"], a["vel_sp"],
             a["u_trac"], a["visible"], a["alive"])
    steps_fn = _run_parallel if kernel.update_kernel(p.batch) is kernel._update_parallel else _run
    out, inbox, refused, counts, stopped = steps_fn(
        k0, k1, float(limit or 0.0), w, (dr.sense, dr.bypass, dr.accel, dr.target_p, dr.target_v, occluded),
        sensing, _state(s, s.proximity), bus.inbox.data.copy(), refused, *agents.fused_constants(), rec_t)
    done = (stopped + 1 if stopped >= 0 else k1) - k0
    agents.state = _agent_state(out, k0 + done, s, reach > 0)
    agents.refused = refused
    bus.inbox = type(bus.inbox)(inbox, p.n_total)
    _count(bus, counts)
    rec.count = k0 + done
    world.visible = visible
    world.k = k1 if stopped < 0 else stopped  # a stopped run's world did not fly its last step
    return None if stopped < 0 else int(stopped)
