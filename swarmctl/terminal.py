"""What the commands show on the terminal: live progress, the preflight table, the final summary.

Progress goes to stderr and only to a terminal (never with ``--quiet`` or ``--json``); the summary
goes to stdout, as a table on a terminal and as plain lines otherwise (for scripts and logs). rich
draws the live parts: it redraws in place, detects terminals and turns colours off when the output
is not one (or when NO_COLOR is set), which hand-written escape codes would all have to repeat.
"""

from __future__ import annotations

import json
import math
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

from rich.console import Console, Group
from rich.live import Live
from rich.table import Table
from rich.text import Text

from .report import fly_lines, metrics_lines
from .report.text import LABELS
from .runtime.metrics import SERIES

REFRESH_S = 0.2
"""Seconds between two redraws of the live display."""


def _fmt(x: float, spec: str, unit: str = "") -> str:
    return "-" if x is None or not math.isfinite(x) else f"{x:{spec}}{unit}"


def _bar(fraction: float, width: int = 24) -> str:
    done = int(round(max(0.0, min(1.0, fraction)) * width))
    return "█" * done + "·" * (width - done)


class Terminal:
    """The terminal of one command; ``show`` False (``--quiet``, ``--json``, not a terminal) shows no
    progress."""

    def __init__(self, *, quiet: bool = False, json_out: bool = False) -> None:
        self.err = Console(stderr=True, highlight=False)
        self.out = Console(highlight=False)
        self.quiet, self.json = quiet, json_out
        self.show = not quiet and not json_out and self.err.is_terminal

    def note(self, message: str) -> None:
        """A line for the user on stderr, even with ``--quiet``: it answers a flag they gave (where the
        dashboard is served, why the viewer did not open)."""
        print(message, file=sys.stderr, flush=True)  # unwrapped: it may be a URL to copy

    @contextmanager
    def sim_progress(self, name: str, duration_s: float) -> Iterator[Callable[[int, int, float], None] | None]:
        """A progress line for ``sim``: yields the ``progress(step, steps, tracking_m)`` callback, or None."""
        if not self.show:
            yield None
            return
        start = time.monotonic()
        with Live(console=self.err, transient=True, refresh_per_second=1 / REFRESH_S) as live:

            def progress(step: int, steps: int, tracking_m: float) -> None:
                elapsed = time.monotonic() - start
                t = step * duration_s / max(steps, 1)
                rtf = t / elapsed if elapsed > 0 else math.nan
                eta = (duration_s - t) / rtf if rtf > 0 else math.nan
                live.update(Text(f"{name} {_bar(step / max(steps, 1))} t {t:.0f}/{duration_s:g} s  "
                                 f"{_fmt(rtf, '.0f', 'x')}  ETA {_fmt(eta, '.1f', ' s')}  "
                                 f"|e_t| {_fmt(tracking_m, '.3f', ' m')}"))

            yield progress

    @contextmanager
    def fly_progress(self, name: str) -> Iterator[Callable[[Any], None] | None]:
        """The live display of ``fly``: the vehicle table while they connect and take off, then a
        progress line through the formation. Yields the FlyStatus callback, or None."""
        if not self.show:
            yield None
            return
        shown = [-math.inf]
        with Live(console=self.err, transient=True, auto_refresh=False) as live:

            def progress(st: Any) -> None:
                now = time.monotonic()
                if now - shown[0] < REFRESH_S:
                    return
                shown[0] = now
                live.update(fly_display(name, st), refresh=True)

            yield progress

    def summary(self, metrics: dict[str, Any], run_dir: Any, fly: bool = False) -> None:
        """The final summary on stdout (metrics.json itself with ``--json``)."""
        if self.json:
            print(json.dumps(metrics, indent=2))
            return
        if self.quiet:
            return
        lines = fly_lines(metrics) if fly else metrics_lines(metrics)
        if self.out.is_terminal and metrics.get("errors"):
            head, rest = lines[0], [ln for ln in lines[2 + len(SERIES):]]
            self.out.print(Text(head, style="bold"))
            self.out.print(errors_table(metrics))
            for line in rest:
                self.out.print(Text(line, style="yellow" if line.startswith(("warning", "error")) else ""))
        else:
            for line in lines:
                print(line)
        print(f"run directory: {run_dir}")


def errors_table(metrics: dict[str, Any]) -> Table:
    """The five paper errors of metrics.json as a table."""
    table = Table(box=None, header_style="bold", pad_edge=False)
    for col in ("error", "final", "tail mean", "tail max", "settle"):
        table.add_column(col, justify="left" if col == "error" else "right")
    for name in SERIES:
        e = metrics["errors"][name]
        settle = "never" if e["settle_s"] is None else f"{e['settle_s']:.4g} s"
        table.add_row(LABELS[name], f"{e['final']:.4f}", f"{e['tail_mean']:.4f}", f"{e['tail_max']:.4f}",
                      Text(settle, style="red" if e["settle_s"] is None else ""))
    return table


def vehicle_table(rows: Any) -> Table:
    """Per vehicle: link, mode, armed, estimator (a FlyStatus's ``vehicles``)."""
    table = Table(box=None, header_style="bold", pad_edge=False)
    for col in ("vehicle", "link", "mode", "armed", "estimator", "packets"):
        table.add_column(col)
    for r in rows:
        table.add_row(str(r.vid), Text(r.link, style="green" if r.link == "ok" else "yellow"), r.mode,
                      "yes" if r.armed else "no", Text(r.estimator, style="green" if r.estimator == "ok" else "red"),
                      str(r.packets))
    return table


def fly_display(name: str, st: Any) -> Any:
    """The live display for one FlyStatus."""
    modes = " ".join(f"{mode} x{count}" for mode, count in Counter(st.modes).most_common())
    if st.phase == "formation" and st.step >= 0:
        frac = (st.step + 1) / max(st.steps, 1)
        return Text(f"{name} {_bar(frac, 16)} {st.step + 1}/{st.steps}  t {st.flight_s:.1f} s  "
                    f"{_fmt(st.realtime_factor, '.1f', 'x')}  ETA {_fmt(st.eta_s, '.0f', ' s')}  "
                    f"est. |e_t| {_fmt(st.tracking_est_m, '.2f', ' m')}  offboard {st.offboard}/{len(st.modes)}")
    if not st.modes:  # before the links (loading the compiled code)
        return Text(f"{name}: {st.phase}")
    head = Text(f"{name}: {st.phase}  t = {st.flight_s:6.1f} s  [{modes}]")
    return Group(head, vehicle_table(st.vehicles)) if st.vehicles else head
