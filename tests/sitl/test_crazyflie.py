"""The emulator's Crazyflie personality driven by cflib's own code paths over its UDP driver: scan,
connect (platform version, log and param TOCs, the TOC cache, parameter values), log blocks, parameter
writes, the high-level commander, the commander watchdog, the supervisor and its emergency-stop
watchdog, the sensor feed, and the command line."""

from __future__ import annotations

import gc
import math
import socket
import threading
import time
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

cflib_crtp = pytest.importorskip("cflib.crtp")

from cflib.crazyflie import Crazyflie  # noqa: E402
from cflib.crazyflie.log import LogConfig  # noqa: E402
from cflib.crazyflie.syncCrazyflie import SyncCrazyflie  # noqa: E402

from sitl.crazyflie import crtp  # noqa: E402
from sitl.crazyflie.cli import main as cli_main  # noqa: E402
from sitl.crazyflie.firmware import LOG_TOC, PARAM_TOC  # noqa: E402
from sitl.crazyflie.server import BASE_PORT, FEED_OFFSET, CrazyflieSwarm, SwarmConfig  # noqa: E402
from sitl.mavlink.sensing import ExactSensors  # noqa: E402
from swarmctl.mavlink import dialect  # noqa: E402
from tests.conftest import free_port_block  # noqa: E402

if not cflib_crtp.CLASSES:  # cflib's drivers, once per process (a second init lists each twice)
    cflib_crtp.init_drivers()




@pytest.fixture
def swarm() -> Iterator[Callable[..., CrazyflieSwarm]]:
    """Start personalities (closed after the test): ``swarm(n, **config)``."""
    made: list[CrazyflieSwarm] = []

    def make(n: int = 1, sensors: Any = None, **kw: Any) -> CrazyflieSwarm:
        kw.setdefault("base_port", free_port_block(n, FEED_OFFSET))
        s = CrazyflieSwarm(SwarmConfig.grid(n, **kw), sensors)
        s.start()
        made.append(s)
        return s

    yield make
    for s in made:
        s.close()


@pytest.fixture
def connect(swarm: Any) -> Iterator[Callable[[str], SyncCrazyflie]]:
    """Open cflib connections (``connect(uri)``), closed together after the test (before the swarms):
    cflib's close waits up to a second for its receive threads, once per link."""
    opened: list[SyncCrazyflie] = []

    def make(uri: str, **kw: Any) -> SyncCrazyflie:
        scf = SyncCrazyflie(uri, cf=Crazyflie(**kw))
        scf.open_link()
        opened.append(scf)
        return scf

    yield make
    threads = [threading.Thread(target=scf.close_link) for scf in opened]
    for t in threads:
        t.start()
    for t in threads:
        t.join(5.0)


def _wait(cond: Callable[[], bool], timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > end:
            raise AssertionError(f"not within {timeout} s: {what}")
        time.sleep(0.01)


def test_wire_format_and_toc_items() -> None:
    assert crtp.header(crtp.PORT_LINK, 3) == 0xFF and crtp.decode(crtp.NULL_PACKET) == (15, 3, b"")
    assert crtp.encode(crtp.PORT_LOG, crtp.LOG_DATA, b"\x01") == b"\x5e\x01"
    with pytest.raises(ValueError):
        crtp.encode(crtp.PORT_LOG, 0, bytes(31))
    for entry in (*LOG_TOC, *PARAM_TOC):
        assert len(crtp.toc_item_v2(0, crtp.log_toc_item(entry))) <= crtp.MAX_PAYLOAD


def test_cflib_scans_connects_and_downloads_both_tocs_then_uses_its_cache(
    swarm: Any, connect: Any, tmp_path: Path
) -> None:
    try:
        s = swarm(2, base_port=BASE_PORT)  # where cflib's UDP scan looks
    except OSError:
        pytest.skip(f"port {BASE_PORT} is taken (a Crazyflie simulator is running here)")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ResourceWarning)  # cflib's scan leaks a socket per refused port
        found = cflib_crtp.scan_interfaces()
        gc.collect()
    assert [uri for uri, _ in found if uri.startswith("udp://")] == s.uris()

    cache = tmp_path / "toc"
    for attempt in range(2):  # the second connect takes both TOCs from cflib's cache (same CRCs)
        scf = connect(s.uris()[attempt], rw_cache=str(cache))
        scf.wait_for_params()
        cf = scf.cf
        assert cf.platform.get_protocol_version() == 12
        log_names = {f"{g}.{n}": e.ctype for g, names in cf.log.toc.toc.items() for n, e in names.items()}
        assert log_names["stateEstimate.x"] == "float" and log_names["supervisor.info"] == "uint16_t"
        assert len(log_names) == len(LOG_TOC)
        assert cf.param.get_value("stabilizer.estimator") == "2"
        assert cf.param.toc.get_element_by_complete_name("deck.bcLoco").get_readable_access() == "RO"
        assert len(list(cache.glob("*.json"))) == 2, attempt  # one per TOC: log and param


