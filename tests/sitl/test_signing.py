"""MAVLink 2 message signing, both sides (issue 5, section 4).

The emulator runs in lockstep in the test's thread (``emu.poll`` / ``emu.step``), so every exchange is
deterministic on loopback. A *foreign* sender is a plain UDP socket with its own system id (200) that
knows the vehicle's port and speaks MAVLink 2: without signing it commands the vehicle (the test
documents the risk); with signing required nothing it sends is accepted.
"""

from __future__ import annotations

import base64
import logging
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from sitl.mavlink import ClockMode, Emulator, Mode
from sitl.mavlink.client import MavClient
from sitl.mavlink.codec import Codec, Inbound
from swarmctl.errors import ConfigError
from swarmctl.link import signing
from swarmctl.link.frames import FrameCodec
from swarmctl.link.mavlink_link import MavlinkLink
from swarmctl.link.signing import Signer, SigningConfig, Verifier
from swarmctl.link.transport import MemoryTransport
from swarmctl.mavlink import dialect

KEY = bytes(range(100, 132))
OTHER_KEY = bytes(range(1, 33))
ACCEPTED = 0
CMD_TAKEOFF, CMD_LAND, CMD_ARM, CMD_DO_SET_MODE = 22, 21, 400, 176
FORCE = 21196.0
TM_VEL_ONLY = 3527
MakeEmu = Callable[..., Emulator]


def key_forms(key: bytes) -> list[bytes]:
    """Every way a key could leak into a file or a message."""
    hexed = key.hex()
    return [key, hexed.encode(), hexed.upper().encode(), base64.b64encode(key), base64.b64encode(key).rstrip(b"=")]


class SignedClient(MavClient):
    """A MavClient whose packets are signed with ``key`` (None: unsigned)."""

    def __init__(self, *args: Any, key: bytes | None = None, link_id: int = 0, **kw: Any) -> None:
        super().__init__(*args, **kw)
        self.signer = None if key is None else Signer(key, link_id)
        self.extras = signing.crc_extras(dialect.load())
        self.sent: list[bytes] = []

    def packet(self, name: str, /, sysid: int | None = None, compid: int | None = None, **fields: Any) -> bytes:
        pkt = super().packet(name, sysid=sysid, compid=compid, **fields)
        if self.signer is not None:
            pkt = self.signer.sign(pkt, self.extras[pkt[7] | pkt[8] << 8 | pkt[9] << 16])
        self.sent.append(pkt)
        return pkt


_open: list[SignedClient] = []


@pytest.fixture(autouse=True)
def _close_clients() -> Any:
    yield
    while _open:
        _open.pop().close()


def _client(emu: Emulator, *, key: bytes | None, sysid: int, listen_default: bool) -> SignedClient:
    ports = emu.config.ports
    listen = ("127.0.0.1", ports.api_remote(0) if listen_default else 0)
    client = SignedClient((ports.bind_host, ports.api_bind(0)), listen=listen, sysid=sysid, compid=190, key=key)
    _open.append(client)
    return client


def _acks(emu: Emulator, client: MavClient) -> list[Inbound]:
    emu.poll(0.0)
    return [m for m in client.drain() if m.name == "COMMAND_ACK"]


def _command(emu: Emulator, client: MavClient, cmd: int, *params: float) -> list[Inbound]:
    client.drain()
    client.command_long(1, cmd, *params)
    return _acks(emu, client)


def _accepted(emu: Emulator, client: MavClient, cmd: int, *params: float) -> None:
    acks = _command(emu, client, cmd, *params)
    assert [(a.fields["command"], a.fields["result"]) for a in acks] == [(cmd, ACCEPTED)], acks


def _setpoint(client: MavClient, **v: float) -> None:
    client.send("SET_POSITION_TARGET_LOCAL_NED", target_system=1, target_component=1, coordinate_frame=1,
                type_mask=TM_VEL_ONLY, **v)


