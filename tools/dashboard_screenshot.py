#!/usr/bin/env python3
"""Take a screenshot of a run's rerun dashboard (``RUN_DIR/dashboard.rrd``) without a display.

Usage::

    python tools/dashboard_screenshot.py RUN_DIR --out docs/img/dashboard.png            # browser
    python tools/dashboard_screenshot.py RUN_DIR --out docs/img/dashboard-native.png --native [--time 30]

Browser (default): what a user of ``--serve`` sees. Starts ``rerun --serve-web --bind 127.0.0.1``
on the recording, starts headless Chromium (Debian package ``chromium``) with its DevTools port on
127.0.0.1, loads the web viewer, polls screenshots until the viewer has drawn the recording and the
picture has stopped changing (up to ``--timeout`` s, default 60) and saves the last one. The viewer
plays the recording from its start, so the picture is the final state of the run. The DevTools
protocol is spoken with the small websocket client below (standard library only: no
``pip install websocket-client`` needed).

Native (``--native``): rerun's own viewer rendered offscreen (``rerun --headless``), driven by
``rerun.experimental.ViewerClient``: the time cursor is put on the last step, or at ``--time`` s of
``sim_time``, paused, and the screenshot is taken once three in a row are the same. Needs a Vulkan
driver: ``apt-get install mesa-vulkan-drivers libvulkan1`` (lavapipe, a CPU renderer). This is
also what ``tests/dashboard/test_screenshot.py`` uses (it imports this file).

Every server binds 127.0.0.1 on a free port of the private range 61000-65535 (checked by binding
it first); every process started here is stopped, with its whole process group, before exit.
"""

from __future__ import annotations

import argparse
import base64
import hashlib
import io
import json
import os
import random
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.parse
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import IO, Any

import numpy as np

from swarmctl.dashboard.viewer import port_free

VULKAN_PACKAGES = "mesa-vulkan-drivers libvulkan1"
VULKAN_HINT = (
    f"the native headless rerun viewer needs a Vulkan driver: install the Debian packages {VULKAN_PACKAGES} "
    f"(apt-get install -y --no-install-recommends {VULKAN_PACKAGES}; lavapipe renders on the CPU)"
)
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_HINT = "install Debian's chromium package (apt-get install -y --no-install-recommends chromium)"
PORT_RANGE = (61000, 65535)
"""Private ports (RFC 6335: 49152-65535) above Linux's default ephemeral range (32768-60999)."""
DEFAULT_SIZE = (1600, 900)
NOTIFICATIONS_S = 2.5
"""The native viewer shows its start-up log lines as notifications over the top right for ~1.5 s:
no screenshot is accepted earlier than this after it answered."""

# Chromium: no GPU, no sandbox (needed as root; the page is our own loopback viewer), nothing
# that reaches the network, WebGL on SwiftShader (the notes' tested configuration).
CHROMIUM_FLAGS = (
    "--headless=new",
    "--no-sandbox",
    "--disable-dev-shm-usage",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--no-default-browser-check",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--remote-debugging-address=127.0.0.1",
    "--remote-debugging-port=0",  # Chromium picks a free port and writes it to DevToolsActivePort
)


class ScreenshotError(RuntimeError):
    """The screenshot could not be taken (the message says why and what to install)."""


# --------------------------------------------------------------------------------------------- helpers


def rerun_binary() -> str:
    """The rerun executable of the installed rerun-sdk wheel.

    Prefer the Rust binary itself: the ``rerun`` script in the venv's bin is a Python shim that
    runs it as a child (stopping the shim alone would leave the viewer running)."""
    try:
        import rerun_cli
    except ImportError:
        rerun_cli = None
    if rerun_cli is not None:
        exe = Path(rerun_cli.__file__).parent / "rerun"
        if exe.is_file():
            return str(exe)
    beside = Path(sys.executable).parent / "rerun"
    if beside.is_file():
        return str(beside)
    raise ScreenshotError("the rerun executable is not installed (pip install rerun-sdk)")


