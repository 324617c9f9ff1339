"""The ``swarmctl`` command: a thin shell over library functions.

Exit codes: 0 success, 1 a flight or link failed, 2 invalid input (one line on stderr, never a traceback),
3 the run ended but two vehicles came closer than ``safety.min_separation`` (``sim``, ``fly``), 4 the run
ended but a file of its run directory could not be written (a full disk; named on stderr), 130 interrupted
(Ctrl-C), 143 stopped by SIGTERM (``fly`` lands every vehicle first).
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

EXIT_OK, EXIT_FAILED, EXIT_INPUT, EXIT_UNSAFE, EXIT_OUTPUT_LOST, EXIT_INTERRUPTED = 0, 1, 2, 3, 4, 130


def _output_failed(path: Path, exc: OSError) -> None:
    """The first failed write of a run-directory file, on stderr (the run goes on: docs/safety.md)."""
    print(f"swarmctl: error: cannot write {path}: {exc.strerror or exc} (what it holds is kept in memory and "
          "written again when the run ends; docs/safety.md, safety.on_output_failure)", file=sys.stderr, flush=True)


def _finished(result: Any) -> int:
    """The exit status of a run that flew to its end: what was lost to a failed write, then separation."""
    if result.outputs_lost:
        for path, why in result.outputs_lost.items():
            print(f"swarmctl: error: not written: {path} ({why})", file=sys.stderr)
        return EXIT_OUTPUT_LOST
    return EXIT_UNSAFE if _unsafe(result.metrics) else EXIT_OK


def _unsafe(metrics: dict[str, Any]) -> bool:
    """Two vehicles came closer than safety.min_separation (the run went on; the exit status says so)."""
    return bool(metrics.get("unsafe_passes"))


def _overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The mission overrides of the command line: ``--set KEY=VALUE`` (dotted keys), ``--seed``, ``--duration``."""
    out: dict[str, Any] = {}
    sets = getattr(args, "set", None) or []
    if sets:
        from .config.loader import read_yaml
        from .sweep import Setting, overrides_for

        point: dict[str, Any] = {}
        for text in sets:
            try:
                setting = Setting.parse(text)
            except ValueError as exc:
                raise ConfigError(str(exc)) from None
            if len(setting.values) != 1:
                raise ConfigError(f"{text!r}: one value per key (swarmctl sweep takes several)", source="--set")
            point[setting.key] = setting.values[0]
        raw = read_yaml(args.mission)
        out = overrides_for(raw, point, 0)
        if "seed" not in point:
            del out["seed"]  # overrides_for always sets one; here the mission's own stays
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


def cmd_new(args: argparse.Namespace) -> int:
    import tempfile

    import yaml

    from .config import load_mission
    from .config.loader import load_profile, resolve_profile
    from .config.scaling import header, scaled_mission

    if args.count < 2:
        raise ConfigError("N: a formation needs at least 2 vehicles", source="swarmctl new")
    if args.radius is not None and not args.radius > 0:
        raise ConfigError("--radius: must be > 0 m", source="swarmctl new")
    out = args.out
    if out is not None and not out.parent.is_dir():
        raise ConfigError("--out: no such directory", source=str(out.parent))
    profile = load_profile(resolve_profile(args.profile, (out or Path.cwd() / "new.yaml").resolve(), "--profile"))
    shape = {"graph": args.graph, "radius": args.radius, "max_speed": profile.max_speed,
             "max_accel": profile.max_accel}
    doc = scaled_mission(args.count, name=args.name, profile=args.profile, seed=args.seed,
                         duration=args.duration, **shape)
    text = header(args.count, **shape) + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=110)
    # The mission passes check before anything is written: loaded from a file beside its destination.
    where = (out or Path.cwd() / "new.yaml").resolve().parent
    with tempfile.NamedTemporaryFile("w", suffix=".yaml", dir=where if os.access(where, os.W_OK) else None,
                                     delete=False, encoding="utf-8") as tmp:
        tmp.write(text)
    try:
        lm = load_mission(tmp.name)
    finally:
        os.unlink(tmp.name)
    for key, problem in lm.warnings:
        print(f"swarmctl new: warning: {key}: {problem}", file=sys.stderr)
    if out is None:
        sys.stdout.write(text)
    else:
        out.write_text(text, encoding="utf-8")
        print(f"mission: {out} ({args.count} vehicles, rho {doc['formation']['radius']:g} m, "
              f"{doc['topology']['kind']} graph); check it with swarmctl check {out}", file=sys.stderr)
    return EXIT_OK


