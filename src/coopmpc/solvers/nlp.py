"""Back-ends built on CasADi's ``nlpsol`` (``ipopt``, ``fatrop``), sharing one mechanism.

The NLP is the stage-wise MX transcription of the OCP (the RK4 step and the
constraints stay function calls). With ``compile: true`` (the default) the oracle
functions the solver evaluates at every iteration (the cost and the constraints at every
trial point, the constraint Jacobian, the cost gradient and, for exact-Hessian solvers,
the Hessian of the Lagrangian) are generated to C once, compiled (``coopmpc.codegen``,
cached on disk by a hash of the problem) and put in ``nlpsol``'s function cache in place
of its own; without a compiler CasADi's virtual machine evaluates them, with a warning.
"""

from __future__ import annotations

import time
from typing import Any, ClassVar

import casadi as ca
import numpy as np
from pydantic import ConfigDict, Field, model_validator

from coopmpc import interrupts
from coopmpc.codegen import (
    compile_functions,
    resolved,
    still_compiling,
    wait_for_compiler,
)
from coopmpc.ocp import OptimalControlProblem, one_sweep
from coopmpc.solvers import BackendOptions, Solution, judged, register

IPOPT_DEFAULTS: dict[str, Any] = {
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

FATROP_DEFAULTS: dict[str, Any] = {
    "print_time": False,
    "structure_detection": "auto",
    "fatrop": {"print_level": 0, "tol": 1e-8, "max_iter": 200},
}


def _probe(plugin: str, options: dict[str, Any]) -> None:
    """Let the plugin itself check options on a one-variable problem (unknown names, wrong types)."""
    x = ca.SX.sym("x")
    try:
        ca.nlpsol("probe", plugin, {"x": x, "f": x * x}, options)
    except RuntimeError as e:
        lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
        reason = next(
            (ln.split(": ", 1)[-1] for ln in lines if "No such" in ln or "Unknown option" in ln), None
        )
        if reason is None:
            reason = "wrong type or value" if any("type mismatch" in ln for ln in lines) else lines[-1]
        raise ValueError(
            f"{plugin} rejects the options {sorted(options)}: {reason} (the {plugin} and CasADi "
            "documentation list the options)"
        ) from None


class NlpsolOptions(BackendOptions):
    """``compile`` and any options of the plugin (``ipopt.tol``, ``print_time``, ...), checked by it."""

    model_config = ConfigDict(extra="allow")
    plugin: ClassVar[str] = ""
    defaults: ClassVar[dict[str, Any]] = {}

    @model_validator(mode="after")
    def _plugin_accepts(self) -> NlpsolOptions:
        extra = dict(self.model_extra or {})
        if extra:
            _probe(self.plugin, {**self.probe_defaults(), **extra})
        return self

    @classmethod
    def probe_defaults(cls) -> dict[str, Any]:
        """The defaults that a one-variable problem takes too (silent output)."""
        return {k: v for k, v in cls.defaults.items() if k != "structure_detection"}


class IpoptOptions(NlpsolOptions):
    """ipopt: ``compile``, ``exact_hessian_retry`` and any IPOPT option as ``ipopt.<name>`` (or a
    CasADi nlpsol option)."""

    plugin: ClassVar[str] = "ipopt"
    defaults: ClassVar[dict[str, Any]] = IPOPT_DEFAULTS

    exact_hessian_retry: bool | None = Field(
        None,
        description="a solve that ends without a solution on the L-BFGS Hessian is solved once more from "
        "the same warm start on the exact Hessian; default: without a time limit (built at the first such "
        "solve), not with one (true then builds it with the back-end)",
    )


class FatropOptions(NlpsolOptions):
    """fatrop: ``compile`` and any fatrop option in ``fatrop: {...}`` (or a CasADi nlpsol option)."""

    plugin: ClassVar[str] = "fatrop"
    defaults: ClassVar[dict[str, Any]] = FATROP_DEFAULTS


class NlpsolBackend:
    """An ``nlpsol`` plugin on the OCP; subclasses set ``plugin``, ``defaults``, ``Options``, oracles."""

    name = "nlpsol"
    plugin = ""
    defaults: dict[str, Any] = {}
    Options: ClassVar[type[NlpsolOptions]] = NlpsolOptions
    #: the functions compiled: IPOPT evaluates the constraints at every trial point of its line
    #: search, in CasADi's VM 0.4-0.5 of a paper-1 solve's time when only the derivatives were
    oracles: tuple[str, ...] = ("nlp_f", "nlp_g", "nlp_jac_g", "nlp_grad_f")

    def __init__(self, ocp: OptimalControlProblem, options: dict[str, Any], time_limit: float | None) -> None:
        self.ocp, self.time_limit = ocp, time_limit
        self.given = dict(options)  # as given: a variant of this back-end starts from them
        self.checked = checked = self.Options.model_validate(options)
        compile_code, self.slack_tol = checked.compile, checked.slack_tol
        options = dict(checked.model_extra or {})
        self.options = {**self.defaults, **self.plugin_options(ocp), **options}
        if time_limit is not None:
            self.options.update(self.time_limit_option(time_limit))
        nlp = ocp.transcribe(ca.MX)[0] if ocp.soft is None else ocp.soft_nlp(ca.MX)
        # the constraint Jacobian in one sweep of its directions (as rti's linearisation); nlpsol
        # passes its verbose and regularity_check to the oracle only without oracle_options
        passed = {k: self.options[k] for k in ("verbose", "regularity_check") if k in self.options}
        given_oracle = self.options.get("oracle_options", {})
        self.options["oracle_options"] = {**one_sweep(nlp["x"].numel()), **passed, **given_oracle}
        solver = ca.nlpsol("ocp", self.plugin, nlp, self.options)
        self._nlp = nlp
        #: the compiled oracles (some perhaps still compiling), and whether the solver runs
        #: in CasADi's virtual machine until they are ready
        self._oracles: dict[str, Any] = {}
        self._on_vm = False
        if self.options.get("ipopt.hessian_approximation") == "exact" and "nlp_hess_l" not in self.oracles:
            self.oracles = (*self.oracles, "nlp_hess_l")
        if compile_code:  # nlpsol's function cache, prepopulated with the compiled oracles
            oracles = [solver.get_function(name) for name in self.oracles]
            compiled = compile_functions(oracles, checked.wait_for_compiler)
            self._oracles = dict(zip(self.oracles, compiled, strict=True))
            self._on_vm = still_compiling(self._oracles.values())
            if not self._on_vm:
                solver = self._with_cache()
        self.solver = solver
        self.options["compile"] = compile_code

    def _with_cache(self) -> ca.Function:
        """The nlpsol with its function cache prepopulated with the compiled oracles."""
        options = {k: v for k, v in self.options.items() if k != "compile"}  # compile: ours, reported
        cache = {name: resolved(f) for name, f in self._oracles.items()}
        return ca.nlpsol("ocp", self.plugin, self._nlp, {**options, "cache": cache})

    def compiling(self) -> bool:
        """Whether the solver still runs in CasADi's virtual machine while its oracles are
        compiled; once they are, the solver is rebuilt on them (here, so at the next solve)."""
        if self._on_vm and not still_compiling(self._oracles.values()):
            self.solver, self._on_vm = self._with_cache(), False
        return self._on_vm

    def wait_for_compiler(self) -> None:
        """Wait for the oracles compiled in the background (and take them)."""
        wait_for_compiler(self._oracles.values())
        self.compiling()

    def plugin_options(self, ocp: OptimalControlProblem) -> dict[str, Any]:
        """Options that depend on the problem."""
        return {}

    def time_limit_option(self, seconds: float) -> dict[str, Any]:
        """The plugin's wall-time limit option."""
        return {}

    def solve(self, x0: np.ndarray, w_guess: np.ndarray, lam_guess: np.ndarray | None) -> Solution:
        """One solve to convergence from the warm start (of the softened problem if the OCP has
        slacks: the slacks start at zero)."""
        ocp, soft = self.ocp, self.ocp.soft
        w0, lbx, ubx = w_guess, ocp.lbw, ocp.ubw
        if soft is not None:
            w0 = soft.embed(w_guess)
            lbx = soft.embed(ocp.lbw)  # slacks >= 0
            ubx = soft.embed(ocp.ubw, np.full(soft.n, np.inf))
        args = dict(x0=w0, p=ocp.parameters(x0), lbx=lbx, ubx=ubx, lbg=ocp.lbg, ubg=ocp.ubg)
        if lam_guess is not None:
            args["lam_g0"] = lam_guess
        self.compiling()  # takes the compiled oracles once they are ready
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
        slack = None
        if soft is not None:
            w, slack = w[soft.hard_index], w[soft.slack_index]
        solved = bool(stats["success"]) and bool(np.all(np.isfinite(w)))
        success, softened, rel = judged(ocp, solved, slack, self.slack_tol)
        return Solution(
            w=w,
            lam_g=np.array(out["lam_g"]).ravel(),
            success=success,
            status=str(stats["return_status"]),
            iterations=int(stats.get("iter_count", 0)),
            solve_time=elapsed,
            # the cost J alone (the penalty on the slacks left out)
            objective=float(out["f"])
            - (0.0 if slack is None else ocp.situation.slack_weight * float(np.sum(slack))),
            softened=softened,
            slack=rel,
        )


@register("ipopt")
class IpoptBackend(NlpsolBackend):
    """IPOPT (interior point, L-BFGS Hessian, MUMPS): the reference back-end."""

    name = "ipopt"
    plugin = "ipopt"
    defaults = IPOPT_DEFAULTS
    Options = IpoptOptions

    def __init__(self, ocp: OptimalControlProblem, options: dict[str, Any], time_limit: float | None) -> None:
        super().__init__(ocp, options, time_limit)
        retry = self.checked.exact_hessian_retry
        self.retry = (time_limit is None if retry is None else retry) and (
            self.options["ipopt.hessian_approximation"] != "exact"
        )
        self._exact: IpoptBackend | None = None  # the retry's back-end, once a solve needed it
        if self.retry and time_limit is not None:  # no sample under a time limit waits for its build
            self.exact_hessian()

    def time_limit_option(self, seconds: float) -> dict[str, Any]:
        """IPOPT's wall-time limit."""
        return {"ipopt.max_wall_time": float(seconds)}

    def exact_hessian(self) -> IpoptBackend:
        """This back-end on the exact Hessian of the Lagrangian, compiled as the back-end is
        (``compile``, ``wait_for_compiler``): built at the first solve that needs it, its oracles
        other than the Hessian are the back-end's own (cache hits). The Hessian, 15-19 MB of C for
        the paper teams (33-51 MB with spheres), compiles at -O1 in 2-23 min, in the background
        unless told to wait, while CasADi's virtual machine solves (9.5x slower: 180 against 19 ms
        per evaluation on paper-2). A larger team's Hessian (570-700 MB) stays in the virtual
        machine: its build takes 11-85 s and up to 6.5 GB of memory (tiago-3-table), then seconds
        per iteration (docs/solvers.md)."""
        if self._exact is None:
            options = {
                **self.given,
                "ipopt.hessian_approximation": "exact",
                "exact_hessian_retry": False,
            }
            self._exact = IpoptBackend(self.ocp, options, self.time_limit)
        return self._exact

    def solve(self, x0: np.ndarray, w_guess: np.ndarray, lam_guess: np.ndarray | None) -> Solution:
        """One solve to convergence on the L-BFGS Hessian; one that ends without a solution
        (neither a success nor softened: the iteration limit, a restoration failure, an
        evaluation error) is solved again from the same warm start on the exact Hessian, unless
        it ran out of its wall time or a signal stopping the run cut it (IPOPT returns from a
        Ctrl-C as from a failure; a retry then would build, and compile, the exact Hessian).
        The quasi-Newton steps can stall where the constraints' curvature decides, near a
        singularity or a bound the plan meets at a corner: on random paper-2 scenes the IPOPT
        rescue of ``rti`` ended at its iteration limit in states where the exact Hessian solved
        the softened OCP with zero slack in 24-36 iterations (docs/safety.md)."""
        sol = super().solve(x0, w_guess, lam_guess)
        ended = sol.success or sol.softened or sol.status == "Maximum_WallTime_Exceeded"
        stopping = interrupts.received() is not None  # cut by Ctrl-C or SIGTERM: the run is stopping
        if ended or stopping or not self.retry:
            return sol
        retry = self.exact_hessian().solve(x0, w_guess, lam_guess)
        retry.status = f"{sol.status} on L-BFGS, then on the exact Hessian: {retry.status}"
        retry.iterations += sol.iterations
        retry.solve_time += sol.solve_time
        return retry


@register("fatrop")
class FatropBackend(NlpsolBackend):
    """fatrop: structure-exploiting interior point for optimal control (exact Hessian, Riccati)."""

    name = "fatrop"
    plugin = "fatrop"
    defaults = FATROP_DEFAULTS
    Options = FatropOptions
    oracles = (*NlpsolBackend.oracles, "nlp_hess_l")

    def plugin_options(self, ocp: OptimalControlProblem) -> dict[str, Any]:
        """The gap rows are equalities; fatrop detects the stage structure from them."""
        return {"equality": list(ocp.equality)}
