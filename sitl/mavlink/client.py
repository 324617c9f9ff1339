"""A minimal MAVLink 2 UDP client for scripts and tests, plus a reference lockstep responder.

It speaks the swarmctl dialect through the emulator's own codec: no pymavlink object per message
and no process-global dialect state (unlike ``mavutil``), so several clients with different
sysids can live in one process.
"""

from __future__ import annotations

import select
import socket
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from sitl.mavlink.codec import Codec, Inbound
from swarmctl.mavlink import dialect as swarm_dialect


class MavClient:
    """UDP endpoint that listens on ``listen`` and sends to ``vehicle`` (an emulator link).

    Messages are sent with ``sysid``/``compid`` as source; ``recv`` returns everything decoded from
    the datagrams that arrived.
    """

    def __init__(
        self,
        vehicle: tuple[str, int],
        listen: tuple[str, int] = ("127.0.0.1", 0),
        sysid: int = 245,
        compid: int = 190,
    ) -> None:
        self.vehicle = vehicle
        self.sysid = sysid
        self.compid = compid
        self.codec = Codec(swarm_dialect.load())
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.sock.bind(listen)
        self.sock.setblocking(False)
        self._seq = 0

    @property
    def port(self) -> int:
        return int(self.sock.getsockname()[1])

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> MavClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def packet(
        self, name: str, /, sysid: int | None = None, compid: int | None = None, **fields: Any
    ) -> bytes:
        """Encode one message (source ids default to the client's)."""
        pkt = self.codec.frame_one(
            name,
            self._seq & 0xFF,
            self.sysid if sysid is None else sysid,
            self.compid if compid is None else compid,
            **fields,
        )
        self._seq += 1
        return pkt

    def send(self, name: str, /, sysid: int | None = None, compid: int | None = None, **fields: Any) -> None:
        """Send one message to the vehicle."""
        self.sock.sendto(self.packet(name, sysid=sysid, compid=compid, **fields), self.vehicle)

    def command_long(
        self, target: int, command: int, *params: float, target_component: int = 1, **kw: Any
    ) -> None:
        """COMMAND_LONG with up to 7 params (missing ones NaN, as MAVSDK sends them)."""
        p = list(params) + [float("nan")] * (7 - len(params))
        self.send(
            "COMMAND_LONG",
            target_system=target,
            target_component=target_component,
            command=command,
            confirmation=kw.pop("confirmation", 0),
            **{f"param{k + 1}": p[k] for k in range(7)},
            **kw,
        )

    def recv(self, timeout: float = 0.0) -> list[Inbound]:
        """Everything that arrives within ``timeout`` s (returns early once data stopped coming)."""
        out: list[Inbound] = []
        end = time.monotonic() + timeout
        while True:
            got = False
            while True:
                try:
                    data = self.sock.recv(65535)
                except (BlockingIOError, InterruptedError):
                    break
                out.extend(self.codec.parse(data))
                got = True
            remaining = end - time.monotonic()
            if remaining <= 0 or (got and out):
                return out
            select.select([self.sock], [], [], remaining)

    def drain(self) -> list[Inbound]:
        """Everything already queued in the socket, without waiting."""
        out: list[Inbound] = []
        while True:
            try:
                data = self.sock.recv(65535)
            except (BlockingIOError, InterruptedError):
                return out
            out.extend(self.codec.parse(data))

    def wait_for(
        self,
        name: str,
        timeout: float = 2.0,
        pred: Callable[[Inbound], bool] | None = None,
        pump: Callable[[], None] | None = None,
    ) -> Inbound:
        """First message called ``name`` (satisfying ``pred``) within ``timeout`` wall s.

        ``pump`` is called between reads, e.g. ``lambda: emu.poll(0.01)`` when the emulator runs in
        the caller's thread. Raises TimeoutError.
        """
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if pump is not None:
                pump()
            for msg in self.recv(0.0 if pump is not None else min(0.05, max(0.0, end - time.monotonic()))):
                if msg.name == name and (pred is None or pred(msg)):
                    return msg
        raise TimeoutError(f"no {name} within {timeout} s")


class LockstepResponder:
    """Background thread answering SWARM_STEP(k) with SWARM_STEP_ACK(k) after ``delay_s``.

    Reference implementation of the client side of the handshake (docs/sitl.md): it registers by
    sending SWARM_STEP_ACK(0) and then acknowledges each step it receives; ``on_step`` (if given)
    runs before each acknowledgement with the step number and the messages received for it.
    """

    def __init__(
        self,
        client: MavClient,
        target_system: int,
        delay_s: float = 0.0,
        on_step: Callable[[int, list[Inbound]], None] | None = None,
    ) -> None:
        self.client = client
        self.target_system = target_system
        self.delay_s = delay_s
        self.on_step = on_step
        self.steps: list[int] = []
        self.ack_wall: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="lockstep-responder")

    def start(self) -> LockstepResponder:
        self.ack(0)
        self._thread.start()
        return self

    def ack(self, step: int) -> None:
        self.client.send("SWARM_STEP_ACK", step=step, target_system=self.target_system, target_component=1)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)

    def _run(self) -> None:
        pending: list[Inbound] = []
        last = 0
        while not self._stop.is_set():
            for msg in self.client.recv(0.05):
                if msg.name != "SWARM_STEP":
                    pending.append(msg)
                    continue
                k = int(msg.fields["step"])
                if k <= last:
                    self.ack(last)  # a repeated SWARM_STEP: our ack got lost, send it again
                    continue
                if self.on_step is not None:
                    self.on_step(k, pending)
                pending = []
                if self.delay_s > 0:
                    time.sleep(self.delay_s)
                self.steps.append(k)
                self.ack_wall.append(time.monotonic())
                self.ack(k)
                last = k


def positions(msgs: list[Inbound], name: str = "LOCAL_POSITION_NED") -> np.ndarray:
    """(m,3) x/y/z of all messages called ``name``."""
    rows = [(m.fields["x"], m.fields["y"], m.fields["z"]) for m in msgs if m.name == name]
    return np.array(rows, dtype=np.float64).reshape(-1, 3)
