"""Bad MAVLink input never crashes anything (issue 5, section 3), on both sides.

Emulator side: a vehicle flies Offboard (lockstep) while a second sender on loopback UDP sprays its port
with >= 10^5 fuzzed datagrams between the client's valid setpoints: random bytes, cut packets, bad CRCs,
unknown ids, wrong/zero targets, MAVLink 1, NaN/inf/huge setpoints and commands, shuffled sequence
numbers and a flood. Swarm side: the same kind of garbage goes into a MavlinkLink between valid
telemetry, and through VehicleTelemetry. Deterministic: one seeded numpy Generator per test.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from fastcrc import crc16

from sitl.mavlink import ClockMode, Emulator, Mode, VehicleProfile
from sitl.mavlink.client import MavClient
from sitl.mavlink.codec import Codec
from swarmctl.link.mavlink_link import memory_link_pair
from swarmctl.link.telemetry import VehicleTelemetry

NAN, INF = math.nan, math.inf
TM_VEL_ONLY = 3527
TM_ACC_ONLY = 3135
TM_POS_ONLY = 3576
TM_ALL_USED = 0
SP_FIELDS = ("x", "y", "z", "vx", "vy", "vz", "afx", "afy", "afz")
# Messages that legitimately act on a vehicle: the structured fuzz sends them with controlled contents
# only (random but CRC-valid payloads of these would be real commands).
ACTING = {11, 20, 21, 23, 75, 76, 84, 86, 82, 110, 59013}
MAX_SPEED, MAX_ACC = 3.0, 2.0


def raw_frame(codec: Codec, msgid: int, payload: bytes, seq: int, sysid: int, compid: int, v1: bool = False) -> bytes:
    """A packet with a correct CRC around any payload bytes (MAVLink 2 unless ``v1``)."""
    extra = bytes((codec.spec(msgid).crc_extra,))
    if v1:
        head = bytes((len(payload), seq & 0xFF, sysid, compid, msgid))
        return b"\xfe" + head + payload + crc16.mcrf4xx(head + payload + extra).to_bytes(2, "little")
    head = bytes((len(payload), 0, 0, seq & 0xFF, sysid, compid, msgid & 0xFF, (msgid >> 8) & 0xFF, msgid >> 16))
    return b"\xfd" + head + payload + crc16.mcrf4xx(head + payload + extra).to_bytes(2, "little")


class Fuzzer:
    """Garbage datagrams of every kind, from one seeded Generator."""

    def __init__(self, codec: Codec, rng: np.random.Generator, sysid: int, compid: int, target: int) -> None:
        self.codec, self.rng = codec, rng
        self.sysid, self.compid, self.target = sysid, compid, target
        self.ids = sorted(m for m in codec.dialect.mavlink_map if m not in ACTING)
        self.counts: dict[str, int] = {}
        self.targeted_commands = 0
        self.pings = 0

    def seq(self) -> int:
        return int(self.rng.integers(0, 256))  # out of order and repeated on purpose

    def frame(self, name: str, sysid: int | None = None, compid: int | None = None, **fields: object) -> bytes:
        return self.codec.frame_one(
            name, self.seq(), self.sysid if sysid is None else sysid, self.compid if compid is None else compid,
            **fields,
        )

    def bad_value(self) -> float:
        return float(self.rng.choice([NAN, INF, -INF]))

    def huge(self) -> float:
        return float(self.rng.choice([-1.0, 1.0]) * 10.0 ** self.rng.uniform(6, 38))

    def setpoint_fields(self) -> tuple[int, dict[str, float]]:
        mask = int(self.rng.choice([TM_VEL_ONLY, TM_ACC_ONLY, TM_POS_ONLY, TM_ALL_USED]))
        values = {k: float(v) for k, v in zip(SP_FIELDS, self.rng.normal(0.0, 1.0, 9), strict=True)}
        used = [k for k, bit in zip(SP_FIELDS, (1, 2, 4, 8, 16, 32, 64, 128, 256), strict=True) if not mask & bit]
        return mask, {"values": values, "used": used}  # type: ignore[dict-item]

    def one(self) -> tuple[str, bytes]:
        """One fuzzed datagram and its kind."""
        rng = self.rng
        kind = str(rng.choice(KINDS, p=WEIGHTS))
        self.counts[kind] = self.counts.get(kind, 0) + 1
        if kind == "random":
            n = int(rng.integers(1, 300))
            data = rng.bytes(n)
            if rng.random() < 0.5:  # start like a packet
                data = bytes((int(rng.choice([0xFD, 0xFE])),)) + data
            return kind, data
        if kind in ("truncated", "bad_crc", "unknown_id", "valid_random"):
            msgid = int(rng.choice(self.ids))
            size = self.codec.spec(msgid).length
            payload = rng.bytes(int(rng.integers(1, size + 1)))
            sysid = int(rng.integers(0, 256))
            if kind == "unknown_id":
                msgid = int(rng.integers(60000, 1 << 24))
                while self.codec.known(msgid):
                    msgid += 1
                pkt = b"\xfd" + bytes((len(payload), 0, 0, self.seq(), sysid, 1, msgid & 0xFF, (msgid >> 8) & 0xFF,
                                       msgid >> 16)) + payload + rng.bytes(2)
                return kind, pkt
            pkt = raw_frame(self.codec, msgid, payload, self.seq(), sysid, int(rng.integers(0, 256)))
            if kind == "truncated":
                return kind, pkt[: int(rng.integers(1, len(pkt)))]
            if kind == "bad_crc":
                k = int(rng.integers(1, len(pkt)))
                return kind, pkt[:k] + bytes((pkt[k] ^ int(rng.integers(1, 256)),)) + pkt[k + 1 :]
            return kind, pkt
        if kind in ("sp_nonfinite", "sp_huge", "sp_wrong_target", "sp_v1_nonfinite"):
            mask, d = self.setpoint_fields()
            values: dict[str, float] = d["values"]  # type: ignore[assignment]
            used: list[str] = d["used"]  # type: ignore[assignment]
            target, comp = self.target, int(rng.choice([0, 1]))
            if kind == "sp_wrong_target":
                if rng.random() < 0.5:
                    target = int(rng.integers(self.target + 1, 256))
                else:
                    comp = int(rng.integers(2, 256))
                values = {k: 2.0 for k in values}  # a real, finite setpoint: it must not be obeyed
            else:
                if rng.random() < 0.3:
                    target = 0  # broadcast: accepted by the filter, then refused on its values
                k = str(rng.choice(used))
                values[k] = self.huge() if kind == "sp_huge" else self.bad_value()
            fields = dict(target_system=target, target_component=comp, coordinate_frame=int(rng.choice([1, 8])),
                          type_mask=mask, **values)
            if rng.random() < 0.2:
                fields["yaw"] = self.bad_value() if kind != "sp_wrong_target" else 0.0
            if kind == "sp_v1_nonfinite":
                body = self.codec.payload("SET_POSITION_TARGET_LOCAL_NED", **fields).tobytes()
                return kind, raw_frame(self.codec, 84, body, self.seq(), self.sysid, self.compid, v1=True)
            return kind, self.frame("SET_POSITION_TARGET_LOCAL_NED", **fields)
        if kind == "attitude":
            q = [self.bad_value() if rng.random() < 0.5 else self.huge() for _ in range(4)]
            return kind, self.frame("SET_ATTITUDE_TARGET", target_system=int(rng.choice([0, self.target])),
                                    target_component=1, q=q, body_roll_rate=self.bad_value(), thrust=self.huge())
        if kind == "cmd_nonfinite":
            cmd = int(rng.choice([400, 176, 511, 512, 31999]))
            params = [self.bad_value() for _ in range(7)]
            target = int(rng.choice([0, self.target]))
            self.targeted_commands += 1
            return kind, self.frame("COMMAND_LONG", target_system=target, target_component=int(rng.choice([0, 1])),
                                    command=cmd, **{f"param{k + 1}": params[k] for k in range(7)})
        if kind == "cmd_huge_interval":
            self.targeted_commands += 1
            return kind, self.frame("COMMAND_LONG", target_system=self.target, target_component=1, command=511,
                                    param1=74.0, param2=self.huge())
        if kind == "cmd_wrong_target":
            # A forced disarm (and others) for somebody else: never obeyed, never ACKed.
            cmd = int(rng.choice([400, 176, 21, 22, 20]))
            return kind, self.frame("COMMAND_LONG", target_system=int(rng.integers(self.target + 1, 256)),
                                    target_component=1, command=cmd, param1=0.0, param2=21196.0)
        if kind == "v1_heartbeat":
            body = self.codec.payload("HEARTBEAT", type=6, autopilot=8, mavlink_version=3).tobytes()
            return kind, raw_frame(self.codec, 0, body, self.seq(), self.sysid, self.compid, v1=True)
        if kind == "mixed":
            # Garbage, then a valid PING request in the same datagram: the parser must resynchronise.
            self.pings += 1
            junk = b"\xfd" + rng.bytes(int(rng.integers(0, 40)))
            return kind, junk + self.frame("PING", time_usec=self.pings, seq=self.pings, target_system=0,
                                           target_component=0)
        raise AssertionError(kind)


KINDS = ["random", "truncated", "bad_crc", "unknown_id", "valid_random", "sp_nonfinite", "sp_huge",
         "sp_wrong_target", "sp_v1_nonfinite", "attitude", "cmd_nonfinite", "cmd_huge_interval",
         "cmd_wrong_target", "v1_heartbeat", "mixed"]
_W = np.array([20, 12, 12, 6, 12, 10, 6, 5, 3, 3, 3, 0.5, 2, 1, 4.5])
WEIGHTS = _W / _W.sum()

MakeEmu = Callable[..., Emulator]
MakeClient = Callable[..., MavClient]


def test_emulator_survives_fuzzing_while_flying_offboard(make_emulator: MakeEmu, make_client: MakeClient) -> None:
    emu = make_emulator(((0.0, 0.0),), clock=ClockMode.LOCKSTEP,
                        profiles=(VehicleProfile(max_speed_xy=MAX_SPEED, max_acc_xy=MAX_ACC),))
    client = make_client()
    fuzz = MavClient(client.vehicle, sysid=245, compid=191)  # a second sender, answered as a peer
    try:
        rng = np.random.default_rng(20261213)
        fz = Fuzzer(fuzz.codec, rng, 245, 191, target=1)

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
    rng = np.random.default_rng(5)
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
        k = int(rng.integers(0, 5))
        bad = float(rng.choice([NAN, INF, -INF, 1e30]))
        if k == 0:
            return fz.frame("LOCAL_POSITION_NED", time_boot_ms=int(rng.integers(0, 1 << 31)), x=bad, y=0.0, z=bad,
                            vx=0.0, vy=bad, vz=0.0)
        if k == 1:
            return fz.frame("HOME_POSITION", latitude=int(rng.integers(-(1 << 31), 1 << 31)),
                            longitude=int(rng.integers(-(1 << 31), 1 << 31)),
                            altitude=int(rng.integers(-(1 << 31), 1 << 31)))
        if k == 2:
            return fz.frame("UWB_RANGE", time_usec=1, peer_sysid=2, range=float(rng.choice([NAN, -1.0, INF])),
                            range_std=NAN, flags=1)
        if k == 3:
            return fz.frame("TARGET_DETECTION", time_usec=1, x=bad, y=0.0, z=0.0, position_std=bad, flags=1)
        return fz.frame("ODOMETRY", time_usec=1, frame_id=1, child_frame_id=12, x=0.0, y=0.0, z=0.0,
                        q=[bad, 0.0, 0.0, 0.0], vx=1.0, vy=0.0, vz=0.0)

    vehicle.transport.write(fz.frame("HOME_POSITION", **home_ok))
    for k in range(20_000):
        for _ in range(4):
            vehicle.transport.write(fz.one()[1] if rng.random() < 0.7 else absurd())
            sent += 1
        if rng.random() < 0.3:  # garbage and a valid packet in one datagram
            vehicle.transport.write(rng.bytes(int(rng.integers(1, 30))) + fz.frame(
                "LOCAL_POSITION_NED", time_boot_ms=10 * k + 10, x=k * 0.01, y=0.0, z=-2.0, vx=0.1, vy=0.0, vz=0.0))
        else:
            vehicle.transport.write(fz.frame("LOCAL_POSITION_NED", time_boot_ms=10 * k + 10, x=k * 0.01, y=0.0,
                                             z=-2.0, vx=0.1, vy=0.0, vz=0.0))
        sent_valid.append(k * 0.01)
        msgs = swarm.drain()
        tel.ingest(msgs, wall_s=k * 0.01)
        got_valid.extend(m.x for m in msgs if m.get_type() == "LOCAL_POSITION_NED" and m.get_srcSystem() == 1
                         and math.isfinite(m.x) and abs(m.x) < 1e6 and m.z == -2.0 and m.vx == np.float32(0.1))
    # Known loss (left open, see the report): a datagram with garbage before a valid packet goes to
    # pymavlink's byte-stream parser, which loses some of those packets. What comes out is in order.
    assert len(got_valid) >= 0.8 * len(sent_valid), (len(got_valid), len(sent_valid))
    assert np.all(np.diff(got_valid) > 0) and set(np.round(got_valid, 4)) <= set(np.round(sent_valid, 4))
    assert all(np.isfinite(p.ned).all() and np.isfinite(p.vel).all() for p in tel.positions)
    assert tel.positions[-1].ned[0] == np.float32(sent_valid[-1])
    # Absurd homes are dropped; a random one on the globe is indistinguishable from a real one (signing's job).
    assert tel.home is not None and abs(tel.home.lat_deg) <= 90 and abs(tel.home.lon_deg) <= 180
    assert all(r.range_m >= 0 for r in tel.ranges) and all(np.isfinite(d.ned).all() for d in tel.detections)
    print(f"\nlink fuzz: sent {sent} garbage datagrams; rejected by telemetry {tel.rejected}; "
          f"foreign {swarm.stats.foreign}")
    assert sum(tel.rejected.values()) > 1000

