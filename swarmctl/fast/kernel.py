"""The agent step as numba-compiled loops: the same equations as :mod:`swarmctl.core.agent` and its
stage modules, for speed when the batch is small. Every block names the core function it mirrors."""

from __future__ import annotations

import functools
import math
import types
from typing import Any

import numpy as np
from numba import njit, prange

from ..core import agent as core
from ..core.agent import AgentParams, AgentState, Command, Measurements, OwnHistory
from ..core.messages import (
    HEADER,
    PLAUSIBLE_LIMIT,
    Q_VALID,
    SENDER,
    SEQ,
    STAMP,
    THETA,
    AgentMessage,
)
from ..core.relative_localization import RlseState

init = core.init
_CACHE = True
# error_model="numpy": float division by zero gives inf/nan as in the numpy core, and no per-call
# exception bookkeeping.
_TWO_PI = 2.0 * math.pi


@njit(cache=_CACHE, error_model="numpy")
def _screen(delta, target, valid, x, cov, initialised, refused, limit, t, std_q, gate, floor2, reacquire):
    # pragma: no cover - compiled
    b_n = delta.shape[0]
    d_out, q_out, v_out, r_out = delta.copy(), target.copy(), valid.copy(), refused.copy()
    changed = False
    for b in range(b_n):
        dx, dy = delta[b, 0], delta[b, 1]
        if dx * dx + dy * dy > limit * limit:
            d_out[b, 0] = np.nan
            d_out[b, 1] = np.nan
            changed = True
        if valid[b]:
            mx = target[b, 0] - (x[b, 0] + t * (x[b, 4] - x[b, 2]))
            my = target[b, 1] - (x[b, 1] + t * (x[b, 5] - x[b, 3]))
            bound = max(gate * (cov[b, 0, 0] + std_q * std_q), floor2)
            if initialised[b] and mx * mx + my * my > bound and refused[b] < reacquire:
                r_out[b] = refused[b] + 1
                v_out[b] = False
                q_out[b, 0] = np.nan
                q_out[b, 1] = np.nan
                changed = True
            else:
                r_out[b] = 0
        else:
            r_out[b] = 0
    return d_out, q_out, v_out, r_out, changed


def screen(p: AgentParams, s: AgentState, m: Measurements, refused: np.ndarray | None = None
           ) -> tuple[Measurements, np.ndarray]:
    """:func:`swarmctl.core.agent.screen`, compiled."""
    refused = np.zeros(m.delta.shape[0], dtype=np.int64) if refused is None else refused
    if not p.screen:
        return m, refused
    d, q, v, r, changed = _screen(
        m.delta, m.target, m.target_valid, s.x, s.cov, s.initialised, refused,
        core.ODOMETRY_GATE * p.max_speed * p.period_s, p.period_s, p.std_target, core.DETECTION_GATE,
        core.DETECTION_MIN_M * core.DETECTION_MIN_M, core.DETECTION_REACQUIRE,
    )
    if not changed:
        return m, r
    return Measurements(d, m.ranges, q, v, m.proximity), r


@njit(cache=_CACHE, error_model="numpy")
def _plausible(d, n, limit):  # pragma: no cover - compiled
    b_n = d.shape[0]
    ok = np.ones(b_n, dtype=np.bool_)
    for b in range(b_n):
        good = d[b, SEQ] >= 0 and d[b, STAMP] >= 0
        for c in range(8, THETA + 1):
            good = good and abs(d[b, c]) < limit
        if d[b, Q_VALID] > 0.5:
            good = good and abs(d[b, 5]) < limit and abs(d[b, 6]) < limit
        for j in range(n):
            if d[b, HEADER + n + j] >= 0:
                good = good and abs(d[b, HEADER + j]) < limit
        ok[b] = good
    return ok


def plausible(msg: AgentMessage) -> np.ndarray:
    """:func:`swarmctl.core.messages.plausible`, compiled (the numpy one costs ~40 µs a step)."""
    return _plausible(msg.data, msg.n_total, PLAUSIBLE_LIMIT)


@njit(cache=_CACHE, error_model="numpy")
def _prepare(
    x,
    cov,
    u_prev,
    a3,
    q3,
    gain,
    t,
    initialised,
    valid,
    target,
    delta,
    theta,
    fallback,
    pending,
    phase_theta,
    phase_stamp,
    index,
    k,
    seq,
):  # pragma: no cover - compiled
    b_n = x.shape[0]
    n = phase_theta.shape[1]
    x_bar = np.empty_like(x)
    cov_bar = np.empty_like(cov)
    theta_out = theta.copy()
    pending_out = pending.copy()
    pt = phase_theta.copy()
    ps = phase_stamp.copy()
    data = np.empty((b_n, HEADER + 2 * n))
    for b in range(b_n):
        # target_filter.predict
        for ax in range(2):
            for i in range(3):
                acc = 0.0
                for j in range(3):
                    acc += a3[i, j] * x[b, 2 * j + ax]
                x_bar[b, 2 * i + ax] = acc
            x_bar[b, 4 + ax] += t * gain * u_prev[b, ax]
        for i in range(3):
            for j in range(3):
                acc = 0.0
                for r in range(3):
                    for c in range(3):
                        acc += a3[i, r] * cov[b, r, c] * a3[j, c]
                cov_bar[b, i, j] = acc + q3[i, j]
        have = math.isfinite(delta[b, 0]) and math.isfinite(delta[b, 1])
        if (not initialised[b]) and valid[b]:
            x_bar[b, 0] = target[b, 0]
            x_bar[b, 1] = target[b, 1]
            x_bar[b, 2] = 0.0
            x_bar[b, 3] = 0.0
            x_bar[b, 4] = delta[b, 0] / t if have else 0.0
            x_bar[b, 5] = delta[b, 1] / t if have else 0.0
        if pending[b]:
            if valid[b]:
                theta_out[b] = math.atan2(target[b, 1], target[b, 0]) % _TWO_PI
                pending_out[b] = False
            elif math.isnan(theta_out[b]):
                theta_out[b] = fallback[b]
        pt[b, index[b]] = theta_out[b]
        ps[b, index[b]] = k
        data[b, SENDER] = index[b]
        data[b, SEQ] = seq[b] + 1
        data[b, STAMP] = k
        data[b, 3] = delta[b, 0]
        data[b, 4] = delta[b, 1]
        data[b, 5] = target[b, 0] if valid[b] else np.nan
        data[b, 6] = target[b, 1] if valid[b] else np.nan
        data[b, Q_VALID] = 1.0 if valid[b] else 0.0
        for i in range(6):
            data[b, 8 + i] = x_bar[b, i]
        data[b, 14] = x[b, 4]
        data[b, 15] = x[b, 5]
        data[b, THETA] = theta_out[b]
        for j in range(n):
            data[b, HEADER + j] = pt[b, j]
            data[b, HEADER + n + j] = ps[b, j]
    return x_bar, cov_bar, theta_out, pt, ps, data, pending_out


