"""The mission's world behind the emulator: the same sensor models and noise as the headless world,
the mission clock that starts when the swarm takes control, and the ground truth it keeps."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from sitl import sensors
from sitl.mavlink import ClockMode, Emulator, ExactSensors, PortLayout, sensing
from sitl.mavlink.client import MavClient
from sitl.mavlink.codec import Inbound
from sitl.mavlink.sensing import obstacle_distances
from sitl.mavlink.world_sensors import WorldSensors, emulator_config, load_truth
from sitl.world import World
from swarmctl.link.mavlink_link import open_link
from swarmctl.link.telemetry import VehicleTelemetry
from swarmctl.runtime.sim import seeds
from tests.conftest import PAPER_CONTROLLER, mission


def _ned(world: World) -> np.ndarray:
    """World.position3 (x, y, altitude up) as the emulator's NED world positions (z down)."""
    p = world.position3()
    return np.column_stack([p[:, 0], p[:, 1], -p[:, 2]])


def test_mission_steps_see_the_headless_worlds_noise_and_sensors() -> None:
    lm = mission("track")
    world = World(lm.mission, lm.profile, seeds(lm.mission.seed)[0])
    ws = WorldSensors(lm.mission, lm.profile)  # no emulator attached: the mission starts at once
    rng = np.random.default_rng(0)
    p_prev, drift_prev = world.position.copy(), np.zeros((4, 2))
    for k in range(30):
        frame = ws.sense(100 + k, _ned(world))
        meas = world.sense()
        # Odometry: the reported position's drift grows by exactly the headless delta's noise.
        assert frame.odometry_drift is not None and frame.disturbance is not None
        np.testing.assert_allclose(frame.odometry_drift - drift_prev, meas.delta - (world.position - p_prev),
                                   rtol=0, atol=1e-12)
        p_prev, drift_prev = world.position.copy(), frame.odometry_drift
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
        u, v_before = rng.normal(0, 0.5, (4, 2)), world.velocity.copy()
        world.step(u)
        # Process noise: the headless step's w, v+ = v + T (u + w), is the frame's disturbance.
        np.testing.assert_allclose((world.velocity - v_before) / lm.mission.period - u, frame.disturbance,
                                   rtol=0, atol=1e-9)
    assert np.abs(drift_prev).max() > 0.01  # the odometry noise was there to compare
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


# ------------------------------------------------------------------------------ proximity (OBSTACLE_DISTANCE)

SECTOR_HALF_DEG = 2.5 + 1e-9


def _obstacle_messages(clients: list[MavClient], deadline_s: float = 2.0) -> dict[int, Inbound]:
    """The last OBSTACLE_DISTANCE of each client's vehicle (by sysid), waiting for one from each."""
    got: dict[int, Inbound] = {}
    end = time.monotonic() + deadline_s
    while len(got) < len(clients) and time.monotonic() < end:
        for c in clients:
            for m in c.recv(0.01):
                if m.name == "OBSTACLE_DISTANCE":
                    got[m.sysid] = m
    return got


def test_two_vehicles_at_a_known_offset_see_each_other_in_the_expected_sector(
    make_emulator: Callable[..., Emulator], make_client: Callable[..., MavClient]
) -> None:
    # Vehicle 2 is 0.3 m north and 0.4 m east of vehicle 1: bearing 53.13 deg, 0.5 m; vehicle 3 is far.
    emu = make_emulator(((0.0, 0.0), (0.3, 0.4), (5.0, 5.0)), ExactSensors(proximity_reach=1.1),
                        clock=ClockMode.LOCKSTEP)
    clients = [make_client(i) for i in range(3)]
    emu.step()
    got = _obstacle_messages(clients)
    assert sorted(got) == [1, 2, 3]
    for sysid, m in got.items():
        f = m.fields
        assert f["time_usec"] == emu.time_us == 100_000  # the step boundary, as UWB_RANGE
        assert (f["frame"], f["increment"], f["increment_f"], f["angle_offset"]) == (1, 5, 5.0, 0.0)
        assert (f["min_distance"], f["max_distance"], f["sensor_type"]) == (0, 110, 0)
        d = np.array(f["distances"])
        expected = np.full(72, 111)  # max_distance + 1: nothing in range
        if sysid == 1:
            expected[11] = 50  # 53.13 deg lies in [52.5, 57.5): element 11, centred on 55 deg
        elif sysid == 2:
            expected[47] = 50  # and vehicle 1 at 233.13 deg from vehicle 2: element 47 (235 deg)
        np.testing.assert_array_equal(d, expected)
    # Without a proximity reach nothing is sent (UWB ranges still are).
    emu.close()
    emu = make_emulator(((0.0, 0.0), (0.3, 0.4)), ExactSensors(), clock=ClockMode.LOCKSTEP)
    emu.step()
    time.sleep(0.1)
    names = {m.name for c in clients[:2] for m in c.drain()}
    assert "UWB_RANGE" in names and "OBSTACLE_DISTANCE" not in names


