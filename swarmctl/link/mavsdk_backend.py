"""The MAVSDK link backend (``link: mavsdk``): arming, takeoff, Offboard and landing through MAVSDK 4.x.

A vehicle with this backend keeps its pymavlink :class:`~.mavlink_link.MavlinkLink` for everything
else: telemetry, health monitoring, the swarm dialect (UWB ranges, detections, lockstep steps), stream
and parameter configuration, and the setpoint stream. :class:`MavsdkLink` wraps that link and carries
a MAVSDK instance of its own (``mavsdk.asyncio`` plugins on the C++ core) as a second MAVLink component
of this process: system id 245 like swarmctl, component id :data:`MAVSDK_COMPID`, so the vehicle and
the tlog tell the two apart (swarmctl's own packets are 245:190).

MAVSDK has no socket here. It runs on a ``raw://`` connection: what the link receives from its
vehicle (already filtered to the vehicle's system id) is passed to MAVSDK, and the packets MAVSDK
wants to send are queued by its I/O thread and written by the link, on the link's transport, from
the thread that ticks the flight. So MAVSDK works over every transport the link has (UDP, TCP, a
serial port, the swarm's shared port), needs no port of its own, and its packets take a place in the
link's packet order that the flight decides:

* In lockstep, a step's SWARM_STEP_ACK waits until that step's MAVSDK calls are answered (the
  emulator answers at frozen time), so a command acts at the same instant as the pymavlink path's
  COMMAND_LONG would, and the flight stays deterministic. MAVSDK's own I/O thread writing to a socket
  of its own would not: with ``udpout://``, 334 of 3000 step acknowledgements reached the emulator
  before the setpoint handed to MAVSDK just before them (measured on this machine).
* Setpoints stay swarmctl's (``setpoints.py``: horizontal velocity or acceleration with PX4 holding
  the altitude, type masks 3523/3387, which MAVSDK's Offboard API cannot express), one per control
  tick. MAVSDK's Offboard plugin needs a setpoint before ``start()`` and then re-sends it every 50 ms
  of wall time on its own timer; those packets are dropped here (counted in ``mavsdk_stats``), so
  they can neither fight the formation's setpoints nor keep a vehicle swarmctl stopped commanding out
  of PX4's offboard-loss failsafe.

The flight sequence never blocks on MAVSDK: each action is a coroutine of ``mavsdk.asyncio``'s plugins
(``ActionAsync``, ``OffboardAsync`` on an asyncio ``System``; the raw connection itself is only in the
synchronous ``mavsdk.Mavsdk``) submitted to the loop of :class:`MavsdkService` (one background thread for
every vehicle), and the sequence polls the returned :class:`MavsdkCall` once per tick (:func:`wait_call`).
MAVSDK itself is imported on first use: it is the optional ``mavsdk`` extra.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import math
import os
import select
import threading
import time
from collections import deque
from collections.abc import Callable, Coroutine, Generator, Iterator, Sequence
from typing import TYPE_CHECKING, Any

from ..errors import CommandRejected, ConfigError, LinkError, LinkTimeout, SwarmctlError
from . import commands as cmds
from .base import GROUND_SYSID, LinkStats, MessageSpec
from .mavlink_link import MavlinkLink

if TYPE_CHECKING:
    from ..config.loader import LoadedMission

MAVSDK_COMPID = 25
"""MAVSDK's component id (MAV_COMP_ID_USER1, a private-use id): 245:25 next to swarmctl's 245:190."""
CALL_TIMEOUT_S = 10.0
"""Wall s a MAVSDK call may take before the sequence gives up (MAVSDK reports TIMEOUT itself after ~2 s
for a command, ~3 s for a parameter; a takeoff is both)."""
SETTLE_TIMEOUT_S = 2.5
"""Lockstep, wall s: longest wait for the step's MAVSDK calls before its acknowledgement goes anyway (below
the emulator's 3 s, after which it would stop waiting for swarmctl)."""
CLOSE_TIMEOUT_S = 5.0
"""Wall s :meth:`MavsdkService.close` waits for MAVSDK calls still running (each ends by MAVSDK's own
timeout)."""
FEED_PERIOD_S = 0.2
"""Wall s: longest a vehicle's messages wait before they are handed to MAVSDK while no call waits (MAVSDK
declares a vehicle lost after 3 s without a HEARTBEAT)."""
CONNECT_TIMEOUT_S = 30.0
"""Wall s for every MAVSDK instance to find its autopilot before the flight (the sequence's own connect
timeout)."""
CONNECT_QUIET_S = 0.3
"""Wall s without a new MAVSDK command before the connection counts as settled."""

