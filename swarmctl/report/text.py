"""Plain-text renderings of a mission check and of a run's metrics for the terminal."""

from __future__ import annotations

from typing import Any

import numpy as np

from sitl.target import max_speed

from ..config.loader import LoadedMission
from ..core import graph, pattern
from ..runtime.metrics import SERIES
from ..runtime.params import agent_params

LABELS = {
    "tracking": "tracking |e_t| (m)",
    "relative_localization": "relative localization max|p~_ij| (m)",
    "target_position": "target position max|p~_i0| (m)",
    "target_velocity": "target velocity max|v~_0| (m/s)",
    "formation": "formation max|e_pi| (m)",
}


def _fmt(x: float | None, unit: str = "") -> str:
    return "never" if x is None else f"{x:.4g}{unit}"


def check_lines(lm: LoadedMission) -> list[str]:
    """The derived quantities of a valid mission, one fact per line."""
    m, prof = lm.mission, lm.profile
    n, t = m.vehicles.count, m.period
    adj = m.adjacency()
    eig = graph.eigenvalues_f(adj, m.target_weights())
    c = m.controller
    chk = graph.theorem2(c.kp, c.kv, t, c.u_max, eig)
    vc = pattern.circling_speed(m.formation.radius, m.formation.phase_step, t)
    v0 = max_speed(m.target, t, m.steps)
    need = v0 + vc
    gains = np.array(m.formation.coupling) if m.formation.coupling else pattern.default_coupling(n)
    kind = c.setpoint or prof.setpoint
    params = agent_params(m, prof)
    lead = ""
    if kind == "velocity":
        lead = (f"; velocity setpoint = v_hat + {params.velocity_lead_s:.4g} s x u ("
                + (f"compensating the profile's tau = {prof.velocity_time_constant:g} s"
                   if c.velocity_compensation else "the paper's T; the vehicle realises "
                   f"{params.accel_gain:.3g} of u") + ")")
    lines = [
        f"{lm.path}: valid ({m.name}: {n} x {prof.name} [{lm.profile_path}], {m.duration:g} s at T = {t:g} s, "
        f"seed {m.seed})",
        f"graph: {m.topology.kind}, a_ij = {m.topology.weight:.4g}, a_i0 = {m.topology.target_weight:.4g}, "
        f"connected, {'undirected' if graph.is_symmetric(adj) else 'directed'}, "
        f"{'circulant' if graph.is_circulant(adj) else 'not circulant'}",
        "eigenvalues of L_f (with the target links): " + " ".join(f"{x:.4g}" for x in eig),
        f"Theorem 2: k_p T = {chk.kv_low:.4g} < k_v < 4/(lambda_n T U_trac) = {chk.kv_high:.4g}; "
        f"k_v = {c.kv:g}: {'satisfied' if chk.ok else 'VIOLATED'}",
        f"  exact bound from the same Routh conditions: k_v < 2/(lambda_n T) + k_p T/2 = {chk.kv_exact_high:.4g}",
        f"  spectral radius of the unsaturated error dynamics: {chk.spectral_radius:.5f}"
        + (
            f" (time constant {t / max(1e-12, 1 - chk.spectral_radius):.3g} s)"
            if chk.spectral_radius < 1
            else " (unstable)"
        ),
        f"circling speed v_c = 2 rho sin(dtheta/2) / T = {vc:.4g} m/s "
        f"({'counter-clockwise' if m.formation.phase_step > 0 else 'clockwise'})",
        f"needed speed v_max0 + v_c = {v0:.4g} + {vc:.4g} = {need:.4g} m/s; profile max_speed {prof.max_speed:g} m/s: "
        + ("OK" if need < prof.max_speed else "NOT ENOUGH"),
        f"phase graph: {m.formation.phase_graph}; coupling K = [{', '.join(f'{k:g}' for k in gains)}]"
        + (" (paper's rule)" if m.formation.coupling is None else ""),
        f"setpoint: {kind}; U_trac = {c.u_max:g} m/s^2" + lead,
        "collision term: "
        + (
            "off"
            if c.collision is None
            else f"k1 = {c.collision.k1:g}, k2 = {c.collision.k2:g}, d_safe = {c.collision.d_safe:g} m, "
            f"U_safe = {c.collision.u_max:g} m/s^2; priority yield "
            + (f"inside {c.collision.yield_distance * c.collision.d_safe:.3g} m" if c.collision.priority else "off")
        ),
    ]
    sf = m.safety
    lines.append(
        f"safety: lost after {sf.heartbeat_timeout:g} s without a heartbeat, rejoin "
        + ("on" if sf.rejoin else "off") + ", unsafe below "
        + (f"{lm.separation_limit():.3g} m" if lm.separation_limit() > 0 else "off (min_separation 0)")
        + ("" if sf.min_separation is not None else " (twice the airframe span)") + ", emergency stop "
        + (f"below {sf.hard_separation:g} m" if sf.hard_separation is not None else "off")
        + ", graph re-wiring " + ("on" if m.topology.rewire else "off")
    )
    fs = prof.failsafe
    from ..link.autopilot import for_vehicle  # the profile's autopilot names its own parameters

    params = {} if fs is None else for_vehicle(prof).failsafe_params(fs)
    lines.append(
        "vehicle failsafes (set before arming): "
        + ("left as they are" if fs is None else ", ".join(f"{k} {v:g}" for k, v in params.items()))
    )
    if m.geofence is not None:
        g = m.geofence
        parts = []
        if g.circle is not None:
            parts.append(f"circle r = {g.circle.radius:g} m at [{g.circle.center[0]:g}, {g.circle.center[1]:g}]")
        if g.polygon is not None:
            parts.append(f"polygon of {len(g.polygon)} vertices")
        if g.min_altitude is not None or g.max_altitude is not None:
            top = "inf" if g.max_altitude is None else f"{g.max_altitude:g}"
            parts.append(f"altitude {g.min_altitude or 0:g}..{top} m")
        lines.append("geofence (enforced by the built-in emulator): " + ", ".join(parts))
    lines.extend(fleet_lines(lm))
    if m.faults:
        lines.append("faults: " + ", ".join(f.kind for f in m.faults) + " (docs/safety.md)")
    if m.security.has_key:
        lines.append("signing: " + ("required" if m.security.require_signing else "on (unsigned packets accepted)"))
    warnings = [f"warning: {key}: {msg}" for key, msg in lm.warnings]
    if need >= prof.max_speed:
        warnings.append(
            f"warning: formation: the vehicles need {need:.3g} m/s but {prof.name} flies at most "
            f"{prof.max_speed:g} m/s (the paper assumes v_max_i > v_max0 + v_c)"
        )
    return lines + warnings


