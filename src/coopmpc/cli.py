"""The ``coopmpc`` command: run, list, show, plot, animate, report and check scenarios; sweep campaigns.

Exit codes: 0 success; 1 the run finished but a constraint was violated, a
fallback happened, or it did not converge (or it was incomplete), or the machine
failed (a full disk); 2 bad input; 130 / 143 stopped by Ctrl-C (SIGINT) / SIGTERM,
the result of the samples done written whole.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
from pathlib import Path

from coopmpc import __version__

log = logging.getLogger("coopmpc.cli")


def key_value_pairs(pairs: list[str], flag: str, example: str) -> dict:
    """``KEY=VALUE`` command-line pairs, each value read as YAML (true, 1e-6, [1, 2], ...)."""
    import yaml

    options = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"{flag} {pair!r}: expected KEY=VALUE, e.g. {flag} {example}")
        try:
            options[key.strip()] = yaml.safe_load(value)
        except yaml.YAMLError as e:
            raise ValueError(f"{flag} {pair!r}: the value is not valid YAML ({e})") from None
    return options


def _check_writable(folder: Path) -> None:
    """The output folder exists (made if needed) and takes a file, before anything runs."""
    import tempfile

    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".coopmpc-write-test-"):
            pass
    except OSError as e:
        raise ValueError(
            f"output folder {folder} cannot be written ({e.strerror or e}); choose another with --out"
        ) from None


def _cmd_run(args: argparse.Namespace) -> int:
    from coopmpc import build, progress_printer, simulate
    from coopmpc.analysis.metrics import format_metrics
    from coopmpc.analysis.plots import plot_result
    from coopmpc.interrupts import Interrupted
    from coopmpc.scenario import load_scenario
    from coopmpc.solvers import validate_options

    scenario = load_scenario(args.scenario)
    options = key_value_pairs(args.option, "--option", "compile=true")
    changes = key_value_pairs(args.set, "--set", "controller.check_stop=true")
    plant = key_value_pairs(args.plant, "--plant", "object.mass=0.52")
    changes.update({f"plant.{k}": v for k, v in plant.items()})
    if changes:
        scenario = scenario.with_changes(changes)
    if args.estimate and scenario.controller.estimator is None:
        scenario = scenario.with_changes({"controller.estimator": {}})
    if args.guide and scenario.controller.guide is None:
        scenario = scenario.with_changes({"controller.guide": {}})
    solver = args.solver or scenario.controller.solver
    own = scenario.controller.solver_options if solver == scenario.controller.solver else {}
    validate_options(solver, {**own, **options})
    out = Path(args.out or Path("runs") / scenario.name)
    _check_writable(out)
    try:  # from the announcement on (a signal may arrive as soon as it is read), the build's handler
        print(
            f"coopmpc {__version__}: running {scenario.name} with {args.solver or scenario.controller.solver}"
            f" for {args.duration or scenario.controller.duration} s; results in {out}/",
            file=sys.stderr,
        )
        problem = build(scenario)
        result = simulate(
            problem,
            solver=args.solver,
            duration=args.duration,
            out_dir=out,
            progress=None if args.quiet else progress_printer(),
            solver_options=options,
        )
    except Interrupted as e:  # in the loop simulate keeps the samples done and returns
        print(f"\n{e.name}: stopped before any sample was computed; nothing to keep", file=sys.stderr)
        return e.exit_code
    stopped = result.meta.get("signal")
    if stopped:  # out at once: the audit and the plots can wait for 'coopmpc plot'
        print(
            f"{stopped}: stopped after {len(result.t_sample)} samples; the result holds them "
            f"({out / 'result.npz'}); 'coopmpc plot {out}' audits and draws it"
        )
        return 128 + getattr(signal, stopped)
    try:
        metrics = _write_metrics(result, out)
        if not args.no_plots:
            log.info("drawing the plots into %s", out)
            plot_result(result, out)
    except Interrupted as e:  # the run itself is whole and saved
        print(
            f"\n{e.name}: stopped while auditing and drawing; the run is complete and kept "
            f"({out / 'result.npz'}); 'coopmpc plot {out}' audits and draws it",
            file=sys.stderr,
        )
        return e.exit_code
    print(format_metrics(metrics))
    print(f"result: {out / 'result.npz'}" + ("" if args.no_plots else f"; plots: {out}/*.png"))
    return 0 if metrics.ok else 1


def _write_metrics(result, out: Path):
    """Audit a result and write its metrics.json into out."""
    from coopmpc.analysis.metrics import compute_metrics
    from coopmpc.files import write_text_atomic

    log.info("auditing every constraint at the %d recorded points", len(result.t))
    metrics = compute_metrics(result)
    write_text_atomic(out / "metrics.json", json.dumps(metrics.as_dict(), indent=2))
    return metrics


def _cmd_list(args: argparse.Namespace) -> int:
    from coopmpc.robots import resolve_urdf
    from coopmpc.scenario import builtin_scenarios, load_scenario

    for name in builtin_scenarios():
        sc = load_scenario(name)
        mark = ""
        if "robots" in sc.requires():
            try:
                for a in sc.agents:
                    if a.arm.urdf:
                        resolve_urdf(a.arm.urdf, Path.cwd())
            except FileNotFoundError:
                mark = " [needs the robot models: pip install 'coopmpc[robots]']"
        print(f"{name:<22} {' '.join(sc.description.split())}{mark}")
    return 0


def _cmd_show(args: argparse.Namespace) -> int:
    from coopmpc.scenario import builtin_text

    sys.stdout.write(builtin_text(args.name))
    return 0


def _cmd_plot(args: argparse.Namespace) -> int:
    from coopmpc.analysis.metrics import format_metrics
    from coopmpc.analysis.plots import plot_result
    from coopmpc.result import load_result

    result = load_result(args.dir)
    out = Path(args.out or (args.dir if Path(args.dir).is_dir() else Path(args.dir).parent))
    metrics = _write_metrics(result, out)
    for p in plot_result(result, out):
        print(p)
    print(format_metrics(metrics))
    return 0


def _cmd_check(args: argparse.Namespace) -> int:
    from coopmpc import build
    from coopmpc.scenario import load_scenario

    sc = load_scenario(args.file)
    problem = build(sc)
    s = problem.system
    print(
        f"{args.file}: valid scenario '{sc.name}': {s.n_agents} agents, {len(sc.obstacles)} obstacles, "
        f"state {s.nx}, input {s.nu}, horizon {sc.controller.intervals} x {sc.controller.h} s"
    )
    if problem.guide is not None:  # a goal with no way to it is refused here too (NoPathError)
        from coopmpc.guide import GuideContext, plan_path

        path = plan_path(GuideContext.of(problem, problem.guide), problem.x0)
        print(f"guide: a way of {path.length:.1f} m found in {path.plan_time:.1f} s ({path.planner})")
    return 0


def _cmd_animate(args: argparse.Namespace) -> int:
    from coopmpc.analysis.animation import animate, animation_path, default_format
    from coopmpc.result import load_result

    result = load_result(args.dir)
    folder = Path(args.dir) if Path(args.dir).is_dir() else Path(args.dir).parent
    fmt = args.format or default_format()
    out = Path(args.out) if args.out else animation_path(folder, args.view, fmt)
    log.info("animating %s (%s view) into %s", args.dir, args.view, out)
    print(animate(result, out, view=args.view, fps=args.fps, seconds=args.seconds))
    return 0


def _cmd_report(args: argparse.Namespace) -> int:
    from coopmpc.analysis.report import report

    animation = None if args.animation == "none" else args.animation
    print(report(args.dir, animation=animation, view=args.view))
    return 0


def _cmd_sweep(args: argparse.Namespace) -> int:
    from coopmpc.campaign import format_summary, load_sweep, run_campaign
    from coopmpc.interrupts import Interrupted

    spec, spec_dir = load_sweep(args.spec)
    out = Path(args.out or Path("runs") / Path(args.spec).stem)
    _check_writable(out)
    print(
        f"coopmpc {__version__}: campaign {args.spec}, {spec.size} cases of {spec.scenario}; "
        f"results in {out}/",
        file=sys.stderr,
    )
    try:
        summary = run_campaign(
            spec,
            spec_dir,
            out,
            scheduler=args.scheduler,
            workers=args.workers,
            keep=True if args.keep == "runs" else None,
            progress=not args.quiet,
        )
    except Interrupted as e:
        print(
            f"\n{e.name}: stopped; the finished cases are kept in {out}/ (campaign.parquet); run the "
            "same command again to run the rest",
            file=sys.stderr,
        )
        return e.exit_code
    print(format_summary(summary))
    print(f"table: {out / 'campaign.parquet'}; summary: {out / 'summary.txt'}; plot: {out / 'outcome.png'}")
    return 0 if summary["finished"] == summary["cases"] else 1


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``coopmpc`` command."""
    parser = argparse.ArgumentParser(prog="coopmpc", description="NMPC for cooperative manipulation.")
    parser.add_argument("--version", action="version", version=f"coopmpc {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("run", help="run a scenario's closed loop")
    p.add_argument("scenario", help="built-in scenario name (see 'coopmpc list') or a YAML file")
    p.add_argument("--out", help="output folder (default runs/<scenario name>)")
    p.add_argument("--solver", help="solver back-end (default: the scenario's)")
    p.add_argument("--duration", type=float, help="simulated time [s] (default: the scenario's)")
    p.add_argument(
        "--option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a solver option over the scenario's controller.solver_options (repeatable), "
        "e.g. --option compile=true",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a scenario field over the file's (repeatable; dotted path, values as YAML), e.g. "
        "--set controller.check_stop=true --set controller.time_limit=0.1",
    )
    p.add_argument(
        "--plant",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="how the simulated plant differs from the model (repeatable; values as YAML), e.g. "
        "--plant object.mass=0.52 --plant measurement_noise.pose=1e-3 --plant input_delay=1",
    )
    p.add_argument(
        "--estimate",
        action="store_true",
        help="estimate the object's load online (controller.estimator with its defaults, unless the "
        "scenario sets one): offset-free when the plant's object is not the model's",
    )
    p.add_argument(
        "--guide",
        action="store_true",
        help="plan a way round the obstacles before the run and track it (controller.guide with its "
        "defaults, unless the scenario sets one; docs/guide.md)",
    )
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_run)
    p = sub.add_parser("list", help="list the built-in scenarios")
    p.set_defaults(func=_cmd_list)
    p = sub.add_parser("show", help="print a built-in scenario's YAML (to start a file of your own)")
    p.add_argument("name")
    p.set_defaults(func=_cmd_show)
    p = sub.add_parser(
        "plot", help="audit and plot a result (run folder or result.npz): metrics.json and PNGs"
    )
    p.add_argument("dir")
    p.add_argument("--out", help="folder for the PNG files (default: next to the result)")
    p.set_defaults(func=_cmd_plot)
    p = sub.add_parser(
        "animate", help="animate a run: the team, its bodies, the obstacles, a clock (MP4/GIF)"
    )
    p.add_argument("dir", help="a run folder (or its result.npz)")
    p.add_argument(
        "--format", choices=["mp4", "gif"], help="default: mp4 with ffmpeg (coopmpc[video]), else gif"
    )
    p.add_argument("--view", choices=["top", "3d"], default="top")
    p.add_argument("--out", help="the file (default DIR/animation_<view>.<format>)")
    p.add_argument("--fps", type=int, default=15, help="frames per second (default 15)")
    p.add_argument("--seconds", type=float, default=15.0, help="the video's length at most (default 15 s)")
    p.set_defaults(func=_cmd_animate)
    p = sub.add_parser(
        "report", help="write DIR/report.html for a run or a campaign (one self-contained page)"
    )
    p.add_argument("dir", help="a run folder or a campaign folder")
    p.add_argument("--animation", choices=["auto", "mp4", "gif", "none"], default="auto")
    p.add_argument("--view", choices=["top", "3d"], default="top", help="the animation's view")
    p.set_defaults(func=_cmd_report)
    p = sub.add_parser("check", help="validate a scenario file (and, with a guide, plan its way)")
    p.add_argument("file")
    p.set_defaults(func=_cmd_check)
    p = sub.add_parser(
        "sweep", help="run a campaign of closed loops (grid or Monte Carlo) on Dask (docs/studies.md)"
    )
    p.add_argument("spec", help="a sweep spec (YAML): base scenario, axes, draws, solver")
    p.add_argument("--out", help="campaign folder (default runs/<spec name>); re-run to resume")
    p.add_argument(
        "--scheduler", metavar="ADDRESS", help="a running Dask scheduler (default: a local cluster)"
    )
    p.add_argument("--workers", type=int, help="local cluster: worker processes (default: one per core)")
    p.add_argument("--keep", choices=["runs"], help="keep every case's run folder in OUT/runs/")
    p.add_argument("--quiet", action="store_true", help="no progress messages")
    p.set_defaults(func=_cmd_sweep)
    from coopmpc import bench

    p = sub.add_parser("bench", help="benchmark scenarios and solver back-ends (one table)")
    bench.add_arguments(p)
    p.set_defaults(func=bench.run_from_args)
    args = parser.parse_args(argv)
    if not getattr(args, "quiet", False):
        from coopmpc.progress import log_to_stderr

        log_to_stderr()
    from coopmpc.interrupts import Interrupted, interruptible
    from coopmpc.scenario import ScenarioError

    try:
        with interruptible():
            return args.func(args)
    except Interrupted as e:  # files are written whole or not at all
        print(f"\n{e.name}: stopped; no file is left half-written", file=sys.stderr)
        return e.exit_code
    except ScenarioError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # the machine, not the input: a full disk, a folder gone
        print(f"error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
