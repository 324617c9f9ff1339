"""The flight sequence over in-memory links against a scripted PX4 stand-in, on a manual clock.

The stand-in (``ScriptedPx4``) is deliberately small: it answers commands as a test tells it to and
moves vertically, so the tests can reach every branch of the sequence (timeouts, refusals, failsafes)
deterministically. The real emulator flies the same sequence in tests/runtime/test_fly.py.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field
from typing import Any

import pytest

from swarmctl.errors import CommandRejected, FlightAborted, LinkTimeout, PreflightError
from swarmctl.link import commands as cmds
from swarmctl.link.mavlink_link import MavlinkLink, memory_link_pair
from swarmctl.link.telemetry import VehicleTelemetry
from swarmctl.runtime.clock import ManualClock
from swarmctl.runtime.flight import Flight, FlightConfig, VehicleIO, preflight_problems, stream_plan

T = 0.1
HOME_ALT = 488.0
MODES = {name: main << 16 | sub << 24 for name, (main, sub) in cmds.PX4_MODES.items()}


@dataclass
class ScriptedPx4:
    """A vertical-only PX4 stand-in: HEARTBEAT, LOCAL_POSITION_NED, EXTENDED_SYS_STATE, SYS_STATUS,
    BATTERY_STATUS each tick, HOME_POSITION on request; commands answered per ``results`` (None: silence)."""

    link: MavlinkLink
    sysid: int
    autopilot: int = 12
    battery_pct: int = 90
    prearm_ok: bool = True
    results: dict[int, int | None] = field(default_factory=dict)
    statustext: str | None = None
    armed: bool = False
    mode: str = "HOLD"
    z: float = 0.0
    target_z: float = 0.0
    t_us: int = 0
    received: list[tuple[str, Any]] = field(default_factory=list)
    landed_for: float = 0.0
    climb_m_s: float = 3.0
    auto_disarm: bool = True
    answer_params: bool = True
    params: dict[str, float] = field(default_factory=dict)
    last_setpoint_us: int = 0
    silent: tuple[float, float] | None = None
    """(from, to) s of its own clock: a cut link, both ways (nothing in, nothing out)."""
    silent_out: tuple[float, float] | None = None
    """(from, to) s: only its telemetry is cut (it still hears)."""
    switch: tuple[float, str, str | None] | None = None
    """(at s, new mode, STATUSTEXT of severity 2 or None): the vehicle changes mode by itself; with a text it
    is a failsafe (HEARTBEAT system_status CRITICAL from then on, as PX4 reports one)."""
    failsafe: bool = False
    offboard_blocks_arming: bool = False
    """As PX4 left in Offboard after a landing: its pre-arm check fails there and ARM is refused."""
    positions_until: float = math.inf
    """From this time (s of its own clock) on it sends no LOCAL_POSITION_NED (heartbeats go on)."""

    def _cut(self, window: tuple[float, float] | None) -> bool:
        return window is not None and window[0] <= self.t_us * 1e-6 < window[1]

    def tick(self) -> None:
        out: list[tuple[str, dict[str, Any]]] = []
        if self._cut(self.silent):
            self.link.drain()  # lost on the way
            self._move()
            self.t_us += int(T * 1e6)
            if self.mode == "OFFBOARD" and self.t_us - self.last_setpoint_us > 1_000_000:
                self.mode = "HOLD"
            return
        for msg in self.link.drain():
            kind = msg.get_type()
            if kind == "COMMAND_LONG":
                self.received.append(
                    (kind, (msg.command, msg.param1, msg.param2, msg.param7, msg.confirmation))
                )
                result = self.results.get(msg.command, 0)
                if self.offboard_blocks_arming and self.mode == "OFFBOARD" and msg.command == 400:
                    result = 1
                if result is None:
                    continue
                if result == 0:
                    self._apply(msg)
                elif self.statustext:
                    out.append(
                        ("STATUSTEXT", {"severity": 4, "text": self.statustext, "id": 0, "chunk_seq": 0})
                    )
                out.append(
                    (
                        "COMMAND_ACK",
                        {
                            "command": msg.command,
                            "result": result,
                            "progress": 0,
                            "result_param2": 0,
                            "target_system": msg.get_srcSystem(),
                            "target_component": msg.get_srcComponent(),
                        },
                    )
                )
                if msg.command == 512 and result == 0 and int(msg.param1) == 242:
                    out.append(
                        (
                            "HOME_POSITION",
                            {
                                "latitude": 473977420,
                                "longitude": 85455940,
                                "altitude": int(HOME_ALT * 1000),
                                "x": 0,
                                "y": 0,
                                "z": 0,
                                "q": [1, 0, 0, 0],
                                "approach_x": 0,
                                "approach_y": 0,
                                "approach_z": 0,
                                "time_usec": self.t_us,
                            },
                        )
                    )
            elif kind == "SET_POSITION_TARGET_LOCAL_NED":
                self.received.append((kind, (msg.type_mask, msg.z)))
                self.last_setpoint_us = self.t_us
            elif kind == "PARAM_SET" and self.answer_params:
                name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
                self.params[name.rstrip("\x00")] = msg.param_value
                out.append(("PARAM_VALUE", {"param_id": msg.param_id, "param_value": msg.param_value,
                                            "param_type": msg.param_type, "param_count": 1, "param_index": 0}))
        if self.switch is not None and self.t_us * 1e-6 >= self.switch[0]:
            _, self.mode, text = self.switch
            self.switch = None
            if text is not None:
                self.failsafe = True
                out.append(("STATUSTEXT", {"severity": 2, "text": text, "id": 0, "chunk_seq": 0}))
        if self.mode == "OFFBOARD" and self.t_us - self.last_setpoint_us > 1_000_000:
            self.mode, self.failsafe = "HOLD", True  # PX4's offboard loss (COM_OF_LOSS_T 1 s, action Hold)
            out.append(("STATUSTEXT", {"severity": 2, "text": "Failsafe activated\t", "id": 0, "chunk_seq": 0}))
        self._move()
        self.t_us += int(T * 1e6)
        out += [m for m in self._telemetry() if m[0] != "LOCAL_POSITION_NED" or self.t_us * 1e-6 < self.positions_until]
        if not self._cut(self.silent_out):
            self.link.send(out)

    def _apply(self, msg: Any) -> None:
        c = msg.command
        if c == 400:
            self.armed = msg.param1 == 1.0
        elif c == 22:
            self.mode, self.target_z = "TAKEOFF", HOME_ALT - msg.param7
        elif c == 21:
            self.mode = "LAND"
        elif c == 176:
            self.mode = next(n for n, (m, s) in cmds.PX4_MODES.items() if (m, s) == (msg.param2, msg.param3))
            self.failsafe = False

    def _move(self) -> None:
        if not self.armed:
            return
        if self.mode == "TAKEOFF":
            self.z = max(self.target_z, self.z - self.climb_m_s * T)
            if self.z == self.target_z:
                self.mode = "HOLD"
        elif self.mode == "LAND":
            self.z = min(0.0, self.z + 3.0 * T)
            if self.z == 0.0:
                self.landed_for += T
                if self.landed_for >= 1.0 and self.auto_disarm:
                    self.armed, self.mode = False, "HOLD"

    def _telemetry(self) -> list[tuple[str, dict[str, Any]]]:
        base = 1 | (128 if self.armed else 0)
        # As PX4 reports it: the pre-arm check only in `health`, never in `present`.
        present = 0x1 | 0x2 | 0x200000
        prearm = self.prearm_ok and not (self.offboard_blocks_arming and self.mode == "OFFBOARD")
        health = present | (0x10000000 if prearm else 0)
        landed = 1 if self.z == 0.0 else 2
        return [
            (
                "HEARTBEAT",
                {
                    "type": 2,
                    "autopilot": self.autopilot,
                    "base_mode": base,
                    "custom_mode": MODES[self.mode],
                    "system_status": 5 if self.failsafe and self.armed else 4 if self.armed else 3,
                    "mavlink_version": 3,
                },
            ),
            (
                "LOCAL_POSITION_NED",
                {
                    "time_boot_ms": self.t_us // 1000,
                    "x": 1.0,
                    "y": 2.0,
                    "z": self.z,
                    "vx": 0.0,
                    "vy": 0.0,
                    "vz": 0.0,
                },
            ),
            ("EXTENDED_SYS_STATE", {"vtol_state": 0, "landed_state": landed}),
            (
                "SYS_STATUS",
                {
                    "onboard_control_sensors_present": present,
                    "onboard_control_sensors_enabled": present,
                    "onboard_control_sensors_health": health,
                    "load": 0,
                    "voltage_battery": 16000,
                    "current_battery": -1,
                    "battery_remaining": self.battery_pct,
                    "drop_rate_comm": 0,
                    "errors_comm": 0,
                    "errors_count1": 0,
                    "errors_count2": 0,
                    "errors_count3": 0,
                    "errors_count4": 0,
                },
            ),
        ]

    def commands(self) -> list[int]:
        return [c[0] for kind, c in self.received if kind == "COMMAND_LONG"]


class StubFormation:
    """Stands in for the runner's formation step: counts steps and streams a hold setpoint."""

    def __init__(self, vehicles: list[VehicleIO], steps: int) -> None:
        self.vehicles, self.steps, self.started, self.ran = vehicles, steps, 0, 0

    def start(self) -> None:
        self.started += 1

    def step(self, k: int, active: list[bool]) -> None:
        self.ran += 1
        from swarmctl.link import setpoints as sp

        for v, on in zip(self.vehicles, active, strict=True):
            if on:
                v.outbox.append(sp.position_setpoint((1.0, 2.0, v.z_down_m), v.boot_ms(), v.address))

    def health(self, i: int) -> str | None:
        return None

    def closest(self) -> tuple[float, int, int] | None:
        return self.too_close if self.ran >= 3 else None

    too_close: tuple[float, int, int] | None = None

    def stopped(self, k: int) -> frozenset[int]:
        return frozenset()

    outside: frozenset[int] = frozenset()
    """Vehicles outside the geofence (by index)."""

    def outside_fence(self, i: int) -> bool:
        return i in self.outside

    gap_from: dict[int, int] = {}
    """Vehicle index -> the step from which its odometry is missing at its epochs."""

    def odometry_gap(self, i: int) -> float:
        start = self.gap_from.get(i)
        return 0.0 if start is None or self.ran < start else (self.ran - start) * T


