"""The swarmctl MAVLink dialect: generation into the user cache, registration, mavutil, MAVSDK XML."""

from __future__ import annotations

import math
import os
import socket
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

import swarmctl.mavlink as sm
from swarmctl.link.decode import decode_uwb_range_set
from swarmctl.mavlink import dialect

REPO = Path(__file__).resolve().parents[2]
_GENERATE = (
    "import os, sys, swarmctl.mavlink as sm; m = sm.load(); "
    "assert sys.modules['pymavlink.dialects.v20.swarmctl'] is m; "
    "assert os.environ['MAVLINK20'] == '1'; "
    "print(sm.dialect.module_path()); print(m.MAVLink_uwb_range_message.crc_extra)"
)


def _run_generation(cache: Path) -> subprocess.Popen[str]:
    env = {k: v for k, v in os.environ.items() if k not in ("SWARMCTL_CACHE_DIR", "MAVLINK20")}
    env.update(XDG_CACHE_HOME=str(cache), PYTHONPATH=str(REPO))
    return subprocess.Popen(
        [sys.executable, "-W", "error", "-c", _GENERATE],
        env=env,
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def test_generation_from_an_empty_cache_and_reuse(tmp_path: Path) -> None:
    import pymavlink.dialects.v20 as v20

    out, err = _run_generation(tmp_path).communicate(timeout=120)
    assert err == ""
    path = Path(out.splitlines()[0])
    assert path.is_file() and tmp_path / "swarmctl" / "mavlink" in path.parents
    assert not (Path(v20.__file__).parent / "swarmctl.py").exists()  # nothing written into pymavlink
    mtime = path.stat().st_mtime_ns
    out2, _ = _run_generation(tmp_path).communicate(timeout=120)
    assert Path(out2.splitlines()[0]) == path and path.stat().st_mtime_ns == mtime  # cache hit
    assert out2.splitlines()[1] == out.splitlines()[1]


def test_parallel_generation_does_not_race(tmp_path: Path) -> None:
    procs = [_run_generation(tmp_path) for _ in range(3)]
    results = [p.communicate(timeout=120) for p in procs]
    assert all(p.returncode == 0 for p in procs), [r[1] for r in results]
    paths = {r[0].splitlines()[0] for r in results}
    assert len(paths) == 1
    entries = list((tmp_path / "swarmctl" / "mavlink").iterdir())
    assert [e.name for e in entries] == [Path(next(iter(paths))).parent.name]  # no temp dirs left


def test_message_ids_and_round_trip() -> None:
    mod = sm.load()
    assert (mod.MAVLINK_MSG_ID_UWB_RANGE, mod.MAVLINK_MSG_ID_TARGET_DETECTION) == (59010, 59011)
    assert (mod.MAVLINK_MSG_ID_SWARM_STEP, mod.MAVLINK_MSG_ID_SWARM_STEP_ACK) == (59012, 59013)
    assert (mod.MAVLINK_MSG_ID_AGENT_STATE, mod.MAVLINK_MSG_ID_AGENT_PHASES) == (sm.MSG_ID_AGENT_STATE, 59015)
    assert 0 in mod.mavlink_map and 331 in mod.mavlink_map  # common.xml is included
    sender = mod.MAVLink(None, srcSystem=7, srcComponent=1)
    msgs = [
        mod.MAVLink_uwb_range_message(123456789, 3, 2, 4.25, 0.1, -60, 3),
        mod.MAVLink_target_detection_message(42, 1.5, -2.0, -3.25, 0.5, 1),
        mod.MAVLink_swarm_step_message(17, 1_700_000),
        mod.MAVLink_swarm_step_ack_message(17, 7, 1),
        mod.MAVLink_uwb_range_set_message(99, 3, [2, 3, 4] + [0] * 17, [1.5, 2.5, float("nan")] + [0.0] * 17,
                                          0.01, 1),
    ]
    data = b"".join(m.pack(sender) for m in msgs)
    decoded = mod.MAVLink(None).parse_buffer(data)
    assert [d.get_type() for d in decoded] == [
        "UWB_RANGE",
        "TARGET_DETECTION",
        "SWARM_STEP",
        "SWARM_STEP_ACK",
        "UWB_RANGE_SET",
    ]
    uwb = decoded[0]
    assert (uwb.time_usec, uwb.peer_sysid, uwb.peer_node_id, uwb.rssi, uwb.flags) == (123456789, 3, 2, -60, 3)
    assert uwb.range == pytest.approx(4.25) and decoded[0].get_srcSystem() == 7
    assert decoded[1].z == pytest.approx(-3.25) and decoded[2].time_usec == 1_700_000
    assert decoded[3].target_system == 7
    ranges = decode_uwb_range_set(decoded[4]).samples()  # the two measured entries; the NaN one is "not measured"
    assert [(r.t_us, r.peer_sysid, r.valid) for r in ranges] == [(99, 2, True), (99, 3, True), (99, 4, False)]
    assert ranges[1].range_m == pytest.approx(2.5) and math.isnan(ranges[2].range_m)


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_mavutil_connection_uses_the_dialect() -> None:
    port = _free_udp_port()
    rx = dialect.mavlink_connection(f"udpin:127.0.0.1:{port}")
    tx = dialect.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=9, source_component=1)
    try:
        end = time.monotonic() + 3.0
        got = None
        while got is None and time.monotonic() < end:
            tx.mav.uwb_range_send(5, 2, 1, 7.5, 0.2, 127, 1)
            got = rx.recv_match(type="UWB_RANGE", blocking=True, timeout=0.2)
        assert got is not None and got.get_srcSystem() == 9 and got.range == pytest.approx(7.5)
    finally:
        rx.close()
        tx.close()


def test_flattened_xml_is_self_contained() -> None:
    small = ET.fromstring(sm.flattened_xml(include_base=False))
    assert small.find("include") is None
    assert [m.get("name") for m in small.iter("message")] == [
        "UWB_RANGE",
        "TARGET_DETECTION",
        "SWARM_STEP",
        "SWARM_STEP_ACK",
        "UWB_RANGE_SET",
        "AGENT_STATE",
        "AGENT_PHASES",
        "AGENT_READY",
    ]
    full_text = sm.flattened_xml()
    full = ET.fromstring(full_text)
    assert full.find("include") is None
    ids = [m.get("id") for m in full.iter("message")]
    assert len(ids) == len(set(ids)) and "0" in ids and "59013" in ids
    assert len(full.findall("enums/enum[@name='MAV_CMD']")) == 1


def test_flattened_xml_has_the_same_crc_extras(tmp_path: Path) -> None:
    from pymavlink.generator import mavparse

    mod = sm.load()
    path = tmp_path / "flat.xml"
    path.write_text(sm.flattened_xml())
    parsed = mavparse.MAVXML(str(path), mavparse.PROTOCOL_2_0)
    crcs = {m.id: m.crc_extra for m in parsed.message}
    assert crcs[59010] == mod.MAVLink_uwb_range_message.crc_extra
    assert crcs[59013] == mod.MAVLink_swarm_step_ack_message.crc_extra
    assert crcs[331] == mod.MAVLink_odometry_message.crc_extra
