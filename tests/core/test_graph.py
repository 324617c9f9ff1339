import numpy as np
import pytest

from swarmctl.core import graph


def test_ring_of_four_is_the_papers_matrix():
    a = graph.ring(4, 1.0)
    assert np.array_equal(a, [[0, 1, 0, 1], [1, 0, 1, 0], [0, 1, 0, 1], [1, 0, 1, 0]])


def test_eigenvalues_of_the_papers_graph():
    # L_f = (2a + a0) I - A for the ring: eigenvalues a0 + a (2 - 2 cos(2 pi m / 4))
    eig = graph.eigenvalues_f(graph.ring(4, 1 / 3), np.full(4, 1 / 3))
    assert eig == pytest.approx([1 / 3, 1, 1, 5 / 3])


@pytest.mark.parametrize("n,offsets", [(5, [1]), (8, [1, 2]), (9, [1, 3]), (12, [1, 2, 4])])
def test_circulant_graphs_are_symmetric_connected_circulant(n, offsets):
    a = graph.circulant(n, offsets, 0.5)
    assert graph.is_symmetric(a) and graph.is_connected(a) and graph.is_circulant(a) and graph.is_uniform(a)


def test_disconnected_and_directed_graphs_are_detected():
    a = np.zeros((4, 4))
    a[0, 1] = a[1, 0] = a[2, 3] = a[3, 2] = 1
    assert not graph.is_connected(a)
    b = graph.ring(4, 1.0)
    b[0, 1] = 0
    assert not graph.is_symmetric(b)
    c = graph.ring(4, 1.0)
    c[0, 2] = c[2, 0] = 1
    assert not graph.is_circulant(c)


def test_neighbour_table_pads_unused_slots():
    a = np.zeros((3, 3))
    a[0, 1] = a[1, 0] = a[1, 2] = a[2, 1] = 0.5
    ids, w, used = graph.neighbour_table(a)
    assert ids.shape == (3, 2)
    assert used.tolist() == [[True, False], [True, True], [True, False]]
    assert ids[1].tolist() == [0, 2] and w[1].tolist() == [0.5, 0.5]


def _routh_stable(kp, kv, t, lam):
    # bilinear transform of p(s, lambda) (proof of Theorem 2, s_i = 1): all coefficients positive
    c2, c1, c0 = (
        kp * t * t * lam,
        2 * (kv * t * lam - kp * t * t * lam),
        kp * t * t * lam - 2 * kv * t * lam + 4,
    )
    return c2 > 0 and c1 > 0 and c0 > 0


@pytest.mark.parametrize("u_trac", [0.7, 1.0])
def test_gain_check_agrees_with_theorem_2_on_a_grid(u_trac):
    eig = graph.eigenvalues_f(graph.ring(4, 1 / 3), np.full(4, 1 / 3))
    t = 0.1
    for kp in np.linspace(0.1, 40, 25):
        for kv in np.linspace(0.05, 60, 41):
            chk = graph.theorem2(kp, kv, t, u_trac, eig)
            assert chk.ok == (kp * t < kv < 4 / (eig.max() * t * u_trac))
            # the spectral radius is an independent, exact test of the unsaturated error dynamics
            stable = all(_routh_stable(kp, kv, t, lam) for lam in eig)
            if abs(chk.spectral_radius - 1) > 1e-9:
                assert (chk.spectral_radius < 1) == stable, (kp, kv)
            exact = kp * t < kv < 2 / (eig.max() * t) + kp * t / 2
            assert stable == exact
            assert chk.kv_exact_high == 2 / (eig.max() * t) + kp * t / 2


def test_the_papers_interval_is_not_sufficient():
    """Theorem 2's k_v < 4/(lambda_n T U_trac) admits unstable gains: the bilinear-transformed constant
    coefficient k_p T^2 lambda - 2 k_v T lambda + 4 > 0 gives k_v < 2/(lambda T) + k_p T/2."""
    eig = graph.eigenvalues_f(graph.ring(4, 1 / 3), np.full(4, 1 / 3))
    chk = graph.theorem2(0.1, 20.0, 0.1, 1.0, eig)
    assert chk.ok  # inside the paper's interval (k_v < 24)
    assert chk.spectral_radius > 1  # yet the error dynamics diverge (k_v > 12.005)


def test_bypass_edges_keep_the_graph_connected_when_vehicles_are_lost() -> None:
    ring = graph.ring(6, 1.0)
    t = graph.slot_table(ring)
    assert t.primary_slots == 2 and t.ids.shape == (6, 4)
    assert sorted(t.ids[0, 2:]) == [2, 4]  # i ~ i +- 2
    assert np.array_equal(graph.slot_table(ring, rewire=False).ids, graph.neighbour_table(ring)[0])
    assert graph.slot_table(graph.complete(5, 1.0)).through is None  # nothing to bypass
    for lost in ([1], [1, 4], [0, 3], [2]):
        fresh = t.used & ~np.isin(t.ids, lost)
        fresh[lost] = False
        use = graph.usable_graph(t, fresh)
        keep = [i for i in range(6) if i not in lost]
        a = np.zeros((6, 6))
        for i in keep:
            a[i, t.ids[i][use[i]]] = 1.0
        sub = a[np.ix_(keep, keep)]
        assert graph.is_connected(sub + sub.T), lost
        # Nobody uses a bypass edge while the vehicles it passes are heard.
        assert not graph.usable_graph(t, t.used)[:, 2:].any()


