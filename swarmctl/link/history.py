"""The vehicles' sample histories in one array: what the control step samples, kept as rings of numbers.

A ground process keeps, per vehicle, short histories of the messages the control step samples at its
epochs: positions (LOCAL_POSITION_NED, ODOMETRY), UWB ranging rounds, target detections and proximity
readings (OBSTACLE_DISTANCE), plus the lockstep tick (SWARM_STEP). :class:`History` holds them for n
vehicles in one float64 array, a row per vehicle: bookkeeping columns, then one ring per kind. The
same few functions write and read it everywhere:

- ``put_*`` append a sample with the checks that keep a corrupt or hostile one out (the telemetry's
  handlers call them, and the compiled intake calls them straight from a datagram, :mod:`.intake`);
- ``*_at`` sample a vehicle at an epoch, and :func:`sample` samples a whole swarm at its epochs in one
  call (the formation step's measurements).

Times are vehicle µs (held as float64: exact below 2**53 µs, 285 years), positions NED m, velocities
NED m/s. With numba (``swarmctl[fast]``) the functions are compiled once, for the one signature each
takes; without it they run as Python on the same array.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import decode as dec

try:
    from numba import njit
except ImportError:  # pragma: no cover - the fast extra is not installed
    njit = None

HOT = ("LOCAL_POSITION_NED", "UWB_RANGE_SET", "TARGET_DETECTION", "OBSTACLE_DISTANCE", "SWARM_STEP")
"""The messages the compiled intake puts straight into the history, in kind order."""

PEERS = 20
"""Entries of a ranging round (UWB_RANGE_SET.range)."""
SECTORS = dec.OBSTACLE_ELEMENTS
"""Elements of a proximity reading."""

# Rings: positions, ranging rounds, detections, proximity readings.
POS, RNG, DET, PRX = 0, 1, 2, 3
LENGTHS = (64, 256, 64, 16)
"""Samples kept per ring: several seconds at the rates the flight asks for (a UWB_RANGE is a round of one)."""
WIDTHS = (7, 4 + 2 * PEERS, 6, 2 + 2 * SECTORS)
"""Numbers per sample: (t, n, e, d, vn, ve, vd); (t, std, valid, count, peers[20], ranges[20]);
(t, n, e, d, std, valid); (t, max range m, points[72][2])."""

# Bookkeeping columns of a row.
CNT = 0
"""4 columns: samples ever put in each ring (the newest is in slot (CNT - 1) % length)."""
LEN = 4
"""4 columns: samples each ring holds (a ring is emptied when the vehicle's clock goes back)."""
STEP, STEP_T, REPEATS = 8, 9, 10
"""The latest SWARM_STEP (step -1: none) and how often it was heard again."""
NEWEST = 11
"""The newest vehicle time of a sample taken since the telemetry last looked (-1: none), µs."""
FRESH = 12
"""Messages the compiled intake took since the telemetry last looked."""
COUNT = 13
"""5 columns: messages the compiled intake took, per hot kind."""
REJECT = 18
"""5 columns: messages it dropped as non-finite or impossible, per hot kind."""
WARN = 23
"""Non-zero when it dropped one since the telemetry last looked."""
META = 24

_BASE = []
_col = META
for _ln, _w in zip(LENGTHS, WIDTHS, strict=True):
    _BASE.append(_col)
    _col += _ln * _w
BASES = tuple(_BASE)
"""First column of each ring."""
WIDTH = _col
"""Columns of a row (about 14 500: 116 kB per vehicle)."""

# put_* results
KEPT, SAME, REJECTED = 0, 1, 2


def _jit(sig: str | None = None) -> Any:
    if njit is None:
        return lambda f: f
    return njit(sig, cache=True, nogil=True) if sig else njit(cache=True, nogil=True)


# ---------------------------------------------------------------------------------------- rings


@_jit("int64(float64[:, ::1], int64, int64, int64)")
def slot(f, row, ring, back):  # pragma: no cover - compiled
    """The first column of the sample ``back`` places before the newest one (0: the newest) of a ring."""
    n = LENGTHS[ring]
    return BASES[ring] + ((int(f[row, CNT + ring]) - 1 - back) % n) * WIDTHS[ring]


@_jit("int64(float64[:, ::1], int64, int64)")
def _push(f, row, ring):  # pragma: no cover - compiled
    """A new newest slot (its first column); the oldest sample goes when the ring is full."""
    f[row, CNT + ring] += 1.0
    if f[row, LEN + ring] < LENGTHS[ring]:
        f[row, LEN + ring] += 1.0
    return slot(f, row, ring, 0)


@_jit("void(float64[:, ::1], int64, float64)")
def _stamp(f, row, t):  # pragma: no cover - compiled
    if t > f[row, NEWEST]:
        f[row, NEWEST] = t


@_jit("int64(float64[:, ::1], int64, float64, float64, float64, float64, float64, float64, float64)")
def put_position(f, row, t, x, y, z, vx, vy, vz):  # pragma: no cover - compiled
    """A position (NED m) and velocity (NED m/s) at vehicle time t: KEPT, SAME (that instant is there, e.g.
    from ODOMETRY and LOCAL_POSITION_NED) or REJECTED (a coordinate non-finite or beyond the plausible bounds,
    ``decode.MAX_POSITION_M`` and ``MAX_VELOCITY_MS``). A time before the newest one empties the ring: the
    vehicle rebooted."""
    p, v = dec.MAX_POSITION_M, dec.MAX_VELOCITY_MS
    if not (-p <= x <= p and -p <= y <= p and -p <= z <= p and -v <= vx <= v and -v <= vy <= v and -v <= vz <= v):
        return REJECTED
    if f[row, LEN + POS] > 0:
        last = f[row, slot(f, row, POS, 0)]
        if t <= last:
            if t == last:
                return SAME
            f[row, LEN + POS] = 0.0
    c = _push(f, row, POS)
    f[row, c], f[row, c + 1], f[row, c + 2], f[row, c + 3] = t, x, y, z
    f[row, c + 4], f[row, c + 5], f[row, c + 6] = vx, vy, vz
    _stamp(f, row, t)
    return KEPT


@_jit("int64(float64[:, ::1], int64, float64, float64[::1], float64[::1], int64, float64, boolean)")
def put_ranges(f, row, t, peers, ranges, count, std, valid):  # pragma: no cover - compiled
    """A ranging round: ``ranges[:count]`` m to ``peers[:count]`` (NaN: not measured). REJECTED when a range
    is infinite, negative or beyond the plausible bounds (the round is suspect)."""
    top = dec.MAX_POSITION_M
    count = min(count, PEERS)
    for j in range(count):
        r = ranges[j]
        if r == r and not (0.0 <= r <= top):
            return REJECTED
    c = _push(f, row, RNG)
    f[row, c], f[row, c + 1], f[row, c + 2], f[row, c + 3] = t, std, 1.0 if valid else 0.0, count
    for j in range(count):
        f[row, c + 4 + j] = peers[j]
        f[row, c + 4 + PEERS + j] = ranges[j]
    _stamp(f, row, t)
    return KEPT


@_jit("int64(float64[:, ::1], int64, float64, float64, float64, float64, float64, boolean)")
def put_target(f, row, t, x, y, z, std, valid):  # pragma: no cover - compiled
    """A detection: the target minus the vehicle, NED m. REJECTED when a coordinate is non-finite or beyond
    the plausible bounds (so a kept one is finite, and valid as flagged)."""
    p = dec.MAX_POSITION_M
    if not (-p <= x <= p and -p <= y <= p and -p <= z <= p):
        return REJECTED
    c = _push(f, row, DET)
    f[row, c], f[row, c + 1], f[row, c + 2], f[row, c + 3] = t, x, y, z
    f[row, c + 4], f[row, c + 5] = std, 1.0 if valid else 0.0
    _stamp(f, row, t)
    return KEPT


@_jit("int64(float64[:, ::1], int64, float64, float64[:, ::1], float64)")
def put_proximity(f, row, t, points, max_range):  # pragma: no cover - compiled
    """A proximity reading: ``points`` (72, 2) from the vehicle to each element's obstacle, NED north/east m
    (NaN rows: none), already checked (:func:`~.decode.decode_obstacle_distance`)."""
    c = _push(f, row, PRX)
    f[row, c], f[row, c + 1] = t, max_range
    for j in range(SECTORS):
        f[row, c + 2 + 2 * j] = points[j, 0]
        f[row, c + 3 + 2 * j] = points[j, 1]
    _stamp(f, row, t)
    return KEPT


@_jit("int64(float64[:, ::1], int64, float64, float64)")
def put_step(f, row, step, t):  # pragma: no cover - compiled
    """A SWARM_STEP: the newest step is kept; the same one again counts a repeat (the emulator repeats it
    while an acknowledgement is missing)."""
    if step > f[row, STEP]:
        f[row, STEP], f[row, STEP_T] = step, t
    elif step == f[row, STEP]:
        f[row, REPEATS] += 1.0
    return KEPT


# ---------------------------------------------------------------------------------------- queries


@_jit("boolean(float64[:, ::1], int64, float64, float64, float64[::1])")
def position_at(f, row, t, max_extrapolation, out):  # pragma: no cover - compiled
    """Position and velocity at vehicle time t µs into ``out`` (6,) (NED m, m/s): interpolated between the
    two samples around it, or extrapolated with the newest velocity up to ``max_extrapolation`` µs; False
    when not known."""
    n = int(f[row, LEN + POS])
    if n == 0:
        return False
    c = slot(f, row, POS, 0)
    last = f[row, c]
    if t >= last:
        dt = t - last
        if dt > max_extrapolation:
            return False
        h = dt * 1e-6
        for k in range(3):
            out[k] = f[row, c + 1 + k] + h * f[row, c + 4 + k]
            out[3 + k] = f[row, c + 4 + k]
        return True
    for back in range(n - 1):
        b = slot(f, row, POS, back)
        a = slot(f, row, POS, back + 1)
        ta, tb = f[row, a], f[row, b]
        if ta <= t <= tb:
            if t == tb:
                for k in range(6):
                    out[k] = f[row, b + 1 + k]
                return True
            w = (t - ta) / (tb - ta)
            for k in range(6):
                out[k] = f[row, a + 1 + k] + w * (f[row, b + 1 + k] - f[row, a + 1 + k])
            return True
    return False


@_jit("int64(float64[:, ::1], int64, float64, float64, float64[:, ::1])")
def ranges_at(f, row, t, period, out):  # pragma: no cover - compiled
    """Per peer, the newest valid range taken in (t - period, t]: rows (peer, range m, t µs, std m) of ``out``
    (at least (PEERS * rounds, 4)); returns how many."""
    lo = t - period
    k = 0
    for back in range(int(f[row, LEN + RNG])):
        c = slot(f, row, RNG, back)
        ts = f[row, c]
        if ts <= lo:
            break
        if ts > t or f[row, c + 2] == 0.0:
            continue
        for j in range(int(f[row, c + 3])):
            r = f[row, c + 4 + PEERS + j]
            peer = f[row, c + 4 + j]
            if r != r:
                continue
            seen = False
            for q in range(k):
                if out[q, 0] == peer:
                    seen = True
                    break
            if not seen and k < out.shape[0]:
                out[k, 0], out[k, 1], out[k, 2], out[k, 3] = peer, r, ts, f[row, c + 1]
                k += 1
    return k


@_jit("int64(float64[:, ::1], int64, int64, float64, float64, boolean)")
def newest_at(f, row, ring, t, period, valid_only):  # pragma: no cover - compiled
    """The first column of the newest detection (ring DET, ``valid_only``: flagged valid) or proximity
    reading (ring PRX) taken in (t - period, t], or -1."""
    lo = t - period
    for back in range(int(f[row, LEN + ring])):
        c = slot(f, row, ring, back)
        ts = f[row, c]
        if ts <= lo:
            return -1
        if ts <= t and (not valid_only or f[row, c + 5] != 0.0):
            return c
    return -1


@_jit()
def sample_into(f, rows, epochs, period, peers, active, proximity, delta, ranges, target, valid, prox, state,
                missing):  # pragma: no cover - compiled
    """:func:`sample` into arrays the caller made, of the shapes it returns (overwritten whole): handing new
    arrays back to Python costs about a microsecond each, a lockstep flight samples every step."""
    n, d = peers.shape
    nan = np.nan
    delta[:] = nan
    ranges[:] = nan
    target[:] = nan
    valid[:] = False
    prox[:] = nan
    state[:] = nan
    missing[:] = 0
    a = np.empty(6)
    b = np.empty(6)
    got = np.empty((PEERS * LENGTHS[RNG], 4))
    for i in range(n):
        if not active[i]:
            continue
        r, t = rows[i], float(epochs[i])
        has_a = position_at(f, r, t, 250_000.0, a)
        has_b = position_at(f, r, t - period, 250_000.0, b)
        if has_a and has_b:
            delta[i, 0] = a[0] - b[0]
            delta[i, 1] = a[1] - b[1]
        else:
            missing[0] += 1
        if has_a:
            state[i] = a
        k = ranges_at(f, r, t, period, got)
        for j in range(d):
            if peers[i, j] < 0:
                continue
            found = False
            for q in range(k):
                if got[q, 0] == peers[i, j]:
                    ranges[i, j] = got[q, 1]
                    found = True
                    break
            if not found:
                missing[1] += 1
        c = newest_at(f, r, DET, t, period, True)
        if c >= 0:
            target[i, 0] = -f[r, c + 1]
            target[i, 1] = -f[r, c + 2]
            valid[i] = True
        if proximity:
            c = newest_at(f, r, PRX, t, period, False)
            if c >= 0:
                for j in range(SECTORS):
                    prox[i, j, 0] = f[r, c + 2 + 2 * j]
                    prox[i, j, 1] = f[r, c + 3 + 2 * j]


@_jit()
def sample(f, rows, epochs, period, peers, active, proximity):  # pragma: no cover - compiled
    """Every vehicle's measurements at its epoch, in one pass: ``rows`` (n,) history rows, ``epochs`` (n,)
    vehicle µs, ``period`` µs, ``peers`` (n, d) the sysid of each measured neighbour (-1: none), ``active``
    (n,) bool (inactive ones get NaN), ``proximity``: fill ``prox``.

    Returns delta (n, 2) the odometry over the last period, NED m; ranges (n, d) m; target (n, 2) the vehicle
    minus the target (minus the camera's vector), m; valid (n,); prox (n, 72, 2) (or (0, 72, 2)); state (n, 6)
    position and velocity at the epoch, NED (NaN: unknown); missing (2,) the deltas and ranges not there.
    """
    out = sample_buffers(peers.shape[0], peers.shape[1], proximity)
    delta, ranges, target, valid, prox, state, missing = out
    sample_into(f, rows, epochs, period, peers, active, proximity, delta, ranges, target, valid, prox, state,
                missing)
    return delta, ranges, target, valid, prox, state, missing


@_jit()
def sample_buffers(n, d, proximity):  # pragma: no cover - compiled
    """New arrays for :func:`sample_into`: (delta, ranges, target, valid, prox, state, missing)."""
    return (np.empty((n, 2)), np.empty((n, d)), np.empty((n, 2)), np.zeros(n, np.bool_),
            np.empty((n if proximity else 0, SECTORS, 2)), np.empty((n, 6)), np.zeros(2, np.int64))


def newest_times(f: NDArray[np.float64], rows: NDArray[np.int64], ring: int) -> NDArray[np.float64]:
    """(n,) vehicle µs of the newest sample of ``ring`` in each of ``rows`` (-inf: none yet)."""
    count = f[rows, CNT + ring].astype(np.int64)
    col = BASES[ring] + ((count - 1) % LENGTHS[ring]) * WIDTHS[ring]
    return np.where(f[rows, LEN + ring] > 0, f[rows, col], -np.inf)


def taken(f: NDArray[np.float64], rows: NDArray[np.int64], ring: int) -> NDArray[np.float64]:
    """(n,) samples ever put in ``ring`` of each of ``rows``."""
    return f[rows, CNT + ring].copy()


# ---------------------------------------------------------------------------------------- Python side


class History:
    """The histories of ``n`` vehicles (one row each); see the module's docstring."""

    def __init__(self, n: int) -> None:
        self.f = np.zeros((n, WIDTH))
        """(n, WIDTH): the rows (zeros until written: the pages are mapped on first touch)."""
        self.f[:, STEP] = -1.0
        self.f[:, NEWEST] = -1.0


def shared(telemetry: Any) -> tuple[NDArray[np.float64], list[int]] | None:
    """(history array, rows) when every telemetry of ``telemetry`` (VehicleTelemetry objects) keeps its
    samples in the same :class:`History`, else None."""
    tels = list(telemetry)
    if not tels or len({id(t.history) for t in tels}) != 1:
        return None
    return tels[0].history.f, [t.row for t in tels]


class Ring:
    """One ring of one row as a read-only sequence of samples, oldest first (what a deque gave before)."""

    __slots__ = ("_f", "_row", "_ring", "_make")

    def __init__(self, f: NDArray[np.float64], row: int, ring: int) -> None:
        self._f, self._row, self._ring = f, row, ring
        self._make = (position_sample, range_set, target_sample, proximity_sample)[ring]

    def __len__(self) -> int:
        return int(self._f[self._row, LEN + self._ring])

    @property
    def taken(self) -> int:
        """Samples ever put into the ring (a new one changes it, even when the ring is full)."""
        return int(self._f[self._row, CNT + self._ring])

    def __bool__(self) -> bool:
        return bool(self._f[self._row, LEN + self._ring] > 0)

    def __getitem__(self, i: int) -> Any:
        n = len(self)
        if not -n <= i < n:
            raise IndexError("history index out of range")
        back = -1 - i if i < 0 else n - 1 - i
        return self._make(self._f[self._row], int(slot(self._f, self._row, self._ring, back)))

    def __iter__(self) -> Any:
        return (self[i] for i in range(len(self)))

    def __reversed__(self) -> Any:
        return (self[-1 - i] for i in range(len(self)))

    def clear(self) -> None:
        self._f[self._row, LEN + self._ring] = 0.0


def position_sample(r: NDArray[np.float64], c: int) -> dec.PositionSample:
    t, x, y, z, vx, vy, vz = r[c : c + 7].tolist()
    return dec.PositionSample(int(t), (x, y, z), (vx, vy, vz))


def range_set(r: NDArray[np.float64], c: int) -> dec.RangeSet:
    t, std, valid, count = r[c : c + 4].tolist()
    k = int(count)
    peers = tuple(int(p) for p in r[c + 4 : c + 4 + k].tolist())
    return dec.RangeSet(int(t), peers, tuple(r[c + 4 + PEERS : c + 4 + PEERS + k].tolist()), std, valid != 0.0)


def target_sample(r: NDArray[np.float64], c: int) -> dec.TargetSample:
    t, x, y, z, std, valid = r[c : c + 6].tolist()
    return dec.TargetSample(int(t), (x, y, z), std, valid != 0.0)


def proximity_sample(r: NDArray[np.float64], c: int) -> dec.ProximitySample:
    points = r[c + 2 : c + 2 + 2 * SECTORS].reshape(SECTORS, 2).copy()  # the ring's slot is reused
    points.flags.writeable = False
    return dec.ProximitySample(int(r[c]), points, float(r[c + 1]))


def warm_up() -> None:
    """Compile :func:`sample` and :func:`sample_into` (the functions without a fixed signature) before a flight
    needs them."""
    h = History(1)
    for proximity in (True, False):
        args = (h.f, np.zeros(1, np.int64), np.zeros(1, np.int64), 100_000.0, np.zeros((1, 1), np.int64),
                np.ones(1, np.bool_), proximity)
        sample(*args)
        sample_into(*args, *sample_buffers(1, 1, proximity))