MSG_SET_POSITION_TARGET_LOCAL_NED = 84
MSG_COMMAND_LONG = 76
MSG_COMMAND_ACK = 77
SWARM_DIALECT_IDS = (59010, 59050)
"""[first, last) message id of the swarm dialect (``swarmctl/mavlink/swarm.xml``, docs/sitl.md)."""
MSG_STEP_ACK = "SWARM_STEP_ACK"

_TIMEOUT_RESULTS = frozenset({"TIMEOUT", "NO_SYSTEM", "CONNECTION_ERROR"})
"""MAVSDK results that mean nothing came back (swarmctl's LinkTimeout); every other failure is a refusal."""

_log = logging.getLogger("swarmctl.mavsdk")
_log_routed = False


def link_backend(loaded: LoadedMission, index: int) -> str:
    """``pymavlink`` or ``mavsdk`` for vehicle ``index`` (from 0): its ``vehicles.fleet`` entry, else the
    mission's ``vehicles.link``, else its profile's ``link`` (the loader resolves that order)."""
    return loaded.fleet[index].link


def _route_mavsdk_log() -> None:
    """MAVSDK's log lines go to the ``swarmctl.mavsdk`` logger, not to the terminal (once per process)."""
    global _log_routed
    if _log_routed:
        return
    from mavsdk import LogLevel, log_subscribe

    levels = {
        LogLevel.DEBUG: logging.DEBUG,
        LogLevel.INFO: logging.INFO,
        LogLevel.WARN: logging.WARNING,
        LogLevel.ERROR: logging.ERROR,
    }

    def on_log(level: Any, message: str, file: str | None, line: int) -> bool:
        # MAVSDK warns about the subscription made before the raw connection, which is on purpose.
        expected = message.startswith("No raw connection available")
        _log.log(logging.DEBUG if expected else levels.get(level, logging.INFO), "%s", message)
        return True  # handled: MAVSDK prints nothing

    log_subscribe(on_log)
    _log_routed = True


def split_frames(data: bytes) -> Iterator[tuple[int, bytes]]:
    """(message id, packet) of every MAVLink 1 or 2 packet in ``data`` (MAVSDK hands over whole packets)."""
    i, end = 0, len(data)
    while i < end:
        magic = data[i]
        if magic == 0xFD and i + 10 <= end:
            n = 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)
            yield data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16, data[i : i + n]
        elif magic == 0xFE and i + 6 <= end:
            n = 8 + data[i + 1]
            yield data[i + 5], data[i : i + n]
        else:
            return  # not a packet start: MAVSDK never sends that
        i += n


class MavsdkService:
    """The asyncio loop every vehicle's MAVSDK calls run on, in one background thread.

    ``mavsdk.asyncio`` runs each blocking C++ call in the loop's default executor; ``workers`` threads
    let that many vehicles wait for their answers at once.
    """

    def __init__(self, workers: int = 8) -> None:
        self.loop = asyncio.new_event_loop()
        self._executor = concurrent.futures.ThreadPoolExecutor(max_workers=workers, thread_name_prefix="mavsdk-call")
        self.loop.set_default_executor(self._executor)
        self._thread = threading.Thread(target=self.loop.run_forever, name="mavsdk-loop", daemon=True)
        self._thread.start()
        self.closed = False

    def submit(self, coro: Coroutine[Any, Any, None]) -> concurrent.futures.Future[None]:
        """Run ``coro`` on the loop; the future completes with its outcome."""
        return asyncio.run_coroutine_threadsafe(coro, self.loop)

    def close(self) -> None:
        """Stop the loop and its worker threads. Close this before the links: a MAVSDK call still running
        in a worker must return (by its answer or MAVSDK's timeout) before its MAVSDK instance goes."""
        if self.closed:
            return
        self.closed = True
        done = threading.Event()

        def shut_down() -> None:
            self._executor.shutdown(wait=True, cancel_futures=True)
            done.set()

        threading.Thread(target=shut_down, name="mavsdk-close", daemon=True).start()
        done.wait(CLOSE_TIMEOUT_S)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(timeout=CLOSE_TIMEOUT_S)
        if not self._thread.is_alive():
            self.loop.close()


