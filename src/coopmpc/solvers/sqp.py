"""Sequential quadratic programming: ``sqp`` (converged) and ``rti`` (real-time iteration).

Both linearise the stage-wise NLP of :meth:`OptimalControlProblem.transcribe` (MX:
the RK4 step and the constraints are function calls, so their derivatives are
generated once per function, not expanded through the whole horizon), take the
Gauss-Newton Hessian (the cost is quadratic, so it is the cost's exact Hessian and
constant; the constraints' curvature is left out, as in acados' default) and solve
the QP condensed onto the inputs with DAQP, hot-started
(:mod:`coopmpc.solvers.condensing`; short horizons), or stage-wise with HPIPM's
Riccati-based interior-point method through CasADi's ``conic`` (long horizons and the
softened QP): the option ``qp``.

- ``sqp`` iterates to a KKT point with a backtracking line search on the
  l1 merit function ``J + mu |violation|_1``, and a Levenberg-Marquardt term on the
  Hessian that grows on each rejected full step and shrinks on each accepted one
  (see :meth:`_SqpBase.converge`).
- ``rti`` takes one full SQP step per sample from the shifted previous solution,
  as acados' SQP_RTI: the *preparation* (linearisation at the shifted guess, and the
  condensing) does not need the new measurement, only the *feedback* (the QP) does;
  both times are reported. The first call is solved to convergence (an initialisation; under a
  time limit a feasible iterate will do, and one that is not goes on from where it was cut at
  the next sample, while the controller brakes), and every
  iterate's constraint violation is checked: above ``violation_tol`` the step is
  reported as failed and the controller falls back.

  The first interval is the one the plant will run: after the step, the path
  constraints over it (the states at the RK4 substeps and at F(x_0, u_0), the
  torques) are evaluated on the nonlinear model. The QP only kept their
  linearisation, which is off by the step's second order (on paper-1 by 5 % of a
  speed bound). They must hold with ``first_interval_margin`` of the backoff kept
  (0.5: bounds tightened by backoff / 2); while they do not, another SQP step is
  taken from the new iterate (at most ``max_corrections``), and if that does not
  suffice the step is reported as failed. The applied input is thus admissible on
  the model, not only on its linearisation.

Softened constraints (the OCP's :class:`~coopmpc.ocp.SoftConstraints`): ``sqp`` solves
the hard QP at every iteration and, once one is infeasible, goes on with the softened QP
(elastic mode, :meth:`_SqpBase.converge`). ``rti`` takes its one hard step; when that QP is
infeasible, or the step leaves the model's constraints violated beyond ``violation_tol``,
it solves the sample's softened OCP to convergence instead (:meth:`RtiBackend.softened`,
with IPOPT unless ``rescue: sqp``): one softened step from a linearisation that admits no
hard step is not a plan to apply.
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import casadi as ca
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from coopmpc.codegen import (
    NumpyCall,
    compile_functions,
    still_compiling,
    wait_for_compiler,
)
from coopmpc.ocp import OptimalControlProblem, Sensitivities, one_sweep
from coopmpc.solvers import Backend, BackendOptions, Solution, judged, register
from coopmpc.solvers.condensing import CondensedQP

#: ``qp: auto`` condenses (DAQP) up to this many inputs over the horizon (N nu), measured:
#: docs/solvers.md, "The QP solver"
DENSE_QP_MAX_INPUTS = 80


class HpipmOptions(BaseModel):
    """Options of HPIPM's interior-point method (its ``d_ocp_qp_ipm_arg``), as CasADi passes them."""

    model_config = ConfigDict(extra="forbid")

    # HPIPM boxes every state (infinite bounds become 1e8), which makes tighter residuals
    # unreachable within its iteration limit on these problems
    iter_max: int = Field(300, gt=0)
    mode: Literal["speed_abs", "speed", "balance", "robust"] = "robust"
    res_g_max: float = Field(1e-6, gt=0)
    res_b_max: float = Field(1e-6, gt=0)
    res_d_max: float = Field(1e-6, gt=0)
    res_m_max: float = Field(1e-6, gt=0)
    mu0: float | None = Field(None, gt=0)
    alpha_min: float | None = Field(None, gt=0)
    reg_prim: float | None = Field(None, ge=0)
    warm_start: int | None = Field(None, ge=0, le=2)
    pred_corr: int | None = Field(None, ge=0, le=1)
    ric_alg: int | None = Field(None, ge=0, le=1)

    def casadi(self) -> dict[str, Any]:
        """The options CasADi's ``hpipm`` dict takes (unset ones left to HPIPM's mode)."""
        return {k: v for k, v in self.model_dump().items() if v is not None}


