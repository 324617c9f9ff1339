"""Vehicle profiles (``vehicles/*.yaml``): the limits the controller and the world respect."""

from __future__ import annotations

from typing import Literal

from .types import Pos, Section, Str


class VehicleProfile(Section):
    """One airframe's limits and preferences.

    ``max_speed`` (m/s) and ``max_accel`` (m/s^2) are horizontal; ``velocity_time_constant`` (s) is
    the first-order time constant of the autopilot's velocity loop; ``setpoint`` the preferred
    setpoint kind; ``altitude`` (m) the default flight altitude.
    """

    name: Str
    autopilot: Literal["px4", "ardupilot", "crazyflie"]
    max_speed: Pos
    max_accel: Pos
    velocity_time_constant: Pos
    setpoint: Literal["acceleration", "velocity"]
    altitude: Pos
    description: Str | None = None
