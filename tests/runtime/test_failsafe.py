"""The vehicles' own failsafes take over when swarmctl dies (issue 5: "swarmctl killed mid-flight")."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from swarmctl.link import commands as cmds
from swarmctl.mavlink import mavlink_connection
from tests.conftest import MISSIONS, ROOT, free_port_block

N = 4
HOLD_WITHIN_S = 1.5
"""Every vehicle holds (or lands) this soon after the kill: COM_OF_LOSS_T (1 s) and a margin."""
ALTITUDE_M = 3.0
LAND_WITHIN_S = 5.0 + 5.0 + ALTITUDE_M / 0.7 + 2.0 + 3.0
"""Disarmed on the ground this soon: COM_DL_LOSS_T (the profile's failsafe: 5 s), then Hold for COM_FAIL_ACT_T
(5 s, as real PX4), the descent at 0.7 m/s (MPC_LAND_SPEED), COM_DISARM_LAND (2 s) and a margin."""


def _popen(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "swarmctl", *args], cwd=ROOT, text=True,
                            env=dict(os.environ, PYTHONPATH=str(ROOT)),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def _formation_started(run_dir: Path) -> bool:
    path = run_dir / "events.jsonl"
    if not path.is_file():
        return False
    return any(json.loads(line).get("event") == "formation_start"
               for line in path.read_text().split("\n")[:-1] if line)


@pytest.mark.realtime
def test_swarmctl_killed_mid_flight_every_vehicle_holds_then_lands(tmp_path: Path) -> None:
    base = free_port_block(N)
    doc = yaml.safe_load((MISSIONS / "track.yaml").read_text())
    doc["vehicles"]["base_port"] = base
    doc["duration"] = 120
    doc["vehicles"]["altitude"] = ALTITUDE_M  # a short descent keeps the test short
    path = tmp_path / "track.yaml"
    path.write_text(yaml.safe_dump(doc))
    sitl = _popen("sitl", str(path), "--base-port", str(base))
    fly = None
    observers = []
    try:
        assert sitl.stdout is not None and "real time" in sitl.stdout.readline()
        fly = _popen("fly", str(path), "--realtime", "--quiet", "--out", str(tmp_path / "run"))
        deadline = time.monotonic() + 90.0
        while not _formation_started(tmp_path / "run") and time.monotonic() < deadline:
            assert fly.poll() is None, fly.communicate()[1]
            time.sleep(0.1)
        assert _formation_started(tmp_path / "run"), "the formation never started"
        time.sleep(3.0)  # in the formation, in Offboard
        fly.send_signal(signal.SIGKILL)
        fly.wait(timeout=10)
        killed = time.monotonic()
        # The vehicles keep sending to the ports swarmctl listened on: listen there now, silently (a
        # listener that sent a HEARTBEAT would count as a ground station and stop the link-loss failsafe).
        observers = [mavlink_connection(f"udpin:127.0.0.1:{base + i}") for i in range(N)]
        held: dict[int, float] = {}
        landed: dict[int, float] = {}
        modes: dict[int, set[str]] = {i: set() for i in range(N)}
        while len(landed) < N and time.monotonic() - killed < LAND_WITHIN_S + 5.0:
            for i, conn in enumerate(observers):
                while (msg := conn.recv_match(blocking=False)) is not None:
                    now = time.monotonic() - killed
                    kind = msg.get_type()
                    if kind == "STATUSTEXT" and "failsafe activated" in msg.text.lower():  # PX4's only words
                        held.setdefault(i, now)
                    elif kind == "HEARTBEAT" and msg.autopilot == 12:
                        mode = cmds.px4_mode_name(msg.custom_mode)
                        modes[i].add(mode)
                        if mode in ("HOLD", "LAND"):
                            held.setdefault(i, now)
                        if not msg.base_mode & cmds.MAV_MODE_FLAG_SAFETY_ARMED and i in held:
                            landed.setdefault(i, now)
            time.sleep(0.01)
    finally:
        for conn in observers:
            conn.close()
        for proc in (fly, sitl):
            if proc is None:
                continue
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
            try:
                proc.communicate(timeout=20)  # also closes its pipes
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.communicate()
    assert sorted(held) == list(range(N)), (held, modes)
    assert max(held.values()) <= HOLD_WITHIN_S, held
    assert sorted(landed) == list(range(N)), (landed, modes)
    assert max(landed.values()) <= LAND_WITHIN_S, landed
    assert all("LAND" in m for m in modes.values()), modes  # the link-loss action, not a disarm in the air
