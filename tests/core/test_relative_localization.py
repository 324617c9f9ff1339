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


def test_the_outlier_gate_rejects_a_non_line_of_sight_range_and_keeps_the_rest():
    k = np.arange(600)
    deltas = 0.2 * np.stack([np.cos(0.05 * k), np.sin(0.05 * k)], axis=1)
    def run(gate, spike=2.0):
        rng = np.random.default_rng(7)  # the same range noise in every run
        state = rl.init(1, 1, 1.0)
        p = np.array([3.0, -2.0])
        errs, rejected = [], []
        for j, dlt in enumerate(deltas):
            p = p + dlt
            d = np.linalg.norm(p) + rng.normal(0, 0.01) + (spike if j % 50 == 49 else 0.0)  # NLOS spikes
            before = state
            state = rl.update(state, dlt[None, None, :], np.array([[d]]), np.array([[True]]), forgetting=0.9,
                              gamma_max=1000.0, gate=gate, range_std=0.01)
            # a rejected correction leaves Gamma as it was and only moves the estimate by delta
            if gate is not None and np.array_equal(state.gamma, before.gamma) and j > 0:
                rejected.append(j)
                np.testing.assert_allclose(state.p_hat, before.p_hat + dlt)
            errs.append(np.linalg.norm(state.p_hat[0, 0] - p))
        return np.array(errs), rejected

    gated, rejected = run(1.0)
    plain, _ = run(None)
    clean, _ = run(None, spike=0.0)
    # A spike enters two regressands (as d_k, then as d_k-1); nothing else is ever rejected, and once
    # the estimate has converged (from step 100) both are, for every spike.
    spikes = {j for j in range(600) if j % 50 in (49, 0) and j > 0}
    assert set(rejected) <= spikes
    assert {j for j in spikes if j >= 100} <= set(rejected)
    # Gated, the spikes cost nothing: the error is the spike-free run's; ungated they wreck the estimate.
    assert abs(gated[300:].mean() - clean[300:].mean()) < 0.2 * clean[300:].mean(), (gated.mean(), clean.mean())
    assert plain[300:].mean() > 10 * clean[300:].mean(), (plain[300:].mean(), clean[300:].mean())