def free_port(exclude: tuple[int, ...] = ()) -> int:
    """A port of PORT_RANGE that is free on 127.0.0.1 right now (bind-tested)."""
    lo, hi = PORT_RANGE
    for _ in range(200):
        port = random.randint(lo, hi)
        if port not in exclude and port_free(port):
            return port
    raise ScreenshotError(f"no free port on 127.0.0.1 in {lo}-{hi}")


def wait_listening(port: int, proc: Process, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        proc.check_alive()
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise ScreenshotError(f"{proc.name} did not listen on 127.0.0.1:{port} within {timeout_s:g} s{proc.tail()}")


def vulkan_problem() -> str | None:
    """None if a Vulkan loader and at least one Vulkan driver (ICD) are installed, else why not."""
    import ctypes

    try:
        ctypes.CDLL("libvulkan.so.1")
    except OSError:
        return f"libvulkan.so.1 cannot be loaded: {VULKAN_HINT}"
    if os.environ.get("VK_ICD_FILENAMES") or os.environ.get("VK_DRIVER_FILES"):
        return None
    dirs = [Path(d) / "vulkan" / "icd.d" for d in
            (os.environ.get("XDG_DATA_HOME", str(Path.home() / ".local/share")), "/usr/local/share", "/usr/share",
             "/etc")]
    if not any(d.is_dir() and any(d.glob("*.json")) for d in dirs):
        return f"no Vulkan driver (ICD) in {', '.join(map(str, dirs))}: {VULKAN_HINT}"
    return None


def decode_png(png: bytes) -> np.ndarray:
    """(H, W, 3) uint8 RGB."""
    from PIL import Image

    with Image.open(io.BytesIO(png)) as img:
        return np.asarray(img.convert("RGB"))


def colourful_pixels(rgb: np.ndarray) -> int:
    """Pixels with a clearly saturated colour (curves, vehicles: not the grey UI or text)."""
    a = rgb.astype(np.int16)
    return int(((a.max(axis=-1) - a.min(axis=-1)) > 80).sum())


class Process:
    """A child process in its own process group (stdout and stderr to a temporary file), stopped
    with its whole group by :meth:`stop` (idempotent)."""

    def __init__(self, name: str, args: list[str], env: dict[str, str] | None = None) -> None:
        self.name = name
        self._log: IO[bytes] = tempfile.TemporaryFile()
        try:
            self.proc: subprocess.Popen[bytes] = subprocess.Popen(  # noqa: S603 - our own argument list
                args, stdin=subprocess.DEVNULL, stdout=self._log, stderr=subprocess.STDOUT,
                env=env, start_new_session=True,
            )
        except OSError as e:
            self._log.close()
            raise ScreenshotError(f"cannot start {name} ({args[0]}): {e}") from e
        self._stopped = False

    def output(self) -> str:
        """Everything it has printed so far."""
        if self._log.closed:
            return ""
        self._log.flush()
        self._log.seek(0)
        return self._log.read().decode(errors="replace")

    def tail(self, lines: int = 25) -> str:
        """Its last lines of output without Rust backtrace frames, for error messages ('' if none)."""
        text = re.sub(r"\x1b\[[0-9;]*m", "", self.output())  # ANSI colours
        keep = [ln for ln in text.splitlines()
                if ln.strip() and not re.match(r"\s*(\d+: |at )", ln)]
        return ("\n--- last output of " + self.name + " ---\n" + "\n".join(keep[-lines:])) if keep else ""

    def check_alive(self) -> None:
        code = self.proc.poll()
        if code is not None:
            raise ScreenshotError(f"{self.name} exited at start (code {code}){self.tail()}")

    def stop(self, timeout_s: float = 5.0) -> None:
        """SIGTERM to the group, then SIGKILL to whatever of it is left after ``timeout_s``."""
        if self._stopped:
            return
        self._stopped = True
        pgid = self.proc.pid  # start_new_session: the group id is the child's pid
        try:
            os.killpg(pgid, signal.SIGTERM)
        except ProcessLookupError:
            pass
        deadline = time.monotonic() + timeout_s
        while (self.proc.poll() is None or _group_alive(pgid)) and time.monotonic() < deadline:
            time.sleep(0.05)
        if self.proc.poll() is None or _group_alive(pgid):
            try:
                os.killpg(pgid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        self.proc.wait()
        self._log.close()

    def __enter__(self) -> Process:
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        self.stop()


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def rerun_env() -> dict[str, str]:
    return dict(os.environ, RERUN_ANALYTICS="0")


# ------------------------------------------------------------------------------------ native viewer


@dataclass
class NativeShot:
    """A settled screenshot of the native viewer and what the viewer said about it."""

    png: bytes
    state: Any
    """rerun.experimental.ViewerState when the screenshot was taken."""
    logs: list[str] = field(default_factory=list)

    @property
    def rgb(self) -> np.ndarray:
        return decode_png(self.png)


class NativeViewer:
    """``rerun --headless`` on 127.0.0.1 with ``rrd`` opened in it, driven by ViewerClient.

    Use as a context manager (the viewer is stopped on exit, also on errors)::

        with NativeViewer(run_dir / "dashboard.rrd") as v:
            shot = v.screenshot(step=None)     # the last step
    """

    def __init__(self, rrd: Path, size: tuple[int, int] = DEFAULT_SIZE, timeout_s: float = 30.0) -> None:
        self.rrd = Path(rrd).resolve()
        self.size = size
        self.timeout_s = timeout_s
        self.port = 0
        self.client: Any = None
        self._proc: Process | None = None
        self._up_at = 0.0

    def __enter__(self) -> NativeViewer:
        try:
            self.start()
        except BaseException:
            self.stop()
            raise
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        self.stop()

    def start(self) -> None:
        if not self.rrd.is_file():
            raise ScreenshotError(f"{self.rrd} does not exist (was the run recorded? --no-record writes none)")
        problem = vulkan_problem()
        if problem:
            raise ScreenshotError(problem)
        from rerun.experimental import ViewerClient

        self.port = free_port()
        w, h = self.size
        self._proc = Process("rerun --headless", [
            rerun_binary(), "--headless", "--bind", "127.0.0.1", "--port", str(self.port),
            "--hide-welcome-screen", "--window-size", f"{w}x{h}",
        ], env=rerun_env())
        deadline = time.monotonic() + self.timeout_s
        url = f"rerun+http://127.0.0.1:{self.port}/proxy"
        while True:
            self._check_viewer()
            try:
                self.client = ViewerClient.connect(url)
                self.client.get_state()
                self._up_at = time.monotonic()
                break
            except ConnectionError:
                if time.monotonic() > deadline:
                    raise ScreenshotError(f"the headless viewer did not answer on {url}{self._proc.tail()}") from None
                time.sleep(0.1)
        self.client.open(str(self.rrd))
        while True:
            self._check_viewer()
            st = self.client.get_state()
            rec = self.recording(st)
            if not st.loading and rec is not None and self._timeline(rec, "step") is not None:
                return
            if time.monotonic() > deadline:
                raise ScreenshotError(f"the viewer did not finish loading {self.rrd} (still: {st.loading})")
            time.sleep(0.1)

    def _check_viewer(self) -> None:
        assert self._proc is not None
        code = self._proc.proc.poll()
        if code is not None:
            out = self._proc.output()
            graphics = ("render context", "graphics adapter", "No suitable adapter", "vulkan", "Vulkan")
            hint = f": {VULKAN_HINT}" if any(g in out for g in graphics) or vulkan_problem() else ""
            raise ScreenshotError(f"the headless rerun viewer exited (code {code}){hint}{self._proc.tail()}")

    @staticmethod
    def recording(state: Any) -> Any:
        for rec in state.recordings:
            if rec.store_id == state.active_recording:
                return rec
        return None

    @staticmethod
    def _timeline(rec: Any, name: str) -> Any:
        for t in rec.timelines:
            if t.name == name and t.end is not None:
                return t
        return None

    def last_step(self) -> int:
        rec = self.recording(self.client.get_state())
        return int(self._timeline(rec, "step").end)

    def screenshot(self, step: int | None = None, time_s: float | None = None, settle_s: float = 15.0,
                   same: int = 3) -> NativeShot:
        """Put the cursor on ``step`` (default: the last one) or at ``time_s`` of ``sim_time``,
        paused, and return the screenshot once ``same`` in a row are identical (the data fetched,
        the plots scaled, the start-up notifications gone; after ``settle_s`` s: the latest)."""
        c = self.client
        if time_s is not None:
            c.set_time("sim_time", duration=float(time_s), play_state="paused")
        else:
            c.set_time("step", sequence=self.last_step() if step is None else int(step), play_state="paused")
        deadline = time.monotonic() + settle_s
        prev, run = b"", 0
        while True:
            self._check_viewer()
            png = c.take_screenshot()
            run = run + 1 if png == prev else 1
            if (run >= same and time.monotonic() - self._up_at > NOTIFICATIONS_S) or time.monotonic() > deadline:
                break
            prev = png
            time.sleep(0.1)
        return NativeShot(png=png, state=c.get_state(), logs=[f"{e.level} {e.message}" for e in c.get_logs()])

    def stop(self) -> None:
        self.client = None
        if self._proc is not None:
            self._proc.stop()
            self._proc = None


def native_screenshot(rrd: Path, *, step: int | None = None, time_s: float | None = None,
                      size: tuple[int, int] = DEFAULT_SIZE) -> NativeShot:
    with NativeViewer(rrd, size) as v:
        return v.screenshot(step=step, time_s=time_s)


# ------------------------------------------------------------------------- browser (DevTools protocol)


class WebSocket:
    """The least of RFC 6455 a DevTools client needs: text frames, ping, close (no extensions)."""

    GUID = "258EAFA5-E914-47DA-95CA-C5AB0DC85B11"

    def __init__(self, url: str, timeout_s: float = 30.0) -> None:
        u = urllib.parse.urlsplit(url)
        if u.scheme != "ws" or u.hostname != "127.0.0.1" or u.port is None:
            raise ScreenshotError(f"unexpected DevTools websocket URL {url}")
        self.sock = socket.create_connection((u.hostname, u.port), timeout=timeout_s)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall((
            f"GET {u.path} HTTP/1.1\r\nHost: 127.0.0.1:{u.port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n"
        ).encode())
        self._buf = b""
        while b"\r\n\r\n" not in self._buf:
            self._buf += self._recv()
        head, self._buf = self._buf.split(b"\r\n\r\n", 1)
        lines = head.decode(errors="replace").split("\r\n")
        headers = {k.strip().lower(): v.strip() for k, _, v in (ln.partition(":") for ln in lines[1:])}
        accept = base64.b64encode(hashlib.sha1((key + self.GUID).encode()).digest()).decode()
        if " 101 " not in lines[0] + " " or headers.get("sec-websocket-accept") != accept:
            raise ScreenshotError(f"DevTools websocket handshake failed: {lines[0]}")

    def _recv(self) -> bytes:
        data = self.sock.recv(1 << 20)
        if not data:
            raise ConnectionError("DevTools websocket closed")
        return data

    def _exact(self, n: int) -> bytes:
        while len(self._buf) < n:
            self._buf += self._recv()
        out, self._buf = self._buf[:n], self._buf[n:]
        return out

    def _send(self, opcode: int, payload: bytes) -> None:
        n = len(payload)
        head = bytes([0x80 | opcode])
        if n < 126:
            head += bytes([0x80 | n])
        elif n < 1 << 16:
            head += bytes([0x80 | 126]) + n.to_bytes(2, "big")
        else:
            head += bytes([0x80 | 127]) + n.to_bytes(8, "big")
        mask = os.urandom(4)
        masked = (np.frombuffer(payload, np.uint8) ^ np.resize(np.frombuffer(mask, np.uint8), n)).tobytes()
        self.sock.sendall(head + mask + masked)

    def send(self, text: str) -> None:
        self._send(0x1, text.encode())

    def recv(self) -> str:
        message = b""
        while True:
            b0, b1 = self._exact(2)
            opcode, n = b0 & 0x0F, b1 & 0x7F
            if n == 126:
                n = int.from_bytes(self._exact(2), "big")
            elif n == 127:
                n = int.from_bytes(self._exact(8), "big")
            mask = self._exact(4) if b1 & 0x80 else b""
            payload = self._exact(n)
            if mask:
                payload = (np.frombuffer(payload, np.uint8) ^ np.resize(np.frombuffer(mask, np.uint8), n)).tobytes()
            if opcode == 0x8:
                raise ConnectionError("DevTools websocket closed by the browser")
            if opcode == 0x9:
                self._send(0xA, payload)
                continue
            if opcode in (0x0, 0x1, 0x2):
                message += payload
                if b0 & 0x80:
                    return message.decode()

    def close(self) -> None:
        try:
            self._send(0x8, b"")
        except OSError:
            pass
        self.sock.close()


class DevTools:
    """A DevTools protocol session with one page: ``call(method, **params)`` returns the result."""

    def __init__(self, ws_url: str, timeout_s: float = 30.0) -> None:
        self.ws = WebSocket(ws_url, timeout_s)
        self._id = 0
        self.console: list[str] = []

    def call(self, method: str, **params: Any) -> dict[str, Any]:
        self._id += 1
        self.ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv())
            if msg.get("id") == self._id:
                if "error" in msg:
                    raise ScreenshotError(f"DevTools {method}: {msg['error']}")
                result: dict[str, Any] = msg.get("result", {})
                return result
            if msg.get("method") == "Runtime.consoleAPICalled":
                args = msg["params"].get("args", [])
                self.console.append(" ".join(str(a.get("value", a.get("description", ""))) for a in args)[:300])
                del self.console[:-30]

    def close(self) -> None:
        self.ws.close()


def _devtools_page(user_data: Path, browser: Process, timeout_s: float) -> str:
    """The websocket URL of the browser's first page, once Chromium has opened its DevTools port."""
    active = user_data / "DevToolsActivePort"
    deadline = time.monotonic() + timeout_s
    while True:
        browser.check_alive()
        if active.is_file() and active.read_text().strip():
            port = int(active.read_text().split()[0])
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=5) as r:  # noqa: S310
                    pages = [t for t in json.load(r) if t.get("type") == "page"]
            except OSError:
                pages = []
            if pages:
                return str(pages[0]["webSocketDebuggerUrl"])
        if time.monotonic() > deadline:
            raise ScreenshotError(f"Chromium did not open its DevTools port within {timeout_s:g} s{browser.tail()}")
        time.sleep(0.1)