def fly(
    pxs_kw: list[dict[str, Any]],
    *,
    steps: int = 5,
    stop_at: str | None = None,
    max_ticks: int = 2000,
    too_close: tuple[float, int, int] | None = None,
    outside: frozenset[int] = frozenset(),
    **cfg: Any,
) -> tuple[Flight, list[ScriptedPx4], StubFormation]:
    """Run the sequence for len(pxs_kw) vehicles, one tick per 0.1 s of the manual clock."""
    clock = ManualClock()
    vehicles, pxs = [], []
    for i, kw in enumerate(pxs_kw):
        swarm, vehicle = memory_link_pair(i + 1, wall_clock=clock.wall)
        pxs.append(ScriptedPx4(vehicle, i + 1, **kw))
        vehicles.append(VehicleIO(i, swarm, VehicleTelemetry(f"vehicle {i + 1}", (245, 190)), altitude_m=6.0))
    drive = StubFormation(vehicles, steps)
    drive.too_close = too_close
    drive.outside = outside
    stop = threading.Event()
    flight = Flight(
        vehicles, clock, clock.now, drive, stop, FlightConfig(streams_hz=stream_plan(10.0)[:2], **cfg)
    )
    gen = flight.run()
    for _ in range(max_ticks):
        clock.advance(T)
        for p in pxs:
            p.tick()
        for v in vehicles:
            v.tel.ingest(v.link.drain(), clock.now())
        if stop_at is not None and flight.phase == stop_at:
            stop.set()
        try:
            next(gen)
        except StopIteration:
            return flight, pxs, drive
        for v in vehicles:
            v.link.send(v.outbox)
            v.outbox = []
    raise AssertionError(f"the sequence did not end in {max_ticks} ticks (phase {flight.phase})")


