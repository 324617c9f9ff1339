"""Shared fixtures: the repository paths and a helper to load missions with overrides."""

from __future__ import annotations

import random
import socket
from pathlib import Path
from typing import Any

import pytest

from swarmctl.config import LoadedMission, load_mission

ROOT = Path(__file__).resolve().parents[1]
MISSIONS = ROOT / "missions"


def mission(name: str, **overrides: Any) -> LoadedMission:
    """Load ``missions/<name>.yaml`` with top-level overrides."""
    return load_mission(MISSIONS / f"{name}.yaml", overrides)


@pytest.fixture
def rng():
    import numpy as np

    return np.random.default_rng(20261213)


def free_port_block(n: int) -> int:
    """A base port B with B..B+n-1 and B+40..B+40+n-1 free on loopback (the emulator's layout)."""
    rng = random.Random()
    for _ in range(100):
        base = rng.randrange(20000, 31000)
        socks = []
        try:
            for port in [*range(base, base + n), *range(base + 40, base + 40 + n)]:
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
