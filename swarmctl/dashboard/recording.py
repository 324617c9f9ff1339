"""The live dashboard: the recorded steps of a run, sent to rerun in columns.

Each call of :meth:`Dashboard.steps` hands over the steps recorded since the last call and sends
each kind of data once for the whole swarm and every one of those steps (``send_columns``): one
call per entity, never one per vehicle. A headless run calls it a few times a second with hundreds of
steps; a real-time flight every step with one.

Timelines: ``step`` (the control step k), ``sim_time`` (k T, s) and, for real-time flights,
``wall`` (Unix time).
"""

from __future__ import annotations

import math
import sys
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..runtime.metrics import SERIES
from .blueprint import (
    APP_ID,
    BLOCKED_COLOR,
    CIRCLE_COLOR,
    ERROR_COLORS,
    ERROR_NAMES,
    ESTIMATE_COLOR,
    LINK_COLOR,
    OBSTACLE_COLOR,
    SCALE_COLOR,
    TARGET_COLOR,
    blueprint,
    vehicle_colors,
)
from .viewer import DashboardOptions, open_sinks

FloatArray = NDArray[np.float64]

TRAIL_S = 8.0
"""Length of each vehicle's trail, s."""
TRAIL_EVERY = 5
"""Trails are re-sent every this many steps (they are the bulk of the recording)."""
TRAIL_STRIDE = 4
"""Steps between two trail points."""
CIRCLE = np.stack([np.cos(np.linspace(0, 2 * np.pi, 65)), np.sin(np.linspace(0, 2 * np.pi, 65))], axis=1)


def scale_length(radius_m: float) -> float:
    """The top view's scale bar, m: the largest 1, 2 or 5 times a power of ten that is at most rho."""
    power = 10.0 ** np.floor(np.log10(radius_m))
    return float(max(f * power for f in (1.0, 2.0, 5.0) if f * power <= radius_m + 1e-12))

_LEVELS = {"info": "INFO", "warning": "WARN", "error": "ERROR"}


@dataclass(frozen=True)
class Scene:
    """What the dashboard draws that does not change during a run.

    ``nbr`` (n, d) neighbour indices with ``used`` (n, d) (the estimation graph), ``radius_m`` rho,
    ``u_max`` U_trac (m/s^2), ``obstacles`` ((x, y), r) in m, ``setpoint`` "acceleration" or "velocity".
    """

    n: int
    period_s: float
    nbr: NDArray[np.int64]
    used: NDArray[np.bool_]
    radius_m: float
    u_max: float
    obstacles: tuple[tuple[tuple[float, float], float], ...]
    setpoint: str
    mavlink: bool

    @staticmethod
    def of(loaded: Any, nbr: NDArray[np.int64], used: NDArray[np.bool_], mavlink: bool) -> Scene:
        """From a LoadedMission and the agents' neighbour table."""
        m = loaded.mission
        return Scene(
            n=m.vehicles.count,
            period_s=m.period,
            nbr=nbr,
            used=used,
            radius_m=m.formation.radius,
            u_max=m.controller.u_max,
            obstacles=tuple(((float(o.center[0]), float(o.center[1])), float(o.radius)) for o in m.world.obstacles),
            setpoint=m.controller.setpoint or loaded.profile.setpoint,
            mavlink=mavlink,
        )

    def edges(self) -> NDArray[np.int64]:
        """(E, 2) vehicle index pairs of the estimation graph, each undirected edge once."""
        pairs = {(min(i, int(j)), max(i, int(j))) for i in range(self.n) for j, u in
                 zip(self.nbr[i], self.used[i], strict=True) if u and int(j) != i}
        return np.array(sorted(pairs), dtype=np.int64).reshape(-1, 2)

    def edge_names(self) -> list[str]:
        """Names of the directed edges i -> j in the order of the used (i, d) slots (ids from 1)."""
        return [f"{i + 1}->{int(self.nbr[i, d]) + 1}" for i in range(self.n) for d in range(self.nbr.shape[1])
                if self.used[i, d]]


