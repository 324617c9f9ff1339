"""A real flight under fuzzing (issue 5): missions/track.yaml over MAVLink in lockstep (``run_fly`` and its
built-in emulator child) while a foreign sender on loopback sprays >= 10^5 fuzzed datagrams at both sides
during the formation, and the flight still meets the error bounds of the clean run
(tests/runtime/test_fly.py::test_lockstep_track_meets_the_headless_bounds).

The sender (system id 200, one ephemeral loopback port) runs inside the flight loop, from the progress
callback, once per formation step: the same datagrams at the same steps on every run. Each step it sends
64 datagrams (8 to every vehicle's emulator port and to every swarmctl link port, which it reads from
the links: the emulator's port is the one each udpin link learnt); at four steps a flood of 2000 goes to
one vehicle, at four others 1000 to one swarmctl port. The kernel may drop part of a flood (as a radio
would), never the flight's own traffic: after a vehicle flood the sender waits until a PING to that
vehicle comes back (the emulator has read past the flood), and it floods a swarmctl port only once that
step's SWARM_STEP reached it too (the emulator sends it to swarmctl first, so the step's data is in). The
packets with a random source never use the system id of a vehicle or of swarmctl: a packet that claims
to be a vehicle is for MAVLink signing to refuse (tests/sitl/test_signing.py).

The child's Stats (rejected setpoints, parser counters) come from a test hook: a ``sitecustomize`` on the
child's PYTHONPATH that dumps them when the emulator closes.
"""

from __future__ import annotations

import json
import os
import select
import socket
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from sitl.mavlink.codec import Codec, Inbound
from swarmctl import mavlink as swarm_mavlink
from swarmctl.link.base import GROUND_SYSID
from swarmctl.link.mavlink_link import MavlinkLink
from swarmctl.runtime import fly
from swarmctl.runtime.fly import FlyStatus, run_fly
from tests.conftest import mission
from tests.sitl.fuzzing import GARBAGE, KINDS, Fuzzer

T = 0.1
N = 4
PER_STEP = 64
"""Fuzzed datagrams per formation step (8 to each of the 8 ports)."""
VEHICLE_FLOODS = {200: 0, 500: 1, 800: 2, 1100: 3}
"""Formation step -> vehicle whose emulator port gets a flood."""
SWARM_FLOODS = {350: 0, 650: 1, 950: 2, 1250: 3}
"""Formation step -> vehicle whose swarmctl link port gets a flood."""
VEHICLE_FLOOD, SWARM_FLOOD = 2000, 1000
FOREIGN = (200, 191)
BARRIER_TIMEOUT_S = 10.0
PING_BASE = 1 << 40
"""time_usec of the sender's own PINGs (the fuzz's PINGs count from 1)."""

STATS_HOOK = '''"""Test hook of tests/sitl/test_fuzz_flight.py: the emulator writes its Stats when it closes."""
import dataclasses
import json
import os

_path = os.environ.get("SWARMCTL_TEST_EMULATOR_STATS")
if _path:
    from sitl.mavlink import emulator as _emulator

    _close = _emulator.Emulator.close

    def _close_and_report(self):
        _close(self)
        out = dataclasses.asdict(self.stats)
        codec = self.codec
        out.update(bad_crc=codec.bad_crc, unknown_ids=codec.unknown_ids, truncated=codec.truncated)
        with open(_path, "w") as f:
            json.dump(out, f)

    _emulator.Emulator.close = _close_and_report
'''


