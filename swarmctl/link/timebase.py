"""A vehicle's clock seen from this process: the offset that maps its stamps (µs since its boot) to wall time.

The offset is the lower envelope of ``arrival - stamp``: transport and scheduling delays only add to it, so the
smallest value seen is the closest to the true offset. A plain minimum would freeze at the first good sample; a
vehicle clock that runs slow against the wall clock (PX4 SIH's lockstep clock on a loaded host: up to 1.5 %
slow) makes the true offset grow, and a frozen minimum then puts every epoch ahead of the data. The envelope is
therefore allowed to rise by at most :data:`DRIFT_BOUND` of the elapsed time between samples, while a lower
sample (a faster clock, a quick delivery) takes effect at once.
"""

from __future__ import annotations

DRIFT_BOUND = 0.02
"""The largest rate by which a vehicle clock is assumed to run slower than the wall clock (2 %)."""


class ClockOffset:
    """wall - vehicle time, µs (None until the first sample): see the module docstring."""

    __slots__ = ("value", "_at")

    def __init__(self) -> None:
        self.value: float | None = None
        self._at = 0.0

    def update(self, wall_us: float, vehicle_us: float) -> float:
        """Take a message stamped ``vehicle_us`` that arrived at ``wall_us``; returns the offset."""
        sample = wall_us - vehicle_us
        value = self.value
        if value is None or sample <= value:
            value = sample
        else:
            value = min(sample, value + DRIFT_BOUND * max(0.0, wall_us - self._at))
        self.value, self._at = value, wall_us
        return value

    def vehicle_us(self, wall_us: float) -> float | None:
        """The vehicle's clock at wall time ``wall_us`` (None: no sample yet)."""
        return None if self.value is None else wall_us - self.value


__all__ = ["DRIFT_BOUND", "ClockOffset"]
