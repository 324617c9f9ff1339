"""Smoke test of launch.py: one real PX4 SIH and one real ArduCopter SITL boot, talk MAVLink, and stop."""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from pymavlink import mavutil

from tests.firmware.launch import (
    ARDUCOPTER_HOME,
    PX4_HOME,
    FirmwareInstance,
    pick_arducopter_instance,
    pick_px4_offset,
    pick_udp_ports,
    release,
    start_arducopter,
    start_px4,
    wait_ready,
)

pytestmark = pytest.mark.firmware

GCS_SYSID = 245
HEARTBEAT_TIMEOUT_S = 30.0
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12


def _receive(conn: Any, msg_type: str, timeout_s: float, accept: Callable[[Any], bool] = lambda m: True) -> Any:
    """The first ``msg_type`` message that ``accept`` takes within ``timeout_s``, or fail."""
    deadline = time.monotonic() + timeout_s
    while (left := deadline - time.monotonic()) > 0:
        msg = conn.recv_match(type=msg_type, blocking=True, timeout=min(left, 1.0))
        if msg is not None and accept(msg):
            return msg
    pytest.fail(f"no matching {msg_type} within {timeout_s:g} s")


def _heartbeat_from(sysid: int, autopilot: int) -> Callable[[Any], bool]:
    return lambda m: m.get_srcSystem() == sysid and m.autopilot == autopilot


def _assert_gone(inst: FirmwareInstance) -> None:
    assert inst.process.poll() is not None
    with pytest.raises(ProcessLookupError):
        os.killpg(inst.pid, 0)  # nothing is left in its process group


def test_px4_sih_boots_talks_and_stops(autopilots: Path, fw_work: Path) -> None:
    offset = pick_px4_offset(1)
    px4 = start_px4(autopilots, fw_work, 0, offset, PX4_HOME)
    try:
        api = mavutil.mavlink_connection(px4.api_url, source_system=GCS_SYSID)
        truth = mavutil.mavlink_connection(px4.truth_url, source_system=GCS_SYSID)
        try:
            _receive(api, "HEARTBEAT", HEARTBEAT_TIMEOUT_S, _heartbeat_from(1, MAV_AUTOPILOT_PX4))
            state = _receive(truth, "HIL_STATE_QUATERNION", 10.0)
            assert abs(state.lat / 1e7 - PX4_HOME[0]) < 1e-3 and abs(state.lon / 1e7 - PX4_HOME[1]) < 1e-3
            _receive(truth, "HIL_ACTUATOR_CONTROLS", 10.0, lambda m: m.time_usec != 0)
            wait_ready(px4, 60.0)
        finally:
            api.close()
            truth.close()
    finally:
        px4.stop()
        release(offsets=[offset])
    _assert_gone(px4)
    px4.stop()  # idempotent


def test_arducopter_sitl_boots_talks_and_stops(autopilots: Path, fw_work: Path) -> None:
    (port,) = pick_udp_ports(1)
    instance = pick_arducopter_instance()
    api = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=GCS_SYSID)  # bound before the start
    try:
        apm = start_arducopter(autopilots, fw_work, 0, port, ARDUCOPTER_HOME, instance)
        try:
            assert apm.api_url == f"udpin:127.0.0.1:{port}"
            _receive(api, "HEARTBEAT", HEARTBEAT_TIMEOUT_S, _heartbeat_from(1, MAV_AUTOPILOT_ARDUPILOTMEGA))
            wait_ready(apm, 30.0)
            truth = mavutil.mavlink_connection(apm.truth_url, source_system=GCS_SYSID)
            try:
                _receive(truth, "HEARTBEAT", 10.0, _heartbeat_from(1, MAV_AUTOPILOT_ARDUPILOTMEGA))
            finally:
                truth.close()
        finally:
            apm.stop()
    finally:
        api.close()
        release(udp_ports=[port], instances=[instance])
    _assert_gone(apm)
    apm.stop()
