"""The vehicle link protocol and the types shared by encoders, decoders and links.

A :class:`Link` carries MAVLink between the swarm stack and one vehicle: it sends message specs
(``(name, fields)``, built by the pure encoders of :mod:`.setpoints` and :mod:`.commands`) and
returns the decoded messages of that vehicle (pymavlink message objects of the swarmctl dialect).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

if TYPE_CHECKING:
    from .tlog import TlogWriter

MessageSpec = tuple[str, dict[str, Any]]
"""A message to send: its MAVLink name and every field value (nothing sent yet)."""

GROUND_SYSID = 245
"""Source system id of swarmctl's ground process (MAVSDK's ground-station id)."""
GROUND_COMPID = 190
"""Source component id (MAV_COMP_ID_MISSIONPLANNER)."""
AUTOPILOT_COMPID = 1
"""Component id of an autopilot (MAV_COMP_ID_AUTOPILOT1)."""


@dataclass(frozen=True, slots=True)
class VehicleAddress:
    """Where a command or setpoint goes: the vehicle's system and component id."""

    sysid: int
    compid: int = AUTOPILOT_COMPID


@dataclass(slots=True)
class LinkStats:
    """Traffic counters of one link (MAVLink packets)."""

    packets_in: int = 0
    packets_out: int = 0
    bytes_in: int = 0
    bytes_out: int = 0
    foreign: int = 0
    """Packets dropped because they came from another system."""
    rejected: int = 0
    """Packets dropped by MAVLink signing: unsigned (when required), badly signed or replayed."""


class Link(Protocol):
    """One vehicle's MAVLink connection.

    ``sysid`` is the vehicle's system id: given at construction or learnt from its first autopilot
    HEARTBEAT (None until then); :meth:`drain` returns only that system's messages.
    """

    sysid: int | None
    stats: LinkStats
    tlog: TlogWriter | None
    """The packet log (None: not logged); its ``on_failure`` hears of a write that failed."""

    def send(self, specs: Sequence[MessageSpec]) -> None:
        """Encode and send messages, in order (one datagram where the transport allows)."""
        ...

    def drain(self) -> list[Any]:
        """Every message from the vehicle that arrived since the last call; never blocks."""
        ...

    def fileno(self) -> int | None:
        """A descriptor that becomes readable when data arrives (None: in-memory, always polled)."""
        ...

    def flush(self) -> None:
        """Push the tlog's buffer to the operating system (it then survives a kill of this process)."""
        ...

    def close(self) -> None:
        """Release the transport and flush the tlog."""
        ...
