"""The swarm network between agents: agent-state rows cross UDP bit for bit, in chunks, signed."""

from __future__ import annotations

import select
import time

import numpy as np
import pytest

from swarmctl.core import messages as mm
from swarmctl.link.mesh import PHASES_PER_MESSAGE, Mesh, PeerTable, chunks_at, phase_chunks, state_specs
from swarmctl.link.signing import SigningConfig
from swarmctl.runtime.companion import StartBarrier
from tests.conftest import free_port_block


def _row(n: int, rng: np.random.Generator, step: int = 7) -> np.ndarray:
    row = mm.empty_messages((), n).data.copy()
    row[mm.SENDER], row[mm.SEQ], row[mm.STAMP] = 1, 41, step
    row[mm.DELTA] = rng.normal(size=2)
    row[mm.Q], row[mm.Q_VALID] = rng.normal(size=2), 1.0
    row[mm.X_BAR], row[mm.V_HAT_PREV], row[mm.THETA] = rng.normal(size=6), rng.normal(size=2), 2.5
    row[mm.HEADER : mm.HEADER + n] = rng.uniform(0, 6, n)
    stamps = rng.integers(-1, step + 1, n).astype(float)
    row[mm.HEADER + n :] = stamps
    row[mm.HEADER : mm.HEADER + n][stamps < 0] = np.nan  # unknown phases are NaN, as the core keeps them
    return row


def _receive(mesh: Mesh, want: int, timeout_s: float = 2.0) -> list:
    got: list = []
    deadline = time.monotonic() + timeout_s
    while len(got) < want and time.monotonic() < deadline:
        select.select([mesh.fileno()], [], [], 0.05)
        got += mesh.drain()
    return got


@pytest.mark.parametrize("n", [4, 40])
def test_a_row_crosses_the_mesh_bit_for_bit(n: int, rng: np.random.Generator) -> None:
    base = free_port_block(2)
    key = SigningConfig(bytes(range(32)), require=True)
    a = Mesh(("127.0.0.1", base), sysid=2, peers={1: 0}, destinations=[("127.0.0.1", base + 1)], signing=key)
    b = Mesh(("127.0.0.1", base + 1), sysid=1, peers={2: 1}, destinations=[("127.0.0.1", base)], signing=key)
    try:
        row = _row(n, rng)
        specs = state_specs(row, n, chunks_at(7, n, None))
        assert len(specs) == 1 + phase_chunks(n) == 1 + -(-n // PHASES_PER_MESSAGE)
        a.send(specs)
        got = _receive(b, len(specs))
        assert [j for j, _ in got] == [1] * len(specs)
        table = PeerTable(n, [1])
        for j, frame in got:
            table.take(j, frame)
        assert table.complete(1, 7, range(phase_chunks(n)))
        np.testing.assert_array_equal(table.rows[1], row)  # NaN in the same places, every bit the same
        assert b.rejected == 0
    finally:
        a.close()
        b.close()


def test_unsigned_or_foreign_packets_are_dropped(rng: np.random.Generator) -> None:
    base = free_port_block(3)
    key = SigningConfig(bytes(range(32)), require=True)
    good = Mesh(("127.0.0.1", base + 2), sysid=1, peers={2: 1, 3: 2}, destinations=[], signing=key)
    plain = Mesh(("127.0.0.1", base), sysid=2, peers={}, destinations=[("127.0.0.1", base + 2)])
    stranger = Mesh(("127.0.0.1", base + 1), sysid=9, peers={}, destinations=[("127.0.0.1", base + 2)], signing=key)
    try:
        plain.send(state_specs(_row(4, rng), 4, [0]))
        stranger.send(state_specs(_row(4, rng), 4, [0]))
        time.sleep(0.2)
        assert good.drain() == []
        assert good.rejected == 2 and good.foreign == 2  # unsigned from a peer; signed but not the mission's
    finally:
        for m in (good, plain, stranger):
            m.close()


def test_staggered_chunks_merge_by_their_own_stamps(rng: np.random.Generator) -> None:
    n = 40  # three chunks; one per step in turn
    assert [list(chunks_at(k, n, 1)) for k in range(4)] == [[0], [1], [2], [0]]
    assert [list(chunks_at(k, n, 1, sender=1)) for k in range(3)] == [[1], [2], [0]]  # staggered by sender
    base = free_port_block(2)
    a = Mesh(("127.0.0.1", base), sysid=2, peers={}, destinations=[("127.0.0.1", base + 1)])
    b = Mesh(("127.0.0.1", base + 1), sysid=1, peers={2: 1}, destinations=[])
    table = PeerTable(n, [1])
    try:
        rows = [_row(n, rng, step=k) for k in range(3)]
        for k, row in enumerate(rows):
            a.send(state_specs(row, n, chunks_at(k, n, 1)))
            for j, frame in _receive(b, 2):
                table.take(j, frame)
            assert table.complete(1, k, chunks_at(k, n, 1))
        held = table.rows[1]
        np.testing.assert_array_equal(held[: mm.HEADER], rows[2][: mm.HEADER])
        for c, row in enumerate(rows):  # chunk c came at step c; each entry is the newest any chunk brought
            lo, hi = c * PHASES_PER_MESSAGE, min(n, (c + 1) * PHASES_PER_MESSAGE)
            np.testing.assert_array_equal(held[mm.HEADER + n + lo : mm.HEADER + n + hi], row[mm.HEADER + n + lo :
                                                                                             mm.HEADER + n + hi])
    finally:
        a.close()
        b.close()


def test_the_start_barrier_releases_every_agent_at_one_time() -> None:
    """Three agents on a line (1 - 2 - 3): agent 1 hears of agent 3 only through agent 2."""
    n, base = 3, free_port_block(3)
    addr = [("127.0.0.1", base + i) for i in range(n)]
    links = {0: [1], 1: [0, 2], 2: [1]}
    meshes = [Mesh(addr[i], sysid=i + 1, peers={j + 1: j for j in links[i]}, destinations=[addr[j] for j in links[i]])
              for i in range(n)]
    t = [0.0]

    class Wall:
        def now(self) -> float:
            return time.monotonic()

        def wall(self) -> float:
            return time.time()

    barriers: list[StartBarrier] = []
    for i, mesh in enumerate(meshes):
        def pump(mesh: Mesh = mesh, i: int = i) -> None:
            for j, frame in mesh.drain():
                barriers[i].take(j, frame)
        barriers.append(StartBarrier(mesh, i, n, now=lambda: t[0], lead_s=0.5, timeout_s=5.0, clock=Wall(), pump=pump))
    try:
        gens = {i: barriers[i].wait("arm") for i in (0, 1)}  # agent 3 comes late
        passed: dict[int, float] = {}
        for tick in range(40):
            t[0] = tick * 0.1
            if tick == 5:
                gens[2] = barriers[2].wait("arm")
            for i, gen in list(gens.items()):
                try:
                    next(gen)
                except StopIteration:
                    passed[i] = t[0]
                    del gens[i]
            time.sleep(0.01)  # loopback delivery between ticks, as one lockstep step
        assert sorted(passed) == [0, 1, 2]
        assert len(set(passed.values())) == 1 and passed[0] >= 0.5 + 0.5  # after agent 3, at the shared time
    finally:
        for mesh in meshes:
            mesh.close()
