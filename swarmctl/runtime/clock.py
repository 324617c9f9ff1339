"""Clocks, injected into everything that needs the time (never ``time.time()`` in the logic)."""

from __future__ import annotations

import time
from typing import Protocol


class Clock(Protocol):
    """Monotonic seconds (``now``) and Unix seconds (``wall``, for logs)."""

    def now(self) -> float: ...

    def wall(self) -> float: ...


class MonotonicClock:
    """The machine's clocks."""

    def now(self) -> float:
        return time.monotonic()

    def wall(self) -> float:
        return time.time()


class ManualClock:
    """A clock that moves only when told (tests)."""

    def __init__(self, t0_s: float = 0.0, wall0_s: float = 1.7e9) -> None:
        self._t = t0_s
        self._wall0 = wall0_s - t0_s

    def now(self) -> float:
        return self._t

    def wall(self) -> float:
        return self._wall0 + self._t

    def advance(self, dt_s: float) -> None:
        self._t += dt_s
