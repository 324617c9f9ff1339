"""Start and stop real autopilot SITL firmware for tests: PX4 SITL with SIH, and ArduCopter SITL.

The builds live in ``<repo>/../shared/autopilots`` (``SWARMCTL_AUTOPILOTS`` overrides the path); its README gives
the start commands and ports. Both run in real time only, each instance takes about 20 % of a core, and neither
stops by itself: every instance started here runs in its own session (process group) and :meth:`stop` ends the
group (SIGTERM, then SIGKILL after 3 s). :func:`fleet` always stops what it started.

Ports are private, on 127.0.0.1, and chosen by test-binding them. The search starts at ``SWARMCTL_FW_PORT_BASE``
(default 20000), shifted by 1000 per pytest-xdist worker so that two workers rarely test the same ports:

* PX4: one ``PX4_PORT_OFFSET`` per fleet, from the base in steps of 100, such that every UDP port of the fleet's
  instances is free (PX4 binds 14580/18570/19450/14280/13030 + o + i and sends to 14540/14550/19410/14030/13280).
* ArduCopter: SERIAL0 is a UDP *client* of a port the controller binds, picked in ``[base, base + 12000)``; the
  instance number ``-I`` is picked so that its TCP ports 5760..5763 + 10 I and its RC input UDP 5501 + 10 I are free.

Host-wide limits: PX4's instance index (``-i``, hence MAV_SYS_ID = index + 1) takes ``/tmp/px4_lock-<index>`` and
``/tmp/px4-sock-<index>``, so two PX4 processes with the same index cannot run on one host at the same time, whatever
their port offsets; :func:`start_px4` refuses with an error naming the lock file. PX4 indices above 9 share one API
port upstream (14549 + o), so an index must be 0..9.

ArduCopter and the controller: ArduCopter sends to its SERIAL0 port from the start, so bind the port first
(``udpin:127.0.0.1:<port>``), then start the firmware, to see its first messages: choose the port with
:func:`pick_udp_ports`, open the connection, then call :func:`start_arducopter` with that port. A listener bound later
still gets the 1 Hz HEARTBEAT. Readiness of a vehicle is a HEARTBEAT on its link, which the caller checks;
:func:`wait_ready` only waits for the firmware's own "up" log line.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import math
import os
import signal
import socket
import subprocess
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

FirmwareKind = Literal["px4", "arducopter"]
Home = tuple[float, float, float]
"""Latitude (deg), longitude (deg), altitude AMSL (m)."""

PX4_HOME: Home = (47.397742, 8.545594, 488.0)
ARDUCOPTER_HOME: Home = (-35.363261, 149.165230, 584.0)
HOME_SPACING_M = 3.0
"""The homes of a fleet's vehicles are this far apart, eastwards, by index."""

PX4_READY_LINE = "Ready for takeoff!"
PX4_MAX_INDEX = 9
GRACE_S = 3.0

_ROOT_ENV = "SWARMCTL_AUTOPILOTS"
_PORT_BASE_ENV = "SWARMCTL_FW_PORT_BASE"
_DEFAULT_PORT_BASE = 20000
_PX4_OFFSET_STEP = 100
_PX4_MAX_PORT = 19450  # the highest per-instance base port; + offset + index must stay below 65536
_UDP_SPAN = 12000  # ArduCopter SERIAL0 ports: [base, base + _UDP_SPAN)
_WORKER_SHIFT = 1000
_ARDUCOPTER_BASE_INSTANCE = 10  # TCP 5860..: leaves 5760 (a developer's own SITL or MAVProxy) alone
_ARDUCOPTER_MAX_INSTANCE = 1000  # TCP ports stay below 15764, under the UDP ranges above
_EARTH_RADIUS_M = 6378137.0

# Ports, offsets and instance numbers handed out by this process and not yet released: the firmware binds its
# ports a few seconds after the start, so a test-bind alone would hand the same ones out twice in that window.
_claimed_offsets: set[int] = set()
_claimed_udp: set[int] = set()
_claimed_instances: set[int] = set()


# --- the builds -------------------------------------------------------------------------------------------------


