"""Where a real-time sample's time goes: ``python benchmarks/feedback.py [SCENARIOS] [--seconds S]``.

Scenarios: built-in names, files, or ``team-N`` (the N-agent team of ``coopmpc bench``'s
scaling study). Runs ``rti`` in the loop of ``examples/realtime_loop.py`` (``Controller.step`` at the
measurement, ``Controller.prepare`` after the input; compiled, waiting for the compiler; ``--option
KEY=VALUE`` sets an ``rti`` option, e.g. ``--option sensitivities=frozen``)
and times the parts of both phases at every sample by wrapping them: the feedback's error
margin at the measurement, its bounds, the QP step, the nonlinear check of the plan and
the outcome; the preparation's prediction for the margin, the warm start's shift, the
linearisation and the condensing. Prints one table of medians per scenario (us), each part
with its share of its phase. Timed in the loop, not in a tight loop of one call: between
two feedbacks the preparation and the plant run, and what they evict from the caches is
part of the latency a robot sees (the parts take two to three times their tight-loop time).
The wrappers add about 1 us a call.
"""

from __future__ import annotations

import argparse
import functools
import time
from collections import defaultdict
from collections.abc import Callable

import numpy as np

import coopmpc
from coopmpc.bench import benchmark_scenario
from coopmpc.cli import key_value_pairs
from coopmpc.controller import Controller, PredictionErrorMargin
from coopmpc.ocp import OptimalControlProblem
from coopmpc.simulation import Plant
from coopmpc.solvers import make_backend
from coopmpc.solvers.condensing import CondensedQP
from coopmpc.solvers.sqp import GaussNewtonQP, RtiBackend

#: (phase, label, class, method): what is timed
PARTS = (
    ("feedback", "error margin at the measurement", PredictionErrorMargin, "observe"),
    ("feedback", "its bounds (set_state_margin)", OptimalControlProblem, "set_state_margin"),
    ("feedback", "rti's feedback", RtiBackend, "feedback"),
    ("feedback", "  the QP's bounds (refresh)", GaussNewtonQP, "refresh"),
    ("feedback", "  QP step", GaussNewtonQP, "step"),
    ("feedback", "    of which the condensed QP's solve", CondensedQP, "solve"),
    ("feedback", "  nonlinear check (residuals)", GaussNewtonQP, "residuals"),
    ("feedback", "  outcome", RtiBackend, "outcome"),
    ("preparation", "margin's prediction", PredictionErrorMargin, "predict"),
    ("preparation", "warm start (shift)", Controller, "_warm_start"),
    ("preparation", "linearisation", GaussNewtonQP, "linearise_step"),
    ("preparation", "condensing", GaussNewtonQP, "prepare_step"),
)


def timed(times: list[float], method: Callable) -> Callable:
    """``method`` recording its duration of every call in ``times``."""

    @functools.wraps(method)
    def wrapper(*args: object, **kwargs: object) -> object:
        start = time.perf_counter()
        try:
            return method(*args, **kwargs)
        finally:
            times.append(time.perf_counter() - start)

    return wrapper


def run(scenario: str, seconds: float, options: dict | None = None) -> dict[str, float]:
    """Median microseconds of each part and of both phases over the loop of ``seconds``, ``rti``
    with ``options`` over its defaults."""
    problem = coopmpc.build(benchmark_scenario(scenario))
    ocp = problem.ocp()
    controller = Controller(ocp, make_backend("rti", ocp, {**(options or {}), "wait_for_compiler": True}))
    controller.wait_for_compiler()
    times: dict[str, list[float]] = defaultdict(list)
    originals = [(cls, name, getattr(cls, name)) for _, _, cls, name in PARTS]
    for (_, label, cls, name), (_, _, method) in zip(PARTS, originals, strict=True):
        setattr(cls, name, timed(times[label], method))
    try:
        robot, x, h = Plant(problem.system), problem.x0.copy(), problem.config.h
        phases = defaultdict(list)
        for k in range(int(round(seconds / h))):
            if k == 1:  # the first sample converges fully: an initialisation
                for v in times.values():
                    v.clear()
            info = controller.step(x)
            x = robot.step(x, info.u, k * h, h)[1][-1]
            controller.prepare()
            if k:
                phases["feedback"].append(info.feedback_time)
                phases["preparation"].append(info.prep_time)
    finally:
        for cls, name, method in originals:
            setattr(cls, name, method)
    medians = {label: 1e6 * float(np.median(v)) for label, v in times.items() if v}
    medians.update({phase: 1e6 * float(np.nanmedian(v)) for phase, v in phases.items()})
    return medians


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenarios", nargs="*", default=["paper-1", "paper-2"])
    parser.add_argument("--seconds", type=float, default=30.0, help="simulated time per scenario")
    parser.add_argument(
        "--option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="an rti option (repeatable, values as YAML)",
    )
    args = parser.parse_args()
    options = key_value_pairs(args.option, "--option", "sensitivities=frozen")
    results = {s: run(s, args.seconds, options) for s in args.scenarios}
    width = max(len(label) for _, label, _, _ in PARTS) + 2
    print(f"{'median us (share of its phase)':{width}s}" + "".join(f"{s:>20s}" for s in results))
    for phase in ("feedback", "preparation"):
        print(f"{phase + ', whole':{width}s}" + "".join(f"{r[phase]:20.0f}" for r in results.values()))
        for p, label, _, _ in PARTS:
            if p == phase:
                cells = "".join(
                    f"{r.get(label, np.nan):12.0f} ({r.get(label, np.nan) / r[phase]:4.0%})"
                    for r in results.values()
                )
                print(f"  {label:{width - 2}s}{cells}")


if __name__ == "__main__":
    main()
