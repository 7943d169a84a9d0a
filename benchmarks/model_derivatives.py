"""What the model's derivatives cost: ``python benchmarks/model_derivatives.py [TEAM ...]``.

The linearisation of ``rti`` and ``sqp`` is dominated, on the large teams, by the derivatives of
one interval: the RK4 step F(x, u, theta), four calls of f per substep each differentiated
through f's Jacobian, and the state constraints g(x, env) at every substep's end. Two forms of
those Jacobians, compiled the way the OCP's are, side by side per team:

- ``new``, what the OCP uses: f's Jacobian in the implicit form
  (:func:`coopmpc.system.dynamics_jacobian`: the object's acceleration differentiated through
  the residual of the closed chain's Newton-Euler equations, ``df2/dz = -M~^-1 d residual/dz``,
  from one :func:`coopmpc.system.closed_chain_jacobian` per kind of agent), and g's Jacobian
  block by block over its kinds of rows (:func:`coopmpc.constraints.row_block_jacobian`);
- ``direct``: CasADi's AD of f's and g's own expressions (f through ``solve(M~, ...)``, the mass
  matrices and the Christoffel terms), what the OCP used before.

Prints one table: the operations of f's and g's Jacobians (with those of the functions they
call), the compile time of the interval's Jacobian d[F; g(substeps)]/d(x, u) (0 when it came
from the cache), and the median time of one evaluation of it (compiled; the two forms' calls
interleaved), with the ratio direct / new.
Both forms are checked to agree (relative 1e-9) before they are timed.
"""

from __future__ import annotations

import argparse
import sys
import time

import casadi as ca
import numpy as np

from coopmpc import build, load_scenario
from coopmpc.codegen import compile_function_info
from coopmpc.ocp import rk4_step
from coopmpc.system import CALL_DERIVATIVES

TEAMS = ["paper-1", "paper-2", "ground-4-3d", "aerial-2-bar", "tiago-3-table"]


def interval_jacobian(
    f: ca.Function, g: ca.Function, env: np.ndarray, h: float, substeps: int
) -> ca.Function:
    """(x, u, theta) -> d[F; g at the substeps' ends]/d(x, u) of one interval, with f and g called
    (MX), as in the transcription."""
    F = rk4_step(f, h, substeps, ca.MX)
    x, u, theta = (ca.MX.sym(F.name_in(k), F.size1_in(k)) for k in range(3))
    x_next, x_sub = F(x, u, theta)
    states = [x_sub[:, j] for j in range(substeps - 1)] + [x_next]
    out = ca.vertcat(x_next, *[g(s, env) for s in states])
    return ca.Function("interval_jacobian", [x, u, theta], [ca.jacobian(out, ca.vertcat(x, u))])


def operations(fn: ca.Function) -> int:
    """Elementary operations of one evaluation of fn: an SX function's instructions; an MX
    function's nodes, each call counted with the operations of the function it calls."""
    if fn.is_a("SXFunction"):
        return fn.n_instructions()
    nodes = (fn.instruction_MX(k) for k in range(fn.n_instructions()))
    return sum(operations(node.which_function()) if node.is_call() else 1 for node in nodes)


def median_times(functions: dict[str, ca.Function], args: list[np.ndarray], repeats: int) -> dict[str, float]:
    """Median seconds of one call of each function, the calls interleaved (the machine's load
    drifts alike for all of them)."""
    times: dict[str, list[float]] = {name: [] for name in functions}
    for _ in range(repeats):
        for name, fn in functions.items():
            start = time.perf_counter()
            fn(*args)
            times[name].append(time.perf_counter() - start)
    return {name: float(np.median(t)) for name, t in times.items()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("teams", nargs="*", default=TEAMS)
    parser.add_argument("--repeats", type=int, default=200, help="timed evaluations per form")
    args = parser.parse_args(argv)
    rows = []
    for team in args.teams:
        problem = build(load_scenario(team))
        system, config = problem.system, problem.config
        x, u, theta = system.x_sym, system.u_sym, system.theta_sym
        g = problem.state_set.function
        x_g, env = (ca.SX.sym(g.name_in(k), g.size1_in(k)) for k in range(2))
        forms = {
            "new": (system.f_param, g),
            "direct": (
                ca.Function("f", [x, u, theta], [system.f_param(x, u, theta)], CALL_DERIVATIVES),
                ca.Function("g", [x_g, env], [g(x_g, env)], CALL_DERIVATIVES),
            ),
        }
        point = [problem.x0, system.holding_wrench(problem.x0), np.array(system.theta_nominal)]
        compiled, values, row = {}, {}, {}
        for name, (f_form, g_form) in forms.items():
            jac = interval_jacobian(f_form, g_form, problem.state_set.env0, config.h, config.rk_substeps)
            info = compile_function_info(jac)
            compiled[name] = info.function
            values[name] = np.array(info.function(*point))
            row[name] = [operations(f_form.jacobian()), operations(g_form.jacobian())]
            row[name].append(info.compile_seconds)
        scale = np.abs(values["direct"]).max()
        if np.abs(values["new"] - values["direct"]).max() > 1e-9 * scale:
            raise SystemExit(f"{team}: the two forms of the interval's Jacobian differ")
        for name, seconds in median_times(compiled, point, args.repeats).items():
            row[name].append(seconds)
        rows.append((team, system.nx, system.nu, row["new"], row["direct"]))
        print(f"{team} done", file=sys.stderr, flush=True)
    pair = f"{'new':>9}{'direct':>9}"
    print(
        f"{'team':<15}{'nx':>4}{'nu':>4} | {'ops of jac f':>18} | {'ops of jac g':>18} | "
        f"{'compile [s]':>18} | {'interval [ms]':>18} | {'direct/new':>10}"
    )
    print(f"{'':<23} | {pair} | {pair} | {pair} | {pair} |")
    for team, nx, nu, new, direct in rows:
        cells = [f"{a:>9,}{b:>9,}" for a, b in zip(new[:2], direct[:2], strict=True)]
        cells.append(f"{new[2]:>9.1f}{direct[2]:>9.1f}")
        cells.append(f"{1e3 * new[3]:>9.3f}{1e3 * direct[3]:>9.3f}")
        print(f"{team:<15}{nx:>4}{nu:>4} | " + " | ".join(cells) + f" | {direct[3] / new[3]:>10.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
