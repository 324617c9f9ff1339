"""Exceptions raised by swarmctl.

::

    SwarmctlError
    ├── ConfigError(ValueError)        a mission or vehicle file is invalid (one line: file, key, why)
    ├── LinkError(ConnectionError)     a vehicle link failed
    │   ├── LinkTimeout(TimeoutError)  no HEARTBEAT, telemetry, lockstep tick or COMMAND_ACK in time
    │   └── CommandRejected            COMMAND_ACK result != ACCEPTED (carries .command, .result)
    └── FlightError(RuntimeError)      the flight sequence failed or stopped
        ├── PreflightError             a vehicle failed a preflight check (carries .check)
        └── FlightAborted              stopped on purpose: Ctrl-C, a failsafe, another vehicle's error

Errors about one vehicle carry ``.vehicle`` (its id, from 1) and start with ``vehicle <id>:``.
"""

from __future__ import annotations


class SwarmctlError(Exception):
    """Base class of every error swarmctl raises on purpose."""


class ConfigError(SwarmctlError, ValueError):
    """A mission or vehicle profile is invalid.

    ``str(err)`` is one line: ``<file>: <key.path>: <what is wrong>``.
    """

    def __init__(self, message: str, *, source: str | None = None, key: str | None = None) -> None:
        self.source = source
        self.key = key
        self.reason = message
        parts = [p for p in (source, key) if p]
        super().__init__(": ".join([*parts, message]))


class _VehicleError(SwarmctlError):
    def __init__(self, message: str, *, vehicle: int | None = None) -> None:
        self.vehicle = vehicle
        self.reason = message
        super().__init__(message if vehicle is None else f"vehicle {vehicle}: {message}")


class LinkError(_VehicleError, ConnectionError):
    """A vehicle link failed."""


class LinkTimeout(LinkError, TimeoutError):
    """Nothing (or not the expected message) arrived from a vehicle within the timeout."""


class CommandRejected(LinkError):
    """The vehicle answered a command with a result other than ACCEPTED."""

    def __init__(self, message: str, *, vehicle: int | None = None, command: str = "",
                 result: str = "") -> None:
        self.command = command
        self.result = result
        super().__init__(message, vehicle=vehicle)


class FlightError(_VehicleError, RuntimeError):
    """The flight sequence failed."""


class PreflightError(FlightError):
    """A vehicle is not ready to fly; ``check`` names the failed check."""

    def __init__(self, message: str, *, vehicle: int | None = None, check: str = "") -> None:
        self.check = check
        super().__init__(message, vehicle=vehicle)


class FlightAborted(FlightError):
    """The flight was stopped on purpose (Ctrl-C, a failsafe, another vehicle's failure)."""


class EmergencyStop(FlightAborted):
    """Two vehicles came closer than the hard separation limit: all hold, then land."""