class SqpOptions(BackendOptions):
    """Options of ``sqp`` and ``rti`` (see the module docstring)."""

    max_iter: int = Field(200, gt=0)
    tol_step: float = Field(1e-6, gt=0)
    tol_violation: float = Field(1e-6, gt=0)
    tol_kkt: float = Field(
        1e-6, gt=0, description="stationarity and complementarity, relative to the cost gradient"
    )
    violation_tol: float = Field(
        1.0, gt=0, description="rti: largest acceptable constraint violation of an iterate"
    )
    first_interval_margin: float = Field(
        0.5, ge=0, description="rti: share of the backoff the first input keeps"
    )
    max_corrections: int = Field(3, ge=0, description="rti: extra SQP steps per sample to keep it")
    softened_max_iter: int = Field(
        30, gt=0, description="rti: SQP iterations for a sample solved on the softened OCP; then it brakes"
    )
    rescue: Literal["ipopt", "sqp"] = Field(
        "ipopt",
        description="rti: what solves a sample whose hard step is inadmissible, on the softened OCP: ipopt "
        "(interior point, built at the first such sample) or sqp (elastic SQP, softened_max_iter)",
    )
    regularization: float = Field(1e-6, ge=0, description="added to the QP Hessian")
    qp: Literal["auto", "daqp", "hpipm"] = Field(
        "auto",
        description="the QP solver: daqp (the QP condensed onto the inputs, DAQP's dual active set with "
        "a hot start), hpipm (the stage-wise QP, HPIPM's Riccati interior point) or auto (daqp up to "
        f"{DENSE_QP_MAX_INPUTS} inputs over the horizon, hpipm above; the softened QP is always HPIPM's)",
    )
    regularization_max: float = Field(1e4, gt=0, description="sqp: Levenberg-Marquardt bound")
    hpipm: HpipmOptions = HpipmOptions()


class RtiOptions(SqpOptions):
    """Options of ``rti``: those of ``sqp``, and how its linearisation differentiates the RK4 step."""

    sensitivities: Sensitivities = Field(
        "exact",
        description="exact (f's Jacobian at every RK4 stage) or frozen (at each substep's start only: "
        "an inexact linearisation, a quarter of the model's derivatives; docs/solvers.md)",
    )


