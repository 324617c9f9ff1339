"""The emulator's ArduCopter personality driven with pymavlink's mavutil, as a raw ArduPilot user would.

The emulator runs in lockstep with no lockstep client, so the test moves simulated time itself
(``emu.step``) and the 42 s arming delay, GUID_TIMEOUT and DISARM_DELAY cost no wall time; the
arming delay is shortened to DELAY s of sim time. Expected values are the observations of ArduCopter
SITL 4.7 (/work/shared/docs/ardupilot-notes.md).
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from collections.abc import Callable, Iterator
from typing import Any

import pytest

from sitl.mavlink import ClockMode, Emulator, PortLayout
from sitl.mavlink.ardupilot import AP_PARAM_DEFS, ORIGIN_FRACTION
from swarmctl.mavlink import dialect

DELAY = 8.0  # s of sim time before the EKF allows arming (the real one: 42 s)
ORIGIN = ORIGIN_FRACTION * DELAY  # s: the EKF origin, LOCAL_POSITION_NED and the home from here
T = 0.1
ACCEPTED, DENIED, FAILED = 0, 2, 4
NAN = math.nan
PREARM = 0x10000000
VELOCITY, ACCELERATION = 3527, 3135
LOCAL_NED = 1

MakeEmu = Callable[..., Emulator]


class Drive:
    """One mavutil connection to one vehicle of a lockstep emulator whose clock the test turns."""

    def __init__(self, emu: Emulator, master: Any, sysid: int) -> None:
        self.emu = emu
        self.master = master
        self.sysid = sysid
        self.seen: list[Any] = []

    def pump(self) -> list[Any]:
        out = []
        while (m := self.master.recv_match(blocking=False)) is not None:
            # SWARM_STEP is the emulator's lockstep clock, not ArduPilot's: not part of what is checked.
            if m.get_type() not in ("BAD_DATA", "SWARM_STEP"):
                out.append(m)
        self.seen += out
        return out

    def run(self, seconds: float, every: Callable[[], None] | None = None) -> list[Any]:
        """Advance sim time by ``seconds``, calling ``every`` before each period; what arrived meanwhile."""
        out = []
        for _ in range(round(seconds / T)):
            if every is not None:
                every()
            self.emu.step()
            out += self.pump()
        return out

    def command(self, command: int, *params: float) -> tuple[int, list[Any]]:
        """COMMAND_LONG and its one COMMAND_ACK's result, with what else came back."""
        p = list(params) + [0.0] * (7 - len(params))
        self.master.mav.command_long_send(self.sysid, 1, command, 0, *p)
        self.emu.poll(0.0)
        got = self.pump()
        acks = [m for m in got if m.get_type() == "COMMAND_ACK" and m.command == command]
        assert len(acks) == 1, got
        return int(acks[0].result), got

    def interval(self, msgid: int, hz: float) -> None:
        assert self.command(511, msgid, 1e6 / hz)[0] == ACCEPTED

    def setpoint(
        self,
        mask: int,
        vel: tuple[float, float, float] = (0, 0, 0),
        acc: tuple[float, float, float] = (0, 0, 0),
        frame: int = LOCAL_NED,
    ) -> None:
        self.master.mav.set_position_target_local_ned_send(0, self.sysid, 1, frame, mask, 0, 0, 0, *vel, *acc, 0, 0)

    def last(self, kind: str) -> Any:
        return next(m for m in reversed(self.seen) if m.get_type() == kind)

    def airborne(self, altitude: float = 10.0) -> None:
        """Booted, streams on, GUIDED, armed and at ``altitude`` m above home."""
        self.run(max(0.0, DELAY + 0.2 - self.emu.time_s))
        for msgid, hz in ((32, 10.0), (1, 1.0), (245, 1.0), (85, 5.0)):
            self.interval(msgid, hz)
        self.master.set_mode("GUIDED")
        self.emu.poll(0.0)
        assert self.command(400, 1)[0] == ACCEPTED
        assert self.command(22, 0, 0, 0, 0, 0, 0, altitude)[0] == ACCEPTED
        self.run(14.0)
        assert self.last("LOCAL_POSITION_NED").z == pytest.approx(-altitude, abs=0.1)


