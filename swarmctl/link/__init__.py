"""Vehicle links: the :class:`~swarmctl.link.base.Link` protocol and its pymavlink implementation.

* :mod:`.url` - link URLs (``udpin:``, ``udpout:``, ``tcp:``, ``serial:``);
* :mod:`.transport` - byte transports (UDP, pymavlink's TCP and serial, memory);
* :mod:`.frames` - MAVLink 2 framing of datagrams from pymavlink's generated layouts;
* :mod:`.mavlink_link` - :class:`MavlinkLink`: codec, system-id filter, tlog (``open_link``,
  ``memory_link_pair``);
* :mod:`.setpoints`, :mod:`.commands` - pure encoders (message specs, nothing sent);
* :mod:`.decode` - pure decoders (messages -> records);
* :mod:`.telemetry` - one vehicle's state from its messages (the receive dispatch table).
"""

from .base import GROUND_COMPID, GROUND_SYSID, Link, LinkStats, MessageSpec, VehicleAddress
from .mavlink_link import MavlinkLink, memory_link_pair, open_link
from .telemetry import VehicleTelemetry
from .url import LinkUrl, parse_url

__all__ = [
    "GROUND_COMPID",
    "GROUND_SYSID",
    "Link",
    "LinkStats",
    "LinkUrl",
    "MavlinkLink",
    "MessageSpec",
    "VehicleAddress",
    "VehicleTelemetry",
    "memory_link_pair",
    "open_link",
    "parse_url",
]