def events(flight: Flight, vehicle: int) -> list[str]:
    return [e["event"] for e in flight.events if e.get("vehicle") == vehicle]


def test_the_whole_sequence_in_order() -> None:
    flight, (px,), drive = fly([{}])
    assert flight.error is None and drive.started == 1 and drive.ran == 5
    assert events(flight, 1) == [
        "connected",
        "preflight_ok",
        "arm",
        "takeoff",
        "at_altitude",
        "offboard",
        "land",
        "landed",
        "disarmed",
    ]
    assert px.commands() == [511, 511, 512, 400, 22, 176, 21]
    takeoff = next(c for kind, c in px.received if kind == "COMMAND_LONG" and c[0] == 22)
    assert takeoff[3] == pytest.approx(HOME_ALT + 6.0)  # param 7 is AMSL
    # Setpoints streamed before the Offboard switch, at the hold altitude (z down = -6 m).
    before = []
    for kind, c in px.received:
        if kind == "COMMAND_LONG" and c[0] == 176:
            break
        if kind == "SET_POSITION_TARGET_LOCAL_NED":
            before.append(c)
    assert len(before) >= 5 and all(mask == 3576 and z == -6.0 for mask, z in before)
    assert not px.armed and px.z == 0.0


def test_without_the_auto_disarm_swarmctl_disarms_after_the_touchdown() -> None:
    flight, (px,), _ = fly([{"auto_disarm": False}])
    assert flight.error is None and not px.armed and px.commands()[-1] == 400
    assert events(flight, 1)[-4:] == ["land", "landed", "disarm", "disarmed"]
    landed, disarm = (
        next(e["t"] for e in flight.events if e["event"] == name) for name in ("landed", "disarm")
    )
    assert disarm - landed == pytest.approx(5.1, abs=0.15)  # FlightConfig.disarm_wait_s, then one tick


