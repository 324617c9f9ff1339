import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmctl.core import relative_localization as rl


def _run(p0, deltas, noise=0.0, rng=None, forgetting=0.9, gamma_max=1000.0):
    """Drive one edge with relative displacements (K, 2); returns estimates and truths per step."""
    state = rl.init(1, 1, 1.0)
    p = np.array(p0, dtype=float)
    est, truth, gammas = [], [], []
    for dlt in deltas:
        p = p + dlt
        d = np.linalg.norm(p) + (rng.normal(0, noise) if noise else 0.0)
        state = rl.update(
            state,
            dlt[None, None, :],
            np.array([[d]]),
            np.array([[True]]),
            forgetting=forgetting,
            gamma_max=gamma_max,
        )
        est.append(state.p_hat[0, 0].copy())
        truth.append(p.copy())
        gammas.append(state.gamma[0, 0].copy())
    return np.array(est), np.array(truth), np.array(gammas)


def test_recovers_relative_position_from_exciting_noise_free_motion():
    k = np.arange(400)
    deltas = 0.2 * np.stack(
        [np.cos(0.05 * k), np.sin(0.05 * k)], axis=1
    )  # a circling pair, as in the pattern
    est, truth, _ = _run([3.0, -2.0], deltas)
    err = np.linalg.norm(est - truth, axis=1)
    assert err[0] > 0.5
    assert err[-1] < 1e-6
    assert err[200:].max() < 1e-6


def test_does_not_diverge_without_excitation():
    # at rest, then moving in one fixed direction only: Gamma is bounded and the estimate stays finite
    deltas = np.zeros((3000, 2))
    deltas[1500:] = [0.1, 0.0]
    est, truth, gammas = _run([2.0, 1.0], deltas)
    assert np.all(np.isfinite(est)) and np.all(np.isfinite(gammas))
    assert np.trace(gammas[-1]) <= 1000.0 + 1e-9
    err = np.linalg.norm(est - truth, axis=1)
    assert err.max() <= np.linalg.norm([2.0, 1.0]) + 1e-9  # never worse than the initial zero guess


def test_propagates_without_correction():
    state = rl.init(1, 1, 1.0)
    out = rl.update(
        state,
        np.array([[[0.3, -0.1]]]),
        np.array([[5.0]]),
        np.array([[False]]),
        forgetting=0.9,
        gamma_max=1000.0,
    )
    assert np.allclose(out.p_hat, [[[0.3, -0.1]]])
    assert np.array_equal(out.gamma, state.gamma)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000), noise=st.floats(0.001, 0.05))
def test_gain_stays_symmetric_positive_definite_under_noise(seed, noise):
    rng = np.random.default_rng(seed)
    deltas = rng.normal(0, 0.15, (600, 2))
    _, _, gammas = _run(rng.uniform(-5, 5, 2), deltas, noise=noise, rng=rng)
    assert np.allclose(gammas, np.swapaxes(gammas, 1, 2), atol=0, rtol=0)
    assert np.all(np.linalg.eigvalsh(gammas) > 0)
