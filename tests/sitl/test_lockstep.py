"""The lockstep clock and the SWARM_STEP / SWARM_STEP_ACK handshake."""

from __future__ import annotations

import time
from collections.abc import Callable

import pytest

from sitl.mavlink import ClockMode, Emulator, ExactSensors
from sitl.mavlink.client import LockstepResponder, MavClient
from sitl.mavlink.codec import Inbound

MakeEmu = Callable[..., Emulator]
MakeClient = Callable[..., MavClient]


def register(emu: Emulator, *responders: LockstepResponder) -> None:
    for r in responders:
        r.start()
    deadline = time.monotonic() + 2.0
    while len(emu.registered_clients()) < len(responders) and time.monotonic() < deadline:
        emu.poll(0.01)
    assert len(emu.registered_clients()) == len(responders)


def test_steps_advance_only_after_every_registered_client_acked(
    make_emulator: MakeEmu, make_client: MakeClient
) -> None:
    emu = make_emulator(((0.0, 0.0), (0.0, 3.0)), ExactSensors(), clock=ClockMode.LOCKSTEP)
    arrivals: dict[int, float] = {}
    seen: dict[int, list[Inbound]] = {}

    def on_step(k: int, msgs: list[Inbound]) -> None:
        arrivals[k] = time.monotonic()
        seen[k] = msgs

    fast = LockstepResponder(
        make_client(0, sysid=201, compid=1), target_system=1, delay_s=0.02, on_step=on_step
    )
    slow = LockstepResponder(make_client(1, sysid=202, compid=1), target_system=2, delay_s=0.12)
    register(emu, fast, slow)
    assert emu.registered_clients() == [(0, 201, 1), (1, 202, 1)]
    start = time.monotonic()
    try:
        emu.advance(1.0)
    finally:
        fast.stop()
        slow.stop()
    wall = time.monotonic() - start
    assert emu.step_index == 10 and emu.time_s == pytest.approx(1.0)
    assert fast.steps == list(range(1, 11)) and slow.steps == list(range(1, 11))
    assert wall >= 10 * 0.12  # the slow client paces the world
    for k in range(1, 10):
        # Step k+1 reached the fast client only after the slow one acknowledged step k.
        assert arrivals[k + 1] >= slow.ack_wall[k - 1]
    for k in range(2, 11):
        # What arrived before SWARM_STEP(k) is the telemetry and sensing of step k, nothing later.
        stamps = [m.fields["time_boot_ms"] for m in seen[k] if m.name == "LOCAL_POSITION_NED"]
        assert stamps and all((k - 1) * 100 < t <= k * 100 for t in stamps)
        uwb = [m for m in seen[k] if m.name == "UWB_RANGE"]
        assert [m.fields["time_usec"] for m in uwb] == [k * 100_000]
        assert uwb[0].fields["range"] == pytest.approx(3.0)


def test_silent_client_is_dropped_after_the_timeout(make_emulator: MakeEmu, make_client: MakeClient) -> None:
    emu = make_emulator(clock=ClockMode.LOCKSTEP, ack_timeout_s=0.5)
    live = LockstepResponder(make_client(0, sysid=201, compid=1), target_system=1)
    silent = make_client(0, sysid=77, compid=5, listen_default=False)
    register(emu, live)
    try:
        silent.send("SWARM_STEP_ACK", step=0, target_system=1, target_component=1)
        emu.poll(0.0)
        assert emu.registered_clients() == [(0, 77, 5), (0, 201, 1)]
        start, cpu = time.monotonic(), time.thread_time()
        emu.advance(0.1)
        first_step = time.monotonic() - start
        assert 0.5 <= first_step < 1.5
        # The wait polls without sleeping for SPIN_S at most, then blocks: the silent client costs no core.
        assert time.thread_time() - cpu < 0.25 * first_step
        assert emu.registered_clients() == [(0, 201, 1)] and emu.stats.dropped_clients == 1
        start = time.monotonic()
        emu.advance(0.5)
        assert time.monotonic() - start < 0.5  # no more waiting for the dead client
    finally:
        live.stop()
    assert live.steps == [1, 2, 3, 4, 5, 6]
    # The silent client is a peer of the link: it received the SWARM_STEPs too.
    steps = [m.fields["step"] for m in silent.drain() if m.name == "SWARM_STEP"]
    assert steps.count(1) >= 1 and 2 in steps
    # Any SWARM_STEP_ACK registers it again.
    silent.send("SWARM_STEP_ACK", step=6, target_system=1, target_component=1)
    emu.poll(0.0)
    assert (0, 77, 5) in emu.registered_clients()


def test_ack_for_another_vehicle_does_not_register(make_emulator: MakeEmu, make_client: MakeClient) -> None:
    emu = make_emulator(((0.0, 0.0), (0.0, 3.0)), clock=ClockMode.LOCKSTEP)
    client = make_client(0)
    client.send("SWARM_STEP_ACK", step=0, target_system=2, target_component=1)  # vehicle 2, on link 1
    emu.poll(0.0)
    assert emu.registered_clients() == []
    client.send("SWARM_STEP_ACK", step=0, target_system=0, target_component=0)  # 0 = this link's vehicle
    emu.poll(0.0)
    assert emu.registered_clients() == [(0, 245, 190)]


def test_without_clients_time_moves_only_when_told(make_emulator: MakeEmu, make_client: MakeClient) -> None:
    emu = make_emulator(clock=ClockMode.LOCKSTEP)
    client = make_client()
    start = time.monotonic()
    emu.advance(5.0)
    assert time.monotonic() - start < 5.0  # faster than real time: nobody to wait for
    msgs = client.drain()
    assert [m.fields["step"] for m in msgs if m.name == "SWARM_STEP"] == list(range(1, 51))
    last = max(m.fields["time_boot_ms"] for m in msgs if m.name == "ATTITUDE")
    assert last == 5000
    emu.poll(1.3)  # wall time passes, simulated time does not
    assert emu.time_s == 5.0
    idle = client.drain()
    assert [m.name for m in idle] == ["HEARTBEAT"]  # keep-alive so clients stay connected
    with pytest.raises(ValueError):
        emu.advance(0.015)  # not a whole number of 10 ms physics ticks