def test_vehicles_wait_for_each_other_before_the_formation() -> None:
    flight, _, drive = fly([{}, {"climb_m_s": 0.5}])
    assert flight.error is None and drive.ran == 5

    def when(event: str, vehicle: int | None = None) -> float:
        return next(e["t"] for e in flight.events if e["event"] == event and e.get("vehicle") == vehicle)

    assert when("at_altitude", 1) + 5.0 < when("at_altitude", 2)  # vehicle 2 climbs six times slower
    assert when("offboard", 1) > when("at_altitude", 2)  # nobody switches before everyone is up
    assert when("formation_start") >= max(when("offboard", 1), when("offboard", 2))


def test_a_command_that_is_never_acknowledged_times_out_after_the_retries() -> None:
    flight, (px,), drive = fly([{"results": {400: None}}])
    assert isinstance(
        flight.error, LinkTimeout
    ) and "no COMMAND_ACK for COMPONENT_ARM_DISARM after 4 tries" in str(flight.error)
    sends = [c for kind, c in px.received if kind == "COMMAND_LONG" and c[0] == 400]
    assert [c[4] for c in sends] == [0, 1, 2, 3]  # confirmation counts the retries
    assert drive.started == 0 and not px.armed


def test_a_refused_arm_names_the_reason_and_disarms_the_others() -> None:
    flight, (ok, refused), drive = fly([{}, {"results": {400: 1}, "statustext": "Arming denied: mode LAND"}])
    assert isinstance(flight.error, CommandRejected)
    assert flight.error.result == "TEMPORARILY_REJECTED" and flight.error.vehicle == 2
    assert "Arming denied: mode LAND" in str(flight.error)
    assert drive.started == 0 and not ok.armed and 22 not in ok.commands()  # nobody took off
    assert events(flight, 1)[-2:] == ["disarm", "disarmed"]


