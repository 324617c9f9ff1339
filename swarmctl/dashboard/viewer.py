"""Where the dashboard goes: the run's ``dashboard.rrd``, a native viewer, a web viewer, or a viewer
that is already running. Every server binds 127.0.0.1.

The viewers are the ``rerun`` executable of the rerun-sdk wheel, started by us with ``--bind
127.0.0.1`` (the SDK's own spawn and web-server helpers listen on every interface). A native viewer
needs a display: without one, ``--viewer`` says so and nothing is started.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import SwarmctlError

DEFAULT_GRPC_PORT = 49876
DEFAULT_WEB_PORT = 49090
"""Private-range defaults (rerun's own are 9876 and 9090): several tools may share a host."""


class DashboardError(SwarmctlError):
    """The viewer could not be started or reached."""


@dataclass(frozen=True)
class DashboardOptions:
    """Where a run's dashboard goes: ``record`` writes dashboard.rrd into the run directory, ``urls``
    are rerun+http URLs of running viewers to stream to (see :class:`Viewers`)."""

    record: bool = True
    urls: tuple[str, ...] = ()


def has_display() -> bool:
    """Whether a native window can open (macOS and Windows always; elsewhere X11 or Wayland)."""
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def rerun_executable() -> str:
    """The ``rerun`` binary beside this Python (the venv need not be activated), else on PATH."""
    here = Path(sys.executable).parent / "rerun"
    if here.is_file():
        return str(here)
    found = shutil.which("rerun")
    if found is None:
        raise DashboardError("the rerun viewer executable is not installed (pip install rerun-sdk)")
    return found


def grpc_url(port: int) -> str:
    return f"rerun+http://127.0.0.1:{port}/proxy"


def web_url(web_port: int, grpc_port: int) -> str:
    return f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc_port}%2Fproxy"


def port_free(port: int) -> bool:
    """Whether ``port`` can be bound on 127.0.0.1 right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def _signal_group(proc: subprocess.Popen[bytes], sig: int) -> None:
    try:
        os.killpg(proc.pid, sig)
    except ProcessLookupError:
        pass


def _wait_listening(port: int, proc: subprocess.Popen[bytes], timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise DashboardError(f"the rerun viewer exited at start (code {proc.returncode})")
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    _signal_group(proc, signal.SIGKILL)
    raise DashboardError(f"the rerun viewer did not listen on 127.0.0.1:{port} within {timeout_s:g} s")


def start_viewer(args: list[str], grpc_port: int, wait_port: int) -> subprocess.Popen[bytes]:
    """Start ``rerun`` with ``args`` on loopback and wait until ``wait_port`` listens."""
    if not port_free(grpc_port):
        raise DashboardError(f"port 127.0.0.1:{grpc_port} is in use (choose another with --viewer-port)")
    env = dict(os.environ, RERUN_ANALYTICS="0")
    proc = subprocess.Popen(  # noqa: S603 - our own argument list
        [rerun_executable(), "--bind", "127.0.0.1", "--port", str(grpc_port), *args],
        stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env,
        start_new_session=True,  # a Ctrl-C in our terminal must not close the user's viewer
    )
    _wait_listening(wait_port, proc)
    return proc


class Viewers:
    """The viewer processes a command starts for its run, and the URLs to stream to.

    ``viewer`` starts the native viewer (if there is a display), ``serve`` the web viewer on
    loopback, ``connect`` adds the URL of a viewer that is already running. The native viewer is
    the user's window and outlives us; the web server is stopped by :meth:`close`.
    """

    def __init__(self, *, viewer: bool = False, serve: bool = False, connect: str | None = None,
                 grpc_port: int = DEFAULT_GRPC_PORT, web_port: int = DEFAULT_WEB_PORT,
                 rrd: Path | None = None) -> None:
        self.urls: list[str] = []
        self.messages: list[str] = []
        self.web_url: str | None = None
        self._server: subprocess.Popen[bytes] | None = None
        if viewer:
            if has_display():
                start_viewer([str(rrd)] if rrd else [], grpc_port, grpc_port)
                self.urls.append(grpc_url(grpc_port))
            else:
                self.messages.append("no display (DISPLAY and WAYLAND_DISPLAY are unset): the native viewer was not "
                                     "started; use --serve to open the dashboard in a browser")
        if serve:
            port = grpc_port + 1 if viewer else grpc_port
            if not port_free(web_port):
                raise DashboardError(f"port 127.0.0.1:{web_port} is in use (choose another with --web-port)")
            args = ["--serve-web", "--web-viewer-port", str(web_port), *([str(rrd)] if rrd else [])]
            self._server = start_viewer(args, port, web_port)
            self.urls.append(grpc_url(port))
            self.web_url = web_url(web_port, port)
            self.messages.append(f"dashboard: open {self.web_url}")
        if connect is not None:
            self.urls.append(connect)

    @property
    def serving(self) -> bool:
        return self._server is not None and self._server.poll() is None

    def close(self) -> None:
        """Stop the web server (the native viewer stays: it is the user's window)."""
        if self._server is not None:
            # The wheel's ``rerun`` is a Python shim that runs the real binary as its child: signal the
            # whole process group (start_viewer made one), or the server would outlive us on its ports.
            _signal_group(self._server, signal.SIGTERM)
            try:
                self._server.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                _signal_group(self._server, signal.SIGKILL)
                self._server.wait()
            self._server = None


def open_sinks(options: DashboardOptions, rrd_path: Path | None) -> list[Any]:
    """The rerun sinks of ``options``: the file, then one gRPC client per URL."""
    import rerun as rr

    sinks: list[Any] = []
    if options.record and rrd_path is not None:
        sinks.append(rr.FileSink(str(rrd_path)))
    sinks.extend(rr.GrpcSink(url) for url in options.urls)
    return sinks
