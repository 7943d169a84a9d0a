"""IPOPT through CasADi's ``nlpsol``: the reference back-end."""

from __future__ import annotations

import time
from typing import Any

import casadi as ca
import numpy as np

from coopmpc.ocp import OptimalControlProblem
from coopmpc.solvers import Solution, register

DEFAULTS: dict[str, Any] = {
    "ipopt.print_level": 0,
    "ipopt.sb": "yes",
    "print_time": False,
    "ipopt.tol": 1e-8,
    "ipopt.max_iter": 200,
    "ipopt.mu_strategy": "adaptive",
    # The exact Hessian of the Lagrangian through the RK4 steps is large (about 1e6
    # operations per stage); L-BFGS converges to the same tolerance several times faster.
    "ipopt.hessian_approximation": "limited-memory",
    "ipopt.warm_start_init_point": "yes",
    "ipopt.bound_relax_factor": 0.0,  # the input bounds hold exactly, not to 1e-8
    "ipopt.warm_start_bound_push": 1e-8,
    "ipopt.warm_start_mult_bound_push": 1e-8,
}


@register("ipopt")
class IpoptBackend:
    """Interior-point solve to convergence with IPOPT (L-BFGS Hessian by default, MUMPS)."""

    name = "ipopt"

    def __init__(self, ocp: OptimalControlProblem, options: dict[str, Any], time_limit: float | None) -> None:
        self.ocp = ocp
        self.options = {**DEFAULTS, **options}
        if time_limit is not None:
            self.options["ipopt.max_wall_time"] = float(time_limit)
        self.solver = ca.nlpsol("ocp", "ipopt", ocp.nlp, self.options)

    def solve(self, x0: np.ndarray, w_guess: np.ndarray, lam_guess: np.ndarray | None) -> Solution:
        """One IPOPT solve from the warm start."""
        ocp = self.ocp
        args = dict(x0=w_guess, p=ocp.parameters(x0), lbx=ocp.lbw, ubx=ocp.ubw, lbg=ocp.lbg, ubg=ocp.ubg)
        if lam_guess is not None:
            args["lam_g0"] = lam_guess
        start = time.perf_counter()
        try:
            out = self.solver(**args)
        except RuntimeError as e:  # evaluation errors (NaN in the model) come as exceptions
            return Solution(
                w_guess,
                np.zeros(len(ocp.lbg)),
                False,
                f"error: {e}",
                0,
                time.perf_counter() - start,
                float("nan"),
            )
        elapsed = time.perf_counter() - start
        stats = self.solver.stats()
        w = np.array(out["x"]).ravel()
        return Solution(
            w=w,
            lam_g=np.array(out["lam_g"]).ravel(),
            success=bool(stats["success"]) and bool(np.all(np.isfinite(w))),
            status=str(stats["return_status"]),
            iterations=int(stats.get("iter_count", 0)),
            solve_time=elapsed,
            objective=float(out["f"]),
        )