def test_log_blocks_carry_the_state_estimate_and_param_writes_reach_the_firmware(swarm: Any, connect: Any) -> None:
    s = swarm(2, spacing=1.5)  # vehicle 1 spawns at north 0, east 1.5: Crazyflie y = -1.5
    scf = connect(s.uris()[1])
    got: list[tuple[int, dict[str, float]]] = []
    block = LogConfig("state", 20)
    for name in ("x", "y", "z", "vx", "vy", "vz"):
        block.add_variable(f"stateEstimate.{name}", "float")
    status = LogConfig("status", 100)
    status.add_variable("pm.vbat")
    status.add_variable("supervisor.info")
    scf.cf.log.add_config(block)
    scf.cf.log.add_config(status)
    block.data_received_cb.add_callback(lambda ts, data, _: got.append((ts, data)))
    statuses: list[dict[str, float]] = []
    status.data_received_cb.add_callback(lambda ts, data, _: statuses.append(data))
    block.start()
    status.start()
    _wait(lambda: len(got) >= 10 and bool(statuses), 2.0, "ten log packets")
    block.stop()
    stamps = np.diff([ts for ts, _ in got[:10]])
    assert np.all((stamps >= 10) & (stamps <= 40))  # 20 ms apart on the vehicle's clock
    assert got[-1][1]["stateEstimate.x"] == 0.0 and got[-1][1]["stateEstimate.y"] == pytest.approx(-1.5)
    assert got[-1][1]["stateEstimate.z"] == 0.0
    assert statuses[-1]["pm.vbat"] == pytest.approx(4.2, abs=0.01)
    assert int(statuses[-1]["supervisor.info"]) & crtp.SUP_IS_ARMED  # auto-arming

    scf.wait_for_params()
    updated = threading.Event()
    scf.cf.param.add_update_callback(group="commander", name="enHighLevel", cb=lambda *_: updated.set())
    scf.cf.param.set_value("commander.enHighLevel", "1")
    assert updated.wait(2.0) and scf.cf.param.get_value("commander.enHighLevel") == "1"
    assert s.firmware[1].params["commander.enHighLevel"] == 1.0
    with pytest.raises(AttributeError):
        scf.cf.param.set_value("deck.bcLoco", "1")


