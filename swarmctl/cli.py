"""The ``swarmctl`` command: a thin shell over library functions.

Exit codes: 0 success, 2 invalid input (one line on stderr, never a traceback), 130 interrupted.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from . import __version__
from .errors import ConfigError

EXIT_OK, EXIT_INPUT, EXIT_INTERRUPTED = 0, 2, 130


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


def cmd_sim(args: argparse.Namespace) -> int:
    from .config import load_mission
    from .report import metrics_lines
    from .runtime.sim import run_headless

    overrides = _overrides(args)
    lm = load_mission(args.mission, overrides)
    for key, msg in lm.warnings:
        print(f"swarmctl: warning: {lm.path}: {key}: {msg}", file=sys.stderr)
    run_dir = _run_dir(args.out, lm.mission.name)
    show = not args.quiet and not args.json and sys.stderr.isatty()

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
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    args = parser().parse_args(argv)
    func: Callable[[argparse.Namespace], int] = args.func
    try:
        return func(args)
    except ConfigError as exc:
        print(f"swarmctl: error: {exc}", file=sys.stderr)
        return EXIT_INPUT
    except KeyboardInterrupt:
        print("swarmctl: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
