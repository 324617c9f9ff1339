"""Shared fixtures: the repository paths and a helper to load missions with overrides."""

from __future__ import annotations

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
