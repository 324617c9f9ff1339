"""A UDP relay between a vehicle's firmware and swarmctl that can cut the link, as a radio that fades does.

The firmware sends to the relay's port (where swarmctl would listen); the relay forwards each datagram to
swarmctl's port and sends swarmctl's datagrams back to where the firmware sent from. ``cut(up, down)`` drops
the datagrams one way or both until ``restore()``: ``up`` is swarmctl to the vehicle (its setpoints, commands
and heartbeats), ``down`` the vehicle to swarmctl. Loopback only; the thread stops with :meth:`close`.
"""

from __future__ import annotations

import selectors
import socket
import threading


class Relay:
    """Firmware at ``vehicle_port`` (the port it sends to) <-> swarmctl at ``ground_port`` (loopback)."""

    def __init__(self, vehicle_port: int, ground_port: int) -> None:
        self.vehicle_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.vehicle_side.bind(("127.0.0.1", vehicle_port))
        self.ground_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.ground_side.bind(("127.0.0.1", 0))
        self.ground = ("127.0.0.1", ground_port)
        self.vehicle: tuple[str, int] | None = None
        self.up_cut = self.down_cut = False
        self.dropped = {"up": 0, "down": 0}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"relay-{vehicle_port}", daemon=True)
        self._thread.start()

    def cut(self, up: bool = True, down: bool = True) -> None:
        self.up_cut, self.down_cut = up, down

    def restore(self) -> None:
        self.up_cut = self.down_cut = False

    def _run(self) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self.vehicle_side, selectors.EVENT_READ, "down")
        sel.register(self.ground_side, selectors.EVENT_READ, "up")
        while not self._stop.is_set():
            for key, _ in sel.select(0.1):
                sock: socket.socket = key.fileobj  # type: ignore[assignment]
                try:
                    data, addr = sock.recvfrom(65535)
                except OSError:
                    continue
                if key.data == "down":
                    self.vehicle = addr
                    if self.down_cut:
                        self.dropped["down"] += 1
                    else:
                        self.ground_side.sendto(data, self.ground)
                elif self.vehicle is not None:
                    if self.up_cut:
                        self.dropped["up"] += 1
                    else:
                        self.vehicle_side.sendto(data, self.vehicle)
        sel.close()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.vehicle_side.close()
        self.ground_side.close()