def _airborne(make_emulator: MakeEmu, key: bytes | None, require: bool) -> tuple[Emulator, SignedClient]:
    """An emulator (signing as given) whose vehicle the operator (signed with ``key``) took off to Hold."""
    emu = make_emulator(clock=ClockMode.LOCKSTEP, signing_key=key, require_signing=require)
    operator = _client(emu, key=key, sysid=245, listen_default=True)
    _accepted(emu, operator, CMD_ARM, 1.0)
    _accepted(emu, operator, CMD_TAKEOFF)
    emu.advance(6.0)
    state = emu.vehicle(0)
    assert state.mode == Mode.HOLD and state.armed and state.position_local[2] == pytest.approx(-2.5, abs=0.1)
    return emu, operator


def _inject(emu: Emulator, foreign: MavClient) -> dict[str, list[Inbound]]:
    """The attack: offboard setpoints + mode, land, disarm (plain and forced), takeoff; returns the acks."""
    acks: dict[str, list[Inbound]] = {}
    for _ in range(12):  # a setpoint stream (PX4 needs one before offboard), 1.2 s
        _setpoint(foreign, vx=3.0, vy=0.0, vz=0.0)
        emu.poll(0.0)
        emu.step()
    offboard = Mode.OFFBOARD
    acks["offboard"] = _command(emu, foreign, CMD_DO_SET_MODE, 1.0, float(offboard.main), float(offboard.sub))
    for _ in range(10):
        _setpoint(foreign, vx=3.0, vy=0.0, vz=0.0)
        emu.poll(0.0)
        emu.step()
    acks["land"] = _command(emu, foreign, CMD_LAND)
    acks["disarm"] = _command(emu, foreign, CMD_ARM, 0.0)
    acks["disarm_force"] = _command(emu, foreign, CMD_ARM, 0.0, FORCE)
    acks["takeoff"] = _command(emu, foreign, CMD_TAKEOFF)
    emu.advance(0.5)
    return acks


# ---------------------------------------------------------------------------------------------- wire format


def test_our_signatures_verify_in_pymavlink_and_pymavlinks_in_ours() -> None:
    d = dialect.load()
    # swarmctl's fast framing signs as it encodes; the emulator's codec output is signed after framing.
    fc = FrameCodec(d, 245, 190)
    fc.signer = Signer(KEY, link_id=7)
    ours = [fc.encode("HEARTBEAT", {"type": 6, "autopilot": 8, "base_mode": 0, "custom_mode": 0,
                                   "system_status": 4, "mavlink_version": 3}) for _ in range(3)]
    codec = Codec(d)
    raw = codec.frame_one("ATTITUDE", 5, 1, 1, time_boot_ms=1234, roll=0.5, yaw=-1.0)
    ours.append(Signer(KEY).sign(raw, d.mavlink_map[30].crc_extra))
    mav = d.MAVLink(None)
    mav.signing.secret_key = KEY
    mav.signing.allow_unsigned_callback = None
    got = [m for pkt in ours for m in mav.parse_buffer(pkt) or []]
    assert [m.get_type() for m in got] == ["HEARTBEAT"] * 3 + ["ATTITUDE"]
    assert mav.signing.goodsig_count == 4 and mav.signing.badsig_count == 0
    assert got[-1].roll == pytest.approx(0.5) and got[-1].get_signed()
    assert all(p[2] & 1 and len(p) == 12 + p[1] + 13 for p in ours)

    # pymavlink signs, we verify (and split the frame the same way).
    class Sink:
        data = b""

        def write(self, b: bytes) -> None:
            self.data = bytes(b)

    sink = Sink()
    tx = d.MAVLink(sink, srcSystem=1, srcComponent=1)
    tx.signing.secret_key, tx.signing.sign_outgoing, tx.signing.link_id = KEY, True, 2
    tx.signing.timestamp = signing.now_timestamp()
    tx.heartbeat_send(2, 12, 0, 0, 4)
    theirs = sink.data
    reader = FrameCodec(d, 245, 190)
    reader.verifier, reader.require_signed = Verifier(KEY), True
    frames = reader.split(theirs)
    assert frames is not None and [f.get_type() for f in frames] == ["HEARTBEAT"] and frames[0].autopilot == 12
    assert reader.rejected == [0, 0, 0, 0]
    assert reader.split(theirs) == [] and reader.rejected[signing.REPLAY] == 1  # the same packet again

    # Wrong key, tampered byte (CRC fixed up), unsigned: all rejected.
    v = Verifier(OTHER_KEY)
    assert v.check(theirs, 0, len(theirs)) == signing.BAD_SIGNATURE
    unsigned = codec.frame_one("HEARTBEAT", 0, 1, 1, type=2, autopilot=12)
    assert Verifier(KEY).check(unsigned, 0, len(unsigned)) == signing.UNSIGNED
    tampered = bytearray(ours[0])
    tampered[10] ^= 1  # payload byte
    body_end = 10 + tampered[1]
    crc = signing._crc16()(bytes(tampered[1:body_end]) + bytes((d.mavlink_map[0].crc_extra,)))
    tampered[body_end : body_end + 2] = crc.to_bytes(2, "little")
    assert Verifier(KEY).check(bytes(tampered), 0, len(tampered)) == signing.BAD_SIGNATURE