@pytest.fixture
def make_drive(make_emulator: MakeEmu, ports: PortLayout) -> Iterator[Callable[..., Drive]]:
    """``make_drive(*autopilots)``: vehicles 5 m apart along y with these personalities, mavutil on the first."""
    masters: list[Any] = []

    def make(*autopilots: str) -> Drive:
        spawn = tuple((0.0, 5.0 * i) for i in range(len(autopilots)))
        emu = make_emulator(spawn, clock=ClockMode.LOCKSTEP, autopilots=autopilots, ardupilot_arming_delay_s=DELAY)
        masters.append(dialect.mavlink_connection(f"udpin:127.0.0.1:{ports.api_remote(0)}", source_system=245))
        d = Drive(emu, masters[-1], 1)
        d.run(1.0)  # the first HEARTBEAT tells mavutil where the vehicle is
        return d

    yield make
    for master in masters:
        master.close()


@pytest.fixture
def ardu(make_drive: Callable[..., Drive]) -> Drive:
    """One ArduCopter."""
    return make_drive("ardupilot")


def test_only_heartbeats_until_streams_are_asked_for_then_intervals_in_sim_time(ardu: Drive) -> None:
    d = ardu
    hb = d.last("HEARTBEAT")
    assert (hb.autopilot, hb.type, hb.get_srcSystem(), hb.get_srcComponent()) == (3, 2, 1, 1)
    assert d.master.flightmode == "STABILIZE" and d.master.mavlink20()
    assert {"GUIDED", "LOITER", "RTL", "LAND", "BRAKE", "ALT_HOLD"} <= set(d.master.mode_mapping())
    # LOCAL_POSITION_NED asked for now only starts with the EKF origin.
    d.interval(32, 10.0)
    early = d.run(ORIGIN - d.emu.time_s - 0.2)
    assert {m.get_type() for m in early} <= {"HEARTBEAT", "STATUSTEXT"}, {m.get_type() for m in early}
    later = d.run(3.0)
    kinds = [m.get_type() for m in later]
    assert kinds.count("HOME_POSITION") == kinds.count("GPS_GLOBAL_ORIGIN") == 1  # once, when set
    assert "EKF3 IMU0 origin set" in [m.text for m in later if m.get_type() == "STATUSTEXT"]
    positions = [m for m in later if m.get_type() == "LOCAL_POSITION_NED"]
    assert positions[0].time_boot_ms >= ORIGIN * 1000 - 100
    assert set(kinds) <= {"HEARTBEAT", "STATUSTEXT", "HOME_POSITION", "GPS_GLOBAL_ORIGIN", "LOCAL_POSITION_NED"}
    # 10 Hz of sim time: 20 in 2 s, however fast the wall clock runs.
    n = sum(m.get_type() == "LOCAL_POSITION_NED" for m in d.run(2.0))
    assert 19 <= n <= 21
    assert sum(m.get_type() == "HEARTBEAT" for m in d.run(3.0)) in (3, 4)  # 1 Hz of sim time


def test_modes_change_disarmed_by_command_and_legacy_set_mode(ardu: Drive) -> None:
    d = ardu
    d.master.set_mode("GUIDED")  # mavutil: DO_SET_MODE(1, 4) for ArduPilot
    d.emu.poll(0.0)
    ack = next(m for m in d.pump() if m.get_type() == "COMMAND_ACK")
    assert (ack.command, ack.result, ack.target_system) == (176, ACCEPTED, 245)
    assert d.emu.vehicle(0).copter_mode == 4  # at once
    d.run(1.0)
    assert d.master.flightmode == "GUIDED" and d.last("HEARTBEAT").base_mode & 8  # GUIDED_ENABLED
    d.master.mav.set_mode_send(1, 1, 5)  # the legacy message: LOITER
    d.emu.poll(0.0)
    ack = next(m for m in d.pump() if m.get_type() == "COMMAND_ACK")
    assert (ack.command, ack.result) == (11, ACCEPTED)
    for name, number in (("LAND", 9), ("RTL", 6), ("BRAKE", 17), ("ALT_HOLD", 2), ("STABILIZE", 0)):
        assert d.command(176, 1, number)[0] == ACCEPTED
        d.run(1.0)
        assert d.master.flightmode == name
    assert d.command(176, 1, 99)[0] == FAILED  # no such mode
    assert d.command(176, 1, 1)[0] == FAILED  # ACRO: a real mode the emulator does not fly
    assert d.emu.vehicle(0).copter_mode == 0 and not d.emu.vehicle(0).armed