class MavsdkCall:
    """One MAVSDK action in flight, named by the MAV_CMD it sends (as the pymavlink path names it)."""

    def __init__(self, command: str, what: str, future: concurrent.futures.Future[None]) -> None:
        self.command = command
        self.what = what
        """The MAVSDK calls, e.g. ``Action.arm()``."""
        self.future = future

    def done(self) -> bool:
        return self.future.done()

    def error(self, vehicle: int, why: str = "") -> SwarmctlError | None:
        """The outcome of a finished call as swarmctl's error (None: it succeeded). ``why``: the vehicle's
        latest warning text, appended as the pymavlink path does."""
        try:
            self.future.result(timeout=0)
        except (concurrent.futures.CancelledError, concurrent.futures.TimeoutError):
            return LinkTimeout(f"{self.what} did not finish", vehicle=vehicle)
        except Exception as exc:
            result = getattr(getattr(exc, "result", None), "name", None)
            if result is None:
                return LinkError(f"{self.what} failed: {exc!r}", vehicle=vehicle)
            if result in _TIMEOUT_RESULTS:
                return LinkTimeout(f"no COMMAND_ACK for {self.command} ({self.what}: {result})", vehicle=vehicle)
            return CommandRejected(
                f"{self.command} refused: {result} (MAVSDK {self.what}){why}",
                vehicle=vehicle,
                command=self.command,
                result=result,
            )
        return None

    def cancel(self) -> None:
        self.future.cancel()


def wait_call(
    call: MavsdkCall, vehicle: int, now: Callable[[], float], why: Callable[[], str], timeout_s: float = CALL_TIMEOUT_S
) -> Generator[None, None, None]:
    """Yield once per tick until ``call`` is done (``now``: wall clock, s); raises what it failed with, or
    LinkTimeout after ``timeout_s``. Like the pymavlink path's command wait, the first check follows the
    first yield, so the outcome is seen at the same tick as a COMMAND_ACK would be."""
    start = now()
    while True:
        yield
        if call.done():
            err = call.error(vehicle, why())
            if err is not None:
                raise err
            return
        if now() - start > timeout_s:
            call.cancel()
            raise LinkTimeout(f"no answer to {call.what} within {timeout_s:g} s", vehicle=vehicle)


