"""Fuzzed MAVLink datagrams for the fuzz tests (test_fuzz_mavlink.py, test_fuzz_flight.py).

:class:`Fuzzer` draws garbage of every kind from one seeded :class:`random.Random`: random bytes, cut
packets, bad CRCs, unknown message ids, CRC-valid packets with random payloads, setpoints with
NaN/inf/huge values or for somebody else, commands with NaN parameters, MAVLink 1, garbage and a valid
PING in one datagram; sequence numbers are random (out of order, repeated). Packets are packed with the
generated ``struct`` layouts directly (a few µs each: the fuzzed flight sends 10^5 of them).
"""

from __future__ import annotations

import math
import random
from collections.abc import Iterable
from typing import Any

from fastcrc import crc16

from sitl.mavlink.codec import Codec

NAN, INF = math.nan, math.inf
TM_VEL_ONLY = 3527
TM_ACC_ONLY = 3135
TM_POS_ONLY = 3576
TM_ALL_USED = 0
SP_FIELDS = ("x", "y", "z", "vx", "vy", "vz", "afx", "afy", "afz")
_SP_BITS = (1, 2, 4, 8, 16, 32, 64, 128, 256)
# Messages that legitimately act on a vehicle: the structured fuzz sends them with controlled contents
# only (random but CRC-valid payloads of these would be real commands).
ACTING = {11, 20, 21, 23, 75, 76, 84, 86, 82, 110, 59013}

KINDS = ["random", "truncated", "bad_crc", "unknown_id", "valid_random", "sp_nonfinite", "sp_huge",
         "sp_wrong_target", "sp_v1_nonfinite", "attitude", "cmd_nonfinite", "cmd_huge_interval",
         "cmd_wrong_target", "v1_heartbeat", "mixed"]
WEIGHTS = [20, 12, 12, 6, 12, 10, 6, 5, 3, 3, 3, 0.5, 2, 1, 4.5]
GARBAGE = {"random", "truncated", "bad_crc", "unknown_id"}
"""Kinds that hold no valid packet (the rest hold exactly one)."""
SETPOINT_KINDS = ("sp_nonfinite", "sp_huge", "sp_wrong_target", "sp_v1_nonfinite")


def raw_frame(codec: Codec, msgid: int, payload: bytes, seq: int, sysid: int, compid: int, v1: bool = False) -> bytes:
    """A packet with a correct CRC around any payload bytes (MAVLink 2 unless ``v1``)."""
    extra = bytes((codec.spec(msgid).crc_extra,))
    if v1:
        head = bytes((len(payload), seq & 0xFF, sysid, compid, msgid))
        return b"\xfe" + head + payload + crc16.mcrf4xx(head + payload + extra).to_bytes(2, "little")
    head = bytes((len(payload), 0, 0, seq & 0xFF, sysid, compid, msgid & 0xFF, (msgid >> 8) & 0xFF, msgid >> 16))
    return b"\xfd" + head + payload + crc16.mcrf4xx(head + payload + extra).to_bytes(2, "little")


class _Packer:
    """Payload bytes of one message from field values (the others zero), through its struct layout."""

    def __init__(self, codec: Codec, name: str) -> None:
        spec = codec.spec(name)
        self.msgid, self.extra, self.pack = spec.msgid, bytes((spec.crc_extra,)), spec.unpacker.pack
        self.index: dict[str, tuple[int, int]] = {}
        self.zeros: list[Any] = []
        for field, count, is_str in spec.plan:
            self.index[field] = (len(self.zeros), count)
            self.zeros.extend([b""] if is_str else [0] * count)

    def payload(self, fields: dict[str, Any]) -> bytes:
        values = list(self.zeros)
        for field, value in fields.items():
            pos, count = self.index[field]
            if count == 1:
                values[pos] = value
            else:
                values[pos : pos + count] = value
        return bytes(self.pack(*values))


