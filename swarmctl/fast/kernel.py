"""The agent step as numba-compiled loops: the same equations as :mod:`swarmctl.core.agent` and its
stage modules, for speed when the batch is small. Every block names the core function it mirrors."""

from __future__ import annotations

import math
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


@njit(cache=_CACHE, error_model="numpy")
def _sat(ux, uy, bound):  # pragma: no cover - compiled
    norm = math.hypot(ux, uy)
    scale = bound / max(norm, bound)
    return ux * scale, uy * scale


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
):  # pragma: no cover - compiled
    b_n, d_n = used.shape
    n = phase_theta.shape[1]
    p_new = np.empty_like(p_hat)
    p_cur = np.empty_like(p_hat)
    g_new = np.empty_like(gamma)
    dprev_new = np.empty_like(d_prev)
    step_new = np.empty_like(edge_step)
    hb = hist.copy()
    h_n = hb.shape[1]
    slot_k = int(k % h_n)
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
    step = (complex(math.cos(dth), math.sin(dth)) - 1.0) / t
    for b in prange(b_n):
        # Scratch per agent (the agents may run on several threads). Masks are float 0/1 here: a dtype
        # argument inside a compiled function is unpickled on every call.
        qv = np.zeros(d_n)
        usable = np.zeros(d_n)
        fresh = np.zeros(d_n)
        dkf = np.zeros(d_n)
        age = np.zeros(d_n)
        qa = np.zeros((d_n, 2))
        prec = np.zeros(d_n)
        ta = np.zeros((d_n, 4))
        vj = np.zeros((d_n, 2))
        known = np.zeros(n)
        others = np.zeros(n)
        gains = np.zeros(n)
        pw, s_prev, s_cur, c2, acc = np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n)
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
        diff = np.zeros(4)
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
        k0 = np.empty(3)
        kk1 = np.empty(3)
        for i in range(3):
            ph0, ph1 = cov_bar[b, i, 0], t * cov_bar[b, i, 2]
            k0[i] = (ph0 * m11 - ph1 * m10) * (lam_q / det)
            kk1[i] = (ph1 * m00 - ph0 * m01) * (lam_d / det)
        c = np.empty((3, 3))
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
        # agent.update: merge the relayed phase tables; pattern.advance
        count = 0
        for j in range(n):
            best_s, best_t = -1.0, 0.0
            for d in range(d_n):
                sd = inbox[b, d, HEADER + n + j] if usable[d] > 0.5 else -1.0
                if sd > best_s:
                    best_s, best_t = sd, inbox[b, d, HEADER + j]
            own_s = phase_stamp[b, j]
            if best_s > own_s:
                pt_out[b, j] = best_t
            else:
                pt_out[b, j] = phase_theta[b, j]
            ps_out[b, j] = max(best_s, own_s)
            pa = k - ps_out[b, j]
            kn = ps_out[b, j] >= 0 and pa <= phase_max_age
            known[j] = 1.0 if kn else 0.0
            others[j] = pt_out[b, j] + pa * dth if kn else 0.0
            if kn:
                count += 1
        for h in range(n):
            if has_coupling:
                gains[h] = coupling[h]
            else:
                hh = h + 1
                gains[h] = 1.0 if hh < count else ((-1.0 if count > 2 else 0.0) if hh == count else 0.0)
        # sin(l x) by the recurrence sin((l+1)x) = 2 cos(x) sin(lx) - sin((l-1)x): one sin per pair.
        # Harmonics outside, phases inside: the inner loop has no carried dependency, so it runs in
        # SIMD lanes (4x faster at n = 256); each pair still sums its harmonics in the same order.
        m = 0
        for j in range(n):
            w = phase_w[b, j] * known[j]
            if w != 0.0:
                dth_j = theta[b] - others[j]
                pw[m] = w
                s_prev[m] = 0.0
                s_cur[m] = math.sin(dth_j)
                c2[m] = 2.0 * math.cos(dth_j)
                acc[m] = 0.0
                m += 1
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
            m_n = prox.shape[1]
            if priority:
                # controller.yield_to
                for mm in range(m_n):
                    rx, ry = prox[b, mm, 0], prox[b, mm, 1]
                    dist = math.hypot(rx, ry)
                    if not (math.isfinite(dist) and dist > 0.0):
                        continue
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
            # controller.collision_term
            c0, c1 = 0.0, 0.0
            for mm in range(m_n):
                rx, ry = prox[b, mm, 0], prox[b, mm, 1]
                dist = math.hypot(rx, ry)
                if math.isfinite(dist) and 0.0 < dist <= d_safe:
                    mag = k1 * math.exp(-(dist * dist) / k2)
                    c0 -= mag * rx / dist
                    c1 -= mag * ry / dist
            c0, c1 = _sat(c0, c1, u_safe)
            a0, a1 = a0 + c0, a1 + c1
        a0, a1 = _sat(a0, a1, max_accel)
        accel[b, 0], accel[b, 1] = a0, a1
        v0_, v1_ = _sat(x_hat[b, 4] + lead * a0, x_hat[b, 5] + lead * a1, max_speed)
        velocity[b, 0], velocity[b, 1] = v0_, v1_
    return (p_new, g_new, dprev_new, x_hat, cov, iv_out, theta_next, pt_out, ps_out, accel, velocity, u_tr,
            p_cur, step_new, hb)


_EMPTY2 = np.zeros((1, 1))
_EMPTY3 = np.zeros((1, 1, 2))
_EMPTY1 = np.zeros(1)
_EMPTY_B2 = np.zeros((1, 1), dtype=np.bool_)
_EMPTY_B3 = np.zeros((1, 1, 1), dtype=np.bool_)


_update_parallel = njit(cache=_CACHE, error_model="numpy", parallel=True)(_update.py_func)
"""_update with its agents spread over the machine's cores: for large batches, where one step of the
swarm takes milliseconds (the agents share nothing within a step, so the numbers are the same)."""
PARALLEL_FROM = 48
"""Batches of at least this many agents take :data:`_update_parallel`."""


def update_kernel(batch: int) -> Any:
    """The compiled update for a batch of ``batch`` agents."""
    return _update_parallel if batch >= PARALLEL_FROM else _update


def update_constants(p: AgentParams) -> tuple[Any, ...]:
    """The arguments of the compiled update that stay the same from step to step (its last 45)."""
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
