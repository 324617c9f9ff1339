import numpy as np
import pytest

from swarmctl.core import graph, pattern

T, DTHETA = 0.1, 0.05


def _settle(theta, weights, steps, gains=None):
    n = theta.shape[0]
    k = pattern.default_coupling(n) if gains is None else gains
    for _ in range(steps):
        theta = pattern.advance(
            theta, np.broadcast_to(theta, (n, n)), weights, k, phase_step_rad=DTHETA, period_s=T
        )
    return theta


@pytest.mark.parametrize("n", range(2, 13))
def test_complete_phase_graph_spreads_evenly_from_random_phases(n):
    rng = np.random.default_rng(100 + n)
    for _ in range(5):
        theta = _settle(rng.uniform(0, 2 * np.pi, n), graph.complete(n, 1 / 3), 4000)
        assert pattern.spread_error(theta) < 1e-3


def test_the_papers_ring_of_four_settles_into_two_clusters():
    """The documented reason for phase_graph: complete. Ring neighbours end opposite; non-neighbours coincide."""
    rng = np.random.default_rng(7)
    clustered = 0
    for _ in range(10):
        theta = _settle(rng.uniform(0, 2 * np.pi, 4), graph.ring(4, 1 / 3), 6000)
        gap = np.abs(np.angle(np.exp(1j * (theta[:, None] - theta[None, :]))))
        if gap[0, 2] < 1e-3 and gap[1, 3] < 1e-3 and abs(gap[0, 1] - np.pi) < 1e-3:
            clustered += 1
        assert pattern.spread_error(theta) > 1.0  # never the even spread
    assert clustered == 10


def test_default_coupling_is_the_papers_rule():
    assert pattern.default_coupling(5).tolist() == [1, 1, 1, 1, -1]
    assert pattern.default_coupling(2).tolist() == [
        1,
        0,
    ]  # documented exception (no linear term at synchrony)
    rows = pattern.coupling_rows(np.array([3, 5]), 5)
    assert rows.tolist() == [[1, 1, -1, 0, 0], [1, 1, 1, 1, -1]]


def test_uncoupled_phase_advances_by_the_phase_step():
    theta = pattern.advance(
        np.array([1.0]), np.zeros((1, 1)), np.zeros((1, 1)), np.array([1.0]), phase_step_rad=-0.05, period_s=T
    )
    assert theta[0] == pytest.approx(0.95)


def test_desired_state_matches_eqs_desired_pos_vel_acc():
    rho = 4.0
    theta = np.array([0.3, 2.0])
    p, v, u = pattern.desired(theta, radius_m=rho, phase_step_rad=DTHETA, period_s=T)
    p_next = rho * np.stack([np.cos(theta + DTHETA), np.sin(theta + DTHETA)], axis=1)
    p_next2 = rho * np.stack([np.cos(theta + 2 * DTHETA), np.sin(theta + 2 * DTHETA)], axis=1)
    assert np.allclose(p, rho * np.stack([np.cos(theta), np.sin(theta)], axis=1))
    assert np.allclose(v, (p_next - p) / T)
    assert np.allclose(u, ((p_next2 - p_next) / T - v) / T)
    r = np.array([[np.cos(DTHETA), -np.sin(DTHETA)], [np.sin(DTHETA), np.cos(DTHETA)]])
    assert np.allclose(u, (v @ (r - np.eye(2)).T) / T)


def test_circling_speed():
    assert pattern.circling_speed(4.0, 0.05, 0.1) == pytest.approx(2 * 4 * np.sin(0.025) / 0.1)