@contextlib.contextmanager
def _silenced_stdout() -> Iterator[None]:
    """Silence the C-level standard output (CasADi's HPIPM interface prints its set-up there)."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 1)
            yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def _excess(g: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """How far each entry of g lies outside [lower, upper] (0 inside)."""
    return np.maximum(np.maximum(lower - g, g - upper), 0.0)


def _violation(g: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> float:
    """Largest violation of lower <= g <= upper."""
    return float(np.max(_excess(g, lower, upper), initial=0.0))


def _linearisation(name: str, nlp: dict) -> ca.Function:
    """(w, p) -> (g, dg/dw, grad J) of a transcribed NLP."""
    w = nlp["x"]
    jac = ca.jacobian(nlp["g"], w, {"helper_options": one_sweep(w.numel())})
    return ca.Function(name, [w, nlp["p"]], [nlp["g"], jac, ca.gradient(nlp["f"], w)])


class GaussNewtonQP:
    """Linearisation of the OCP and its QP, built (and compiled) once."""

    def __init__(self, ocp: OptimalControlProblem, options: dict[str, Any]) -> None:
        self.ocp = ocp
        self.margin = options["first_interval_margin"]
        self.regularization = options["regularization"]
        nlp, _, _, _, ng_stage = ocp.transcribe(ca.MX, first=True)
        first = nlp.pop("first")
        w, p = nlp["x"], nlp["p"]
        functions = [_linearisation("coopmpc_lin", nlp)]
        if options.get("sensitivities", "exact") == "frozen":
            # rti's one step per sample; convergence (the first call, a rescue by sqp) keeps the
            # exact derivatives: the l1 merit of the exact problem does not descend along
            # inexact steps near its solution, and full inexact steps from a cold start diverge
            frozen = ocp.transcribe(ca.MX, sensitivities="frozen")[0]
            functions.append(_linearisation("coopmpc_lin_frozen", frozen))
        # the residuals, and the path constraints of the first interval run from x_0 with u_0:
        # what the plant meets next, from the measured state once a step has made x_0 x(t_i)
        # (rti checks them), formed from the evaluations of stage 0's rows
        res = ca.Function("coopmpc_res", [w, p], [nlp["g"], nlp["f"], first])
        functions.append(res)
        if options["compile"]:
            functions = compile_functions(functions, options["wait_for_compiler"])
        self.lin, *step_lin, self.res = functions
        #: the linearisation of rti's step per sample (the frozen one, or the same as lin)
        self.step_lin = step_lin[0] if step_lin else self.lin
        self._lin_np, self._step_lin_np, self._res_np = (
            NumpyCall(fn) for fn in (self.lin, self.step_lin, self.res)
        )
        N, nx, nu = ocp.N, ocp.system.nx, ocp.system.nu
        qp_solver = options["qp"]
        if qp_solver == "auto":
            qp_solver = "daqp" if N * nu <= DENSE_QP_MAX_INPUTS else "hpipm"
        self.qp_solver = qp_solver
        self.x0_rows = slice(nx, 2 * nx)  # g = [gap_0, x_0 - x(t_i), ...]
        self.eye = ca.DM.eye(ocp.layout.nw)
        self._version = self._cost_version = -1
        self.refresh()
        _, A, _ = self.lin(np.zeros(ocp.layout.nw), ocp.parameters(ocp.x_des))
        self.A_sparsity = A.sparsity()
        rows, cols = self.A_sparsity.get_triplet()
        self._A_rows, self._A_cols = np.array(rows, int), np.array(cols, int)
        self.dense = (
            CondensedQP(ocp.layout, np.array(ocp.equality), self.x0_rows, (self._A_rows, self._A_cols))
            if qp_solver == "daqp"
            else None
        )
        qp_opts = {
            "N": N,
            "nx": [nx] * (N + 1),
            "nu": [nu] * N + [0],
            "ng": ng_stage,
            "hpipm": options["hpipm"],
            "error_on_fail": False,
        }
        with _silenced_stdout():  # set-up and first call (memory allocation) print the structure
            self.qp = ca.conic("ocp_qp", "hpipm", {"h": self.H.sparsity(), "a": A.sparsity()}, qp_opts)
            self.qp(
                h=self.H, g=np.zeros(ocp.layout.nw), a=A, lba=self.lbg, uba=self.ubg, lbx=ocp.lbw, ubx=ocp.ubw
            )
        state = np.zeros(len(self.lbg), bool)
        if ocp.soft is not None:
            state[ocp.soft.rows] = True
        #: the rows of g: the softened state rows, and the others (gaps, initial state, torques)
        self.state_rows, self.hard_rows = np.flatnonzero(state), np.flatnonzero(~state)
        self.not_x0 = np.ones(ocp.layout.nw, bool)  # the entries of w other than x_0
        self.not_x0[ocp.layout.x_index(0)] = False
        self.soft_qp = None
        soft = ocp.soft
        if soft is not None:  # the softened QP (slacks as inputs of their stage), for when the hard one fails
            nw = ocp.layout.nw
            nws = soft.layout.nw
            self.embedding = ca.DM(
                ca.Sparsity.triplet(nw, nws, list(range(nw)), soft.hard_index.tolist()), 1.0
            )
            slacks = soft.slack_index.tolist()
            self.embedding_slacks = ca.DM(ca.Sparsity.triplet(soft.n, nws, list(range(soft.n)), slacks), 1.0)
            self.slack_eye = ca.DM(ca.Sparsity.triplet(nws, nws, slacks, slacks), 1.0)
            self._version = -1
            self.refresh()  # E diag(scale) for the current bounds
            A_soft = self.soft_matrix(A)
            H_soft = self.soft_hessian(self.H)
            with _silenced_stdout():
                self.soft_qp = ca.conic(
                    "soft_ocp_qp",
                    "hpipm",
                    {"h": H_soft.sparsity(), "a": A_soft.sparsity()},
                    {**qp_opts, "nu": [nu + n for n in soft.layout.ns] + [0]},
                )

    def refresh(self) -> None:
        """Take the OCP's current situation: the cost Hessian (weights, terminal weight) and the
        bounds. Cheap when nothing changed (the OCP's ``version`` is the same)."""
        ocp = self.ocp
        if ocp.version == self._version:
            return
        if ocp.cost_version != self._cost_version:
            # the Hessian of the quadratic cost; P is only semidefinite (zero on the redundant q
            # block of x_N): regularised in :meth:`hessian` (the sum keeps the stage-wise sparsity)
            self.H_cost = ocp.cost_hessian(ocp.parameters(ocp.x_des))
            self.H_cost_dense = np.array(self.H_cost.full())
            self.H = self.hessian(self.regularization)
            self._cost_version = ocp.cost_version
        self.lbg, self.ubg = ocp.lbg, ocp.ubg
        if hasattr(self, "embedding_slacks") and ocp.slack_scale is not getattr(self, "_slack_scale", None):
            # only when the limits change (the OCP keeps its slack_scale array otherwise)
            self._slack_scale = ocp.slack_scale
            self.E_scaled = ocp.soft.E @ ca.diag(ca.DM(ocp.slack_scale)) @ self.embedding_slacks
        self.first_lower, self.first_upper = ocp.interval_bounds(self.margin * ocp.situation.limits.backoff)
        self._version = ocp.version

    def soft_matrix(self, A: ca.DM) -> ca.DM:
        """The constraint Jacobian of the softened QP: A in the soft layout, plus E diag(scale)
        on the slacks."""
        return ca.mtimes(A, self.embedding) + self.E_scaled

    def soft_hessian(self, H: ca.DM) -> ca.DM:
        """The Hessian of the softened QP: H in the soft layout, the regularisation on the slacks."""
        reg = self.regularization if self.regularization > 0 else 1e-8
        return ca.mtimes([self.embedding.T, H, self.embedding]) + reg * self.slack_eye

    def hessian(self, regularization: float) -> ca.DM:
        """The QP Hessian: the cost's (Gauss-Newton) plus ``regularization`` times the identity."""
        return self.H_cost + regularization * self.eye

    def violation(self, g: np.ndarray) -> float:
        """Largest violation of lbg <= g <= ubg."""
        return _violation(g, self.lbg, self.ubg)

    def l1_violation(self, g: np.ndarray) -> float:
        """Sum of the violations (the l1 merit term)."""
        return float(np.sum(_excess(g, self.lbg, self.ubg)))

    def kkt_residual(
        self,
        w: np.ndarray,
        g: np.ndarray,
        A: np.ndarray,
        grad: np.ndarray,
        lam_g: np.ndarray,
        lam_x: np.ndarray,
    ) -> float:
        """Stationarity and complementarity of (w, lam_g, lam_x), relative to the cost gradient.

        ``|grad J + A^T lam_g + lam_x|`` and ``|lam| * distance to its bound`` (CasADi's
        signs: negative multipliers on lower bounds), both over ``max(1, |grad J|)``, with the
        initial-state rows carried by the multipliers of x_0's bounds, as in the QP.
        """
        stationarity = grad + A.T @ lam_g + lam_x
        free = self.not_x0
        lam = np.concatenate([lam_g, lam_x[free]])
        dist = np.concatenate(
            [
                np.where(lam_g < 0, g - self.lbg, self.ubg - g),
                np.where(lam_x < 0, w - self.ocp.lbw, self.ocp.ubw - w)[free],
            ]
        )
        # on an infinite bound the multiplier itself is the error
        comp = np.abs(lam) * np.where(np.isfinite(dist), np.abs(dist), 1.0)
        scale = max(1.0, float(np.max(np.abs(grad), initial=0.0)))
        return float(max(np.max(np.abs(stationarity), initial=0.0), np.max(comp, initial=0.0))) / scale

    def linearise(self, w: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(g, A, grad J) at (w, p), from the compiled buffers: g and grad J flat, A dense
        (HPIPM takes it in the Jacobian's sparsity, :meth:`step`)."""
        g, A, grad = self._lin_np(w, p)
        return g, A, grad

    def linearise_step(self, w: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`linearise` for a real-time step: with ``sensitivities: frozen`` the RK4 step's
        derivatives from f's Jacobian at each substep's start (:func:`~coopmpc.ocp.frozen_sensitivities`)."""
        g, A, grad = self._step_lin_np(w, p)
        return g, A, grad

    def residuals(self, w: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
        """(g, J, the first interval's path constraints run from (x_0, u_0)) at (w, p)."""
        g, J, first = self._res_np(w, p)
        return g, float(J[0]), first

    def prepare_step(self, w: np.ndarray, g: np.ndarray, A: np.ndarray, grad: np.ndarray) -> None:
        """What of a step from this linearisation needs no measurement: for DAQP, condensing
        (:meth:`step` from the same linearisation then only solves); nothing for HPIPM."""
        if self.dense is not None:
            self.dense.condense(w, g, A, grad, self.H_cost_dense, self.regularization)

    def step(
        self,
        w: np.ndarray,
        g: np.ndarray,
        A: np.ndarray,
        grad: np.ndarray,
        regularization: float | None = None,
        soft: bool = False,
        multipliers: bool = True,
    ) -> QpStep:
        """QP step d from w (linearised as g, A, grad by :meth:`linearise`; the Hessian
        ``H_cost + regularization I``, default :attr:`regularization`); with ``soft`` the
        softened QP (the state rows relaxed by slacks, penalised by the OCP's weights; the
        slacks in the result), which is always HPIPM's. Without ``multipliers`` the condensed
        QP does not form them (HPIPM's come anyway)."""
        ocp = self.ocp
        reg = self.regularization if regularization is None else regularization
        if not (np.all(np.isfinite(g)) and np.all(np.isfinite(grad))):
            return QpStep.failed(w, len(g), "non-finite linearisation")
        if self.dense is not None and not soft:
            if not self.dense.condense(w, g, A, grad, self.H_cost_dense, reg):
                return QpStep.failed(w, len(g), self.dense.failure)
            e = -g[self.x0_rows]  # the rows x_0 - x(t_i): the measurement's offset
            d, lam_g, lam_x, flag, status = self.dense.solve(
                w, e, self.lbg, self.ubg, ocp.lbw, ocp.ubw, multipliers
            )
            return QpStep(d, lam_g, lam_x, flag > 0 and bool(np.all(np.isfinite(d))), status)
        A = ca.DM(self.A_sparsity, A[self._A_rows, self._A_cols])  # HPIPM's form: the Jacobian's sparsity
        H = self.H if regularization is None else self.hessian(reg)
        lba, uba = self.lbg - g, self.ubg - g
        lbx, ubx = ocp.lbw - w, ocp.ubw - w
        # the initial state as a bound on x_0 (HPIPM's own form) rather than as constraint rows
        x0 = ocp.layout.x_index(0)
        lbx[x0] = ubx[x0] = -g[self.x0_rows]
        lba[self.x0_rows], uba[self.x0_rows] = -np.inf, np.inf
        qp, grad_qp = self.qp, grad
        if soft:
            sc = ocp.soft
            qp, H, A = self.soft_qp, self.soft_hessian(H), self.soft_matrix(A)
            grad_qp = sc.embed(grad, np.full(sc.n, ocp.situation.slack_weight))
            lbx, ubx = sc.embed(lbx), sc.embed(ubx, np.full(sc.n, np.inf))
        try:
            sol = qp(h=H, g=grad_qp, a=A, lba=lba, uba=uba, lbx=lbx, ubx=ubx)
        except RuntimeError as e:  # HPIPM errors come as exceptions; a failed solve, not a crash
            return QpStep.failed(w, len(g), f"QP error: {str(e).splitlines()[-1][:80]}")
        st = qp.stats()
        d = np.array(sol["x"]).ravel()
        lam_x = np.array(sol["lam_x"]).ravel()
        slack = None
        if soft:
            d, slack, lam_x = d[ocp.soft.hard_index], d[ocp.soft.slack_index], lam_x[ocp.soft.hard_index]
        ok = bool(st.get("success", False)) and bool(np.all(np.isfinite(d)))
        return QpStep(d, np.array(sol["lam_a"]).ravel(), lam_x, ok, str(st.get("return_status", "")), slack)


@dataclass
class QpStep:
    """One QP's outcome: the step d, the multipliers, success, the QP solver's status, and for the
    softened QP its slacks (None for the hard one)."""

    d: np.ndarray
    lam_g: np.ndarray | None  # None: not formed (GaussNewtonQP.step(multipliers=False))
    lam_x: np.ndarray | None
    ok: bool
    status: str
    slack: np.ndarray | None = None

    @classmethod
    def failed(cls, w: np.ndarray, ng: int, status: str) -> QpStep:
        """A step that did not happen."""
        return cls(np.zeros_like(w), np.zeros(ng), np.zeros_like(w), False, status)


class _SqpBase:
    """Shared set-up of the two SQP back-ends."""

    name = "sqp"
    Options: ClassVar[type[SqpOptions]] = SqpOptions

    def __init__(self, ocp: OptimalControlProblem, options: dict[str, Any], time_limit: float | None) -> None:
        checked = self.Options.model_validate(options)
        merged = {**checked.model_dump(), "hpipm": checked.hpipm.casadi()}
        self.options = merged
        self.ocp = ocp
        self.time_limit = time_limit
        self.gn = GaussNewtonQP(ocp, merged)

    def compiling(self) -> bool:
        """Whether a function still runs in CasADi's virtual machine while it is compiled."""
        return still_compiling((self.gn.lin, self.gn.step_lin, self.gn.res))

    def wait_for_compiler(self) -> None:
        """Wait for the functions compiled in the background."""
        wait_for_compiler((self.gn.lin, self.gn.step_lin, self.gn.res))

    def merit_violation(self, g: np.ndarray, mu: float, elastic: bool) -> float:
        """The violation term of the l1 merit function: ``mu |violation|_1``, with the state rows
        weighted by their slack weights instead in elastic mode (the softened problem's cost)."""
        gn = self.gn
        excess = _excess(g, gn.lbg, gn.ubg)
        if not elastic:
            return mu * float(np.sum(excess))
        sc = self.ocp.soft
        rho = self.ocp.situation.slack_weight
        return mu * float(np.sum(excess[gn.hard_rows])) + rho * float(
            np.sum(sc.minimal(g, gn.lbg, gn.ubg, self.ocp.slack_scale))
        )

    def outcome(
        self,
        w: np.ndarray,
        lam: np.ndarray,
        solved: bool,
        status: str,
        steps: int,
        start: float,
        J: float,
        slack: np.ndarray | None,
    ) -> Solution:
        """The Solution of an iterate, judged by its slacks (see :func:`~coopmpc.solvers.judged`)."""
        success, softened, rel = judged(self.ocp, solved, slack, self.options["slack_tol"])
        if softened:
            worst = int(np.argmax(rel))
            status = f"{status}; softened: {self.ocp.soft.names[worst]} by {rel[worst]:.2g}"
        return Solution(w, lam, success, status, steps, time.perf_counter() - start, J, softened, rel)

    def converge(self, x0: np.ndarray, w: np.ndarray, start: float, max_iter: int | None = None) -> Solution:
        """Full SQP with an l1-merit backtracking line search, to a KKT point.

        Converged when the iterate is feasible to ``tol_violation`` and either its KKT
        residual (:meth:`GaussNewtonQP.kkt_residual`, with the multipliers of the QPs
        averaged along the accepted steps) is below ``tol_kkt`` or the step is below
        ``tol_step``. The Gauss-Newton Hessian leaves out the constraints' curvature
        (weighted by multipliers of 4e3 on paper-1), so full steps can raise the nonlinear
        violation and be cut by the line search again and again; the QP Hessian is
        therefore ``H_cost + r I`` with r multiplied by 10 after a rejected full step (up to
        ``regularization_max``) and divided by 10 after an accepted one (down to
        ``regularization``), a trust region in effect.

        Elastic mode: once a QP fails (an infeasible linearisation) and the OCP has slacks,
        the iteration goes on with the softened QP, and the merit function weights the state
        rows by their slack weights (the softened problem's exact penalty); it converges when
        the step is below ``tol_step`` with the equalities met, and the iterate's remaining
        violation of the state rows is its slack (or when the merit function no longer
        decreases: the softened QPs, solved to HPIPM's tolerance against weights of rho, leave
        steps of 1e-4 that do not vanish).

        At ``max_iter`` or the time limit an iterate that meets every constraint (hard mode,
        feasible to ``tol_violation``) is a success with the status ``max_iter: feasible
        iterate, not optimal`` (``time limit: ...``): the loop applies it and improves it from
        the warm start (suboptimal MPC).
        A cold start far from the goal can need more than 200 Gauss-Newton steps whose
        length shrinks only linearly while every iterate is already feasible (a paper-2
        random scene: steps of 3e-3 at iteration 200, violation 1e-9); failing there made
        ``rti`` brake at every sample and never start.
        """
        gn, ocp, opt = self.gn, self.ocp, self.options
        gn.refresh()
        p = ocp.parameters(x0)
        mu = 10.0
        lam_g, lam_x = np.zeros(len(gn.lbg)), np.zeros(len(w))
        reg = opt["regularization"]
        status = "max_iter"
        qps = 0
        elastic = False
        J = float(ocp.objective(w, p))  # the cost at the current iterate, kept from the line search
        g_new, feasible = None, False
        for _ in range(max_iter or opt["max_iter"]):
            g, A, grad = gn.linearise(w, p)
            if (
                qps
                and not elastic
                and gn.violation(g) < opt["tol_violation"]
                and gn.kkt_residual(w, g, A, grad, lam_g, lam_x) < opt["tol_kkt"]
            ):
                status = "converged"
                break
            qp = gn.step(w, g, A, grad, reg, soft=elastic)
            qps += 1
            if not qp.ok and not elastic and ocp.soft is not None:
                elastic = True
                qp = gn.step(w, g, A, grad, reg, soft=True)
                qps += 1
            if not qp.ok:
                return Solution(
                    w, lam_g, False, f"QP failed: {qp.status}", qps, time.perf_counter() - start, np.nan
                )
            d = qp.d
            mu = max(mu, 1.1 * float(np.max(np.abs(qp.lam_g), initial=0.0)))
            phi0 = J + self.merit_violation(g, mu, elastic)
            # the merit's predicted change along d: the QP removes the linearised violation, but
            # for the slacks it keeps (elastic mode)
            slope = float(np.dot(grad, d)) - self.merit_violation(g, mu, elastic)
            if elastic:
                slope += ocp.situation.slack_weight * float(np.sum(qp.slack))
            alpha = 1.0
            while True:
                g_new, J_new, _ = gn.residuals(w + alpha * d, p)
                phi = J_new + self.merit_violation(g_new, mu, elastic)
                if phi <= phi0 + 1e-4 * alpha * min(slope, 0.0) or alpha < 1e-4:
                    break
                alpha *= 0.5
            w, J = w + alpha * d, J_new
            reg = (
                max(reg / 10, opt["regularization"])
                if alpha == 1.0
                else min(10 * reg, opt["regularization_max"])
            )
            lam_g, lam_x = lam_g + alpha * (qp.lam_g - lam_g), lam_x + alpha * (qp.lam_x - lam_x)
            excess = _excess(g_new, gn.lbg, gn.ubg)
            if elastic:  # the state rows may keep their slack
                excess[ocp.soft.rows] = 0.0
            feasible = float(np.max(excess, initial=0.0)) < opt["tol_violation"]
            # elastic mode: the softened QP is solved only to HPIPM's tolerance against slack
            # weights of rho, so its steps do not vanish; a merit function that no longer moves is
            # the stationary point of the exact penalty
            stalled = elastic and abs(phi0 - phi) <= 1e-8 * max(1.0, abs(phi0))
            if (np.max(np.abs(d)) < opt["tol_step"] or stalled) and feasible:
                status = "converged"
                break
            if self.time_limit is not None and time.perf_counter() - start > self.time_limit:
                status = "time limit"
                break
        slack = None
        if elastic and g_new is not None:
            slack = ocp.soft.minimal(g_new, gn.lbg, gn.ubg, ocp.slack_scale)
        success = status == "converged"
        if status in ("max_iter", "time limit") and not elastic and g_new is not None and feasible:
            # suboptimal MPC: a plan that meets every constraint of the model is what the loop
            # needs (feasibility, not optimality, carries the guarantees); the next samples go
            # on improving it from the warm start
            success, status = True, f"{status}: feasible iterate, not optimal"
        return self.outcome(w, lam_g, success, status, qps, start, J, slack)


@register("sqp")
class SqpBackend(_SqpBase):
    """Gauss-Newton SQP, iterated to convergence."""

    name = "sqp"

    def solve(self, x0: np.ndarray, w_guess: np.ndarray, lam_guess: np.ndarray | None) -> Solution:
        """Solve the OCP to convergence from the warm start."""
        return self.converge(x0, np.array(w_guess, float), time.perf_counter())


@register("rti")
class RtiBackend(_SqpBase):
    """Real-time iteration: one Gauss-Newton SQP step per sample."""

    name = "rti"
    Options: ClassVar[type[SqpOptions]] = RtiOptions

    def __init__(self, ocp: OptimalControlProblem, options: dict[str, Any], time_limit: float | None) -> None:
        super().__init__(ocp, options, time_limit)
        self.initialised = False
        self._rescue: Backend | None = None  # the rescue back-end, once a sample needed it
        self.last_feedback_time = float("nan")
        self.last_preparation_time = float("nan")
        self._guess: np.ndarray | None = None  # the warm start of the prepared sample
        #: (w, p, g, A, grad, the OCP's version and parameter_version) of its linearisation
        self._prepared: tuple | None = None
        self._cold: np.ndarray | None = None  # the cold start's iterate where the time limit cut it

    def prebuild(self) -> Backend | None:
        """Build now what is otherwise built at the first sample that needs it: the IPOPT rescue
        (compiled if this back-end is), so that a campaign compiles it before its cases start.
        Returns it (None with ``rescue: sqp``)."""
        if self.options["rescue"] != "ipopt":
            return None
        if self._rescue is None:
            from coopmpc.solvers import make_backend  # registered before this module

            options = {k: self.options[k] for k in ("compile", "wait_for_compiler")}
            self._rescue = make_backend("ipopt", self.ocp, options, self.time_limit)
        return self._rescue

    def softened(self, x0: np.ndarray, w_guess: np.ndarray, start: float, prep: float) -> Solution:
        """The sample's linearised hard problem is infeasible, or its step leaves the model's
        constraints violated beyond ``violation_tol``: the softened OCP solved to convergence
        from the warm start. One softened QP step from a linearisation that admits no hard
        step is not a plan to trust (on random paper-1 scenes it asked for speeds 2-3 times
        their bounds); the converged one violates the bounds least on the model.

        ``rescue: ipopt`` (the default) solves it with IPOPT, built at the first such sample
        (compiled if this back-end is): where rti's steps stop being admissible the
        Gauss-Newton SQP, which leaves out the constraints' curvature, often stalls too (on
        random paper-2 scenes ``sqp`` itself ended 13 points beyond its bounds where ``ipopt``
        arrived with none). ``rescue: sqp``: the elastic SQP of :meth:`converge` within
        ``softened_max_iter`` iterations. Either way a sample the rescue cannot solve brakes."""
        if self.options["rescue"] == "ipopt":
            sol = self.prebuild().solve(x0, np.array(w_guess, float), None)
            sol.solve_time = time.perf_counter() - start
        else:
            sol = self.converge(x0, np.array(w_guess, float), start, self.options["softened_max_iter"])
        self.last_feedback_time = time.perf_counter() - prep
        sol.status = f"rti step inadmissible, OCP solved by {self.options['rescue']}: {sol.status}"
        return sol

    def solve(self, x0: np.ndarray, w_guess: np.ndarray, lam_guess: np.ndarray | None) -> Solution:
        """One SQP step from the warm start as it is given; the very first call, and a sample
        whose hard QP is infeasible, are solved to convergence. :meth:`prepare` then
        :meth:`feedback`."""
        self.prepare(w_guess, lam_guess)
        return self.feedback(x0)

    def prepare(self, w_guess: np.ndarray, lam_guess: np.ndarray | None = None) -> None:
        """The preparation phase: linearise at the warm start (the last plan shifted one
        interval, its first state the plan's prediction), before the measurement is known.
        The rows ``x_0 - x(t_i)`` are linear and wait for :meth:`feedback`."""
        start = time.perf_counter()
        w = np.array(w_guess, float)
        self._prepared = None
        if self.initialised:  # the first call converges fully, from the measured state
            self.gn.refresh()
            p = self.ocp.parameters(w[self.ocp.layout.x_index(0)])
            g, A, grad = self.gn.linearise_step(w, p)
            self.gn.prepare_step(w, g, A, grad)
            self._prepared = (w, p, g, A, grad, self.ocp.version, self.ocp.parameter_version)
        self._guess = w
        self.last_preparation_time = time.perf_counter() - start

    def feedback(self, x0: np.ndarray) -> Solution:
        """The feedback phase, once the measurement x0 is known: the QP with it (the softened
        OCP if that is infeasible), the first-interval check and its corrections. Everything
        the measurement does not change was prepared by :meth:`prepare`; a situation changed
        since (the goal, the load, the obstacles, a guide's reference: the parameters other
        than x0, not the bounds) is linearised anew here."""
        prep = time.perf_counter()  # the feedback's start
        start = prep - self.last_preparation_time  # the sample's, preparation included
        if self._guess is None:
            raise RuntimeError("rti: feedback() before prepare()")
        w_guess, self._guess = self._guess, None
        if not self.initialised:
            # a cold start cut by the time limit goes on from its iterate at the next sample
            # (the team brakes meanwhile) instead of starting again from the guess
            sol = self.converge(x0, np.array(w_guess if self._cold is None else self._cold, float), start)
            self.initialised = sol.success
            cut = sol.status.startswith("time limit") and not sol.success and np.all(np.isfinite(sol.w))
            self._cold = sol.w if cut else None
            self.last_feedback_time = time.perf_counter() - prep
            return sol
        gn, ocp, opt = self.gn, self.ocp, self.options
        nx = ocp.system.nx
        w, p, g, A, grad, version, p_version = self._prepared
        self._prepared = None
        if ocp.version != version:  # the situation changed since the preparation
            gn.refresh()  # the bounds in force now (an error margin changes them every sample)
        if ocp.parameter_version != p_version:  # and its parameters (a guide's reference moves them)
            p = ocp.parameters(x0)
            g, A, grad = gn.linearise_step(w, p)
        else:
            p = p.copy()
            p[:nx] = x0
        # the QP with the measured state; the softened QP if the hard one fails
        g[gn.x0_rows] = w[ocp.layout.x_index(0)] - x0
        # rti's steps form no multipliers: nothing reads them (its next step is linearised
        # afresh, its rescue starts IPOPT without them), and in the feedback they cost time
        qp = gn.step(w, g, A, grad, multipliers=False)
        self.last_feedback_time = time.perf_counter() - prep
        if not qp.ok and ocp.soft is not None:
            return self.softened(x0, w_guess, start, prep)
        steps = 1
        while qp.ok:
            w = w + qp.d
            g_new, J, c = gn.residuals(w, p)
            viol_first = _violation(c, gn.first_lower, gn.first_upper)
            if steps > opt["max_corrections"] or viol_first == 0.0:
                break
            # the first interval, which the plant runs next, is inadmissible on the model: correct
            g, A, grad = gn.linearise_step(w, p)
            qp = gn.step(w, g, A, grad, multipliers=False)
            if not qp.ok and ocp.soft is not None:
                return self.softened(x0, w_guess, start, prep)
            steps += 1
        if not qp.ok:
            elapsed = time.perf_counter() - start
            return Solution(w, qp.lam_g, False, f"QP failed: {qp.status}", steps, elapsed, np.nan)
        excess = _excess(g_new, gn.lbg, gn.ubg)
        viol = float(np.max(excess[gn.hard_rows], initial=0.0))  # the gaps: the plan's own consistency
        viol_state = float(np.max(excess[gn.state_rows], initial=0.0))
        status = f"rti step (violation {max(viol, viol_state):.1e})"
        if max(viol, viol_state) > opt["violation_tol"] and ocp.soft is not None:
            # the step left the model's constraints far behind: not a plan, solve the sample fully
            return self.softened(x0, w_guess, start, prep)
        if viol > opt["violation_tol"] or viol_first > 0.0:
            elapsed = time.perf_counter() - start
            status = f"iterate violates constraints by {viol:.2e} (first interval {viol_first:.2e})"
            return Solution(w, qp.lam_g, False, status, steps, elapsed, J)
        return self.outcome(w, qp.lam_g, True, status, steps, start, J, None)
