"""The ``swarmctl`` command: a thin shell over library functions.

Exit codes: 0 success, 1 a flight or link failed, 2 invalid input (one line on stderr, never a traceback),
130 interrupted.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from . import __version__
from .errors import ConfigError, SwarmctlError

EXIT_OK, EXIT_FAILED, EXIT_INPUT, EXIT_INTERRUPTED = 0, 1, 2, 130


def _overrides(args: argparse.Namespace) -> dict[str, Any]:
    out: dict[str, Any] = {}
    if getattr(args, "seed", None) is not None:
        out["seed"] = args.seed
    if getattr(args, "duration", None) is not None:
        out["duration"] = args.duration
    return out


def _run_dir(out: Path | None, name: str) -> Path:
    if out is not None:
        return out
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{name}-{stamp}"


def cmd_check(args: argparse.Namespace) -> int:
    from .config import load_mission
    from .report import check_lines

    lm = load_mission(args.mission)
    for line in check_lines(lm):
        print(line)
    return EXIT_OK


def _start_run(args: argparse.Namespace) -> tuple[Any, dict[str, Any], Path, bool]:
    """What ``sim`` and ``fly`` do first: load the mission with the overrides, print its warnings,
    pick the run directory, and decide whether to show progress (a terminal, not --quiet/--json)."""
    from .config import load_mission

    overrides = _overrides(args)
    lm = load_mission(args.mission, overrides)
    for key, msg in lm.warnings:
        print(f"swarmctl: warning: {lm.path}: {key}: {msg}", file=sys.stderr)
    run_dir = _run_dir(args.out, lm.mission.name)
    return lm, overrides, run_dir, not args.quiet and not args.json and sys.stderr.isatty()


def cmd_sim(args: argparse.Namespace) -> int:
    from .report import metrics_lines
    from .runtime.sim import run_headless

    lm, overrides, run_dir, show = _start_run(args)

    def progress(step: int, steps: int) -> None:
        print(f"\r  t = {step * lm.mission.period:7.1f} s / {lm.mission.duration:g} s", end="", file=sys.stderr)

    result = run_headless(lm, run_dir, overrides=overrides, progress=progress if show else None,
                          engine=args.engine)
    if show:
        print("\r" + " " * 40 + "\r", end="", file=sys.stderr)
    if args.json:
        print(json.dumps(result.metrics, indent=2))
    elif not args.quiet:
        for line in metrics_lines(result.metrics):
            print(line)
        print(f"run directory: {run_dir}")
    return EXIT_OK


def _status_line(st: Any) -> str:
    """One progress line of ``swarmctl fly`` (a FlyStatus)."""
    from collections import Counter

    modes = " ".join(f"{mode} x{count}" for mode, count in Counter(st.modes).most_common())
    if st.phase == "formation" and st.step >= 0:
        where = (f"step {st.step + 1}/{st.steps}, {st.realtime_factor:5.1f}x real time, "
                 f"|e_t| ~ {st.tracking_est_m:.3f} m")
    else:
        where = st.phase
    return f"  t = {st.flight_s:7.1f} s  {where}  [{modes}]"


def cmd_fly(args: argparse.Namespace) -> int:
    import signal
    import threading

    from .report import fly_lines
    from .runtime.fly import run_fly

    lm, overrides, run_dir, show = _start_run(args)
    stop = threading.Event()
    presses = [0]

    def on_sigint(signum: int, frame: Any) -> None:
        presses[0] += 1
        if presses[0] > 1:
            raise KeyboardInterrupt  # a second Ctrl-C: abort at once
        stop.set()
        print("\nswarmctl: landing every vehicle (Ctrl-C again aborts at once)", file=sys.stderr)

    shown = [0.0, 0]

    def progress(st: Any) -> None:
        now = time.monotonic()
        if now - shown[0] >= 0.2:
            shown[0] = now
            line = _status_line(st)
            print("\r" + line.ljust(shown[1]), end="", file=sys.stderr, flush=True)
            shown[1] = len(line)

    previous = signal.signal(signal.SIGINT, on_sigint)
    try:
        result = run_fly(lm, run_dir, overrides=overrides, realtime=args.realtime, stop=stop,
                         progress=progress if show else None, engine=args.engine)
    finally:
        signal.signal(signal.SIGINT, previous)
        if show:
            print("\r" + " " * shown[1] + "\r", end="", file=sys.stderr)
    if args.json:
        print(json.dumps(result.metrics, indent=2))
    elif not args.quiet:
        for line in fly_lines(result.metrics):
            print(line)
        print(f"run directory: {run_dir}")
    if result.interrupted:
        print("swarmctl: interrupted: every vehicle landed", file=sys.stderr)
        return EXIT_INTERRUPTED
    if result.error is not None:
        print(f"swarmctl: error: {result.error}", file=sys.stderr)
        return EXIT_FAILED
    return EXIT_OK


def cmd_sitl(args: argparse.Namespace) -> int:
    from .runtime.sitl_serve import serve_sitl

    if (args.mission is None) == (args.vehicles is None):
        print("swarmctl sitl: error: give a MISSION or --vehicles N (not both)", file=sys.stderr)
        return EXIT_INPUT
    if args.mission is None and (args.seed is not None or args.truth is not None):
        print("swarmctl sitl: error: --seed and --truth need a MISSION", file=sys.stderr)
        return EXIT_INPUT
    overrides = {"seed": args.seed} if args.seed is not None else None
    return serve_sitl(mission=args.mission, overrides=overrides, vehicles=args.vehicles,
                      base_port=args.base_port, lockstep=args.lockstep, truth=args.truth,
                      exit_with_parent=args.exit_with_parent, out=lambda line: print(line, flush=True))


def _int_in(low: int, high: int, what: str) -> Callable[[str], int]:
    """An argparse type: a whole number in low..high (``what`` names it in the error)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}") from None
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(f"must be within {low}..{high}, got {value}")
        return value

    return parse


