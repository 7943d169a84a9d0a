"""One build, many situations: a sweep of paper-1 measured, parametric against constants.

Run with ``python benchmarks/parameter_sweep.py [--duration S]``. paper-1 over 5
obstacle positions, 3 goals and 3 object masses (45 situations), each closed loop run
twice with ``rti``: with the situation as runtime parameters (the default) and with it
compiled in as constants (``controller.parametric: false``). Prints one row per case
(the largest difference of the two trajectories and inputs, and the parametric run's
verdict) and a summary: how many files the compiled cache gained after the first case
(0 means every function compiled once), the build time per case from the cache, and
what one compile of the constant variant costs.

The trajectory comparison runs on CasADi's virtual machine (both variants alike); the
cache count and timings use compiled code in a fresh cache folder.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from test_parameters import sweep_cases  # noqa: E402  (the same 45 situations as the test)

import coopmpc  # noqa: E402
from coopmpc.analysis import compute_metrics  # noqa: E402
from coopmpc.solvers import make_backend  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=5.0, help="simulated time per case [s]")
    args = parser.parse_args()
    base = coopmpc.load_scenario("paper-1")
    cache = Path(tempfile.mkdtemp(prefix="coopmpc-sweep-"))
    os.environ["COOPMPC_CACHE"] = str(cache)
    rows, builds, first_files = [], [], None
    print(
        f"{'case':>4}  {'obstacle x, y':>14}  {'goal x, y':>11}  {'mass':>5}  {'max |dx|':>9}  "
        f"{'max |du|':>9}  {'violations':>10}  {'fallbacks':>9}"
    )
    for k, changes in enumerate(sweep_cases()):
        scenario = base.with_changes(changes)
        start = time.perf_counter()
        problem = coopmpc.build(scenario)
        make_backend("rti", problem.ocp(), {"compile": True})  # compiled: from the cache after case 0
        builds.append(time.perf_counter() - start)
        files = sorted(p.name for p in cache.iterdir())
        first_files = first_files or files
        a = coopmpc.simulate(problem, solver="rti", duration=args.duration, solver_options={"compile": False})
        constant = scenario.with_changes({"controller.parametric": False})
        b = coopmpc.simulate(
            constant, solver="rti", duration=args.duration, solver_options={"compile": False}
        )
        m = compute_metrics(a)
        dx, du = float(np.abs(a.x - b.x).max()), float(np.abs(a.u - b.u).max())
        rows.append((dx, du, m.violation_points, m.fallbacks, files == first_files))
        c, g, mass = changes["obstacles.0.center"], changes["object_pose_des"], changes["object.mass"]
        print(
            f"{k:>4}  {c[0]:>6.1f}, {c[1]:>5.1f}  {g[0]:>5.1f}, {g[1]:>4.1f}  {mass:>5.2f}  "
            f"{dx:>9.1e}  {du:>9.1e}  {m.violation_points:>10}  {m.fallbacks:>9}"
        )
    start = time.perf_counter()
    constant = coopmpc.build(base.with_changes({**sweep_cases()[-1], "controller.parametric": False}))
    make_backend("rti", constant.ocp(), {"compile": True})
    constant_compile = time.perf_counter() - start
    dx = max(r[0] for r in rows)
    du = max(r[1] for r in rows)
    print()
    print(
        f"cases {len(rows)}; largest trajectory difference {dx:.1e}, input difference {du:.1e} "
        f"(target 1e-9): {'met' if max(dx, du) <= 1e-9 else 'NOT met'}"
    )
    print(
        f"compiled cache: {len(first_files)} files after the first case, unchanged after every later one: "
        f"{all(r[4] for r in rows)}"
    )
    print(
        f"build + rti back-end per case: first {builds[0]:.1f} s (compiles), then median "
        f"{np.median(builds[1:]):.2f} s (cache hits); one constant-situation build with its compile: "
        f"{constant_compile:.1f} s"
    )
    print(f"violations {sum(r[2] for r in rows)}, fallbacks {sum(r[3] for r in rows)} over all cases")
    return 0


if __name__ == "__main__":
    sys.exit(main())