@pytest.mark.parametrize(
    ("kw", "check", "text"),
    [
        ({"autopilot": 3}, "autopilot", "autopilot type 3, swarmctl fly needs PX4"),
        ({"battery_pct": 12}, "battery", "battery at 12 %"),
        ({"prearm_ok": False}, "armable", "PX4 pre-arm check failing"),
    ],
)
def test_preflight_refuses_to_arm(kw: dict[str, Any], check: str, text: str) -> None:
    flight, (px,), _ = fly([kw])
    assert (
        isinstance(flight.error, PreflightError) and flight.error.check == check and text in str(flight.error)
    )
    assert 400 not in px.commands()


def test_preflight_problems_are_listed_all_at_once(d: Any) -> None:
    tel = VehicleTelemetry("v", (245, 190))
    assert preflight_problems(tel, FlightConfig()) == [("status", "no HEARTBEAT or SYS_STATUS yet")]
    tel.ingest(
        [
            d.MAVLink_heartbeat_message(1, 3, 129, 0, 4, 3),
            d.MAVLink_sys_status_message(0x1, 0x1, 0x0, 0, 11000, -1, 20, 0, 0, 0, 0, 0, 0),
            d.MAVLink_extended_sys_state_message(0, 2),
        ],
        wall_s=0.0,
    )
    checks = [c for c, _ in preflight_problems(tel, FlightConfig())]
    assert checks == [
        "autopilot",
        "autopilot",
        "estimator",
        "estimator",
        "estimator",
        "home",
        "battery",
        "armable",
        "armable",
        "armable",  # PX4 without the pre-arm bit in `health` (where PX4 reports it) may not arm
    ]


def test_ctrl_c_during_the_takeoff_lands_everyone() -> None:
    flight, pxs, drive = fly([{}, {}], stop_at="takeoff")
    assert isinstance(flight.error, FlightAborted) and "interrupted" in str(flight.error)
    assert drive.started == 0
    for i, px in enumerate(pxs):
        assert 21 in px.commands() and not px.armed and px.z == 0.0
        assert events(flight, i + 1)[-3:] == ["land", "landed", "disarmed"]


def test_a_vehicle_without_odometry_at_its_epochs_holds_out_of_the_formation() -> None:
    """Positions arrive, but not around its epochs (a vehicle clock that drifted from the ground's): its agent
    would fly open loop. It leaves, holds where it is (position setpoints), and may rejoin."""
    clock = ManualClock()
    swarm, vehicle = memory_link_pair(1, wall_clock=clock.wall)
    px = ScriptedPx4(vehicle, 1)
    v = VehicleIO(0, swarm, VehicleTelemetry("vehicle 1", (245, 190)), altitude_m=6.0)
    two_swarm, two_vehicle = memory_link_pair(2, wall_clock=clock.wall)
    px2 = ScriptedPx4(two_vehicle, 2)
    v2 = VehicleIO(1, two_swarm, VehicleTelemetry("vehicle 2", (245, 190)), altitude_m=6.0)
    drive = StubFormation([v, v2], 60)
    drive.gap_from = {1: 10}
    flight = Flight([v, v2], clock, clock.now, drive, threading.Event(), FlightConfig(streams_hz=(), rejoin=False))
    gen = flight.run()
    holds = []
    for _ in range(2000):
        clock.advance(T)
        for p, x in ((px, v), (px2, v2)):
            p.tick()
            x.tel.ingest(x.link.drain(), clock.now())
        try:
            next(gen)
        except StopIteration:
            break
        if v2.member == "lost" and flight.phase == "formation":
            holds.append(v2.hold)
        for x in (v, v2):
            x.link.send(x.outbox)
            x.outbox = []
    lost = next(e for e in flight.events if e["event"] == "vehicle_lost")
    assert lost["vehicle"] == 2 and "no odometry at its epochs" in lost["reason"]
    assert lost["rejoin"] is False and lost["land"] is False  # rejoin off in this flight; it holds, not lands
    assert holds and all(h is not None and h[2] == -6.0 for h in holds)  # held in place at its altitude
    assert flight.error is None and drive.ran == 60


