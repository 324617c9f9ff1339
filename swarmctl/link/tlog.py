"""MAVLink telemetry logs (``.tlog``): each packet as sent or received, prefixed by its time.

The format is MAVProxy's and QGroundControl's: an 8-byte big-endian Unix time in microseconds, then
the raw packet. pymavlink reads it back with ``mavutil.mavlink_connection("run/v1.tlog")`` (use the
swarmctl dialect, :func:`swarmctl.mavlink.mavlink_connection`, to decode UWB_RANGE and friends).
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from pathlib import Path

_STAMP = struct.Struct(">Q")


class TlogWriter:
    """Appends packets to a ``.tlog`` file (buffered; :meth:`close` flushes).

    ``wall_clock`` gives the Unix time in seconds (injected, so tests can fix it).
    """

    def __init__(self, path: Path, wall_clock: Callable[[], float]) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self._fh = open(path, "wb", buffering=1 << 16)  # closed in close()
        self._clock = wall_clock
        self.packets = 0

    def write(self, packet: bytes) -> None:
        """Log one packet at the current time."""
        # tlog readers skip a timestamp whose two low bits are set; pymavlink clears them too.
        self._fh.write(_STAMP.pack(int(self._clock() * 1e6) & ~3) + packet)
        self.packets += 1

    def write_many(self, packets: list[bytes]) -> None:
        """Log packets that arrived together (one time stamp, one write)."""
        self._fh.write(_STAMP.pack(self.stamp()).join([b"", *packets]))  # stamp, packet, stamp, packet, ...
        self.packets += len(packets)

    def stamp(self) -> int:
        """The current time as a record's stamp, Unix µs (its two low bits clear)."""
        return int(self._clock() * 1e6) & ~3

    def write_records(self, records: bytes | memoryview, packets: int) -> None:
        """Append ``packets`` records made elsewhere (stamp, packet, as :meth:`write_many` writes them)."""
        self._fh.write(records)
        self.packets += packets

    def flush(self) -> None:
        if not self._fh.closed:
            self._fh.flush()

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.close()