def prepare(p: AgentParams, s: AgentState, m: Measurements) -> tuple[AgentState, AgentMessage]:
    """:func:`swarmctl.core.agent.prepare`, compiled."""
    x_bar, cov_bar, theta, pt, ps, data, pending = _prepare(
        s.x,
        s.cov,
        s.u_prev,
        p.transition,
        p.process_noise,
        p.accel_gain,
        p.period_s,
        s.initialised,
        m.target_valid,
        m.target,
        m.delta,
        s.theta,
        s.theta_fallback,
        s.phase_pending,
        s.phase_theta,
        s.phase_stamp,
        p.index,
        float(s.k),
        s.seq,
    )
    state = s.prepared(x_bar=x_bar, cov_bar=cov_bar, seen=m.target_valid, theta=theta, phase_theta=pt,
                       phase_stamp=ps, pending=pending)
    return state, AgentMessage(data, p.n_total)


# pattern.advance's coupling function f(x) = sum_{l=1..L} K_l / l sin(l x), as a table.
# With every phase known, each of n agents sums f over n phases, and f has L = n harmonics: O(n^3) terms
# a step, 16.7 million at n = 256 (15 ms). From TABLE_FROM on, f is read from a piecewise polynomial
# instead: O(1) per pair. f is odd and 2 pi periodic, so the table covers [0, pi]: M = ceil(pi L /
# _TAB_WIDTH) pieces of width h = pi / M, each the degree-9 polynomial through f at its 10 Chebyshev
# points (exact values). The interpolation error is below max|f^(10)| (h/4)^10 / (2^9 10!) ~ 5e-14 for
# the default gains (tests/fast/test_kernel.py measures it).
TABLE_FROM = 6
"""Gains of at least this degree (the default rule: this many phases known) are evaluated from a
table, below it by the exact sum; the choice depends on the gains alone, never on what ran before.
Measured per agent with c phases known: c = 4, 105 ns from the table against 99 ns summed; c = 6,
121 against 170; c = 16, 201 against 566. So n = 4 missions keep their exact sums."""
_TAB_NC = 10  # coefficients per piece (degree 9)
_TAB_WIDTH = 1.0  # L h: the piece width times the degree
_RND = 6755399441055744.0  # 1.5 * 2**52: (x + _RND) - _RND is x rounded to an integer, for |x| < 2**51
# 2 pi in two parts (Cody-Waite): k * _TWO_PI_HI is exact for |k| < 2**20, so x - 2 pi k keeps its
# digits near the multiples of 2 pi, where f' = sum K_l cos(l x) is largest (L - 2).
_TWO_PI_HI = math.ldexp(math.floor(math.ldexp(_TWO_PI, 30)), -30)
_TWO_PI_LO = (_TWO_PI - _TWO_PI_HI) + 2.4492935982947064e-16  # + (2 pi - float(2 pi))


@njit(cache=_CACHE, error_model="numpy")
def _pieces(degree):  # pragma: no cover - compiled
    """Number of table pieces over [0, pi] for gains of degree ``degree``: pi L / _TAB_WIDTH, and at
    least 51, that of L = 16 (for small L the bound's constant is larger: 1e-13 at L = 4 with 13 pieces,
    3e-15 with 51)."""
    return int(math.ceil(math.pi * max(degree, 16) / _TAB_WIDTH))


@njit(cache=_CACHE, error_model="numpy")
def _build_table(gains, out):  # pragma: no cover - compiled
    """Fill ``out`` (M * 10,) with the table of f for gains K_1..K_L (L,): piece i covers
    [i h, (i + 1) h] rad and holds the monomial coefficients c_0..c_9 of f((i + 1/2 + t/2) h), t in
    [-1, 1]. A pure function of ``gains``."""
    deg = gains.shape[0]
    m_n = _pieces(deg)
    h = math.pi / m_n
    nq = m_n * _TAB_NC
    # f at every piece's Chebyshev points, all in SIMD lanes, by Reinsch's form of Clenshaw's sum
    # (Clenshaw's own loses ~L^2 eps near x = 0 and pi: 7e-13 at L = 256; this one ~1e-15):
    # u_l = b_l + 2 cos(x) u_{l+1} - u_{l+2}, f = u_1 sin x, carried as u and d = u_l -+ u_{l+1}.
    x = np.empty(nq)
    mu = np.empty(nq)
    sg = np.empty(nq)
    u = np.zeros(nq)
    d = np.zeros(nq)
    for i in range(m_n):
        for q in range(_TAB_NC):
            x[i * _TAB_NC + q] = (i + 0.5 + 0.5 * math.cos(math.pi * (q + 0.5) / _TAB_NC)) * h
    for q in range(nq):
        if x[q] <= 0.5 * math.pi:
            s = math.sin(0.5 * x[q])
            mu[q], sg[q] = -4.0 * s * s, 1.0  # 2 cos x - 2
        else:
            c = math.cos(0.5 * x[q])
            mu[q], sg[q] = 4.0 * c * c, -1.0  # 2 cos x + 2
    for h_ in range(deg, 0, -1):
        bl = gains[h_ - 1] / h_
        for q in range(nq):
            dq = bl + mu[q] * u[q] + sg[q] * d[q]
            u[q] = sg[q] * u[q] + dq
            d[q] = dq
    # Chebyshev coefficients of each piece (the discrete cosine transform of its values), then the
    # monomial ones: 10 multiply-adds per evaluation instead of Clenshaw's 20.
    dct = np.empty((_TAB_NC, _TAB_NC))
    for m in range(_TAB_NC):
        for q in range(_TAB_NC):
            dct[m, q] = math.cos(math.pi * m * (q + 0.5) / _TAB_NC) * ((1.0 if m == 0 else 2.0) / _TAB_NC)
    cheb = np.zeros((_TAB_NC, _TAB_NC))  # T_m(t) = sum_j cheb[m, j] t^j
    cheb[0, 0] = 1.0
    cheb[1, 1] = 1.0
    for m in range(2, _TAB_NC):
        for j in range(_TAB_NC):
            cheb[m, j] = (2.0 * cheb[m - 1, j - 1] if j > 0 else 0.0) - cheb[m - 2, j]
    a = np.empty(_TAB_NC)
    for i in range(m_n):
        for m in range(_TAB_NC):
            acc = 0.0
            for q in range(_TAB_NC):
                r = i * _TAB_NC + q
                acc += dct[m, q] * (u[r] * math.sin(x[r]))
            a[m] = acc
        for j in range(_TAB_NC):
            acc = 0.0
            for m in range(_TAB_NC):
                acc += a[m] * cheb[m, j]
            out[i * _TAB_NC + j] = acc


