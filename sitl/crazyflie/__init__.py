"""The emulator's Crazyflie personality: simulated Crazyflies that the real cflib flies over UDP.

* :mod:`.crtp` - the CRTP wire format and table-of-contents encodings (pure);
* :mod:`.firmware` - one vehicle's services: link, platform, log, param, commanders, supervisor,
  the commander and emergency-stop watchdogs (pure, injected clock);
* :mod:`.server` - N vehicles on UDP ports ``19850 + i`` in the MAVLink emulator's point-mass
  physics, on the wall clock, with a local UDP feed of the swarm sensors in the project's dialect;
* :mod:`.cli` - ``python -m sitl.crazyflie --vehicles 4`` (or ``--mission FILE``).
"""

from sitl.crazyflie.firmware import Firmware
from sitl.crazyflie.server import BASE_PORT, FEED_OFFSET, CrazyflieSwarm, SwarmConfig

__all__ = ["BASE_PORT", "FEED_OFFSET", "CrazyflieSwarm", "Firmware", "SwarmConfig"]
