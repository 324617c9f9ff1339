"""The sensing/communication graph (paper section II-A, Assumption 1, Lemma 1, Theorem 2).

Vehicles are indexed 0..n-1 here (ids 1..n in mission files); the target is node 0 of the paper's
graph G and enters only through the target weights ``a_i0``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


def ring(n: int, weight: float) -> FloatArray:
    """Adjacency (n, n) of the ring i ~ i±1 (the paper's graph for n = 4)."""
    return circulant(n, [1], weight)


def complete(n: int, weight: float) -> FloatArray:
    """Adjacency (n, n) of the complete graph."""
    a = np.full((n, n), float(weight))
    np.fill_diagonal(a, 0.0)
    return a


def circulant(n: int, offsets: list[int] | tuple[int, ...], weight: float) -> FloatArray:
    """Adjacency (n, n) with i ~ i±s for every offset s (symmetric by construction)."""
    a = np.zeros((n, n))
    idx = np.arange(n)
    for s in offsets:
        a[idx, (idx + s) % n] = weight
        a[idx, (idx - s) % n] = weight
    np.fill_diagonal(a, 0.0)
    return a


def laplacian_f(adjacency: FloatArray, target_weights: FloatArray) -> FloatArray:
    """L_f (n, n): the vehicles' block of the paper's Laplacian, with l_ii = sum_j a_ij + a_i0."""
    return np.diag(adjacency.sum(axis=1) + target_weights) - adjacency


def eigenvalues_f(adjacency: FloatArray, target_weights: FloatArray) -> FloatArray:
    """Eigenvalues (n,) of L_f in ascending order (Lemma 1: all > 0 under Assumption 1), of its symmetric
    part for a directed graph.

    With a circulant graph and one target weight L_f is circulant, and its eigenvalues are the real part of
    the discrete Fourier transform of its first row: O(n log n) instead of the O(n^3) of a dense solver
    (a 4096-vehicle ring: 4.5 s).
    """
    lf = laplacian_f(adjacency, target_weights)
    w = np.asarray(target_weights)
    if w.size > 1 and np.all(w == w[0]) and is_circulant(adjacency):
        return np.sort(np.fft.fft(lf[0]).real)
    return np.sort(np.linalg.eigvalsh(0.5 * (lf + lf.T)))


def is_symmetric(adjacency: FloatArray) -> bool:
    """True if a_ij == a_ji (undirected)."""
    a = np.asarray(adjacency, dtype=float)
    return bool(np.abs(a - a.T).max(initial=0.0) <= 1e-12)


def is_connected(adjacency: FloatArray) -> bool:
    """True if the undirected graph of the nonzero entries is connected (breadth-first search)."""
    n = adjacency.shape[0]
    if n == 0:
        return False
    link = (adjacency != 0) | (adjacency.T != 0)
    seen = np.zeros(n, dtype=bool)
    seen[0] = True
    frontier = seen.copy()
    while frontier.any():
        frontier = link[frontier].any(axis=0) & ~seen
        seen |= frontier
    return bool(seen.all())


def diameter(adjacency: FloatArray, circulant: bool | None = None) -> int:
    """Longest shortest path (hops) of the graph of ``adjacency`` (n, n) > 0; n for a disconnected one.

    Breadth-first searches in C (scipy.sparse.csgraph); a circulant graph looks the same from every vertex,
    so one search from vertex 0 is enough (missions take up to 4096 vehicles). ``circulant``: known by the
    caller (None: checked here).
    """
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import shortest_path

    a = np.asarray(adjacency)
    n = a.shape[0]
    if n <= 1:
        return 0
    edges = csr_matrix(a > 0)
    starts = [0] if (is_circulant(a) if circulant is None else circulant) else list(range(n))
    longest = 0
    for k in range(0, len(starts), 256):  # 256 rows of hop counts at a time: bounded memory
        hops = shortest_path(edges, unweighted=True, indices=starts[k : k + 256])
        if not np.isfinite(hops).all():
            return n
        longest = max(longest, int(hops.max()))
    return longest


def is_circulant(adjacency: FloatArray) -> bool:
    """True if every row is the previous row shifted right by one (weights or a boolean pattern)."""
    a = np.asarray(adjacency, dtype=float)
    n = a.shape[0]
    cols = np.arange(n)
    for start in range(0, n, 256):  # row i should be np.roll(a[0], i): a[0][(j - i) % n]; 256 rows at a time
        rows = np.arange(start, min(start + 256, n))
        # |x - y| <= 1e-8 + 1e-5 |y|, np.allclose's test, without its generality's cost (4096 rows: 2 s)
        shifted, actual = a[0][(cols[None, :] - rows[:, None]) % n], a[rows]
        if (np.abs(shifted - actual) > 1e-8 + 1e-5 * np.abs(actual)).any():
            return False
    return True


def is_uniform(adjacency: FloatArray) -> bool:
    """True if every nonzero weight is the same (Assumption 1: uniformly weighted)."""
    w = adjacency[adjacency != 0]
    return bool(w.size == 0 or np.allclose(w, w[0]))


def neighbour_table(adjacency: FloatArray) -> tuple[NDArray[np.int64], FloatArray, NDArray[np.bool_]]:
    """Fixed-width neighbour slots for vectorised agents.

    Returns
    -------
    ids : (n, D) int
        Neighbour index per slot (0 where the slot is unused), D = max degree.
    weights : (n, D) float
        a_ij per slot (0 where unused).
    used : (n, D) bool
        Slot in use.
    """
    n = adjacency.shape[0]
    nbrs = [np.flatnonzero(adjacency[i]) for i in range(n)]
    d = max((len(x) for x in nbrs), default=0)
    ids = np.zeros((n, d), dtype=np.int64)
    weights = np.zeros((n, d))
    used = np.zeros((n, d), dtype=bool)
    for i, js in enumerate(nbrs):
        ids[i, : len(js)] = js
        weights[i, : len(js)] = adjacency[i, js]
        used[i, : len(js)] = True
    return ids, weights, used


def bypass(adjacency: FloatArray) -> FloatArray:
    """Adjacency (n, n) of the edges that close the graph around a lost vehicle: i ~ j when both are
    neighbours of some k but not of each other (a ring's i ~ i±2). Weight: the graph's mean edge weight.

    An agent uses such an edge only while a vehicle it passes through is silent (:func:`slot_table`),
    so that losing any one vehicle leaves the others connected (a ring of n becomes a ring of n - 1).
    """
    a = (adjacency != 0) | (adjacency.T != 0)
    hops = (a.astype(np.int64) @ a.astype(np.int64)) > 0
    out = hops & ~a
    np.fill_diagonal(out, False)
    w = adjacency[adjacency != 0]
    return out * (float(w.mean()) if w.size else 0.0)


@dataclass(frozen=True, slots=True)
class SlotTable:
    """Neighbour slots of the estimation graph plus its bypass edges (shapes: n vehicles, D slots).

    ``ids``, ``weights``, ``used`` as :func:`neighbour_table`; the first ``primary_slots`` columns are
    the graph's own edges, the rest its bypass edges. ``through`` (n, D, D) is None without bypass
    edges; else ``through[i, d, e]`` says that bypass slot d's vehicle is reached through primary slot
    e's vehicle.
    """

    ids: NDArray[np.int64]
    weights: FloatArray
    used: NDArray[np.bool_]
    primary_slots: int
    through: NDArray[np.bool_] | None

    @property
    def primary(self) -> NDArray[np.bool_]:
        """(n, D) slot is one of the graph's own edges."""
        out = self.used.copy()
        out[:, self.primary_slots:] = False
        return out


def slot_table(adjacency: FloatArray, rewire: bool = True) -> SlotTable:
    """The slots of ``adjacency`` (its edges first, in the columns :func:`neighbour_table` gives them)
    followed by the :func:`bypass` edges when ``rewire``."""
    ids, weights, used = neighbour_table(adjacency)
    extra = bypass(adjacency) if rewire else None
    if extra is None or not extra.any():
        return SlotTable(ids, weights, used, ids.shape[1], None)
    xi, xw, xu = neighbour_table(extra)
    d0 = ids.shape[1]
    ids2 = np.hstack([ids, xi])
    link = adjacency != 0
    through = np.zeros((ids.shape[0], ids2.shape[1], ids2.shape[1]), dtype=bool)
    for i in range(ids.shape[0]):
        for d in np.flatnonzero(xu[i]):
            j = xi[i, d]
            through[i, d0 + d, :d0] = used[i] & link[ids[i], j]
    return SlotTable(ids2, np.hstack([weights, xw]), np.hstack([used, xu]), d0, through)


def usable_graph(table: SlotTable, fresh: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """(n, D) slots an agent uses: a fresh primary slot, or a fresh bypass slot while a vehicle it
    passes through is not fresh (``fresh`` (n, D): a recent message sits in the slot)."""
    if table.through is None:
        return fresh & table.used
    gone = table.through & ~fresh[:, None, :]
    return fresh & (table.primary | gone.any(axis=2))


@dataclass(frozen=True, slots=True)
class GainCheck:
    """Theorem 2 gain condition k_p T < k_v < 4 / (lambda_n T U_trac).

    Attributes are the interval bounds (s^-1 for k_v), the largest eigenvalue of L_f, and whether
    the gains satisfy it. ``spectral_radius`` is max |s| over the roots of the paper's characteristic
    polynomial p(s, lambda_i) with no saturation (s_i = 1): below 1 means the linear error dynamics
    (eq. ``error_dynamic``) are stable.

    The paper's upper bound is not sufficient: the third Routh condition of its own proof,
    k_p T^2 lambda - 2 k_v T lambda + 4 > 0, gives k_v < 2 / (lambda T) + k_p T / 2, about half of
    4 / (lambda T). ``kv_exact_high`` reports it (docs/algorithm.md).
    """

    kv_low: float
    kv_high: float
    lambda_max: float
    ok: bool
    spectral_radius: float
    kv_exact_high: float
    """The exact upper bound 2 / (lambda_n T) + k_p T / 2 from the same Routh conditions (s_i = 1)."""


def theorem3_bound(spectral_radius: float, period_s: float, u0: float, eta: float = 0.0) -> float:
    """Theorem 3's ultimate bound (eta + T U_0) / (1 - sigma_max) on the tracking error ||e_k||_inf, m, for a
    target whose input stays below U_0 (m/s^2); ``eta`` bounds the estimation error's share. sigma_max is
    the linear error dynamics' :attr:`GainCheck.spectral_radius`; inf when it is not below 1."""
    if not spectral_radius < 1.0:
        return float("inf")
    return (eta + period_s * u0) / (1.0 - spectral_radius)


def theorem2(kp: float, kv: float, period_s: float, u_trac: float, eigenvalues: FloatArray) -> GainCheck:
    """Check the gains against Theorem 2 (eq. ``kpkv``) for the eigenvalues of L_f."""
    lam_n = float(np.max(eigenvalues))
    low = kp * period_s
    high = 4.0 / (lam_n * period_s * u_trac)
    radius = 0.0
    for lam in eigenvalues:
        b = kv * period_s * lam - 2.0
        c = kp * period_s**2 * lam - kv * period_s * lam + 1.0
        radius = max(radius, float(np.max(np.abs(np.roots([1.0, b, c])))))
    return GainCheck(
        kv_low=low,
        kv_high=high,
        lambda_max=lam_n,
        ok=bool(low < kv < high),
        spectral_radius=radius,
        kv_exact_high=2.0 / (lam_n * period_s) + 0.5 * kp * period_s,
    )