class Campaign:
    """The foreign sender: the flight's progress callback, fuzzing both sides at every formation step."""

    def __init__(self, links: dict[int, MavlinkLink], seed: int) -> None:
        self.links = links
        self.codec = Codec(swarm_mavlink.load())
        participants = {*range(1, N + 1), GROUND_SYSID}
        sysids = [s for s in range(256) if s not in participants]
        # Destinations 0..3: the emulator's vehicle ports; 4..7: swarmctl's link ports (same vehicle order).
        self.fuzzers = [Fuzzer(self.codec, seed + d, *FOREIGN, target=d % N + 1, sysids=sysids) for d in range(2 * N)]
        self.dest: list[tuple[str, int]] = []
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.sock.bind(("127.0.0.1", 0))
        self.sent = 0
        """Datagrams handed to the kernel (sendto returned)."""
        self.valid = np.zeros((2, 2 * N), dtype=np.int64)
        """Datagrams holding a valid packet, [regular, flood] x destination."""
        self.kinds: list[dict[str, int]] = [{}, {}]
        """Kinds sent to the emulator ports, [regular, flood]."""
        self.steps = 0
        self.busy_s = 0.0
        """Wall time inside the callback (generating, sending, waiting at barriers)."""
        self.barrier_s = 0.0
        self.make_s = 0.0
        """Of busy_s: generating datagrams."""
        self.send_s = 0.0
        """Of busy_s: in sendto (loopback delivers into the receiver's buffer and wakes it up)."""
        self._pings = 0

    def close(self) -> None:
        self.sock.close()

    def __call__(self, status: FlyStatus) -> None:
        k = status.step
        if status.phase != "formation" or k < 0 or k >= status.steps - 1:
            return  # the last step's datagrams would land after the formation
        start = time.perf_counter()
        if not self.dest:
            self._find_ports()
        for j in range(PER_STEP):
            self._send(j % (2 * N), flood=False)
        if k in VEHICLE_FLOODS:
            v = VEHICLE_FLOODS[k]
            for _ in range(VEHICLE_FLOOD):
                self._send(v, flood=True)
            self._ping_barrier(v)
        if k in SWARM_FLOODS:
            v = SWARM_FLOODS[k]
            self._step_barrier(v, round(status.flight_s * 1e6))
            for _ in range(SWARM_FLOOD):
                self._send(N + v, flood=True)
        # The emulator sends the sender telemetry as to any peer: dropped unread, so that the socket never
        # fills up and what a barrier waits for finds room.
        while True:
            try:
                self.sock.recv(65535, socket.MSG_DONTWAIT)
            except BlockingIOError:
                break
        self.steps += 1
        self.busy_s += time.perf_counter() - start

    def _find_ports(self) -> None:
        assert sorted(self.links) == list(range(N)), self.links
        emulator = [self.links[i].transport.remote for i in range(N)]  # type: ignore[attr-defined]
        swarm = [self.links[i].transport.sock.getsockname() for i in range(N)]  # type: ignore[attr-defined]
        assert all(a is not None and a[0] == "127.0.0.1" for a in emulator + swarm), (emulator, swarm)
        assert len({*emulator, *swarm}) == 2 * N
        self.dest = [*emulator, *swarm]

    def _send(self, d: int, flood: bool) -> None:
        t0 = time.perf_counter()
        kind, data = self.fuzzers[d].one()
        t1 = time.perf_counter()
        self.sock.sendto(data, self.dest[d])
        self.send_s += time.perf_counter() - t1
        self.make_s += t1 - t0
        self.sent += 1
        if kind not in GARBAGE:
            self.valid[int(flood), d] += 1
        if d < N:
            counts = self.kinds[int(flood)]
            counts[kind] = counts.get(kind, 0) + 1

    def _replies(self, timeout_s: float) -> list[Inbound]:
        """Whatever the emulator sent the sender (telemetry: it is a peer, replies), waiting up to ``timeout_s``."""
        out: list[Inbound] = []
        if select.select([self.sock], [], [], timeout_s)[0]:
            while True:
                try:
                    data = self.sock.recv(65535, socket.MSG_DONTWAIT)
                except BlockingIOError:
                    break
                out.extend(self.codec.parse(data))
        return out

    def _wait(self, what: str, resend: Callable[[], None] | None, done: Callable[[Inbound], bool]) -> None:
        start = time.perf_counter()
        next_send = start
        while True:
            now = time.perf_counter()
            if now - start > BARRIER_TIMEOUT_S:
                raise AssertionError(f"fuzz: no {what} within {BARRIER_TIMEOUT_S} s")
            if resend is not None and now >= next_send:
                resend()  # again and again: the first may meet a full socket buffer
                next_send = now + 0.05
            if any(done(m) for m in self._replies(0.01)):
                break
        self.barrier_s += time.perf_counter() - start

    def _ping_barrier(self, v: int) -> None:
        """Until vehicle v answers a PING sent after the flood: it has read everything before it."""
        self._pings += 1
        stamp = PING_BASE + self._pings
        ping = self.fuzzers[v].frame("PING", time_usec=stamp, seq=self._pings, target_system=0, target_component=0)

        def send() -> None:
            self.sock.sendto(ping, self.dest[v])

        self._wait(f"PING answer from vehicle {v + 1}", send,
                   lambda m: m.name == "PING" and m.sysid == v + 1 and m.fields["time_usec"] == stamp)

    def _step_barrier(self, v: int, t_us: int) -> None:
        """Until the next SWARM_STEP of vehicle v reached the sender (so swarmctl has the step's data)."""
        self._wait(
            f"SWARM_STEP after {t_us} us from vehicle {v + 1}",
            None,
            lambda m: m.name == "SWARM_STEP" and m.sysid == v + 1 and m.fields["time_usec"] > t_us,
        )