def test_timestamps_increase_and_replays_and_stale_streams_are_rejected() -> None:
    now = [1.9e9]
    s = Signer(KEY, wall_clock=lambda: now[0])
    v = Verifier(KEY, wall_clock=lambda: now[0])
    d = dialect.load()
    codec = Codec(d)
    pkts = [s.sign(codec.frame_one("HEARTBEAT", k, 9, 9, type=6, autopilot=8), d.mavlink_map[0].crc_extra)
            for k in range(5)]
    stamps = [int.from_bytes(p[-12:-6], "little") for p in pkts]
    assert stamps == sorted(set(stamps))  # strictly increasing within one clock tick
    assert [v.check(p, 0, len(p)) for p in pkts] == [signing.OK] * 5
    assert v.check(pkts[2], 0, len(pkts[2])) == signing.REPLAY  # older than the stream's last
    assert v.check(pkts[4], 0, len(pkts[4])) == signing.REPLAY  # equal
    old = Signer(KEY, wall_clock=lambda: now[0] - 120.0)  # a new stream two minutes in the past
    stale = old.sign(codec.frame_one("HEARTBEAT", 0, 9, 10, type=6, autopilot=8), d.mavlink_map[0].crc_extra)
    assert v.check(stale, 0, len(stale)) == signing.REPLAY
    recent = Signer(KEY, wall_clock=lambda: now[0] - 30.0)  # within the minute: a new stream is fine
    ok = recent.sign(codec.frame_one("HEARTBEAT", 0, 9, 11, type=6, autopilot=8), d.mavlink_map[0].crc_extra)
    assert v.check(ok, 0, len(ok)) == signing.OK


# ---------------------------------------------------------------------------------------------- the emulator


def test_without_signing_a_foreign_sender_commands_the_vehicle(make_emulator: MakeEmu) -> None:
    """Documents the risk: anyone who can reach the port flies, lands and disarms the vehicle."""
    emu, _operator = _airborne(make_emulator, key=None, require=False)
    foreign = _client(emu, key=None, sysid=200, listen_default=False)
    x0 = emu.vehicle(0).position_local[0]
    acks = _inject(emu, foreign)
    results = {k: [(a.fields["command"], a.fields["result"]) for a in v] for k, v in acks.items()}
    assert results["offboard"] == [(CMD_DO_SET_MODE, ACCEPTED)]
    assert results["land"] == [(CMD_LAND, ACCEPTED)]
    assert results["disarm_force"] == [(CMD_ARM, ACCEPTED)]  # forced disarm in the air: motors off
    assert results["takeoff"] == [(CMD_TAKEOFF, ACCEPTED)]
    assert len(results["disarm"]) == 1  # answered (PX4 refuses an unforced disarm in the air)
    state = emu.vehicle(0)
    assert not state.armed and state.mode == Mode.TAKEOFF
    assert state.position_local[0] - x0 > 1.0  # the injected velocity setpoints moved it
    assert emu.stats.rejected == 0