def cmd_check(args: argparse.Namespace) -> int:
    from .config import load_mission
    from .report import check_lines

    lm = load_mission(args.mission, _overrides(args))
    for line in check_lines(lm):
        print(line)
    return EXIT_OK


def _start_run(args: argparse.Namespace) -> tuple[Any, dict[str, Any], Path, Any]:
    """What ``sim`` and ``fly`` do first: load the mission with the overrides, print its warnings,
    pick the run directory, and set up the terminal."""
    from .config import load_mission
    from .terminal import Terminal

    overrides = _overrides(args)
    lm = load_mission(args.mission, overrides)
    for key, msg in lm.warnings:
        print(f"swarmctl: warning: {lm.path}: {key}: {msg}", file=sys.stderr)
    run_dir = _run_dir(args.out, lm.mission.name)
    return lm, overrides, run_dir, Terminal(quiet=args.quiet, json_out=args.json)


def _viewers(args: argparse.Namespace, term: Any, rrd: Path | None = None) -> Any:
    """The viewer processes the dashboard flags ask for (their messages go to the terminal)."""
    from .dashboard import Viewers

    viewers = Viewers(viewer=args.viewer, serve=args.serve, connect=getattr(args, "connect", None),
                      grpc_port=args.viewer_port, web_port=args.web_port, rrd=rrd)
    for message in viewers.messages:
        term.note(f"swarmctl: {message}")
    return viewers


