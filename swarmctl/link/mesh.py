"""The swarm network between companion-side agents: agent-state messages over UDP, in the swarmctl dialect.

Each agent (``swarmctl agent``) owns one UDP socket bound to its own mesh address. At every control step
it sends its :class:`~swarmctl.core.messages.AgentMessage` row to every agent that listens to it (its
graph neighbours and the agents that hold it as a bypass edge) as MAVLink 2 packets:

* ``AGENT_STATE``: the header of the row (z_j0, x_bar_j0, v_hat_j,k-1, theta_j, step, sequence number),
  115 bytes of payload;
* ``AGENT_PHASES``: the relayed phase table in chunks of :data:`PHASES_PER_MESSAGE` entries (a 255-byte
  payload holds 16 doubles and 16 stamps), ``ceil(N / 16)`` of them for N vehicles; ``chunks_per_step``
  bounds how many go out per step (staggered; docs/large-swarms.md);
* ``AGENT_READY``: the start barrier (see :mod:`swarmctl.runtime.companion`).

Values are doubles, so an agent fed the same data computes bit for bit what the same agent computes in a
ground process. The sender is the packet's system id: the agent speaks for its vehicle with the vehicle's
system id and the onboard-computer component id; packets from system ids the mission does not name are
dropped and counted. With the mission's key every packet is signed and checked (MAVLink 2 signing, as on
the vehicle links).
"""

from __future__ import annotations

import math
import socket
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .. import mavlink as swarm_mavlink
from ..core import messages as mm
from ..errors import LinkError
from .base import MessageSpec
from .frames import FrameCodec
from .signing import Signer, SigningConfig, Verifier
from .transport import UDP_BUFFER, datagrams, send_datagram

PHASES_PER_MESSAGE = 16
"""Phase-table entries per AGENT_PHASES (16 doubles + 16 int32 + 7 bytes = 199 of 255 payload bytes)."""
MESH_COMPID = 191
"""MAV_COMP_ID_ONBOARD_COMPUTER: the agent runs next to the autopilot (component 1)."""
Address = tuple[str, int]


def phase_chunks(n_total: int) -> int:
    """AGENT_PHASES messages of a whole table of ``n_total`` entries."""
    return max(1, math.ceil(n_total / PHASES_PER_MESSAGE))


def chunks_at(step: int, n_total: int, per_step: int | None, sender: int = 0) -> range | list[int]:
    """The chunk numbers ``sender`` (vehicle index) sends at ``step``: all of them, or ``per_step`` in turn,
    staggered by sender so that a receiver's neighbours send different chunks (the relayed phases then age
    by about diameter + chunks steps instead of diameter x chunks; docs/large-swarms.md)."""
    total = phase_chunks(n_total)
    if per_step is None or per_step >= total:
        return range(total)
    return [(step * per_step + c + sender) % total for c in range(per_step)]


def state_specs(row: NDArray[np.float64], n_total: int, chunks: Sequence[int]) -> list[MessageSpec]:
    """AGENT_STATE and the AGENT_PHASES ``chunks`` of one packed message row (F,)."""
    stamp = int(row[mm.STAMP])
    out: list[MessageSpec] = [(
        "AGENT_STATE",
        {
            "step": stamp, "seq": int(row[mm.SEQ]), "n_total": n_total,
            "delta": row[mm.DELTA].tolist(), "q": row[mm.Q].tolist(), "x_bar": row[mm.X_BAR].tolist(),
            "v_hat_prev": row[mm.V_HAT_PREV].tolist(), "theta": float(row[mm.THETA]),
            "flags": 1 if row[mm.Q_VALID] > 0.5 else 0,
        },
    )]
    theta = row[mm.HEADER : mm.HEADER + n_total]
    stamps = row[mm.HEADER + n_total :]
    for c in chunks:
        first = c * PHASES_PER_MESSAGE
        count = min(PHASES_PER_MESSAGE, n_total - first)
        pad = PHASES_PER_MESSAGE - count
        out.append((
            "AGENT_PHASES",
            {
                "step": stamp, "first": first, "count": count,
                "theta": theta[first : first + count].tolist() + [math.nan] * pad,
                "stamp": [int(s) for s in stamps[first : first + count]] + [-1] * pad,
            },
        ))
    return out


