"""The compiled twins of the emulator's per-tick work give exactly the numbers of the numpy reference."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

import sitl.mavlink.codec as codec_module
import sitl.mavlink.emulator as emulator_module
from sitl.mavlink import ClockMode, Emulator, Mode
from sitl.mavlink.client import MavClient
from sitl.mavlink.codec import Codec
from sitl.mavlink.physics import Limits, PointMassSwarm
from sitl.mavlink.sensing import SwarmSensorFrame
from swarmctl.mavlink import dialect


def _limits(rng: np.random.Generator, n: int) -> Limits:
    u = rng.uniform
    return Limits(
        vel_xy=u(1, 12, n),
        vel_up=u(0.5, 3, n),
        vel_down=u(0.5, 2, n),
        acc_xy=u(1, 6, n),
        acc_up=u(1, 4, n),
        acc_down=u(1, 3, n),
        pos_gain_xy=u(0.5, 1.5, n),
        pos_gain_z=u(0.5, 1.5, n),
        yaw_rate=u(0.2, 1, n),
    )


def test_compiled_step_equals_the_numpy_step_bit_for_bit() -> None:
    rng = np.random.default_rng(7)
    n = 7
    ref = PointMassSwarm(n, rng.uniform(-3, 3, n), engine="numpy")
    fast = PointMassSwarm(n, ref.yaw.copy(), engine="compiled")
    checked, deepest, grounded = 0, 0.0, 0
    for t in range(3000):
        if t % 40 == 0:  # new random setpoints, partly unset (NaN), new limits, motors and ground contact
            lim = _limits(rng, n)
            sp = [rng.normal(0, 5, (n, 3)) for _ in range(3)]
            for x in sp:
                x[rng.random((n, 3)) < 0.5] = np.nan
            yaw = np.where(rng.random(n) < 0.5, np.nan, rng.uniform(-4, 4, n))
            yaw_rate = np.where(rng.random(n) < 0.3, np.nan, rng.normal(0, 1, n))
            controlled, frozen = rng.random(n) < 0.8, rng.random(n) < 0.2
            # process noise w, held over a period, or none
            ref.disturbance = fast.disturbance = None if t % 120 == 0 else rng.normal(0, 0.5, (n, 2))
        a = ref.step(0.01, controlled, frozen, *sp, yaw, yaw_rate, lim)
        b = fast.step(0.01, controlled, frozen, *sp, yaw, yaw_rate, lim)
        for x, y in (
            (ref.p, fast.p),
            (ref.v, fast.v),
            (ref.a, fast.a),
            (ref.yaw, fast.yaw),
            (ref.yaw_rate, fast.yaw_rate),
            (a, b),
        ):
            np.testing.assert_array_equal(x, y)
        np.testing.assert_array_equal(ref.on_ground, fast.on_ground)
        checked += 1
        deepest, grounded = min(deepest, float(ref.p[:, 2].min())), grounded + int(ref.on_ground.sum())
    assert checked == 3000 and deepest < -1.0 and grounded > 1000  # flying and ground contact both visited


class _Gusts:
    """Frames with a new disturbance every step (drawn from the step number: the same in both flights)."""

    def sense(self, step: int, positions_world: np.ndarray) -> SwarmSensorFrame:
        w = np.random.default_rng(step).normal(0.0, 0.3, (2, 2))
        return dataclasses.replace(SwarmSensorFrame.empty(2), disturbance=w)


def _flight(make_emulator: Callable[..., Emulator], make_client: Callable[..., MavClient]) -> dict[str, Any]:
    """A lockstep flight of two vehicles in gusts: arm, take off, offboard accelerations, land, auto-disarm."""
    emu = make_emulator(((0.0, 0.0), (3.0, 0.0)), _Gusts(), clock=ClockMode.LOCKSTEP)
    clients = [make_client(i, sysid=245, compid=190) for i in range(2)]
    trace: list[np.ndarray] = []
    modes: list[tuple[Mode, ...]] = []
    telemetry: list[tuple[Any, ...]] = []

    def both(*args: float, **kw: Any) -> None:
        for i, c in enumerate(clients):
            c.command_long(i + 1, *args, **kw)
        emu.poll(0.0)

    def setpoints(ax: float) -> None:
        for i, c in enumerate(clients):
            c.send(
                "SET_POSITION_TARGET_LOCAL_NED",
                time_boot_ms=0,
                target_system=i + 1,
                target_component=1,
                coordinate_frame=1,
                type_mask=3387,
                x=0,
                y=0,
                z=-4.0,
                vx=0,
                vy=0,
                vz=0,
                afx=ax,
                afy=-ax,
                afz=0,
                yaw=0,
                yaw_rate=0,
            )
        emu.poll(0.0)

    def run(steps: int, ax: float | None = None) -> None:
        for _ in range(steps):
            if ax is not None:
                setpoints(ax)
            emu.step()
            trace.append(np.concatenate([emu.positions_world().ravel(), emu.velocities().ravel()]))
            modes.append(tuple(emu.vehicle(i).mode for i in range(2)))
            for c in clients:
                for m in c.drain():
                    if m.name in ("LOCAL_POSITION_NED", "EXTENDED_SYS_STATE", "POSITION_TARGET_LOCAL_NED"):
                        telemetry.append((m.name, m.sysid, tuple(sorted(m.fields.items()))))

    run(3)
    both(400, 1.0)  # arm
    both(22, math.nan, 0, 0, math.nan, math.nan, math.nan, 488.0 + 4.0)  # take off to 4 m
    run(60)
    setpoints(0.0)
    both(176, 1, 6, 0)  # offboard
    run(40, ax=0.8)
    run(30, ax=-0.8)
    both(21)  # land
    run(110)
    out = {
        "trace": np.array(trace),
        "modes": modes,
        "telemetry": telemetry,
        "ticks": emu.stats.ticks,
        "armed": [emu.vehicle(i).armed for i in range(2)],
    }
    emu.close()  # free the ports for the second flight
    for c in clients:
        c.close()
    return out


def test_quiet_tick_batches_fly_exactly_like_tick_by_tick(
    make_emulator: Callable[..., Emulator],
    make_client: Callable[..., MavClient],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    batched = _flight(make_emulator, make_client)
    monkeypatch.setattr(emulator_module, "_quiet_ticks", None)  # every tick through _do_tick
    monkeypatch.setattr(emulator_module, "_quiet_tick", None)  # and the full rules, unguarded
    reference = _flight(make_emulator, make_client)
    assert batched["modes"] == reference["modes"] and batched["ticks"] == reference["ticks"]
    np.testing.assert_array_equal(batched["trace"], reference["trace"])
    assert batched["telemetry"] == reference["telemetry"] and len(batched["telemetry"]) > 500
    # The flight did everything the rules know: climb, offboard, land, auto-disarm.
    seen = {m for pair in batched["modes"] for m in pair}
    assert {Mode.TAKEOFF, Mode.HOLD, Mode.OFFBOARD, Mode.LAND} <= seen and batched["armed"] == [False, False]
    assert batched["trace"][:, 2].min() < -3.9  # z of vehicle 1 reached the 4 m


def test_small_batches_frame_the_same_bytes_as_the_array_path(monkeypatch: pytest.MonkeyPatch) -> None:
    codec = Codec(dialect.load())
    rng = np.random.default_rng(1)
    for name in ("LOCAL_POSITION_NED", "HEARTBEAT", "UWB_RANGE", "ODOMETRY", "STATUSTEXT", "SWARM_STEP"):
        spec = codec.spec(name)
        for m in (1, 3, 7, 20):
            rows = np.zeros(m, dtype=spec.dtype)
            raw = rows.view(np.uint8).reshape(m, spec.length)
            raw[:] = rng.integers(0, 256, raw.shape) * (rng.random(raw.shape) < 0.6)
            raw[0, :] = 0  # an all-zero payload keeps one byte
            seq, sysid = rng.integers(0, 256, m), rng.integers(1, 250, m)
            small = codec._frame_small(spec, rows, seq, sysid, 1)
            monkeypatch.setattr(codec_module, "SMALL_BATCH", 0)
            assert small == codec.frame_batch(spec, rows, seq, sysid, 1), (name, m)
            monkeypatch.setattr(codec_module, "SMALL_BATCH", 32)