def test_arming_refused_until_the_ekf_is_ready_then_takeoff_and_auto_disarm(ardu: Drive) -> None:
    d = ardu
    d.interval(1, 1.0)
    d.interval(32, 10.0)
    d.master.set_mode("GUIDED")
    d.emu.poll(0.0)
    result, got = d.command(400, 1)
    assert result == FAILED
    texts = {m.text for m in got if m.get_type() == "STATUSTEXT"}
    assert {"Arm: Gyros inconsistent", "AHRS: waiting for home", "Need Position Estimate"} <= texts
    assert all(m.severity == 2 for m in got if m.get_type() == "STATUSTEXT")
    assert d.command(22, 0, 0, 0, 0, 0, 0, 10.0)[0] == FAILED  # NAV_TAKEOFF disarmed
    d.run(2.0)
    assert not d.last("SYS_STATUS").onboard_control_sensors_health & PREARM
    d.run(DELAY - d.emu.time_s + 1.0)
    assert d.last("SYS_STATUS").onboard_control_sensors_health & PREARM
    assert "EKF3 IMU0 is using GPS" in [m.text for m in d.seen if m.get_type() == "STATUSTEXT"]
    assert d.command(400, 1)[0] == ACCEPTED
    d.run(1.0)
    assert d.master.motors_armed()
    d.run(10.0)  # DISARM_DELAY: no takeoff, so it disarms itself
    assert not d.emu.vehicle(0).armed and not d.master.motors_armed()
    assert d.command(400, 1)[0] == ACCEPTED
    assert d.command(22, 0, 0, 0, 0, 0, 0, 10.0)[0] == ACCEPTED  # param 7: m above home
    d.run(9.5)
    assert d.last("LOCAL_POSITION_NED").z < -9.5 and d.emu.vehicle(0).copter_mode == 4  # still GUIDED
    assert d.command(22, 0, 0, 0, 0, 0, 0, 20.0)[0] == FAILED  # already flying
    assert d.command(176, 1, 9)[0] == ACCEPTED  # LAND: fast to LAND_ALT_LOW, then 0.5 m/s, then disarmed
    d.run(20.0)
    assert d.emu.vehicle(0).armed
    d.run(6.0)
    st = d.emu.vehicle(0)
    assert not st.armed and st.landed and st.copter_mode == 9


def test_guided_velocity_is_tracked_never_acknowledged_and_times_out(ardu: Drive) -> None:
    d = ardu
    d.airborne()
    got = d.run(4.0, lambda: d.setpoint(VELOCITY, (3.0, 0.0, 0.0)))
    assert not any(m.get_type() == "COMMAND_ACK" for m in got)  # ArduPilot never answers a setpoint
    lpn = d.last("LOCAL_POSITION_NED")
    assert lpn.vx == pytest.approx(3.0, abs=0.05) and abs(lpn.vy) < 0.02 and abs(lpn.vz) < 0.05
    echo = d.last("POSITION_TARGET_LOCAL_NED")
    assert echo.type_mask == 3079 and echo.vx == pytest.approx(3.0)  # velocity plus acceleration
    d.run(1.0)  # GUID_TIMEOUT is 3 s: it keeps going, then stops and holds (still GUIDED)
    assert d.last("LOCAL_POSITION_NED").vx > 2.9
    d.run(5.0)
    lpn = d.last("LOCAL_POSITION_NED")
    assert math.hypot(lpn.vx, lpn.vy) < 0.06 and d.emu.vehicle(0).copter_mode == 4
    d.run(2.0, lambda: d.setpoint(VELOCITY, (0.0, 2.0, -1.0)))  # east and up
    lpn = d.last("LOCAL_POSITION_NED")
    assert (lpn.vx, lpn.vy, lpn.vz) == pytest.approx((0.0, 2.0, -1.0), abs=0.1)