def test_with_signing_required_a_foreign_sender_gets_nothing_through(
    make_emulator: MakeEmu, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.WARNING, logger="sitl.mavlink.emulator")
    emu, operator = _airborne(make_emulator, key=KEY, require=True)
    foreign = _client(emu, key=None, sysid=200, listen_default=False)
    wrong_key = _client(emu, key=OTHER_KEY, sysid=201, listen_default=False)
    before = emu.vehicle(0)
    acks = _inject(emu, foreign)
    acks_wrong = _inject(emu, wrong_key)
    # Also as the operator's own ids (spoofed source): still unsigned.
    spoof = _client(emu, key=None, sysid=245, listen_default=False)
    acks_spoof = _inject(emu, spoof)
    assert all(v == [] for a in (acks, acks_wrong, acks_spoof) for v in a.values())
    assert foreign.drain() == [] and wrong_key.drain() == []  # not even telemetry: never became a peer
    after = emu.vehicle(0)
    assert after.armed and after.mode == Mode.HOLD and not after.landed
    assert np.allclose(after.position_local, before.position_local, atol=0.05)
    s = emu.stats
    assert s.rejected_unsigned == len(foreign.sent) + len(spoof.sent)
    assert s.rejected_bad_signature == len(wrong_key.sent)
    assert s.rejected_replay == 0
    # One log line per sender and reason, naming the sender, never the key.
    lines = [r.getMessage() for r in caplog.records if "signing" in r.getMessage()]
    assert len(lines) == 3, lines
    assert any("from 200:190 (unsigned)" in ln for ln in lines)
    assert any("from 201:190 (bad signature)" in ln for ln in lines)
    text = "\n".join(lines).encode()
    assert not any(form in text for form in key_forms(KEY) + key_forms(OTHER_KEY))
    # The operator, signing with the key, still flies it.
    _accepted(emu, operator, CMD_LAND)
    assert emu.vehicle(0).mode == Mode.LAND
    emu.advance(0.5)
    assert operator.drain()  # the vehicle still talks to the operator (signed: see the next tests)


def test_replayed_signed_packets_are_rejected(make_emulator: MakeEmu) -> None:
    emu, operator = _airborne(make_emulator, key=KEY, require=True)
    operator.drain()
    _accepted(emu, operator, CMD_LAND)  # a valid signed command, captured by an eavesdropper
    captured = operator.sent[-1]
    assert emu.vehicle(0).mode == Mode.LAND
    _accepted(emu, operator, CMD_DO_SET_MODE, 1.0, float(Mode.HOLD.main), float(Mode.HOLD.sub))
    assert emu.vehicle(0).mode == Mode.HOLD
    attacker = _client(emu, key=None, sysid=200, listen_default=False)
    for _ in range(3):  # replayed from the attacker's socket and from the operator's
        attacker.sock.sendto(captured, attacker.vehicle)
        operator.sock.sendto(captured, operator.vehicle)
        assert _acks(emu, operator) == [] and _acks(emu, attacker) == []
    assert emu.vehicle(0).mode == Mode.HOLD
    assert emu.stats.rejected_replay == 6 and emu.stats.rejected_unsigned == 0


def test_the_emulator_signs_what_it_sends_and_accepts_unsigned_unless_required(make_emulator: MakeEmu) -> None:
    emu = make_emulator(clock=ClockMode.LOCKSTEP, signing_key=KEY)  # key, not required
    assert "KEY" not in repr(emu.config) and KEY.hex() not in repr(emu.config)
    client = _client(emu, key=None, sysid=245, listen_default=True)
    _accepted(emu, client, CMD_ARM, 1.0)  # unsigned accepted
    bad = _client(emu, key=OTHER_KEY, sysid=246, listen_default=False)
    assert _command(emu, bad, CMD_ARM, 0.0, FORCE) == [] and emu.vehicle(0).armed  # a bad signature: never
    emu.advance(1.0)
    link = FrameCodec(dialect.load(), 245, 190)
    link.verifier, link.require_signed = Verifier(KEY), True
    raw: list[bytes] = []
    while True:
        try:
            raw.append(client.sock.recv(65535))
        except BlockingIOError:
            break
    assert raw
    frames = [f for dg in raw for f in (link.split(dg) or [])]
    assert {"HEARTBEAT", "ATTITUDE", "LOCAL_POSITION_NED"} <= {f.get_type() for f in frames}
    assert link.rejected == [0, 0, 0, 0]  # every packet signed, valid, in order
    with pytest.raises(ValueError, match="require_signing needs a signing_key"):
        make_emulator(require_signing=True)


# ---------------------------------------------------------------------------------------------- swarm side


