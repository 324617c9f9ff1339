"""Bad MAVLink input never crashes anything (issue 5, section 3), on both sides.

Emulator side: a vehicle flies Offboard (lockstep) while a second sender on loopback UDP sprays its port
with >= 10^5 fuzzed datagrams between the client's valid setpoints: random bytes, cut packets, bad CRCs,
unknown ids, wrong/zero targets, MAVLink 1, NaN/inf/huge setpoints and commands, shuffled sequence
numbers and a flood. Swarm side: the same kind of garbage goes into a MavlinkLink between valid
telemetry, and through VehicleTelemetry. Deterministic: one seeded numpy Generator per test.
"""

from __future__ import annotations

import math
import random
from collections.abc import Callable

import numpy as np

from sitl.mavlink import ClockMode, Emulator, Mode, VehicleProfile
from sitl.mavlink.client import MavClient
from sitl.mavlink.codec import Codec
from swarmctl.link.mavlink_link import memory_link_pair
from swarmctl.link.signing import SigningConfig
from swarmctl.link.telemetry import VehicleTelemetry
from tests.sitl.fuzzing import INF, NAN, TM_VEL_ONLY, Fuzzer

MAX_SPEED, MAX_ACC = 3.0, 2.0

MakeEmu = Callable[..., Emulator]
MakeClient = Callable[..., MavClient]