def autopilots_root() -> Path | None:
    """The folder with both builds (``$SWARMCTL_AUTOPILOTS`` or ``<repo>/../shared/autopilots``), else None."""
    env = os.environ.get(_ROOT_ENV)
    root = Path(env) if env else Path(__file__).resolve().parents[2] / ".." / "shared" / "autopilots"
    root = root.resolve()
    px4 = root / "px4-sih" / "bin" / "px4"
    apm = root / "arducopter-sitl" / "arducopter"
    if all(p.is_file() and os.access(p, os.X_OK) for p in (px4, apm)) and (root / "px4-sih" / "etc").is_dir():
        return root
    return None


# --- one instance -----------------------------------------------------------------------------------------------


@dataclass(eq=False, kw_only=True)
class FirmwareInstance:
    """One running firmware process, started in its own session, with its links."""

    kind: FirmwareKind
    index: int
    sysid: int
    home: Home
    workdir: Path
    log_path: Path
    api_url: str
    """What the controller (swarmctl, pymavlink) connects with; the controller binds it."""
    truth_url: str
    """The simulator's true state: PX4 HIL_STATE_QUATERNION (bind it), ArduCopter SERIAL1 (connect to it)."""
    ready_line: str
    """The log line :func:`wait_ready` waits for."""
    process: subprocess.Popen[bytes] = field(repr=False)
    _stopped: bool = field(default=False, init=False, repr=False)

    @property
    def pid(self) -> int:
        return self.process.pid

    def alive(self) -> bool:
        return self.process.poll() is None

    def log_text(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except FileNotFoundError:
            return ""

    def log_tail(self, lines: int = 30) -> str:
        return "\n".join(self.log_text().splitlines()[-lines:])

    def stop(self, grace_s: float = GRACE_S) -> None:
        """SIGTERM the process group, SIGKILL it after ``grace_s``; reap the process. Idempotent."""
        if self._stopped:
            return
        self._stopped = True
        pgid = self.process.pid  # start_new_session: the process leads its own group
        _signal_group(pgid, signal.SIGTERM)
        try:
            self.process.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            pass
        _signal_group(pgid, signal.SIGKILL)  # also whatever the leader left behind in its group
        self.process.wait()


@dataclass(eq=False, kw_only=True)
class Px4Sitl(FirmwareInstance):
    """PX4 SITL (SIH). The controller binds ``api_url`` (PX4 sends to 14540 + o + i, binds 14580 + o + i)."""

    offset: int
    gcs_url: str
    """PX4's GCS link sends to 14550 + o (shared by the instances of one offset); bind it to listen."""

    @property
    def api_port(self) -> int:
        return 14540 + self.offset + self.index

    @property
    def gcs_port(self) -> int:
        return 14550 + self.offset

    @property
    def truth_port(self) -> int:
        return 19410 + self.offset + self.index


@dataclass(eq=False, kw_only=True)
class ArduCopterSitl(FirmwareInstance):
    """ArduCopter SITL: SERIAL0 is a UDP client of ``serial0_port``; SERIAL1/2 are TCP servers (``truth_url``)."""

    serial0_port: int
    instance: int
    """ArduPilot's ``-I``: its TCP ports are 5760..5763 + 10 I."""

    @property
    def serial2_url(self) -> str:
        return f"tcp:127.0.0.1:{5763 + 10 * self.instance}"


def start_px4(root: Path, work: Path, index: int, offset: int, home: Home) -> Px4Sitl:
    """Start PX4 SIH instance ``index`` (MAV_SYS_ID index + 1) with ``PX4_PORT_OFFSET=offset``, in ``work/px4-<index>``.

    ``work/px4-<index>`` must not exist yet (PX4 keeps its parameters there). The API and truth ports may be bound
    before or after the start: PX4 sends to them from its boot on. Pair with :func:`wait_ready` and ``stop()``.
    """
    if not 0 <= index <= PX4_MAX_INDEX:
        raise ValueError(f"PX4 index {index}: must be 0..{PX4_MAX_INDEX} (above 9, PX4 shares one API port)")
    lock = Path(f"/tmp/px4_lock-{index}")
    if _lockf_held(lock):
        raise RuntimeError(
            f"a PX4 instance {index} already runs on this host ({lock} is locked): PX4's -i index is host-wide, "
            "whatever the port offset"
        )
    root = root.resolve()
    lat, lon, alt = home
    env = dict(os.environ)
    env.update(
        PX4_PORT_OFFSET=str(offset),
        PX4_SIM_MODEL="sihsim_quadx",
        PX4_SIMULATOR="sihsim",
        PX4_HOME_LAT=f"{lat:.8f}",
        PX4_HOME_LON=f"{lon:.8f}",
        PX4_HOME_ALT=f"{alt:.3f}",
    )
    workdir = work.resolve() / f"px4-{index}"
    argv = [str(root / "px4-sih" / "bin" / "px4"), "-i", str(index), "-d", str(root / "px4-sih" / "etc")]
    process, log_path = _spawn(argv, workdir, env, "px4.log")
    return Px4Sitl(
        kind="px4",
        index=index,
        sysid=index + 1,
        home=home,
        workdir=workdir,
        log_path=log_path,
        api_url=f"udpin:127.0.0.1:{14540 + offset + index}",
        truth_url=f"udpin:127.0.0.1:{19410 + offset + index}",
        ready_line=PX4_READY_LINE,
        process=process,
        offset=offset,
        gcs_url=f"udpin:127.0.0.1:{14550 + offset}",
    )


def start_arducopter(root: Path, work: Path, index: int, port: int, home: Home, instance: int) -> ArduCopterSitl:
    """Start ArduCopter SITL (MAV_SYS_ID index + 1, ``-I instance``) in ``work/apm-<index>``, SERIAL0 to ``port``.

    Bind ``udpin:127.0.0.1:<port>`` first to get its first messages (see the module's docstring). Choose ``port``
    with :func:`pick_udp_ports` and ``instance`` with :func:`pick_arducopter_instance`. ``-w`` wipes the EEPROM.
    """
    root = root.resolve()
    lat, lon, alt = home
    apm = root / "arducopter-sitl"
    argv = [
        str(apm / "arducopter"),
        "-w",
        f"-I{instance}",
        "--sysid",
        str(index + 1),
        "--model",
        "+",
        "--speedup",
        "1",
        "--home",
        f"{lat:.8f},{lon:.8f},{alt:.3f},0",
        "--defaults",
        str(apm / "copter.parm"),
        "--serial0",
        f"udpclient:127.0.0.1:{port}",
    ]
    workdir = work.resolve() / f"apm-{index}"
    process, log_path = _spawn(argv, workdir, dict(os.environ), "arducopter.log")
    serial1 = 5762 + 10 * instance
    return ArduCopterSitl(
        kind="arducopter",
        index=index,
        sysid=index + 1,
        home=home,
        workdir=workdir,
        log_path=log_path,
        api_url=f"udpin:127.0.0.1:{port}",
        truth_url=f"tcp:127.0.0.1:{serial1}",
        ready_line=f"SERIAL1 on TCP port {serial1}",
        process=process,
        serial0_port=port,
        instance=instance,
    )


def wait_ready(instance: FirmwareInstance, timeout_s: float = 60.0) -> float:
    """Wait until the instance's log has its ready line; return the seconds waited.

    PX4: "Ready for takeoff!" (about 12 s after the start). ArduCopter: "SERIAL1 on TCP port ..." (its links are up,
    within a second); that it talks MAVLink is the caller's check (a HEARTBEAT on ``api_url``). Raises
    ``TimeoutError`` with the log's tail, or ``RuntimeError`` if the process exits first.
    """
    t0 = time.monotonic()
    deadline = t0 + timeout_s
    while True:
        if instance.ready_line in instance.log_text():
            return time.monotonic() - t0
        code = instance.process.poll()
        if code is not None:
            raise RuntimeError(
                f"{instance.kind} {instance.index} exited with {code} before {instance.ready_line!r}; "
                f"{instance.log_path}:\n{instance.log_tail()}"
            )
        if time.monotonic() >= deadline:
            raise TimeoutError(
                f"{instance.kind} {instance.index}: no {instance.ready_line!r} within {timeout_s:g} s; "
                f"{instance.log_path}:\n{instance.log_tail()}"
            )
        time.sleep(0.1)


# --- fleets -----------------------------------------------------------------------------------------------------


def home_east(home: Home, east_m: float) -> Home:
    """``home`` moved ``east_m`` metres east."""
    lat, lon, alt = home
    return (lat, lon + math.degrees(east_m / (_EARTH_RADIUS_M * math.cos(math.radians(lat)))), alt)


@contextlib.contextmanager
def fleet(
    kind: FirmwareKind,
    n: int,
    work: Path,
    *,
    root: Path | None = None,
    home: Home | None = None,
    spacing_m: float = HOME_SPACING_M,
    serial0_ports: Sequence[int] | None = None,
    ready_timeout_s: float = 60.0,
) -> Iterator[list[FirmwareInstance]]:
    """Start ``n`` instances (indices 0..n-1, homes ``spacing_m`` apart eastwards), wait until each is ready, and
    stop them all on the way out, whatever happens.

    ArduCopter: pass ``serial0_ports`` (from :func:`pick_udp_ports`, bound by the caller already) to see each
    vehicle's first messages; without them the ports are picked here and the caller binds them afterwards.
    """
    if n < 1:
        raise ValueError(f"n = {n}: at least one instance")
    root = root if root is not None else autopilots_root()
    if root is None:
        raise FileNotFoundError(f"no autopilot builds (set {_ROOT_ENV} or provide ../shared/autopilots)")
    if serial0_ports is not None and len(serial0_ports) != n:
        raise ValueError(f"{len(serial0_ports)} serial0 ports for {n} instances")
    started: list[FirmwareInstance] = []
    offsets: list[int] = []
    ports: list[int] = []
    instances: list[int] = []
    try:
        if kind == "px4":
            base = home if home is not None else PX4_HOME
            offsets.append(pick_px4_offset(n))
            for i in range(n):
                started.append(start_px4(root, work, i, offsets[0], home_east(base, i * spacing_m)))
        elif kind == "arducopter":
            base = home if home is not None else ARDUCOPTER_HOME
            if serial0_ports is None:
                ports = pick_udp_ports(n)
                serial0_ports = ports
            for i in range(n):
                instances.append(pick_arducopter_instance())
                started.append(
                    start_arducopter(root, work, i, serial0_ports[i], home_east(base, i * spacing_m), instances[-1])
                )
        else:
            raise ValueError(f"unknown firmware kind {kind!r}")
        deadline = time.monotonic() + ready_timeout_s
        for inst in started:  # they boot side by side: one deadline for all
            wait_ready(inst, max(0.0, deadline - time.monotonic()))
        yield started
    finally:
        for inst in started:
            inst.stop()
        release(offsets=offsets, udp_ports=ports, instances=instances)


# --- ports ------------------------------------------------------------------------------------------------------


def pick_px4_offset(n: int, start: int | None = None) -> int:
    """A ``PX4_PORT_OFFSET`` (from ``start``, default the port base, in steps of 100) whose ports for instances
    0..n-1 are all free on 127.0.0.1; claimed until :func:`release`."""
    if not 1 <= n <= PX4_MAX_INDEX + 1:
        raise ValueError(f"n = {n}: PX4 fleets have 1..{PX4_MAX_INDEX + 1} instances")
    first = start if start is not None else _port_base() + _worker_shift()
    offset = first
    while _PX4_MAX_PORT + offset + n <= 65535:
        if offset not in _claimed_offsets and _all_free(px4_udp_ports(offset, n), socket.SOCK_DGRAM):
            _claimed_offsets.add(offset)
            return offset
        offset += _PX4_OFFSET_STEP
    raise RuntimeError(f"no PX4 port offset from {first} with the ports of {n} instances free")


def px4_udp_ports(offset: int, n: int) -> list[int]:
    """Every UDP port PX4 SIH instances 0..n-1 bind or send to with ``PX4_PORT_OFFSET=offset``."""
    per_instance = (14540, 14580, 18570, 19450, 19410, 14280, 14030, 13030, 13280)
    return [14550 + offset, *(p + offset + i for i in range(n) for p in per_instance)]


def pick_udp_ports(n: int, lo: int | None = None, hi: int | None = None) -> list[int]:
    """``n`` UDP ports free on 127.0.0.1 in ``[lo, hi)`` (default ``[base, base + 12000)``), claimed until
    :func:`release`: for ArduCopter's SERIAL0, which the controller binds."""
    lo = lo if lo is not None else _port_base()
    hi = hi if hi is not None else lo + _UDP_SPAN
    span = hi - lo
    first = _worker_shift() % span if span > 0 else 0
    found: list[int] = []
    for k in range(span):
        port = lo + (first + k) % span
        if port not in _claimed_udp and _all_free([port], socket.SOCK_DGRAM):
            _claimed_udp.add(port)
            found.append(port)
            if len(found) == n:
                return found
    _claimed_udp.difference_update(found)
    raise RuntimeError(f"fewer than {n} free UDP ports in [{lo}, {hi})")


def pick_arducopter_instance(base: int = _ARDUCOPTER_BASE_INSTANCE) -> int:
    """The first ArduPilot ``-I`` from ``base`` (plus 20 per xdist worker) whose TCP 5760..5763 + 10 I and RC input
    UDP 5501 + 10 I are free on 127.0.0.1; claimed until :func:`release`."""
    first = base + 20 * (_worker_shift() // _WORKER_SHIFT)
    for instance in range(first, _ARDUCOPTER_MAX_INSTANCE):
        tcp = [5760 + 10 * instance + k for k in range(4)]
        if (
            instance not in _claimed_instances
            and _all_free(tcp, socket.SOCK_STREAM)
            and _all_free([5501 + 10 * instance], socket.SOCK_DGRAM)
        ):
            _claimed_instances.add(instance)
            return instance
    raise RuntimeError(f"no ArduPilot instance number from {first} with its ports free")


def release(*, offsets: Iterable[int] = (), udp_ports: Iterable[int] = (), instances: Iterable[int] = ()) -> None:
    """Return claims made by the ``pick_*`` functions (:func:`fleet` does this for its own)."""
    _claimed_offsets.difference_update(offsets)
    _claimed_udp.difference_update(udp_ports)
    _claimed_instances.difference_update(instances)


# --- helpers ----------------------------------------------------------------------------------------------------


def _port_base() -> int:
    raw = os.environ.get(_PORT_BASE_ENV)
    if not raw:
        return _DEFAULT_PORT_BASE
    try:
        base = int(raw)
    except ValueError:
        raise ValueError(f"{_PORT_BASE_ENV}={raw!r}: not an integer") from None
    if not 1024 <= base <= 65535 - _PX4_MAX_PORT - PX4_MAX_INDEX - 1:
        raise ValueError(f"{_PORT_BASE_ENV}={base}: must be 1024..{65535 - _PX4_MAX_PORT - PX4_MAX_INDEX - 1}")
    return base


def _worker_shift() -> int:
    """1000 per pytest-xdist worker (gw0: 0, gw1: 1000, ...), 0 outside xdist."""
    worker = os.environ.get("PYTEST_XDIST_WORKER", "")
    digits = worker.removeprefix("gw")
    return _WORKER_SHIFT * int(digits) if digits.isdigit() else 0


def _all_free(ports: Iterable[int], kind: socket.SocketKind) -> bool:
    """Whether each port can be bound on 127.0.0.1 (no SO_REUSEADDR: a port in use anywhere counts as taken)."""
    for port in ports:
        with socket.socket(socket.AF_INET, kind) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                return False
    return True


def _lockf_held(path: Path) -> bool:
    """Whether another process holds a POSIX lock on ``path`` (PX4's instance lock); False if it cannot tell."""
    try:
        fd = os.open(path, os.O_RDWR)
    except OSError:
        return False
    try:
        fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as e:
        return e.errno in (errno.EACCES, errno.EAGAIN)
    else:
        fcntl.lockf(fd, fcntl.LOCK_UN)
        return False
    finally:
        os.close(fd)


def _spawn(argv: list[str], workdir: Path, env: dict[str, str], log_name: str) -> tuple[subprocess.Popen[bytes], Path]:
    """Run ``argv`` from the fresh directory ``workdir`` in a new session, stdout and stderr to ``workdir/log_name``."""
    workdir.mkdir(parents=True, exist_ok=False)
    log_path = workdir / log_name
    with open(log_path, "wb") as log:
        process = subprocess.Popen(
            argv,
            cwd=workdir,
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
    return process, log_path


def _signal_group(pgid: int, sig: signal.Signals) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(pgid, sig)