class Fuzzer:
    """Garbage datagrams of every kind, from one seeded :class:`random.Random`.

    ``sysid``/``compid`` send the structured messages (setpoints, commands, PINGs); the packets with a
    random source (cut, bad CRC, random payloads) take it from ``sysids`` (default: any of 0..255).
    ``target`` is the vehicle the setpoints and commands are for (or for anybody but, when wrong).
    """

    def __init__(self, codec: Codec, rng: random.Random | int, sysid: int, compid: int, target: int,
                 sysids: Iterable[int] | None = None) -> None:
        self.codec = codec
        self.rng = rng if isinstance(rng, random.Random) else random.Random(rng)
        self.sysid, self.compid, self.target = sysid, compid, target
        self.sysids = list(range(256) if sysids is None else sysids)
        self.ids = sorted(m for m in codec.dialect.mavlink_map if m not in ACTING)
        self.counts: dict[str, int] = {}
        self.targeted_commands = 0
        self.pings = 0
        self._packers: dict[str, _Packer] = {}
        self._kinds: list[str] = []
        self._cum = [sum(WEIGHTS[: k + 1]) for k in range(len(WEIGHTS))]

    def seq(self) -> int:
        return self.rng.randrange(256)  # out of order and repeated on purpose

    def packer(self, name: str) -> _Packer:
        p = self._packers.get(name)
        if p is None:
            p = self._packers[name] = _Packer(self.codec, name)
        return p

    def frame(self, name: str, sysid: int | None = None, compid: int | None = None, **fields: Any) -> bytes:
        """A valid MAVLink 2 packet (trailing zeros truncated) of ``name`` with a random sequence number."""
        p = self.packer(name)
        body = p.payload(fields).rstrip(b"\0") or b"\0"
        msgid = p.msgid
        head = bytes((len(body), 0, 0, self.seq(), self.sysid if sysid is None else sysid,
                      self.compid if compid is None else compid, msgid & 0xFF, (msgid >> 8) & 0xFF, msgid >> 16))
        return b"\xfd" + head + body + crc16.mcrf4xx(head + body + p.extra).to_bytes(2, "little")

    def bad_value(self) -> float:
        return self.rng.choice((NAN, INF, -INF))

    def huge(self) -> float:
        return self.rng.choice((-1.0, 1.0)) * 10.0 ** self.rng.uniform(6, 38)

    def setpoint_fields(self) -> tuple[int, dict[str, float], list[str]]:
        """A type mask, nine normal(0, 1) values and the fields the mask uses."""
        rng = self.rng
        mask = rng.choice((TM_VEL_ONLY, TM_ACC_ONLY, TM_POS_ONLY, TM_ALL_USED))
        values = {k: rng.gauss(0.0, 1.0) for k in SP_FIELDS}
        used = [k for k, bit in zip(SP_FIELDS, _SP_BITS, strict=True) if not mask & bit]
        return mask, values, used

    def kind(self) -> str:
        if not self._kinds:
            self._kinds = self.rng.choices(KINDS, cum_weights=self._cum, k=1024)
        return self._kinds.pop()

    def one(self) -> tuple[str, bytes]:
        """One fuzzed datagram and its kind."""
        rng = self.rng
        kind = self.kind()
        self.counts[kind] = self.counts.get(kind, 0) + 1
        if kind == "random":
            data = rng.randbytes(rng.randrange(1, 300))
            if rng.random() < 0.5:  # start like a packet
                data = (b"\xfd", b"\xfe")[rng.randrange(2)] + data
            return kind, data
        if kind in ("truncated", "bad_crc", "unknown_id", "valid_random"):
            msgid = rng.choice(self.ids)
            size = self.codec.spec(msgid).length
            payload = rng.randbytes(rng.randrange(1, size + 1))
            sysid = rng.choice(self.sysids)
            if kind == "unknown_id":
                msgid = rng.randrange(60000, 1 << 24)
                while self.codec.known(msgid):
                    msgid += 1
                pkt = b"\xfd" + bytes((len(payload), 0, 0, self.seq(), sysid, 1, msgid & 0xFF, (msgid >> 8) & 0xFF,
                                       msgid >> 16)) + payload + rng.randbytes(2)
                return kind, pkt
            pkt = raw_frame(self.codec, msgid, payload, self.seq(), sysid, rng.randrange(256))
            if kind == "truncated":
                return kind, pkt[: rng.randrange(1, len(pkt))]
            if kind == "bad_crc":
                k = rng.randrange(1, len(pkt))
                return kind, pkt[:k] + bytes((pkt[k] ^ rng.randrange(1, 256),)) + pkt[k + 1 :]
            return kind, pkt
        if kind in SETPOINT_KINDS:
            mask, values, used = self.setpoint_fields()
            target, comp = self.target, rng.randrange(2)
            if kind == "sp_wrong_target":
                if rng.random() < 0.5:
                    target = rng.randrange(self.target + 1, 256)
                else:
                    comp = rng.randrange(2, 256)
                values = {k: 2.0 for k in values}  # a real, finite setpoint: it must not be obeyed
            else:
                if rng.random() < 0.3:
                    target = 0  # broadcast: accepted by the filter, then refused on its values
                values[rng.choice(used)] = self.huge() if kind == "sp_huge" else self.bad_value()
            fields: dict[str, Any] = dict(target_system=target, target_component=comp,
                                          coordinate_frame=rng.choice((1, 8)), type_mask=mask, **values)
            if rng.random() < 0.2:
                fields["yaw"] = self.bad_value() if kind != "sp_wrong_target" else 0.0
            if kind == "sp_v1_nonfinite":
                body = self.packer("SET_POSITION_TARGET_LOCAL_NED").payload(fields)
                return kind, raw_frame(self.codec, 84, body, self.seq(), self.sysid, self.compid, v1=True)
            return kind, self.frame("SET_POSITION_TARGET_LOCAL_NED", **fields)
        if kind == "attitude":
            q = [self.bad_value() if rng.random() < 0.5 else self.huge() for _ in range(4)]
            return kind, self.frame("SET_ATTITUDE_TARGET", target_system=rng.choice((0, self.target)),
                                    target_component=1, q=q, body_roll_rate=self.bad_value(), thrust=self.huge())
        if kind == "cmd_nonfinite":
            cmd = rng.choice((400, 176, 511, 512, 31999))
            target = rng.choice((0, self.target))
            self.targeted_commands += 1
            return kind, self.frame("COMMAND_LONG", target_system=target, target_component=rng.randrange(2),
                                    command=cmd, **{f"param{k + 1}": self.bad_value() for k in range(7)})
        if kind == "cmd_huge_interval":
            self.targeted_commands += 1
            return kind, self.frame("COMMAND_LONG", target_system=self.target, target_component=1, command=511,
                                    param1=74.0, param2=self.huge())
        if kind == "cmd_wrong_target":
            # A forced disarm (and others) for somebody else: never obeyed, never ACKed.
            return kind, self.frame("COMMAND_LONG", target_system=rng.randrange(self.target + 1, 256),
                                    target_component=1, command=rng.choice((400, 176, 21, 22, 20)), param1=0.0,
                                    param2=21196.0)
        if kind == "v1_heartbeat":
            body = self.packer("HEARTBEAT").payload(dict(type=6, autopilot=8, mavlink_version=3))
            return kind, raw_frame(self.codec, 0, body, self.seq(), self.sysid, self.compid, v1=True)
        if kind == "mixed":
            # Garbage, then a valid PING request in the same datagram: the parser must resynchronise.
            self.pings += 1
            junk = b"\xfd" + rng.randbytes(rng.randrange(40))
            return kind, junk + self.frame("PING", time_usec=self.pings, seq=self.pings, target_system=0,
                                           target_component=0)
        raise AssertionError(kind)
