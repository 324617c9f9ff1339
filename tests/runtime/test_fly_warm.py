"""Nothing compiles once a flight has started: what the ground and the emulator's sensors compile with numba
is loaded before the vehicles need their setpoints.

A cold numba cache (a fresh install, a fresh CI clone) compiles each kernel at its first call, for seconds:
in a real-time flight the first formation step once took 1.8 s and every vehicle's Offboard failsafe fired
(the Crazyflie lab flight failed in CI that way). Each test runs in a fresh interpreter, where no kernel is
loaded yet, so a kernel first called in flight shows up as a dispatcher that gained an overload after the
warm-ups, whether the cache is warm or cold.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from swarmctl.runtime.fly import LOADING_PHASE
from tests.conftest import MISSIONS, ROOT

pytest.importorskip("numba")

_OVERLOADS = '''
import json, sys
from numba.core.registry import CPUDispatcher

def overloads():
    """Compiled signatures per numba function of the swarmctl and sitl modules loaded in this process
    (found in the modules: fly freezes the garbage collector's view of objects during a flight)."""
    out = {}
    for name, module in list(sys.modules.items()):
        if name.split(".")[0] in ("swarmctl", "sitl"):
            for attr, d in list(vars(module).items()):
                if isinstance(d, CPUDispatcher):
                    out[f"{name}.{attr}"] = len(d.overloads)
    return out

def gained(before, after):
    return {k: v - before.get(k, 0) for k, v in after.items() if v > before.get(k, 0)}
'''

_FLY = _OVERLOADS + '''
from pathlib import Path
from swarmctl.runtime import flight
from swarmctl.runtime.fly import run_fly
from swarmctl.config import load_mission

seen = {}
event = flight.Flight.event

def watch(self, name, vehicle=None, **extra):
    if name == "formation_start":
        seen["start"] = overloads()
    elif name == "land" and "end" not in seen:
        seen["end"] = overloads()
    return event(self, name, vehicle, **extra)

flight.Flight.event = watch
phases = []
r = run_fly(load_mission(sys.argv[1]), Path(sys.argv[2]), progress=lambda st: phases.append(st.phase))
print(json.dumps({"error": str(r.error) if r.error else None, "steps": r.metrics["flight"]["formation_steps"],
                  "first_phase": phases[0],
                  "loaded": sum(seen["start"].values()), "in_flight": gained(seen["start"], seen["end"])}))
'''

_SENSE = _OVERLOADS + '''
import numpy as np
from sitl.mavlink.sensing import obstacle_distances
from sitl.mavlink.world_sensors import WorldSensors
from swarmctl.config import load_mission

lm = load_mission(sys.argv[1])
ws = WorldSensors(lm.mission, lm.profile)
ws.warm_up()
start = overloads()
rng = np.random.default_rng(3)
for step in range(30):
    frame = ws.sense(step, np.column_stack([rng.uniform(-2, 2, (ws.n, 2)), np.full(ws.n, -1.0)]))
    if frame.proximity is not None:
        obstacle_distances(frame.proximity, int(frame.proximity_reach * 100))
print(json.dumps({"loaded": sum(start.values()), "in_flight": gained(start, overloads())}))
'''


def _run(script: str, *args: str) -> dict[str, object]:
    done = subprocess.run([sys.executable, "-c", script, *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("name", ["lab_crazyflie", "track"])
def test_the_ground_compiles_nothing_in_flight(name: str, tmp_path: Path) -> None:
    out = _run(_FLY, str(MISSIONS / f"{name}.yaml"), str(tmp_path / "run"))
    assert out["error"] is None and out["steps"] > 0, out
    assert out["loaded"] > 0  # the compiled engine and the intake were loaded before the formation
    assert out["first_phase"] == LOADING_PHASE  # and the wait for them was announced
    assert out["in_flight"] == {}, out


def test_the_emulators_sensors_compile_nothing_after_their_warm_up() -> None:
    out = _run(_SENSE, str(MISSIONS / "lab_crazyflie.yaml"))
    assert out["loaded"] > 0
    assert out["in_flight"] == {}, out