def fleet_lines(lm: LoadedMission) -> list[str]:
    """Every vehicle's effective settings (its ``vehicles.fleet`` entry over the mission over its profile)."""
    out = ["vehicles (fleet entry > mission > profile):"]
    for v in lm.fleet:
        s = v.summary()
        out.append(
            f"  {s['id']:>3}: {s['profile']} ({s['autopilot']}, {s['setpoint']} setpoints, {s['max_speed']:g} m/s, "
            f"{s['max_accel']:g} m/s^2), link {s['link']}, {s['url']}, sysid {s['sysid']}, "
            f"altitude {s['altitude_m']:g} m, mesh {s['mesh']}, sensors {s['feed']}"
        )
    return out


def _closest(m: dict[str, Any]) -> str:
    """The closest approach of metrics.json: distance, and when and between whom where known."""
    text = f"{m['min_separation_m']:.3f} m"
    if m.get("min_separation_t_s") is not None and m.get("min_separation_vehicles"):
        a, b = m["min_separation_vehicles"]
        text += f" at t = {m['min_separation_t_s']:.1f} s (vehicles {a} and {b})"
    return text


def noise_line(noise: dict[str, Any]) -> str:
    """One line of which noise models a run applied, and who applied them (metrics.json's ``noise``)."""
    figures = {"odometry": ("std_m", "m per step"), "process": ("q", "(m/s^2)^2"), "range": ("std_m", "m"),
               "camera": ("std_m", "m")}
    by: dict[str, list[str]] = {}
    own = []
    for name, (key, unit) in figures.items():
        entry = noise.get(name) or {}
        if entry.get(key) is None:
            own.append(name)
        else:
            by.setdefault(entry.get("applied_by", "?"), []).append(f"{name} {entry[key]:g} {unit}")
    parts = [f"{', '.join(items)} (by the {who})" for who, items in by.items()]
    if own:
        parts.append(f"{' and '.join(own)} noise: the autopilot's own, not the mission's")
    return "noise: " + "; ".join(parts)


