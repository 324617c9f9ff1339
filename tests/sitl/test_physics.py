"""The vectorised point-mass model on its own (no sockets)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sitl.mavlink.physics import GRAVITY, Limits, PointMassSwarm

DT = 0.01


def limits(n: int, **kw: float) -> Limits:
    values = {
        "vel_xy": 12.0,
        "vel_up": 3.0,
        "vel_down": 1.5,
        "acc_xy": 5.0,
        "acc_up": 4.0,
        "acc_down": 3.0,
        "pos_gain_xy": 0.95,
        "pos_gain_z": 1.0,
        "yaw_rate": math.radians(45.0),
    }
    values.update(kw)
    return Limits(**{k: np.full(n, v) for k, v in values.items()})


def run(
    sim: PointMassSwarm,
    seconds: float,
    lim: Limits,
    pos: np.ndarray | None = None,
    vel: np.ndarray | None = None,
    acc: np.ndarray | None = None,
    yaw: np.ndarray | None = None,
    controlled: bool = True,
) -> None:
    n = sim.n
    nan3 = np.full((n, 3), np.nan)
    for _ in range(int(round(seconds / DT))):
        sim.step(
            DT,
            np.full(n, controlled),
            np.zeros(n, dtype=bool),
            nan3 if pos is None else pos,
            nan3 if vel is None else vel,
            nan3 if acc is None else acc,
            np.full(n, np.nan) if yaw is None else yaw,
            np.zeros(n),
            lim,
        )


def airborne(n: int, z: float = -10.0) -> PointMassSwarm:
    sim = PointMassSwarm(n)
    sim.p[:, 2] = z
    sim.on_ground[:] = False
    return sim


def test_velocity_setpoint_respects_speed_and_acceleration_limits() -> None:
    sim = airborne(2)
    lim = limits(2, vel_xy=4.0)
    lim.acc_xy[1] = 1.0
    vel = np.array([[10.0, 0.0, 0.0], [0.0, 10.0, 0.0]])
    run(sim, 0.5, lim, vel=vel)
    assert sim.v[0, 0] == pytest.approx(2.5, abs=0.02)  # 0.5 s at 5 m/s^2
    assert sim.v[1, 1] == pytest.approx(0.5, abs=0.02)  # 0.5 s at 1 m/s^2
    run(sim, 8.0, lim, vel=vel)
    np.testing.assert_allclose(sim.v[:, :2], [[4.0, 0.0], [0.0, 4.0]], atol=0.005)


def test_vertical_limits() -> None:
    sim = airborne(2, z=-50.0)
    vel = np.array([[0.0, 0.0, -10.0], [0.0, 0.0, 10.0]])
    run(sim, 0.15, limits(2), vel=vel)
    assert sim.v[0, 2] == pytest.approx(-0.6, abs=0.02)  # up at MPC_ACC_UP_MAX 4 m/s^2
    assert sim.v[1, 2] == pytest.approx(0.45, abs=0.02)  # down at MPC_ACC_DOWN_MAX 3 m/s^2
    run(sim, 5.0, limits(2), vel=vel)
    assert sim.v[:, 2] == pytest.approx([-3.0, 1.5], abs=0.01)


def test_position_setpoint_converges() -> None:
    sim = airborne(1)
    target = np.array([[20.0, -10.0, -5.0]])
    run(sim, 20.0, limits(1), pos=target)
    np.testing.assert_allclose(sim.p, target, atol=0.02)
    np.testing.assert_allclose(sim.v, 0.0, atol=0.02)


def test_acceleration_setpoint_is_applied_without_damping() -> None:
    sim = airborne(1)
    sim.v[0] = (0.0, 1.0, 0.0)
    run(sim, 2.0, limits(1), acc=np.array([[0.5, np.nan, 0.0]]))
    assert sim.v[0, 0] == pytest.approx(1.0, abs=0.01)
    # An axis without any setpoint is braked.
    assert sim.v[0, 1] == pytest.approx(0.0, abs=0.01)


def test_unpowered_vehicle_falls_and_stops_on_the_ground() -> None:
    sim = airborne(1, z=-4.9)
    steps = 0
    while not sim.on_ground[0]:
        run(sim, DT, limits(1), controlled=False)
        steps += 1
    assert steps * DT == pytest.approx(math.sqrt(2 * 4.9 / GRAVITY), abs=0.03)
    assert sim.p[0, 2] == 0.0 and sim.v[0, 2] == 0.0


def test_yaw_tracks_with_rate_limit() -> None:
    sim = airborne(1)
    run(sim, 1.0, limits(1), vel=np.zeros((1, 3)), yaw=np.array([math.radians(90.0)]))
    assert math.degrees(sim.yaw[0]) == pytest.approx(45.0, abs=0.5)  # 45 deg/s
    run(sim, 5.0, limits(1), vel=np.zeros((1, 3)), yaw=np.array([math.radians(90.0)]))
    assert math.degrees(sim.yaw[0]) == pytest.approx(90.0, abs=0.1)


def test_attitude_from_acceleration() -> None:
    sim = airborne(1)
    sim.yaw[0] = math.radians(90.0)  # facing east
    run(sim, DT, limits(1), acc=np.array([[0.0, 2.0, 0.0]]))
    roll, pitch = sim.attitude()
    assert pitch[0] == pytest.approx(-math.atan2(2.0, GRAVITY), abs=1e-6)  # accelerating forward: nose down
    assert roll[0] == pytest.approx(0.0, abs=1e-9)