def test_a_second_flight_from_offboard_arms_in_hold() -> None:
    """PX4 stays in OFFBOARD after a landing's auto-disarm; there its pre-arm check fails and ARM is refused
    (real PX4 refused swarmctl's second flight): the preflight puts it in Hold first."""
    flight, (px,), drive = fly([{"mode": "OFFBOARD", "offboard_blocks_arming": True}])
    assert flight.error is None and drive.ran == 5
    assert events(flight, 1)[:4] == ["connected", "mode", "preflight_ok", "arm"]
    assert next(e for e in flight.events if e["event"] == "mode")["mode"] == "HOLD"


def test_a_vehicle_whose_positions_stop_leaves_the_formation() -> None:
    # Only new positions count as fresh: the ring of samples stays full, its newest sample ages.
    flight, (px,), drive = fly([{"positions_until": 12.0}], steps=1000)
    assert isinstance(flight.error, FlightAborted) and "no position for 1.1 s" in str(flight.error)
    lost = next(e for e in flight.events if e["event"] == "vehicle_lost")
    assert lost["reason"] == "no position for 1.1 s" and 0 < drive.ran < 1000


def test_leaving_offboard_during_the_formation_is_a_failsafe() -> None:
    clock_steps = {"n": 0}

    class Lossy(ScriptedPx4):
        def tick(self) -> None:
            if self.mode == "OFFBOARD":
                clock_steps["n"] += 1
                if clock_steps["n"] == 3:
                    self.mode = "HOLD"  # as PX4 does after COM_OF_LOSS_T
            super().tick()

    clock = ManualClock()
    swarm, vehicle = memory_link_pair(1, wall_clock=clock.wall)
    px = Lossy(vehicle, 1)
    v = VehicleIO(0, swarm, VehicleTelemetry("vehicle 1", (245, 190)), altitude_m=6.0)
    drive = StubFormation([v], 1000)
    flight = Flight([v], clock, clock.now, drive, threading.Event(), FlightConfig(streams_hz=()))
    gen = flight.run()
    for _ in range(2000):
        clock.advance(T)
        px.tick()
        v.tel.ingest(v.link.drain(), clock.now())
        try:
            next(gen)
        except StopIteration:
            break
        v.link.send(v.outbox)
        v.outbox = []
    assert isinstance(flight.error, FlightAborted) and "left Offboard (now HOLD)" in str(flight.error)
    assert "every vehicle has left the formation" in str(flight.error)
    assert 0 < drive.ran < 10 and "failsafe" in events(flight, 1) and not px.armed


def test_no_heartbeat_is_a_timeout_naming_the_link() -> None:
    clock = ManualClock()
    swarm, _ = memory_link_pair(1, wall_clock=clock.wall)
    v = VehicleIO(0, swarm, VehicleTelemetry("vehicle 1", (245, 190)), altitude_m=6.0)
    flight = Flight(
        [v], clock, clock.now, StubFormation([v], 1), threading.Event(), FlightConfig(connect_timeout_s=3.0)
    )
    ticks = 0
    for _ in flight.run():
        clock.advance(T)
        ticks += 1
    assert isinstance(flight.error, LinkTimeout) and "no HEARTBEAT within 3 s on memory" in str(flight.error)
    assert 29 <= ticks <= 32 and math.isclose(clock.now(), ticks * T)


def _when(flight: Flight, event: str, vehicle: int | None = None) -> float:
    return next(e["t"] for e in flight.events if e["event"] == event and e.get("vehicle") == vehicle)


def test_failsafe_parameters_are_set_and_read_back_before_the_preflight() -> None:
    wanted = (("COM_OF_LOSS_T", 1.0), ("NAV_DLL_ACT", 3))
    flight, (px,), _ = fly([{}], failsafe_params=wanted)
    assert flight.error is None and "failsafe_params" in events(flight, 1)
    assert px.params["COM_OF_LOSS_T"] == 1.0
    assert cmds.param_from_wire(px.params["NAV_DLL_ACT"], 6) == 3.0  # INT32 travels bytewise
    flight, (px,), drive = fly([{"answer_params": False}], failsafe_params=wanted)
    assert isinstance(flight.error, PreflightError) and flight.error.check == "failsafe"
    assert "could not set COM_OF_LOSS_T = 1.0 (no PARAM_VALUE)" in str(flight.error) and drive.started == 0