class PeerTable:
    """What one agent has heard of each sender: the latest header and the phase table merged from chunks.

    Parameters
    ----------
    n_total
        Swarm size N.
    senders
        Vehicle indices (from 0) whose messages this agent takes.
    """

    def __init__(self, n_total: int, senders: Sequence[int]) -> None:
        self.n_total = n_total
        self.rows: dict[int, NDArray[np.float64]] = {}
        """Per sender: the packed row of its latest AGENT_STATE, with its phase table as merged so far."""
        self.chunk_step: dict[int, dict[int, int]] = {j: {} for j in senders}
        """Per sender: the step of the latest AGENT_PHASES of each chunk."""
        self.heard: dict[int, int] = {}
        """Per sender: the newest step of any of its messages."""
        self._width = mm.width(n_total)

    def _row(self, j: int) -> NDArray[np.float64]:
        row = self.rows.get(j)
        if row is None:
            row = mm.empty_messages((), self.n_total).data.copy()
            row[mm.SENDER] = j
            self.rows[j] = row
        return row

    def take(self, j: int, msg: Any) -> None:
        """One AGENT_STATE or AGENT_PHASES frame of sender ``j``."""
        kind = msg.get_type()
        step = int(msg.step)
        if step < self.heard.get(j, -1) - 1000:
            return  # from a long-gone flight (a restarted sender starts its steps again: accepted)
        row = self._row(j)
        if kind == "AGENT_STATE":
            if step < row[mm.STAMP]:
                return  # older than what is held: out of order
            row[mm.SEQ], row[mm.STAMP] = msg.seq, step
            row[mm.DELTA], row[mm.Q] = msg.delta, msg.q
            row[mm.Q_VALID] = 1.0 if msg.flags & 1 else 0.0
            row[mm.X_BAR], row[mm.V_HAT_PREV], row[mm.THETA] = msg.x_bar, msg.v_hat_prev, msg.theta
        elif kind == "AGENT_PHASES":
            first, count, n = int(msg.first), int(msg.count), self.n_total
            if first % PHASES_PER_MESSAGE or count < 1 or first + count > n:
                return
            chunk = first // PHASES_PER_MESSAGE
            seen = self.chunk_step.setdefault(j, {})
            if step < seen.get(chunk, -1):
                return
            seen[chunk] = step
            theta = np.asarray(msg.theta[:count], dtype=float)
            stamp = np.asarray(msg.stamp[:count], dtype=float)
            # Entries carry their own stamps: a newer one wins, whichever chunk or step brought it.
            have = row[mm.HEADER + n + first : mm.HEADER + n + first + count]
            newer = stamp > have
            row[mm.HEADER + first : mm.HEADER + first + count][newer] = theta[newer]
            have[newer] = stamp[newer]
        else:
            return
        self.heard[j] = max(self.heard.get(j, -1), step)

    def complete(self, j: int, step: int, chunks: Sequence[int]) -> bool:
        """Sender ``j``'s message of ``step`` is in: its AGENT_STATE and the chunks it sends at that step."""
        row = self.rows.get(j)
        if row is None or row[mm.STAMP] < step:
            return False
        seen = self.chunk_step.get(j, {})
        return all(seen.get(c, -1) >= step for c in chunks)


class Mesh:
    """One agent's end of the swarm network.

    Parameters
    ----------
    bind
        (host, port) this agent listens on (loopback unless the mission says otherwise).
    sysid
        The agent's vehicle's system id (its packets' source).
    peers
        System id -> vehicle index (from 0) of every vehicle whose agent may speak to this one.
    destinations
        Where this agent's messages go: the mesh addresses of the agents that listen to it.
    signing
        Sign what goes out and check what comes in (None: unsigned, signed packets accepted unchecked).
    wall_clock
        Unix time, s, for the signatures' timestamps.
    """

    def __init__(self, bind: Address, sysid: int, peers: Mapping[int, int], destinations: Sequence[Address],
                 signing: SigningConfig | None = None, wall_clock: Any = None) -> None:
        import time

        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, UDP_BUFFER)
            self.sock.bind(bind)
        except OSError as exc:
            self.sock.close()
            why = exc.strerror or exc
            raise LinkError(f"mesh {bind[0]}:{bind[1]}: cannot open the agent's UDP socket: {why}") from None
        self.sock.setblocking(False)
        self.address = bind
        self.peers = dict(peers)
        self.destinations = list(destinations)
        clock = wall_clock or time.time
        self._codec = FrameCodec(swarm_mavlink.load(), sysid, MESH_COMPID)
        if signing is not None:
            self._codec.signer = Signer(signing.key, signing.link_id, clock)
            self._codec.verifier = Verifier(signing.key, clock)
            self._codec.require_signed = signing.require
        self.packets_in = 0
        self.packets_out = 0
        self.bytes_out = 0
        self.foreign = 0
        """Packets from system ids that are not the mission's agents (or not agent messages)."""
        self.garbage = 0
        """Datagrams that held no whole, valid packet."""

    @property
    def rejected(self) -> int:
        """Packets dropped by signing: unsigned (when required), badly signed or replayed."""
        return sum(self._codec.rejected)

    def fileno(self) -> int:
        return self.sock.fileno()

    def send(self, specs: Sequence[MessageSpec]) -> None:
        """Encode ``specs`` once and send them to every destination (whole packets, packed in datagrams)."""
        packets = [self._codec.encode(*spec) for spec in specs]
        if not packets:
            return
        self.packets_out += len(packets) * len(self.destinations)
        for data in datagrams(packets):
            for addr in self.destinations:
                self.bytes_out += len(data)
                try:
                    send_datagram(self.sock, data, addr)
                except OSError:
                    pass  # a neighbour's host unreachable: a lost message, as on a radio

    def drain(self) -> list[tuple[int, Any]]:
        """(vehicle index, frame) of every agent message that arrived since the last call; never blocks."""
        out: list[tuple[int, Any]] = []
        while True:
            try:
                data = self.sock.recv(65536)
            except (BlockingIOError, InterruptedError):
                return out
            except OSError:
                return out  # ICMP port unreachable reported on the socket: a neighbour is gone
            frames = self._codec.split(data)
            if frames is None:
                frames, _ = self._codec.scan(data)
                if not frames:
                    self.garbage += 1
                    continue
            for frame in frames:
                j = self.peers.get(frame.get_srcSystem())
                if j is None or frame.get_type() not in ("AGENT_STATE", "AGENT_PHASES", "AGENT_READY"):
                    self.foreign += 1
                    continue
                self.packets_in += 1
                out.append((j, frame))

    def close(self) -> None:
        self.sock.close()
