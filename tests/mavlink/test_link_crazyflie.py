"""The Crazyflie backend (swarmctl.link.crazyflie): a Crazyflie behind cflib presented as a MAVLink vehicle,
flown against the emulator's Crazyflie personality over cflib's UDP driver."""

from __future__ import annotations

import socket
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("cflib")

from sitl.crazyflie.server import FEED_OFFSET, CrazyflieSwarm, SwarmConfig  # noqa: E402
from sitl.mavlink.sensing import ExactSensors  # noqa: E402
from swarmctl.errors import ConfigError  # noqa: E402
from swarmctl.link import commands as cmds  # noqa: E402
from swarmctl.link import setpoints as sp  # noqa: E402
from swarmctl.link.base import GROUND_COMPID, GROUND_SYSID, VehicleAddress  # noqa: E402
from swarmctl.link.crazyflie import CrazyflieLink, CrazyflieSettings, default_feed, open_links, uri_problem  # noqa: E402
from swarmctl.link.telemetry import VehicleTelemetry  # noqa: E402
from swarmctl.mavlink import dialect  # noqa: E402
from tests.conftest import free_port_block  # noqa: E402

FAST = CrazyflieSettings(takeoff_speed=1.0, land_speed=1.0)  # 1 s takeoffs and landings from 1 m
HOME_ALT = FAST.home[2]




class Vehicle:
    """One personality vehicle, its link and the telemetry the flight sequence would keep."""

    def __init__(self, swarm: CrazyflieSwarm, link: CrazyflieLink) -> None:
        self.swarm, self.link = swarm, link
        self.fw = swarm.firmware[0]
        self.tel = VehicleTelemetry("vehicle 1", (GROUND_SYSID, GROUND_COMPID))
        self.to = VehicleAddress(1)

    def pump(self, seconds: float, every: Callable[[], None] | None = None) -> None:
        """Drain for ``seconds`` (calling ``every`` each 0.1 s, as the flight loop's ticks)."""
        end = time.monotonic() + seconds
        next_tick = 0.0
        while time.monotonic() < end:
            if every is not None and time.monotonic() >= next_tick:
                every()
                next_tick = time.monotonic() + 0.1
            self.tel.ingest(self.link.drain(), time.time())
            time.sleep(0.01)

    def pump_until(self, done: Callable[[], bool], timeout: float, what: str) -> None:
        end = time.monotonic() + timeout
        while not done():
            assert time.monotonic() < end, f"not within {timeout} s: {what}"
            self.pump(0.02)

    def command(self, req: cmds.CommandRequest) -> int:
        self.link.send([cmds.command_long(self.to, req)])
        self.pump(0.15)
        ack = self.tel.take_ack(req.command)
        assert ack is not None, req.name
        return ack.result

    def hold(self, z_down: float = -1.0) -> None:
        self.link.send([sp.position_setpoint((0.0, 0.0, z_down), 0, self.to)])

    def texts(self) -> list[str]:
        return [t.text for _, t in self.tel.statustexts]


@pytest.fixture
def vehicle(tmp_path: Path) -> Iterator[Callable[..., Vehicle]]:
    made: list[tuple[CrazyflieSwarm, CrazyflieLink]] = []

    def make(settings: CrazyflieSettings = FAST, **swarm_kw: Any) -> Vehicle:
        base = free_port_block(1, FEED_OFFSET)
        swarm = CrazyflieSwarm(SwarmConfig.grid(1, base_port=base, **swarm_kw), ExactSensors(target_world=[1, 2, 0]))
        swarm.start()
        links = open_links(
            [(f"udp://127.0.0.1:{base}", 1, default_feed(f"udp://127.0.0.1:{base}", 0))], tmp_path, settings=settings
        )
        made.append((swarm, links[0]))
        return Vehicle(swarm, links[0])

    yield make
    for swarm, link in made:
        link.close()
        swarm.close()


