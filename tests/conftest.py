"""Shared fixtures: the repository paths and a helper to load missions with overrides."""

from __future__ import annotations

import fcntl
import os
import random
import socket
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from swarmctl.config import LoadedMission, load_mission

ROOT = Path(__file__).resolve().parents[1]
MISSIONS = ROOT / "missions"


PAPER_CONTROLLER = {"kp": 0.9, "kv": 0.5, "u_max": 0.7, "setpoint": "acceleration"}
"""The track missions' controller as the paper flew it: no collision term, k_v 0.5, U_trac 0.7 m/s^2 (two
vehicles pass within centimetres in the start: docs/safety.md, "Separation")."""


def mission(name: str, **overrides: Any) -> LoadedMission:
    """Load ``missions/<name>.yaml`` with top-level overrides."""
    return load_mission(MISSIONS / f"{name}.yaml", overrides)


@pytest.fixture
def rng():
    import numpy as np

    return np.random.default_rng(20261213)


def free_port_block(n: int, offset: int = 40) -> int:
    """A base port B with B..B+n-1 and B+offset..B+offset+n-1 free on loopback (the emulator's layout: 40;
    the Crazyflie personality's sensor feeds: its FEED_OFFSET)."""
    rng = random.Random()
    for _ in range(200):
        base = rng.randrange(20000, 31000)
        socks = []
        try:
            for port in [*range(base, base + n), *range(base + offset, base + offset + n)]:
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", port))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError("no free port block")


@pytest.fixture(autouse=True)
def _realtime_runs_alone(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """Under pytest-xdist (``pytest -n 2``), a test marked ``realtime`` or ``firmware`` runs alone.

    Its numbers depend on the wall clock (late ticks, messages in their period), which the other worker's
    lockstep flights would take from it on two cores. It holds a lock file exclusively and every other test
    shares it; a turnstile taken first keeps a waiting real-time test from being starved by the shared holders.
    """
    if os.environ.get("PYTEST_XDIST_WORKER") is None:
        yield
        return
    locks = tmp_path_factory.getbasetemp().parent  # shared by the workers of one session
    alone = any(request.node.get_closest_marker(m) is not None for m in ("realtime", "firmware"))
    with open(locks / "turnstile.lock", "a") as gate, open(locks / "realtime.lock", "a") as lock:
        fcntl.flock(gate, fcntl.LOCK_EX)
        try:
            fcntl.flock(lock, fcntl.LOCK_EX if alone else fcntl.LOCK_SH)
        finally:
            fcntl.flock(gate, fcntl.LOCK_UN)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