def test_a_swarmctl_link_signs_and_requires_signatures() -> None:
    a, b = MemoryTransport.pair()
    swarm = MavlinkLink(a, sysid=1, signing=SigningConfig(KEY, require=True))
    vehicle = MavlinkLink(b, sysid=245, source=(1, 1))  # no key: unsigned
    hb = ("HEARTBEAT", {"type": 2, "autopilot": 12, "base_mode": 0, "custom_mode": 0, "system_status": 4,
                        "mavlink_version": 3})
    vehicle.send([hb, hb])
    assert swarm.drain() == [] and swarm.stats.rejected == 2
    vehicle.set_signing(SigningConfig(OTHER_KEY))
    vehicle.send([hb])
    assert swarm.drain() == [] and swarm.stats.rejected == 3
    vehicle.set_signing(SigningConfig(KEY))
    vehicle.send([hb])
    assert [m.get_type() for m in swarm.drain()] == ["HEARTBEAT"] and swarm.stats.rejected == 3
    swarm.send([("COMMAND_LONG", {"target_system": 1, "target_component": 1, "command": 400, "confirmation": 0,
                                  "param1": 1.0, "param2": 0, "param3": 0, "param4": 0, "param5": 0, "param6": 0,
                                  "param7": 0})])
    got = vehicle.drain()
    assert [m.get_type() for m in got] == ["COMMAND_LONG"] and got[0].get_msgbuf()[2] & 1
    assert "<hidden>" in repr(SigningConfig(KEY)) and KEY.hex() not in repr(SigningConfig(KEY))


def test_mission_security_section_and_key_sources(tmp_path: Path) -> None:
    from swarmctl.config import load_mission
    from tests.conftest import MISSIONS

    doc = yaml.safe_load((MISSIONS / "track.yaml").read_text())

    def load(security: dict[str, Any], env: dict[str, str] | None = None) -> SigningConfig | None:
        path = tmp_path / "m.yaml"
        path.write_text(yaml.safe_dump({**doc, "security": security}))
        lm = load_mission(path)
        return signing.mission_signing(lm.mission.security, lm.path, env)

    assert load({}) is None
    path = tmp_path / "m.yaml"
    path.write_text(yaml.safe_dump({**doc, "security": {"require_signing": True}}))
    assert any(k == "security.require_signing" for k, _ in load_mission(path).warnings)  # loads (reports)
    cfg = load({"signing_key": KEY.hex(), "require_signing": True})
    assert cfg is not None and cfg.key == KEY and cfg.require
    (tmp_path / "k.hex").write_text(KEY.hex() + "\n")
    (tmp_path / "k.bin").write_bytes(KEY)
    assert load({"signing_key_file": "k.hex"}).key == KEY  # type: ignore[union-attr]
    assert load({"signing_key_file": str(tmp_path / "k.bin")}).key == KEY  # type: ignore[union-attr]
    assert load({"signing_key_env": "MY_KEY"}, {"MY_KEY": KEY.hex()}).key == KEY  # type: ignore[union-attr]
    # Errors: one line, naming the key, never echoing it.
    bad_hex = KEY.hex()[:-1]
    for security, key, why in [
        ({"signing_key": bad_hex}, "security.signing_key", "64 hex digits"),
        ({"signing_key": int("1" * 64)}, "security.signing_key", "quoted string"),
        ({"signing_key": KEY.hex(), "signing_key_env": "X"}, "security", "at most one"),
        ({"require_signing": True}, "security.require_signing", "needs a key"),
        ({"signing_key_env": "bad name"}, "security.signing_key_env", "variable name"),
        ({"signing_key_env": "UNSET_VAR_XYZ"}, "security.signing_key_env", "not set"),
        ({"signing_key_file": "missing.key"}, "security.signing_key_file", "cannot read"),
    ]:
        with pytest.raises(ConfigError) as err:
            load(security, {})
        text = str(err.value)
        assert err.value.key == key and why in text and "\n" not in text, text
        assert bad_hex[:20] not in text and KEY.hex()[:20] not in text and "1111111111" not in text, text
    (tmp_path / "k.bad").write_text(KEY.hex()[:40])
    with pytest.raises(ConfigError, match="64 hex digits or 32 raw bytes") as err:
        load({"signing_key_file": "k.bad"})
    assert KEY.hex()[:20] not in str(err.value)
    # The key is never in a dump (run directory mission.yaml, the child's copy) nor in repr.
    path = tmp_path / "m.yaml"
    path.write_text(yaml.safe_dump({**doc, "security": {"signing_key": KEY.hex()}}))
    lm = load_mission(path)
    assert lm.mission.model_dump(mode="json")["security"]["signing_key"] is None
    assert KEY.hex() not in repr(lm.mission) and KEY.hex() not in str(lm.mission.model_dump())


