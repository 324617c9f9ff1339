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

    ``wall_clock`` gives the Unix time in seconds (injected, so tests can fix it). A write that fails (a full
    disk) never reaches the link that logs: the log stops there, ``failure`` keeps the error and
    ``on_failure(path, error)`` hears of it once (the run directory's reporter, :class:`OutputFailures`).
    """

    def __init__(self, path: Path, wall_clock: Callable[[], float],
                 on_failure: Callable[[Path, OSError], None] | None = None) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self._fh = open(path, "wb", buffering=1 << 16)  # closed in close()
        self._clock = wall_clock
        self.packets = 0
        self.failure: OSError | None = None
        self.on_failure = on_failure

    def _write(self, data: bytes | memoryview) -> bool:
        if self.failure is not None:
            return False
        try:
            self._fh.write(data)
        except OSError as exc:
            self._failed(exc)
            return False
        return True

    def _failed(self, exc: OSError) -> None:
        self.failure = exc
        try:
            self._fh.close()
        except OSError:
            pass  # its buffer cannot be written either
        if self.on_failure is not None:
            self.on_failure(self.path, exc)

    def write(self, packet: bytes) -> None:
        """Log one packet at the current time."""
        # tlog readers skip a timestamp whose two low bits are set; pymavlink clears them too.
        if self._write(_STAMP.pack(int(self._clock() * 1e6) & ~3) + packet):
            self.packets += 1

    def write_many(self, packets: list[bytes]) -> None:
        """Log packets that arrived together (one time stamp, one write)."""
        if self._write(_STAMP.pack(self.stamp()).join([b"", *packets])):  # stamp, packet, stamp, packet, ...
            self.packets += len(packets)

    def stamp(self) -> int:
        """The current time as a record's stamp, Unix µs (its two low bits clear)."""
        return int(self._clock() * 1e6) & ~3

    def write_records(self, records: bytes | memoryview, packets: int) -> None:
        """Append ``packets`` records made elsewhere (stamp, packet, as :meth:`write_many` writes them)."""
        if self._write(records):
            self.packets += packets

    def flush(self) -> None:
        if self.failure is None and not self._fh.closed:
            try:
                self._fh.flush()
            except OSError as exc:
                self._failed(exc)

    def close(self) -> None:
        self.flush()
        if not self._fh.closed:
            self._fh.close()


def tlog_writer(tlog: Path | TlogWriter | None, wall_clock: Callable[[], float]) -> TlogWriter | None:
    """A link's log: the writer given, one made for the path given, or None."""
    if tlog is None or isinstance(tlog, TlogWriter):
        return tlog
    return TlogWriter(tlog, wall_clock)
