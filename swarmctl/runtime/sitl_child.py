"""The built-in emulator as a child process of ``swarmctl fly`` (``swarmctl sitl ... --exit-with-parent``).

A separate process keeps the two sides honest (they share nothing but MAVLink on loopback UDP) and
lets the emulator use the second core. Ports: a block chosen at random in a private range
(20000-32000, below the ephemeral ports, away from PX4's 14xxx/18xxx), where swarmctl binds the
client ports ``base + i`` itself, without SO_REUSEADDR, before the child binds ``base + max(40, n) + i``
(with ``shared_port``, one port each, ``base`` and ``base + max(40, n)``, for the whole swarm: the child
runs with ``--shared-port`` and the links share a :class:`~swarmctl.link.network.NetworkHub`);
a port held by anyone else (another run, another simulator) fails a bind on one side or the other and
the next block is tried, so parallel runs never share a port.

With a signing key in the mission (``security``), the child gets the key through the environment
variable ``SWARMCTL_SIGNING_KEY`` (readable by the same user only, unlike the command line), never in its
mission copy, and the client links sign; ``security.require_signing`` makes both sides require it.

The child runs in its own session, so a Ctrl-C in the terminal reaches ``fly`` only (which still
needs the vehicles to land); it exits when its standard input closes, so it never outlives ``fly``.
"""

from __future__ import annotations

import os
import random
import select
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import yaml

from ..config.loader import LoadedMission
from ..errors import LinkError
from ..link.mavlink_link import MavlinkLink, open_link
from ..link.network import NetworkHub
from ..link.signing import KEY_ENV, SigningConfig, mission_signing
from ..link.transport import Transport

PORT_RANGE = (20000, 32000)
READY_TIMEOUT_S = 60.0


def _free(port: int) -> bool:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind(("127.0.0.1", port))
        return True
    except OSError:
        return False
    finally:
        s.close()