@njit(cache=_CACHE, error_model="numpy")
def _table_sum(tab, dx, w, m, t_s, i_s):  # pragma: no cover - compiled
    """sum_q w[q] f(dx[q]) over the first ``m`` pairs (phase differences dx in rad) from the table
    ``tab`` (M * 10,) of :func:`_build_table`. ``w`` (>= m,) is overwritten (w times the sign of f);
    ``t_s``, ``i_s`` (>= m,) are scratch."""
    m_n = tab.shape[0] // _TAB_NC
    inv = m_n / math.pi
    top = m_n - 1.0
    # First the piece and its local t for every pair (no carried dependency, no branch), then the
    # polynomials: in two loops the processor overlaps more pairs than in one.
    for q in range(m):
        x = dx[q]
        k = (x * (1.0 / _TWO_PI) + _RND) - _RND
        r = (x - k * _TWO_PI_HI) - k * _TWO_PI_LO  # in [-pi, pi]: f(x) = sign(r) f(|r|)
        v = abs(r) * inv
        fi = ((v - 0.5) + _RND) - _RND  # floor(v), or v itself at a piece's edge
        fi = fi if fi < top else top  # |r| a rounding above pi, or NaN (which then stays NaN)
        t_s[q] = 2.0 * (v - fi) - 1.0
        i_s[q] = fi
        w[q] = w[q] * math.copysign(1.0, r)
    coup = 0.0
    for q in range(m):
        o = int(i_s[q]) * _TAB_NC
        t = t_s[q]
        t2 = t * t
        t4 = t2 * t2
        # Estrin's scheme: a dependency chain of 4 multiply-adds instead of Horner's 9
        p0 = (tab[o] + tab[o + 1] * t) + (tab[o + 2] + tab[o + 3] * t) * t2
        p1 = (tab[o + 4] + tab[o + 5] * t) + (tab[o + 6] + tab[o + 7] * t) * t2
        p2 = tab[o + 8] + tab[o + 9] * t
        coup += w[q] * (p0 + (p1 + p2 * t4) * t4)
    return coup


@njit(cache=_CACHE, error_model="numpy")
def _ensure_tables(keys, coupling, has_coupling, tab, start, built):  # pragma: no cover - compiled
    """Build the tables the agents' ``keys`` (B,) need and do not have yet (see :func:`coupling_tables`)."""
    n = start.shape[0] - 3
    for b in range(keys.shape[0]):
        key = int(keys[b])
        lo, hi = start[key], start[key + 1]
        if hi == lo or built[key]:
            continue
        if has_coupling:
            deg = 0
            for h in range(n):
                if coupling[h] != 0.0:
                    deg = h + 1
            gains = coupling[:deg].copy()
        else:
            gains = np.ones(key)  # the default rule for ``key`` phases known (key >= TABLE_FROM > 2)
            gains[key - 1] = -1.0
        _build_table(gains, tab[lo:hi])
        built[key] = True


@njit(cache=_CACHE, error_model="numpy")
def _sat(ux, uy, bound):  # pragma: no cover - compiled
    norm = math.hypot(ux, uy)
    scale = bound / max(norm, bound)
    return ux * scale, uy * scale


@njit(cache=_CACHE, error_model="numpy")
def _known(stamp, k, max_age):  # pragma: no cover - compiled
    """agent.update: whether a phase of ``stamp`` (-1: never heard) is in the sum at step k."""
    return stamp >= 0 and k - stamp <= max_age


PARALLEL_FROM = 1 << 20
"""Batches of at least this many agents take :data:`_update_parallel`: none that this project flies.
On the project's 2-core machine, shared with other jobs, the parallel kernel lost at every size: its
barrier waits for a thread that another job holds (n = 64: 26-143x real time against 246-260x
serial; n = 256: 8-11x against 17-20x). On a machine with idle cores, lower it: no number changes."""
_BLOCKS = 1
"""Blocks of agents in :func:`_update`: one (the calls cost ~2 µs each). :data:`_update_parallel`
has 16, which its threads share."""