def test_acceleration_targets_are_integrated(ardu: Drive) -> None:
    d = ardu
    d.airborne()
    d.run(3.0, lambda: d.setpoint(ACCELERATION, acc=(1.0, 0.0, 0.0)))
    assert 2.6 <= d.last("LOCAL_POSITION_NED").vx <= 2.75  # SITL: 2.6-2.7 m/s after 3 s
    echo = d.last("POSITION_TARGET_LOCAL_NED")
    assert echo.type_mask == 3135 and echo.afx == pytest.approx(1.0)
    d.run(3.0, lambda: d.setpoint(ACCELERATION, acc=(-1.0, 0.0, 0.0)))
    assert 0.25 <= d.last("LOCAL_POSITION_NED").vx <= 0.5  # SITL: 0.3-0.5 m/s


def test_setpoints_outside_guided_are_ignored_and_bad_ones_stop_the_vehicle(ardu: Drive) -> None:
    d = ardu
    d.airborne()
    assert d.command(176, 1, 5)[0] == ACCEPTED  # LOITER
    got = d.run(2.0, lambda: d.setpoint(VELOCITY, (2.0, 0.0, 0.0)))
    assert abs(d.last("LOCAL_POSITION_NED").vx) < 0.01 and d.emu.stats.ignored_setpoint == 20
    assert not any(m.get_type() == "COMMAND_ACK" for m in got)
    assert d.command(176, 1, 4)[0] == ACCEPTED
    for bad in (dict(frame=6), dict(mask=VELOCITY & ~0x1C0 | 0x200)):  # GLOBAL_RELATIVE_ALT_INT; force + accel
        d.run(2.0, lambda: d.setpoint(VELOCITY, (3.0, 0.0, 0.0)))
        assert d.last("LOCAL_POSITION_NED").vx > 2.5
        d.setpoint(bad.get("mask", VELOCITY), (3.0, 0.0, 0.0), frame=bad.get("frame", LOCAL_NED))
        d.run(3.0)
        assert abs(d.last("LOCAL_POSITION_NED").vx) < 0.1  # stopped and holding, long before GUID_TIMEOUT
    assert d.emu.stats.rejected_setpoint == 2


def test_parameters_have_ardupilot_names_and_travel_c_cast(ardu: Drive) -> None:
    d = ardu
    m = d.master.mav
    m.param_request_read_send(1, 1, b"GUID_TIMEOUT", -1)
    d.emu.poll(0.0)
    value = next(x for x in d.pump() if x.get_type() == "PARAM_VALUE")
    assert (value.param_id, value.param_value, value.param_type) == ("GUID_TIMEOUT", 3.0, 9)
    assert value.param_count == len(AP_PARAM_DEFS)
    for name, wire, kind in ((b"GUID_TIMEOUT", 1.5, 9), (b"FS_GCS_ENABLE", 5.0, 2), (b"WPNAV_SPEED", 500.0, 9)):
        m.param_set_send(1, 1, name, wire, kind)
        d.emu.poll(0.0)
        echo = next(x for x in d.pump() if x.get_type() == "PARAM_VALUE")
        assert (echo.param_id, echo.param_value, echo.param_type) == (name.decode(), wire, kind)
    assert d.emu.get_param(0, "GUID_TIMEOUT") == 1.5
    assert d.emu.params.get(0, "COM_OF_LOSS_T") == 1.5 and d.emu.params.get(0, "NAV_DLL_ACT") == 3  # Land
    assert d.emu.params.get(0, "MPC_XY_VEL_MAX") == 5.0  # cm/s on the wire, m/s inside
    for name in (b"MAV_SYSID", b"SYSID_THISMAV", b"COM_OF_LOSS_T"):
        m.param_request_read_send(1, 1, name, -1)
    d.emu.poll(0.0)
    values = [x for x in d.pump() if x.get_type() == "PARAM_VALUE"]
    assert [(x.param_id, x.param_value) for x in values] == [("MAV_SYSID", 1.0)]  # the others do not exist


