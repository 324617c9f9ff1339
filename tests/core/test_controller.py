import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from swarmctl.core import controller
from swarmctl.core.controller import CollisionParams

vec = arrays(float, (6, 2), elements=st.floats(-1e6, 1e6))


@settings(max_examples=200, deadline=None)
@given(u=vec, bound=st.floats(1e-3, 100))
def test_bounded_term_never_exceeds_u_trac(u, bound):
    out = controller.saturate(u, bound)
    assert np.all(np.linalg.norm(out, axis=1) <= bound * (1 + 1e-12))
    inside = np.linalg.norm(u, axis=1) <= bound
    assert np.array_equal(out[inside], u[inside])
    # direction is kept
    big = ~inside
    cross = out[big, 0] * u[big, 1] - out[big, 1] * u[big, 0]
    assert np.allclose(cross, 0, atol=1e-6 * np.abs(u).max(initial=1.0))


def test_tracking_term_is_eq_formationtrackingcontrol():
    rng = np.random.default_rng(3)
    b, d = 2, 3
    args = dict(
        p_ij=rng.normal(size=(b, d, 2)),
        p_star_ij=rng.normal(size=(b, d, 2)),
        v_i=rng.normal(size=(b, 2)),
        v_j=rng.normal(size=(b, d, 2)),
        v_star_ij=rng.normal(size=(b, d, 2)),
        a_ij=rng.random((b, d)),
        p_i0=rng.normal(size=(b, 2)),
        p_star_i0=rng.normal(size=(b, 2)),
        v_0=rng.normal(size=(b, 2)),
        v_star_i0=rng.normal(size=(b, 2)),
        a_i0=rng.random(b),
    )
    u = controller.tracking_term(**args, kp=0.9, kv=0.5)
    for i in range(b):
        ref = np.zeros(2)
        for j in range(d):
            ref -= 0.9 * args["a_ij"][i, j] * (args["p_ij"][i, j] - args["p_star_ij"][i, j])
            ref -= 0.5 * args["a_ij"][i, j] * (args["v_i"][i] - args["v_j"][i, j] - args["v_star_ij"][i, j])
        ref -= 0.9 * args["a_i0"][i] * (args["p_i0"][i] - args["p_star_i0"][i])
        ref -= 0.5 * args["a_i0"][i] * (args["v_i"][i] - args["v_0"][i] - args["v_star_i0"][i])
        assert np.allclose(u[i], ref)


def test_collision_term_pushes_away_and_only_when_close():
    c = CollisionParams(k1=30, k2=5, d_safe=0.55, u_max=0.5)
    pts = np.array([[[0.3, 0.0], [np.nan, np.nan]], [[0.0, 0.8], [np.nan, np.nan]]])
    u = controller.collision_term(pts, c)
    assert u[0, 0] < 0 and u[0, 1] == 0  # pushed away from the point at +x
    assert np.allclose(u[1], 0)  # 0.8 m is beyond d_safe
    assert u[0, 0] == -30 * np.exp(-0.09 / 5)


def test_yield_removes_the_closing_command():
    prev, now = np.array([[[0.8, 0.0]]]), np.array([[[0.7, 0.0]]])  # closing at 1 m/s, 0.7 m away
    a = controller.yield_to(now, prev, np.array([[1.0, 0.5]]), 0.55, 0.1)
    # 0.7 - 2 T 1 m/s <= 0.55: the command keeps no closing part and brakes the 1 m/s
    assert a[0, 0] == pytest.approx(-1.0 / 0.1) and a[0, 1] == 0.5
    far = controller.yield_to(
        np.array([[[2.0, 0.0]]]), np.array([[[2.1, 0.0]]]), np.array([[1.0, 0.5]]), 0.55, 0.1
    )
    assert np.array_equal(far, [[1.0, 0.5]])