class MavsdkLink:
    """A vehicle's :class:`MavlinkLink` with a MAVSDK instance riding on it (see the module docstring).

    Parameters
    ----------
    inner
        The vehicle's pymavlink link; it keeps its system-id filter, tlog and signing.
    service
        The asyncio loop the MAVSDK calls run on.
    lockstep
        The flight is stepped by the emulator's SWARM_STEP: step acknowledgements wait for MAVSDK.
    compid
        MAVSDK's component id.
    """

    def __init__(
        self, inner: MavlinkLink, service: MavsdkService, *, lockstep: bool, compid: int = MAVSDK_COMPID
    ) -> None:
        from mavsdk import ComponentType, Configuration, Mavsdk

        _route_mavsdk_log()
        self.inner = inner
        self.service = service
        self.lockstep = lockstep
        self.compid = compid
        config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        config.system_id = GROUND_SYSID
        config.component_id = compid
        self._mavsdk = Mavsdk(config)
        self._outgoing: deque[bytes] = deque()
        """Bytes MAVSDK wants sent (appended by MAVSDK's I/O thread, taken by the flight's thread)."""
        # Before the connection: MAVSDK sends its first HEARTBEAT as soon as the connection exists.
        self._mavsdk.subscribe_raw_bytes_to_be_sent(self._outgoing.append)
        self._mavsdk.add_any_connection_with_handle("raw://")
        self._feed: list[bytes] = []
        """Packets of the vehicle not yet handed to MAVSDK."""
        self._next_feed = 0.0
        self._inbox: list[Any] = []
        """Messages drained while waiting for MAVSDK: handed to the telemetry by the next :meth:`drain`."""
        self._calls: list[MavsdkCall] = []
        self._system: Any = None
        self._action: Any = None
        self._offboard: Any = None
        self.commands_out = 0
        """COMMAND_LONGs MAVSDK sent."""
        self.acks_in = 0
        """COMMAND_ACKs addressed to MAVSDK that arrived."""
        self.mavsdk_stats = {"packets_out": 0, "setpoints_dropped": 0, "packets_in": 0}
        self._closed = False

    # ------------------------------------------------------------------ the Link protocol

    @property
    def sysid(self) -> int | None:  # type: ignore[override]
        return self.inner.sysid

    @sysid.setter
    def sysid(self, value: int | None) -> None:
        self.inner.sysid = value

    @property
    def stats(self) -> LinkStats:
        return self.inner.stats

    @property
    def tlog(self) -> Any:
        return self.inner.tlog

    @property
    def name(self) -> str:
        return f"{self.inner.name} (MAVSDK)"

    @property
    def transport(self) -> Any:
        """The inner link's transport (``fly`` batches the sends of links on one swarm network)."""
        return self.inner.transport

    def send(self, specs: Sequence[MessageSpec]) -> None:
        if self.lockstep and self._busy() and any(name == MSG_STEP_ACK for name, _ in specs):
            self._settle(SETTLE_TIMEOUT_S)
        self._pass()
        self._flush_mavsdk()  # what MAVSDK sent this tick goes before this tick's setpoints and step ack
        self.inner.send(specs)

    def drain(self) -> list[Any]:
        msgs = self._take(self.inner.drain())
        if self._inbox:
            msgs, self._inbox = self._inbox + msgs, []
        self._pass()
        self._flush_mavsdk()
        return msgs

    def fileno(self) -> int | None:
        return self.inner.fileno()

    def flush(self) -> None:
        self.inner.flush()

    def close(self) -> None:
        """Destroy the MAVSDK instance (close the :class:`MavsdkService` first) and close the inner link."""
        self.close_mavsdk()
        self.inner.close()

    def close_mavsdk(self) -> None:
        """Destroy the MAVSDK instance only (close the :class:`MavsdkService` first)."""
        if self._closed:
            return
        self._closed = True
        for call in self._calls:
            call.cancel()
        self._mavsdk.destroy()

    # ------------------------------------------------------------------ MAVSDK traffic

    def _take(self, msgs: list[Any]) -> list[Any]:
        """Pass the vehicle's messages to MAVSDK, but for the swarm dialect's (MAVSDK cannot decode them and
        would only spend time dropping them); count the COMMAND_ACKs that answer MAVSDK."""
        feed = self._feed
        for m in msgs:
            msgid = m.get_msgId()
            if SWARM_DIALECT_IDS[0] <= msgid < SWARM_DIALECT_IDS[1]:
                continue
            feed.append(m.get_msgbuf())
            if msgid == MSG_COMMAND_ACK and m.target_component == self.compid:
                self.acks_in += 1
        return msgs

    def _pass(self, now: bool = False) -> None:
        """Hand MAVSDK what arrived, in one go: at once with ``now`` or while a call waits for its answer,
        else at most every FEED_PERIOD_S (a hand-over costs ~60 us however little it carries, once per
        vehicle and tick it was a quarter of a lockstep tick's work)."""
        if not self._feed:
            return
        t = time.monotonic()
        if not now and t < self._next_feed and not self._busy():
            return
        self._next_feed = t + FEED_PERIOD_S
        self.mavsdk_stats["packets_in"] += len(self._feed)
        self._mavsdk.pass_received_raw_bytes(b"".join(self._feed))
        self._feed.clear()

    def _flush_mavsdk(self) -> None:
        """Send what MAVSDK queued, without its own setpoints (swarmctl streams those)."""
        if not self._outgoing:
            return
        packets: list[bytes] = []
        dropped = 0
        while self._outgoing:
            for msgid, packet in split_frames(self._outgoing.popleft()):
                if msgid == MSG_SET_POSITION_TARGET_LOCAL_NED:
                    dropped += 1
                    continue
                if msgid == MSG_COMMAND_LONG:
                    self.commands_out += 1
                packets.append(packet)
        self.mavsdk_stats["setpoints_dropped"] += dropped
        self.mavsdk_stats["packets_out"] += len(packets)
        self.inner.send_packets(packets)

    def _busy(self) -> bool:
        self._calls = [c for c in self._calls if not c.done()]
        return bool(self._calls)

    def pump(self, timeout_s: float) -> None:
        """Move MAVSDK's traffic for up to ``timeout_s`` (wall): send what it queued, wait for the vehicle,
        pass it on. What arrives is kept for the telemetry."""
        self._flush_mavsdk()
        fd = self.inner.fileno()
        if fd is not None and timeout_s > 0:
            select.select([fd], [], [], timeout_s)
        elif timeout_s > 0:
            time.sleep(timeout_s)
        self._inbox.extend(self._take(self.inner.drain()))
        self._pass(now=True)
        self._flush_mavsdk()

    def _settle(self, timeout_s: float) -> None:
        """Lockstep: pump until every MAVSDK call of this step is answered (or ``timeout_s`` passed)."""
        deadline = time.monotonic() + timeout_s
        while self._busy() and time.monotonic() < deadline:
            self.pump(0.002)
            os.sched_yield()  # MAVSDK's threads handle the answer meanwhile

    # ------------------------------------------------------------------ connection

    def discovered(self) -> bool:
        """MAVSDK knows the vehicle's autopilot (after its first HEARTBEAT reached MAVSDK)."""
        if self._system is None:
            for system in self._mavsdk.get_systems():
                if system.has_autopilot() and (self.sysid is None or system.get_system_id() == self.sysid):
                    self._attach(system)
                    break
        return self._system is not None

    def _attach(self, system: Any) -> None:
        from mavsdk.asyncio import System
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.offboard import OffboardAsync

        self._system = System(system)
        self._action = ActionAsync(self._system)
        self._offboard = OffboardAsync(self._system)

    def settled(self) -> bool:
        """Every command MAVSDK sent on its own (at discovery and plugin start) was answered."""
        return self._system is not None and self.acks_in >= self.commands_out

    # ------------------------------------------------------------------ actions

    def _call(self, command: int, what: str, coro: Coroutine[Any, Any, None]) -> MavsdkCall:
        if self._system is None:
            coro.close()
            raise LinkError("MAVSDK has not discovered the vehicle (connect first)")
        call = MavsdkCall(cmds.COMMAND_NAMES.get(command, str(command)), what, self.service.submit(coro))
        self._calls.append(call)
        return call

    def arm(self) -> MavsdkCall:
        """Action.arm() (with PX4's arming checks)."""
        return self._call(cmds.MAV_CMD_COMPONENT_ARM_DISARM, "Action.arm()", self._action.arm())

    def disarm(self) -> MavsdkCall:
        """Action.disarm() (PX4 refuses in the air)."""
        return self._call(cmds.MAV_CMD_COMPONENT_ARM_DISARM, "Action.disarm()", self._action.disarm())

    def takeoff(self, altitude_m: float) -> MavsdkCall:
        """Action.set_takeoff_altitude(``altitude_m`` above home, m: PX4's MIS_TAKEOFF_ALT), then
        Action.takeoff()."""
        action = self._action

        async def go() -> None:
            await action.set_takeoff_altitude(float(altitude_m))
            await action.takeoff()

        return self._call(cmds.MAV_CMD_NAV_TAKEOFF, "Action.takeoff()", go())

    def start_offboard(self, hold_ned: tuple[float, float, float] | None) -> MavsdkCall:
        """Offboard.set_position_ned(the hold point, local NED m) and Offboard.start(): the mode switch.

        The hold point only satisfies MAVSDK's rule that a setpoint be set before ``start()`` (None: the
        origin); the setpoints PX4 needs (fresh at the switch) are swarmctl's stream, and MAVSDK's re-sends
        are not sent."""
        from mavsdk.plugins.offboard import PositionNedYaw

        offboard = self._offboard
        n, e, d = hold_ned if hold_ned is not None else (0.0, 0.0, 0.0)
        hold = PositionNedYaw(float(n), float(e), float(d), 0.0)

        async def go() -> None:
            await offboard.set_position_ned(hold)
            await offboard.start()

        return self._call(cmds.MAV_CMD_DO_SET_MODE, "Offboard.start()", go())

    def land(self) -> MavsdkCall:
        """Action.land(): PX4's Land mode here."""
        return self._call(cmds.MAV_CMD_NAV_LAND, "Action.land()", self._action.land())


