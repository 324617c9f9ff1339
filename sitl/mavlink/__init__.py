"""PX4-compatible multi-vehicle MAVLink 2 emulator, with an ArduCopter personality (see docs/sitl.md).

Typical use::

    from sitl.mavlink import Emulator, EmulatorConfig, ClockMode

    cfg = EmulatorConfig(spawn_world=[(0, 0), (0, 5)], clock=ClockMode.LOCKSTEP)
    with Emulator(cfg, sensors=my_provider) as emu:
        emu.advance(1.0)          # lockstep: time moves only here
"""

from sitl.mavlink.ardupilot import CopterMode
from sitl.mavlink.config import ClockMode, EmulatorConfig, PortLayout, VehicleProfile
from sitl.mavlink.emulator import STREAMS, Emulator, Stats, VehicleState
from sitl.mavlink.params import PARAM_DEFS
from sitl.mavlink.px4 import LandedState, Mode
from sitl.mavlink.sensing import ExactSensors, RangeMeasurement, SwarmSensorFrame, SwarmSensorProvider
from sitl.mavlink.serve import describe, serve

__all__ = [
    "PARAM_DEFS",
    "STREAMS",
    "ClockMode",
    "CopterMode",
    "Emulator",
    "EmulatorConfig",
    "ExactSensors",
    "LandedState",
    "Mode",
    "PortLayout",
    "RangeMeasurement",
    "Stats",
    "SwarmSensorFrame",
    "SwarmSensorProvider",
    "VehicleProfile",
    "VehicleState",
    "describe",
    "serve",
]
