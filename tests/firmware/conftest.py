"""Fixtures for the tests that fly real autopilot firmware (PX4 SIH, ArduCopter SITL); see launch.py."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.firmware.launch import autopilots_root

ABSENT = (
    "../shared/autopilots is absent: real-firmware tests need PX4 SIH and ArduCopter SITL builds (see docs/sitl.md)"
)


@pytest.fixture(scope="session")
def autopilots() -> Path:
    """The folder with both firmware builds; the test skips where it is absent."""
    root = autopilots_root()
    if root is None:
        pytest.skip(ABSENT)
    return root


@pytest.fixture
def fw_work(tmp_path: Path) -> Path:
    """A fresh directory for the firmware instances' working directories."""
    work = tmp_path / "fw"
    work.mkdir()
    return work