def test_a_bypass_slot_counts_only_while_the_vehicle_between_is_silent() -> None:
    t = graph.slot_table(graph.ring(4, 1.0))  # vehicle 0: slots 1, 3 and the bypass to 2 (through 1 or 3)
    fresh = t.used.copy()
    assert graph.usable_graph(t, fresh)[0].tolist() == [True, True, False]
    fresh[0, 0] = False  # vehicle 1 silent
    assert graph.usable_graph(t, fresh)[0].tolist() == [False, True, True]


def test_diameter_of_rings_circulants_custom_and_split_graphs() -> None:
    def circ(n: int, offsets: list[int]) -> np.ndarray:
        a = np.zeros((n, n))
        for o in offsets:
            for i in range(n):
                a[i, (i + o) % n] = a[(i + o) % n, i] = 1.0
        return a

    assert graph.diameter(circ(4, [1])) == 2 and graph.diameter(circ(64, [1, 2])) == 16
    assert graph.diameter(circ(64, [1, 4, 25])) == 4 and graph.diameter(circ(1000, [1])) == 500
    chord = circ(12, [1])
    chord[0, 6] = chord[6, 0] = 1.0  # not circulant: every vertex is searched from
    assert graph.diameter(chord) == 6
    cut = circ(10, [1])
    cut[0, 1] = cut[1, 0] = cut[5, 6] = cut[6, 5] = 0.0
    assert graph.diameter(cut) == 10  # disconnected: n
    assert graph.diameter(np.zeros((1, 1))) == 0


def test_the_circulant_shortcuts_agree_with_the_dense_solver_and_take_boolean_patterns() -> None:
    """eigenvalues_f goes by the FFT for circulant graphs with one target weight (check at n = 4096)."""
    rng = np.random.default_rng(3)
    for a, w in ((graph.ring(6, 0.3), np.full(6, 0.3)), (graph.circulant(16, [1, 6], 0.33), np.full(16, 0.33)),
                 (graph.complete(5, 0.2), np.full(5, 0.1))):
        lf = graph.laplacian_f(a, w)
        assert np.allclose(graph.eigenvalues_f(a, w), np.sort(np.linalg.eigvalsh(lf)), atol=1e-12)
    directed = graph.circulant(8, [1], 0.3)
    directed[np.arange(8), (np.arange(8) - 1) % 8] = 0.0  # one way round: L_f's symmetric part
    lf = graph.laplacian_f(directed, np.full(8, 0.3))
    assert np.allclose(graph.eigenvalues_f(directed, np.full(8, 0.3)), np.sort(np.linalg.eigvalsh(0.5 * (lf + lf.T))))
    a = graph.ring(7, 0.3)
    assert graph.is_circulant(a > 0) and graph.is_symmetric(a > 0) and graph.diameter(a > 0) == 3
    b = a.copy()
    b[0, 3] = b[3, 0] = rng.random()
    assert not graph.is_circulant(b) and graph.is_symmetric(b) and not graph.is_symmetric(directed)


def test_theorem_3_bounds_the_linear_error_dynamics_under_a_rotating_target_input() -> None:
    """e_k+1 = E e_k - T u_n0,k (eq. error_dynamic_2) on the paper's ring of four, the target input of its
    simulation 2 (0.1 m/s^2 turning once in 450 steps): the error stays inside (T U_0) / (1 - sigma_max)."""
    n, period, kp, kv, u0 = 4, 0.1, 0.9, 1.0, 0.1
    lap = graph.laplacian_f(graph.ring(n, 1 / 3), np.full(n, 1 / 3))  # the target pins every vehicle
    e_mat = np.block([[np.eye(n), period * np.eye(n)], [-kp * period * lap, np.eye(n) - kv * period * lap]])
    chk = graph.theorem2(kp, kv, period, 1.0, np.linalg.eigvalsh(lap))
    bound = graph.theorem3_bound(chk.spectral_radius, period, u0)
    assert bound == pytest.approx(period * u0 / (1 - chk.spectral_radius)) and 0.6 < bound < 0.7
    e, worst = np.zeros((2 * n, 2)), 0.0
    for k in range(12000):
        a = 2 * np.pi * k / 450
        e = e_mat @ e
        e[n:] -= period * u0 * np.array([-np.sin(a), np.cos(a)])
        worst = max(worst, float(np.abs(e).max()))
    assert 0.2 < worst < bound  # 0.35 m against 0.65 m: the bound holds, with room
    assert graph.theorem3_bound(1.0, period, u0) == float("inf")
