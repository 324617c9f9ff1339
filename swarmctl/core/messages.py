"""What a vehicle tells its neighbours each step, and what an agent holds of what it heard.

The content is what the paper's remarks list (section III-B, IV): z_j0 (that is q_j0 and delta_j),
x_bar_j0, v_hat_j,k-1 and theta_j, with a sequence number and the step k as time stamp, plus the
relayed phase table that the ``complete`` phase graph needs (docs/algorithm.md).

A message is one packed float64 row (F = 17 + 2 N columns): delivering a whole swarm's messages to
every neighbour slot is then a single gather, and the row is also what goes on the wire. Integers
(ids, sequence numbers, steps) are exact in float64 up to 2^53. The named properties below are views.

Shapes: (B, F) for a batch of outgoing messages (one per sending vehicle), (B, D, F) in an inbox
(agent, neighbour slot).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

SENDER, SEQ, STAMP = 0, 1, 2
DELTA = slice(3, 5)
Q = slice(5, 7)
Q_VALID = 7
X_BAR = slice(8, 14)
V_HAT_PREV = slice(14, 16)
THETA = 16
HEADER = 17
"""Columns before the phase table."""


def width(n_total: int) -> int:
    """F: columns of a packed message for a swarm of ``n_total`` vehicles."""
    return HEADER + 2 * n_total


class AgentMessage:
    """Packed messages with leading shape S: ``data`` is (*S, F).

    Properties (all views, shapes (*S, ...)):
    ``sender`` vehicle index; ``seq`` sequence number; ``stamp`` step k (-1: never received);
    ``delta`` delta_j,k (2) m, NaN during an odometry dropout; ``q`` q_j0,k = p_j - p_0 (2) m, NaN
    when not seen; ``q_valid``; ``x_bar`` x_bar_j0,k (6) [p_bar_j0, v_bar_0^j, v_bar_j];
    ``v_hat_prev`` v_hat_j,k-1 (2) m/s; ``theta`` theta_j,k rad; ``phase_theta`` (N) relayed phases
    rad; ``phase_stamp`` (N) step at which each was current (-1 unknown).
    """

    __slots__ = ("data", "n_total")

    def __init__(self, data: FloatArray, n_total: int) -> None:
        self.data = data
        self.n_total = n_total

    @classmethod
    def pack(
        cls,
        *,
        sender: FloatArray,
        seq: FloatArray,
        stamp: FloatArray,
        delta: FloatArray,
        q: FloatArray,
        q_valid: BoolArray,
        x_bar: FloatArray,
        v_hat_prev: FloatArray,
        theta: FloatArray,
        phase_theta: FloatArray,
        phase_stamp: FloatArray,
    ) -> AgentMessage:
        """Pack a batch (B,) of messages."""
        n = phase_theta.shape[-1]
        d = np.empty((sender.shape[0], width(n)))
        d[:, SENDER], d[:, SEQ], d[:, STAMP] = sender, seq, stamp
        d[:, DELTA], d[:, Q], d[:, Q_VALID] = delta, q, q_valid
        d[:, X_BAR], d[:, V_HAT_PREV], d[:, THETA] = x_bar, v_hat_prev, theta
        d[:, HEADER : HEADER + n], d[:, HEADER + n :] = phase_theta, phase_stamp
        return cls(d, n)

    @property
    def sender(self) -> FloatArray:
        return self.data[..., SENDER]

    @property
    def seq(self) -> FloatArray:
        return self.data[..., SEQ]

    @property
    def stamp(self) -> FloatArray:
        return self.data[..., STAMP]

    @property
    def delta(self) -> FloatArray:
        return self.data[..., DELTA]

    @property
    def q(self) -> FloatArray:
        return self.data[..., Q]

    @property
    def q_valid(self) -> BoolArray:
        return self.data[..., Q_VALID] > 0.5

    @property
    def x_bar(self) -> FloatArray:
        return self.data[..., X_BAR]

    @property
    def v_hat_prev(self) -> FloatArray:
        return self.data[..., V_HAT_PREV]

    @property
    def theta(self) -> FloatArray:
        return self.data[..., THETA]

    @property
    def phase_theta(self) -> FloatArray:
        return self.data[..., HEADER : HEADER + self.n_total]

    @property
    def phase_stamp(self) -> FloatArray:
        return self.data[..., HEADER + self.n_total :]

    def take(self, index: NDArray[np.int64]) -> AgentMessage:
        """Messages of senders ``index`` (any shape S): data becomes (*S, F)."""
        return AgentMessage(self.data[index], self.n_total)

    def where(self, mask: BoolArray, other: AgentMessage) -> AgentMessage:
        """Row-wise ``mask ? self : other``; mask has the leading shape."""
        return AgentMessage(np.where(mask[..., None], self.data, other.data), self.n_total)


def empty_messages(shape: tuple[int, ...], n_total: int) -> AgentMessage:
    """Placeholder messages of leading shape ``shape``: NaN fields, stamp and phase stamps -1."""
    d = np.full((*shape, width(n_total)), np.nan)
    d[..., STAMP] = -1.0
    d[..., Q_VALID] = 0.0
    d[..., HEADER + n_total :] = -1.0
    return AgentMessage(d, n_total)


Inbox = AgentMessage
"""An agent's latest message from each neighbour slot: an :class:`AgentMessage` of shape (B, D, F)."""


PLAUSIBLE_LIMIT = 1e6
"""No estimate in a message is this large (m, m/s, rad): a larger or non-finite one is corrupt."""


def plausible(msg: AgentMessage) -> BoolArray:
    """(B,) messages of a batch whose content can be true: finite, bounded estimates (x_bar, v_hat,
    theta), a finite q where it claims to be valid, finite relayed phases where they are stamped, and
    a non-negative sequence number and stamp. Missing deltas (NaN) are legitimate."""
    d = msg.data
    n = msg.n_total
    est, seen = d[:, X_BAR.start : THETA + 1], d[:, Q_VALID] > 0.5
    phases = np.where(d[:, HEADER + n :] >= 0, d[:, HEADER : HEADER + n], 0.0)
    # The whole batch first, with one reduction per group (a NaN makes max NaN, and NaN < limit is
    # False): this runs every step of every run, and a batch is nearly always all plausible.
    if (np.abs(est).max() < PLAUSIBLE_LIMIT and np.abs(phases).max() < PLAUSIBLE_LIMIT
            and d[:, SEQ : STAMP + 1].min() >= 0 and (not seen.any() or np.abs(d[seen, Q]).max() < PLAUSIBLE_LIMIT)):
        return np.ones(d.shape[0], dtype=bool)
    ok = np.abs(est).max(axis=1) < PLAUSIBLE_LIMIT
    ok &= ~seen | (np.abs(d[:, Q]).max(axis=1) < PLAUSIBLE_LIMIT)
    ok &= np.abs(phases).max(axis=1) < PLAUSIBLE_LIMIT
    ok &= d[:, SEQ : STAMP + 1].min(axis=1) >= 0
    return ok
