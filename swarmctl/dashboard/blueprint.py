"""The dashboard's layout: which entity goes in which view (a rerun blueprint), and the colours.

Entity tree (world frame: x north, y east, m; drawn as the paper's x-y plane):

- ``world/vehicles`` (points, labelled with the vehicle id), ``world/trails`` (the last seconds of
  each path), ``world/setpoints`` (arrows: the commanded acceleration, or velocity, from each vehicle),
  ``world/links`` (the estimation graph's edges), ``world/blocked`` (lines of sight of vehicles that
  cannot see the target), ``world/obstacles``;
- ``world/target/true`` (p_0) and ``world/target/estimates`` (each vehicle's p_i - p_hat_i0),
  ``world/formation/circle`` (radius rho around the swarm's mean estimate), ``world/formation/desired``
  (each vehicle's p_i^*);
- ``errors/<name>``: the paper's five errors and ``errors/min_separation``;
- ``vehicles/relative_localization`` (||p~_ij|| per edge), ``vehicles/control_effort`` (||u_i||),
  ``vehicles/saturation`` (||U_trac term|| / U_trac);
- ``status/events`` (a text log) and ``status/vehicles`` (a table, MAVLink runs).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..runtime.metrics import SERIES

APP_ID = "swarmctl"

PALETTE = np.array(
    [
        [230, 25, 75], [60, 180, 75], [0, 130, 200], [245, 130, 48], [145, 30, 180], [70, 240, 240],
        [240, 50, 230], [210, 245, 60], [250, 190, 212], [0, 128, 128], [220, 190, 255], [170, 110, 40],
    ],
    dtype=np.uint8,
)
"""Vehicle colours (Sasha Trubetskoy's distinct set), repeated for larger swarms."""

TARGET_COLOR = (255, 215, 0)
ESTIMATE_COLOR = (255, 0, 255)
CIRCLE_COLOR = (160, 160, 160)
BLOCKED_COLOR = (255, 60, 60)
LINK_COLOR = (90, 90, 110)
OBSTACLE_COLOR = (40, 140, 40)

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


def blueprint(extent_m: float, mavlink: bool) -> Any:
    """The default layout: the top view left; the errors, the per-vehicle series and the status right.

    ``extent_m`` is the half-width of the top view's initial bounds around the origin.
    """
    import rerun.blueprint as rrb

    top = rrb.Spatial2DView(
        origin="world",
        name="Swarm (top view, x north / y east, m)",
        visual_bounds=rrb.VisualBounds2D(x_range=[-extent_m, extent_m], y_range=[-extent_m, extent_m]),
    )
    paper = rrb.TimeSeriesView(
        origin="errors", contents=[f"errors/{s}" for s in SERIES], name="Paper errors (m, m/s)"
    )
    separation = rrb.TimeSeriesView(origin="errors", contents=["errors/min_separation"], name="Min separation (m)")
    per_vehicle = rrb.Tabs(
        rrb.TimeSeriesView(origin="vehicles/relative_localization", name="||p~_ij|| per edge (m)"),
        rrb.TimeSeriesView(origin="vehicles/control_effort", name="||u_i|| (m/s^2)"),
        rrb.TimeSeriesView(origin="vehicles/saturation", name="U_trac saturation (0..1)"),
    )
    status: list[Any] = [rrb.TextLogView(origin="status/events", name="Events")]
    if mavlink:
        status.append(rrb.TextDocumentView(origin="status/vehicles", name="Vehicles"))
    return rrb.Blueprint(
        rrb.Horizontal(
            top,
            rrb.Vertical(paper, separation, per_vehicle, rrb.Tabs(*status), row_shares=[3, 1, 2, 2]),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(state="collapsed"),
        collapse_panels=True,
    )