@njit(cache=_CACHE, error_model="numpy")
def _hear(
    b0, b1, k, inbox, phase_theta, phase_stamp, used, max_age, primary, through, has_through, phase_max_age,
    has_coupling, fresh_all, usable_all, age_all, pt_out, ps_out, keys,
):  # pragma: no cover - compiled
    """agent.update for agents b0..b1-1, first part: the usable slots (into fresh_all, usable_all,
    age_all, (B, D)), the merged phase table (into pt_out, ps_out, (B, N)) and the key of the table of
    f that each agent's gains use (into keys, (B,); see :func:`coupling_tables`)."""
    d_n = used.shape[1]
    n = phase_theta.shape[1]
    for b in range(b0, b1):
        fresh, usable, age = fresh_all[b], usable_all[b], age_all[b]
        # agent.update: ages and usable slots
        for d in range(d_n):
            st = inbox[b, d, STAMP]
            age[d] = k - st
            ok_d = used[b, d] and st >= 0 and age[d] <= max_age
            fresh[d] = 1.0 if ok_d else 0.0
        for d in range(d_n):
            ok_d = fresh[d] > 0.5
            if has_through and ok_d and not primary[b, d]:
                # a bypass slot: only while a vehicle it passes through is silent
                gone = False
                for e in range(d_n):
                    if through[b, d, e] and fresh[e] < 0.5:
                        gone = True
                ok_d = gone
            usable[d] = 1.0 if ok_d else 0.0
        # agent.update: merge the relayed phase tables
        count = 0
        for j in range(n):
            best_s, best_t = -1.0, 0.0
            for d in range(d_n):
                # both loads and a select, no branch: which neighbour is freshest is not predictable
                sd = inbox[b, d, HEADER + n + j] if usable[d] > 0.5 else -1.0
                td = inbox[b, d, HEADER + j]
                take = sd > best_s
                best_t = td if take else best_t
                best_s = sd if take else best_s
            own_s = phase_stamp[b, j]
            pt_out[b, j] = best_t if best_s > own_s else phase_theta[b, j]
            ps_out[b, j] = max(best_s, own_s)
            if _known(ps_out[b, j], k, phase_max_age):
                count += 1
        keys[b] = n + 1 if has_coupling else count


@njit(cache=_CACHE, error_model="numpy")
def _advance(
    b0, b1, k, theta, pt_out, ps_out, phase_w, phase_max_age, dth, t, coupling, has_coupling, keys, tab,
    tab_start, tab_built, theta_next, pending, scratch_n,
):  # pragma: no cover - compiled
    """pattern.advance for agents b0..b1-1 over the phases merged by :func:`_hear` (each h steps old
    moved on by h dth), into theta_next. An agent whose gains need a table that is not built yet is left
    out (pending[b] = 1, else 0): :func:`_update` builds the table and comes back. Scratch (6, N)."""
    n = pt_out.shape[1]
    gains, pw, s_prev = scratch_n[0], scratch_n[1], scratch_n[2]
    s_cur, c2, acc = scratch_n[3], scratch_n[4], scratch_n[5]
    for b in range(b0, b1):
        key = int(keys[b])
        if tab_start[key + 1] > tab_start[key] and not tab_built[key]:
            pending[b] = 1.0
            continue
        pending[b] = 0.0
        scratch_n[:, :] = 0.0  # as fresh as np.zeros
        m = 0
        for j in range(n):
            kn = _known(ps_out[b, j], k, phase_max_age)
            w = phase_w[b, j] * (1.0 if kn else 0.0)
            if w != 0.0:
                pw[m] = w
                acc[m] = theta[b] - (pt_out[b, j] + (k - ps_out[b, j]) * dth)
                m += 1
        if tab_start[key + 1] > tab_start[key]:
            coup = _table_sum(tab[tab_start[key]:tab_start[key + 1]], acc, pw, m, s_prev, s_cur)
        else:
            count = key  # the default rule's gains for ``count`` phases known
            for h in range(n):
                if has_coupling:
                    gains[h] = coupling[h]
                else:
                    hh = h + 1
                    gains[h] = 1.0 if hh < count else ((-1.0 if count > 2 else 0.0) if hh == count else 0.0)
            # sin(l x) by the recurrence sin((l+1)x) = 2 cos(x) sin(lx) - sin((l-1)x): one sin per pair.
            # Harmonics outside, phases inside: the inner loop has no carried dependency, so it runs in
            # SIMD lanes; each pair still sums its harmonics in the same order.
            for q in range(m):
                dth_q = acc[q]
                s_prev[q] = 0.0
                s_cur[q] = math.sin(dth_q)
                c2[q] = 2.0 * math.cos(dth_q)
                acc[q] = 0.0
            last = 0
            for h in range(n):
                if gains[h] != 0.0:
                    last = h + 1
            for h in range(last):
                g = gains[h] / (h + 1)
                for q in range(m):
                    acc[q] += g * s_cur[q]
                    nxt = c2[q] * s_cur[q] - s_prev[q]
                    s_prev[q] = s_cur[q]
                    s_cur[q] = nxt
            coup = 0.0
            for q in range(m):
                coup += pw[q] * acc[q]
        theta_next[b] = (theta[b] + dth + t * coup) % _TWO_PI