def test_each_vehicle_is_local_to_its_own_home_and_personalities_mix(
    make_drive: Callable[..., Drive], ports: PortLayout
) -> None:
    d = make_drive("ardupilot", "ardupilot", "px4")
    d.interval(32, 10.0)
    second = dialect.mavlink_connection(f"udpin:127.0.0.1:{ports.api_remote(1)}", source_system=245)
    px4 = dialect.mavlink_connection(f"udpin:127.0.0.1:{ports.api_remote(2)}", source_system=245)
    try:
        other = Drive(d.emu, second, 2)
        other.run(1.0)
        other.interval(32, 10.0)
        d.run(ORIGIN + 1.0)
        for drive in (d, other):
            drive.pump()
            lpn = drive.last("LOCAL_POSITION_NED")
            assert (lpn.x, lpn.y, lpn.z) == (0.0, 0.0, 0.0)  # homes 5 m apart, each at its own origin
        home, home2 = d.last("HOME_POSITION"), other.last("HOME_POSITION")
        assert home2.latitude == home.latitude and home2.longitude > home.longitude  # 5 m east
        seen = []
        while (msg := px4.recv_match(blocking=False)) is not None:
            seen.append(msg)
        hb = [x for x in seen if x.get_type() == "HEARTBEAT"][-1]
        assert hb.autopilot == 12 and any(x.get_type() == "ATTITUDE" for x in seen)  # PX4 streams by default
    finally:
        second.close()
        px4.close()


def test_autopilot_version_in_both_personalities(make_drive: Callable[..., Drive], ports: PortLayout) -> None:
    """REQUEST_MESSAGE(148) and REQUEST_AUTOPILOT_CAPABILITIES answer ACCEPTED, then AUTOPILOT_VERSION: the
    ArduCopter one as ArduCopter 4.7.0-dev SITL sends it (capabilities 64495: MAVLink 2, local setpoints, no
    PARAM_ENCODE bit), the PX4 one as before. (ArduCopter's used to die in its handler: an AttributeError.)"""
    d = make_drive("ardupilot", "px4")
    px4 = Drive(d.emu, dialect.mavlink_connection(f"udpin:127.0.0.1:{ports.api_remote(1)}", source_system=245), 2)
    try:
        px4.run(1.0)
        d.pump()
        versions = {}
        for name, drive in (("ardupilot", d), ("px4", px4)):
            for command, params in ((512, (148.0,)), (520, (1.0,))):
                result, got = drive.command(command, *params)
                kinds = [m.get_type() for m in got]
                assert result == ACCEPTED and kinds.count("AUTOPILOT_VERSION") == 1, kinds
                assert kinds.index("COMMAND_ACK") < kinds.index("AUTOPILOT_VERSION")  # the message follows its ACK
                versions[name] = next(m for m in got if m.get_type() == "AUTOPILOT_VERSION")
        apv, px4v = versions["ardupilot"], versions["px4"]
        assert apv.capabilities == 64495
        assert not apv.capabilities & (16 | 1 << 17)  # neither PARAM_ENCODE_BYTEWISE nor PARAM_ENCODE_C_CAST
        assert apv.capabilities & 8192 and apv.capabilities & 128  # MAVLINK2, SET_POSITION_TARGET_LOCAL_NED
        assert apv.flight_sw_version == (4 << 24 | 7 << 16 | 0 << 8 | 0)  # 4.7.0, FIRMWARE_VERSION_TYPE_DEV
        assert bytes(apv.flight_custom_version) == b"90700977"
        assert px4v.capabilities & 16 and px4v.flight_sw_version == (1 << 24 | 15 << 16 | 255)
        assert d.command(520, 0.0)[0] == FAILED  # ArduPilot answers param 1 = 1 only
        assert d.emu.stats.handler_errors == 0
    finally:
        px4.master.close()