def test_obstacle_sectors_keep_the_nearest_point_and_quantise_angle_and_distance(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    v = np.full((2, 5, 2), np.nan)
    v[0, 0] = (1.0, 0.0)  # north, 100 cm
    v[0, 1] = (0.6, 0.01)  # same element (0.95 deg), nearer: kept
    v[0, 2] = (-0.3, -0.3)  # 225 deg: element 45
    v[0, 3] = (0.0, 2.0)  # east, beyond max_distance: capped at it
    v[0, 4] = (0.5 * np.cos(np.radians(-2.5)), 0.5 * np.sin(np.radians(-2.5)))  # 357.5 deg: element 0's edge
    d = obstacle_distances(v, 110)
    assert d.dtype == np.uint16 and d.shape == (2, 72)
    assert {j: int(d[0, j]) for j in np.flatnonzero(d[0] != 111)} == {0: 50, 45: 42, 18: 110}
    assert (d[1] == 111).all()
    # Every point's element centre is within 2.5 deg of it, its distance within 0.5 cm.
    rng = np.random.default_rng(3)
    pts = rng.uniform(-1.0, 1.0, (1, 400, 2))
    d = obstacle_distances(pts, 200)
    bearing = np.degrees(np.arctan2(pts[0, :, 1], pts[0, :, 0])) % 360.0
    for (x, y), b in zip(pts[0], bearing, strict=True):
        j = int(np.floor(b / 5.0 + 0.5)) % 72
        gap = abs((b - 5.0 * j + 180.0) % 360.0 - 180.0)
        assert gap <= SECTOR_HALF_DEG and d[0, j] <= round(100 * np.hypot(x, y))
    # Small swarms take a loop, larger ones array calls: the same elements either way.
    few = rng.uniform(-1.2, 1.2, (3, 6, 2))
    few[rng.random((3, 6)) < 0.3] = np.nan
    small = obstacle_distances(few, 110)
    monkeypatch.setattr(sensing, "_SMALL_PROXIMITY", 0)
    np.testing.assert_array_equal(obstacle_distances(few, 110), small)
    np.testing.assert_array_equal(obstacle_distances(v, 110)[0, [0, 18, 45]], [50, 110, 42])


def test_world_sensors_carry_the_headless_proximity_only_with_a_collision_term() -> None:
    lm = mission("lab_constant")
    world = World(lm.mission, lm.profile, seeds(lm.mission.seed)[0])
    ws = WorldSensors(lm.mission, lm.profile)
    assert ws.proximity_reach == 2 * 0.55
    rng = np.random.default_rng(1)
    near = 0
    for k in range(40):
        frame = ws.sense(10 + k, _ned(world))
        meas = world.sense()
        assert frame.proximity is not None and meas.proximity is not None
        np.testing.assert_array_equal(frame.proximity, meas.proximity)  # exact, as headless
        assert frame.proximity_reach == ws.proximity_reach
        np.testing.assert_allclose(-frame.target_ned[:, :2], meas.target, rtol=0, atol=1e-12)  # same noise
        near += int(np.isfinite(meas.proximity[..., 0]).sum())
        world.step(rng.normal(0, 0.3, (4, 2)))
    assert near > 0
    track = mission("track", controller=PAPER_CONTROLLER)  # no collision term
    assert WorldSensors(track.mission, track.profile).sense(0, np.zeros((4, 3))).proximity is None
    forced = WorldSensors(track.mission, track.profile, proximity_reach=3.0).sense(0, np.zeros((4, 3)))
    assert forced.proximity is not None and forced.proximity_reach == 3.0
    assert WorldSensors(lm.mission, lm.profile, proximity_reach=0.0).proximity_reach is None


def _gap_deg(a: np.ndarray | float, b: np.ndarray | float) -> np.ndarray:
    """|a - b| on the circle, deg."""
    return np.abs((np.asarray(a) - b + 180.0) % 360.0 - 180.0)


def _matches_headless(points: np.ndarray, truth: np.ndarray) -> int:
    """Assert that decoded points (72, 2) are the truth vectors (n, 2; NaN rows none) binned into 5 deg
    elements (the nearest kept): each point lies on its element's centre bearing, within the half width
    (2.5 deg) of a truth vector and 0.5 cm of its distance, and every truth vector has such a point at
    most as far. Returns the number of points."""
    dec_ok = np.isfinite(points).all(axis=1)
    tru = truth[np.isfinite(truth).all(axis=1)]
    t_bearing = np.degrees(np.arctan2(tru[:, 1], tru[:, 0]))
    t_dist = np.hypot(tru[:, 0], tru[:, 1])
    d_dist = np.hypot(points[:, 0], points[:, 1])
    d_bearing = np.degrees(np.arctan2(points[:, 1], points[:, 0]))
    for j in np.flatnonzero(dec_ok):
        assert d_dist[j] == 0.0 or _gap_deg(d_bearing[j], 5.0 * j) < 1e-6, (j, points[j])
    d_bearing = 5.0 * np.arange(72)  # a point at distance 0 has a bearing only through its element
    for j in np.flatnonzero(dec_ok):
        inside = _gap_deg(t_bearing, d_bearing[j]) <= SECTOR_HALF_DEG
        assert inside.any(), (j, points[j], tru)
        assert abs(d_dist[j] - t_dist[inside].min()) <= 0.005 + 1e-9, (j, d_dist[j], t_dist[inside])
    for b, h in zip(t_bearing, t_dist, strict=True):
        near = dec_ok & (_gap_deg(d_bearing, b) <= SECTOR_HALF_DEG)
        assert near.any() and d_dist[near].min() <= h + 0.005 + 1e-9, (b, h, points[dec_ok])
    return int(dec_ok.sum())


def test_a_lab_mission_in_lockstep_decodes_the_headless_proximity_of_the_truth(
    make_emulator: Callable[..., Emulator], make_client: Callable[..., MavClient], ports: PortLayout
) -> None:
    lm = mission("lab_constant")
    n = lm.mission.vehicles.count
    ws = WorldSensors(lm.mission, lm.profile)
    reach = ws.proximity_reach
    assert reach is not None
    cfg = emulator_config(lm.mission, lm.profile, ports=ports, clock=ClockMode.LOCKSTEP)
    emu = make_emulator(cfg.spawn_world, ws, clock=ClockMode.LOCKSTEP, profiles=cfg.profiles,
                        step_period_s=cfg.step_period_s)
    period_us = emu.period_us
    # The swarm side's own receive path (MavlinkLink + VehicleTelemetry) on the telemetry ports; commands
    # come from clients on ephemeral ports.
    links = [open_link(f"udpin:127.0.0.1:{ports.api_remote(i)}", sysid=i + 1) for i in range(n)]
    tels = [VehicleTelemetry(f"vehicle {i + 1}", (245, 190)) for i in range(n)]
    clients = [make_client(i, listen_default=False) for i in range(n)]
    try:
        def drain() -> None:
            for link, tel in zip(links, tels, strict=True):
                tel.ingest(link.drain(), wall_s=time.monotonic())

        def velocities(vel: np.ndarray) -> None:
            for i, c in enumerate(clients):
                c.send("SET_POSITION_TARGET_LOCAL_NED", target_system=i + 1, target_component=1,
                       coordinate_frame=1, type_mask=3527, vx=float(vel[i, 0]), vy=float(vel[i, 1]),
                       vz=float(vel[i, 2]))
            emu.poll(0.0)

        for i, c in enumerate(clients):
            c.command_long(i + 1, 400, 1.0)
            c.command_long(i + 1, 22)
        emu.poll(0.0)
        emu.advance(3.0)
        velocities(np.zeros((n, 3)))
        for i, c in enumerate(clients):
            c.command_long(i + 1, 176, 1.0, 6.0, 0.0)
        emu.poll(0.0)
        # Everyone heads for the centroid at 0.25 m/s (crossing each other's reach); vehicle 4 climbs,
        # so that a 3-D distance above the reach hides a horizontally close vehicle.
        compared = points = hidden = 0
        for _ in range(60):
            p = emu.positions_world()
            vel = np.zeros((n, 3))
            to = p[:, :2].mean(axis=0) - p[:, :2]
            vel[:, :2] = 0.25 * to / np.maximum(np.linalg.norm(to, axis=1, keepdims=True), 1e-9)
            vel[3, 2] = -0.3
            velocities(vel)
            emu.step()
            t = emu.time_us
            end = time.monotonic() + 2.0
            while time.monotonic() < end:
                drain()
                if all(tel.proximity and tel.proximity[-1].t_us == t for tel in tels):
                    break
            truth = ws.truth()
            row = int(np.flatnonzero(truth["step"] * period_us == t)[0])
            p3 = truth["p"][row].copy()
            p3[:, 2] *= -1.0
            expected = sensors.proximity(p3, reach)
            diff = p3[None, :, :] - p3[:, None, :]
            hidden += int(((np.hypot(diff[..., 0], diff[..., 1]) <= reach)
                           & (np.linalg.norm(diff, axis=-1) > reach)).sum())
            for i, tel in enumerate(tels):
                got = tel.proximity_at(t, period_us)
                assert got is not None and got.shape == (72, 2), (i, t)
                points += _matches_headless(got, expected[i])
                compared += 1
        assert compared == 60 * n and points > 100, points
        assert hidden > 0  # pairs within the reach horizontally, out of it in 3-D: not seen, as headless
        assert all(not tel.rejected for tel in tels)
    finally:
        for link in links:
            link.close()
