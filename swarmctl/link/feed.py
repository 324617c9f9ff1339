"""A vehicle's autopilot link together with its sensor feed: one link to the flight sequence and telemetry."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from .mavlink_link import MavlinkLink


class WithFeed:
    """A vehicle's autopilot link whose :meth:`drain` also returns what its local sensor feed brought (a UWB
    module's or a camera's bridge sending the dialect's ranges and detections with the vehicle's id)."""

    def __init__(self, link: MavlinkLink, feed: MavlinkLink) -> None:
        self.link, self.feed = link, feed

    @property
    def sysid(self) -> int | None:
        return self.link.sysid

    @property
    def stats(self) -> Any:
        return self.link.stats

    @property
    def tlog(self) -> Any:
        return self.link.tlog

    @property
    def name(self) -> str:
        return self.link.name

    def send(self, specs: Sequence[Any]) -> None:
        self.link.send(specs)

    def drain(self) -> list[Any]:
        if self.feed.sysid is None:  # the feed takes its vehicle's id once the autopilot's heartbeat told it
            self.feed.sysid = self.link.sysid
        return self.link.drain() + self.feed.drain()

    def fileno(self) -> int | None:
        # Ticks follow the autopilot (its positions, or the lockstep clock); the feed is read at each tick.
        return self.link.fileno()

    def flush(self) -> None:
        self.link.flush()
        self.feed.flush()

    def close(self) -> None:
        self.link.close()
        self.feed.close()


__all__ = ["WithFeed"]