@njit(cache=_CACHE, error_model="numpy")
def _act(
    b0, b1, k, inbox, p_hat, gamma, d_prev, edge_step, x_bar, cov_bar, u_prev, target, valid, delta, ranges,
    theta, prox, prox_prev, has_prox, has_prev, initialised, t, dth, used, nbr_w, target_w, dz2, has_dz2, beta,
    gamma_max, rl_gate, has_rl_gate, std_r, gain_u, std_q, std_d, eps, adaptive, radius, kp, kv, u_trac_max,
    gate, has_gate, col_on, priority, k1, k2, d_safe, u_safe, max_accel, max_speed, lead, yield_d, cgate,
    has_cgate, fgate, has_fgate, p_new, p_cur, g_new, dprev_new, step_new, hb, d_plane, x_hat, cov, iv_out,
    accel, velocity, u_tr, fresh_all, usable_all, age_all, scratch_d, scratch_d8, scratch_19,
):  # pragma: no cover - compiled
    """agent.update for agents b0..b1-1, second part: the RLSE, the DKF and the controller, written
    into the output arrays (see :func:`_update`). The scratch arrays, (3, D), (D, 8) and (19,), are the
    caller's: in a function that allocates (and so may raise) numba keeps the reference counts of its
    ~80 array arguments, 2.5 µs a call."""
    d_n = used.shape[1]
    h_n = hb.shape[1]
    slot_k = int(k % h_n)
    step = (complex(math.cos(dth), math.sin(dth)) - 1.0) / t
    qv, dkf, prec = scratch_d[0], scratch_d[1], scratch_d[2]
    qa, ta, vj = scratch_d8[:, 0:2], scratch_d8[:, 2:6], scratch_d8[:, 6:8]
    diff, k0, kk1, c = scratch_19[0:4], scratch_19[4:7], scratch_19[7:10], scratch_19[10:19].reshape((3, 3))
    for b in range(b0, b1):
        fresh, usable, age = fresh_all[b], usable_all[b], age_all[b]
        # the scratch as fresh as np.zeros for each agent
        scratch_d[:, :] = 0.0
        scratch_d8[:, :] = 0.0
        diff[:] = 0.0
        have_di = math.isfinite(delta[b, 0] + delta[b, 1])
        di0 = delta[b, 0] if have_di else t * x_bar[b, 4]
        di1 = delta[b, 1] if have_di else t * x_bar[b, 5]
        hb[b, slot_k, 0], hb[b, slot_k, 1], hb[b, slot_k, 2] = di0, di1, 1.0 if have_di else 0.0
        for d in range(d_n):
            u = usable[d] > 0.5
            f = fresh[d] > 0.5
            vj[d, 0] = inbox[b, d, 12] if f else 0.0
            vj[d, 1] = inbox[b, d, 13] if f else 0.0
            v00 = inbox[b, d, 10] if f else 0.0
            v01 = inbox[b, d, 11] if f else 0.0
            dj0 = inbox[b, d, 3] if f else 0.0
            dj1 = inbox[b, d, 4] if f else 0.0
            have_dj = f and math.isfinite(dj0 + dj1)
            r = ranges[b, d]
            dp = math.sqrt(max(r * r - dz2[b, d], 0.0)) if has_dz2 else r
            d_plane[b, d] = dp
            hb[b, slot_k, 3 + d] = dp
            # agent.update: advance the edge's RLSE state to the neighbour's newest delta_j
            stamp = inbox[b, d, STAMP] if f else -1.0
            es = edge_step[b, d]
            if es < 0 and stamp >= 0:
                es = stamp - 1.0
            oldest = k - h_n + 1.0 if es >= 0 else es
            goal = max(stamp if stamp > es else es, oldest)
            px, py = p_hat[b, d, 0], p_hat[b, d, 1]
            ga, gb, gc, gd = gamma[b, d, 0, 0], gamma[b, d, 0, 1], gamma[b, d, 1, 0], gamma[b, d, 1, 1]
            dprev = d_prev[b, d]
            while es < goal:
                at = es + 1.0
                sl = int(at % h_n)
                arrived = at == stamp and have_dj
                # relative_localization.update
                dx = hb[b, sl, 0] - (dj0 if arrived else t * vj[d, 0])
                dy = hb[b, sl, 1] - (dj1 if arrived else t * vj[d, 1])
                dt_ = hb[b, sl, 3 + d]
                gx = ga * dx + gb * dy
                gy = gc * dx + gd * dy
                den = beta + (dx * gx + dy * gy)
                na = ga - gx * (gx / den)
                nb_ = gb - gx * (gy / den)
                nc = gc - gy * (gx / den)
                nd = gd - gy * (gy / den)
                sc = 0.5 * min(1.0 / beta, gamma_max / (na + nd))
                na, nd, off = (na + na) * sc, (nd + nd) * sc, (nb_ + nc) * sc
                ok = arrived and hb[b, sl, 2] > 0.5 and math.isfinite(dt_ * dprev)
                inn = 0.0
                if ok:
                    y = 0.5 * (dt_ * dt_ - dprev * dprev - (dx * dx + dy * dy))
                    inn = y - (dx * px + dy * py)
                    if has_rl_gate:
                        bound = math.sqrt(dx * dx + dy * dy) * (dt_ + math.sqrt(px * px + py * py))
                        if abs(inn) > rl_gate * (bound + 2.0 * dt_ * std_r):
                            ok = False
                            inn = 0.0
                px, py = px + dx + (na * dx + off * dy) * inn, py + dy + (off * dx + nd * dy) * inn
                if ok:
                    ga, gb, gc, gd = na, off, off, nd
                dprev = dt_
                es = at
            p_new[b, d, 0], p_new[b, d, 1] = px, py
            g_new[b, d, 0, 0], g_new[b, d, 0, 1], g_new[b, d, 1, 0], g_new[b, d, 1, 1] = ga, gb, gc, gd
            dprev_new[b, d] = dprev
            step_new[b, d] = es
            # the estimate moved forward to step k (OwnHistory.since)
            c0, c1 = px, py
            for hh in range(h_n):
                held = k - ((k - hh) % h_n)
                if held > es:
                    c0 += hb[b, hh, 0]
                    c1 += hb[b, hh, 1]
            p_cur[b, d, 0] = c0 - (k - es) * t * vj[d, 0]
            p_cur[b, d, 1] = c1 - (k - es) * t * vj[d, 1]
            # z_x_change: align the neighbour's measurement and prediction
            lag = age[d] * t if u else 0.0
            s0 = (lag * (vj[d, 0] - v00) + p_cur[b, d, 0]) if u else 0.0
            s1 = (lag * (vj[d, 1] - v01) + p_cur[b, d, 1]) if u else 0.0
            ta[d, 0] = (inbox[b, d, 8] if u else 0.0) + s0
            ta[d, 1] = (inbox[b, d, 9] if u else 0.0) + s1
            ta[d, 2] = v00 if u else 0.0
            ta[d, 3] = v01 if u else 0.0
            # agent.update: the consensus gate (a neighbour far off our own prediction is left out)
            if u and has_cgate and initialised[b]:
                if not math.hypot(ta[d, 0] - x_bar[b, 0], ta[d, 1] - x_bar[b, 1]) <= cgate:
                    u = False
            dkf[d] = 1.0 if u else 0.0
            if not u:
                ta[d, 0], ta[d, 1], ta[d, 2], ta[d, 3] = 0.0, 0.0, 0.0, 0.0
            q_ok = u and inbox[b, d, Q_VALID] > 0.5
            qv[d] = 1.0 if q_ok else 0.0
            qa[d, 0] = inbox[b, d, 5] + s0 if q_ok else 0.0
            qa[d, 1] = inbox[b, d, 6] + s1 if q_ok else 0.0
            if adaptive:
                iv = iv_out[b, d]
                if math.isnan(iv):
                    iv = dp * dp
                if q_ok and valid[b]:
                    e0, e1 = qa[d, 0] - target[b, 0], qa[d, 1] - target[b, 1]
                    iv = 0.95 * iv + 0.05 * (e0 * e0 + e1 * e1)
                iv_out[b, d] = iv
                pr = 1.0 / max(0.5 * iv - std_q * std_q, std_q * std_q)
                prec[d] = pr if math.isfinite(pr) else 0.0
            else:
                prec[d] = 1.0 / (std_q * std_q)
        # target_filter.correct
        w_own = (1.0 if valid[b] else 0.0) / (std_q * std_q)
        lam_q = w_own
        q0 = (target[b, 0] if valid[b] else 0.0) * w_own
        q1 = (target[b, 1] if valid[b] else 0.0) * w_own
        n_dkf = 0
        for d in range(d_n):
            w = prec[d] * qv[d]
            lam_q += w
            q0 += qa[d, 0] * w
            q1 += qa[d, 1] * w
            if dkf[d] > 0.5:
                n_dkf += 1
                for i in range(4):
                    diff[i] += ta[d, i]
        n_d = (1.0 + n_dkf) if have_di else 0.0
        lam_d = n_d / (std_d * std_d)
        p00, p02, p22 = cov_bar[b, 0, 0], cov_bar[b, 0, 2], cov_bar[b, 2, 2]
        m00 = lam_q * p00 + 1.0
        m01 = lam_q * t * p02
        m10 = lam_d * t * p02
        m11 = lam_d * t * t * p22 + 1.0
        det = m00 * m11 - m01 * m10
        for i in range(3):
            ph0, ph1 = cov_bar[b, i, 0], t * cov_bar[b, i, 2]
            k0[i] = (ph0 * m11 - ph1 * m10) * (lam_q / det)
            kk1[i] = (ph1 * m00 - ph0 * m01) * (lam_d / det)
        for i in range(3):
            for j in range(3):
                c[i, j] = cov_bar[b, i, j] - k0[i] * cov_bar[b, 0, j] - kk1[i] * (t * cov_bar[b, 2, j])
        for i in range(3):
            for j in range(3):
                cov[b, i, j] = 0.5 * (c[i, j] + c[j, i])
        lq = lam_q if lam_q > 0 else 1.0
        dlt0 = di0 + t * t * gain_u * u_prev[b, 0]
        dlt1 = di1 + t * t * gain_u * u_prev[b, 1]
        r00, r01 = q0 / lq - x_bar[b, 0], q1 / lq - x_bar[b, 1]
        r10, r11 = dlt0 - t * x_bar[b, 4], dlt1 - t * x_bar[b, 5]
        for i in range(3):
            x_hat[b, 2 * i] = x_bar[b, 2 * i] + (k0[i] * r00 + kk1[i] * r10)
            x_hat[b, 2 * i + 1] = x_bar[b, 2 * i + 1] + (k0[i] * r01 + kk1[i] * r11)
        for i in range(4):
            x_hat[b, i] += eps * (diff[i] - n_dkf * x_bar[b, i])
        # pattern.desired and controller.tracking_term
        zi = radius * complex(math.cos(theta[b]), math.sin(theta[b]))
        vi_s = zi * step
        ui_s = vi_s * step
        e0, e1 = x_hat[b, 0] - zi.real, x_hat[b, 1] - zi.imag
        if has_fgate:
            # agent.update: far from its slot, the error is shaped as sqrt(2 U_trac d) k_v / k_p
            dd = math.hypot(e0, e1)
            if dd > fgate:
                sc = min(1.0, kv * math.sqrt(2.0 * u_trac_max * dd) / kp / max(dd, 1e-12))
                e0, e1 = e0 * sc, e1 * sc
        ep0 = target_w[b] * e0
        ep1 = target_w[b] * e1
        ev0 = target_w[b] * (x_hat[b, 4] - x_hat[b, 2] - vi_s.real)
        ev1 = target_w[b] * (x_hat[b, 5] - x_hat[b, 3] - vi_s.imag)
        for d in range(d_n):
            if usable[d] < 0.5:
                continue
            a = nbr_w[b, d]
            if has_gate:
                dp = d_plane[b, d]
                if not abs(math.hypot(p_cur[b, d, 0], p_cur[b, d, 1]) - dp) <= gate * dp:
                    a = 0.0
            if a == 0.0:
                continue
            th_j = inbox[b, d, THETA] + age[d] * dth
            zj = radius * complex(math.cos(th_j), math.sin(th_j))
            if has_fgate and not math.hypot(p_cur[b, d, 0] - (zi.real - zj.real),
                                            p_cur[b, d, 1] - (zi.imag - zj.imag)) <= fgate:
                continue  # agent.update: the formation gate
            vj_s = zj * step
            ep0 += a * (p_cur[b, d, 0] - (zi.real - zj.real))
            ep1 += a * (p_cur[b, d, 1] - (zi.imag - zj.imag))
            ev0 += a * (x_hat[b, 4] - vj[d, 0] - (vi_s.real - vj_s.real))
            ev1 += a * (x_hat[b, 5] - vj[d, 1] - (vi_s.imag - vj_s.imag))
        ut0, ut1 = -kp * ep0 - kv * ev0, -kp * ep1 - kv * ev1
        u_tr[b, 0], u_tr[b, 1] = ut0, ut1
        s0, s1 = _sat(ut0, ut1, u_trac_max)
        a0, a1 = s0 + ui_s.real, s1 + ui_s.imag
        if col_on and has_prox:
            # controller.yield_to and controller.collision_term in one pass over the proximity readings
            # (the first changes a0, a1 and the second sums c0, c1, each in the order of the readings)
            c0, c1 = 0.0, 0.0
            for mm in range(prox.shape[1]):
                rx, ry = prox[b, mm, 0], prox[b, mm, 1]
                if math.isnan(rx) or math.isnan(ry):
                    continue  # out of reach (what both tests below skip: n^2 of them at n = 256)
                dist = math.hypot(rx, ry)
                if not (math.isfinite(dist) and dist > 0.0):
                    continue
                if priority:
                    ex, ey = rx / dist, ry / dist
                    closing = 0.0
                    if has_prev:
                        rate = ((prox_prev[b, mm, 0] - rx) * ex + (prox_prev[b, mm, 1] - ry) * ey) / t
                        if math.isfinite(rate):
                            closing = max(rate, 0.0)
                    if dist - 2.0 * t * closing <= yield_d:
                        cut = max(0.0, (a0 * ex + a1 * ey) + closing / t)
                        a0 -= cut * ex
                        a1 -= cut * ey
                if dist <= d_safe:
                    mag = k1 * math.exp(-(dist * dist) / k2)
                    c0 -= mag * rx / dist
                    c1 -= mag * ry / dist
            c0, c1 = _sat(c0, c1, u_safe)
            a0, a1 = a0 + c0, a1 + c1
        a0, a1 = _sat(a0, a1, max_accel)
        accel[b, 0], accel[b, 1] = a0, a1
        v0_, v1_ = _sat(x_hat[b, 4] + lead * a0, x_hat[b, 5] + lead * a1, max_speed)
        velocity[b, 0], velocity[b, 1] = v0_, v1_


