"""Exceptions raised by swarmctl.

::

    SwarmctlError
    ├── ConfigError(ValueError)        a mission or vehicle file is invalid (one line: file, key, why)
    └── LinkError(ConnectionError)     a vehicle link failed (later: timeouts, rejected commands)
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


class LinkError(SwarmctlError, ConnectionError):
    """A vehicle link failed."""
