"""The dashboard's layout: which entity goes in which view (a rerun blueprint), and the colours.

Entity tree (world frame: x north, y east, m). The entities hold world coordinates; ``world``
carries a mirror transform (y -> -y) because rerun's 2-D views point y down, and the paper's plots
(and ``figures/``) point it up:

- ``world/vehicles`` (points, labelled with the vehicle id), ``world/trails`` (the last seconds of
  each path), ``world/setpoints`` (arrows: the commanded acceleration, or velocity, from each vehicle),
  ``world/links`` (the estimation graph's edges), ``world/blocked`` (lines of sight of vehicles that
  cannot see the target), ``world/obstacles``;
- ``world/target/true`` (p_0) and ``world/target/estimates`` (each vehicle's p_i - p_hat_i0),
  ``world/formation/circle`` (radius rho around the swarm's mean estimate), ``world/formation/desired``
  (each vehicle's p_i^*);
- ``errors/<name>``: the paper's five errors and ``errors/min_separation``;
- ``vehicles/relative_localization`` (||p~_ij|| per edge), ``vehicles/control_effort`` (||u_i||),
  ``vehicles/saturation`` (||u_trac,i|| / U_trac of the tracking term before it is saturated: above 1
  the bound U_trac acts);
- ``status/events`` (a text log) and ``status/vehicles`` (a table, MAVLink runs).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..runtime.metrics import SERIES

APP_ID = "swarmctl"

PALETTE = np.array(
    [[31, 119, 180], [255, 127, 14], [214, 39, 40], [148, 103, 189], [140, 86, 75], [227, 119, 194],
     [188, 189, 34], [23, 190, 207]],
    dtype=np.uint8,
)
"""Vehicle colours (matplotlib's tab10 without its green, kept for occlusions as in the paper, and its
grey), repeated for larger swarms; the figures use the same."""

TARGET_COLOR = (255, 215, 0)
ESTIMATE_COLOR = (255, 0, 255)
CIRCLE_COLOR = (160, 160, 160)
SCALE_COLOR = (230, 230, 230)
"""The top view's scale bar and x, y arrows: near white on the viewer's dark background."""
BLOCKED_COLOR = (255, 60, 60)
LINK_COLOR = (90, 90, 110)
OBSTACLE_COLOR = (160, 160, 160)

ERROR_NAMES = {
    "tracking": "tracking |e_t| (m)",
    "relative_localization": "rel. localization max|p~_ij| (m)",
    "target_position": "target position max|p~_i0| (m)",
    "target_velocity": "target velocity max|v~_0| (m/s)",
    "formation": "formation max|e_pi| (m)",
    "min_separation": "min separation (m)",
}
ERROR_COLORS = {
    "tracking": (230, 25, 75), "relative_localization": (0, 130, 200), "target_position": (60, 180, 75),
    "target_velocity": (145, 30, 180), "formation": (245, 130, 48), "min_separation": (128, 128, 128),
}


def vehicle_colors(n: int) -> np.ndarray:
    """(n, 3) uint8 RGB, one per vehicle."""
    return PALETTE[np.arange(n) % len(PALETTE)]


def blueprint(mavlink: bool) -> Any:
    """The default layout: the top view left; the errors, the per-vehicle series and the status right.

    The top view fits itself to the swarm at the time cursor (fixed bounds would lose a target that
    drives away).
    """
    import rerun.blueprint as rrb

    legend = rrb.PlotLegend(corner=rrb.Corner2D.RightTop)
    top = rrb.Spatial2DView(origin="/", contents=["world/**"], name="Swarm (top view, x-y plane, m)")
    position = rrb.TimeSeriesView(
        origin="errors", contents=[f"errors/{s}" for s in SERIES if s != "target_velocity"],
        name="Paper errors (m)", plot_legend=legend,
    )
    velocity = rrb.TimeSeriesView(origin="errors", contents=["errors/target_velocity"],
                                  name="Target velocity error (m/s)", plot_legend=legend)
    separation = rrb.TimeSeriesView(origin="errors", contents=["errors/min_separation"], name="Min separation (m)",
                                    plot_legend=legend)
    per_vehicle = rrb.Tabs(
        rrb.TimeSeriesView(origin="vehicles/relative_localization", name="||p~_ij|| per edge (m)",
                           plot_legend=legend),
        rrb.TimeSeriesView(origin="vehicles/control_effort", name="||u_i|| (m/s^2)", plot_legend=legend),
        rrb.TimeSeriesView(origin="vehicles/saturation", name="||u_trac,i|| / U_trac (> 1: saturated)",
                           plot_legend=legend),
    )
    status: list[Any] = [rrb.TextLogView(origin="status/events", name="Events")]
    if mavlink:
        status.append(rrb.TextDocumentView(origin="status/vehicles", name="Vehicles"))
    return rrb.Blueprint(
        rrb.Horizontal(
            top,
            rrb.Vertical(position, rrb.Horizontal(velocity, separation), per_vehicle, rrb.Tabs(*status),
                         row_shares=[3, 2, 2, 2]),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(state="collapsed", timeline="sim_time"),  # seconds of mission time, not steps
        collapse_panels=True,
    )