def test_without_cflib_the_backend_is_a_one_line_config_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "cflib", None)
    monkeypatch.setitem(sys.modules, "cflib.crtp", None)
    with pytest.raises(ConfigError, match=r"need cflib.*pip install 'swarmctl\[crazyflie\]'") as err:
        CrazyflieLink("radio://0/80/2M/E7E7E7E7E7", sysid=1)
    assert "\n" not in str(err.value)


def test_a_crazyflie_looks_like_a_px4_vehicle_and_flies_the_sequence(vehicle: Any) -> None:
    v = vehicle()
    v.pump(0.3)
    tel = v.tel
    assert v.fw.params["commander.enHighLevel"] == 1.0  # set at connect
    hb = tel.heartbeat
    assert hb is not None and (hb.autopilot, hb.vehicle_type, hb.mode, hb.armed) == (12, 2, "HOLD", False)
    assert tel.landed_state == "ON_GROUND" and tel.home is not None and tel.home.alt_amsl_m == HOME_ALT
    assert tel.sys_status is not None and tel.sys_status.voltage_v == pytest.approx(4.2, abs=0.01)
    assert tel.battery is not None and tel.battery.remaining_pct == 100
    assert tel.positions[-1].ned == (0.0, 0.0, 0.0) and tel.detections[-1].ned == pytest.approx((1.0, 2.0, 0.0))
    assert v.command(cmds.set_message_interval(32, 20.0)) == 0
    assert v.command(cmds.set_message_interval(31, 10.0)) == 3  # ATTITUDE_QUATERNION: not synthesised
    assert v.command(cmds.set_mode("OFFBOARD")) == 2 and "Offboard denied" in v.texts()[-1]
    # The profile's failsafe section (PX4 parameters) sets the link's own failsafes.
    v.link.send([cmds.param_set(v.to, "COM_OF_LOSS_T", 0.5), cmds.param_set(v.to, "NAV_DLL_ACT", 0)])
    v.pump(0.1)
    assert tel.params == {"COM_OF_LOSS_T": 0.5, "NAV_DLL_ACT": 0.0}
    assert v.link.failsafe["offboard_loss"] == 0.5 and v.link.failsafe["ground_action"] == "disabled"

    assert v.command(cmds.arm()) == 0 and tel.armed
    assert v.command(cmds.takeoff(HOME_ALT + 1.0)) == 0 and tel.mode == "TAKEOFF"
    v.pump(0.2)
    assert v.fw.setpoint_kind == "takeoff" and v.fw.hl_active
    v.pump_until(lambda: tel.mode == "HOLD", 2.0, "takeoff over")
    assert tel.landed_state == "IN_AIR"
    assert v.fw.setpoint_kind == "position" and not v.fw.hl_active  # the link's hold, not the planner's
    v.pump(0.6, v.hold)
    assert tel.positions[-1].ned[2] == pytest.approx(-1.0, abs=0.15)
    assert v.command(cmds.set_mode("OFFBOARD")) == 0 and tel.mode == "OFFBOARD"
    vel = np.array([0.3, -0.2])  # north, east
    v.pump(0.9, lambda: v.link.send([sp.velocity_setpoint(vel, -1.0, 0, v.to)]))
    assert v.fw.setpoint_kind == "velocity"
    assert v.swarm.velocities()[0, :2] == pytest.approx(vel, abs=0.05)  # NED again after x = n, y = -e
    assert tel.positions[-1].vel[:2] == pytest.approx(tuple(vel), abs=0.05)
    assert tel.positions[-1].ned[2] == pytest.approx(-1.0, abs=0.1)  # the altitude loop on vz

    v.pump(0.8)  # the ground goes quiet: after COM_OF_LOSS_T the link holds, as PX4 would
    assert tel.mode == "HOLD" and "Failsafe: offboard setpoints lost, holding" in v.texts()
    assert any(t.severity == 2 for _, t in tel.statustexts)
    v.pump(0.3)
    assert v.fw.setpoint_kind == "position" and v.swarm.motors[0]  # the link streams the hold point

    # (Landings are the lab flight's, tests/runtime/test_fly_crazyflie.py.) Disarming in the air is refused,
    # unless forced: the motors stop.
    assert v.command(cmds.disarm()) == 2 and tel.armed and "Disarming denied: in the air" in v.texts()
    assert v.command(cmds.disarm(force=True)) == 0 and not tel.armed and v.fw.setpoint_kind == "stop"
    assert not v.swarm.motors[0]
    v.link.close()
    log = dialect.mavlink_connection(str(v.link.tlog.path))  # type: ignore[operator,union-attr]
    kinds = set()
    while (m := log.recv_match()) is not None:
        kinds.add(m.get_type())
    log.close()
    assert {"HEARTBEAT", "LOCAL_POSITION_NED", "TARGET_DETECTION", "COMMAND_LONG", "COMMAND_ACK"} <= kinds


