"""CRTP, the Crazyflie's packet protocol, as the Crazyflie personality speaks it over UDP.

One UDP datagram carries one CRTP packet (cflib's ``udpdriver``): byte 0 is the header
``port << 4 | 0b1100 | channel`` (bits 2-3 are always set, for the bootloader), bytes 1..30 the
payload. Nothing here does I/O; the constants are the port, channel and command numbers cflib
0.1.34 uses (``cflib/crazyflie/*.py``), and the table-of-contents (TOC) encodings its
``TocFetcher``, ``LogTocElement`` and ``ParamTocElement`` decode.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

MAX_PAYLOAD = 30
"""Bytes of payload in one CRTP packet (CRTP_MAX_DATA_SIZE)."""

PORT_CONSOLE = 0x0
PORT_PARAM = 0x2
PORT_COMMANDER = 0x3
PORT_MEM = 0x4
PORT_LOG = 0x5
PORT_LOCALIZATION = 0x6
PORT_COMMANDER_GENERIC = 0x7
PORT_SETPOINT_HL = 0x8
PORT_SUPERVISOR = 0x9
PORT_PLATFORM = 0xD
PORT_LINK = 0xF

NULL_PACKET = b"\xff"
"""Port 15, channel 3, no payload: what a radio sends to poll, and what cflib's UDP scan probes with."""

# Link control (port 15).
LINK_ECHO = 0
LINK_SOURCE = 1
LINK_MAGIC = b"Bitcraze Crazyflie"
"""The source-channel answer that tells cflib the firmware speaks versioned CRTP."""

# Platform (port 13).
PLATFORM_COMMAND = 0
PLATFORM_VERSION = 1
PLATFORM_REQUEST_ARMING = 1
PLATFORM_USER_NOTIFICATION = 3
VERSION_GET_PROTOCOL = 0
VERSION_GET_FIRMWARE = 1
VERSION_GET_DEVICE_TYPE = 2

# Tables of contents (channel 0 of the log and param ports).
TOC_CHANNEL = 0
TOC_ITEM_V1, TOC_INFO_V1 = 0, 1
TOC_ITEM_V2, TOC_INFO_V2 = 2, 3

# Log (port 5).
LOG_SETTINGS = 1
LOG_DATA = 2
LOG_CREATE, LOG_APPEND, LOG_DELETE, LOG_START, LOG_STOP, LOG_RESET = 0, 1, 2, 3, 4, 5
LOG_CREATE_V2, LOG_APPEND_V2 = 6, 7
LOG_MAX_BLOCKS = 16
LOG_MAX_VARIABLES = 128
LOG_MAX_DATA = 26
"""Bytes of values in one log-data packet (30 less the block id and the 24-bit timestamp)."""

LOG_TYPES: dict[int, str] = {
    0x01: "<B",
    0x02: "<H",
    0x03: "<L",
    0x04: "<b",
    0x05: "<h",
    0x06: "<i",
    0x07: "<f",
    0x08: "<e",
}
"""Log variable type code -> struct format (uint8, uint16, uint32, int8, int16, int32, float, FP16)."""
LOG_UINT8, LOG_UINT16, LOG_INT8, LOG_FLOAT = 0x01, 0x02, 0x04, 0x07

# Param (port 2).
PARAM_READ = 1
PARAM_WRITE = 2
PARAM_MISC = 3
PARAM_TYPES: dict[int, str] = {
    0x08: "<B",
    0x09: "<H",
    0x0A: "<L",
    0x0B: "<Q",
    0x00: "<b",
    0x01: "<h",
    0x02: "<i",
    0x03: "<q",
    0x05: "<e",
    0x06: "<f",
    0x07: "<d",
}
"""Param type code (low nibble of the TOC byte) -> struct format."""
PARAM_UINT8, PARAM_FLOAT = 0x08, 0x06
PARAM_READ_ONLY = 0x40

# Memory (port 4).
MEM_INFO = 0
MEM_INFO_NUMBER = 1

# Commander (port 3: legacy roll/pitch/yaw-rate/thrust) and generic commander (port 7).
GENERIC_SETPOINT = 0
GENERIC_META = 1
SP_STOP = 0
SP_VELOCITY_WORLD_LEGACY = 1
SP_ZDISTANCE_LEGACY = 2
SP_HOVER_LEGACY = 5
SP_FULL_STATE = 6
SP_POSITION = 7
SP_VELOCITY_WORLD = 8
SP_ZDISTANCE = 9
SP_HOVER = 10
SP_MANUAL = 11
META_NOTIFY_SETPOINT_STOP = 0

