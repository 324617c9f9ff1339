"""The swarmctl MAVLink dialect (``swarm.xml``) and helpers to use it with pymavlink and MAVSDK.

Importing this package sets ``MAVLINK20=1`` in the environment, because pymavlink decides between its
MAVLink 1 and MAVLink 2 modules when it is imported, and ODOMETRY (331) and every swarmctl message
(59010+) exist only in MAVLink 2. Import ``swarmctl.mavlink`` before ``pymavlink``.
"""

import os

os.environ.setdefault("MAVLINK20", "1")

from swarmctl.mavlink.dialect import (  # noqa: E402  (the environment must be set first)
    DIALECT_NAME,
    MSG_ID_AGENT_PHASES,
    MSG_ID_AGENT_READY,
    MSG_ID_AGENT_STATE,
    MSG_ID_SWARM_STEP,
    MSG_ID_SWARM_STEP_ACK,
    MSG_ID_TARGET_DETECTION,
    MSG_ID_UWB_RANGE,
    MSG_ID_UWB_RANGE_SET,
    cache_dir,
    flattened_xml,
    load,
    mavlink_connection,
    xml_path,
)

__all__ = [
    "DIALECT_NAME",
    "MSG_ID_AGENT_PHASES",
    "MSG_ID_AGENT_READY",
    "MSG_ID_AGENT_STATE",
    "MSG_ID_SWARM_STEP",
    "MSG_ID_SWARM_STEP_ACK",
    "MSG_ID_TARGET_DETECTION",
    "MSG_ID_UWB_RANGE",
    "MSG_ID_UWB_RANGE_SET",
    "cache_dir",
    "flattened_xml",
    "load",
    "mavlink_connection",
    "xml_path",
]