def test_a_vehicle_whose_link_is_cut_leaves_and_rejoins_from_the_air() -> None:
    # Vehicle 2's link is cut both ways for 3 s during the formation: it holds (offboard loss); swarmctl
    # declares it lost after heartbeat_timeout_s, flies on with vehicle 1 and puts 2 back into Offboard.
    flight, (one, two), drive = fly([{}, {"silent": (12.0, 15.0)}], steps=250)
    assert flight.error is None and drive.ran == 250
    assert events(flight, 1).count("offboard") == 1 and "vehicle_lost" not in events(flight, 1)
    lost = next(e for e in flight.events if e["event"] == "vehicle_lost")
    assert lost["vehicle"] == 2 and "no HEARTBEAT" in lost["reason"] and lost["rejoin"]
    assert 12.0 + 1.5 <= lost["t"] <= 12.0 + 1.5 + 1.0  # its last heartbeat came just before the cut
    assert 15.0 <= _when(flight, "rejoin_start", 2) <= 15.5
    assert _when(flight, "vehicle_rejoined", 2) - 15.0 < 1.5  # stream 0.5 s, then Offboard
    # One takeoff, two Offboard switches; the LAND sent when it was declared lost went into the cut.
    assert two.commands().count(22) == 1 and two.commands().count(176) == 2 and two.commands().count(21) == 1
    assert not one.armed and not two.armed  # both landed at the end


def test_a_vehicle_that_still_hears_is_landed_and_rejoins_from_the_ground() -> None:
    # Only its telemetry is cut: the LAND sent when it is declared lost reaches it. Heard again, it is
    # on the ground: preflight, arm, take off, Offboard.
    flight, (_, two), drive = fly([{}, {"silent_out": (12.0, 18.0)}], steps=350)
    assert flight.error is None and drive.ran == 350
    assert two.commands().count(21) == 2 and two.commands().count(22) == 2  # LAND while lost, and at the end
    assert events(flight, 2).count("arm") == 2 and events(flight, 2).count("offboard") == 2
    assert "vehicle_rejoined" in events(flight, 2)


def test_an_emergency_stop_holds_everyone_then_lands() -> None:
    flight, pxs, drive = fly([{}, {}], steps=50, too_close=(0.2, 0, 1), hard_separation_m=0.3)
    assert type(flight.error).__name__ == "EmergencyStop" and "0.20 m apart" in str(flight.error)
    assert drive.ran == 3
    stop_t = _when(flight, "emergency_stop")
    for i, px in enumerate(pxs):
        assert _when(flight, "land", i + 1) - stop_t == pytest.approx(1.0, abs=0.25)  # estop_hold_s
        assert not px.armed and px.z == 0.0


@pytest.mark.parametrize(
    ("switch", "reason", "landed_by_us"),
    [
        # Classified by state, not by the text's words: a failsafe (CRITICAL) outside the fence is the fence's
        ((12.0, "HOLD", "Failsafe activated"), "failsafe: outside the geofence (now HOLD)", True),
        ((12.0, "POSCTL", None), "left Offboard (now POSCTL)", False),  # a pilot took over: not fought
    ],
)
def test_a_vehicle_that_leaves_offboard_on_its_own_is_retired(
    switch: tuple[float, str, str | None], reason: str, landed_by_us: bool
) -> None:
    flight, (one, two), drive = fly([{}, {"switch": switch}], steps=200, outside=frozenset({1}))
    assert flight.error is None and drive.ran == 200 and "vehicle_lost" not in events(flight, 1)
    lost = next(e for e in flight.events if e["event"] == "vehicle_lost")
    assert lost["vehicle"] == 2 and lost["reason"] == reason and not lost["rejoin"] and lost["land"] is landed_by_us
    assert lost["t"] - 12.0 < 1.2  # the report (or the next heartbeat) is seen at once
    assert "rejoin_start" not in events(flight, 2)
    # Landed by swarmctl at once, it is disarmed before the flight's end and needs no landing there.
    assert two.commands().count(21) == 1 and ("land" not in events(flight, 2)) is landed_by_us
    assert not two.armed