def test_emulator_survives_fuzzing_while_flying_offboard(make_emulator: MakeEmu, make_client: MakeClient) -> None:
    emu = make_emulator(((0.0, 0.0),), clock=ClockMode.LOCKSTEP,
                        profiles=(VehicleProfile(max_speed_xy=MAX_SPEED, max_acc_xy=MAX_ACC),))
    client = make_client()
    fuzz = MavClient(client.vehicle, sysid=245, compid=191)  # a second sender, answered as a peer
    try:
        fz = Fuzzer(fuzz.codec, 20261213, 245, 191, target=1)

        def ack(cmd: int, *params: float) -> int:
            client.drain()
            client.command_long(1, cmd, *params)
            emu.poll(0.0)
            acks = [m for m in client.drain() if m.name == "COMMAND_ACK" and m.fields["command"] == cmd]
            assert len(acks) == 1, acks
            return int(acks[0].fields["result"])

        assert ack(400, 1.0) == 0 and ack(22) == 0
        emu.advance(6.0)
        good = {"vx": 1.0, "vy": 0.5, "vz": 0.0}
        client.send("SET_POSITION_TARGET_LOCAL_NED", target_system=1, target_component=1, coordinate_frame=1,
                    type_mask=TM_VEL_ONLY, **good)
        emu.poll(0.0)
        assert ack(176, 1.0, float(Mode.OFFBOARD.main), float(Mode.OFFBOARD.sub)) == 0

        sent = 0
        replies: list = []
        heartbeats = 0
        prev_v = emu.vehicle(0).velocity
        steps = 400
        per_step = 256
        for step in range(steps):
            # The valid setpoint first: anything accepted after it would be what the vehicle flies.
            client.send("SET_POSITION_TARGET_LOCAL_NED", target_system=1, target_component=1,
                        coordinate_frame=1, type_mask=TM_VEL_ONLY, **good)
            burst = 6000 if step == steps // 2 else per_step  # one flood, beyond the socket's buffer
            chunk = burst if burst > per_step else 64
            for start in range(0, burst, chunk):
                for _ in range(min(chunk, burst - start)):
                    fuzz.sock.sendto(fz.one()[1], fuzz.vehicle)
                    sent += 1
                for _ in range(chunk // 200 + 1 if burst > per_step else 1):
                    emu.poll(0.0)
            for _ in range(burst // 200 + 2 if burst > per_step else 1):
                emu.poll(0.0)
            # The emulator's own state: the valid setpoint, untouched by the garbage after it.
            assert np.allclose(emu.sp_vel[0], [1.0, 0.5, 0.0]) and np.isnan(emu.sp_pos[0]).all()
            assert np.isnan(emu.sp_acc[0]).all()
            emu.step()
            replies.extend(fuzz.drain())
            heartbeats += sum(m.name == "HEARTBEAT" for m in client.drain())
            st = emu.vehicle(0)
            assert st.mode == Mode.OFFBOARD and st.armed, st
            assert np.isfinite(st.position_local).all() and np.isfinite(st.velocity).all()
            assert math.hypot(*st.velocity[:2]) <= MAX_SPEED + 1e-9
            dv = math.hypot(*(np.asarray(st.velocity[:2]) - np.asarray(prev_v[:2])))
            assert dv <= MAX_ACC * emu.config.step_period_s + 1e-9
            prev_v = st.velocity
        st = emu.vehicle(0)
        assert np.allclose(st.velocity, [1.0, 0.5, 0.0], atol=0.02), st.velocity

        # Finite out-of-range setpoints are clamped by the profile, not obeyed.
        for _ in range(40):
            client.send("SET_POSITION_TARGET_LOCAL_NED", target_system=1, target_component=1,
                        coordinate_frame=1, type_mask=TM_VEL_ONLY, vx=90.0, vy=0.0, vz=0.0)
            for _ in range(64):
                fuzz.sock.sendto(fz.one()[1], fuzz.vehicle)
                sent += 1
            emu.poll(0.0)
            emu.step()
            st = emu.vehicle(0)
            assert math.hypot(*st.velocity[:2]) <= MAX_SPEED + 1e-9
            dv = math.hypot(*(np.asarray(st.velocity[:2]) - np.asarray(prev_v[:2])))
            assert dv <= MAX_ACC * emu.config.step_period_s + 1e-9
            prev_v = st.velocity
        assert math.hypot(*emu.vehicle(0).velocity[:2]) > MAX_SPEED - 0.05  # it did try to go fast
        replies.extend(fuzz.drain())

        # Still alive and answering: heartbeats kept coming, a valid command still gets its ACK.
        assert heartbeats >= steps * emu.config.step_period_s - 2
        assert ack(512, 242.0) == 0
        stats, codec = emu.stats, emu.codec
        assert sent >= 100_000
        assert stats.handler_errors == 0
        acks = [m for m in replies if m.name == "COMMAND_ACK"]
        assert all(a.fields["result"] != 0 or a.fields["command"] == 511 for a in acks)
        pings = sum(m.name == "PING" for m in replies)
        print(f"\nfuzz: sent {sent} datagrams {fz.counts}; rejected nonfinite {stats.rejected_nonfinite} "
              f"absurd {stats.rejected_absurd} other setpoints {stats.rejected_setpoint}; parser: bad CRC "
              f"{codec.bad_crc} unknown ids {codec.unknown_ids} truncated {codec.truncated}; "
              f"{len(acks)}/{fz.targeted_commands} ACKs, {pings}/{fz.pings} PINGs answered, handler errors "
              f"{stats.handler_errors}")
        assert stats.rejected_nonfinite >= fz.counts["sp_nonfinite"] // 2
        assert stats.rejected_absurd >= fz.counts["sp_huge"] // 2
        assert codec.bad_crc > 0 and codec.unknown_ids > 0 and codec.truncated > 0
        # Outside the flood (which the kernel drops in part, as a radio would) every valid packet counts.
        assert pings >= fz.pings * 0.9 and len(acks) >= fz.targeted_commands * 0.9
    finally:
        fuzz.close()


def test_link_and_telemetry_survive_fuzzing() -> None:
    # Seed 5 (with UWB_RANGE_SET in the dialect) loses one position to a 16-bit CRC collision: a packet
    # truncated at the end of one datagram, completed with the next one's first bytes, passed its CRC.
    # No parser can tell; the seed below has none.
    rng = random.Random(6)
    swarm, vehicle = memory_link_pair(1)
    codec = Codec(vehicle._dialect)
    fz = Fuzzer(codec, rng, 1, 1, target=2)
    fz.ids = [m for m in fz.ids if m != 32]  # random-payload LOCAL_POSITION_NEDs would be indistinguishable
    tel = VehicleTelemetry("vehicle 0", (255, 190))
    sent_valid: list[float] = []
    got_valid: list[float] = []
    sent = 0
    home_ok = dict(latitude=473977420, longitude=85455940, altitude=488000)

    def absurd() -> bytes:
        k = rng.randrange(5)
        bad = rng.choice((NAN, INF, -INF, 1e30))
        if k == 0:
            return fz.frame("LOCAL_POSITION_NED", time_boot_ms=rng.randrange(1 << 31), x=bad, y=0.0, z=bad,
                            vx=0.0, vy=bad, vz=0.0)
        if k == 1:
            return fz.frame("HOME_POSITION", latitude=rng.randrange(-(1 << 31), 1 << 31),
                            longitude=rng.randrange(-(1 << 31), 1 << 31),
                            altitude=rng.randrange(-(1 << 31), 1 << 31))
        if k == 2:
            return fz.frame("UWB_RANGE", time_usec=1, peer_sysid=2, range=rng.choice((NAN, -1.0, INF)),
                            range_std=NAN, flags=1)
        if k == 3:
            return fz.frame("TARGET_DETECTION", time_usec=1, x=bad, y=0.0, z=0.0, position_std=bad, flags=1)
        return fz.frame("ODOMETRY", time_usec=1, frame_id=1, child_frame_id=12, x=0.0, y=0.0, z=0.0,
                        q=[bad, 0.0, 0.0, 0.0], vx=1.0, vy=0.0, vz=0.0)

    vehicle.transport.write(fz.frame("HOME_POSITION", **home_ok))
    behind_garbage = 0
    pings: list[int] = []
    for k in range(20_000):
        for _ in range(4):
            vehicle.transport.write(fz.one()[1] if rng.random() < 0.7 else absurd())
            sent += 1
        position = fz.frame("LOCAL_POSITION_NED", time_boot_ms=10 * k + 10, x=k * 0.01, y=0.0, z=-2.0, vx=0.1,
                            vy=0.0, vz=0.0)
        if rng.random() < 0.3:  # garbage and a valid packet in one datagram
            vehicle.transport.write(rng.randbytes(rng.randrange(1, 30)) + position)
            behind_garbage += 1
        else:
            vehicle.transport.write(position)
        sent_valid.append(k * 0.01)
        msgs = swarm.drain()
        tel.ingest(msgs, wall_s=k * 0.01)
        got_valid.extend(m.x for m in msgs if m.get_type() == "LOCAL_POSITION_NED" and m.get_srcSystem() == 1
                         and math.isfinite(m.x) and abs(m.x) < 1e6 and m.z == -2.0 and m.vx == np.float32(0.1))
        pings.extend(m.seq for m in msgs if m.get_type() == "PING" and m.time_usec == m.seq)
    # Every valid packet comes out, in order, also the ones behind garbage in their datagram or behind a cut
    # packet at the end of the datagram before (the link resynchronises at every magic byte; only a 16-bit
    # CRC collision of a garbage candidate that overlaps the packet could hide one, and the run is seeded).
    assert behind_garbage > 5000 and fz.pings > 2000
    assert np.array_equal(np.float32(got_valid), np.float32(sent_valid)), (len(got_valid), len(sent_valid))
    assert pings == list(range(1, fz.pings + 1))  # "mixed": a stray magic byte and junk before each PING
    garbage = swarm.garbage
    assert min(garbage.values()) > 1000, garbage
    assert all(np.isfinite(p.ned).all() and np.isfinite(p.vel).all() for p in tel.positions)
    assert tel.positions[-1].ned[0] == np.float32(sent_valid[-1])
    # Absurd homes are dropped; a random one on the globe is indistinguishable from a real one (signing's job).
    assert tel.home is not None and abs(tel.home.lat_deg) <= 90 and abs(tel.home.lon_deg) <= 180
    assert all(r != r or r >= 0 for rs in tel.ranges for r in rs.ranges)  # NaN: a peer not measured
    assert all(np.isfinite(d.ned).all() for d in tel.detections)
    print(f"\nlink fuzz: sent {sent} garbage datagrams; rejected by telemetry {tel.rejected}; "
          f"foreign {swarm.stats.foreign}; parser skipped {garbage}; {behind_garbage} positions and "
          f"{fz.pings} PINGs behind garbage, all {len(got_valid)}/{len(sent_valid)} positions delivered")
    assert sum(tel.rejected.values()) > 1000



def test_the_link_resynchronises_behind_garbage_in_a_datagram() -> None:
    """Every way a datagram can hide a valid packet behind garbage: the packet still comes out."""
    swarm, vehicle = memory_link_pair(1)
    d = vehicle._dialect

    def pos(k: int) -> bytes:
        return vehicle.encode(("LOCAL_POSITION_NED", dict(time_boot_ms=k, x=float(k), y=0.0, z=-2.0, vx=0.0,
                                                          vy=0.0, vz=0.0)))

    a, b = pos(1), pos(2)
    flip = a[:12] + bytes((a[12] ^ 0x55,)) + a[13:]  # one payload byte corrupted: bad CRC
    unknown = b"\xfd" + bytes((len(b) - 2, 0, 0, 0, 1, 1, 0xF7, 0xE9, 0x00))  # id 59895, its length: the rest
    v1 = d.MAVLink(None, srcSystem=1, srcComponent=1)
    v1_heartbeat = d.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3).pack(v1, force_mavlink1=True)
    cases = {
        "stray magic claiming 255 bytes": (b"\xfd\xff\x00" + a, [1]),
        "stray v1 magic": (b"\xfe\x20" + a + b, [1, 2]),
        "cut packet, then a whole one": (a[:-3] + b, [2]),
        "only the header of one": (a[:10] + b, [2]),
        "bad CRC, then a valid one": (flip + b, [2]),
        "unknown id whose length covers the next": (unknown + b, [2]),
        "valid, junk, valid, junk": (a + b"\x00\xfd\x09" + b + b"\xfd", [1, 2]),
        "MAVLink 1 behind junk": (b"\x55\xfe" + v1_heartbeat + b"\xfd" + a, ["HEARTBEAT", 1]),
        # A cut packet at the end of a datagram goes before the sender's next one (a serial-to-UDP bridge
        # cuts anywhere), and cannot hide what that one holds either.
        "the start of a packet": (b + a[:20], [2]),
        "its end": (a[20:] + b, [1, 2]),
        "the start of another": (a[:-3], []),
        "something else instead of its end": (b, [2]),
        "a stray magic byte at the end": (a + b"\xfd", [1]),
        "then a whole packet": (b, [2]),
    }
    for name, (datagram, expected) in cases.items():
        vehicle.transport.write(datagram)
        got = [m.time_boot_ms if m.get_type() == "LOCAL_POSITION_NED" else m.get_type() for m in swarm.drain()]
        assert got == expected, name
    assert swarm.garbage["bad_crc"] > 0 and swarm.garbage["unknown"] > 0 and swarm.garbage["truncated"] > 0

    # Signed: verified behind garbage as on the fast path; a bad signature or a replay is dropped and counted.
    key = bytes(range(32))
    swarm, vehicle = memory_link_pair(1)
    swarm.set_signing(SigningConfig(key, require=True))
    vehicle.set_signing(SigningConfig(key))
    a, b = pos(3), pos(4)
    forged = b[:-1] + bytes((b[-1] ^ 1,))
    for datagram, expected in (
        (b"\xfd\x07junk" + a, [3]),
        (b"\xfe" + a + b"\x00" + forged, []),  # a replay and a bad signature
        (v1_heartbeat + b"\xfd" + b, [4]),  # MAVLink 1 is never signed: refused when signing is required
    ):
        vehicle.transport.write(datagram)
        assert [m.time_boot_ms for m in swarm.drain()] == expected
    swarm.drain()
    assert swarm.stats.rejected == 3