def test_a_nan_param_that_kills_arducopter_sitl_is_refused_and_logged(
    make_drive: Callable[..., Drive], ports: PortLayout, caplog: pytest.LogCaptureFixture
) -> None:
    """Real ArduCopter SITL dies of a floating point exception on a NaN in a command it compares or converts
    (SET_MESSAGE_INTERVAL params 3-7, COMPONENT_ARM_DISARM param 2, params 5 and 6 of any COMMAND_LONG). The
    personality refuses any NaN (DENIED, as hardware does) and logs it as the crash it would be; PX4 takes NaN
    as "unused"."""
    caplog.set_level(logging.ERROR, logger="sitl.mavlink.emulator")
    d = make_drive("ardupilot", "px4")
    px4 = Drive(d.emu, dialect.mavlink_connection(f"udpin:127.0.0.1:{ports.api_remote(1)}", source_system=245), 2)
    try:
        px4.run(1.0)
        d.run(DELAY + 0.5 - d.emu.time_s)  # armable
        d.master.set_mode("GUIDED")
        d.emu.poll(0.0)
        d.pump()
        assert d.command(511, 32, 1e5, NAN, NAN, NAN, NAN, NAN)[0] == DENIED
        assert d.command(400, 1, NAN)[0] == DENIED
        d.master.mav.command_int_send(1, 1, 0, 176, 0, 0, 1.0, 4.0, NAN, 0.0, 0, 0, 0.0)  # DO_SET_MODE, param 3
        d.emu.poll(0.0)
        assert [(m.command, m.result) for m in d.pump() if m.get_type() == "COMMAND_ACK"] == [(176, DENIED)]
        got = d.run(1.0)
        assert not d.emu.vehicle(0).armed and "LOCAL_POSITION_NED" not in {m.get_type() for m in got}  # none took
        crashes = [r for r in caplog.records if r.levelno == logging.ERROR and "floating point exception" in r.message]
        assert len(crashes) == 3 and "COMMAND_LONG 511 param3" in crashes[0].message
        assert "COMMAND_LONG 400 param2" in crashes[1].message and "COMMAND_INT 176 param3" in crashes[2].message
        assert d.command(400, 1, NAN)[0] == DENIED  # again: counted, not logged again
        assert d.emu.stats.would_crash_ardupilot == 4 and len(caplog.records) == 3
        assert d.command(400, 1, 0)[0] == ACCEPTED  # the same command without the NaN
        # PX4: NaN is "unused".
        px4.pump()  # what its default streams queued meanwhile
        assert px4.command(511, 32, 1e5, NAN, NAN, NAN, NAN, NAN)[0] == ACCEPTED
        assert px4.command(400, 1, NAN)[0] == ACCEPTED and d.emu.vehicle(1).armed
        assert d.emu.stats.would_crash_ardupilot == 4
    finally:
        px4.master.close()


def test_message_intervals_as_arducopter(ardu: Drive) -> None:
    """SET_MESSAGE_INTERVAL of a message ArduCopter has no ap_message for (ODOMETRY, ALTITUDE) is DENIED with
    its STATUSTEXT; GET_MESSAGE_INTERVAL and REQUEST_MESSAGE answer as ArduPilot."""
    d = ardu
    for msgid in (331, 141):
        result, got = d.command(511, msgid, 1e5)
        assert result == DENIED
        assert [(m.severity, m.text) for m in got if m.get_type() == "STATUSTEXT"] == [
            (6, f"No ap_message for mavlink id ({msgid})")]
    for msgid in (32, 1, 245, 0, 147, 242, 31):
        assert d.command(511, msgid, 1e6)[0] == ACCEPTED
    for msgid, interval in ((32, 1_000_000), (30, -1), (331, 0)):  # streamed, could be, cannot be
        result, got = d.command(510, msgid)
        answers = [(m.message_id, m.interval_us) for m in got if m.get_type() == "MESSAGE_INTERVAL"]
        assert result == ACCEPTED and answers == [(msgid, interval)]
    assert d.command(512, 331)[0] == FAILED  # REQUEST_MESSAGE: no ap_message either
    assert d.command(512, 242)[0] == ACCEPTED