class Dashboard:
    """A rerun recording of one run (see the module docstring); :meth:`close` finishes every sink.

    Parameters
    ----------
    scene
        The run's fixed geometry.
    options
        Where the recording goes (file, native viewer, web viewer, an existing viewer).
    rrd_path
        The run directory's ``dashboard.rrd`` (None: not recorded to a file).
    """

    def __init__(self, scene: Scene, options: DashboardOptions, rrd_path: Path | None) -> None:
        import rerun as rr

        self._rr = rr
        self.scene = scene
        self.live = bool(options.urls)
        self.rec = rr.RecordingStream(APP_ID, recording_id=uuid.uuid4())
        self.rec.set_sinks(*open_sinks(options, rrd_path), default_blueprint=blueprint(scene.mavlink))
        trail_steps = max(1, int(round(TRAIL_S / scene.period_s)))
        self._history = np.full((trail_steps, scene.n, 2), np.nan)
        """The last positions (ring, oldest first after np.roll), for the trails."""
        self._edges = scene.edges()
        self._slots = np.flatnonzero(scene.used.reshape(-1))
        self.steps_sent = 0
        self._sent_series: set[str] = set()
        self._log_static()

    # ------------------------------------------------------------------ setup

    def _log_static(self) -> None:
        rr, rec, s = self._rr, self.rec, self.scene
        colors = vehicle_colors(s.n)
        labels = [str(i + 1) for i in range(s.n)]
        rec.log("world", rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)  # y up, as in the paper
        rec.log("world/vehicles", rr.Points2D.from_fields(colors=colors, radii=0.45, labels=labels,
                                                          show_labels=True), static=True)
        rec.log("world/trails", rr.LineStrips2D.from_fields(colors=colors, radii=0.06), static=True)
        rec.log("world/setpoints", rr.Arrows2D.from_fields(colors=colors, radii=0.05), static=True)
        rec.log("world/target/true", rr.Points2D.from_fields(colors=[TARGET_COLOR], radii=0.6, labels=["target"],
                                                             show_labels=True), static=True)
        rec.log("world/target/estimates", rr.Points2D.from_fields(colors=[ESTIMATE_COLOR], radii=0.2), static=True)
        rec.log("world/formation/circle", rr.LineStrips2D.from_fields(colors=[CIRCLE_COLOR], radii=0.04),
                static=True)
        rec.log("world/formation/desired", rr.Points2D.from_fields(colors=colors, radii=0.15), static=True)
        length = scale_length(s.radius_m)
        rec.log("world/scale", rr.LineStrips2D.from_fields(colors=[SCALE_COLOR], radii=0.03 * length,
                                                           labels=[f"{length:g} m"], show_labels=True), static=True)
        rec.log("world/axes", rr.Arrows2D.from_fields(colors=[SCALE_COLOR], radii=0.02 * length,
                                                      labels=["x", "y"], show_labels=True), static=True)
        rec.log("world/links", rr.LineStrips2D.from_fields(colors=[LINK_COLOR], radii=0.025), static=True)
        rec.log("world/blocked", rr.LineStrips2D.from_fields(colors=[BLOCKED_COLOR], radii=0.05), static=True)
        if s.obstacles:
            rec.log("world/obstacles", rr.LineStrips2D([np.array(c) + r * CIRCLE for c, r in s.obstacles],
                                                       colors=[OBSTACLE_COLOR], radii=0.08), static=True)
        for name in (*SERIES, "min_separation"):
            rec.log(f"errors/{name}", rr.SeriesLines(names=ERROR_NAMES[name], colors=[ERROR_COLORS[name]],
                                                     widths=2), static=True)
        edge_names = s.edge_names()
        if edge_names:
            rec.log("vehicles/relative_localization", rr.SeriesLines(names=edge_names), static=True)
        rec.log("vehicles/control_effort", rr.SeriesLines(names=labels, colors=colors), static=True)
        rec.log("vehicles/saturation", rr.SeriesLines(names=labels, colors=colors), static=True)

    # ------------------------------------------------------------------ per step

    def _emit(self, path: str, kind: Any, index: list[Any] | None, lengths: list[int], **fields: Any) -> None:
        """Send one entity's data for the steps of ``index`` (``lengths``: instances per step) in
        columns; with ``index`` None, for the single current step as one log call (in a real-time
        flight a call per step: send_columns has the larger fixed cost, and its one-row chunks would
        bloat the file)."""
        if index is None:
            self.rec.log(path, kind(**fields))
        else:
            self.rec.send_columns(path, indexes=index, columns=kind.columns(**fields).partition(lengths))

    def _index(self, k: NDArray[np.int64], wall: FloatArray | None) -> list[Any] | None:
        """The time columns of steps ``k``; for one step, sets the stream's time and returns None."""
        rr, period = self._rr, self.scene.period_s
        if k.size == 1:
            self.rec.set_time("step", sequence=int(k[0]))
            self.rec.set_time("sim_time", duration=float(k[0]) * period)
            if wall is not None:
                self.rec.set_time("wall", timestamp=float(wall[0]))
            return None
        index = [rr.TimeColumn("step", sequence=k), rr.TimeColumn("sim_time", duration=k * period)]
        if wall is not None:
            index.append(rr.TimeColumn("wall", timestamp=np.asarray(wall, dtype=float)))
        return index

    def steps(self, a: dict[str, FloatArray], series: dict[str, FloatArray], k0: int,
              wall: FloatArray | None = None) -> None:
        """Send recorded steps k0 .. k0 + T - 1: ``a`` the recorder's arrays and ``series`` the error
        series cut to those steps, ``wall`` their Unix times (s) for real-time flights."""
        for _ in self.step_parts(a, series, k0, wall):
            pass

    def step_parts(self, a: dict[str, FloatArray], series: dict[str, FloatArray], k0: int,
                   wall: FloatArray | None = None) -> Iterator[None]:
        """:meth:`steps` one entity at a time: it pauses (yields) after each send, so that a loop can
        spread the work over the idle time of several ticks; the steps are sent when it is exhausted."""
        rr, s, emit = self._rr, self.scene, self._emit
        count, n = a["theta"].shape
        if count == 0:
            return
        k = np.arange(k0, k0 + count)
        index = self._index(k, wall)
        p = a["p"]
        est = p - a["x_hat"][..., 0:2]  # each vehicle's estimate of the target, world frame
        per_n = [n] * count

        def points(path: str, xy: FloatArray) -> None:
            emit(path, rr.Points2D, index, [xy.size // (2 * count)] * count, positions=xy.reshape(-1, 2))

        def strips(path: str, lines: FloatArray, lengths: list[int]) -> None:
            # lines (strips, points, 2), every strip of every step in step order: one 3-D array takes
            # rerun's numpy fast path (a list of arrays is converted strip by strip)
            emit(path, rr.LineStrips2D, index, lengths, strips=np.ascontiguousarray(lines, dtype=np.float64))

        def scalars(path: str, values: FloatArray) -> None:
            table = values.reshape(count, -1)  # (T, series)
            emit(path, rr.Scalars, index, [table.shape[1]] * count, scalars=table.reshape(-1))

        points("world/vehicles", p)
        yield
        points("world/target/estimates", est)
        yield
        if np.isfinite(a["p0"]).any():
            points("world/target/true", a["p0"])
            yield
        centre = est.mean(axis=1)  # (T, 2): the swarm's mean estimate of the target
        strips("world/formation/circle", centre[:, None, :] + s.radius_m * CIRCLE[None], [1] * count)
        yield
        # A scale bar under the circle, and the x and y directions from its left end: the view has no axes.
        length = scale_length(s.radius_m)
        left = centre + np.array([-0.5 * length, -1.4 * s.radius_m])
        strips("world/scale", np.stack([left, left + [length, 0.0]], axis=1), [1] * count)
        axes = np.array([[0.5 * length, 0.0], [0.0, 0.5 * length]])
        emit("world/axes", rr.Arrows2D, index, [2] * count, origins=np.repeat(left, 2, axis=0),
             vectors=np.tile(axes, (count, 1)))
        yield
        points("world/formation/desired", est + s.radius_m * np.stack([np.cos(a["theta"]), np.sin(a["theta"])], -1))
        yield
        vec = a["accel"] if s.setpoint == "acceleration" else a["vel_sp"]
        emit("world/setpoints", rr.Arrows2D, index, per_n, origins=p.reshape(-1, 2), vectors=vec.reshape(-1, 2))
        yield
        if len(self._edges):
            e = self._edges
            strips("world/links", np.stack([p[:, e[:, 0]], p[:, e[:, 1]]], axis=2).reshape(-1, 2, 2),
                   [len(e)] * count)
            yield
        self._blocked(a, strips)
        yield
        self._trails(p, k, wall)
        yield
        for name in (*SERIES, "min_separation"):
            if name in series and np.isfinite(series[name]).any():  # a flight knows the truth only at its end
                scalars(f"errors/{name}", series[name])
                self._sent_series.add(name)
                yield
        if self._slots.size:
            true_pij = p[:, :, None, :] - p[:, s.nbr, :]
            rel = np.linalg.norm(a["p_hat"] - true_pij, axis=-1).reshape(count, -1)[:, self._slots]
            if np.isfinite(rel).any():
                scalars("vehicles/relative_localization", rel)
                yield
        scalars("vehicles/control_effort", np.linalg.norm(a["accel"], axis=-1))
        yield
        scalars("vehicles/saturation", np.linalg.norm(a["u_trac"], axis=-1) / s.u_max)
        self.steps_sent = k0 + count

    def _blocked(self, a: dict[str, FloatArray], strips: Any) -> None:
        """Lines from each vehicle that cannot see the target to the target (the truth when known)."""
        hidden = a["visible"] < 0.5
        target = a["p0"] if np.isfinite(a["p0"]).all() else (a["p"] - a["x_hat"][..., 0:2]).mean(axis=1)
        ks, iv = np.nonzero(hidden)
        lines = np.stack([a["p"][ks, iv], target[ks]], axis=1)
        strips("world/blocked", lines, hidden.sum(axis=1).tolist())

    def _trails(self, p: FloatArray, k: NDArray[np.int64], wall: FloatArray | None) -> None:
        """Every TRAIL_EVERY steps, each vehicle's path over the last TRAIL_S seconds."""
        hist = self._history
        length = hist.shape[0]
        full = np.concatenate([hist, p], axis=0)  # oldest first; NaN before the first step
        self._history = full[-length:]
        pick = np.flatnonzero(k % TRAIL_EVERY == 0)
        if pick.size == 0:
            return
        n = p.shape[1]
        # rows of full ending at each picked step, TRAIL_STRIDE apart: (picked, points) indices
        rows = length + pick[:, None] - np.arange(0, length, TRAIL_STRIDE)[::-1][None, :]
        win = full[rows]  # (picked, points, n, 2)
        # Before a trail is full its first points are NaN: repeat its oldest known point instead.
        known = np.isfinite(win[..., 0])
        first = np.argmax(known, axis=1)  # (picked, n)
        oldest = np.take_along_axis(win, first[:, None, :, None], axis=1)
        win = np.where(known[..., None], win, oldest)
        lines = np.ascontiguousarray(win.transpose(0, 2, 1, 3).reshape(-1, win.shape[1], 2))
        index = self._index(k[pick], None if wall is None else wall[pick])
        self._emit("world/trails", self._rr.LineStrips2D, index, [n] * pick.size, strips=lines)

    def truth(self, a: dict[str, FloatArray], series: dict[str, FloatArray]) -> None:
        """After a flight whose ground truth arrived at the end: the true target, the true positions
        and the error series that could not be sent live, for every step (``a``, ``series`` whole)."""
        rr, rec = self._rr, self.rec
        count, n = a["theta"].shape
        if count == 0:
            return
        k = np.arange(count)
        index = [rr.TimeColumn("step", sequence=k), rr.TimeColumn("sim_time", duration=k * self.scene.period_s)]
        rec.send_columns("world/vehicles", indexes=index, columns=rr.Points2D.columns(
            positions=a["p"].reshape(-1, 2)).partition([n] * count))
        if np.isfinite(a["p0"]).any():
            rec.send_columns("world/target/true", indexes=index, columns=rr.Points2D.columns(
                positions=a["p0"]).partition([1] * count))
        for name in (*SERIES, "min_separation"):
            if name not in self._sent_series and np.isfinite(series[name]).any():
                rec.send_columns(f"errors/{name}", indexes=index, columns=rr.Scalars.columns(scalars=series[name]))

    # ------------------------------------------------------------------ text

    def event(self, ev: dict[str, Any]) -> None:
        """One line of the event log, at the event's step (events of a flight's other phases: at the
        latest step sent)."""
        rr, rec = self._rr, self.rec
        step = int(ev.get("step", max(0, self.steps_sent - 1)))
        rec.set_time("step", sequence=step)
        rec.set_time("sim_time", duration=step * self.scene.period_s)
        who = f"vehicle {ev['vehicle']}: " if "vehicle" in ev else ""
        skip = ("t", "wall", "wall_s", "kind", "event", "vehicle", "step", "mission_t")
        extra = " ".join(f"{k}={v}" for k, v in ev.items() if k not in skip)
        t = ev.get("t")
        when = f"[t={float(t):.1f} s] " if isinstance(t, int | float) and math.isfinite(t) else ""
        text = f"{when}{who}{ev.get('event', '?')}" + (f" ({extra})" if extra else "")
        rec.log("status/events", rr.TextLog(text, level=_LEVELS.get(str(ev.get("kind")), "INFO")))

    def status(self, markdown: str, step: int) -> None:
        """Replace the vehicle status table (markdown) from step ``step`` on."""
        rr, rec = self._rr, self.rec
        rec.set_time("step", sequence=int(step))
        rec.set_time("sim_time", duration=step * self.scene.period_s)
        rec.log("status/vehicles", rr.TextDocument(markdown, media_type="text/markdown"))

    def close(self) -> None:
        """Finish the file (its footer) and hand the rest to live viewers without waiting long for them."""
        if self.live:
            try:
                self.rec.flush(timeout_sec=2.0)  # with nobody listening, flush would block for its full timeout
            except RuntimeError as exc:  # a viewer that never answered: the run and its file are not lost
                print(f"swarmctl: warning: the live dashboard got nothing: {exc}", file=sys.stderr)
        self.rec.disconnect()