@njit(cache=_CACHE, error_model="numpy")
def _update(
    k,
    inbox,
    p_hat,
    gamma,
    d_prev,
    edge_step,
    hist,
    x_bar,
    cov_bar,
    u_prev,
    target,
    valid,
    delta,
    ranges,
    ind_var,
    phase_theta,
    phase_stamp,
    theta,
    prox,
    prox_prev,
    has_prox,
    has_prev,
    initialised,
    t,
    dth,
    used,
    nbr_w,
    target_w,
    max_age,
    dz2,
    has_dz2,
    beta,
    gamma_max,
    rl_gate,
    has_rl_gate,
    std_r,
    gain_u,
    std_q,
    std_d,
    eps,
    adaptive,
    phase_w,
    phase_max_age,
    coupling,
    has_coupling,
    radius,
    kp,
    kv,
    u_trac_max,
    gate,
    has_gate,
    col_on,
    priority,
    k1,
    k2,
    d_safe,
    u_safe,
    max_accel,
    max_speed,
    lead,
    yield_d,
    primary,
    through,
    has_through,
    cgate,
    has_cgate,
    fgate,
    has_fgate,
    tables,
):  # pragma: no cover - compiled
    """:func:`swarmctl.core.agent.update` for a batch: the per-step arguments of :func:`update`, then
    :func:`update_constants`. Per agent :func:`_hear`, :func:`_act` and :func:`_advance`; then the
    oscillator of the agents whose table of f was missing, once it is built."""
    b_n, d_n = used.shape
    n = phase_theta.shape[1]
    p_new = np.empty_like(p_hat)
    p_cur = np.empty_like(p_hat)
    g_new = np.empty_like(gamma)
    dprev_new = np.empty_like(d_prev)
    step_new = np.empty_like(edge_step)
    hb = hist.copy()
    d_plane = np.empty_like(ranges)
    x_hat = np.empty_like(x_bar)
    cov = np.empty_like(cov_bar)
    iv_out = ind_var.copy()
    theta_next = np.empty_like(theta)
    pt_out = np.empty_like(phase_theta)
    ps_out = np.empty_like(phase_stamp)
    accel = np.empty((b_n, 2))
    velocity = np.empty((b_n, 2))
    u_tr = np.empty((b_n, 2))
    # Masks are float 0/1 here: a dtype argument inside a compiled function is unpickled on every call.
    # np.empty: _hear writes every entry (np.zeros would be one more parallel region).
    fresh_all = np.empty((b_n, d_n))
    usable_all = np.empty((b_n, d_n))
    age_all = np.empty((b_n, d_n))
    keys = np.empty(b_n)
    tab, tab_start, tab_built = tables
    pending = np.empty(b_n)
    # The agents' code is compiled once, in _hear, _act and _advance: in _update_parallel the loop's body
    # is just these calls (compiled in seconds, not in a minute), and it is the one parallel region of
    # a step. The blocks (_BLOCKS) change no number.
    calls = min(b_n, _BLOCKS)
    # the calls' scratch, one block each (four allocations a step)
    scratch_n = np.empty((calls, 6, n))
    scratch_d = np.empty((calls, 3, d_n))
    scratch_d8 = np.empty((calls, d_n, 8))
    scratch_19 = np.empty((calls, 19))
    for c in prange(calls):
        i, j = np.int64(c) * b_n // calls, (np.int64(c) + 1) * b_n // calls  # prange counts in uint64
        _hear(i, j, k, inbox, phase_theta, phase_stamp, used, max_age, primary, through, has_through,
              phase_max_age, has_coupling, fresh_all, usable_all, age_all, pt_out, ps_out, keys)
        _act(
            i, j, k, inbox, p_hat, gamma, d_prev, edge_step, x_bar, cov_bar, u_prev, target, valid, delta,
            ranges, theta, prox, prox_prev, has_prox, has_prev, initialised, t, dth, used, nbr_w, target_w, dz2,
            has_dz2, beta, gamma_max, rl_gate, has_rl_gate, std_r, gain_u, std_q, std_d, eps, adaptive, radius,
            kp, kv, u_trac_max, gate, has_gate, col_on, priority, k1, k2, d_safe, u_safe, max_accel, max_speed,
            lead, yield_d, cgate, has_cgate, fgate, has_fgate, p_new, p_cur, g_new, dprev_new, step_new, hb,
            d_plane, x_hat, cov, iv_out, accel, velocity, u_tr, fresh_all, usable_all, age_all, scratch_d[c],
            scratch_d8[c], scratch_19[c],
        )
        _advance(i, j, k, theta, pt_out, ps_out, phase_w, phase_max_age, dth, t, coupling, has_coupling, keys, tab,
                 tab_start, tab_built, theta_next, pending, scratch_n[c])
    # An agent whose table was missing: built here, serially (no agent reads a table while it is
    # written), and the agent's oscillator then. A few steps of a run.
    for b in range(b_n):
        if pending[b] > 0.5:
            _ensure_tables(keys[b:b + 1], coupling, has_coupling, tab, tab_start, tab_built)
            _advance(b, b + 1, k, theta, pt_out, ps_out, phase_w, phase_max_age, dth, t, coupling, has_coupling,
                     keys, tab, tab_start, tab_built, theta_next, pending, scratch_n[0])
    return (p_new, g_new, dprev_new, x_hat, cov, iv_out, theta_next, pt_out, ps_out, accel, velocity, u_tr,
            p_cur, step_new, hb)