def browser_screenshot(rrd: Path, *, size: tuple[int, int] = DEFAULT_SIZE, timeout_s: float = 60.0,
                       chromium: str = CHROMIUM, log: Any = None) -> bytes:
    """The web viewer's picture of ``rrd`` in headless Chromium, once drawn and settled (PNG bytes)."""
    rrd = Path(rrd).resolve()
    if not rrd.is_file():
        raise ScreenshotError(f"{rrd} does not exist (was the run recorded? --no-record writes none)")
    if not Path(chromium).is_file():
        raise ScreenshotError(f"{chromium} not found: {CHROMIUM_HINT}")
    say = log or (lambda _msg: None)
    grpc = free_port()
    web = free_port(exclude=(grpc,))
    w, h = size
    with tempfile.TemporaryDirectory(prefix="dash-chromium-") as tmp, \
            Process("rerun --serve-web", [rerun_binary(), "--serve-web", "--bind", "127.0.0.1", "--port", str(grpc),
                                          "--web-viewer-port", str(web), str(rrd)], env=rerun_env()) as server:
        wait_listening(web, server, 15.0)
        wait_listening(grpc, server, 15.0)
        url = (f"http://127.0.0.1:{web}/?url=" + urllib.parse.quote(f"rerun+http://127.0.0.1:{grpc}/proxy", safe="")
               + "&renderer=webgl")
        say(f"web viewer: {url}")
        user_data = Path(tmp)
        with Process("chromium", [chromium, *CHROMIUM_FLAGS, f"--user-data-dir={user_data}",
                                  f"--window-size={w},{h}", "about:blank"]) as browser:
            page = DevTools(_devtools_page(user_data, browser, 30.0))
            try:
                page.call("Runtime.enable")
                page.call("Page.enable")
                page.call("Emulation.setDeviceMetricsOverride", width=w, height=h, deviceScaleFactor=1, mobile=False)
                page.call("Page.navigate", url=url)
                start = time.monotonic()
                prev, drawn_once = b"", False
                while True:
                    time.sleep(2.0)
                    png = base64.b64decode(page.call("Page.captureScreenshot", format="png")["data"])
                    drawn = colourful_pixels(decode_png(png)) > 3000
                    elapsed = time.monotonic() - start
                    say(f"{elapsed:5.1f} s: {'drawn' if drawn else 'loading'}{', settled' if png == prev else ''}")
                    if drawn and drawn_once and png == prev:
                        return png
                    if elapsed > timeout_s:
                        if drawn:
                            return png  # drawn but still changing (e.g. playing): the latest picture
                        console = "\n".join(page.console[-10:])
                        raise ScreenshotError(f"the web viewer had not drawn the recording after {timeout_s:g} s "
                                              f"(browser console:\n{console}){server.tail()}")
                    drawn_once, prev = drawn, png
            finally:
                try:
                    page.call("Browser.close")
                except (OSError, ScreenshotError):
                    pass
                page.close()