def test_sitl_command_line_key_options(tmp_path: Path) -> None:
    from swarmctl.runtime.sitl_serve import serve_sitl

    with pytest.raises(ConfigError, match="--require-signing: needs a key"):
        serve_sitl(vehicles=1, require_signing=True, duration_s=0.01, out=lambda _: None)
    os.environ.pop("SWARMCTL_TEST_NO_KEY", None)
    with pytest.raises(ConfigError, match="--signing-key-env: environment variable SWARMCTL_TEST_NO_KEY is not set"):
        serve_sitl(vehicles=1, signing_key_env="SWARMCTL_TEST_NO_KEY", duration_s=0.01, out=lambda _: None)
    (tmp_path / "short.key").write_text("abcd")
    with pytest.raises(ConfigError, match="--signing-key-file: .*64 hex digits"):
        serve_sitl(vehicles=1, signing_key_file=tmp_path / "short.key", duration_s=0.01, out=lambda _: None)


# ---------------------------------------------------------------------------------------------- a flight


def _tlog_packets(path: Path) -> list[bytes]:
    data = path.read_bytes()
    out, i = [], 0
    while i + 8 < len(data):
        i += 8
        plen, flags = data[i + 1], data[i + 2]
        end = i + 12 + plen + (13 if flags & 1 else 0)
        out.append(data[i:end])
        i = end
    return out


def test_a_flight_against_the_emulator_requiring_signing_completes_and_leaks_no_key(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], caplog: pytest.LogCaptureFixture
) -> None:
    from swarmctl.config import load_mission
    from swarmctl.runtime.fly import run_fly
    from tests.conftest import MISSIONS

    caplog.set_level(logging.DEBUG)
    key = os.urandom(32)
    doc = yaml.safe_load((MISSIONS / "track.yaml").read_text())
    doc["duration"] = 10
    doc["security"] = {"signing_key": key.hex(), "require_signing": True}
    path = tmp_path / "signed.yaml"
    path.write_text(yaml.safe_dump(doc))
    run_dir = tmp_path / "run"
    r = run_fly(load_mission(path), run_dir)
    assert r.error is None and r.metrics["flight"]["completed"], r.metrics["flight"]
    assert r.metrics["transport"] == "mavlink-lockstep" and r.metrics["flight"]["formation_steps"] == 100
    log = (run_dir / "sitl" / "emulator.log").read_text()
    assert "signing: dropped" not in log, log  # nothing of ours was refused
    # Both directions are signed, in the tlog of every vehicle.
    for k in range(doc["vehicles"]["count"]):
        packets = _tlog_packets(run_dir / f"vehicle{k + 1}.tlog")
        assert len(packets) > 500 and all(p[0] == 0xFD and p[2] & 1 for p in packets)
        sent = [p for p in packets if p[5] == 245]
        heard = [p for p in packets if p[5] == k + 1]
        assert sent and heard and len(sent) + len(heard) == len(packets)
    # The key is nowhere: run directory (metrics.json, mission.yaml, tlogs, dashboard, the child's mission
    # copy and log), console output, log records.
    forms = key_forms(key)
    files = [p for p in run_dir.rglob("*") if p.is_file()]
    names = {p.name for p in files}
    assert {"metrics.json", "mission.yaml", "dashboard.rrd", "emulator.log", "vehicle1.tlog"} <= names, names
    for p in files:
        data = p.read_bytes()
        assert not any(form in data for form in forms), p
    assert "signing_key: null" in (run_dir / "mission.yaml").read_text()
    out = capsys.readouterr()
    text = (out.out + out.err + "\n".join(rec.getMessage() for rec in caplog.records)).encode()
    assert not any(form in text for form in forms)