_EMPTY2 = np.zeros((1, 1))
_EMPTY3 = np.zeros((1, 1, 2))
_EMPTY1 = np.zeros(1)
_EMPTY_B2 = np.zeros((1, 1), dtype=np.bool_)
_EMPTY_B3 = np.zeros((1, 1, 1), dtype=np.bool_)


def _twin(f: Any, name: str, **constants: Any) -> Any:
    """A copy of the compiled ``f``'s Python function under another name, with some module constants
    replaced. numba's cache file is named after the function's qualified name and its key ignores the
    compile options: ``_update`` with parallel=True under its own name loaded whichever of the two
    kernels had been compiled first."""
    py = f.py_func
    twin = types.FunctionType(py.__code__, {**py.__globals__, **constants}, name, py.__defaults__, py.__closure__)
    twin.__qualname__ = name
    return twin


_update_parallel = njit(cache=_CACHE, error_model="numpy", parallel=True)(
    _twin(_update, "_update_parallel", _BLOCKS=16))
"""_update with its agents spread over the machine's cores: for large batches, where one step of the
swarm takes milliseconds (the agents share nothing within a step, so the numbers are the same)."""


def update_kernel(batch: int) -> Any:
    """The compiled update for a batch of ``batch`` agents."""
    return _update_parallel if batch >= PARALLEL_FROM else _update