def _serve_until_interrupted(viewers: Any, term: Any) -> None:
    """Keep a web viewer up after the run until Ctrl-C or SIGTERM (it holds the recording for the browser)."""
    import signal
    import threading

    if not viewers.serving:
        return
    done = threading.Event()
    # The handlers first: whoever reads the line below may signal us at once.
    handlers = {sig: signal.signal(sig, lambda *_: done.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    term.note(f"swarmctl: serving the dashboard at {viewers.web_url} until Ctrl-C")
    try:
        while viewers.serving and not done.wait(0.2):
            pass
    finally:
        for sig, handler in handlers.items():
            signal.signal(sig, handler)


def _dashboard_options(args: argparse.Namespace, viewers: Any) -> Any:
    from .dashboard import DashboardOptions

    return DashboardOptions(record=not args.no_record, urls=tuple(viewers.urls))


def cmd_sim(args: argparse.Namespace) -> int:
    from .runtime.sim import run_headless

    lm, overrides, run_dir, term = _start_run(args)
    viewers = _viewers(args, term)
    try:
        with term.sim_progress(lm.mission.name, lm.mission.duration) as progress:
            result = run_headless(lm, run_dir, overrides=overrides, progress=progress, engine=args.engine,
                                  dashboard=_dashboard_options(args, viewers), on_output_failure=_output_failed)
        term.summary(result.metrics, run_dir)
        _serve_until_interrupted(viewers, term)
    finally:
        viewers.close()
    return _finished(result)


def cmd_sweep(args: argparse.Namespace) -> int:
    import time

    from .config import load_mission
    from .sweep import Setting, Sweep

    try:
        settings = tuple(Setting.parse(text) for text in args.settings)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    lm = load_mission(args.mission)
    out = args.out or Path("sweeps") / f"{lm.mission.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    seeds = tuple(range(lm.mission.seed, lm.mission.seed + args.seeds))
    sweep = Sweep(args.mission, settings, seeds, out, workers=args.workers, transport=args.transport,
                  engine=args.engine, scheduler=args.scheduler, new_series=args.new_series)

    def progress(done: int, total: int) -> None:
        if not args.quiet:
            print(f"swarmctl: sweep: {done}/{total} runs", file=sys.stderr, flush=True)

    rows = sweep.run(progress)
    from .sweep import summarize

    failed = sum(r["status"] not in ("ok", "unsafe") for r in rows)
    unsafe = sum(r["status"] == "unsafe" for r in rows)
    print(f"{len(rows)} runs ({failed} failed, {unsafe} unsafe) in {out}/runs.csv; summary in {out}/summary.csv")
    for line in summarize(rows, settings):
        point = ", ".join(f"{s.key}={line[s.key]}" for s in settings) or lm.mission.name
        print(f"  {point}: tracking median {line['tracking_median']:.3g} m (p95 {line['tracking_p95']:.3g}), "
              f"formation {line['formation_median']:.3g} m, settle median {line['tracking_settle_median_s']:.3g} s, "
              f"closest {line['min_separation_min_m']:.3g} m"
              + (f", {line['failed']} failed" if line["failed"] else "")
              + (f", {line['unsafe']} unsafe" if line["unsafe"] else ""))
    return EXIT_FAILED if failed else EXIT_UNSAFE if unsafe else EXIT_OK


def cmd_tune(args: argparse.Namespace) -> int:
    made = None
    if args.out is None:  # never into the current directory: a directory of its own under runs/
        out = _run_dir(None, f"{args.mission.stem}-tune") / f"{args.mission.stem}-tuned.yaml"
        made = out.parent
        made.mkdir(parents=True, exist_ok=True)
    else:
        out = args.out
    try:
        return _tune(args, out)
    finally:
        if made is not None and not any(made.iterdir()):
            made.rmdir()  # nothing written (an error, or no better gains): leave no empty directory


def _tune(args: argparse.Namespace, out: Path) -> int:
    from .tune import report_lines, tune, write_tuned

    if not out.parent.is_dir():
        raise ConfigError("--out: no such directory", source=str(out.parent))
    if out.resolve() == args.mission.resolve():
        raise ConfigError("--out: would overwrite the mission itself; name another file", source=str(out))
    profile = out.with_name(f"{out.stem}-profile.yaml") if args.max_accel is not None else None

    def progress(done: int, total: int, c: Any) -> None:
        if args.quiet:
            return
        g, ev = c.evaluation.gains, c.evaluation
        verdict = f"settle {ev.median('settle'):.4g} s, tracking tail {ev.median('tracking_tail_mean'):.3g} m"
        if c.violations:
            verdict += "; breaks " + ", ".join(c.violations)
        print(f"swarmctl: tune: {done}/{total} k_p {g.kp:.4g} k_v {g.kv:.4g} U_trac {g.u_max:.4g} "
              f"a_ij {g.phase_weight:.4g}: {verdict}", file=sys.stderr, flush=True)

    result = tune(args.mission, objective=args.objective, budget=args.budget, seeds=args.seeds,
                  workers=args.workers, max_accel=args.max_accel, validate=args.validate, seed=args.seed,
                  profile_out=profile, progress=progress, engine=args.engine, scheduler=args.scheduler)
    for line in report_lines(result):
        print(line)
    if not result.improved:
        if profile is not None:
            profile.unlink(missing_ok=True)
        print("no candidate kept the constraints and beat the mission's own gains; nothing written")
        return EXIT_FAILED
    write_tuned(result, args.mission, out, profile)
    print(f"tuned mission: {out}" + (f" (vehicle profile {profile})" if profile is not None else ""))
    return EXIT_OK


def cmd_fly(args: argparse.Namespace) -> int:
    import signal
    import threading

    from .runtime.fly import run_fly

    lm, overrides, run_dir, term = _start_run(args)
    stop = threading.Event()
    received: list[int] = []

    def on_signal(signum: int, frame: Any) -> None:
        received.append(signum)
        if len(received) > 1:
            raise KeyboardInterrupt  # a second Ctrl-C (or SIGTERM): abort at once
        stop.set()
        name = "SIGTERM" if signum == signal.SIGTERM else "Ctrl-C"
        print(f"\nswarmctl: {name}: landing every vehicle (Ctrl-C again aborts at once)", file=sys.stderr)

    viewers = _viewers(args, term)
    caught = (signal.SIGINT, signal.SIGTERM)  # a service manager stops us with SIGTERM: land as for Ctrl-C
    previous = {sig: signal.signal(sig, on_signal) for sig in caught}
    try:
        with term.fly_progress(lm.mission.name) as progress:
            result = run_fly(lm, run_dir, overrides=overrides, realtime=args.realtime, stop=stop,
                             progress=progress, engine=args.engine, dashboard=_dashboard_options(args, viewers),
                             shared_port=args.shared_port, on_output_failure=_output_failed)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        term.summary(result.metrics, run_dir, fly=True)
        _serve_until_interrupted(viewers, term)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        viewers.close()
    if result.interrupted:
        print("swarmctl: interrupted: every vehicle landed", file=sys.stderr)
        return 128 + (received[0] if received else signal.SIGINT)  # 130 Ctrl-C, 143 SIGTERM
    if result.error is not None:
        print(f"swarmctl: error: {result.error}", file=sys.stderr)
        return EXIT_FAILED
    return _finished(result)


def _mesh_address(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise argparse.ArgumentTypeError(f"must be HOST:PORT, got {text!r}")
    return host, int(port)


def cmd_agent(args: argparse.Namespace) -> int:
    import signal
    import threading

    from .config import load_mission
    from .runtime.companion import run_agent

    overrides = _overrides(args)
    lm = load_mission(args.mission, overrides)
    for key, msg in lm.warnings:
        print(f"swarmctl: warning: {lm.path}: {key}: {msg}", file=sys.stderr)
    run_dir = args.out or Path("runs") / f"{lm.mission.name}-agents"
    stop = threading.Event()
    received: list[int] = []

    def on_signal(signum: int, frame: Any) -> None:
        received.append(signum)
        if len(received) > 1:
            raise KeyboardInterrupt
        stop.set()
        print(f"\nswarmctl agent {args.vehicle}: landing (again aborts at once)", file=sys.stderr)

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        result = run_agent(lm, args.vehicle, run_dir, autopilot=args.autopilot, mesh=args.mesh,
                           realtime=args.realtime, overrides=overrides, stop=stop, engine=args.engine)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if not args.quiet:
        print(f"agent {args.vehicle}: {result.steps} formation steps, phase {result.status['phase']}, "
              f"part {result.part} (merge the parts: swarmctl report {run_dir})")
    if result.interrupted:
        return 128 + (received[0] if received else signal.SIGINT)
    if result.error is not None:
        print(f"swarmctl: error: agent {args.vehicle}: {result.error}", file=sys.stderr)
        return EXIT_FAILED
    return EXIT_OK


def cmd_report(args: argparse.Namespace) -> int:
    from .report.compare import report_lines
    from .report.figures import render_figures
    from .rundir import load_run
    from .runtime.companion import has_parts, merge_parts

    if has_parts(args.run_dir):
        from .config import load_mission

        if not (args.run_dir / "mission.yaml").is_file():
            raise ConfigError("agents' parts but no mission.yaml", source=str(args.run_dir))
        merge_parts(args.run_dir, load_mission(args.run_dir / "mission.yaml"), truth_path=args.truth)
    run = load_run(args.run_dir)
    paths = [] if args.no_figures else render_figures(run, run.path / "figures")
    if args.json:
        print(json.dumps({**run.metrics, "complete": run.complete, "notes": run.notes,
                          "figures": [str(p) for p in paths]}, indent=2))
        return EXIT_OK
    for line in report_lines(run):
        print(line)
    for path in paths:
        print(f"figure: {path}")
    return EXIT_OK


def cmd_replay(args: argparse.Namespace) -> int:
    from .dashboard.viewer import has_display
    from .terminal import Terminal

    rrd = args.run_dir / "dashboard.rrd"
    if not rrd.is_file():
        raise ConfigError("no dashboard.rrd (the run was made with --no-record?)", source=str(args.run_dir))
    if not args.serve and not has_display():
        print("swarmctl replay: error: no display (DISPLAY and WAYLAND_DISPLAY are unset); use --serve to open "
              "the dashboard in a browser", file=sys.stderr)
        return EXIT_FAILED
    term = Terminal()
    viewers = _viewers(argparse.Namespace(viewer=not args.serve, serve=args.serve, viewer_port=args.viewer_port,
                                          web_port=args.web_port), term, rrd=rrd.resolve())
    try:
        _serve_until_interrupted(viewers, term)
    finally:
        viewers.close()
    return EXIT_OK


def cmd_compare(args: argparse.Namespace) -> int:
    from .report.compare import compare_lines
    from .report.figures import render_comparison
    from .rundir import load_run

    runs = [load_run(path) for path in args.run_dirs]
    labels = args.labels.split(",") if args.labels else [path.name or str(path) for path in args.run_dirs]
    if len(labels) != len(runs):
        print(f"swarmctl compare: error: --labels: {len(labels)} labels for {len(runs)} runs", file=sys.stderr)
        return EXIT_INPUT
    for line in compare_lines(runs, labels):
        print(line)
    figure = args.figure or _run_dir(None, "compare") / "compare.png"
    print(f"figure: {render_comparison(runs, labels, figure)}")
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
                      exit_with_parent=args.exit_with_parent, signing_key_file=args.signing_key_file,
                      signing_key_env=args.signing_key_env, require_signing=args.require_signing,
                      shared_port=args.shared_port, autopilot=args.autopilot, arming_delay_s=args.arming_delay,
                      out=lambda line: print(line, flush=True))


def cmd_sensors(args: argparse.Namespace) -> int:
    from .config.loader import load_mission
    from .truth.bridge import run_bridge

    overrides = _overrides(args)
    overrides.pop("duration", None)  # --duration is the bridge's, not the mission's
    loaded = load_mission(args.mission, overrides)
    if loaded.mission.sensors.source == "world":
        raise ConfigError("is world: the built-in world makes the sensors; the bridge needs "
                          "px4_sih or ardupilot_sitl", source=str(args.mission), key="sensors.source")
    try:
        run_bridge(loaded, duration_s=args.duration, truth=args.truth, out=lambda line: print(line, flush=True))
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED
    return EXIT_OK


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


def _viewer_ports(p: argparse.ArgumentParser) -> None:
    from .dashboard.viewer import DEFAULT_GRPC_PORT, DEFAULT_WEB_PORT

    p.add_argument("--viewer-port", type=_port, default=DEFAULT_GRPC_PORT, metavar="P",
                   help=f"loopback port of the viewer's gRPC server (default {DEFAULT_GRPC_PORT})")
    p.add_argument("--web-port", type=_port, default=DEFAULT_WEB_PORT, metavar="P",
                   help=f"loopback port of the web viewer with --serve (default {DEFAULT_WEB_PORT})")


def _set_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a mission key, dotted, the value read as YAML (repeatable), e.g. "
                        "--set vehicles.profile=ardupilot_copter --set controller.kp=0.5")


def _run_args(p: argparse.ArgumentParser, duration_help: str) -> None:
    """The options ``sim`` and ``fly`` share (after MISSION): overrides, output, engine, dashboard."""
    _set_arg(p)
    p.add_argument("--seed", type=_seed, help="override the mission's seed")
    p.add_argument("--duration", type=_positive_float, metavar="S", help=duration_help)
    p.add_argument("--out", type=Path, metavar="DIR", help="run directory (default: runs/<name>-<time>/)")
    p.add_argument("--engine", choices=["auto", "numpy", "compiled"], default="auto",
                   help="agents' implementation: the numpy core, or its numba-compiled twin (auto: compiled "
                        "when numba is installed); the numbers are the same")
    out = p.add_mutually_exclusive_group()
    out.add_argument("--quiet", action="store_true", help="print nothing on success")
    out.add_argument("--json", action="store_true", help="print metrics.json on stdout")
    _dashboard_args(p)


def _dashboard_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("dashboard", "the live rerun dashboard (docs/dashboard.md); every run also records "
                                          "dashboard.rrd in its run directory")
    g.add_argument("--viewer", action="store_true", help="open the native rerun viewer (needs a display)")
    g.add_argument("--serve", action="store_true",
                   help="serve the web viewer on 127.0.0.1 and print its URL; it stays up after the run until "
                        "Ctrl-C")
    g.add_argument("--connect", metavar="URL",
                   help="stream to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy")
    g.add_argument("--no-record", action="store_true", help="do not write dashboard.rrd")
    _viewer_ports(g)  # type: ignore[arg-type]


def _pool_args(p: argparse.ArgumentParser) -> None:
    """--workers, --engine and --scheduler: where ``sweep`` and ``tune`` send their runs (swarmctl.sweep.RunPool)."""
    p.add_argument("--workers", type=_count, default=1, metavar="N",
                   help="local processes, or the LocalCluster's with --engine dask (default 1)")
    p.add_argument("--engine", choices=("local", "dask"), default="local",
                   help="where the runs go: local processes (default) or a Dask distributed cluster: the one at "
                        "--scheduler, or a LocalCluster of --workers processes on 127.0.0.1 (docs/sweeps.md)")
    p.add_argument("--scheduler", metavar="ADDR",
                   help="with --engine dask: an existing scheduler, e.g. tcp://host:8786 (its workers need "
                        "swarmctl and the mission file at the same path); --workers is then ignored")


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="swarmctl",
        description="Fly a swarm that encloses and tracks a moving target using only relative measurements "
                    "(odometry deltas, UWB ranges, a camera).",
    )
    ap.add_argument("--version", action="version", version=f"swarmctl {__version__}")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND", required=True)

    nw = sub.add_parser("new", help="write a mission for N vehicles from the large-swarm rules",
                        description="Write a mission for N vehicles enclosing a target at a constant 1 m/s, each "
                                    "value derived from N by the rules of docs/large-swarms.md (radius, phase "
                                    "step, graph, RLSE memory, altitude, take-off grid), checked as swarmctl check "
                                    "does before it is written. Without --out the YAML goes to stdout.")
    nw.add_argument("count", type=int, metavar="N", help="number of vehicles (>= 2)")
    nw.add_argument("--graph", choices=("circulant", "ring", "complete"), default="circulant",
                    help="estimation graph (default circulant: the smallest diameter for its degree; a ring below 7)")
    nw.add_argument("--radius", type=float, metavar="M", help="the formation radius rho (default: from N)")
    nw.add_argument("--profile", default="generic_quad", help="vehicle profile (default generic_quad)")
    nw.add_argument("--name", help="mission name (default swarm<N>)")
    nw.add_argument("--seed", type=int, default=1, help="the mission's seed (default 1)")
    nw.add_argument("--duration", type=float, default=120.0, metavar="S", help="seconds of formation (default 120)")
    nw.add_argument("--out", type=Path, metavar="FILE", help="where to write the mission (default: stdout)")
    nw.set_defaults(func=cmd_new)

    c = sub.add_parser("check", help="validate a mission and print its derived quantities",
                       description="Validate MISSION strictly and print the eigenvalues of L_f, the Theorem 2 "
                                   "interval for k_v, the circling speed and the speed the vehicles need. "
                                   "Exit 2 if the mission is invalid.")
    c.add_argument("mission", type=Path, help="mission file (YAML)")
    _set_arg(c)
    c.set_defaults(func=cmd_check)

    s = sub.add_parser("sim", help="run a mission headless, in process, as fast as possible",
                       description="Run MISSION in the simulated world with every agent in this process, and "
                                   "write the run directory as it goes (mission.yaml, timeseries.csv, "
                                   "events.jsonl, dashboard.rrd, figures/, metrics.json last; docs/missions.md).")
    s.add_argument("mission", type=Path, help="mission file (YAML)")
    _run_args(s, "override the duration, s")
    s.set_defaults(func=cmd_sim)

    f = sub.add_parser("fly", help="fly a mission over MAVLink (the built-in SITL, or the vehicles it names)",
                       description="Fly MISSION over MAVLink, one link per vehicle, with every agent in "
                                   "this process. Without vehicle URLs in the mission (vehicles.links or "
                                   "vehicles.base_port) the built-in PX4-compatible emulator runs as a child "
                                   "process on private loopback ports, in lockstep unless --realtime. Writes "
                                   "the run directory of 'sim' plus one MAVLink .tlog per vehicle. Ctrl-C "
                                   "(or SIGTERM) lands every vehicle and exits 130 (143); a second one sends "
                                   "every vehicle a Hold and aborts at once. See docs/flying.md.")
    f.add_argument("mission", type=Path, help="mission file (YAML)")
    f.add_argument("--realtime", action="store_true",
                   help="run on the wall clock (required for real vehicles; the built-in emulator then runs "
                        "in real time too)")
    f.add_argument("--shared-port", action="store_true",
                   help="the built-in emulator's vehicles share one UDP port, told apart by system id, as on a "
                        "swarm radio network (fewer datagrams: for large swarms; docs/sitl.md)")
    _run_args(f, "override the formation's duration, s")
    f.set_defaults(func=cmd_fly)

    r = sub.add_parser("report", help="regenerate a run's figures and print its metrics",
                       description="Read RUN_DIR (complete, or cut short by a crash or a kill), write "
                                   "figures/paths.png and figures/errors.png and print the metrics table. A run "
                                   "without metrics.json is reported from the rows it recorded.")
    r.add_argument("run_dir", type=Path, metavar="RUN_DIR")
    r.add_argument("--no-figures", action="store_true", help="print the table only")
    r.add_argument("--json", action="store_true", help="print the metrics as JSON")
    r.add_argument("--truth", type=Path, metavar="NPZ",
                   help="agents' parts: the emulator's ground truth (default: RUN_DIR/sitl/truth.npz)")
    r.set_defaults(func=cmd_report)

    a = sub.add_parser("agent", help="run one vehicle's agent (companion-side; no central process)",
                       description="Fly vehicle K of MISSION with its own agent: its own MAVLink link to its "
                                   "autopilot, its neighbours' messages over the swarm network (UDP, the swarmctl "
                                   "dialect, signed with the mission's key). Every agent waits at a start barrier "
                                   "until the whole swarm is heard, so they arm and start together. Writes its "
                                   "part agent-K/ of the run directory; 'swarmctl report RUN_DIR' merges the "
                                   "parts. See docs/deploy.md.")
    a.add_argument("mission", type=Path, help="mission file (YAML)")
    a.add_argument("--vehicle", type=int, required=True, metavar="K", help="this agent's vehicle id (from 1)")
    a.add_argument("--autopilot", metavar="URL",
                   help="the vehicle's MAVLink URL (default: its vehicles.fleet url, else vehicle K of "
                        "'swarmctl sitl': udpin:127.0.0.1:14540+K-1)")
    a.add_argument("--mesh", type=_mesh_address, metavar="HOST:PORT",
                   help="where this agent listens for its neighbours (default: the mission's comms.mesh)")
    a.add_argument("--realtime", action="store_true", help="run on the wall clock (real vehicles)")
    _set_arg(a)
    a.add_argument("--seed", type=_seed, help="override the mission's seed (every agent must use the same)")
    a.add_argument("--duration", type=_positive_float, metavar="S", help="override the formation's duration, s")
    a.add_argument("--out", type=Path, metavar="DIR",
                   help="run directory shared by the swarm's agents (default: runs/<name>-agents/)")
    a.add_argument("--engine", choices=["auto", "numpy", "compiled"], default="auto",
                   help="the agent's implementation (the numbers are the same)")
    a.add_argument("--quiet", action="store_true", help="print nothing on success")
    a.set_defaults(func=cmd_agent)

    rp = sub.add_parser("replay", help="open a run's recorded dashboard",
                        description="Open RUN_DIR/dashboard.rrd in the native rerun viewer, or with --serve in "
                                    "the web viewer on 127.0.0.1 (until Ctrl-C).")
    rp.add_argument("run_dir", type=Path, metavar="RUN_DIR")
    rp.add_argument("--serve", action="store_true", help="serve the web viewer and print its URL")
    _viewer_ports(rp)
    rp.set_defaults(func=cmd_replay)

    cp = sub.add_parser("compare", help="compare the metrics and error curves of several runs",
                        description="Print the metrics of RUN_DIRs side by side and overlay their five error "
                                    "curves in one figure (for parameter studies).")
    cp.add_argument("run_dirs", type=Path, nargs="+", metavar="RUN_DIR")
    cp.add_argument("--labels", metavar="A,B,...", help="column labels (default: the directory names)")
    cp.add_argument("--figure", type=Path, metavar="PNG",
                    help="where to write the overlay figure (default runs/compare-<time>/compare.png)")
    cp.set_defaults(func=cmd_compare)

    sw = sub.add_parser("sweep", help="run a mission over seeds and a grid of settings (Monte Carlo)",
                        description="Run MISSION headless over --seeds seeds (from the mission's seed on) and every "
                                    "combination of the --set values, on --workers local processes or a Dask "
                                    "cluster (--engine dask). Writes "
                                    "runs.csv (one row per run, appended as runs end: started again on the same "
                                    "--out, a sweep runs only what is missing), summary.csv (median and 95th "
                                    "percentile of each error's tail mean per grid point), errors.png and "
                                    "runs.parquet (with pyarrow) (docs/sweeps.md).")
    sw.add_argument("mission", type=Path, help="mission file (YAML)")
    sw.add_argument("--seeds", type=_count, default=10, metavar="N", help="seeds per grid point (default 10)")
    sw.add_argument("--set", dest="settings", action="append", default=[], metavar="KEY=V1,V2,...",
                    help="a mission key and the values to sweep, e.g. controller.kp=0.5,0.9,1.5 (repeatable)")
    sw.add_argument("--transport", choices=("headless", "mavlink"), default="headless",
                    help="headless (swarmctl sim, default) or mavlink (swarmctl fly against the built-in emulator, "
                         "lockstep, each run on its own private ports)")
    _pool_args(sw)
    sw.add_argument("--out", type=Path, metavar="DIR",
                    help="sweep directory (default sweeps/<mission>-<time>; an existing one is resumed)")
    sw.add_argument("--new-series", action="store_true",
                    help="resume on an --out whose runs are of another version of the mission (refused "
                         "without it): run this version beside them, its summary of its own runs")
    sw.add_argument("--quiet", action="store_true", help="print only the summary")
    sw.set_defaults(func=cmd_sweep)

    tu = sub.add_parser("tune", help="search the controller's gains for the shortest settle time",
                        description="Search k_p, k_v, U_trac (controller.kp, kv, u_max) and the oscillator's coupling "
                                    "gain (formation.phase_weight) of MISSION inside the Theorem 2 interval and the "
                                    "vehicle's acceleration limit, by differential evolution over --seeds seeds "
                                    "(headless runs on --workers local processes), holding the tail errors no "
                                    "worse than the mission's own gains. Prints the before/after metrics and "
                                    "writes the mission with the tuned gains (docs/sweeps.md). Exit 1 when no "
                                    "candidate beats the mission's gains.")
    tu.add_argument("mission", type=Path, help="mission file (YAML)")
    tu.add_argument("--objective", choices=("settle", "tail", "both"), default="settle",
                    help="minimise the median settle time (default), the median tracking tail mean, or the sum "
                         "of both relative to the mission's own")
    tu.add_argument("--budget", type=_int_in(5, 100_000, "a whole number"), default=60, metavar="N",
                    help="candidates to fly, each over --seeds seeds (default 60)")
    tu.add_argument("--seeds", type=_count, default=5, metavar="N",
                    help="seeds per candidate, from the mission's seed on (default 5)")
    _pool_args(tu)
    tu.add_argument("--max-accel", type=_positive_float, metavar="A",
                    help="tune for the mission's vehicle profile with max_accel A m/s^2 (the profile with it is "
                         "written next to --out as <out>-profile.yaml, and the tuned mission names it)")
    tu.add_argument("--validate", type=_int_in(0, 250, "a whole number"), default=0, metavar="N",
                    help="fly the mission's gains and the tuned ones again over N held-out seeds (after the "
                         "search's) and print that table too")
    tu.add_argument("--seed", type=_seed, help="the search's random seed (default: the mission's seed)")
    tu.add_argument("--out", type=Path, metavar="FILE",
                    help="the tuned mission (default runs/<mission>-tune-<time>/<mission>-tuned.yaml)")
    tu.add_argument("--quiet", action="store_true", help="no progress line per candidate")
    tu.set_defaults(func=cmd_tune)

    se = sub.add_parser("sensors", help="run the sensor bridge alone: swarm sensors from a truth source",
                        description="Make every vehicle's UWB ranges and target detections from the mission's "
                                    "truth source (sensors.source: px4_sih, ardupilot_sitl) with its noise "
                                    "models, at T, and send them to each vehicle's feed (vehicles.fleet[].feed, "
                                    "else 127.0.0.1:sensors.feed_base_port + i), for 'swarmctl agent' next to "
                                    "each autopilot. Runs until Ctrl-C or --duration (docs/flying.md).")
    se.add_argument("mission", type=Path, help="mission file (YAML)")
    _set_arg(se)
    se.add_argument("--duration", type=_positive_float, metavar="S", help="stop after S seconds")
    se.add_argument("--truth", type=Path, metavar="FILE", help="write the ground truth (.npz) on exit")
    se.set_defaults(func=cmd_sensors)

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
    t.add_argument("--shared-port", action="store_true",
                   help="one port for every vehicle, told apart by system id, like a swarm radio network: "
                        "clients listen on the base port, the vehicles bind base + max(40, n) (docs/sitl.md)")
    t.add_argument("--lockstep", action="store_true",
                   help="lockstep clock: time advances once every registered client acknowledged the step "
                        "(SWARM_STEP / SWARM_STEP_ACK); real time by default")
    t.add_argument("--seed", type=_seed, help="override the mission's seed (target and sensor noise)")
    t.add_argument("--truth", type=Path, metavar="FILE", help="write the world's ground truth (.npz) on exit")
    t.add_argument("--autopilot", choices=["px4", "ardupilot"], default="px4",
                   help="with --vehicles: every vehicle's personality (a mission's vehicles take their profile's)")
    t.add_argument("--arming-delay", type=_positive_float, metavar="S",
                   help="ArduCopter personality: sim seconds after boot before it is armable (default 42, as SITL)")
    t.add_argument("--exit-with-parent", action="store_true",
                   help="exit when standard input closes (how 'swarmctl fly' runs it)")
    sg = t.add_argument_group("signing", "MAVLink 2 message signing (docs/safety.md); the key is never taken on "
                                         "the command line, which other users can read")
    sk = sg.add_mutually_exclusive_group()
    sk.add_argument("--signing-key-file", type=Path, metavar="FILE",
                    help="the key: 64 hex digits or 32 raw bytes (overrides the mission's security section)")
    sk.add_argument("--signing-key-env", metavar="NAME", help="the key: an environment variable holding 64 hex digits")
    sg.add_argument("--require-signing", action="store_true",
                    help="drop every unsigned, badly signed or replayed packet (logged once per sender)")
    t.set_defaults(func=cmd_sitl)
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    if not sys.stderr.isatty():
        # rerun's log lines (Rust's tracing) are coloured unless NO_COLOR is set: plain in a log file or pipe.
        os.environ.setdefault("NO_COLOR", "1")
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