def test_a_dead_link_stops_the_motors_even_in_a_high_level_takeoff(vehicle: Any) -> None:
    v = vehicle(CrazyflieSettings(takeoff_speed=0.2, link_timeout=0.5))  # a 5 s takeoff: it dies on the way up
    v.pump(0.2)
    assert v.command(cmds.arm()) == 0 and v.command(cmds.takeoff(HOME_ALT + 1.0)) == 0
    v.pump(0.8)
    assert v.fw.hl_active and v.swarm.motors[0]
    v.swarm.cut_link(0)
    cut = time.monotonic()
    while v.swarm.motors[0] and time.monotonic() - cut < 3.0:
        time.sleep(0.01)
    assert 0.9 < time.monotonic() - cut < 1.3  # the emergency-stop watchdog, 1 s after the last ping
    assert v.fw.locked and v.fw.hl_active  # the planner alone would have flown on
    own = ("HEARTBEAT", "LOCAL_POSITION_NED", "SYS_STATUS", "EXTENDED_SYS_STATE")
    v.pump(0.2)
    before = [v.tel.counts.get(k, 0) for k in own]
    v.pump(1.0)
    assert [v.tel.counts.get(k, 0) for k in own] == before  # a silent vehicle (its sensor feed goes on)
    v.swarm.restore_link(0)  # (its packets wake cflib's threads: a quick close)


def test_closing_the_link_in_the_air_lands_first_and_a_foreign_feed_gets_arrival_stamps(vehicle: Any) -> None:
    v = vehicle(CrazyflieSettings(takeoff_speed=1.0, land_speed=1.0, feed_clock="arrival"))
    v.pump(0.2)
    mav = dialect.load().MAVLink(None, srcSystem=1, srcComponent=1)
    bridge = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # a motion-capture bridge with its own clock
    try:
        bridge.sendto(
            mav.target_detection_encode(123, 0.5, 0.5, 1.0, 0.01, 1).pack(mav),
            ("127.0.0.1", v.swarm.config.feed_port(0)),
        )
        v.pump(0.2)
    finally:
        bridge.close()
    ours = [d for d in v.tel.detections if d.ned == pytest.approx((0.5, 0.5, 1.0))]
    assert len(ours) == 1
    assert abs(ours[0].t_us - v.tel.positions[-1].t_us) < 400_000  # on the Crazyflie's clock, not at 123 us

    assert v.command(cmds.arm()) == 0 and v.command(cmds.takeoff(HOME_ALT + 1.0)) == 0
    v.pump(1.2)
    assert v.swarm.positions_world()[0, 2] < -0.8
    start = time.monotonic()
    v.link.close()
    assert time.monotonic() - start < 4.0
    assert v.swarm.positions_world()[0, 2] > -0.05 and not v.swarm.motors[0]


def test_cflib_uris_are_told_from_mavlink_urls() -> None:
    assert uri_problem("radio://0/80/2M/E7E7E7E701") is None and uri_problem("udp://127.0.0.1:19850") is None
    assert "not a cflib URI" in (uri_problem("udpin:127.0.0.1:14540") or "")
    assert "HOST:PORT" in (uri_problem("udp://127.0.0.1") or "")
    assert default_feed("udp://127.0.0.1:19850", 0) == "udpin:127.0.0.1:19950"
    assert default_feed("radio://0/80/2M/E7E7E7E703", 2) == "udpin:127.0.0.1:19952"
