"""The live rerun dashboard of a run (see :mod:`.blueprint` for its entities and views)."""

from .recording import Dashboard, Scene
from .viewer import DashboardError, DashboardOptions, Viewers

__all__ = ["Dashboard", "DashboardError", "DashboardOptions", "Scene", "Viewers"]