def _recording_links(links: dict[int, MavlinkLink], drain_s: list[float]) -> Callable[..., Any]:
    """fly's ``open_child_link`` that keeps the links in ``links`` and adds the wall time of their
    ``drain`` calls (parsing and filtering what arrived) to ``drain_s[0]``."""
    real = fly.open_child_link

    def open_child_link(run_dir: Path | None, wall_clock: Callable[[], float]) -> Callable[[int, str, int], Any]:
        make = real(run_dir, wall_clock)

        def recording(index: int, url: str, sysid: int) -> MavlinkLink:
            link = links[index] = make(index, url, sysid)  # a retried port block replaces the closed ones
            drain = link.drain

            def timed_drain() -> list[Any]:
                start = time.perf_counter()
                out = drain()
                drain_s[0] += time.perf_counter() - start
                return out

            link.drain = timed_drain  # type: ignore[method-assign]
            return link

        return recording

    return open_child_link


def test_a_flight_under_fuzzing_still_meets_its_bounds(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    hook = tmp_path / "hook"
    hook.mkdir()
    (hook / "sitecustomize.py").write_text(STATS_HOOK)
    stats_path = tmp_path / "emulator_stats.json"
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, [str(hook), os.environ.get("PYTHONPATH")])))
    monkeypatch.setenv("SWARMCTL_TEST_EMULATOR_STATS", str(stats_path))
    links: dict[int, MavlinkLink] = {}
    drain_s = [0.0]
    monkeypatch.setattr(fly, "open_child_link", _recording_links(links, drain_s))
    campaign = Campaign(links, seed=20261213)
    start = time.perf_counter()
    try:
        # No process noise: the check below needs every displacement to be the commanded one exactly.
        r = run_fly(mission("track", world={"process_noise": 0.0}), None, progress=campaign)
    finally:
        campaign.close()
    wall = time.perf_counter() - start
    m = r.metrics
    flight = m["flight"]
    stats = json.loads(stats_path.read_text())
    regular, flood = campaign.valid
    print(f"\nfuzzed flight: {wall:.1f} s wall ({campaign.busy_s:.1f} s in the sender: {campaign.make_s:.1f} s "
          f"generating, {campaign.send_s:.1f} s in sendto, {campaign.barrier_s:.2f} s at barriers); "
          f"{campaign.sent} datagrams in {campaign.steps} formation steps, to the emulator "
          f"{campaign.kinds[0]} + floods {campaign.kinds[1]}; emulator {stats}; swarm side: foreign "
          f"{m['mavlink']['foreign_dropped']} of {regular[N:].sum()} + {flood[N:].sum()} valid, parser skipped "
          f"{[links[i].garbage for i in range(N)]}, {drain_s[0]:.2f} s in the links' drain (the whole flight); "
          f"cpu {m['cpu']}; errors "
          f"{ {k: round(e['tail_mean'], 4) for k, e in (m['errors'] or {}).items() if isinstance(e, dict)} }")

    # The flight: complete, every measurement there and lined up with the truth, the clean run's bounds.
    assert r.error is None and flight["completed"], flight
    assert m["ground_truth"] and flight["formation_steps"] == 1500 and m["duration_s"] == 150
    assert flight["missing_measurements"] == {"delta": 0, "range": 0}, flight
    assert flight["target_clock_offset_steps"] == [0] and flight["visibility_mismatches"] == 0
    e = m["errors"]
    msg = json.dumps(e)
    assert e["tracking"]["tail_mean"] < 0.1, msg
    assert e["formation"]["tail_mean"] < 0.35, msg
    assert e["relative_localization"]["tail_mean"] < 0.4, msg
    assert e["target_position"]["tail_mean"] < 0.25, msg
    assert m["tail_min_separation_m"] > 4.0
    assert m["phase_spread_error_rad"] < 1e-3
    assert e["tracking"]["settle_s"] is not None and e["tracking"]["settle_s"] < 90
    trouble = ("error", "failsafe", "vehicle_lost", "rejoin_start", "emergency_stop")
    bad = [ev for ev in r.events if ev["event"] in trouble]
    assert not bad, bad

    # Nothing but swarmctl's own setpoints moved a vehicle, and every one of them arrived: over each step
    # the truth moved exactly T v + 0.55 T^2 u (the emulator's ten 10 ms semi-implicit Euler ticks) for the
    # acceleration u the agents commanded; a fuzzed setpoint obeyed, or a lost one, would break it.
    p, v, u = r.arrays["p"], r.arrays["v"], r.arrays["accel"]
    assert np.abs(p[1:] - p[:-1] - (T * v[:-1] + 0.55 * T * T * u[:-1])).max() < 1e-6
    profile = mission("track").profile
    assert np.hypot(v[..., 0], v[..., 1]).max() <= profile.max_speed
    dv = np.diff(v, axis=0) / T
    assert np.hypot(dv[..., 0], dv[..., 1]).max() <= profile.max_accel * (1 + 1e-9)  # clamped at it (float32)

    # The sender: >= 10^5 datagrams during the formation, of every kind.
    assert campaign.steps == 1499 and campaign.sent >= 100_000
    kinds = campaign.kinds[0]
    assert set(kinds) == set(KINDS), kinds

    # The emulator refused every bad setpoint for its vehicles (each outside the floods at least; the
    # NaN/inf commands add to rejected_nonfinite), parsed around the garbage, and no handler failed.
    assert stats["handler_errors"] == 0, stats
    bad_setpoints = kinds["sp_nonfinite"] + kinds["sp_huge"] + kinds["sp_v1_nonfinite"]
    assert stats["rejected_nonfinite"] + stats["rejected_absurd"] + stats["rejected_setpoint"] >= bad_setpoints
    assert stats["rejected_nonfinite"] >= kinds["sp_nonfinite"] + kinds["sp_v1_nonfinite"]
    assert stats["rejected_absurd"] >= 0.9 * kinds["sp_huge"]  # a few have a NaN yaw as well
    assert min(stats["bad_crc"], stats["unknown_ids"], stats["truncated"]) > 1000, stats

    # swarmctl's links: every valid foreign packet outside the floods was parsed (behind garbage too) and
    # dropped as foreign; the kernel may have dropped part of the floods before. Garbage holds a packet with
    # a matching 16-bit CRC now and then (a cut packet's start and the next datagram, ~1 in 65536).
    foreign = m["mavlink"]["foreign_dropped"]
    assert regular[N:].sum() <= foreign <= regular[N:].sum() + flood[N:].sum() + 5
    for i in range(N):
        assert min(links[i].garbage.values()) > 100, links[i].garbage