def _cpu_s(pid: int) -> float | None:
    """User + system CPU time of a live process, s (Linux /proc; None elsewhere)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


class EmulatorProcess:
    """Start, watch and stop the emulator child for a mission.

    Parameters
    ----------
    loaded
        The mission (with every override applied: the child reads a resolved copy).
    work_dir
        Where the child's mission copy, log (``emulator.log``) and ground truth (``truth.npz``) go.
    lockstep
        Lockstep clock (else real time).
    rng
        Picks the port block.
    """

    def __init__(
        self, loaded: LoadedMission, work_dir: Path, *, lockstep: bool, rng: random.Random | None = None,
        shared_port: bool = False,
    ) -> None:
        self.loaded = loaded
        self.work_dir = work_dir
        self.lockstep = lockstep
        self.shared_port = shared_port
        """One port for the whole swarm (``swarmctl sitl --shared-port``, :mod:`swarmctl.link.network`),
        else a port per vehicle as PX4 SITL."""
        self.n = loaded.mission.vehicles.count
        self.rng = rng or random.Random()
        self.proc: subprocess.Popen[bytes] | None = None
        self.base_port: int | None = None
        self.truth_path = work_dir / "truth.npz"
        self.log_path = work_dir / "emulator.log"
        self.cpu_s: float | None = None
        """The child's total CPU time, s (known after :meth:`stop`)."""
        self.returncode: int | None = None
        self.signing: SigningConfig | None = mission_signing(loaded.mission.security, loaded.path)
        """The mission's signing key (raises ConfigError here if its file or variable is missing)."""

    def _mission_copy(self) -> Path:
        doc = self.loaded.mission.model_dump(mode="json")
        doc["vehicles"]["profile"] = str(self.loaded.profile_path.resolve())
        for entry in doc["vehicles"].get("fleet") or ():
            if entry.get("profile") is not None:
                entry["profile"] = str(self.loaded.fleet[entry["id"] - 1].profile_path.resolve())
        doc.pop("security", None)  # the key goes through the environment (see _launch)
        path = self.work_dir / "mission.yaml"
        path.write_text(yaml.safe_dump(doc, sort_keys=False), encoding="utf-8")
        return path

    def start(
        self, make_link: Callable[[int, str | Transport, int], MavlinkLink], attempts: int = 8
    ) -> list[MavlinkLink]:
        """Open the client links (``make_link(index, url or transport, sysid)``) and start the child;
        returns the links."""
        self.work_dir.mkdir(parents=True, exist_ok=True)
        mission = self._mission_copy()
        spacing = max(40, self.n)
        ports = 1 if self.shared_port else self.n
        last_error = "no free port block"
        for _ in range(attempts):
            base = self.rng.randrange(PORT_RANGE[0], PORT_RANGE[1] - spacing - self.n)
            if not all(_free(base + spacing + i) for i in range(ports)):
                continue
            links: list[MavlinkLink] = []
            try:
                hub = NetworkHub("127.0.0.1", base) if self.shared_port else None
                for i in range(self.n):
                    where = f"udpin:127.0.0.1:{base + i}" if hub is None else hub.transport(i + 1)
                    links.append(make_link(i, where, i + 1))
                    if self.signing is not None:
                        links[-1].set_signing(self.signing)
            except LinkError as exc:
                last_error = str(exc)
                for link in links:
                    link.close()
                continue
            try:
                if self._launch(mission, base):
                    self.base_port = base
                    return links
                last_error = self._log_tail()
            except BaseException:
                for link in links:
                    link.close()
                raise
            for link in links:
                link.close()
        raise LinkError(f"cannot start the built-in emulator: {last_error}")

    def _launch(self, mission: Path, base: int) -> bool:
        """Start the child on ports from ``base``; True once it announced every vehicle."""
        cmd, env = self._command(mission, base)
        root = str(Path(__file__).resolve().parents[2])
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        log = open(self.log_path, "wb")  # the child inherits it; our copy is closed below
        try:
            self.proc = subprocess.Popen(
                cmd,
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=log,
                env=env,
                start_new_session=True,
            )
        finally:
            log.close()
        assert self.proc.stdout is not None
        fd = self.proc.stdout.fileno()
        buf = b""
        deadline = time.monotonic() + READY_TIMEOUT_S
        while time.monotonic() < deadline:
            ready, _, _ = select.select([fd], [], [], 0.1)
            if ready:
                chunk = os.read(fd, 65536)
                if not chunk:
                    break  # the child exited before it was ready
                buf += chunk
                if sum(1 for line in buf.split(b"\n")[:-1] if line.startswith(b"vehicle ")) >= self.n:
                    return True
            elif self.proc.poll() is not None:
                break
        self.stop(timeout_s=2.0)
        return False

    def _command(self, mission: Path, base: int) -> tuple[list[str], dict[str, str]]:
        """The child's command line and environment (a subclass runs another emulator)."""
        cmd = [
            sys.executable,
            "-m",
            "swarmctl",
            "sitl",
            str(mission),
            "--base-port",
            str(base),
            "--truth",
            str(self.truth_path),
            "--exit-with-parent",
        ]
        if self.lockstep:
            cmd.append("--lockstep")
        if self.shared_port:
            cmd.append("--shared-port")
        env = dict(os.environ)
        env.pop(KEY_ENV, None)
        if self.signing is not None:
            cmd += ["--signing-key-env", KEY_ENV] + (["--require-signing"] if self.signing.require else [])
            env[KEY_ENV] = self.signing.key.hex()
        return cmd, env

    def _log_tail(self) -> str:
        try:
            lines = [ln for ln in self.log_path.read_text(errors="replace").splitlines() if ln.strip()]
        except OSError:
            return "the emulator did not start"
        return lines[-1] if lines else "the emulator did not start"

    def alive(self) -> bool:
        return self.proc is not None and not self.reap()

    def cpu_now(self) -> float | None:
        """CPU time the child used so far, s."""
        return None if self.proc is None else _cpu_s(self.proc.pid)

    def request_stop(self) -> None:
        """Close the child's standard input: it finishes its step, writes the truth and exits."""
        if self.proc is not None and self.proc.stdin is not None and not self.proc.stdin.closed:
            try:
                self.proc.stdin.close()
            except OSError:
                pass

    def reap(self) -> bool:
        """Collect the child's exit (non-blocking); True once it is gone."""
        if self.proc is None or self.returncode is not None:
            return True
        try:
            pid, status, usage = os.wait4(self.proc.pid, os.WNOHANG)
        except ChildProcessError:
            self.returncode = self.proc.poll()
            return True
        if pid == 0:
            return False
        self.returncode = os.waitstatus_to_exitcode(status)
        self.proc.returncode = self.returncode
        self.cpu_s = usage.ru_utime + usage.ru_stime
        return True

    def stop(self, timeout_s: float = 10.0, pump: Callable[[], None] | None = None) -> None:
        """Ask the child to exit and wait (calling ``pump`` meanwhile, e.g. to keep acking lockstep
        steps); kill it after ``timeout_s``."""
        if self.proc is None:
            return
        self.request_stop()
        deadline = time.monotonic() + timeout_s
        while not self.reap():
            if time.monotonic() > deadline:
                self.proc.kill()
                self.proc.wait()
                self.returncode = self.proc.returncode
                break
            if pump is not None:
                pump()
            else:
                time.sleep(0.01)
        if self.proc.stdout is not None:
            self.proc.stdout.close()

    def kill(self) -> None:
        """Stop at once (second Ctrl-C)."""
        if self.proc is not None and self.returncode is None:
            self.proc.kill()
            self.reap()


def open_child_link(
    run_dir: Path | None, wall_clock: Callable[[], float]
) -> Callable[[int, str, int], MavlinkLink]:
    """The ``make_link`` of :meth:`EmulatorProcess.start`: a link with a tlog per vehicle in ``run_dir``."""

    def make(index: int, where: str | Transport, sysid: int) -> MavlinkLink:
        tlog = None if run_dir is None else run_dir / f"vehicle{index + 1}.tlog"
        if isinstance(where, str):
            return open_link(where, sysid=sysid, tlog=tlog, wall_clock=wall_clock)
        return MavlinkLink(where, sysid=sysid, tlog=tlog, wall_clock=wall_clock, name=f"network sysid {sysid}")

    return make