def test_the_watchdogs_spare_high_level_flight_only(swarm: Any, connect: Any) -> None:
    """Three vehicles at once: A in a high-level takeoff, B on low-level velocity setpoints that stop,
    C armed (as a brushless Crazyflie) on emergency-stop watchdog pings that stop."""
    s = swarm(2, spacing=1.5)
    armed = swarm(1, require_arming=True)
    a, b, c = s.firmware[0], s.firmware[1], armed.firmware[0]
    cfa, cfb, cfc = connect(s.uris()[0]).cf, connect(s.uris()[1]).cf, connect(armed.uris()[0]).cf
    for cf in (cfa, cfb):
        cf.param.set_value("commander.enHighLevel", "1")
    assert "Can be armed" in cfc.supervisor.read_state_list() and not cfc.supervisor.is_armed
    cfc.commander.send_position_setpoint(0.0, 0.0, 0.5, 0.0)
    _wait(lambda: a.params["commander.enHighLevel"] == 1.0 == b.params["commander.enHighLevel"], 2.0, "params")
    assert not armed.motors[0]  # not armed: nothing runs
    cfc.supervisor.send_arming_request(True)
    _wait(lambda: c.armed, 1.0, "armed")
    cfa.high_level_commander.takeoff(0.5, 1.0)
    cfb.high_level_commander.takeoff(0.5, 1.0)
    time.sleep(0.1)
    assert a.setpoint_kind == "takeoff" and a.hl_active
    for _ in range(6):
        cfb.commander.send_velocity_world_setpoint(0.2, 0.0, 0.0, 0.0)  # low level: the planner stops
        cfc.commander.send_position_setpoint(0.0, 0.0, 0.5, 0.0)
        cfc.supervisor.send_emergency_stop_watchdog()
        time.sleep(0.05)
    assert b.setpoint_kind == "velocity" and not b.hl_active
    assert armed.motors[0] and cfc.supervisor.is_armed and cfc.supervisor.is_flying
    quiet = time.monotonic()  # B hears nothing more; C still gets setpoints, but no more pings
    seen: dict[str, float] = {}
    while time.monotonic() - quiet < 2.4:
        cfc.commander.send_position_setpoint(0.0, 0.0, 0.5, 0.0)
        now = time.monotonic() - quiet
        if b.setpoint_kind == "level" and s.motors[1]:
            seen.setdefault("b level", now)
        if not s.motors[1]:
            seen.setdefault("b off", now)
        if c.locked:
            seen.setdefault("c locked", now)
        time.sleep(0.01)
    assert 0.45 < seen["b level"] < 0.7  # the commander watchdog levels it after 0.5 s
    assert 1.9 < seen["b off"] < 2.2  # and stops its motors after 2 s
    # 1 s after the last ping, which left up to one ping period before ``quiet`` (measured 0.946-1.0 s).
    assert 0.85 < seen["c locked"] < 1.2 and not armed.motors[0]
    assert a.setpoint_kind == "takeoff" and a.hl_active and s.motors[0]  # 2.4 s without a packet: still up
    assert s.positions_world()[0, 2] == pytest.approx(-0.5, abs=0.05)
    assert cfc.supervisor.is_locked
    cfc.supervisor.send_arming_request(True)  # locked until rebooted
    time.sleep(0.05)
    assert not armed.motors[0] and "Is locked" in cfc.supervisor.read_state_list()


def test_the_sensor_feed_carries_ranges_and_detections_on_the_vehicles_clock(swarm: Any) -> None:
    base = free_port_block(2, FEED_OFFSET)
    feed = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    feed.bind(("127.0.0.1", base + FEED_OFFSET + 1))
    feed.settimeout(2.0)
    try:
        s = swarm(2, sensors=ExactSensors(target_world=[0.0, 0.0, 0.0]), base_port=base, spacing=2.0)
        mav = dialect.load().MAVLink(None)
        msgs: list[Any] = []
        while len({m.get_type() for m in msgs}) < 2:
            msgs += mav.parse_buffer(feed.recv(2048)) or []
    finally:
        feed.close()
    ranges = next(m for m in msgs if m.get_type() == "UWB_RANGE_SET")
    seen = next(m for m in msgs if m.get_type() == "TARGET_DETECTION")
    assert ranges.get_srcSystem() == 2 and ranges.count == 1 and ranges.peer_sysid[0] == 1
    assert ranges.range[0] == pytest.approx(2.0)
    assert (seen.x, seen.y) == pytest.approx((0.0, -2.0))  # target minus vehicle, NED
    assert ranges.time_usec % 100_000 == 0 and ranges.time_usec <= s.time_s * 1e6 + 1


def test_the_command_line_prints_one_uri_per_vehicle(capsys: pytest.CaptureFixture[str]) -> None:
    base = free_port_block(3, FEED_OFFSET)
    lines: list[str] = []
    assert cli_main(["--vehicles", "3", "--base-port", str(base), "--duration", "0.2"], out=lines.append) == 0
    vehicles = [ln for ln in lines if ln.startswith("vehicle ")]
    assert len(vehicles) == 3 and f"udp://127.0.0.1:{base + 2}" in vehicles[2]
    assert f"sensor feed udp 127.0.0.1:{base + FEED_OFFSET + 2}" in vehicles[2]
    assert math.isfinite(float(lines[0].split("sensor period ")[1].split()[0]))