def connect_all(links: Sequence[MavsdkLink], timeout_s: float, vehicle_ids: Sequence[int] | None = None) -> None:
    """Block until MAVSDK discovered every link's vehicle and answered its own start-up commands (before the
    flight: the emulator then still runs on the wall clock, and MAVSDK's SET_MESSAGE_INTERVAL of
    EXTENDED_SYS_STATE lands before the sequence configures the streams). Raises LinkTimeout."""
    if not links:
        return
    deadline = time.monotonic() + timeout_s
    quiet_since = math.inf
    sent = -1
    while True:
        ready = [link.discovered() and link.settled() for link in links]
        total = sum(link.commands_out for link in links)
        if total != sent:
            sent, quiet_since = total, time.monotonic()
        if all(ready) and time.monotonic() - quiet_since >= CONNECT_QUIET_S:
            return
        if time.monotonic() > deadline:
            k = ready.index(False) if not all(ready) else 0
            vid = vehicle_ids[k] if vehicle_ids is not None else k + 1
            what = "did not discover the autopilot" if not links[k].discovered() else "got no answer to its requests"
            raise LinkTimeout(f"MAVSDK {what} within {timeout_s:g} s", vehicle=vid)
        for link in links:
            link.pump(0.01 / len(links))


def attach(
    loaded: LoadedMission, links: Sequence[Any], *, lockstep: bool, timeout_s: float = CONNECT_TIMEOUT_S
) -> tuple[list[Any], Callable[[], None]]:
    """``swarmctl fly``'s links with MAVSDK riding on those of the vehicles with ``link: mavsdk``
    (:func:`link_backend`), connected (:func:`connect_all`), and what closes MAVSDK again (the service, then
    the instances; the pymavlink links stay open for their own closers).

    Raises ConfigError for a vehicle MAVSDK cannot drive here (an ArduPilot profile, a link that is not
    MAVLink), LinkError when mavsdk is not installed and LinkTimeout when a MAVSDK instance finds no
    autopilot within ``timeout_s`` (wall)."""
    use = [link_backend(loaded, i) == "mavsdk" for i in range(len(links))]
    if not any(use):
        return list(links), lambda: None
    for i, (link, on) in enumerate(zip(links, use, strict=True)):
        # The loader refuses link: mavsdk for ArduPilot and Crazyflie profiles; this is the link's own side.
        if on and not isinstance(link, MavlinkLink):
            raise ConfigError(
                f"vehicle {i + 1}: link: mavsdk drives PX4 vehicles over MAVLink (use link: pymavlink)",
                source=str(loaded.path),
                key="vehicles.link",
            )
    try:
        import mavsdk as _  # noqa: F401
    except ImportError:
        raise LinkError("link: mavsdk needs MAVSDK-Python 4.x: pip install 'swarmctl[mavsdk]'") from None
    service = MavsdkService(workers=max(4, min(32, sum(use) + 2)))
    out = [MavsdkLink(link, service, lockstep=lockstep) if on else link for link, on in zip(links, use, strict=True)]
    ours = [link for link in out if isinstance(link, MavsdkLink)]

    def close() -> None:
        service.close()
        for link in ours:
            link.close_mavsdk()

    try:
        connect_all(ours, timeout_s, [i + 1 for i, on in enumerate(use) if on])
    except BaseException:
        close()
        raise
    return out, close
