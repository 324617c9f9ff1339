"""Fixtures for the emulator tests: private UDP port blocks and emulators that are always closed."""

from __future__ import annotations

import itertools
import os
import socket
from collections.abc import Callable, Iterator
from typing import Any

import pytest

from sitl.mavlink import Emulator, EmulatorConfig, PortLayout
from sitl.mavlink.client import MavClient
from sitl.mavlink.sensing import SwarmSensorProvider

BLOCK = 64  # ports per test: 16 client ports, 16 API binds, 16 GCS binds, 1 GCS port
MAX_VEHICLES = 16
# Private range well away from PX4 (14xxx/18xxx) and the usual ephemeral range (32768+).
_FIRST, _LAST = 20000, 32000
_blocks = itertools.count((os.getpid() * 7) % ((_LAST - _FIRST) // BLOCK))


def _block_is_free(base: int) -> bool:
    socks = []
    try:
        for port in range(base, base + BLOCK):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            socks.append(s)
            s.bind(("127.0.0.1", port))
        return True
    except OSError:
        return False
    finally:
        for s in socks:
            s.close()


@pytest.fixture
def ports() -> PortLayout:
    """A port layout no other test (or PX4 on this host) uses; clients listen on api_remote_base+i."""
    n_blocks = (_LAST - _FIRST) // BLOCK
    for _ in range(n_blocks):
        base = _FIRST + (next(_blocks) % n_blocks) * BLOCK
        if _block_is_free(base):
            return PortLayout(
                api_remote_base=base,
                api_bind_base=base + MAX_VEHICLES,
                gcs_bind_base=base + 2 * MAX_VEHICLES,
                gcs_remote_port=base + 3 * MAX_VEHICLES,
            )
    raise RuntimeError("no free UDP port block")


@pytest.fixture
def make_emulator(ports: PortLayout) -> Iterator[Callable[..., Emulator]]:
    """Factory ``make_emulator(spawn, sensors=None, **config)``; every emulator is closed afterwards."""
    made: list[Emulator] = []

    def make(
        spawn: Any = ((0.0, 0.0),), sensors: SwarmSensorProvider | None = None, **kwargs: Any
    ) -> Emulator:
        kwargs.setdefault("ports", ports)
        emu = Emulator(EmulatorConfig(spawn_world=spawn, **kwargs), sensors)
        made.append(emu)
        return emu

    yield make
    for emu in made:
        emu.close()


@pytest.fixture
def make_client(ports: PortLayout) -> Iterator[Callable[..., MavClient]]:
    """Factory ``make_client(vehicle=0, sysid=245, compid=190, listen_default=True)``.

    With ``listen_default`` the client binds the vehicle's remote port (where the emulator sends
    telemetry, like MAVSDK's udpin); otherwise an ephemeral port (it is answered as a peer).
    """
    made: list[MavClient] = []

    def make(vehicle: int = 0, sysid: int = 245, compid: int = 190, listen_default: bool = True) -> MavClient:
        listen = ("127.0.0.1", ports.api_remote(vehicle) if listen_default else 0)
        client = MavClient(
            (ports.bind_host, ports.api_bind(vehicle)), listen=listen, sysid=sysid, compid=compid
        )
        made.append(client)
        return client

    yield make
    for client in made:
        client.close()
