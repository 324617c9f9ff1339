"""pymavlink's mavutil against the real-time emulator: discovery, PX4 mode names, set_mode, arming."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest

from sitl.mavlink import Emulator, Mode, PortLayout
from swarmctl.mavlink import dialect

MakeEmu = Callable[..., Emulator]


@pytest.fixture
def conn(make_emulator: MakeEmu, ports: PortLayout) -> Iterator[tuple[Any, Emulator]]:
    emu = make_emulator(((0.0, 0.0),), sysid_start=3)
    emu.start()
    master = dialect.mavlink_connection(f"udpin:127.0.0.1:{ports.api_remote(0)}", source_system=250)
    try:
        yield master, emu
    finally:
        master.close()


def wait_mode(master: Any, name: str, timeout: float = 3.0) -> str:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if (
            master.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5) is not None
            and master.flightmode == name
        ):
            return str(master.flightmode)
    return str(master.flightmode)


def test_wait_heartbeat_and_px4_mode_names(conn: tuple[Any, Emulator]) -> None:
    master, emu = conn
    hb = master.wait_heartbeat(timeout=3.0)
    assert hb is not None and hb.autopilot == 12
    assert (master.target_system, master.target_component) == (3, 0)
    assert master.flightmode == "LOITER"  # PX4 Hold, as pymavlink names it
    assert master.mavlink20()
    mapping = master.mode_mapping()
    assert {"OFFBOARD", "TAKEOFF", "LAND", "LOITER", "RTL"} <= set(mapping)


def test_set_mode_and_arm(conn: tuple[Any, Emulator]) -> None:
    master, emu = conn
    master.wait_heartbeat(timeout=3.0)
    master.set_mode("LAND")  # allowed while disarmed, as in PX4
    ack = master.recv_match(type="COMMAND_ACK", blocking=True, timeout=2.0)
    assert ack is not None and ack.command == 176 and ack.result == 0
    assert (ack.target_system, ack.target_component) == (250, 0)
    assert wait_mode(master, "LAND") == "LAND"
    master.set_mode("LOITER")
    assert wait_mode(master, "LOITER") == "LOITER"
    master.set_mode("OFFBOARD")  # no setpoint stream: disarmed, PX4 takes the mode ...
    ack = master.recv_match(type="COMMAND_ACK", blocking=True, timeout=2.0)
    assert ack is not None and ack.command == 176 and ack.result == 0
    assert wait_mode(master, "OFFBOARD") == "OFFBOARD"
    master.arducopter_arm()  # ... but does not arm in it
    ack = master.recv_match(type="COMMAND_ACK", blocking=True, timeout=2.0)
    assert ack is not None and ack.command == 400 and ack.result == 1  # TEMPORARILY_REJECTED
    master.set_mode("LOITER")
    assert wait_mode(master, "LOITER") == "LOITER"
    for _ in range(3):
        master.mav.set_position_target_local_ned_send(0, 3, 1, 1, 3527, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
    master.set_mode("OFFBOARD")
    assert wait_mode(master, "OFFBOARD") == "OFFBOARD"
    master.set_mode("LOITER")
    assert wait_mode(master, "LOITER") == "LOITER"
    master.arducopter_arm()
    master.motors_armed_wait()
    assert master.motors_armed() and emu.vehicle(0).armed
    assert emu.vehicle(0).mode == Mode.HOLD
