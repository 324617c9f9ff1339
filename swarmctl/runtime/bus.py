"""The in-process message bus between the agents of one ground process, with the mission's comms
model: each neighbour message is dropped with probability ``drop`` and arrives ``latency_steps``
steps late. An agent keeps the last message it heard from each neighbour."""

from __future__ import annotations

from collections import deque

import numpy as np
from numpy.typing import NDArray

from ..core.messages import AgentMessage, Inbox, empty_messages


class Bus:
    """Delivers a batch of outgoing messages (one per vehicle, index = vehicle) to neighbour slots.

    Parameters
    ----------
    nbr, used : (n, D)
        Neighbour index and slot-in-use table of the receivers.
    n_total : int
        Swarm size (phase table width).
    drop : float
        Per-message loss probability.
    latency_steps : int
        Delivery delay in steps.
    rng : numpy.random.Generator
    """

    def __init__(self, nbr: NDArray[np.int64], used: NDArray[np.bool_], n_total: int, *, drop: float,
                 latency_steps: int, rng: np.random.Generator) -> None:
        self._nbr, self._used = nbr, used
        self._drop, self._latency, self._rng = drop, latency_steps, rng
        self._history: deque[AgentMessage] = deque(maxlen=latency_steps + 1)
        self._perfect = drop == 0 and latency_steps == 0
        self._all_used = bool(used.all())
        self._slots = int(used.sum())
        self.inbox: Inbox = empty_messages(nbr.shape, n_total)
        self.sent = 0
        self.delivered = 0

    @property
    def drop(self) -> float:
        """Per-message loss probability (a fault may change it during the run)."""
        return self._drop

    @drop.setter
    def drop(self, value: float) -> None:
        self._drop = value
        self._perfect = value == 0 and self._latency == 0

    def exchange(self, outbox: AgentMessage, alive: NDArray[np.bool_] | None = None) -> Inbox:
        """Send this step's messages; return every receiver's inbox (n, D). ``alive`` (n,): vehicles
        that can talk (a lost one neither sends nor hears; None: all)."""
        cut = None if alive is None or alive.all() else ~(alive[:, None] & alive[self._nbr])
        if self._perfect and cut is None:
            self.sent += self._slots
            self.delivered += self._slots
            arriving = outbox.take(self._nbr)
            self.inbox = arriving if self._all_used else arriving.where(self._used, self.inbox)
            return self.inbox
        self._history.append(outbox)
        lost = self._rng.random(self._nbr.shape) < self._drop if self._drop > 0 else None
        if cut is not None:
            lost = cut if lost is None else lost | cut
        self.sent += int(self._used.sum())
        if len(self._history) <= self._latency:
            return self.inbox
        arriving = self._history[0].take(self._nbr)
        deliver = self._used if lost is None else self._used & ~lost
        self.delivered += int(deliver.sum())
        self.inbox = arriving if deliver.all() else arriving.where(deliver, self.inbox)
        return self.inbox
