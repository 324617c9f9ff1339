"""``swarmctl agent``: N separate OS processes (one agent each) and one ``swarmctl sitl``, all on loopback.

In lockstep they fly ``track.yaml`` to exactly the metrics of ``swarmctl fly`` with the same seed; an agent
killed mid-flight leaves its vehicle to its own failsafes while the other three re-form; in real time
they keep the 10 Hz loop.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from swarmctl.config import load_mission
from swarmctl.core.pattern import spread_error
from swarmctl.runtime.fly import run_fly
from tests.conftest import MISSIONS, ROOT, free_port_block

N = 4


class Swarm:
    """One ``swarmctl sitl`` and N ``swarmctl agent`` processes on private loopback ports."""

    def __init__(self, tmp: Path, *, realtime: bool = False, **mission: Any) -> None:
        doc = yaml.safe_load((MISSIONS / "track.yaml").read_text())
        doc.update(mission)
        doc.setdefault("comms", {})["mesh"] = {"base_port": free_port_block(N)}
        self.mission = tmp / "mission.yaml"
        self.mission.write_text(yaml.safe_dump(doc))
        self.run = tmp / "run"
        self.base = free_port_block(N)
        self.realtime = realtime
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.logs = [open(tmp / name, "w") for name in ("sitl.log", *(f"agent{k}.log" for k in range(1, N + 1)))]  # noqa: SIM115
        cmd = [sys.executable, "-m", "swarmctl"]
        clock = [] if realtime else ["--lockstep"]
        self.sitl = subprocess.Popen([*cmd, "sitl", str(self.mission), "--base-port", str(self.base), *clock,
                                      "--truth", str(self.run / "sitl" / "truth.npz")], cwd=ROOT, env=env,
                                     stdout=subprocess.DEVNULL, stderr=self.logs[0])
        self.agents = {
            k: subprocess.Popen([*cmd, "agent", str(self.mission), "--vehicle", str(k), "--out", str(self.run),
                                 "--autopilot", f"udpin:127.0.0.1:{self.base + k - 1}", "--quiet",
                                 *(["--realtime"] if realtime else [])],
                                cwd=ROOT, env=env, stderr=self.logs[k])
            for k in range(1, N + 1)
        }

    def steps(self, k: int) -> int:
        try:
            return int(json.loads((self.run / f"agent-{k}" / "part.json").read_text())["steps"])
        except (OSError, ValueError, KeyError):
            return 0

    def finish(self, timeout_s: float = 240.0) -> dict[int, int]:
        """Wait for the agents, stop the emulator (it writes the truth), merge the parts; returns exit codes."""
        deadline = time.monotonic() + timeout_s
        codes = {k: p.wait(max(1.0, deadline - time.monotonic())) for k, p in self.agents.items()}
        self.sitl.send_signal(signal.SIGTERM)
        self.sitl.wait(30)
        report = subprocess.run([sys.executable, "-m", "swarmctl", "report", str(self.run), "--json",
                                 "--no-figures"], cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert report.returncode == 0, report.stderr
        self.metrics = json.loads(report.stdout)
        return codes

    def kill(self) -> None:
        for p in [*self.agents.values(), self.sitl]:
            if p.poll() is None:
                p.kill()
                p.wait()
        for log in self.logs:
            log.close()


@pytest.fixture
def swarm(tmp_path: Path) -> Any:
    made: list[Swarm] = []

    def start(**kw: Any) -> Swarm:
        made.append(Swarm(tmp_path, **kw))
        return made[-1]

    yield start
    for s in made:
        s.kill()


@pytest.mark.slow
def test_four_agent_processes_fly_track_to_the_metrics_of_fly(swarm: Any, tmp_path: Path) -> None:
    s = swarm()
    assert s.finish() == {1: 0, 2: 0, 3: 0, 4: 0}
    m = s.metrics
    assert m["ground_truth"] and m["flight"]["completed"] and m["flight"]["formation_steps"] == 1500
    assert m["flight"]["target_clock_offset_steps"] == [0] and m["flight"]["visibility_mismatches"] == 0
    e = m["errors"]
    # The bounds of tests/runtime/test_fly.py ...
    assert e["tracking"]["tail_mean"] < 0.1 and e["formation"]["tail_mean"] < 0.35
    assert e["relative_localization"]["tail_mean"] < 0.4 and e["target_position"]["tail_mean"] < 0.25
    assert m["tail_min_separation_m"] > 4.0 and m["phase_spread_error_rad"] < 1e-3
    for k in range(1, N + 1):
        part = m["agents"][str(k)]
        assert part["completed"] and part["mesh"]["rejected_signing"] == 0 and part["mesh"]["silent"] == []
        assert part["bus"]["delivered"] == part["bus"]["sent"]  # every neighbour message of every step
    # ... and, in lockstep, exactly the numbers of one process flying every vehicle (the tolerance is 0).
    fly = run_fly(load_mission(s.mission), tmp_path / "fly").metrics
    for name, err in e.items():
        for stat in ("final", "tail_mean", "tail_max", "settle_s"):
            assert err[stat] == fly["errors"][name][stat], (name, stat, err[stat], fly["errors"][name][stat])
    assert m["min_separation_m"] == fly["min_separation_m"]


@pytest.mark.slow
def test_a_killed_agent_leaves_its_vehicle_to_its_failsafes_and_the_others_re_form(swarm: Any) -> None:
    # 120 s: the kill lands 30 s into the formation or somewhat later (the agents run on while we poll), and the
    # three left need about 30 s to re-spread around the collision term; the tail (the last 30 s) starts after.
    s = swarm(duration=120.0)
    deadline = time.monotonic() + 180
    while s.steps(3) < 300 and time.monotonic() < deadline:  # 30 s into the formation
        time.sleep(0.2)
    assert s.steps(3) >= 300
    s.agents[3].kill()
    codes = s.finish()
    assert codes[3] == -signal.SIGKILL and codes[1] == codes[2] == codes[4] == 0
    m = s.metrics
    agents = m["agents"]
    assert not agents["3"]["finished"] and 300 <= agents["3"]["steps"] < 900
    for k in ("1", "2", "4"):
        assert agents[k]["completed"] and agents[k]["steps"] == 1200
        assert agents[k]["mesh"]["silent"] == [3]  # its neighbours, and vehicle 1 through its bypass edge
    run = s.run
    header = (run / "timeseries.csv").read_text().splitlines()[0].split(",")
    table = np.loadtxt(run / "timeseries.csv", delimiter=",", skiprows=1)
    col = {name: i for i, name in enumerate(header)}
    alive3 = table[:, col["v3_alive"]]
    killed = int(np.argmin(alive3 > 0.5))
    assert 300 <= killed < 900 and not alive3[killed:].any()
    print(f"vehicle 3 killed at step {killed}")
    # Vehicle 3 failed safe on its own: PX4's offboard loss (Hold), then the lost ground link (Land).
    truth = np.load(run / "sitl" / "truth.npz")
    assert -truth["p"][-1, 2, 2] < 0.5, "vehicle 3 did not land"
    # The other three closed the formation: tail errors over the vehicles still flying, and an even
    # three-way spread of their phases.
    e = m["errors"]
    assert e["formation"]["tail_mean"] < 0.5 and e["tracking"]["tail_mean"] < 0.15, json.dumps(e)
    theta = [table[-1, col[f"v{k}_theta"]] for k in (1, 2, 4)]
    assert spread_error(np.array(theta)) < 0.05
    assert m["tail_min_separation_m"] > 2.0


@pytest.mark.realtime
@pytest.mark.slow
def test_agents_in_real_time_keep_the_10_hz_loop(swarm: Any) -> None:
    vehicles = {**yaml.safe_load((MISSIONS / "track.yaml").read_text())["vehicles"], "altitude": 3.0}
    s = swarm(realtime=True, duration=15.0, vehicles=vehicles)  # a short climb and landing in real time
    assert s.finish() == {1: 0, 2: 0, 3: 0, 4: 0}
    m = s.metrics
    assert m["flight"]["completed"] and m["flight"]["formation_steps"] == 150
    # One epoch grid: every agent's step k is the same emulator step (the truth lines up within a step).
    starts = {int(np.load(s.run / f"agent-{k}" / "record.npz")["epochs"][0]) for k in range(1, N + 1)}
    assert len(starts) == 1, starts
    # The emulator's world starts once all are in Offboard, the formation FORMATION_LEAD_S after the switch.
    assert all(0 <= o <= 3 for o in m["flight"]["target_clock_offset_steps"]), m["flight"]
    for k in range(1, N + 1):
        part = m["agents"][str(k)]
        # Real time: a neighbour's message may miss the wait now and then; nearly all arrive in their step.
        assert part["bus"]["delivered"] >= 0.95 * part["bus"]["sent"], part
        late = part["loop"]["formation"]
        assert late["later_than_period"] == 0 and late["p99_late_s"] <= 0.020, part["loop"]


def test_a_local_sensor_feed_joins_the_autopilot_link() -> None:
    """``vehicles.fleet[].feed``: a UWB module's or camera's bridge sends the dialect's messages with the
    vehicle's system id to a local port; the agent's link drains them with the autopilot's."""
    from swarmctl.link.feed import WithFeed
    from swarmctl.link.mavlink_link import open_link

    base = free_port_block(2)
    autopilot = open_link(f"udpin:127.0.0.1:{base}", sysid=2)
    feed = open_link(f"udpin:127.0.0.1:{base + 1}", sysid=2)
    bridge = open_link(f"udpout:127.0.0.1:{base + 1}", source=(2, 158))  # the vehicle's id, a peripheral's
    stranger = open_link(f"udpout:127.0.0.1:{base + 1}", source=(9, 158))
    link = WithFeed(autopilot, feed)
    try:
        detection = ("TARGET_DETECTION", {"time_usec": 5, "x": 1.0, "y": 2.0, "z": 3.0, "position_std": 0.1,
                                          "flags": 1})
        bridge.send([detection])
        stranger.send([detection])
        got: list = []
        deadline = time.monotonic() + 2.0
        while not got and time.monotonic() < deadline:
            time.sleep(0.02)
            got = link.drain()
        assert [(m.get_type(), m.get_srcSystem(), m.y) for m in got] == [("TARGET_DETECTION", 2, 2.0)]
        assert link.sysid == 2 and link.fileno() == autopilot.fileno()
    finally:
        for x in (link, bridge, stranger):
            x.close()