# High-level commander (port 8).
HL_SET_GROUP_MASK = 0
HL_STOP = 3
HL_GO_TO = 4
HL_START_TRAJECTORY = 5
HL_DEFINE_TRAJECTORY = 6
HL_TAKEOFF_2 = 7
HL_LAND_2 = 8
HL_SPIRAL = 11
HL_GO_TO_2 = 12
HL_START_TRAJECTORY_2 = 13

# Supervisor (port 9).
SUPERVISOR_INFO = 0
SUPERVISOR_COMMAND = 1
SUP_GET_STATE = 0x0C
SUP_ARM = 0x01
SUP_RECOVER = 0x02
SUP_EMERGENCY_STOP = 0x03
SUP_EMERGENCY_STOP_WATCHDOG = 0x04
SUP_RESPONSE = 0x80
# Supervisor state bits (cflib's Supervisor.STATES, the firmware's supervisor.info).
SUP_CAN_BE_ARMED = 1 << 0
SUP_IS_ARMED = 1 << 1
SUP_AUTO_ARMED = 1 << 2
SUP_CAN_FLY = 1 << 3
SUP_IS_FLYING = 1 << 4
SUP_IS_TUMBLED = 1 << 5
SUP_IS_LOCKED = 1 << 6
SUP_IS_CRASHED = 1 << 7
SUP_HL_ACTIVE = 1 << 8
SUP_HL_FINISHED = 1 << 9
SUP_HL_DISABLED = 1 << 10

# Localization (port 6): generic channel, the pre-supervisor emergency stops.
LOC_POSITION = 0
LOC_GENERIC = 1
LOC_EMERGENCY_STOP = 3
LOC_EMERGENCY_STOP_WATCHDOG = 4


class Packet(NamedTuple):
    """One CRTP packet: port (0-15), channel (0-3) and payload."""

    port: int
    channel: int
    data: bytes


def header(port: int, channel: int) -> int:
    """The header byte of (port, channel)."""
    return (port & 0x0F) << 4 | 0x0C | (channel & 0x03)


def encode(port: int, channel: int, data: bytes = b"") -> bytes:
    """A datagram holding one packet; raises ValueError if the payload is too long."""
    if len(data) > MAX_PAYLOAD:
        raise ValueError(f"CRTP payload of {len(data)} bytes (at most {MAX_PAYLOAD})")
    return bytes((header(port, channel),)) + data


def decode(datagram: bytes) -> Packet | None:
    """The packet of a datagram; None for an empty or oversized one."""
    if not datagram or len(datagram) > MAX_PAYLOAD + 1:
        return None
    head = datagram[0]
    return Packet(head >> 4, head & 0x03, bytes(datagram[1:]))


@dataclass(frozen=True)
class TocEntry:
    """One log variable or parameter: ``group.name``, its type code and whether it is read-only."""

    group: str
    name: str
    ctype: int
    read_only: bool = False

    @property
    def full_name(self) -> str:
        return f"{self.group}.{self.name}"


def log_toc_item(entry: TocEntry) -> bytes:
    """The element bytes of a log TOC item (after the command and id): type, ``group\\0name\\0``."""
    return bytes((entry.ctype,)) + entry.group.encode("ascii") + b"\0" + entry.name.encode("ascii") + b"\0"


def param_toc_item(entry: TocEntry) -> bytes:
    """The element bytes of a param TOC item: type with the read-only bit, ``group\\0name\\0``."""
    meta = entry.ctype | (PARAM_READ_ONLY if entry.read_only else 0)
    return bytes((meta,)) + entry.group.encode("ascii") + b"\0" + entry.name.encode("ascii") + b"\0"


def toc_crc(items: Sequence[bytes]) -> int:
    """A 32-bit checksum of a TOC: cflib only uses it as its cache key, so any function of the
    contents works (this one is zlib's CRC-32 of the items in order)."""
    crc = 0
    for item in items:
        crc = zlib.crc32(item, crc)
    return crc & 0xFFFFFFFF


def toc_info_v2(count: int, crc: int) -> bytes:
    """The TOC_INFO_V2 answer: command, entries (uint16), CRC (uint32), then the firmware's limits
    (log blocks and variables; cflib reads only the first six bytes)."""
    return struct.pack("<BHIBB", TOC_INFO_V2, count, crc, LOG_MAX_BLOCKS, LOG_MAX_VARIABLES)


def toc_item_v2(index: int, item: bytes) -> bytes:
    """The TOC_ITEM_V2 answer for entry ``index``."""
    return struct.pack("<BH", TOC_ITEM_V2, index) + item
