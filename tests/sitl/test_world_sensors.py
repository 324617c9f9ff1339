"""The mission's world behind the emulator: the same sensor models and noise as the headless world,
the mission clock that starts when the swarm takes control, and the ground truth it keeps."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from sitl.mavlink import ClockMode, Emulator, PortLayout
from sitl.mavlink.client import MavClient
from sitl.mavlink.world_sensors import WorldSensors, emulator_config, load_truth
from sitl.world import World
from swarmctl.runtime.sim import seeds
from tests.conftest import mission


def _ned(world: World) -> np.ndarray:
    """World.position3 (x, y, altitude up) as the emulator's NED world positions (z down)."""
    p = world.position3()
    return np.column_stack([p[:, 0], p[:, 1], -p[:, 2]])


def test_mission_steps_see_the_headless_worlds_noise_and_sensors() -> None:
    lm = mission("track")
    world = World(lm.mission, lm.profile, seeds(lm.mission.seed)[0])
    ws = WorldSensors(lm.mission, lm.profile)  # no emulator attached: the mission starts at once
    rng = np.random.default_rng(0)
    for k in range(30):
        frame = ws.sense(100 + k, _ned(world))
        meas = world.sense()
        d = np.full(meas.ranges.shape, np.nan)
        for i, row in enumerate(frame.ranges):
            for peer, value, std in row:
                d[i, list(ws.nbr[i]).index(peer)] = value
                assert std == lm.mission.sensors.range_noise
        np.testing.assert_allclose(d, meas.ranges, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(frame.target_valid, meas.target_valid)
        # The camera reports target minus vehicle; the agents use minus that.
        np.testing.assert_allclose(-frame.target_ned[:, :2], meas.target, rtol=0, atol=1e-12)
        np.testing.assert_allclose(frame.target_ned[:, 2], lm.mission.vehicles.altitude)
        world.step(rng.normal(0, 0.5, (4, 2)))
    truth = ws.truth()
    assert list(truth["mission_step"]) == list(range(30)) and ws.start_step == 100
    np.testing.assert_allclose(truth["p0"][-1], [2.9, 0.0])  # 1 m/s east... along x for 29 steps


def test_occlusion_windows_run_on_mission_time() -> None:
    lm = mission("track_occlusion")
    ws = WorldSensors(lm.mission, lm.profile)
    p = np.array([[1.0, -3.0, -15.0], [-3.0, 1.0, -15.0], [-1.0, 2.0, -15.0], [-2.0, -1.0, -15.0]])
    visible = [ws.sense(500 + k, p + [0.1 * k, 0, 0]).target_valid for k in range(350)]
    inside = [27.3 <= k * 0.1 < 34.2 for k in range(350)]
    for k, seen in enumerate(visible):
        assert list(seen) == ([True, True, False, False] if inside[k] else [True] * 4), k
    assert sum(inside) == 69


def test_the_target_waits_until_every_vehicle_is_armed_in_offboard(
    make_emulator: Callable[..., Emulator],
    make_client: Callable[..., MavClient],
    ports: PortLayout,
    tmp_path: Path,
) -> None:
    lm = mission("track")
    ws = WorldSensors(lm.mission, lm.profile)
    cfg = emulator_config(lm.mission, lm.profile, ports=ports, clock=ClockMode.LOCKSTEP)
    emu = make_emulator(
        cfg.spawn_world, ws, clock=ClockMode.LOCKSTEP, profiles=cfg.profiles, step_period_s=cfg.step_period_s
    )
    assert emu.vehicle(2).position_world == (-1.0, 2.0, 0.0)  # spawned at initial_positions, x north, y east
    clients = [make_client(i) for i in range(4)]

    def to_all(*args: float) -> None:
        for i, c in enumerate(clients):
            c.command_long(i + 1, *args)
        emu.poll(0.0)

    def hold_setpoints() -> None:
        for i, c in enumerate(clients):
            c.send(
                "SET_POSITION_TARGET_LOCAL_NED",
                time_boot_ms=0,
                target_system=i + 1,
                target_component=1,
                coordinate_frame=1,
                type_mask=3576,
                x=0,
                y=0,
                z=-3.0,
                vx=0,
                vy=0,
                vz=0,
                afx=0,
                afy=0,
                afz=0,
                yaw=0,
                yaw_rate=0,
            )
        emu.poll(0.0)

    emu.advance(1.0)
    to_all(400, 1.0)  # armed, but in Hold: the swarm is not in control yet
    for _ in range(5):
        hold_setpoints()
        emu.step()
    assert ws.start_step is None
    clients[3].command_long(4, 176, 1, 6, 0)  # only vehicle 4 in Offboard
    hold_setpoints()
    emu.step()
    assert ws.start_step is None
    for i in range(3):
        clients[i].command_long(i + 1, 176, 1, 6, 0)
    hold_setpoints()
    emu.step()
    start = ws.start_step
    assert start == emu.step_index
    for _ in range(20):
        hold_setpoints()
        emu.step()
    truth = ws.truth()
    before = truth["mission_step"] < 0
    assert before.sum() == start - 1 and (truth["p0"][before] == 0.0).all()  # waited at its start
    assert list(truth["mission_step"][~before]) == list(range(21))
    np.testing.assert_allclose(truth["p0"][-1], [2.0, 0.0])  # 20 steps at 1 m/s along x
    np.testing.assert_array_equal(truth["v"][-1], emu.velocities())  # the emulator's, at the last boundary
    np.testing.assert_array_equal(truth["p"][-1], emu.positions_world())
    assert truth["p"][-1][:, 2].max() < -1.0  # airborne on the hold setpoints
    ws.save_truth(tmp_path / "truth.npz")
    back = load_truth(tmp_path / "truth.npz")
    assert float(back["period_s"]) == 0.1 and np.array_equal(back["p"], truth["p"])