CouplingTables = tuple[np.ndarray, np.ndarray, np.ndarray]
"""(coefficients (S,) float, start (N + 3,) int, built (N + 2,) bool): the tables of f for a swarm of N.
Table ``key`` is ``coefficients[start[key]:start[key + 1]]``, valid once ``built[key]``; key c <= N is
the default rule with c phases known, key N + 1 the mission's fixed coupling. A key with an empty
range is evaluated by the exact sum."""


def coupling_tables(n_total: int, coupling: np.ndarray | None) -> CouplingTables:
    """The (lazily filled) tables of f for a swarm of ``n_total`` with the fixed gains ``coupling``
    (n_total,) or the default rule (None). One per process and argument: the tables are pure functions
    of the gains, so sharing them between runs changes no number."""
    return _coupling_tables(n_total, None if coupling is None else np.asarray(coupling, dtype=float).tobytes())


@functools.lru_cache(maxsize=8)
def _coupling_tables(n_total: int, coupling: bytes | None) -> CouplingTables:
    sizes = np.zeros(n_total + 2, dtype=np.int64)
    if coupling is None:
        for c in range(TABLE_FROM, n_total + 1):
            sizes[c] = _pieces(c) * _TAB_NC
    else:
        nonzero = np.flatnonzero(np.frombuffer(coupling, dtype=float))
        degree = int(nonzero[-1]) + 1 if nonzero.size else 0
        if degree >= TABLE_FROM:
            sizes[n_total + 1] = _pieces(degree) * _TAB_NC
    start = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    # np.zeros: the pages of tables never built are never touched (8 MB in all at n = 256)
    return np.zeros(int(start[-1])), start, np.zeros(n_total + 2, dtype=np.bool_)


def update_constants(p: AgentParams) -> tuple[Any, ...]:
    """The arguments of the compiled update that stay the same from step to step (its last 46)."""
    col = p.collision
    return (
        p.period_s,
        p.phase_step_rad,
        p.nbr_used,
        p.nbr_weight,
        p.target_weight,
        float(p.message_max_age),
        p.dz2 if p.dz2 is not None else _EMPTY2,
        p.dz2 is not None,
        p.forgetting,
        p.gamma_max,
        p.outlier_gate or 0.0,
        p.outlier_gate is not None,
        p.std_range,
        p.accel_gain,
        p.std_target,
        p.std_delta,
        p.consensus_gain,
        p.adaptive_indirect,
        p.phase_weights,
        float(p.phase_max_age),
        p.coupling if p.coupling is not None else _EMPTY1,
        p.coupling is not None,
        p.radius_m,
        p.kp,
        p.kv,
        p.u_trac,
        p.range_gate or 0.0,
        p.range_gate is not None,
        col is not None,
        bool(col and col.priority),
        col.k1 if col else 0.0,
        col.k2 if col else 1.0,
        col.d_safe if col else 0.0,
        col.u_max if col else 0.0,
        p.max_accel,
        p.max_speed,
        p.velocity_lead_s,
        col.yield_distance * col.d_safe if col else 0.0,
        p.nbr_primary if p.nbr_primary is not None else _EMPTY_B2,
        p.nbr_through if p.nbr_through is not None else _EMPTY_B3,
        p.nbr_through is not None and p.nbr_primary is not None,
        p.consensus_gate or 0.0,
        p.consensus_gate is not None,
        p.formation_gate or 0.0,
        p.formation_gate is not None,
        coupling_tables(p.n_total, p.coupling),
    )


def update(p: AgentParams, s: AgentState, m: Measurements, inbox: AgentMessage) -> tuple[AgentState, Command]:
    """:func:`swarmctl.core.agent.update`, compiled."""
    has_prox = m.proximity is not None
    has_prev = s.proximity is not None
    out = update_kernel(p.batch)(
        float(s.k),
        inbox.data,
        s.rlse.p_hat,
        s.rlse.gamma,
        s.rlse.d_prev,
        s.rlse_stamp,
        s.history.data,
        s.x_bar,
        s.cov_bar,
        s.u_prev,
        m.target,
        m.target_valid,
        m.delta,
        m.ranges,
        s.ind_var,
        s.phase_theta,
        s.phase_stamp,
        s.theta,
        m.proximity if has_prox else _EMPTY3,
        s.proximity if has_prev else _EMPTY3,
        has_prox,
        has_prev,
        s.initialised,
        *update_constants(p),
    )
    (p_new, g_new, d_prev, x_hat, cov, ind_var, theta_next, pt, ps, accel, velocity, u_trac, p_cur, edge_step,
     hist) = out
    state = s.updated(rlse=RlseState(p_hat=p_new, gamma=g_new, d_prev=d_prev), x=x_hat, cov=cov, theta=theta_next,
                      phase_theta=pt, phase_stamp=ps, u_prev=accel, ind_var=ind_var, proximity=m.proximity,
                      history=OwnHistory(hist), rlse_stamp=edge_step, p_ij=p_cur)
    return state, Command(accel=accel, velocity=velocity, u_trac=u_trac)