# ---------------------------------------------------------------------------------------------- main


def _size(text: str) -> tuple[int, int]:
    w, _, h = text.lower().partition("x")
    return int(w), int(h)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dir", type=Path, help="a run directory holding dashboard.rrd")
    ap.add_argument("--out", type=Path, required=True, help="the PNG to write")
    ap.add_argument("--native", action="store_true", help="rerun's native headless viewer instead of Chromium")
    ap.add_argument("--time", type=float, default=None, help="(native) sim_time in s to show (default: last step)")
    ap.add_argument("--size", type=_size, default=DEFAULT_SIZE, help="window size WxH (default 1600x900)")
    ap.add_argument("--timeout", type=float, default=60.0, help="(browser) seconds to wait for the viewer to draw")
    ap.add_argument("--chromium", default=CHROMIUM, help=f"the browser executable (default {CHROMIUM})")
    args = ap.parse_args(argv)
    if args.time is not None and not args.native:
        ap.error("--time needs --native (the browser shows the final state)")
    # SIGTERM (e.g. from a CI timeout) unwinds like Ctrl-C, so every process started is stopped.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(128 + signal.SIGTERM))
    rrd = args.run_dir / "dashboard.rrd"
    t0 = time.monotonic()
    try:
        if args.native:
            shot = native_screenshot(rrd, time_s=args.time, size=args.size)
            bad = [f"{v.name}: {r.summary}" for v in shot.state.views for r in v.reports]
            if bad:
                print("views report problems:\n  " + "\n  ".join(bad), file=sys.stderr)
            png = shot.png
        else:
            png = browser_screenshot(rrd, size=args.size, timeout_s=args.timeout, chromium=args.chromium,
                                     log=lambda m: print(m, file=sys.stderr))
    except ScreenshotError as e:
        print(f"dashboard_screenshot: {e}", file=sys.stderr)
        return 1
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_bytes(png)
    h, w, _ = decode_png(png).shape
    print(f"{args.out}: {w}x{h}, {time.monotonic() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