_port = _int_in(1024, 65000, "a port number")
_count = _int_in(1, 250, "a whole number")


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return value


def _seed(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a whole number, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="swarmctl",
        description="Fly a swarm that encloses and tracks a moving target using only relative measurements "
                    "(odometry deltas, UWB ranges, a camera).",
    )
    ap.add_argument("--version", action="version", version=f"swarmctl {__version__}")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND", required=True)

    c = sub.add_parser("check", help="validate a mission and print its derived quantities",
                       description="Validate MISSION strictly and print the eigenvalues of L_f, the Theorem 2 "
                                   "interval for k_v, the circling speed and the speed the vehicles need. "
                                   "Exit 2 if the mission is invalid.")
    c.add_argument("mission", type=Path, help="mission file (YAML)")
    c.set_defaults(func=cmd_check)

    s = sub.add_parser("sim", help="run a mission headless, in process, as fast as possible",
                       description="Run MISSION in the simulated world with every agent in this process, and "
                                   "write the run directory (mission.yaml, metrics.json, timeseries.csv, "
                                   "events.jsonl).")
    s.add_argument("mission", type=Path, help="mission file (YAML)")
    s.add_argument("--seed", type=_seed, help="override the mission's seed")
    s.add_argument("--duration", type=_positive_float, metavar="S", help="override the duration, s")
    s.add_argument("--out", type=Path, metavar="DIR", help="run directory (default: runs/<name>-<time>/)")
    s.add_argument("--engine", choices=["auto", "numpy", "compiled"], default="auto",
                   help="agents' implementation: the numpy core, or its numba-compiled twin (auto: compiled "
                        "when numba is installed); the numbers are the same")
    out = s.add_mutually_exclusive_group()
    out.add_argument("--quiet", action="store_true", help="print nothing on success")
    out.add_argument("--json", action="store_true", help="print metrics.json on stdout")
    s.set_defaults(func=cmd_sim)

    f = sub.add_parser("fly", help="fly a mission over MAVLink (the built-in SITL, or the vehicles it names)",
                       description="Fly MISSION over MAVLink, one link per vehicle, with every agent in "
                                   "this process. Without vehicle URLs in the mission (vehicles.links or "
                                   "vehicles.base_port) the built-in PX4-compatible emulator runs as a child "
                                   "process on private loopback ports, in lockstep unless --realtime. Writes "
                                   "the run directory of 'sim' plus one MAVLink .tlog per vehicle. Ctrl-C "
                                   "lands every vehicle and exits 130; a second Ctrl-C aborts at once. See "
                                   "docs/flying.md.")
    f.add_argument("mission", type=Path, help="mission file (YAML)")
    f.add_argument("--realtime", action="store_true",
                   help="run on the wall clock (required for real vehicles; the built-in emulator then runs "
                        "in real time too)")
    f.add_argument("--seed", type=_seed, help="override the mission's seed")
    f.add_argument("--duration", type=_positive_float, metavar="S",
                   help="override the formation's duration, s")
    f.add_argument("--out", type=Path, metavar="DIR", help="run directory (default: runs/<name>-<time>/)")
    f.add_argument("--engine", choices=["auto", "numpy", "compiled"], default="auto",
                   help="agents' implementation (as for 'sim')")
    fout = f.add_mutually_exclusive_group()
    fout.add_argument("--quiet", action="store_true", help="print nothing on success")
    fout.add_argument("--json", action="store_true", help="print metrics.json on stdout")
    f.set_defaults(func=cmd_fly)

    t = sub.add_parser("sitl", help="run the built-in PX4-compatible emulator alone",
                       description="Serve a MISSION's vehicles (spawned at its initial positions, with its "
                                   "target and sensors) or N vehicles on a grid, as PX4 SITL instances on "
                                   "UDP, until Ctrl-C. Prints one connection URL per vehicle (MAVSDK, "
                                   "mavutil, QGroundControl, MAVProxy; docs/sitl.md). Clients listen on "
                                   "BASE+i, the vehicles bind BASE+40+i (BASE+N+i above 40 vehicles).")
    t.add_argument("mission", type=Path, nargs="?", help="mission file (YAML)")
    t.add_argument("--vehicles", type=_count, metavar="N", help="N vehicles on a grid instead of a mission")
    t.add_argument("--base-port", type=_port, default=14540, metavar="P",
                   help="first client port (default 14540)")
    t.add_argument("--lockstep", action="store_true",
                   help="lockstep clock: time advances once every registered client acknowledged the step "
                        "(SWARM_STEP / SWARM_STEP_ACK); real time by default")
    t.add_argument("--seed", type=_seed, help="override the mission's seed (target and sensor noise)")
    t.add_argument("--truth", type=Path, metavar="FILE", help="write the world's ground truth (.npz) on exit")
    t.add_argument("--exit-with-parent", action="store_true",
                   help="exit when standard input closes (how 'swarmctl fly' runs it)")
    t.set_defaults(func=cmd_sitl)
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    args = parser().parse_args(argv)
    func: Callable[[argparse.Namespace], int] = args.func
    try:
        return func(args)
    except ConfigError as exc:
        print(f"swarmctl: error: {exc}", file=sys.stderr)
        return EXIT_INPUT
    except (SwarmctlError, OSError) as exc:  # a link or port problem: one line, no traceback
        print(f"swarmctl: error: {exc}", file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt:
        print("swarmctl: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        # stdout was closed early (| head): not an error of the run; keep Python from complaining at exit.
        sys.stdout = open(os.devnull, "w")  # noqa: SIM115
        return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
