"""Missions for real firmware: ``missions/track.yaml`` with the vehicles' links, homes and the sensor bridge.

The homes of the SITL instances are the mission's ``initial_positions`` placed on the globe at the world
origin (x north, y east), so the firmware's truth lands in the mission's world frame.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml

from swarmctl.link.decode import EARTH_RADIUS_M

from .launch import ARDUCOPTER_HOME, PX4_HOME, Home

ROOT = Path(__file__).resolve().parents[2]


def homes(origin: Home, positions: Sequence[Sequence[float]]) -> list[Home]:
    """Each (north, east) m of ``positions`` as a geodetic home around ``origin`` (the inverse of the tangent
    plane that swarmctl's frames use)."""
    lat0, lon0, alt0 = origin
    per_deg = math.radians(1.0) * EARTH_RADIUS_M
    return [(lat0 + n / per_deg, lon0 + e / (per_deg * math.cos(math.radians(lat0))), alt0) for n, e in positions]


def track_doc(**changes: Any) -> dict[str, Any]:
    """``missions/track.yaml`` with ``changes`` merged in (a dict merges into the section of its name)."""
    doc: dict[str, Any] = yaml.safe_load((ROOT / "missions" / "track.yaml").read_text())
    for key, value in changes.items():
        if isinstance(value, dict) and isinstance(doc.get(key), dict):
            doc[key].update(value)
        else:
            doc[key] = value
    return doc


def px4_mission(path: Path, api_urls: Sequence[str], truth_base_port: int, duration: float,
                **changes: Any) -> tuple[Path, list[Home]]:
    """track.yaml flown by PX4 SIH instances (their API links ``api_urls``), the sensors from SIH's truth."""
    doc = track_doc(duration=duration, **changes)
    doc["vehicles"]["profile"] = str(ROOT / "vehicles" / "px4_sih.yaml")
    doc["vehicles"]["fleet"] = [{"id": i + 1, "url": u, "sysid": i + 1} for i, u in enumerate(api_urls)]
    doc["sensors"].update(source="px4_sih", origin={"lat": PX4_HOME[0], "lon": PX4_HOME[1], "alt": PX4_HOME[2]},
                          truth_base_port=truth_base_port)
    doc["controller"]["setpoint"] = None  # the profile's
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path, homes(PX4_HOME, doc["vehicles"]["initial_positions"])


def ardupilot_mission(path: Path, api_urls: Sequence[str], truth_urls: Sequence[str], duration: float,
                      **changes: Any) -> tuple[Path, list[Home]]:
    """track.yaml flown by ArduCopter SITL instances, the sensors from their SIM_STATE on ``truth_urls``."""
    doc = track_doc(duration=duration, **changes)
    doc["vehicles"]["profile"] = str(ROOT / "vehicles" / "ardupilot_copter.yaml")
    doc["vehicles"]["fleet"] = [{"id": i + 1, "url": u, "sysid": i + 1} for i, u in enumerate(api_urls)]
    doc["sensors"].update(source="ardupilot_sitl", truth_urls=list(truth_urls),
                          origin={"lat": ARDUCOPTER_HOME[0], "lon": ARDUCOPTER_HOME[1], "alt": ARDUCOPTER_HOME[2]})
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path, homes(ARDUCOPTER_HOME, doc["vehicles"]["initial_positions"])
