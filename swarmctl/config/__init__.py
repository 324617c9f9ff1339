"""Mission and vehicle files: strict YAML → frozen, validated models (the public contract)."""

from .loader import LoadedMission, load_mission, load_profile
from .mission import Mission
from .vehicle import VehicleProfile

__all__ = ["LoadedMission", "Mission", "VehicleProfile", "load_mission", "load_profile"]
