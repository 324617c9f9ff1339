"""The DKF against filters written out here in the paper's 6-state form."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmctl.core import target_filter as tf

T = 0.1


def _six_state():
    a6 = np.kron(tf.transition(T), np.eye(2))
    q6 = np.kron(tf.process_noise(T, 0.04, 0.001), np.eye(2))
    h = np.zeros((4, 6))
    h[0:2, 0:2] = np.eye(2)
    h[2:4, 4:6] = T * np.eye(2)
    return a6, q6, h


def _no_neighbours(b=1):
    return tf.Neighbours(
        np.zeros((b, 0, 2)),
        np.zeros((b, 0), bool),
        np.zeros((b, 0)),
        np.zeros((b, 0, 4)),
        np.zeros((b, 0), bool),
    )


def test_transition_is_the_papers_A():
    a6, _, _ = _six_state()
    ref = np.eye(6)
    ref[0:2, 2:4] = -T * np.eye(2)
    ref[0:2, 4:6] = T * np.eye(2)
    assert np.array_equal(a6, ref)


def test_without_neighbours_equals_a_standard_kalman_filter(rng):
    a6, q6, h = _six_state()
    r = np.diag([0.02**2] * 2 + [0.01**2] * 2)
    x6, p6 = rng.normal(size=6), np.eye(6)
    x, p = x6[None].copy(), np.eye(3)[None]
    for k in range(200):
        u = rng.normal(size=2)
        z = rng.normal(size=4)
        seen = k % 7 != 3  # some steps without a target measurement
        x6 = a6 @ x6
        x6[4:6] += T * u
        p6 = a6 @ p6 @ a6.T + q6
        hk, rk, zk = (h, r, z) if seen else (h[2:], r[2:, 2:], z[2:])
        s = hk @ p6 @ hk.T + rk
        kg = p6 @ hk.T @ np.linalg.inv(s)
        x6 = x6 + kg @ (zk - hk @ x6)
        p6 = (np.eye(6) - kg @ hk) @ p6
        x, p = tf.predict(x, p, u[None], tf.transition(T), tf.process_noise(T, 0.04, 0.001), T)
        x, p = tf.correct(
            x,
            p,
            z[None, :2],
            np.array([seen]),
            z[None, 2:],
            np.array([True]),
            _no_neighbours(),
            period_s=T,
            std_q=0.02,
            std_delta=0.01,
            consensus_gain=0.1,
        )
        assert np.allclose(x[0], x6, atol=1e-9)
        assert np.allclose(tf.full_covariance(p)[0], p6, atol=1e-12)


def test_neighbours_enter_as_the_information_form_of_eq_correctDKF(rng):
    """Two neighbours (one sees the target) against eq. correctDKF written out in 6-state information form."""
    _, _, h = _six_state()
    sq, sd, eps = 0.02, 0.01, 0.1
    x_bar = rng.normal(size=(1, 6))
    m = rng.normal(size=(3, 3))
    p3 = (m @ m.T + np.eye(3))[None]
    q_own, delta = rng.normal(size=2), rng.normal(size=2) * 0.1
    q_nb = rng.normal(size=(1, 2, 2))
    tgt_nb = rng.normal(size=(1, 2, 4))
    prec = np.array([[1 / sq**2, 1 / (sq**2 + 0.3**2)]])
    nb = tf.Neighbours(
        np.where([[[True], [False]]], q_nb, 0.0),
        np.array([[True, False]]),
        prec,
        tgt_nb,
        np.array([[True, True]]),
    )
    x, p = tf.correct(
        x_bar,
        p3,
        q_own[None],
        np.array([True]),
        delta[None],
        np.array([True]),
        nb,
        period_s=T,
        std_q=sq,
        std_delta=sd,
        consensus_gain=eps,
    )
    p6 = tf.full_covariance(p3)[0]
    info = np.linalg.inv(p6)
    innov = np.zeros(6)
    hq, hd = h[:2], h[2:]
    sources = [(q_own, 1 / sq**2), (q_nb[0, 0], prec[0, 0])]
    for q, w in sources:
        info += w * hq.T @ hq
        innov += w * hq.T @ (q - hq @ x_bar[0])
    for _ in range(3):  # own delta, once per source in N_i u {i} (both messages usable)
        info += hd.T @ hd / sd**2
        innov += hd.T @ (delta - hd @ x_bar[0]) / sd**2
    p_post = np.linalg.inv(info)
    consensus = np.zeros(6)
    consensus[:4] = eps * (tgt_nb[0] - x_bar[0, :4]).sum(axis=0)
    ref = x_bar[0] + consensus + p_post @ innov
    assert np.allclose(x[0], ref, atol=1e-9)
    assert np.allclose(tf.full_covariance(p)[0], p_post, atol=1e-9)


def test_without_any_target_measurement_the_target_part_is_only_predicted(rng):
    x_bar = rng.normal(size=(1, 6))
    p3 = np.eye(3)[None]
    x, _ = tf.correct(
        x_bar,
        p3,
        np.full((1, 2), np.nan),
        np.array([False]),
        np.zeros((1, 2)),
        np.array([False]),
        _no_neighbours(),
        period_s=T,
        std_q=0.01,
        std_delta=0.01,
        consensus_gain=0.1,
    )
    assert np.array_equal(x, x_bar)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), steps=st.integers(1, 300))
def test_covariance_stays_symmetric_positive_definite(seed, steps):
    rng = np.random.default_rng(seed)
    x, p = np.zeros((3, 6)), np.eye(3)[None].repeat(3, axis=0)
    for _ in range(steps):
        x, p = tf.predict(
            x, p, rng.normal(size=(3, 2)), tf.transition(T), tf.process_noise(T, 0.04, 0.001), T
        )
        seen = rng.random(3) < 0.7
        nb = tf.Neighbours(
            rng.normal(size=(3, 2, 2)),
            rng.random((3, 2)) < 0.5,
            np.full((3, 2), 1e3),
            rng.normal(size=(3, 2, 4)),
            rng.random((3, 2)) < 0.8,
        )
        x, p = tf.correct(
            x,
            p,
            rng.normal(size=(3, 2)),
            seen,
            rng.normal(size=(3, 2)),
            rng.random(3) < 0.9,
            nb,
            period_s=T,
            std_q=0.01,
            std_delta=0.01,
            consensus_gain=0.1,
        )
        assert np.array_equal(p, np.swapaxes(p, 1, 2))
        assert np.all(np.linalg.eigvalsh(p) > 0)
