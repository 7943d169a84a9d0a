"""Benchmark: each scenario with each solver back-end in one process, printed as one table.

Speed is measured here, never asserted in tests. Variants are compared as ratios
measured in the same run (``speed-up`` is the median solve time of ``ipopt``
divided by the back-end's, on the same scenario).
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from importlib import resources
from pathlib import Path

import numpy as np
import yaml

from coopmpc import Problem, build, simulate
from coopmpc.analysis.metrics import compute_metrics
from coopmpc.scenario import Scenario, load_scenario, parse_scenario
from coopmpc.solvers import compile_by_default

COLUMNS = (
    ("scenario", "{}"),
    ("collision", "{}"),
    ("situation", "{}"),
    ("constraints", "{}"),
    ("plant", "{}"),
    ("estimator", "{}"),
    ("midpoints", "{}"),
    ("check stop", "{}"),
    ("solver", "{}"),
    ("qp", "{}"),
    ("sensitivities", "{}"),
    ("median ms", "{:.1f}"),
    ("p95 ms", "{:.1f}"),
    ("max ms", "{:.1f}"),
    ("prep ms", "{:.2f}"),
    ("feedback ms", "{:.2f}"),
    ("loop wall s", "{:.1f}"),
    ("real-time x", "{:.2f}"),
    ("iters", "{:.1f}"),
    ("fallbacks", "{}"),
    ("softened", "{}"),
    ("slack max", "{:.1e}"),
    ("violations", "{}"),
    ("final err m", "{:.2e}"),
    ("final err rad", "{:.2e}"),
    ("mass est err %", "{:.2f}"),
    ("min clear m", "{:.3f}"),
    ("ok", "{}"),
    ("speed-up", "{}"),
)


#: on/off controller fields the benchmark compares: column -> (field, its short label in run names)
SWITCHES = {"midpoints": ("check_midpoints", "mid"), "check stop": ("check_stop", "stop")}


def perturbation(name: str, scenario: Scenario) -> dict[str, object]:
    """The plant changes of a named perturbation of a scenario (:data:`PERTURBATIONS`), or of
    several joined by commas (``mass+30,com``: the object 30 % heavier and its centre of mass
    moved)."""
    if "," in name:
        return {k: v for part in name.split(",") for k, v in perturbation(part, scenario).items()}
    mass = scenario.object.mass
    presets: dict[str, dict[str, object]] = {
        "nominal": {},
        "mass+30": {"plant.object.mass": 1.3 * mass},
        "mass-30": {"plant.object.mass": 0.7 * mass},
        # the centre of mass 5 cm along the object (its bounding ellipsoid's longest axis) from
        # where the model has it
        "com": {"plant.object.com": _com_shifted(scenario, 0.05)},
        "noise": {f"plant.measurement_noise.{k}": 1e-3 for k in ("pose", "velocity", "joints")},
        # a sideways push of 20 % of the object's weight from t = 10 s
        "push": {
            "plant.disturbance.wrench": [0.0, 0.2 * mass * 9.81, 0.0, 0.0, 0.0, 0.0],
            "plant.disturbance.start": 10.0,
        },
    }
    if name not in presets:
        raise ValueError(
            f"unknown perturbation '{name}'; choose from {', '.join(presets)} (or several joined by commas)"
        )
    return presets[name]


def _com_shifted(scenario: Scenario, distance: float) -> list[float]:
    com = np.array(scenario.object.com, float)
    com[int(np.argmax(scenario.object.body.semi_axes))] += distance
    return com.tolist()


#: The solver option of every benchmark run: times are measured on the compiled code.
WAIT = {"wait_for_compiler": True}

#: solver options the benchmark compares (``--qp``, ``--sensitivities``): option -> the back-ends
#: that have it; the other back-ends' rows show "-"
OPTION_VARIANTS = {"qp": ("sqp", "rti"), "sensitivities": ("rti",)}

#: The named plant perturbations of ``coopmpc bench --plant``.
PERTURBATIONS = ("nominal", "mass+30", "mass-30", "com", "noise", "push")


def run_benchmark(
    scenarios: list[str],
    solvers: list[str],
    duration: float | None = None,
    out_dir: Path | None = None,
    collisions: list[str] | None = None,
    parametric: list[bool] | None = None,
    plants: list[str] | None = None,
    softness: list[bool] | None = None,
    estimators: list[bool] | None = None,
    switches: dict[str, list[bool]] | None = None,
    options: dict[str, list[str]] | None = None,
) -> list[dict]:
    """Run every (scenario, collision formulation, situation, plant, solver); one row each.

    ``collisions`` (``exact``, ``conservative``) overrides the scenarios' own
    ``controller.collision``, ``parametric`` (True: the situation as runtime parameters,
    False: compiled in as constants) their ``controller.parametric``; ``None`` keeps them.
    ``plants``: named perturbations of the plant (:func:`perturbation`; default nominal).
    ``softness``: True softens the state constraints (``controller.soft_constraints``), False
    keeps them hard; None keeps the scenario's. ``estimators``: True runs the load estimator
    (``controller.estimator`` with its defaults unless the scenario sets one), False none.
    ``switches``: for a column of :data:`SWITCHES` (``midpoints``, ``check stop``), the values of
    its controller field to compare, one row each; a column not given keeps the scenario's.
    ``options``: for a solver option of :data:`OPTION_VARIANTS` (``qp``: ``daqp``, ``hpipm``,
    ``auto``; ``sensitivities``: ``exact``, ``frozen``), its values to compare, one row each for
    the back-ends that have it; an option not given keeps the back-end's default.
    """
    rows = []
    switches, options = switches or {}, options or {}
    for given, known, what in ((switches, SWITCHES, "switch"), (options, OPTION_VARIANTS, "solver option")):
        unknown = sorted(set(given) - set(known))
        if unknown:
            raise ValueError(f"no {what} {unknown}: choose from {sorted(known)}")
    for name in scenarios:
        loaded = benchmark_scenario(name)
        for collision, param, soft, plant, estimate, *turned in itertools.product(
            collisions or [None],
            parametric or [None],
            softness or [None],
            plants or ["nominal"],
            estimators or [None],
            *(switches.get(column) or [None] for column in SWITCHES),
        ):
            changes: dict[str, object] = {
                "controller.collision": collision,
                "controller.parametric": param,
                "controller.soft_constraints": soft,
                **{
                    f"controller.{field}": on
                    for (field, _), on in zip(SWITCHES.values(), turned, strict=True)
                },
            }
            changes.update(perturbation(plant, loaded))
            sc = loaded.with_changes({k: v for k, v in changes.items() if v is not None})
            if estimate is not None and estimate != (sc.controller.estimator is not None):
                sc = sc.with_changes({"controller.estimator": {} if estimate else None})
            problem = build(sc)  # once, shared by the back-ends
            situation = "parameters" if sc.controller.parametric else "constants"
            constraints = "soft" if sc.controller.soft_constraints else "hard"
            estimator = "on" if sc.controller.estimator is not None else "off"
            turned_on = {
                column: "on" if getattr(sc.controller, field) else "off"
                for column, (field, _) in SWITCHES.items()
            }
            for solver in solvers:
                choices = [
                    options.get(option) if solver in backends and options.get(option) else [None]
                    for option, backends in OPTION_VARIANTS.items()
                ]
                for chosen in itertools.product(*choices):
                    given = {k: v for k, v in zip(OPTION_VARIANTS, chosen, strict=True) if v is not None}
                    parts = (
                        name,
                        sc.controller.collision,
                        situation,
                        constraints,
                        plant,
                        f"est{estimator}",
                        *(f"{short}{turned_on[column]}" for column, (_, short) in SWITCHES.items()),
                        solver,
                    )
                    label = "-".join(parts + tuple(given.values()))
                    out = out_dir / label if out_dir else None
                    row = _measure(
                        problem,
                        name,
                        sc.controller.collision,
                        situation,
                        solver,
                        duration,
                        out,
                        {**WAIT, **given},
                    )
                    extra = {
                        "plant": plant,
                        "constraints": constraints,
                        "estimator": estimator,
                        **turned_on,
                        **{option: given.get(option, "-") for option in OPTION_VARIANTS},
                    }
                    rows.append({**row, **extra})
    variant = ("scenario", "collision", "situation", "constraints", "plant", "estimator", *SWITCHES)
    for row in rows:
        ref = [r for r in rows if all(r[k] == row[k] for k in variant) and r["solver"] == "ipopt"]
        row["speed-up"] = f"{ref[0]['median ms'] / row['median ms']:.1f}x" if ref else "-"
    return rows


def _measure(
    problem: Problem,
    name: str,
    collision: str,
    situation: str,
    solver: str,
    duration: float | None,
    out: Path | None,
    options: dict[str, object] = WAIT,
) -> dict:
    """One closed loop and its row of the table (measured on the compiled code: ``options``
    wait for the compiler where the cache misses)."""
    result = simulate(problem, solver=solver, duration=duration, out_dir=out, solver_options=options)
    m = compute_metrics(result)
    sim_time = len(result.t_sample) * problem.config.h
    loop_wall = result.meta["wall_time"] - result.meta["build_time"]
    return {
        "scenario": name,
        "collision": collision,
        "situation": situation,
        "solver": solver,
        "median ms": 1e3 * m.solve_time_median,
        "p95 ms": 1e3 * m.solve_time_p95,
        "max ms": 1e3 * m.solve_time_max,
        "prep ms": 1e3 * m.prep_time_median,
        "feedback ms": 1e3 * m.feedback_time_median,
        "loop wall s": loop_wall,
        "real-time x": sim_time / loop_wall,
        "iters": float(np.mean(result.iterations)),
        "fallbacks": m.fallbacks,
        "softened": m.softened,
        "slack max": m.max_slack,
        "violations": m.violation_points + m.u_bound_violations,
        "final err m": m.final_position_error,
        "final err rad": m.final_angle_error,
        "mass est err %": 100 * m.mass_estimate_error_half_way,
        "min clear m": min(m.min_clearance.values()) if m.min_clearance else float("nan"),
        "ok": "yes" if m.ok else "NO",
        "build s": result.meta["build_time"],
    }


def format_table(rows: list[dict]) -> str:
    """A fixed-width text table."""
    cells = [[fmt.format(r[c]) for c, fmt in COLUMNS] for r in rows]
    widths = [max(len(c), *(len(row[k]) for row in cells)) for k, (c, _) in enumerate(COLUMNS)]
    lines = ["  ".join(c.rjust(w) for (c, _), w in zip(COLUMNS, widths, strict=True))]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(v.rjust(w) for v, w in zip(row, widths, strict=True)) for row in cells]
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The benchmark's command-line arguments (shared by ``coopmpc bench`` and benchmarks/run.py)."""
    parser.add_argument(
        "scenarios",
        nargs="*",
        default=["paper-1", "paper-2"],
        help="built-in names, scenario files, or team-N (the N-agent team of the scaling study)",
    )
    parser.add_argument("--solvers", nargs="+", default=["ipopt"])
    variants = (  # each: the values to compare, one row per value
        ("--collision", ["exact", "conservative"], "collision formulations (default: each scenario's own)"),
        (
            "--situation",
            ["parameters", "constants"],
            "the situation as runtime parameters or compiled in as constants (default: the scenario's)",
        ),
        (
            "--plant",
            list(PERTURBATIONS),
            "plants that differ from the model: the object 30 %% heavier or lighter, its centre of mass "
            "5 cm off (com), measurement noise of 1e-3 on every state, a sideways push of 20 %% of the "
            "object's weight from t = 10 s; several joined by commas act together, e.g. noise,push "
            f"(choose from {', '.join(PERTURBATIONS)}; default: nominal)",
        ),
        ("--constraints", ["soft", "hard"], "state constraints softened by slacks or hard (default: soft)"),
        ("--estimator", ["off", "on"], "the load estimator off or on (default: the scenario's)"),
        ("--qp", ["auto", "daqp", "hpipm"], "the QP solvers of sqp and rti, one row each (default: auto)"),
        (
            "--sensitivities",
            ["exact", "frozen"],
            "how rti's linearisation differentiates the RK4 step, one row each (default: exact)",
        ),
        (
            "--midpoints",
            ["off", "on"],
            "speed bounds checked in the middle of every RK4 substep as well, off or on (default: the "
            "scenario's controller.check_midpoints)",
        ),
        (
            "--check-stop",
            ["off", "on"],
            "a plan's first input applied only if a bounded stop is left after it, off or on (default: "
            "the scenario's controller.check_stop)",
        ),
    )
    for flag, choices, text in variants:
        dest = "parametric" if flag == "--situation" else flag[2:].replace("-", "_")
        parser.add_argument(
            flag, dest=dest, nargs="+", choices=None if flag == "--plant" else choices, help=text
        )
    parser.add_argument("--duration", type=float, help="simulated time [s] (default: each scenario's)")
    parser.add_argument("--out", type=Path, help="keep each run's result in this folder")
    parser.add_argument("--json", type=Path, help="also write the rows as JSON")
    parser.add_argument(
        "--scaling",
        action="store_true",
        help="instead: solve time against team size (2-8 agents) and horizon (3-50 intervals)",
    )


