"""The in-process message bus between the agents of one ground process, with the mission's comms
model: each neighbour message is dropped with probability ``drop`` and arrives ``latency_steps``
steps late. An agent keeps the last message it heard from each neighbour."""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..core.messages import X_BAR, AgentMessage, Inbox, empty_messages, plausible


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
    check : callable
        The plausibility test of a batch of messages (:func:`swarmctl.core.messages.plausible`, or its
        compiled twin).
    """

    def __init__(self, nbr: NDArray[np.int64], used: NDArray[np.bool_], n_total: int, *, drop: float,
                 latency_steps: int, rng: np.random.Generator,
                 check: Callable[[AgentMessage], NDArray[np.bool_]] = plausible, max_latency_steps: int = 0) -> None:
        self._nbr, self._used = nbr, used
        self._drop, self._latency, self._rng = drop, latency_steps, rng
        self._check = check
        # Room for the largest latency the run may switch to (message_latency faults).
        self._max_latency = max(latency_steps, max_latency_steps)
        self._history: deque[AgentMessage] = deque(maxlen=self._max_latency + 1)
        self._perfect = drop == 0 and latency_steps == 0
        self._all_used = bool(used.all())
        self._slots = int(used.sum())
        self.inbox: Inbox = empty_messages(nbr.shape, n_total)
        self.sent = 0
        self.delivered = 0
        self.rejected_implausible = 0
        """Deliveries refused: the message's content cannot be true (corrupt, or a faulty sender)."""
        self.rejected_stale = 0
        """Deliveries refused: not newer than the message the slot holds (a replay, or out of order)."""

    @property
    def drop(self) -> float:
        """Per-message loss probability (a fault may change it during the run)."""
        return self._drop

    @drop.setter
    def drop(self, value: float) -> None:
        self._drop = value
        self._perfect = value == 0 and self._latency == 0

    @property
    def latency(self) -> int:
        """Steps every message is late (a fault may change it, up to ``max_latency_steps``)."""
        return self._latency

    @latency.setter
    def latency(self, value: int) -> None:
        if value > self._max_latency:
            raise ValueError(f"latency {value} above the bus's maximum {self._max_latency}")
        self._latency = value
        self._perfect = self._drop == 0 and value == 0

    def exchange(self, outbox: AgentMessage, alive: NDArray[np.bool_] | None = None) -> Inbox:
        """Send this step's messages; return every receiver's inbox (n, D). ``alive`` (n,): vehicles
        that can talk (a lost one neither sends nor hears; None: all).

        The receiver side checks what arrives: a message whose content cannot be true
        (:func:`swarmctl.core.messages.plausible`) or that is not newer than the one the slot holds
        (a replay, or an old message late) is dropped and counted (``rejected_implausible``,
        ``rejected_stale``); the slot keeps what it had.
        """
        cut = None if alive is None or alive.all() else ~(alive[:, None] & alive[self._nbr])
        ok_sender = self._check(outbox)
        if self._perfect and cut is None and ok_sender.all():
            arriving = outbox.take(self._nbr)
            fresh = arriving.stamp > self.inbox.stamp
            if fresh.all():
                self.sent += self._slots
                self.delivered += self._slots
                self.inbox = arriving if self._all_used else arriving.where(self._used, self.inbox)
                return self.inbox
        self._history.append(outbox)
        lost = self._rng.random(self._nbr.shape) < self._drop if self._drop > 0 else None
        if cut is not None:
            lost = cut if lost is None else lost | cut
        self.sent += int(self._used.sum())
        if len(self._history) <= self._latency:
            return self.inbox
        late = self._history[-1 - self._latency]
        arriving = late.take(self._nbr)
        deliver = self._used if lost is None else self._used & ~lost
        bad = ~(ok_sender if late is outbox else self._check(late))[self._nbr]
        if (deliver & bad).any():
            self.rejected_implausible += int((deliver & bad).sum())
            deliver = deliver & ~bad
        stale = deliver & (arriving.stamp <= self.inbox.stamp)
        if stale.any():
            self.rejected_stale += int(stale.sum())
            deliver = deliver & ~stale
        self.delivered += int(deliver.sum())
        self.inbox = arriving if deliver.all() else arriving.where(deliver, self.inbox)
        return self.inbox


class MessageFaults:
    """The mission's ``message_corruption`` and ``message_replay`` faults, applied to a step's outgoing
    messages before the bus carries them (the receivers' checks must catch them)."""

    def __init__(self, faults: tuple[Any, ...], n: int, rng: np.random.Generator) -> None:
        self.faults = [f for f in faults if f.kind in ("message_corruption", "message_replay")]
        self.n, self._rng = n, rng
        age = max((f.age for f in self.faults if f.kind == "message_replay"), default=0)
        self._past: deque[AgentMessage] = deque(maxlen=age + 1)
        self.corrupted = 0
        self.replayed = 0

    def __bool__(self) -> bool:
        return bool(self.faults)

    def apply(self, outbox: AgentMessage, t: float) -> AgentMessage:
        """The messages as they will travel at mission time ``t`` s."""
        self._past.append(outbox)
        draw = self._rng.random((len(self.faults), self.n, 2))  # one draw per fault per step: reproducible
        data = None
        for f, u in zip(self.faults, draw, strict=True):
            if not f.active(t):
                continue
            hit = u[:, 0] < f.probability
            if f.vehicles is not None:
                who = np.zeros(self.n, dtype=bool)
                who[np.array(f.vehicles) - 1] = True
                hit &= who
            if f.kind == "message_replay":
                if len(self._past) <= f.age:
                    continue
                old = self._past[-1 - f.age]
                hit &= old.stamp >= 0
                if hit.any():
                    data = outbox.data.copy() if data is None else data
                    data[hit] = old.data[hit]
                    self.replayed += int(hit.sum())
            elif hit.any():
                data = outbox.data.copy() if data is None else data
                bad = np.where(u[hit, 1] < 0.5, np.nan, 1e12)  # not a number, or far out of range
                data[hit, X_BAR] = bad[:, None]
                self.corrupted += int(hit.sum())
        return outbox if data is None else AgentMessage(data, outbox.n_total)
