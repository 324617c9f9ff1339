"""The entry points: ``python -m sitl.mavlink`` and :func:`sitl.mavlink.serve`."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

from sitl.mavlink import ClockMode, EmulatorConfig, PortLayout, serve
from sitl.mavlink.client import LockstepResponder, MavClient

REPO = Path(__file__).resolve().parents[2]


def test_module_entry_point_prints_urls_and_serves(ports: PortLayout) -> None:
    base = ports.api_remote_base
    with MavClient(("127.0.0.1", base + 40), listen=("127.0.0.1", base + 1)) as client:
        env = dict(os.environ, PYTHONPATH=str(REPO))
        proc = subprocess.run(
            [
                sys.executable,
                "-m",
                "sitl.mavlink",
                "--vehicles",
                "2",
                "--base-port",
                str(base),
                "--duration",
                "2.5",
            ],
            capture_output=True,
            text=True,
            timeout=30,
            env=env,
            cwd=REPO,
        )
        assert proc.returncode == 0, proc.stderr
        msgs = client.drain()
    lines = [line for line in proc.stdout.splitlines() if line.startswith("vehicle ")]
    assert len(lines) == 2
    assert f"udpin://127.0.0.1:{base + 1}" in lines[1] and f"udpin:127.0.0.1:{base + 1}" in lines[1]
    assert any(m.name == "HEARTBEAT" and m.sysid == 2 for m in msgs)


def test_serve_lockstep_paces_idle_and_races_with_a_client(ports: PortLayout) -> None:
    config = EmulatorConfig.grid(1, ports=ports, clock=ClockMode.LOCKSTEP)
    stop = threading.Event()
    lines: list[str] = []
    result: list[float] = []

    def target() -> None:
        emu = serve(config, stop_event=stop, out=lines.append)
        result.append(emu.time_s)

    thread = threading.Thread(target=target)
    client = MavClient((ports.bind_host, ports.api_bind(0)), listen=("127.0.0.1", ports.api_remote(0)))
    try:
        thread.start()
        time.sleep(1.0)  # no client: the world follows the wall clock
        steps = [m.fields["step"] for m in client.drain() if m.name == "SWARM_STEP"]
        assert 6 <= max(steps) <= 14
        responder = LockstepResponder(client, target_system=1).start()
        time.sleep(1.0)
        responder.stop()
    finally:
        stop.set()
        thread.join(timeout=10)
        client.close()
    assert result and result[0] > 4.0  # with a fast client it ran ahead of real time
    assert any("udpin://" in line for line in lines)