def test_request_data_stream_turns_on_arducopters_stream_groups(
    make_drive: Callable[..., Drive], ports: PortLayout
) -> None:
    """REQUEST_DATA_STREAM as ArduCopter takes it: a group (or ALL) at a rate, on that link, no answer; rate 0
    or start_stop 0 stops it. The groups carry what the emulator can send of ArduCopter's (docs/sitl.md)."""
    d = make_drive("ardupilot", "px4")
    px4 = dialect.mavlink_connection(f"udpin:127.0.0.1:{ports.api_remote(1)}", source_system=245)
    try:
        d.run(ORIGIN + 0.5 - d.emu.time_s)  # the EKF origin is set: LOCAL_POSITION_NED can come
        d.master.mav.request_data_stream_send(1, 1, 0, 4, 1)  # MAV_DATA_STREAM_ALL at 4 Hz
        d.emu.poll(0.0)
        counts = Counter(m.get_type() for m in d.run(5.0))
        groups = {"SYS_STATUS", "GPS_RAW_INT",  # EXTENDED_STATUS
                  "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED",  # POSITION
                  "ATTITUDE", "VFR_HUD", "SYSTEM_TIME", "BATTERY_STATUS"}  # EXTRA1, EXTRA2, EXTRA3
        assert set(counts) - {"HEARTBEAT", "STATUSTEXT"} == groups, counts
        assert all(19 <= counts[name] <= 21 for name in groups), counts  # 4 Hz of sim time
        d.master.mav.request_data_stream_send(1, 1, 6, 10, 1)  # POSITION at 10 Hz
        d.emu.poll(0.0)
        counts = Counter(m.get_type() for m in d.run(2.0))
        assert 19 <= counts["LOCAL_POSITION_NED"] <= 21 and 19 <= counts["GLOBAL_POSITION_INT"] <= 21
        assert 7 <= counts["ATTITUDE"] <= 9
        d.master.mav.request_data_stream_send(1, 1, 0, 0, 1)  # rate 0: everything off
        d.emu.poll(0.0)
        d.run(0.5)
        assert {m.get_type() for m in d.run(2.0)} <= {"HEARTBEAT", "STATUSTEXT"}
        d.master.mav.request_data_stream_send(1, 1, 10, 5, 1)  # EXTRA1 at 5 Hz ...
        d.emu.poll(0.0)
        assert Counter(m.get_type() for m in d.run(2.0))["ATTITUDE"] in (9, 10, 11)
        d.master.mav.request_data_stream_send(1, 1, 10, 5, 0)  # ... and stopped by start_stop 0
        d.emu.poll(0.0)
        d.run(0.5)
        assert "ATTITUDE" not in {m.get_type() for m in d.run(2.0)}
        assert not any(m.get_type() == "COMMAND_ACK" for m in d.seen)  # ArduPilot answers nothing
        # PX4 ignores REQUEST_DATA_STREAM: its default rates stay.
        px4.mav.request_data_stream_send(2, 1, 0, 1, 1)
        d.emu.poll(0.0)
        while px4.recv_match(blocking=False) is not None:
            pass
        d.emu.advance(1.0)
        seen = []
        while (msg := px4.recv_match(blocking=False)) is not None:
            seen.append(msg.get_type())
        assert 99 <= seen.count("ATTITUDE") <= 101
    finally:
        px4.close()
