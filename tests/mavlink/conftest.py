"""Fixtures for the swarm-side link tests: pymavlink messages of the dialect and private UDP ports."""

from __future__ import annotations

import random
import socket
from typing import Any

import pytest

from swarmctl.mavlink import dialect

_rng = random.Random()


@pytest.fixture(scope="session")
def mav() -> Any:
    """A pymavlink MAVLink object of the swarmctl dialect, sending as vehicle 3 (compid 1)."""
    m = dialect.load().MAVLink(None, srcSystem=3, srcComponent=1)
    m.robust_parsing = True
    return m


@pytest.fixture(scope="session")
def d() -> Any:
    """The generated dialect module."""
    return dialect.load()


def free_udp_port() -> int:
    """A loopback UDP port in the private range nothing holds right now."""
    for _ in range(200):
        port = _rng.randrange(20000, 32000)
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind(("127.0.0.1", port))
            return port
        except OSError:
            continue
        finally:
            s.close()
    raise RuntimeError("no free UDP port")