def metrics_lines(metrics: dict[str, Any]) -> list[str]:
    """A one-screen summary of metrics.json."""
    m = metrics
    lines = [
        f"{m['mission']}: {m['vehicles']} vehicles, {m['duration_s']:g} s simulated in {m['wall_s']:.3g} s "
        f"({m['realtime_factor']:.4g}x real time), {m['transport']}, seed {m['seed']}",
        f"{'':40s}{'final':>10s}{'tail mean':>11s}{'tail max':>10s}{'settle':>10s}",
    ]
    for name in SERIES:
        e = m["errors"][name]
        lines.append(
            f"{LABELS[name]:40s}{e['final']:10.4f}{e['tail_mean']:11.4f}{e['tail_max']:10.4f}"
            f"{_fmt(e['settle_s'], ' s'):>10s}"
        )
    lines.append(
        f"min separation {_closest(m)} (tail {m['tail_min_separation_m']:.3f} m), "
        f"phase spread error {m['phase_spread_error_rad']:.2e} rad, occluded steps {m['occluded_steps']}"
    )
    if m.get("noise"):
        lines.append(noise_line(m["noise"]))
    if m.get("unsafe_passes"):
        lines.append(f"error: unsafe: {m['unsafe_passes']} pass(es) closer than safety.min_separation "
                     f"{m['min_separation_limit_m']:g} m, the closest {_closest(m)}; see events.jsonl")
    groups = m.get("phase_groups")
    if groups is not None and groups < m["vehicles"]:
        lines.append(f"warning: the phases ended in {groups} groups for {m['vehicles']} vehicles: vehicles share a "
                     "desired point (the oscillator's clusters; formation.phase_graph, docs/algorithm.md)")
    if m.get("desired_separation_warnings"):
        lines.append(
            f"warning: desired positions came closer than the safe distance "
            f"{m['desired_separation_warnings']} time(s); see events.jsonl"
        )
    return lines


def fly_lines(metrics: dict[str, Any]) -> list[str]:
    """The one-screen summary of ``swarmctl fly``: the run's metrics (when the world's truth is known)
    and how the flight went."""
    m = metrics
    f = m["flight"]
    if m.get("errors") is not None:
        lines = metrics_lines(m)
    else:
        lines = [f"{m['mission']}: {m['vehicles']} vehicles, {m['duration_s']:g} s of formation, "
                 f"{m['transport']}, seed {m['seed']} (no ground truth: errors need the world's positions)"]
        if m.get("noise"):
            lines.append(noise_line(m["noise"]))
    status = "completed" if f["completed"] else ("interrupted" if f["interrupted"] else "FAILED")
    lines.append(f"flight {status} ({f['phase']}): {f['sim_s']:.1f} s flown in {f['wall_s']:.3g} s wall"
                 + (f" ({f['realtime_factor']:.3g}x)" if f.get("realtime_factor") else "")
                 + f", {m['mavlink']['packets_in'] + m['mavlink']['packets_out']} MAVLink packets")
    loop = m.get("loop", {}).get("formation")
    if loop:
        lines.append(f"real-time loop: {loop['ticks']} ticks, latest start {loop['max_late_s'] * 1e3:.1f} ms "
                     f"late (p99 {loop['p99_late_s'] * 1e3:.1f} ms), {loop['later_than_period']} later "
                     "than T")
    if f["error"] and not f["interrupted"]:
        lines.append(f"error: {f['error']}")
    return lines