def run_from_args(args: argparse.Namespace) -> int:
    """Run the benchmark (or the scaling study) and print its table."""
    if args.scaling:
        rows = scaling_study(args.solvers)
        cols = ("study", "value", "solver", "nx", "median ms", "real-time x", "fallbacks")
        print("  ".join(f"{c:>11}" for c in cols))
        for r in rows:
            print("  ".join(f"{r[c]:>11.2f}" if isinstance(r[c], float) else f"{r[c]:>11}" for c in cols))
        out = args.out or Path(".")
        out.mkdir(parents=True, exist_ok=True)
        print(f"plot: {plot_scaling(rows, out / 'scaling.png')}")
        if args.json:
            args.json.write_text(json.dumps(rows, indent=2))
        return 0
    parametric = None if args.parametric is None else [v == "parameters" for v in args.parametric]
    softness = None if args.constraints is None else [v == "soft" for v in args.constraints]
    estimators = None if args.estimator is None else [v == "on" for v in args.estimator]
    chosen = {column: getattr(args, column.replace(" ", "_")) for column in SWITCHES}
    switches = {
        column: [v == "on" for v in values] for column, values in chosen.items() if values is not None
    }
    rows = run_benchmark(
        args.scenarios,
        args.solvers,
        args.duration,
        args.out,
        args.collision,
        parametric,
        args.plant,
        softness,
        estimators,
        switches,
        {option: getattr(args, option) for option in OPTION_VARIANTS if getattr(args, option) is not None},
    )
    print(format_table(rows))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python benchmarks/run.py``: the same as ``coopmpc bench``."""
    parser = argparse.ArgumentParser(prog="benchmarks/run.py", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run_from_args(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())


def benchmark_scenario(name: str) -> Scenario:
    """A built-in scenario or a file by its name, or ``team-N``: :func:`team_scenario` of N agents."""
    if name.startswith("team-") and name[5:].isdigit():
        return team_scenario(int(name[5:]))
    return load_scenario(name)


def team_scenario(n_agents: int, intervals: int | None = None) -> Scenario:
    """paper-2's team generalised to n agents: a line of agents on each side of a plate.

    ceil(n/2) agents grasp the -y side and floor(n/2) the +y side, 1 m apart along x
    (their 0.8 m wide bodies keep a 0.2 m margin), as agents 1 and 3 of paper-2; the
    plate grows with the team (0.2 kg per agent) and moves 5 m along x, like paper-2.
    """
    if n_agents < 2:
        raise ValueError(f"a team needs at least 2 agents, got {n_agents}")
    data = yaml.safe_load((resources.files("coopmpc") / "scenarios" / "paper-2.yaml").read_text())
    data = json.loads(json.dumps(data))  # unshare the YAML anchors
    minus, plus = data["agents"][0], data["agents"][1]
    n_minus, n_plus = (n_agents + 1) // 2, n_agents // 2
    agents = []
    for template, count in ((minus, n_minus), (plus, n_plus)):
        for j in range(count):
            a = json.loads(json.dumps(template))
            dx = j - (count - 1) / 2
            a["name"] = f"agent{len(agents) + 1}"
            a["grasp"]["xyz"][0] = dx
            a["q0"][0] = dx
            a["q_des"][0] = dx + 5.0
            agents.append(a)
    data["agents"] = agents
    data["name"] = f"team-{n_agents}" + (f"-N{intervals}" if intervals else "")
    data["object"]["mass"] = 0.2 * n_agents
    data["object"]["body"]["semi_axes"] = [0.5 * n_minus + 0.25, 0.15, 0.75]
    if intervals is not None:
        data["controller"]["horizon"] = round(intervals * data["controller"]["h"], 10)
    return parse_scenario(data, data["name"])


def scaling_study(
    solvers: list[str],
    agents: tuple[int, ...] = (2, 3, 4, 6, 8),
    horizons: tuple[int, ...] = (3, 5, 10, 20, 50),
    steps: int = 6,
) -> list[dict]:
    """Median solve time per step (first, cold solve left out) over short closed loops."""
    rows = []
    variants = [("agents", n, team_scenario(n)) for n in agents]
    variants += [("horizon", n, team_scenario(3, n)) for n in horizons]
    for study, value, sc in variants:
        problem = build(sc)  # once, shared by the back-ends
        for solver in solvers:
            result = simulate(problem, solver=solver, duration=steps * sc.controller.h, solver_options=WAIT)
            st = result.solve_time[1:] if len(result.solve_time) > 1 else result.solve_time
            rows.append(
                {
                    "study": study,
                    "value": value,
                    "solver": solver,
                    "median ms": 1e3 * float(np.median(st)),
                    "fallbacks": int(np.sum(result.fallback)),
                    "nx": len(result.meta["state_names"]),
                    "real-time x": sc.controller.h / float(np.median(st)),
                }
            )
    return rows


def plot_scaling(rows: list[dict], path: Path) -> Path:
    """Solve time against team size and against horizon length, log scale."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, study, label in (
        (axes[0], "agents", "agents N (horizon 5)"),
        (axes[1], "horizon", "horizon intervals (N = 3 agents)"),
    ):
        lowest = None
        for solver in sorted({r["solver"] for r in rows}):
            pts = [
                (r["value"], r["median ms"]) for r in rows if r["study"] == study and r["solver"] == solver
            ]
            if pts:
                ax.plot(*zip(*pts, strict=True), "o-", label=solver)
                if lowest is None or pts[0][1] < lowest[0][1]:
                    lowest = pts
        if lowest:  # what linear growth from the fastest back-end's first point would be
            x0, t0 = lowest[0]
            xs = [x for x, _ in lowest]
            ax.plot(xs, [t0 * x / x0 for x in xs], "k:", lw=1, label="linear growth")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xticks(sorted({r["value"] for r in rows if r["study"] == study}))
        ax.xaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xlabel(label)
        ax.set_ylabel("median solve time per step [ms]")
        ax.grid(True, which="both", alpha=0.3)
    for ax in axes:
        ax.axhline(100.0, color="r", ls="--", lw=1)
        ax.text(ax.get_xlim()[0], 110, " h = 100 ms (real time)", color="r", fontsize=8)
    code = "compiled code" if compile_by_default() else "CasADi virtual machine (COOPMPC_COMPILE=0)"
    fig.suptitle(f"coopmpc scaling (paper-2's line of agents), {code}")
    handles, labels = axes[1].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=len(labels), frameon=False)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
